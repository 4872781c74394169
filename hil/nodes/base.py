"""The plumbing every bus node shares: E2E receivers per consumed message, sending, draining, statistics.

A node owns nothing but its state, a python-can bus and the codec; it never reads a clock. Whoever drives it
supplies the time: :class:`hil.run.rt.PeriodicLoop` in a real-time process (``hil plant``, ``hil ecu``, ``hil
run``), or a plain loop over simulated ticks (``hil run --lockstep``, ``hil faults``, the tests). The same
classes, frame for frame, run in both.

Frames (dbc/brake_hil.dbc): the plant sends PlantPressures every 1 ms, PlantStatusA(/B) every 10 ms (and at
once when a channel's Deenergised/CommandTimeout flag changes) and AmbientTemperature every 100 ms; the ECU
sends ValveCommandA(/B) and EcuStatusA(/B) every 10 ms. B frames exist only with three or more channels. The
rig (:class:`hil.nodes.rig.PlantNode`, loaded by ``hil.nodes`` only when asked for, so the ECU runs without the
plant) also sends BrakePressureDemand and BrakePressureDemandNext every 10 ms.

Reception (docs/reliability.md): every received frame of a message a node consumes goes through that
message's :class:`hil.wire.e2e_receiver.E2EReceiver`; a reception cycle that passes without a frame is fed as
``check(None)``. Data are used only when ``check()`` says so (state VALID, status OK or OKSOMELOST) and the
values pass :mod:`hil.wire.plausibility`; everything else is counted and dropped, never fatal.

Safe states:

* plant: a channel whose last *used* command is more than ``command_timeout_s`` (30 ms, three ECU periods)
  old is de-energised (coil off, inlet valve open, the wheel follows the master) and flagged
  ``CommandTimeoutN``/``DeenergisedN``; it takes commands again as soon as the state machine passes one.
* ECU: when a control step finds the PlantPressures state machine INVALID, or when ``sensor_timeout_periods``
  (2) consecutive control periods brought no usable PlantPressures, it commands 0 mA (ValveMode Off) on every
  channel, enters state safe and raises EcuFaults bit 0 (timeout) or 1 (invalid); a wheel pressure that
  fails plausibility turns its own channel off and raises bit 2. It resumes, controllers reset, as soon as
  valid data return through the state machine. The ECU checks once per period, so with two periods the 0 mA
  command is on the bus at most three periods (30 ms) after the first missing sample. A sensor whose zero,
  learnt at standstill (:mod:`ecu.zero`), is out of bounds holds its channel off (every channel for the master
  sensor) and raises bit 5.
"""

from __future__ import annotations

import dataclasses
import os
import time
from collections import deque
from typing import Any

import can

from ecu.calibration import CalibrationTable, nominal
from hil.errors import CodecError, ConfigError
from hil.wire import e2e, plausibility
from hil.wire.codec import Codec
from hil.wire.e2e_receiver import E2EConfig, E2EReceiver, SmState, Status

__all__ = ["SOAK_IDS", "TABLE_FREE_CONTROLLERS", "Node", "clamp", "dbc_limits", "ecu_side_reception", "frame_channels",
           "make_table"]


TABLE_FREE_CONTROLLERS = frozenset({"smc", "pwm"})  #: controllers that take no calibration table


# ECU faults (EcuStatusA.EcuFaults)
FAULT_SENSOR_TIMEOUT = 1
FAULT_SENSOR_INVALID = 2
FAULT_IMPLAUSIBLE = 4
FAULT_COMMAND_LIMITED = 8
FAULT_DEMAND_LOST = 16
FAULT_SENSOR_ZERO = 32  #: a sensor's zero learnt at standstill was out of bounds (ecu.zero); its channel is off
FAULT_SENSOR_MODEL = 64  #: the model-based monitors (ecu.monitor) found a sensor stuck, biased or drifting
STATE_INIT, STATE_RUN, STATE_SAFE = 0, 1, 2


SOAK_IDS = {"plant": 0x7F0, "ecu": 0x7F1}
"""Test-only frame IDs of the soak sequence frames (not in the DBC; sent only when a node's ``soak`` is on)."""


_GOOD = (Status.OK, Status.OKSOMELOST)
_STATUS_STAT = {
    Status.REPEATED: "rx_repeated",
    Status.OKSOMELOST: "rx_some_lost",
    Status.WRONGSEQUENCE: "rx_wrong_sequence",
}


