"""The ECU node: drains its bus through the E2E receivers, tracks the demand it receives, runs one control law per
channel every 10 ms and sends ValveCommandA/B and EcuStatusA/B (frames and safe states: :mod:`hil.nodes.base`)."""

from __future__ import annotations

import math
from collections import deque
from typing import Any

import can

from core.units import MPA
from ecu import ECU_PERIOD, SAFE_COMMAND, Command, controller_defaults, controller_input_window, make_controller
from ecu.calibration import CalibrationTable, nominal
from ecu.monitor import MonitorParams, SensorMonitor, coil_current
from ecu.zero import LEARNT, ZeroLearner
from hil.errors import ConfigError
from hil.nodes.base import (
    FAULT_COMMAND_LIMITED,
    FAULT_DEMAND_LOST,
    FAULT_IMPLAUSIBLE,
    FAULT_SENSOR_INVALID,
    FAULT_SENSOR_MODEL,
    FAULT_SENSOR_TIMEOUT,
    FAULT_SENSOR_ZERO,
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
from hil.nodes.fit import default_fit_frames, line_at_newest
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
    when it is valid again).

    Sensor zeros: while the rig holds its standstill (RigState wait, every demand zero) the ECU stays in
    init, valves off, until it has learnt each pressure sensor's zero from ``zero_window_s`` of PlantPressures
    (:class:`ecu.zero.ZeroLearner`); then it runs (a law may then energise a coil below its opening current,
    e.g. smc-lpd's 86 mA at zero drop, which moves no pressure); every reading it uses afterwards has its
    sensor's zero removed. A zero out of bounds is refused: that sensor's channel (every channel, for the
    master sensor) stays off and EcuFaults bit 5 is raised. A standstill that ends before the window is full
    leaves the zeros at 0 (reported as ``not learnt``); ``zero_window_s`` 0 turns learning off.

    The laws' pressures: a straight line fitted to the newest ``fit_frames`` readings, evaluated at the newest
    frame's time. A period brings ten frames and the law runs once; the fit averages the sensor noise down (to
    about 0.6 of one reading's) without the lag a mean would add on a ramp. The default is the law's own
    ``input_window_s`` (one period for smc-lpd and smc-lpd-adaptive, none for the others) when the frames
    carry the sensors' resolution (CAN FD DBC), else the newest reading alone (``fit_frames`` 1). :attr:`pw`
    stays the newest reading (less its zero): what the ECU measured, for the run's metrics.

    ``tables``: one calibration table for every channel, or one per channel (from ``hil calibrate``); without
    one the packaged nominal table is used and :attr:`table_source` says so.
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
        zero_window_s: float = 0.2,
        fit_frames: int | None = None,
        monitor: MonitorParams | None | bool = True,
        diagnostics: bool = True,
    ) -> None:
        n = int(channels)
        if not 1 <= n <= 4:
            raise ConfigError(f"the ECU has 1..4 channels (the DBC carries four), not {channels}; e.g. --channels 3")
        if sensor_timeout_periods < 1 or resume_periods < 1:
            raise ConfigError("sensor_timeout_periods and resume_periods must be at least 1")
        #: the control period: ValveCommandA's cycle time in the DBC (10 ms, the paper's 100 Hz)
        self.period = codec.cycle_time_s("ValveCommandA") or ECU_PERIOD
        self.loop_period = self.period
        consumed = ecu_side_reception(codec, self.period, n, ("BrakePressureDemand", "BrakePressureDemandNext"))
        super().__init__(bus, codec, epoch, consumed, e2e_config)
        # what the ECU's frames can carry, from the DBC
        self._ref_max = codec.signal_range_si("EcuStatusA", "PressureRef1")[1]
        self._i_max = codec.signal_range_si("ValveCommandA", "CoilCurrentCmd1")[1]
        self.demand_period = self.cycle_of("BrakePressureDemand")  #: how far ahead BrakePressureDemandNext looks
        self.n = n
        self.limits = dbc_limits(codec, limits)
        kw: dict[str, Any] = dict(params or {})
        if "reading_lsb_MPa" in controller_defaults(controller) and "reading_lsb_MPa" not in kw:
            # the law's anti-windup must know how coarse its wheel readings are (ecu.smc._SmcBase._stuck)
            kw["reading_lsb_MPa"] = codec.signal_resolution_si("PlantPressures", "WheelPressure1") / MPA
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
        self._mean_sums: list[float] | None = None  # per-period sums of each wheel's readings (laws_changed)
        self._mean_counts, self._mean_last = [0] * n, [None] * n  # type: list[int], list[float | None]
        self.laws_changed()
        choices = (
            codec.database.get_message_by_name("EcuStatusA").get_signal_by_name("ActiveController").choices
        )
        labels = {str(label): int(raw) for raw, label in (choices or {}).items()}
        self.controller_raw = labels.get(controller, 0)
        self.sensor_timeout_periods = sensor_timeout_periods
        self.resume_periods = resume_periods
        if not (math.isfinite(zero_window_s) and 0.0 <= zero_window_s <= 10.0):
            raise ConfigError(f"zero_window_s {zero_window_s}: give 0 (no zero learning) to 10 seconds")
        pp_period = self.cycle_of("PlantPressures")
        #: each pressure sensor's zero (index 0 master, 1.. wheels), learnt at the rig's standstill
        self.zero = ZeroLearner(1 + n, int(round(zero_window_s / pp_period)))
        self._zero_bad = [False] * n  # channels held off because a sensor zero was refused
        if fit_frames is None:
            fit_frames = default_fit_frames(codec, controller_input_window(controller), pp_period)
        if not 1 <= int(fit_frames) <= 50:
            raise ConfigError(f"fit_frames {fit_frames}: give 1 (the newest reading) to 50 frames")
        self.fit_frames = int(fit_frames)
        self._wheel_keys = tuple(f"WheelPressure{ch + 1}" for ch in range(n))  # the 1 kHz frame's keys, once
        self._command_keys = [(name, [(ch, f"CoilCurrentCmd{ch}", f"ValveMode{ch}", f"PwmDuty{ch}") for ch in chans])
                              for name, chans in frame_channels(n, "ValveCommandA", "ValveCommandB")]
        self._demand_keys = {m: tuple(f"{prefix}{ch + 1}" for ch in range(n)) for m, prefix in (
            ("BrakePressureDemand", "PressureDemand"), ("BrakePressureDemandNext", "PressureDemandNext"))}
        self._pp_period = pp_period
        # the newest readings (bus time, [pm, pw1..]) the laws' pressures are fitted to
        self._recent: deque[tuple[float, list[float]]] = deque(maxlen=self.fit_frames)
        pp_msg = codec.database.get_message_by_name("PlantPressures")
        quantum = [pp_msg.get_signal_by_name(sig).scale * MPA
                   for sig in ("MasterPressure", *(f"WheelPressure{ch + 1}" for ch in range(n)))]
        #: the model-based sensor monitors (ecu.monitor); None when turned off
        self.monitor = None if monitor is False else SensorMonitor(
            n, tables, self.period, None if monitor is True else monitor, frame_quantum_Pa=quantum,
            frame_period=self.cycle_of("PlantPressures"))
        self._diag_bad = [False] * n  # channels held off for a sensor fault the monitors found (latched)
        self._pp = self.receiver("PlantPressures")
        self._dem_rx = self.receiver("BrakePressureDemand")
        self.pm = 0.0
        self.pw = [0.0] * 4  #: wheel pressures as the laws use them: decoded, less the learnt zero [Pa]
        self.pw_frame = [0.0] * 4  #: wheel pressures as decoded from the frame [Pa]
        self.temperature = 20.0
        self._fresh = False
        self._open_for: float | None = None  #: the step whose frames prefetch has begun to take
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
                          plant_timeouts_reported=0, demand_safe_entries=0, sensor_faults=0)
        self._was_run = False
        self.coil_current = [math.nan] * 4  #: coil currents the plant reports (PlantStatusA/B) [A]
        self.master_bad_now = False  # a frame of this period had an implausible master pressure
        self.diag = None
        if diagnostics and "DiagRequest" in codec.message_names:
            from hil.nodes.diag import EcuDiagnostics

            self.diag = EcuDiagnostics(self)

    def _consume(self, name: str, v: dict[str, float], t_s: float) -> bool:
        if name == "PlantPressures":
            zero = self.zero
            pm_raw = v["MasterPressure"]
            raw_wheels = [v[key] for key in self._wheel_keys]
            if zero.active and self._standstill():
                zero.feed([pm_raw, *raw_wheels])
                if zero.state == LEARNT:
                    self._zero_learnt(t_s)
            pm = zero.correct(0, pm_raw)
            problem = plausibility.master_problem(pm, self.limits)
            if problem is not None:
                self.event(t_s, "IMPLAUSIBLE", name, problem)
                self.master_bad_now = True
                return False
            any_ok = False
            corrected = []
            for ch in range(self.n):
                raw = raw_wheels[ch]
                pw = zero.correct(ch + 1, raw)
                corrected.append(pw)
                problem = plausibility.pressure_problem(pm, pw, self.limits)
                if problem is None:
                    self.pw[ch] = pw
                    self.pw_frame[ch] = raw
                    any_ok = True
                    if self._mean_sums is not None:
                        self._mean_sums[ch] += pw
                        self._mean_counts[ch] += 1
                else:
                    if not self._ch_bad_now[ch]:
                        self.event(t_s, "IMPLAUSIBLE", f"channel {ch + 1}", problem)
                    self._ch_bad_now[ch] = True
                    self.stats["implausible_values"] += 1
            self.pm = pm
            self._fresh = True
            if self.monitor is not None:
                still = self._demand_seen and self.rig_state == 0 and not any(self.demand[: self.n])
                self.monitor.feed(self.rx_timestamp, pm, corrected, still, [pm_raw, *raw_wheels])
            if self.fit_frames > 1:
                self._recent.append((self.rx_timestamp, [pm, *self.pw[: self.n]]))
            return any_ok
        if name in ("BrakePressureDemand", "BrakePressureDemandNext"):
            values = []
            for key in self._demand_keys[name]:
                d = v[key]
                if not (math.isfinite(d) and 0.0 <= d <= self.limits.ref_max):
                    self.event(t_s, "IMPLAUSIBLE", name, f"{key} {d / MPA!r} MPa")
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
            if ch <= self.n and f"CoilCurrent{ch}" in v:
                self.coil_current[ch - 1] = v[f"CoilCurrent{ch}"]
            key = f"CommandTimeout{ch}"
            if ch <= self.n and key in v:
                flag = int(v[key])
                if flag and not self.plant_flags.get(key, 0) and self.state != STATE_INIT:
                    self.stats["plant_timeouts_reported"] += 1
                self.plant_flags[key] = flag
        return True

    def _standstill(self) -> bool:
        """The rig holds its standstill (the newest demand says wait, every demand zero) and the valves are off."""
        return (self.state == STATE_INIT and self._demand_seen and self.rig_state == 0
                and not any(self.demand[: self.n]))

    def _zero_learnt(self, t_s: float) -> None:
        z = self.zero
        offs = ", ".join(f"{name} {o / 1e3:+.2f} kPa" for name, o in
                         zip(["master", *(f"wheel {ch + 1}" for ch in range(self.n))], z.offsets))
        self.event(t_s, "ZERO_LEARNT", "ecu", f"{z.samples} samples at standstill: {offs}")
        for j, bad in enumerate(z.refused):
            if not bad:
                continue
            channels = range(self.n) if j == 0 else [j - 1]
            for ch in channels:
                self._zero_bad[ch] = True
            which = "master sensor (every channel)" if j == 0 else f"wheel sensor {j}"
            self.event(t_s, "ZERO_REFUSED", which,
                       f"zero out of +-{z.limit / 1e6:g} MPa: sensor faulty, channel held off")

    def peer_waits_for(self) -> frozenset[str]:
        return frozenset({self._command_keys[-1][0]})  # the period's last command frame: the plant's next tick

    def _open_period(self) -> None:
        """The period's own state, reset before its first frame is taken (by prefetch or the step's drain)."""
        self.master_bad_now = False
        self._fresh = self._demand_fresh = self._next_fresh = False
        self._ch_bad_now = [False] * self.n
        if self._mean_sums is not None:  # this period's sums of each wheel's readings
            self._mean_sums, self._mean_counts = [0.0] * self.n, [0] * self.n

    def _prefetching(self, t_s: float) -> bool:
        if self.diag is not None and self.diag.calibration is not None:
            return False  # the calibration routine has the valves and its own frames (hil.nodes.diag)
        if self._open_for != t_s:
            self._open_period()
            self._open_for = t_s
        return True

    def step(self, t_s: float) -> None:
        """One control period at ``t_s`` seconds of this node's time (only events and timeouts use it)."""
        self.t = t_s
        if self.diag is not None and self.diag.calibration is not None:
            self.diag.run_calibration(t_s)  # the calibration routine has the valves (hil.nodes.diag)
            self.diag.step(t_s)
            self.steps += 1
            return
        if self._open_for is None:
            self._open_period()
        self._open_for = None
        self.drain(t_s)
        if self.fresh_wait_s > 0.0:  # real time: this tick's PlantPressures may still be on its way (Node)
            self.wait_for_frame(t_s, self._pp.frame_id, self.epoch + t_s - 0.5 * self._pp_period, self.fresh_wait_s)
        self._empty_periods = 0 if self._fresh else self._empty_periods + 1
        self._demand_empty_periods = 0 if self._demand_fresh else self._demand_empty_periods + 1
        faults = 0
        demand_ok = self._dem_rx.state is SmState.VALID and self._demand_seen
        if self.zero.active and self._demand_seen and not self._standstill():
            self.zero.stop("the rig's standstill ended")
            self.event(t_s, "ZERO_NOT_LEARNT", "ecu", self.zero.why)
        if self.state == STATE_INIT and self._fresh and self._pp.state is SmState.VALID and demand_ok \
                and self._demand_fresh and not self.zero.active:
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
                self._recent.clear()  # the fit must not draw a line across the gap
                if self.monitor is not None:
                    self.monitor.forget_history()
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
                self._recent.clear()
                if self.monitor is not None:
                    self.monitor.forget_history()
                for c in self.ctrls:
                    c.reset()
                self.event(t_s, "RESUME", "ecu", "valid PlantPressures and demand again")
        self._update_channels(t_s)
        self._monitor(t_s)
        # The reference: the demand half a demand period ahead, between PressureDemand and PressureDemandNext (both
        # fresh this period) by the frame's age (_look_ahead_fraction), its rate the step between them; measured in
        # lockstep it halves the ramp bias of either end (docs/hil.md). Else the demand now; the law finds the rate.
        look_ahead = self._next_fresh and self._demand_fresh
        rates: list[float | None] = [None] * self.n
        if look_ahead:
            f = self._look_ahead_fraction(t_s)
            self.refs = [clamp(self.demand[ch] + f * (self.demand_next[ch] - self.demand[ch]), 0.0,
                                self._ref_max) for ch in range(self.n)]
            rates = [(self.demand_next[ch] - self.demand[ch]) / self.demand_period for ch in range(self.n)]
        else:
            self.refs = [clamp(self.demand[ch], 0.0, self._ref_max) for ch in range(self.n)]
        pm_law, pw_law = self._law_pressures()
        commands: list[Command] = []
        for ch in range(self.n):
            cmd = SAFE_COMMAND
            if self.state == STATE_RUN and not self._ch_off[ch] and not self._zero_bad[ch] \
                    and not self._diag_bad[ch]:
                try:
                    meas = plausibility.measurement(pm_law, pw_law[ch], self.refs[ch], self.temperature,
                                                    self.limits, pw_ref_rate=rates[ch], pw_mean=self._pw_mean(ch))
                except plausibility.PlausibilityError as err:
                    self.event(t_s, "IMPLAUSIBLE", f"channel {ch + 1}", str(err))
                    self.stats["implausible_values"] += 1
                    faults |= FAULT_IMPLAUSIBLE
                else:
                    cmd = self.ctrls[ch].step(meas)
            commands.append(cmd)
        if any(self._ch_off) and self.state == STATE_RUN:
            faults |= FAULT_IMPLAUSIBLE
        if any(self._zero_bad):
            faults |= FAULT_SENSOR_ZERO
        if any(self._diag_bad):
            faults |= FAULT_SENSOR_MODEL
        self.commands = commands
        self.faults = faults
        self._send_frames(t_s)
        self.faults_seen |= self.faults
        self.send_soak(t_s)
        if self.diag is not None:
            self.diag.step(t_s)
        self.steps += 1

    # -- what the diagnostics (hil.nodes.diag) read and change

    def _fresh_for_diag(self) -> bool:
        """The range checks ran this period: PlantPressures came and the ECU is past init."""
        return self._fresh and self.state != STATE_INIT

    def channel_bad_now(self, ch: int) -> bool:
        return self._ch_bad_now[ch]

    def forget_fault(self, t_s: float, kind: str, sensor: int) -> None:
        """After a ClearDiagnosticInformation of one monitor finding (``kind``, ``sensor``): the channels it held
        off, and no other finding holds, are given back; the monitors test it again (and find it if still there)."""
        mon = self.monitor
        if mon is None or (kind, sensor) not in mon.found:
            return
        mon.forget(kind, sensor)
        held = {s for _, s in mon.found}
        for ch in range(self.n):
            if self._diag_bad[ch] and 0 not in held and ch + 1 not in held:
                self._diag_bad[ch] = False
                self.ctrls[ch].reset()
                self.event(t_s, "CHANNEL_ON", f"channel {ch + 1}", f"{kind} of sensor {sensor} cleared by a tester")
        mon.forget_history()

    def power_on_reset(self, t_s: float, why: str) -> None:
        """Start again as at power-on (ECUReset, the end of the calibration routine): state init, laws and
        monitors reset, the channels held off for sensor faults given back. Kept, as in a production ECU's
        non-volatile memory: the learnt sensor zeros, the DTCs and freeze frames, the tables."""
        self.state = STATE_INIT
        self._was_run = False
        self._recent.clear()
        self._ch_off = [False] * self.n
        self._ch_good_periods = [0] * self.n
        self._diag_bad = [False] * self.n
        self.commands = [SAFE_COMMAND] * self.n
        if self.monitor is not None:
            self.monitor.found.clear()
            self.monitor.forget_history()
        for c in self.ctrls:
            c.reset()
        self.event(t_s, "RESET", "ecu", why)

    def _monitor(self, t_s: float) -> None:
        """The model-based sensor monitors over the period just past (ecu.monitor): a sensor fault they find holds
        its channel off (every channel, for the master sensor) until a reset or a clear."""
        mon = self.monitor
        if mon is None:
            return
        currents: list[float | None] = []
        active: list[bool] = []
        for ch in range(self.n):
            c = self.commands[ch]
            # the current the coil carries: the driver applies the voltage that drives the command through the
            # coil's resistance at 20 degC, so at another temperature the copper's resistance moves it
            applied = coil_current(c.current, self.temperature)
            currents.append(0.0 if int(c.mode) == 0 else applied if int(c.mode) == 1 else None)
            # a valve the plant de-energised for a command timeout does not carry the current the ECU commanded
            active.append(self.state == STATE_RUN and self._was_run and not self._ch_off[ch]
                          and not self._zero_bad[ch] and not self._diag_bad[ch]
                          and not self.plant_flags.get(f"CommandTimeout{ch + 1}", 0))
        self._was_run = self.state == STATE_RUN
        for f in mon.step(t_s, currents, active):
            channels = range(self.n) if f.sensor == 0 else [f.sensor - 1]
            for ch in channels:
                self._diag_bad[ch] = True
            which = "master sensor" if f.sensor == 0 else f"wheel sensor {f.sensor}"
            self.stats["sensor_faults"] += 1
            self.event(t_s, "SENSOR_FAULT", which, f"{f.kind} ({f.monitor} monitor): {f.detail}; "
                       + ("every channel" if f.sensor == 0 else f"channel {f.sensor}") + " held off")

    def laws_changed(self) -> None:
        """Sum each period's wheel readings (the laws' pw_mean) while a law reads them coarse (built, set_gain)."""
        coarse = any(getattr(c, "_coarse", False) for c in self.ctrls)
        if coarse != (self._mean_sums is not None):  # no mean from before the change is handed on
            self._mean_sums, self._mean_counts = ([0.0] * self.n if coarse else None), [0] * self.n
            self._mean_last = [None] * self.n

    def _pw_mean(self, ch: int) -> float | None:
        """Channel ``ch``'s mean wheel reading this period, for a law that asks (else None); without any, the last."""
        if self._mean_sums is not None and self._mean_counts[ch]:
            self._mean_last[ch] = self._mean_sums[ch] / self._mean_counts[ch]
        return self._mean_last[ch]

    def _law_pressures(self) -> tuple[float, list[float]]:
        """The pressures the laws get [Pa]: the newest readings, or with ``fit_frames`` > 1 a straight line
        through the newest ``fit_frames`` readings at the newest one's time (:func:`hil.nodes.fit.line_at_newest`)."""
        fitted = None
        if self.fit_frames > 1:
            fitted = line_at_newest(self._recent, (self.fit_frames + 1) * self._pp_period)
        if fitted is None:
            return self.pm, list(self.pw[: self.n])
        return fitted[0], fitted[1:]

    def _look_ahead_fraction(self, t_s: float) -> float:
        """How far from PressureDemand towards PressureDemandNext this period's reference lies (0..1).

        The reference is the demand half a demand period before now: the frame's age (this step's time minus the
        demand frame's bus timestamp) less half a period, over the period. The rig's and the ECU's phases are
        unrelated, so the age is anywhere in 0..10 ms, and a fixed fraction would jump between two frames whenever
        the phase sits near a frame boundary. An implausible age (another clock, e.g. an adapter's) gives the midpoint.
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
        for name, keys in self._command_keys:
            sig: dict[str, float] = {}
            for ch, k_current, k_mode, k_duty in keys:
                c = self.commands[ch - 1]
                if not (0.0 <= c.current <= self._i_max and 0.0 <= c.duty <= 1.0):
                    limited = True  # sent saturated to what the frame carries (Node.send); NaN as 0
                mode = int(c.mode)
                sig[k_current] = c.current if math.isfinite(c.current) else 0.0
                sig[k_mode] = mode if mode in (0, 1, 2) else 0
                sig[k_duty] = c.duty if math.isfinite(c.duty) else 0.0
            self.send(name, sig, t_s)
        if limited:
            self.faults |= FAULT_COMMAND_LIMITED
        refs = self.refs
        status: dict[str, float] = {
            "ActiveController": self.controller_raw,
            "EcuFaults": self.faults & 0x7F,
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
                "sensor_timeout_periods": self.sensor_timeout_periods, "sensor_zero": self.zero.report(),
                "monitor": None if self.monitor is None else self.monitor.report(),
                "diagnostics": None if self.diag is None else self.diag.report()}


