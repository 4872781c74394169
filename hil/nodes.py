"""The bus nodes: the shared node plumbing (E2E receivers, sending, draining), the ECU and the recorder.

A node owns nothing but its state, a python-can bus and the codec; it never reads a clock. Whoever drives it
supplies the time: :class:`hil.rt.PeriodicLoop` in a real-time process (``hil plant``, ``hil ecu``, ``hil
run``), or a plain loop over simulated ticks (``hil run --lockstep``, ``hil faults``, the tests). The same
classes, frame for frame, run in both.

Frames (dbc/brake_hil.dbc): the plant sends PlantPressures every 1 ms, PlantStatusA(/B) every 10 ms (and at
once when a channel's Deenergised/CommandTimeout flag changes) and AmbientTemperature every 100 ms; the ECU
sends ValveCommandA(/B) and EcuStatusA(/B) every 10 ms. B frames exist only with three or more channels. The
rig (:class:`hil.rig.PlantNode`, reached from here as ``hil.nodes.PlantNode`` without this module importing the
plant) also sends BrakePressureDemand and BrakePressureDemandNext every 10 ms.

Reception (docs/reliability.md): every received frame of a message a node consumes goes through that
message's :class:`hil.e2e_receiver.E2EReceiver`; a reception cycle that passes without a frame is fed as
``check(None)``. Data are used only when ``check()`` says so (state VALID, status OK or OKSOMELOST) and the
values pass :mod:`hil.plausibility`; everything else is counted and dropped, never fatal.

Safe states:

* plant: a channel whose last *used* command is more than ``command_timeout_s`` (30 ms, three ECU periods)
  old is de-energised (coil off, inlet valve open, the wheel follows the master) and flagged
  ``CommandTimeoutN``/``DeenergisedN``; it takes commands again as soon as the state machine passes one.
* ECU: when a control step finds the PlantPressures state machine INVALID, or when ``sensor_timeout_periods``
  (2) consecutive control periods brought no usable PlantPressures, it commands 0 mA (ValveMode Off) on every
  channel, enters state safe and raises EcuFaults bit 0 (timeout) or 1 (invalid); a wheel pressure that
  fails plausibility turns its own channel off and raises bit 2. It resumes, controllers reset, as soon as
  valid data return through the state machine. The ECU checks once per period, so with two periods the 0 mA
  command is on the bus at most three periods (30 ms) after the first missing sample.
"""

from __future__ import annotations

import math
from collections import deque
from typing import Any

import can

from ecu import SAFE_COMMAND, Command, make_controller
from ecu.calibration import CalibrationTable, nominal
from hil import e2e, plausibility
from hil.codec import Codec
from hil.e2e_receiver import E2EConfig, E2EReceiver, SmState, Status
from hil.errors import CodecError, ConfigError

__all__ = [
    "EcuNode",
    "RecorderNode",
    "SOAK_IDS",
    "TABLE_FREE_CONTROLLERS",
    "make_table",
]

MPA = 1.0e6
MA = 1.0e-3
TABLE_FREE_CONTROLLERS = frozenset({"smc", "pwm"})  #: controllers that take no calibration table


# ECU faults (EcuStatusA.EcuFaults)
FAULT_SENSOR_TIMEOUT = 1
FAULT_SENSOR_INVALID = 2
FAULT_IMPLAUSIBLE = 4
FAULT_COMMAND_LIMITED = 8
FAULT_DEMAND_LOST = 16
STATE_INIT, STATE_RUN, STATE_SAFE = 0, 1, 2
DEMAND_PERIOD = 0.010  #: BrakePressureDemand cycle [s]: how far ahead BrakePressureDemandNext looks

SOAK_IDS = {"plant": 0x7F0, "ecu": 0x7F1}
"""Test-only frame IDs of the soak sequence frames (not in the DBC; sent only when a node's ``soak`` is on)."""