def clamp(v: float, lo: float, hi: float) -> float:
    return lo if v < lo else hi if v > hi else v


_give_way = getattr(os, "sched_yield", lambda: None)  #: let a ready thread of this priority on this CPU run

WAIT_POLL_S = 0.00025
"""How long :meth:`Node.wait_for_frame` polls the bus (yielding in between) before it blocks in the bus's
wait for the rest. Polled, the frame is taken as it comes: a vCPU that went idle in poll(2) wakes for it
0.1-0.2 ms later on these VMs (uplink p50 0.25-0.30 ms blocking, 0.13-0.17 ms polled; docs/performance.md).
The yield lets a thread at the same FIFO priority on this CPU run (the relay, the plant's loop), but not one
below it, such as a relay or a driver's thread without SCHED_FIFO, or the kernel's softirq thread: the bound
keeps what a poll can hold up to 0.25 ms, where the frame is due 0.1-0.3 ms after the deadline."""


def frame_channels(n: int, a: str, b: str) -> list[tuple[str, range]]:
    """The A frame carries channels 1-2, the B frame 3-4 (only when the plant has three or more)."""
    return [(name, range(first, min(first + 1, n) + 1)) for name, first in ((a, 1), (b, 3)) if first <= n]


def dbc_limits(codec: Codec, limits: plausibility.Limits) -> plausibility.Limits:
    """``limits`` with the ranges the DBC sets (the demand's, the coil-current command's) taken from ``codec``."""
    return dataclasses.replace(
        limits,
        ref_max=min(limits.ref_max, codec.signal_range_si("BrakePressureDemand", "PressureDemand1")[1]),
        i_max=min(limits.i_max, codec.signal_range_si("ValveCommandA", "CoilCurrentCmd1")[1]),
    )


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

    __slots__ = ("name", "frame_id", "receiver", "period", "grace", "next_due", "seen", "last_stamp")

    def __init__(self, name: str, frame_id: int, period: float, grace: float, config: E2EConfig | None,
                 length: int = e2e.FRAME_LENGTH) -> None:
        self.name = name
        self.frame_id = frame_id
        self.receiver = E2EReceiver(frame_id, config, length)
        self.period = period  #: length of a reception cycle [s]
        self.grace = grace  #: how late a frame may be before its cycle counts as empty [s]
        self.next_due: float | None = None
        self.seen = False
        self.last_stamp: float | None = None  #: timestamp of the newest frame taken [s since the epoch]


STALL_SLACK_S = 0.004
"""How much later than its own period a node may drain before it counts as stalled (scheduling jitter)."""


