"""`hil calibrate`: the calibration of eq (21) (the paper's Figs 7 and 14) run through CAN.

It is the ECU on the bus (no other ECU may run) against whatever plant is there, emulated (``hil plant
--scenario calibration``) or a real valve rig. Every 10 ms :class:`CalibrateNode` sends ValveCommandA (and B
with three or more channels): mode Current at the current of the step being held, on every channel, and
EcuStatusA(/B): controller none, state run, references 0. EcuStatusA is what starts the rig's scenario clock
(``--start ecu``); the calibration scenario holds the master at 0 for 1 s, ramps it to 4 MPa by 1.4 s and
keeps it there. The procedure, from PlantPressures only:

1. From the first period the highest current of the sweep is on every coil (the master is still at 0, so every
   valve is closed against the coming master pressure).
2. Wait until MasterPressure is steady: its 1 kHz samples of the last 0.3 s lie within 0.05 MPa and above
   1 MPa. The wheel pressures have risen meanwhile to the master minus the drop the current holds.
3. For each current, highest to lowest (an inlet valve can only *raise* the wheel pressure while pm > pw, so the
   sweep descends): ramp the command to it over ``ramp_s`` (0.2 s), then hold it until every channel's wheel
   pressure is steady (the means of three consecutive 0.1 s blocks of its samples lie within 2 kPa) and at
   least ``min_hold_s`` (0.4 s), or at most ``max_hold_s`` (2.5 s), whichever first; record whether it
   settled. The point's drop is the mean of MasterPressure - WheelPressureN over the last 0.2 s.
4. Points whose drop is not inside 0.1 MPa .. pm - 0.1 MPa (a valve wide open, or a wheel still at 0) say
   nothing about eq (21): they are listed as excluded, not fitted. Each channel's line
   ``i = slope * dp + offset`` is fitted with :meth:`ecu.calibration.CalibrationTable.fit`.
5. The command goes to 0 mA, mode Off, for a few periods, and the table file is written
   (:func:`hil.tables.save_table`), only now and only whole: an abort (Ctrl-C, SIGTERM, PlantPressures that
   never come, stop or turn INVALID, a channel the plant de-energises, another ECU on the bus) writes nothing.

Why a ramp between steps rather than a step: after a step down of 20 mA the valve opens wide for a moment and
the wheel overshoots the new equilibrium by 0.1-0.25 MPa; the inlet valve cannot take it back, so a stepped
sweep reads drops that are too small (on the emulated valves: slope -2.7..-3.0 %, offset +7 mA against eq
(21)). Ramped over 0.1 s or more, the wheel follows quasi-statically (within 2.4 kPa of eq (21)).

Like the rest of the ECU side this module knows nothing of the plant: it never imports :mod:`plant`,
:mod:`hil.scenarios` or :mod:`hil.nodes.rig`.
"""

from __future__ import annotations

import math
import os
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can
import numpy as np

from core.units import MA, MPA
from ecu.calibration import CalibrationTable, line_problem
from hil.errors import BusError, ConfigError, HilError
from hil.nodes.base import (
    FAULT_SENSOR_INVALID,
    FAULT_SENSOR_TIMEOUT,
    STATE_RUN,
    STATE_SAFE,
    Node,
    dbc_limits,
    ecu_side_reception,
    frame_channels,
)
from hil.wire import plausibility
from hil.wire.codec import Codec
from hil.wire.e2e_receiver import E2EConfig, SmState

__all__ = ["CalibrateNode", "CalibrationAborted", "DEFAULT_CURRENTS_MA", "SweepPoint", "check_settings",
           "fit_channels", "write_table"]

# --currents are checked before any DBC is loaded, against the packaged DBC's CoilCurrentCmdN range; the
# node itself clamps to the range of the DBC it runs with (Codec.signal_range)
_I_MAX_MA = 1638.3

#: The default sweep [mA], highest first. On the emulated valves at a 4 MPa master the drops are valve 1
#: 3.32..0.56 MPa, valve 2 (1.688 mm sphere) 2.94..0.50 MPa, valve 3 (Ki 14.8 N/A) 3.83..0.80 MPa: all inside
#: 0.1 .. pm - 0.1 MPa, seven points each.
DEFAULT_CURRENTS_MA: tuple[float, ...] = (230.0, 210.0, 190.0, 170.0, 150.0, 130.0, 110.0)