_GOOD = (Status.OK, Status.OKSOMELOST)
_STATUS_STAT = {
    Status.REPEATED: "rx_repeated",
    Status.OKSOMELOST: "rx_some_lost",
    Status.WRONGSEQUENCE: "rx_wrong_sequence",
}


def _clamp(v: float, lo: float, hi: float) -> float:
    return lo if v < lo else hi if v > hi else v


def _frame_channels(n: int, a: str, b: str) -> list[tuple[str, range]]:
    """The A frame carries channels 1-2, the B frame 3-4 (only when the plant has three or more)."""
    return [(name, range(first, min(first + 1, n) + 1)) for name, first in ((a, 1), (b, 3)) if first <= n]


def make_table() -> CalibrationTable:
    """The packaged nominal table (valve 1's calibration sweep, stored as data in :mod:`ecu.calibration`)."""
    return nominal()


def ecu_side_reception(codec: Codec, period: float, channels: int, extra: tuple[str, ...] = ()
                       ) -> dict[str, tuple[float, float]]:
    """Reception cycles (length, grace) [s] of what a node on the ECU side consumes: the rig's frames.

    PlantPressures is judged per control ``period`` (ten 1 ms frames; a period without one is a cycle missed,
    no grace); every other message by its DBC cycle time with half a cycle of grace. PlantStatusB only with
    three or more channels.
    """
    names = ["AmbientTemperature", "PlantStatusA", *extra]
    if channels >= 3:
        names.append("PlantStatusB")
    out: dict[str, tuple[float, float]] = {"PlantPressures": (period, 0.0)}
    for name in names:
        cycle = codec.cycle_time_s(name)
        if cycle is None:
            raise ConfigError(f"the DBC gives {name} no cycle time (GenMsgCycleTime); a consumer needs one")
        out[name] = (cycle, 0.5 * cycle)
    return out


class _Rx:
    """One consumed message at a node: its E2E receiver and when its next reception cycle ends."""

    __slots__ = ("name", "frame_id", "receiver", "period", "grace", "next_due", "seen")

    def __init__(self, name: str, frame_id: int, period: float, grace: float, config: E2EConfig | None) -> None:
        self.name = name
        self.frame_id = frame_id
        self.receiver = E2EReceiver(frame_id, config)
        self.period = period  #: length of a reception cycle [s]
        self.grace = grace  #: how late a frame may be before its cycle counts as empty [s]
        self.next_due: float | None = None
        self.seen = False