class Node:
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
        self._fd = frozenset(name for name in codec.message_names if codec.is_fd(name))  # sent as CAN FD
        self._brs = frozenset(name for name in self._fd if codec.brs(name))  # ... with the bit-rate switch
        self._rx: dict[int, _Rx] = {}
        for name, (period, grace) in consumed.items():
            if name in self._ids and codec.has_e2e(name):
                fid = self._ids[name]
                self._rx[fid] = _Rx(name, fid, period, grace, e2e_config,
                                    codec.database.get_message_by_name(name).length)
        self.events: deque[tuple[float, str, str, str]] = deque(maxlen=max_events)
        """(t [s], what, message or channel, detail) of everything unusual: E2E statuses other than OK,
        state-machine transitions, implausible values, unknown IDs, error frames, timeouts, resumptions."""
        self.limits: plausibility.Limits = plausibility.DEFAULT_LIMITS  #: subclasses set their own
        self.rx_timestamp = 0.0  #: bus timestamp of the frame being consumed [s since the epoch]
        self.soak = False
        #: frame ID -> callable(can.Message) for frames that bypass the E2E receivers (ISO-TP diagnostics)
        self.raw_handlers: dict[int, Any] = {}
        self._soak_seq = 0
        self.tx_ok = 0  # frames handed to the bus without error (soak frames excluded)
        #: real time only: after sending one of these frames, give the CPU up (``os.sched_yield``) so that a
        #: bus relay at this loop's priority on this CPU passes the frame on now, not at the end of the step
        self.hand_over: frozenset[str] = frozenset()
        self._prefetch_bus_error = False
        self.t = 0.0
        #: this node's own loop period [s] (the plant's tick, the ECU's period; subclasses set it). A call of
        #: :meth:`drain` later than this plus STALL_SLACK_S after the one before is a stall of this node.
        self.loop_period: float | None = None
        self._prev_close: float | None = None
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
            "own_stalls": 0,
            "rx_waits_in_vain": 0,
        }
        #: real time only: how long a node waits after its drain for its sender's frame of this tick (0: never;
        #: see :meth:`wait_for_frame`)
        self.fresh_wait_s = 0.0

    def cycle_of(self, name: str) -> float:
        """The DBC's cycle time of message ``name`` [s]; ConfigError if the DBC gives it none."""
        cycle = self.codec.cycle_time_s(name)
        if cycle is None:
            raise ConfigError(f"the DBC gives {name} no cycle time (GenMsgCycleTime); this node needs one")
        return cycle

    # -- sending

    def send(self, name: str, signals: dict[str, float], t_s: float) -> bool:
        """Encode and send one frame of ``name`` from SI values, saturated to the DBC's ranges
        (:meth:`hil.wire.codec.Codec.encode_si`); False (and counted) when encoding or the bus refused it."""
        counter = self._tx_counter.get(name, 0)
        try:
            data = self.codec.encode_si(name, signals, counter)
        except CodecError:
            self.stats["tx_encode_errors"] += 1
            return False
        self._tx_counter[name] = 0 if counter >= e2e.COUNTER_MAX else counter + 1
        fd = name in self._fd
        msg = can.Message(timestamp=self.epoch + t_s, arbitration_id=self._ids[name], data=data,
                          is_extended_id=False, check=False, is_fd=fd, bitrate_switch=name in self._brs)
        try:
            self.bus.send(msg)
        except can.CanError:
            self.stats["tx_errors"] += 1
            return False
        self.stats["tx"] += 1
        self.tx_ok += 1
        if name in self.hand_over:
            _give_way()
        return True

    def peer_waits_for(self) -> frozenset[str]:
        """The frames to hand over at once (:attr:`hand_over`): those the other side's step waits for."""
        return frozenset()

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
        """Use the values (SI) of a frame the state machine passed; False if they are implausible."""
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
        take = self._take
        while True:
            try:
                msg = recv(0.0)
            except can.CanError:
                self.stats["rx_bus_errors"] += 1
                self._prefetch_bus_error = False
                break
            if msg is None:
                break
            take(msg, t_s)
        if self._prefetch_bus_error:  # a bus error this period's prefetch met and the drain did not
            self._prefetch_bus_error = False
            self.stats["rx_bus_errors"] += 1
        self._close_cycles(t_s)

    def prefetch(self, t_s: float, wait_s: float) -> bool:
        """Real time, between steps: take the frames that are waiting, or the first to come within ``wait_s``
        of wall time, for the step at ``t_s`` (the loop's ``idle``, :class:`hil.run.rt.PeriodicLoop`). The
        frames and their order are those the step's :meth:`drain` would have taken; only the work moves ahead
        of the deadline, so the step that follows has less to do before its output. False when this node does
        not take frames ahead (the default) or its bus failed: the loop then sleeps as without it, and the
        step's drain counts the bus error."""
        if not self._prefetching(t_s):
            return False
        recv = self.bus.recv
        try:
            msg = recv(wait_s)
            while msg is not None:
                self._take(msg, t_s)
                msg = recv(0.0)
        except can.CanError:
            self._prefetch_bus_error = True  # counted once, by the step's drain (as if it had hit it there)
            return False
        return True

    def _prefetching(self, t_s: float) -> bool:
        """Whether :meth:`prefetch` may take frames now for the step at ``t_s`` (and get that step ready)."""
        return False

    def wait_for_frame(self, t_s: float, frame_id: int, stamped_after: float, wait_s: float) -> bool:
        """After :meth:`drain`: wait up to ``wait_s`` of wall time for a frame ``frame_id`` stamped at or after
        ``stamped_after`` [s since the epoch, the frames' timestamps], taking every frame that comes meanwhile as
        drain does. True when the newest such frame is in. For real-time loops only (it reads the clock): a
        node in phase with its sender's tick then controls on the sample of this tick, not on the one before,
        when the bus relays it a few hundred microseconds after the tick began."""
        rx = self._rx.get(frame_id)
        if rx is None:
            return False
        if rx.last_stamp is not None and rx.last_stamp >= stamped_after:
            return True
        now = time.perf_counter()
        deadline = now + wait_s
        poll_until = now + min(wait_s, WAIT_POLL_S)
        while True:
            now = time.perf_counter()
            left = deadline - now
            if left <= 0.0:
                break
            polling = now < poll_until
            try:
                msg = self.bus.recv(0.0 if polling else left)
            except can.CanError:
                self.stats["rx_bus_errors"] += 1
                break
            if msg is None:
                if not polling:
                    break
                _give_way()
                continue
            self._take(msg, t_s)
            if rx.last_stamp is not None and rx.last_stamp >= stamped_after:
                return True
        self.stats["rx_waits_in_vain"] += 1
        return False

    def _take(self, msg: can.Message, t_s: float) -> None:
        """One frame from the bus: classify it, pass it through its E2E receiver, hand usable ones to _consume."""
        stats = self.stats
        stats["rx"] += 1
        if msg.is_error_frame:
            stats["rx_error_frames"] += 1
            self.event(t_s, "ERROR_FRAME")
            return
        if msg.is_remote_frame or msg.is_extended_id:
            stats["rx_unknown"] += 1
            self.event(t_s, "UNKNOWN_ID", f"{msg.arbitration_id:#x}", "remote or extended frame")
            return
        rx = self._rx.get(msg.arbitration_id)
        if rx is None:
            handler = self.raw_handlers.get(msg.arbitration_id)
            if handler is not None:
                handler(msg)
                return
            if self.codec.name_of(msg.arbitration_id) is None:
                stats["rx_unknown"] += 1
                if msg.arbitration_id not in SOAK_IDS.values():
                    self.event(t_s, "UNKNOWN_ID", f"{msg.arbitration_id:#x}")
            else:
                stats["rx_ignored"] += 1  # a DBC message this node does not consume
            return
        data = bytes(msg.data)
        rx.seen = True
        rx.last_stamp = msg.timestamp  # it came (wait_for_frame waits for its arrival, used or not)
        receiver = rx.receiver
        before = receiver.state
        used = receiver.check(data)
        st = receiver.status
        if st is not Status.OK:
            if st is Status.ERROR:
                stats["rx_crc_errors" if len(data) == receiver.length else "rx_decode_errors"] += 1
            else:
                stats[_STATUS_STAT[st]] += 1
            self.event(t_s, st.value, rx.name)
        if receiver.state is not before:
            self.event(t_s, f"{before.value}->{receiver.state.value}", rx.name)
        if not used:
            if st in _GOOD:
                stats["rx_not_valid"] += 1
            return
        try:
            _, values = self.codec.decode_si(msg.arbitration_id, data)  # SI from here on
        except CodecError:  # cannot happen for an 8-byte frame of a known ID; counted if it does
            stats["rx_decode_errors"] += 1
            return
        self.rx_timestamp = msg.timestamp  # when the bus received it (sender's time in lockstep)
        if self._consume(rx.name, values, t_s):
            stats["rx_used"] += 1
        else:
            stats["rx_invalid"] += 1

    def _close_cycles(self, t_s: float) -> None:
        """Feed ``check(None)`` for every reception cycle that ended without a frame.

        Not for the cycles this node could not watch: after a stall of its own loop (a drain later than
        ``loop_period`` + STALL_SLACK_S after the last), the frames sent meanwhile may still be on their way in
        (a bus's reader thread, the socket), and counting those cycles as empty made a stalled plant's
        ValveCommandA receiver INVALID and timed its channels out with the ECU's commands on the bus. Each
        receiver that saw nothing gets one more cycle from now instead; frames really lost in the stall still
        show in the alive counters of the next ones (OKSOMELOST, WRONGSEQUENCE).
        """
        prev, self._prev_close = self._prev_close, t_s
        if prev is not None and self.loop_period is not None and t_s - prev > self.loop_period + STALL_SLACK_S:
            self.stats["own_stalls"] += 1
            self.event(t_s, "OWN_STALL", self.ROLE, f"{(t_s - prev) * 1e3:.1f} ms since the last drain")
            for rx in self._rx.values():
                if not rx.seen and rx.next_due is not None:
                    rx.next_due = max(rx.next_due, t_s + rx.period + rx.grace)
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

    def last_arrival(self, name: str) -> float | None:
        """Timestamp of the newest frame of consumed message ``name`` to arrive, whatever its E2E check said
        [s since the epoch]; None before the first."""
        for rx in self._rx.values():
            if rx.name == name:
                return rx.last_stamp
        raise KeyError(name)

    def receiver(self, name: str) -> E2EReceiver:
        """The E2E receiver of consumed message ``name``."""
        for rx in self._rx.values():
            if rx.name == name:
                return rx.receiver
        raise KeyError(name)

    def event_list(self) -> list[list[object]]:
        return [list(e) for e in self.events]