_MODE_OFF, _MODE_CURRENT = 0, 1


class CalibrationAborted(HilError):
    """The sweep stopped before its end (interrupted, or the plant's data went missing): nothing written."""


@dataclass
class SweepPoint:
    """One held current: what every channel read at its end."""

    current_mA: float
    hold_s: float  #: time held at the current, the ramp to it not included
    settled: list[bool]  #: per channel: did the wheel pressure settle before the maximum hold?
    drop_MPa: list[float]  #: per channel: mean MasterPressure - WheelPressureN over the averaging window
    master_MPa: float  #: mean MasterPressure over the same window
    wheel_MPa: list[float]

    def as_dict(self) -> dict[str, Any]:
        return {"current_mA": self.current_mA, "hold_s": round(self.hold_s, 3), "settled": self.settled,
                "drop_MPa": [round(d, 6) for d in self.drop_MPa], "master_MPa": round(self.master_MPa, 6),
                "wheel_MPa": [round(w, 6) for w in self.wheel_MPa]}


@dataclass
class _Period:
    """Sums of the PlantPressures samples one ECU period brought (1 kHz: about ten)."""

    n: int = 0
    pm_sum: float = 0.0
    pm_min: float = math.inf
    pm_max: float = -math.inf
    pw_sum: list[float] = field(default_factory=list)