class _Node:
    """Shared plumbing: alive counters, sending, draining through the E2E receivers, events, soak frames."""

    ROLE = "node"

    def __init__(
        self,
        bus: can.BusABC,
        codec: Codec,
        epoch: float,
        consumed: dict[str, tuple[float, float]],
        e2e_config: E2EConfig | None = None,
        max_events: int = 10_000,
    ) -> None:
        self.bus = bus
        self.codec = codec
        self.epoch = epoch
        self._tx_counter: dict[str, int] = {}
        self._ids = {name: codec.frame_id(name) for name in codec.message_names}
        self._rx: dict[int, _Rx] = {}
        for name, (period, grace) in consumed.items():
            if name in self._ids and codec.has_e2e(name):
                fid = self._ids[name]
                self._rx[fid] = _Rx(name, fid, period, grace, e2e_config)
        self.events: deque[tuple[float, str, str, str]] = deque(maxlen=max_events)
        """(t [s], what, message or channel, detail) of everything unusual: E2E statuses other than OK,
        state-machine transitions, implausible values, unknown IDs, error frames, timeouts, resumptions."""
        self.limits: plausibility.Limits = plausibility.DEFAULT_LIMITS  #: subclasses set their own
        self.rx_timestamp = 0.0  #: bus timestamp of the frame being consumed [s since the epoch]
        self.soak = False
        self._soak_seq = 0
        self.tx_ok = 0  # frames handed to the bus without error (soak frames excluded)
        self.t = 0.0
        self.stats: dict[str, int] = {
            "tx": 0,
            "tx_errors": 0,
            "tx_encode_errors": 0,
            "rx": 0,
            "rx_used": 0,
            "rx_unknown": 0,
            "rx_ignored": 0,
            "rx_error_frames": 0,
            "rx_bus_errors": 0,
            "rx_decode_errors": 0,
            "rx_crc_errors": 0,
            "rx_repeated": 0,
            "rx_some_lost": 0,
            "rx_wrong_sequence": 0,
            "rx_not_valid": 0,
            "rx_invalid": 0,
        }

    # -- sending

    def send(self, name: str, signals: dict[str, float], t_s: float) -> bool:
        """Encode and send one frame of ``name``; False (and counted) when encoding or the bus refused it."""
        counter = self._tx_counter.get(name, 0)
        try:
            data = self.codec.encode(name, signals, counter)
        except CodecError:
            self.stats["tx_encode_errors"] += 1
            return False
        self._tx_counter[name] = 0 if counter >= e2e.COUNTER_MAX else counter + 1
        msg = can.Message(timestamp=self.epoch + t_s, arbitration_id=self._ids[name], data=data,
                          is_extended_id=False, check=False)
        try:
            self.bus.send(msg)
        except can.CanError:
            self.stats["tx_errors"] += 1
            return False
        self.stats["tx"] += 1
        self.tx_ok += 1
        return True

    def send_soak(self, t_s: float) -> None:
        """The test-only sequence frame: uint32 sequence number, uint32 frames sent before it (LE)."""
        if not self.soak:
            return
        data = (self._soak_seq & 0xFFFFFFFF).to_bytes(4, "little") + (self.tx_ok & 0xFFFFFFFF).to_bytes(4, "little")
        msg = can.Message(timestamp=self.epoch + t_s, arbitration_id=SOAK_IDS[self.ROLE], data=data,
                          is_extended_id=False, check=False)
        try:
            self.bus.send(msg)
            self._soak_seq += 1
        except can.CanError:
            self.stats["tx_errors"] += 1

    # -- receiving

    def event(self, t_s: float, what: str, where: str = "", detail: str = "") -> None:
        self.events.append((round(t_s, 6), what, where, detail))

    def _consume(self, name: str, values: dict[str, float], t_s: float) -> bool:
        """Use the values of a frame the state machine passed; False if they are implausible."""
        raise NotImplementedError

    def _temperature(self, values: dict[str, float], t_s: float) -> float | None:
        """The AmbientTemperature of a frame [degC] if plausible, else None (and an IMPLAUSIBLE event)."""
        t_c = values["AmbientTemperature"]
        if not plausibility.temperature_ok(t_c, self.limits):
            self.event(t_s, "IMPLAUSIBLE", "AmbientTemperature", f"{t_c} degC")
            return None
        return t_c

    def drain(self, t_s: float) -> None:
        """Read every frame waiting on the bus, classify each, and pass usable ones to :meth:`_consume`."""
        recv = self.bus.recv
        stats = self.stats
        rxs = self._rx
        while True:
            try:
                msg = recv(0.0)
            except can.CanError:
                stats["rx_bus_errors"] += 1
                break
            if msg is None:
                break
            stats["rx"] += 1
            if msg.is_error_frame:
                stats["rx_error_frames"] += 1
                self.event(t_s, "ERROR_FRAME")
                continue
            if msg.is_remote_frame or msg.is_extended_id:
                stats["rx_unknown"] += 1
                self.event(t_s, "UNKNOWN_ID", f"{msg.arbitration_id:#x}", "remote or extended frame")
                continue
            rx = rxs.get(msg.arbitration_id)
            if rx is None:
                if self.codec.name_of(msg.arbitration_id) is None:
                    stats["rx_unknown"] += 1
                    if msg.arbitration_id not in SOAK_IDS.values():
                        self.event(t_s, "UNKNOWN_ID", f"{msg.arbitration_id:#x}")
                else:
                    stats["rx_ignored"] += 1  # a DBC message this node does not consume
                continue
            data = bytes(msg.data)
            rx.seen = True
            receiver = rx.receiver
            before = receiver.state
            used = receiver.check(data)
            st = receiver.status
            if st is not Status.OK:
                if st is Status.ERROR:
                    stats["rx_crc_errors" if len(data) == e2e.FRAME_LENGTH else "rx_decode_errors"] += 1
                else:
                    stats[_STATUS_STAT[st]] += 1
                self.event(t_s, st.value, rx.name)
            if receiver.state is not before:
                self.event(t_s, f"{before.value}->{receiver.state.value}", rx.name)
            if not used:
                if st in _GOOD:
                    stats["rx_not_valid"] += 1
                continue
            try:
                _, values = self.codec.decode(msg.arbitration_id, data)
            except CodecError:  # cannot happen for an 8-byte frame of a known ID; counted if it does
                stats["rx_decode_errors"] += 1
                continue
            self.rx_timestamp = msg.timestamp  # when the bus received it (sender's time in lockstep)
            if self._consume(rx.name, values, t_s):
                stats["rx_used"] += 1
            else:
                stats["rx_invalid"] += 1
        self._close_cycles(t_s)

    def _close_cycles(self, t_s: float) -> None:
        """Feed ``check(None)`` for every reception cycle that ended without a frame."""
        for rx in self._rx.values():
            if rx.seen:
                rx.seen = False
                rx.next_due = t_s + rx.period + rx.grace
                continue
            if rx.next_due is None:
                rx.next_due = t_s + rx.period + rx.grace
                continue
            receiver = rx.receiver
            n = 0
            while t_s >= rx.next_due - 1e-9 and n < 64:
                before = receiver.state
                receiver.check(None)
                if before is not SmState.NODATA:
                    self.event(t_s, Status.NONEWDATA.value, rx.name)
                if receiver.state is not before:
                    self.event(t_s, f"{before.value}->{receiver.state.value}", rx.name)
                rx.next_due += rx.period
                n += 1

    def e2e_summary(self) -> dict[str, Any]:
        """Per consumed message: state now, counts of every check status and of every transition."""
        return {rx.name: rx.receiver.summary() for rx in self._rx.values()}

    def receiver(self, name: str) -> E2EReceiver:
        """The E2E receiver of consumed message ``name``."""
        for rx in self._rx.values():
            if rx.name == name:
                return rx.receiver
        raise KeyError(name)

    def event_list(self) -> list[list[object]]:
        return [list(e) for e in self.events]


