"""The ECU node: drains its bus through the E2E receivers, tracks the demand it receives, runs one control law per
channel every 10 ms and sends ValveCommandA/B and EcuStatusA/B (frames and safe states: :mod:`hil.nodes.base`)."""

from __future__ import annotations

import math
from typing import Any

import can

from core.units import MPA
from ecu import ECU_PERIOD, SAFE_COMMAND, Command, make_controller
from ecu.calibration import CalibrationTable, nominal
from hil.errors import ConfigError
from hil.nodes.base import (
    FAULT_COMMAND_LIMITED,
    FAULT_DEMAND_LOST,
    FAULT_IMPLAUSIBLE,
    FAULT_SENSOR_INVALID,
    FAULT_SENSOR_TIMEOUT,
    STATE_INIT,
    STATE_RUN,
    STATE_SAFE,
    TABLE_FREE_CONTROLLERS,
    Node,
    clamp,
    dbc_limits,
    ecu_side_reception,
    frame_channels,
)
from hil.wire import plausibility
from hil.wire.codec import Codec
from hil.wire.e2e_receiver import E2EConfig, SmState

__all__ = ["EcuNode"]


class EcuNode(Node):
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
        #: the control period: ValveCommandA's cycle time in the DBC (10 ms, the paper's 100 Hz)
        self.period = codec.cycle_time_s("ValveCommandA") or ECU_PERIOD
        consumed = ecu_side_reception(codec, self.period, n, ("BrakePressureDemand", "BrakePressureDemandNext"))
        super().__init__(bus, codec, epoch, consumed, e2e_config)
        # what the ECU's frames can carry, from the DBC
        self._ref_max = codec.signal_range_si("EcuStatusA", "PressureRef1")[1]
        self._i_max = codec.signal_range_si("ValveCommandA", "CoilCurrentCmd1")[1]
        self.demand_period = self.cycle_of("BrakePressureDemand")  #: how far ahead BrakePressureDemandNext looks
        self.n = n
        self.limits = dbc_limits(codec, limits)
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
                tables = [*table] * (n if len(table) == 1 else 1)
                self.table_source = table_source or "given"
        self.tables = tables
        self.controller = controller
        self.ctrls = [
            make_controller(controller, period=self.period, **kw, **({} if t is None else {"table": t}))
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
            pm = v["MasterPressure"]
            problem = plausibility.master_problem(pm, self.limits)
            if problem is not None:
                self.event(t_s, "IMPLAUSIBLE", name, problem)
                return False
            any_ok = False
            for ch in range(self.n):
                pw = v[f"WheelPressure{ch + 1}"]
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
                d = v[f"{prefix}{ch + 1}"]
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
            self.refs = [clamp(self.demand[ch] + f * (self.demand_next[ch] - self.demand[ch]), 0.0,
                                self._ref_max) for ch in range(self.n)]
            rates = [(self.demand_next[ch] - self.demand[ch]) / self.demand_period for ch in range(self.n)]
        else:
            self.refs = [clamp(self.demand[ch], 0.0, self._ref_max) for ch in range(self.n)]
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
        if not -0.001 <= age <= 3.0 * self.demand_period:
            self.stats["demand_age_implausible"] = self.stats.get("demand_age_implausible", 0) + 1
            return 0.5
        return clamp((age - 0.5 * self.demand_period) / self.demand_period, 0.0, 1.0)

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
        for name, channels in frame_channels(self.n, "ValveCommandA", "ValveCommandB"):
            sig: dict[str, float] = {}
            for ch in channels:
                c = self.commands[ch - 1]
                if not (0.0 <= c.current <= self._i_max and 0.0 <= c.duty <= 1.0):
                    limited = True  # sent saturated to what the frame carries (Node.send); NaN as 0
                mode = int(c.mode) if int(c.mode) in (0, 1, 2) else 0
                sig[f"CoilCurrentCmd{ch}"] = c.current if math.isfinite(c.current) else 0.0
                sig[f"ValveMode{ch}"] = mode
                sig[f"PwmDuty{ch}"] = c.duty if math.isfinite(c.duty) else 0.0
            self.send(name, sig, t_s)
        if limited:
            self.faults |= FAULT_COMMAND_LIMITED
        refs = self.refs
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