class CalibrateNode(Node):
    """The calibrating ECU on the bus. Call :meth:`step` once per ECU period (10 ms); it returns False when
    the sweep is over (or aborted: then :attr:`error` holds why) and the final off commands have been sent.

    Times are the node's own (``t_s`` of :meth:`step`); ``currents_mA`` are swept in descending order.
    ``progress``: called with one line of text at each stage and point (``hil calibrate`` prints them).
    """

    ROLE = "ecu"
    STOP_PERIODS = 5  #: periods of 0 mA / mode Off sent at the end
    MASTER_WINDOW_S = 0.3
    MASTER_BAND = 0.05e6  #: MasterPressure samples over MASTER_WINDOW_S within this [Pa]: steady
    MASTER_MIN = 1.0e6  #: ... and above this [Pa]
    SETTLE_BLOCK_S = 0.1  #: wheel pressure steady: three consecutive block means within SETTLE_BAND
    SETTLE_BAND = 2.0e3  #: [Pa]
    AVERAGE_S = 0.2  #: the point's drop: mean over this last part of the hold
    DROP_MARGIN = 0.1e6  #: a usable drop lies in DROP_MARGIN .. pm - DROP_MARGIN [Pa]

    def __init__(
        self,
        bus: can.BusABC,
        codec: Codec,
        channels: int,
        currents_mA: Sequence[float] = DEFAULT_CURRENTS_MA,
        *,
        min_hold_s: float = 0.4,
        max_hold_s: float = 2.5,
        ramp_s: float = 0.2,
        data_timeout_s: float = 10.0,
        master_timeout_s: float = 30.0,
        loss_periods: int = 5,
        epoch: float = 0.0,
        e2e_config: E2EConfig | None = None,
        limits: plausibility.Limits = plausibility.DEFAULT_LIMITS,
        progress: Callable[[str], None] | None = None,
    ) -> None:
        n, cur = check_settings(channels, currents_mA, min_hold_s, max_hold_s, ramp_s, data_timeout_s,
                                master_timeout_s)
        # an ECU's own frames (ValveCommandA, EcuStatusA) are consumed only to notice a second ECU on the bus
        #: the node's period: ValveCommandA's cycle time in the DBC, as the ECU it stands in for
        self.period = codec.cycle_time_s("ValveCommandA") or 0.01
        consumed = ecu_side_reception(codec, self.period, n, ("ValveCommandA", "EcuStatusA"))
        super().__init__(bus, codec, epoch, consumed, e2e_config)
        self.n = n
        self.currents_mA = cur
        self.min_hold_s = float(min_hold_s)
        self.max_hold_s = float(max_hold_s)
        self.ramp_s = float(ramp_s)
        self.data_timeout_s = float(data_timeout_s)
        self.master_timeout_s = float(master_timeout_s)
        self.loss_periods = int(loss_periods)
        self.limits = dbc_limits(codec, limits)
        self.progress = progress
        self._pp = self.receiver("PlantPressures")
        self.phase = "wait_data"  #: wait_data, wait_master, ramp, hold, stop, done
        self.error: HilError | None = None
        self.points: list[SweepPoint] = []
        self.temperatures: list[float] = []
        self.command_mA = cur[0]
        self.mode = _MODE_CURRENT
        self.state = STATE_RUN
        self.faults = 0
        self._period = self._new_period()
        self._history: deque[tuple[float, _Period]] = deque(maxlen=int(round(max(2.0, max_hold_s + 1.0)
                                                                               / self.period)))
        self._t0: float | None = None
        self._t_data: float | None = None
        self._empty = 0
        self._index = 0  # point being ramped to / held
        self._ramp_from = cur[0]
        self._ramp_k = 0
        self._ramp_n = max(1, int(round(self.ramp_s / self.period))) if self.ramp_s > 0 else 0
        self._hold_k = 0
        self._stop_k = 0
        self._armed = [False] * n  # channel seen energised (Deenergised 0) in PlantStatus
        self.steps = 0
        self.stats.update(foreign_ecu_frames=0, implausible_values=0)

    # -- reception

    def _new_period(self) -> _Period:
        return _Period(pw_sum=[0.0] * self.n)

    def _consume(self, name: str, v: dict[str, float], t_s: float) -> bool:
        if name == "PlantPressures":
            pm = v["MasterPressure"]
            pws = [v[f"WheelPressure{ch + 1}"] for ch in range(self.n)]
            for pw in pws:
                problem = plausibility.pressure_problem(pm, pw, self.limits)
                if problem is not None:
                    self.event(t_s, "IMPLAUSIBLE", "PlantPressures", problem)
                    self.stats["implausible_values"] += 1
                    return False
            p = self._period
            p.n += 1
            p.pm_sum += pm
            p.pm_min = min(p.pm_min, pm)
            p.pm_max = max(p.pm_max, pm)
            for ch, pw in enumerate(pws):
                p.pw_sum[ch] += pw
            return True
        if name == "AmbientTemperature":
            t_c = self._temperature(v, t_s)
            if t_c is None:
                return False
            self.temperatures.append(t_c)
            return True
        if name in ("PlantStatusA", "PlantStatusB"):
            first = 1 if name == "PlantStatusA" else 3
            for ch in (first, first + 1):
                key = f"Deenergised{ch}"
                if ch > self.n or key not in v:
                    continue
                off = int(v[key])
                if not off:
                    self._armed[ch - 1] = True
                elif self._armed[ch - 1] and self.phase in ("wait_master", "ramp", "hold") and self.error is None:
                    why = "command timeout" if int(v.get(f"CommandTimeout{ch}", 0)) else "de-energised"
                    self._abort(t_s, CalibrationAborted(
                        f"the plant de-energised channel {ch} mid-sweep ({why}, PlantStatus) while "
                        f"{self.command_mA:.1f} mA was commanded; its wheel pressure has followed the master "
                        "and cannot come down: release the master pressure and run the calibration again"))
            return True
        # ValveCommandA / EcuStatusA: this node sends those; one that arrives comes from another ECU
        self.stats["foreign_ecu_frames"] += 1
        if self.error is None and self.phase != "done":
            self._abort(t_s, BusError(
                f"another ECU is on the bus (valid {name} frames that this node did not send); "
                "`hil calibrate` is the ECU during calibration: stop the other one (hil ecu / hil run)"))
        return True

    # -- the procedure

    def _say(self, text: str) -> None:
        if self.progress is not None:
            self.progress(text)

    def _abort(self, t_s: float, err: HilError) -> None:
        self.error = err
        self.event(t_s, "ABORT", "calibrate", str(err))
        self.state = STATE_SAFE
        self.phase = "stop"
        self._stop_k = 0

    def abort(self, t_s: float, err: HilError) -> None:
        """Stop the sweep from outside (Ctrl-C): the next steps send the off commands."""
        if self.error is None:
            self._abort(t_s, err)

    def step(self, t_s: float) -> bool:
        """One ECU period at ``t_s``; False once the sweep is over and the off commands went out."""
        self.t = t_s
        if self._t0 is None:
            self._t0 = t_s
        self._period = self._new_period()
        self.drain(t_s)
        period = self._period
        self._history.append((t_s, period))
        if self.phase not in ("stop", "done"):
            self._check_data(t_s, period)
        if self.phase == "wait_data" and self._t_data is not None:
            self.phase = "wait_master"
        if self.phase == "wait_master":
            self._wait_master(t_s)
        elif self.phase == "ramp":
            self._ramp()
        elif self.phase == "hold":
            self._hold(t_s)
        if self.phase == "stop":
            self.mode = _MODE_OFF
            self.command_mA = 0.0
        if self.phase != "done":
            self._send_frames(t_s)
        if self.phase == "stop":
            self._stop_k += 1
            if self._stop_k >= self.STOP_PERIODS:
                self.phase = "done"
        self.steps += 1
        return self.phase != "done"

    def _check_data(self, t_s: float, period: _Period) -> None:
        assert self._t0 is not None
        if self._t_data is None:
            if period.n and self._pp.state is SmState.VALID:
                self._t_data = t_s
                self._say(f"PlantPressures valid after {t_s - self._t0:.2f} s; {self.command_mA:g} mA on "
                          f"{self.n} channel(s), waiting for the master pressure to rise and hold")
            elif t_s - self._t0 >= self.data_timeout_s:
                self.faults |= FAULT_SENSOR_TIMEOUT
                self._abort(t_s, BusError(
                    f"no valid PlantPressures within {self.data_timeout_s:g} s (E2E state "
                    f"{self._pp.state.value}, {self.stats['rx']} frames received); start the plant on this bus "
                    "(`hil plant --scenario calibration` with the same bus options) or power the rig"))
            return
        self._empty = 0 if period.n else self._empty + 1
        if self._pp.state is not SmState.VALID:
            self.faults |= FAULT_SENSOR_INVALID
            self._abort(t_s, CalibrationAborted(
                f"PlantPressures turned {self._pp.state.value} mid-sweep at {t_s - self._t0:.2f} s "
                f"({self.where()}); check the bus and the plant, then run the calibration again"))
        elif self._empty >= self.loss_periods:
            self.faults |= FAULT_SENSOR_TIMEOUT
            self._abort(t_s, CalibrationAborted(
                f"PlantPressures stopped mid-sweep: none for {self._empty * self.period * 1e3:.0f} ms at "
                f"{t_s - self._t0:.2f} s ({self.where()}); is the plant still running?"))

    def where(self) -> str:
        if self.phase == "wait_master":
            return "waiting for the master pressure"
        return f"point {self._index + 1} of {len(self.currents_mA)}, {self.currents_mA[self._index]:g} mA"

    def _recent(self, periods: int) -> list[_Period]:
        h = self._history
        return [p for _, p in list(h)[-periods:]] if len(h) >= periods else []

    def _wait_master(self, t_s: float) -> None:
        assert self._t_data is not None
        k = int(round(self.MASTER_WINDOW_S / self.period))
        win = [p for p in self._recent(k) if p.n]
        if len(win) >= k - 2 and len(self._history) >= k:
            lo = min(p.pm_min for p in win)
            hi = max(p.pm_max for p in win)
            if lo > self.MASTER_MIN and hi - lo < self.MASTER_BAND:
                pm = sum(p.pm_sum for p in win) / sum(p.n for p in win)
                self._say(f"master pressure steady at {pm / MPA:.3f} MPa after {t_s - self._t0:.2f} s "  # type: ignore[operator]
                          f"(samples of the last {self.MASTER_WINDOW_S:g} s within {(hi - lo) / 1e3:.1f} kPa)")
                self.phase = "hold"  # the first current has been on since the start
                self._hold_k = 0
                return
        if t_s - self._t_data >= self.master_timeout_s:
            pm_now = win[-1].pm_sum / win[-1].n / MPA if win else float("nan")
            self._abort(t_s, CalibrationAborted(
                f"the master pressure did not rise above {self.MASTER_MIN / MPA:g} MPa and hold within "
                f"{self.MASTER_BAND / MPA:g} MPa over {self.MASTER_WINDOW_S:g} s in {self.master_timeout_s:g} s "
                f"(now {pm_now:.3f} MPa); run the plant with `--scenario calibration`, or on a real rig apply "
                "a steady master pressure of about 4 MPa"))

    def _ramp(self) -> None:
        target = self.currents_mA[self._index]
        self._ramp_k += 1
        if self._ramp_k >= self._ramp_n:
            self.command_mA = target
            self.phase = "hold"
            self._hold_k = 0
        else:
            self.command_mA = self._ramp_from + (target - self._ramp_from) * self._ramp_k / self._ramp_n

    def _hold(self, t_s: float) -> None:
        # This period's samples are the first (or a further) ones at the held current: the command went out
        # at the end of the previous period.
        self._hold_k += 1
        held = self._hold_k * self.period
        block = int(round(self.SETTLE_BLOCK_S / self.period))
        settled = [False] * self.n
        if self._hold_k >= 3 * block:
            win = self._recent(3 * block)
            for ch in range(self.n):
                means = []
                for j in range(3):
                    part = win[j * block:(j + 1) * block]
                    cnt = sum(p.n for p in part)
                    if cnt == 0:
                        break
                    means.append(sum(p.pw_sum[ch] for p in part) / cnt)
                settled[ch] = len(means) == 3 and max(means) - min(means) < self.SETTLE_BAND
        done = (held >= self.min_hold_s - 1e-9 and all(settled)) or held >= self.max_hold_s - 1e-9
        if not done:
            return
        avg = self._recent(max(1, int(round(self.AVERAGE_S / self.period))))
        cnt = sum(p.n for p in avg)
        pm = sum(p.pm_sum for p in avg) / cnt
        wheels = [sum(p.pw_sum[ch] for p in avg) / cnt for ch in range(self.n)]
        point = SweepPoint(self.currents_mA[self._index], held, settled, [(pm - w) / MPA for w in wheels],
                           pm / MPA, [w / MPA for w in wheels])
        self.points.append(point)
        marks = []
        for ch in range(self.n):
            d = point.drop_MPa[ch]
            why = _exclusion(d * MPA, pm, self.DROP_MARGIN)
            marks.append(f"ch{ch + 1} {d:.3f} MPa {'settled' if settled[ch] else 'NOT settled'}"
                         + (f" (excluded: {why})" if why else ""))
        self._say(f"point {self._index + 1}/{len(self.currents_mA)} {point.current_mA:6.1f} mA, held "
                  f"{held:.2f} s, master {pm / MPA:.3f} MPa: " + "; ".join(marks))
        if self._index + 1 >= len(self.currents_mA):
            self.phase = "stop"
            self._stop_k = 0
            return
        self._index += 1
        self._ramp_from = point.current_mA
        self._ramp_k = 0
        if self._ramp_n == 0:
            self.command_mA = self.currents_mA[self._index]
            self._hold_k = 0
        else:
            self.phase = "ramp"
            self._ramp()

    # -- sending

    def _send_frames(self, t_s: float) -> None:
        amps = max(self.command_mA, 0.0) * MA  # SI on the way out; above the DBC's range it is sent saturated
        for name, channels in frame_channels(self.n, "ValveCommandA", "ValveCommandB"):
            sig: dict[str, float] = {}
            for ch in channels:
                sig[f"CoilCurrentCmd{ch}"] = amps
                sig[f"ValveMode{ch}"] = self.mode
                sig[f"PwmDuty{ch}"] = 0
            self.send(name, sig, t_s)
        status: dict[str, float] = {"ActiveController": 0, "EcuFaults": self.faults & 0x1F,
                                    "EcuState": self.state, "PressureRef1": 0.0}
        if self.n >= 2:
            status["PressureRef2"] = 0.0
        self.send("EcuStatusA", status, t_s)
        if self.n >= 3:
            b = {"PressureRef3": 0.0}
            if self.n >= 4:
                b["PressureRef4"] = 0.0
            self.send("EcuStatusB", b, t_s)

    # -- results

    @property
    def master_MPa(self) -> float | None:
        return float(np.mean([p.master_MPa for p in self.points])) if self.points else None

    @property
    def temperature_C(self) -> float | None:
        return round(float(np.mean(self.temperatures)), 3) if self.temperatures else None