class EcuNode(_Node):
    """The ECU on the bus: one controller per channel. Call :meth:`step` once per ECU period (10 ms).

    It knows no scenario: each channel tracks the demand it receives. The reference of a period is the
    demand half a period before the step, interpolated between ``PressureDemandN`` and ``PressureDemandNextN``
    (the demand one period ahead, BrakePressureDemandNext) by the frame's age (:meth:`_look_ahead_fraction`),
    its rate the step between them; when the look-ahead frame is missing the
    reference is PressureDemandN and the law estimates the rate itself. The reference in use is echoed as
    ``PressureRefN``. Until usable PlantPressures *and* a usable demand have arrived the ECU is in state init
    and sends safe (off) commands.
    A demand that stops or turns invalid is handled as lost sensors are (safe state, EcuFaults bit 4, resume
    when it is valid again). ``tables``: one calibration table for every channel, or one per channel (from
    ``hil calibrate``); without one the packaged nominal table is used and :attr:`table_source` says so.
    """

    ROLE = "ecu"
    PERIOD = 0.01

    def __init__(
        self,
        bus: can.BusABC,
        codec: Codec,
        channels: int,
        controller: str,
        *,
        table: CalibrationTable | list[CalibrationTable] | None = None,
        table_source: str | None = None,
        params: dict[str, float] | None = None,
        sensor_timeout_periods: int = 2,
        resume_periods: int = 2,
        epoch: float = 0.0,
        e2e_config: E2EConfig | None = None,
        limits: plausibility.Limits = plausibility.DEFAULT_LIMITS,
    ) -> None:
        n = int(channels)
        if not 1 <= n <= 4:
            raise ConfigError(f"the ECU has 1..4 channels (the DBC carries four), not {channels}; e.g. --channels 3")
        if sensor_timeout_periods < 1 or resume_periods < 1:
            raise ConfigError("sensor_timeout_periods and resume_periods must be at least 1")
        consumed = ecu_side_reception(codec, self.PERIOD, n, ("BrakePressureDemand", "BrakePressureDemandNext"))
        super().__init__(bus, codec, epoch, consumed, e2e_config)
        # what the ECU's frames can carry, from the DBC
        self._ref_max = codec.signal_range("EcuStatusA", "PressureRef1")[1] * MPA
        self._i_max_ma = codec.signal_range("ValveCommandA", "CoilCurrentCmd1")[1]
        self.n = n
        self.limits = limits
        kw: dict[str, Any] = dict(params or {})
        if controller in TABLE_FREE_CONTROLLERS:
            tables: list[CalibrationTable | None] = [None] * n
            self.table_source = "none (the law takes no table)"
        else:
            if table is None:
                tables = [nominal()] * n
                self.table_source = table_source or "nominal (packaged valve-1 table; calibrate with `hil calibrate`)"
            elif isinstance(table, CalibrationTable):
                tables = [table] * n
                self.table_source = table_source or "given"
            else:
                if not table:
                    raise ConfigError("an empty list of calibration tables; give one per channel or one for all")
                if len(table) not in (1, n):
                    raise ConfigError(f"{len(table)} calibration tables for {n} channels; give one per channel "
                                      "or one for all")
                tables = list(table) * (n if len(table) == 1 else 1)
                self.table_source = table_source or "given"
        self.tables = tables
        self.controller = controller
        self.ctrls = [
            make_controller(controller, period=self.PERIOD, **kw, **({} if t is None else {"table": t}))
            for t in tables
        ]
        choices = (
            codec.database.get_message_by_name("EcuStatusA").get_signal_by_name("ActiveController").choices
        )
        labels = {str(label): int(raw) for raw, label in (choices or {}).items()}
        self.controller_raw = labels.get(controller, 0)
        self.sensor_timeout_periods = sensor_timeout_periods
        self.resume_periods = resume_periods
        self._pp = self.receiver("PlantPressures")
        self._dem_rx = self.receiver("BrakePressureDemand")
        self.pm = 0.0
        self.pw = [0.0] * 4
        self.temperature = 20.0
        self._fresh = False
        self._empty_periods = 0
        self.demand = [0.0] * 4  #: newest usable demand per channel [Pa]
        self.demand_next = [0.0] * 4  #: the demand one period ahead [Pa] (BrakePressureDemandNext)
        self.rig_state = 0
        self._demand_fresh = False
        self._next_fresh = False
        self._demand_seen = False
        self._demand_stamp: float | None = None
        self._demand_empty_periods = 0
        self._ch_bad_now = [False] * self.n  # a frame of this period had this channel implausible
        self._ch_off = [False] * self.n  # channel held off for implausible values
        self._ch_good_periods = [0] * self.n
        self.plant_flags: dict[str, int] = {}
        self.state = STATE_INIT
        self.faults = 0  # active now (sent as EcuFaults)
        self.faults_seen = 0  # every bit ever raised
        self.refs = [0.0] * self.n
        self.commands: list[Command] = [SAFE_COMMAND] * self.n
        self.steps = 0
        self.stats.update(safe_entries=0, resumptions=0, channel_off=0, implausible_values=0,
                          plant_timeouts_reported=0, demand_safe_entries=0)

    def _consume(self, name: str, v: dict[str, float], t_s: float) -> bool:
        if name == "PlantPressures":
            pm = v["MasterPressure"] * MPA
            problem = plausibility.master_problem(pm, self.limits)
            if problem is not None:
                self.event(t_s, "IMPLAUSIBLE", name, problem)
                return False
            any_ok = False
            for ch in range(self.n):
                pw = v[f"WheelPressure{ch + 1}"] * MPA
                problem = plausibility.pressure_problem(pm, pw, self.limits)
                if problem is None:
                    self.pw[ch] = pw
                    any_ok = True
                else:
                    if not self._ch_bad_now[ch]:
                        self.event(t_s, "IMPLAUSIBLE", f"channel {ch + 1}", problem)
                    self._ch_bad_now[ch] = True
                    self.stats["implausible_values"] += 1
            self.pm = pm
            self._fresh = True
            return any_ok
        if name in ("BrakePressureDemand", "BrakePressureDemandNext"):
            prefix = "PressureDemand" if name == "BrakePressureDemand" else "PressureDemandNext"
            values = []
            for ch in range(self.n):
                d = v[f"{prefix}{ch + 1}"] * MPA
                if not (math.isfinite(d) and 0.0 <= d <= self.limits.ref_max):
                    self.event(t_s, "IMPLAUSIBLE", name, f"{prefix}{ch + 1} {d / MPA!r} MPa")
                    return False
                values.append(d)
            if name == "BrakePressureDemandNext":
                self.demand_next[: self.n] = values
                self._next_fresh = True
                return True
            self.demand[: self.n] = values
            self._demand_stamp = self.rx_timestamp
            self.rig_state = int(v.get("RigState", 0))
            self._demand_fresh = True
            self._demand_seen = True
            return True
        if name == "AmbientTemperature":
            t_c = self._temperature(v, t_s)
            if t_c is None:
                return False
            self.temperature = t_c
            return True
        # PlantStatusA/B: the plant's own view of its channels, kept for diagnostics
        first = 1 if name == "PlantStatusA" else 3
        for ch in (first, first + 1):
            key = f"CommandTimeout{ch}"
            if ch <= self.n and key in v:
                flag = int(v[key])
                if flag and not self.plant_flags.get(key, 0) and self.state != STATE_INIT:
                    self.stats["plant_timeouts_reported"] += 1
                self.plant_flags[key] = flag
        return True

    def step(self, t_s: float) -> None:
        """One control period at ``t_s`` seconds of this node's time (only events and timeouts use it)."""
        self.t = t_s
        self._fresh = False
        self._demand_fresh = False
        self._next_fresh = False
        self._ch_bad_now = [False] * self.n
        self.drain(t_s)
        self._empty_periods = 0 if self._fresh else self._empty_periods + 1
        self._demand_empty_periods = 0 if self._demand_fresh else self._demand_empty_periods + 1
        faults = 0
        demand_ok = self._dem_rx.state is SmState.VALID and self._demand_seen
        if self.state == STATE_INIT and self._fresh and self._pp.state is SmState.VALID and demand_ok \
                and self._demand_fresh:
            self.state = STATE_RUN
        if self.state != STATE_INIT:
            if self._empty_periods >= self.sensor_timeout_periods:
                faults |= FAULT_SENSOR_TIMEOUT
            if self._pp.state is not SmState.VALID:
                faults |= FAULT_SENSOR_INVALID
            if self._demand_empty_periods >= self.sensor_timeout_periods or not demand_ok:
                faults |= FAULT_DEMAND_LOST
            if faults and self.state == STATE_RUN:
                self.state = STATE_SAFE
                self.stats["safe_entries"] += 1
                if faults & FAULT_DEMAND_LOST:
                    self.stats["demand_safe_entries"] += 1
                if faults & FAULT_SENSOR_TIMEOUT:
                    why = "sensor timeout"
                elif faults & FAULT_SENSOR_INVALID:
                    why = f"PlantPressures {self._pp.state.value}"
                else:
                    why = f"demand lost (BrakePressureDemand {self._dem_rx.state.value})"
                self.event(t_s, "SAFE", "ecu", why)
            elif not faults and self.state == STATE_SAFE and self._fresh and self._demand_fresh:
                self.state = STATE_RUN
                self.stats["resumptions"] += 1
                for c in self.ctrls:
                    c.reset()
                self.event(t_s, "RESUME", "ecu", "valid PlantPressures and demand again")
        self._update_channels(t_s)
        # The reference of this period is the demand half a demand period ahead, the midpoint of PressureDemand
        # and PressureDemandNext (when both came this period), its rate the step between them. The frame's age
        # at this step is anywhere in 0..10 ms (the rig's and the ECU's phases are unrelated), so the midpoint
        # neither lags nor leads on average; measured in lockstep it halves the ramp bias of using either end
        # (docs/hil.md). Without a fresh look-ahead: the demand now, and the law estimates the rate itself.
        look_ahead = self._next_fresh and self._demand_fresh
        rates: list[float | None] = [None] * self.n
        if look_ahead:
            f = self._look_ahead_fraction(t_s)
            self.refs = [_clamp(self.demand[ch] + f * (self.demand_next[ch] - self.demand[ch]), 0.0,
                                self._ref_max) for ch in range(self.n)]
            rates = [(self.demand_next[ch] - self.demand[ch]) / DEMAND_PERIOD for ch in range(self.n)]
        else:
            self.refs = [_clamp(self.demand[ch], 0.0, self._ref_max) for ch in range(self.n)]
        commands: list[Command] = []
        for ch in range(self.n):
            cmd = SAFE_COMMAND
            if self.state == STATE_RUN and not self._ch_off[ch]:
                try:
                    meas = plausibility.measurement(self.pm, self.pw[ch], self.refs[ch], self.temperature,
                                                    self.limits, pw_ref_rate=rates[ch])
                except plausibility.PlausibilityError as err:
                    self.event(t_s, "IMPLAUSIBLE", f"channel {ch + 1}", str(err))
                    self.stats["implausible_values"] += 1
                    faults |= FAULT_IMPLAUSIBLE
                else:
                    cmd = self.ctrls[ch].step(meas)
            commands.append(cmd)
        if any(self._ch_off) and self.state == STATE_RUN:
            faults |= FAULT_IMPLAUSIBLE
        self.commands = commands
        self.faults = faults
        self._send_frames(t_s)
        self.faults_seen |= self.faults
        self.send_soak(t_s)
        self.steps += 1

    def _look_ahead_fraction(self, t_s: float) -> float:
        """How far from PressureDemand towards PressureDemandNext this period's reference lies (0..1).

        The reference is the demand half a demand period before now: the frame's age (this step's time
        minus the bus timestamp of the demand frame) less half a period, over the period. With the rig's and
        the ECU's phases unrelated the age is anywhere in 0..10 ms, and a fixed fraction would make the
        reference jump between two frames whenever the phase sits near a frame boundary. When the age is not
        plausible (timestamps from another clock, e.g. an adapter's hardware clock) the midpoint is used.
        """
        stamp = self._demand_stamp
        if stamp is None:
            return 0.5
        age = self.epoch + t_s - stamp
        if not -0.001 <= age <= 3.0 * DEMAND_PERIOD:
            self.stats["demand_age_implausible"] = self.stats.get("demand_age_implausible", 0) + 1
            return 0.5
        return _clamp((age - 0.5 * DEMAND_PERIOD) / DEMAND_PERIOD, 0.0, 1.0)

    def _update_channels(self, t_s: float) -> None:
        """Turn a channel off on an implausible reading; back on after ``resume_periods`` good periods."""
        for ch in range(self.n):
            if self._ch_bad_now[ch]:
                self._ch_good_periods[ch] = 0
                if not self._ch_off[ch]:
                    self._ch_off[ch] = True
                    self.stats["channel_off"] += 1
                    self.event(t_s, "CHANNEL_OFF", f"channel {ch + 1}", "implausible wheel pressure")
            elif self._fresh and self._ch_off[ch]:
                self._ch_good_periods[ch] += 1
                if self._ch_good_periods[ch] >= self.resume_periods:
                    self._ch_off[ch] = False
                    self.ctrls[ch].reset()
                    self.event(t_s, "CHANNEL_ON", f"channel {ch + 1}", "plausible again")

    def _send_frames(self, t_s: float) -> None:
        limited = False
        for name, channels in _frame_channels(self.n, "ValveCommandA", "ValveCommandB"):
            sig: dict[str, float] = {}
            for ch in channels:
                c = self.commands[ch - 1]
                ma = c.current * 1000.0
                duty = c.duty * 100.0
                if not (0.0 <= ma <= self._i_max_ma and 0.0 <= duty <= 100.0):
                    limited = True
                mode = int(c.mode) if int(c.mode) in (0, 1, 2) else 0
                sig[f"CoilCurrentCmd{ch}"] = _clamp(ma, 0.0, self._i_max_ma) if math.isfinite(ma) else 0.0
                sig[f"ValveMode{ch}"] = mode
                sig[f"PwmDuty{ch}"] = round(_clamp(duty, 0.0, 100.0)) if math.isfinite(duty) else 0
            self.send(name, sig, t_s)
        if limited:
            self.faults |= FAULT_COMMAND_LIMITED
        refs = [r / MPA for r in self.refs]
        status: dict[str, float] = {
            "ActiveController": self.controller_raw,
            "EcuFaults": self.faults & 0x1F,
            "EcuState": self.state,
            "PressureRef1": refs[0],
        }
        if self.n >= 2:
            status["PressureRef2"] = refs[1]
        self.send("EcuStatusA", status, t_s)
        if self.n >= 3:
            b = {"PressureRef3": refs[2]}
            if self.n >= 4:
                b["PressureRef4"] = refs[3]
            self.send("EcuStatusB", b, t_s)

    def safety(self) -> dict[str, Any]:
        return {"state": self.state, "faults": self.faults, "faults_seen": self.faults_seen,
                "demand_safe_entries": self.stats["demand_safe_entries"], "table": self.table_source,
                "safe_entries": self.stats["safe_entries"], "resumptions": self.stats["resumptions"],
                "sensor_timeout_periods": self.sensor_timeout_periods}