def check_settings(channels: int, currents_mA: Sequence[float], min_hold_s: float, max_hold_s: float,
                   ramp_s: float, data_timeout_s: float, master_timeout_s: float) -> tuple[int, list[float]]:
    """Check a sweep's settings (ConfigError naming the option); returns (channels, currents descending)."""
    n = int(channels)
    if not 1 <= n <= 4:
        raise ConfigError(f"--channels {channels}: the DBC carries 1..4 channels, e.g. --channels 2")
    cur = sorted({float(c) for c in currents_mA}, reverse=True)
    for c in cur:
        if not (math.isfinite(c) and 0.0 < c <= _I_MAX_MA):
            raise ConfigError(f"--currents: {c:g} mA is outside 0..{_I_MAX_MA} mA (the DBC's CoilCurrentCmd)")
    if len(cur) < 2:
        raise ConfigError("--currents: give at least two different currents, e.g. --currents 230 190 150 110")
    window = 3 * CalibrateNode.SETTLE_BLOCK_S
    if not (math.isfinite(min_hold_s) and min_hold_s >= window - 1e-9):
        raise ConfigError(f"--min-hold {min_hold_s:g} s: at least {window:g} s, the settling window")
    if not (math.isfinite(max_hold_s) and max_hold_s >= min_hold_s):
        raise ConfigError(f"--hold {max_hold_s:g} s: at least the minimum hold ({min_hold_s:g} s)")
    if not (math.isfinite(ramp_s) and ramp_s >= 0.0):
        raise ConfigError(f"--ramp {ramp_s:g} s must be >= 0")
    for name, v in (("--timeout", data_timeout_s), ("--master-timeout", master_timeout_s)):
        if not (math.isfinite(v) and v > 0):
            raise ConfigError(f"{name} {v:g} must be a positive number of seconds")
    return n, cur


def _exclusion(drop: float, pm: float, margin: float) -> str | None:
    """Why a drop [Pa] at master pm [Pa] says nothing about eq (21), or None if it is usable."""
    if drop <= margin:
        return f"drop <= {margin / MPA:g} MPa, valve wide open"
    if drop >= pm - margin:
        return f"wheel below {margin / MPA:g} MPa, valve closed"
    return None


def fit_channels(points: Sequence[SweepPoint], channels: int, margin: float = CalibrateNode.DROP_MARGIN
                 ) -> list[dict[str, Any]]:
    """Per channel 1..``channels``: :func:`fit_channel`. ConfigError for the first channel that cannot be fitted."""
    return [fit_channel(points, ch, margin) for ch in range(channels)]


def fit_channel(points: Sequence[SweepPoint], ch: int, margin: float = CalibrateNode.DROP_MARGIN) -> dict[str, Any]:
    """The eq (21) fit of channel ``ch`` (0-based) over the usable points, with the excluded ones and the residual.

    Returns a dict with ``table`` (:class:`CalibrationTable`), ``residual_MPa``, ``used`` and ``excluded``
    (``[current_mA, drop_MPa, why]``), ``settled``. ConfigError if fewer than two points are usable, or if the
    fitted line is no valve's (:func:`ecu.calibration.line_problem`).
    """
    used: list[tuple[float, float]] = []
    excluded: list[list[Any]] = []
    for p in points:
        d = p.drop_MPa[ch] * MPA
        why = _exclusion(d, p.master_MPa * MPA, margin)
        if why is None:
            used.append((p.current_mA, d))
        else:
            excluded.append([p.current_mA, round(p.drop_MPa[ch], 6), why])
    if len(used) < 2:
        drops = ", ".join(f"{p.current_mA:g} mA: {p.drop_MPa[ch]:.3f}" for p in points)
        hint = ""
        if points and all(p.drop_MPa[ch] * MPA <= margin for p in points):
            hint = (" Every drop is about 0: the wheel was already at the master pressure (was the master up "
                    "before the highest current was on? start the rig with `--start ecu`), or there is no "
                    f"valve on channel {ch + 1} (--channels larger than the plant's)")
        elif points and all(p.drop_MPa[ch] * MPA >= p.master_MPa * MPA - margin for p in points):
            hint = f" The wheel stayed at 0: give lower --currents, or check valve {ch + 1}'s hydraulics"
        raise ConfigError(
            f"channel {ch + 1}: only {len(used)} of {len(points)} points have a drop inside "
            f"{margin / MPA:g} MPa .. master - {margin / MPA:g} MPa ({drops} MPa); choose --currents whose "
            f"drops fall inside.{hint}")
    cur_a = [i * 1e-3 for i, _ in used]
    table = CalibrationTable.fit(cur_a, [d for _, d in used])
    problem = line_problem(table.slope, table.offset)
    if problem is not None:  # a table no ECU would take (hil.tables, a UDS write): say so, write none
        pts = ", ".join(f"{i:g} mA: {d / MPA:.3f}" for i, d in used)
        raise ConfigError(f"channel {ch + 1}: the fitted line {problem}; the points were {pts} MPa. Check "
                          f"valve {ch + 1} and its sensors, or give --currents over the valve's working range")
    res = [d - table.drop_for_current(i) for i, d in zip(cur_a, [d for _, d in used])]
    residual = float(math.sqrt(sum(r * r for r in res) / len(res))) / MPA
    return {"channel": ch + 1, "table": table, "residual_MPa": residual, "used": used, "excluded": excluded,
            "settled": [bool(p.settled[ch]) for p in points]}