class RecorderNode:
    """Drains a bus into a listener (a ``can.CanutilsLogWriter``), writing every frame as channel vcan0.

    ``extra`` listeners (e.g. :class:`hil.soak.SequenceChecker`) see every frame too.
    """

    def __init__(self, bus: can.BusABC, writer: can.Listener, extra: tuple[Any, ...] = ()) -> None:
        self.bus = bus
        self.writer = writer
        self.extra = extra
        self.frames = 0

    def drain(self, timeout: float = 0.0) -> int:
        """Write every waiting frame; wait up to ``timeout`` for the first. Returns how many were written."""
        n = 0
        msg = self.bus.recv(timeout)
        while msg is not None:
            msg.channel = None  # the writer's default channel name (vcan0) for every frame
            self.writer.on_message_received(msg)
            for listener in self.extra:
                listener.on_message_received(msg)
            n += 1
            msg = self.bus.recv(0.0)
        self.frames += n
        return n

    def flush(self) -> None:
        """Push what the writer buffered to the file (so a killed recorder loses at most one interval)."""
        file = getattr(self.writer, "file", None)
        if file is not None and not file.closed:
            file.flush()


def __getattr__(name: str) -> Any:
    # PlantNode lives in hil.rig with the plant model; the ECU side imports this module without it.
    if name in ("PlantNode", "SensorHook"):
        from hil import rig

        return getattr(rig, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