def write_table(path: str | os.PathLike[str], fits: list[dict[str, Any]], node: CalibrateNode,
                extra: dict[str, Any] | None = None) -> None:
    """Write the table file whole or not at all (a temporary file next to it, checked by load_table, renamed)."""
    from hil.tables import load_table, save_table, table_entry

    entries = []
    for f in fits:
        e = table_entry(f["channel"], f["table"], round(f["residual_MPa"], 6))
        e["slope_mA_per_MPa"] = round(e["slope_mA_per_MPa"], 6)
        e["offset_mA"] = round(e["offset_mA"], 6)
        e["excluded"] = f["excluded"]
        e["settled"] = f["settled"]
        entries.append(e)
    target = Path(path)
    tmp = target.with_name(f".{target.name}.{os.getpid()}.tmp")
    meta = {
        "source": "hil calibrate over CAN",
        "master_MPa": None if node.master_MPa is None else round(node.master_MPa, 6),
        "settled": [all(p.settled) for p in node.points],
        "currents_mA": [p.current_mA for p in node.points],
        "sweep": [p.as_dict() for p in node.points],
        "procedure": {"ramp_s": node.ramp_s, "min_hold_s": node.min_hold_s, "max_hold_s": node.max_hold_s,
                      "settle_band_kPa": node.SETTLE_BAND / 1e3, "settle_window_s": 3 * node.SETTLE_BLOCK_S,
                      "average_s": node.AVERAGE_S, "drop_margin_MPa": node.DROP_MARGIN / MPA},
        "calibrated_at": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        **(extra or {}),
    }
    try:
        save_table(tmp, entries, node.temperature_C, **meta)
        try:
            load_table(tmp)  # what `hil ecu --table` will do: leave no file it would refuse
        except ConfigError as err:
            raise ConfigError(f"nothing written to {target}: the fitted table would not load ({err})") from None
        os.replace(tmp, target)
    except OSError as err:
        raise ConfigError(f"--out {target}: cannot write the table ({err.strerror or err})") from err
    finally:
        tmp.unlink(missing_ok=True)


# ---------------------------------------------------------------------------------------------- CLI


