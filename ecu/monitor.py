"""Model-based plausibility of the pressure sensors: analytical redundancy from the valve and the wheel cylinder.

The range check of the bus layer (a wheel at most 0.5 MPa above the master) lets every fault that keeps a
reading plausible through: a frozen sensor, an offset of a few tenths of a MPa, a slow drift. The ECU has
more to go on than the readings: it knows the current it commanded, the valve's line of eq (21) (the drop
across an energised valve in its critical open equilibrium is ``(i - offset) / slope``) and the wheel
cylinder's dynamics (eq 14: the wheel pressure changes only by flow through the valve, at a rate the orifice
bounds). Four monitors compare what that model allows with what the sensors say, per channel, once per
ECU period, and report a test result per (monitor, sensor) that the DTC layer debounces:

``jump`` (class ``bias``)
    The wheel cylinder's pressure is the integral of the flow through the valve (eq 14), so its *rate* can
    change only as fast as the valve opens; a level shift within one sensor sample cannot be hydraulic. For
    each wheel sensor, over six consecutive readings: the level step between the medians of the first and
    last three, less what the steeper of the two local slopes explains. Above ``jump_MPa`` (0.15) the
    reading jumped: an offset that appeared at once. Measured on the plant: the steepest physical rise is
    0.157 MPa per ms (valve open, master stepped to 10 MPa), and its rate builds over several ms.
``frozen`` (class ``stuck``)
    A healthy pressure sensor's reading carries its noise: consecutive readings are equal with a
    probability ``p`` that follows from the noise and the quantisation step the monitor measures at the
    rig's standstill (no pressure anywhere, at least ``noise_min_frames`` readings): 0.38 at worst for the
    packaged sensor read through the CAN FD frames. ``n`` equal readings in a row, with ``p^(n-1)`` below
    1e-12, is a stuck sensor (30 frames there). Where the
    frames' resolution hides the noise (``p`` above 0.7, as through the classic DBC's 10 kPa step), or no
    standstill came, this monitor does not arm (:meth:`SensorMonitor.report` says so); ``open`` and ``line``
    catch a stuck sensor there once the ECU commands a change the reading does not follow.
``open`` (class ``stuck`` or ``bias``)
    A valve whose coil current is well below the preload current (``open_frac`` x the line's offset) for
    ``open_periods`` periods is fully open: the wheel follows the master within the drop its flow needs,
    ``open_MPa`` plus (rate / 50 MPa/s)^2 from the orifice law. A larger drop, of either sign, held for
    ``persist`` periods, is a sensor fault (``stuck`` if the wheel reading did not move).
``line`` (class ``drift``)
    Eq (21) per channel, identified while the valve works (Kalman-form least squares of the drop on the
    current, from the table given as prior with the tolerances of a valve of the type and a temperature
    span: ``prior_offset_MPa``, ``prior_slope_frac``) on the samples where it holds (energised, steady
    current, wheel pressure rising through the valve); a sample that disagrees by more than a quarter of the
    threshold is not learnt. Two one-sided residual checks, ``r = drop_measured - drop_line(i)``:
    a drop larger than the energised valve can hold (``r > thr``: the valve would open), and, while the
    wheel pressure rises through the valve, a drop smaller than it needs to open (``r < -thr``); ``thr`` is
    ``line_MPa`` plus three standard deviations of the line's prediction, so it is wide until the line is
    learnt and narrows to about 0.24 MPa. Held for ``persist`` periods: drift (stuck if the reading never
    moved). The low side is tested only while the wheel rises over the last three periods too (the drop's).

The master sensor: a master fault shifts every channel's drop by the same amount. Each channel's newest
informative ``open`` or ``line`` residual of the last 0.5 s takes part in a vote: when two or more channels
lean the same way (at least half their threshold each, one past it) by shifts within a factor of two of each
other, for ``persist`` periods, the master sensor is blamed (sensor 0), not the wheels; a wheel is blamed only
while no other channel leans its way by half its shift. A frozen master reading is caught by ``frozen`` as for
the wheels.

Only channels under control (the ECU in run, the channel on) and current-mode commands are tested; the
monitor is told the current that was applied over the period just past. Pure: no clock, no I/O; SI inside
(Pa, A, s); MPa in parameters and findings.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import Any, NamedTuple

from core.errors import ConfigError
from core.units import MPA
from ecu.calibration import CalibrationTable, nominal

__all__ = ["ALPHA_CU", "CLASSES", "MONITORS", "Finding", "MonitorParams", "SensorMonitor", "coil_current",
           "equal_pair_probability", "with_params"]

MONITORS = ("jump", "frozen", "open", "line")
CLASSES = ("stuck", "bias", "drift")  #: the fault classes the monitors report


@dataclass(frozen=True)
class MonitorParams:
    """Thresholds of the sensor monitors (MPa, periods, frames); see the module docstring for each."""

    jump_MPa: float = 0.15
    noise_frames: int = 1000
    noise_min_frames: int = 100
    frozen_p_max: float = 0.7
    frozen_false_rate: float = 1e-12
    frozen_max_frames: int = 100
    full_scale_MPa: float = 10.0  #: the sensors' full scale: a reading there is clipped, not frozen
    open_frac: float = 0.8
    open_periods: int = 5
    open_MPa: float = 0.15
    line_MPa: float = 0.15
    prior_offset_MPa: float = 0.25
    prior_slope_frac: float = 0.12
    line_noise_MPa: float = 0.03
    window: int = 10  #: periods of the line monitor's window
    steady_mA: float = 5.0
    rise_MPa_s: float = 0.05  #: the wheel pressure rises through the valve (tests the low side)
    learn_rise_MPa_s: float = 0.3
    learn_rise_max_MPa_s: float = 2.0
    learn_drop_MPa: float = 0.1
    persist: int = 5
    extrapolate_frac: float = 0.3
    extrapolate_free_mA: float = 50.0

    def __post_init__(self) -> None:
        for name, value in self.__dict__.items():
            if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
                raise ConfigError(f"monitor parameter {name}={value!r} must be a positive finite number")


class Finding(NamedTuple):
    """A detected sensor fault: ``sensor`` 0 is the master sensor, 1.. the wheels."""

    sensor: int
    kind: str  #: one of :data:`CLASSES`
    monitor: str  #: one of :data:`MONITORS`, or "vote" (the master sensor, from the channels' residuals)
    t: float
    detail: str


@dataclass
class _Sensor:
    """Per-sensor state of the reading-level monitors (jump, frozen)."""

    recent: deque[tuple[float, float]] = field(default_factory=lambda: deque(maxlen=6))
    last: float | None = None
    run: int = 1
    pairs: int = 0  #: readings seen at standstill
    mean: float = 0.0
    m2: float = 0.0
    step: float = math.inf  #: the smallest change between two readings seen at standstill [Pa]
    frozen_n: int | None = None  #: equal readings in a row that mean stuck; None: not (yet) armed
    judged: bool = False  #: the standstill's noise statistic has been judged
    jump: str | None = None  #: a jump seen this period
    frozen: bool = False


@dataclass
class _Line:
    """Eq (21) identified on one channel: drop [MPa] = a + b * i [A], with its covariance."""

    a: float
    b: float
    P: list[list[float]]
    samples: int = 0
    i_min: float = math.inf  #: the lowest and highest current learnt at [A]
    i_max: float = -math.inf


class SensorMonitor:
    """The monitors of one ECU: ``channels`` wheels and the master sensor.

    Per PlantPressures frame, :meth:`feed` (readings less their learnt zeros, Pa); once per ECU period,
    :meth:`step` with the coil current applied on each channel over the period just past (None: not in
    current mode) and which channels are under control. It returns new findings and leaves this period's
    test results in :attr:`results`: ``{(class, sensor): True (failed) | False (passed)}``, a key absent when
    the test did not run.
    """

    def __init__(self, channels: int, tables: list[CalibrationTable | None], period: float,
                 params: MonitorParams | None = None, frame_quantum_Pa: Sequence[float] = (),
                 frame_period: float = 0.001) -> None:
        self.n = channels
        self.p = params or MonitorParams()
        self.period = period
        self.tables = [t or nominal() for t in tables]
        self._six_frames = 5.5 * frame_period  #: six consecutive frames span at most this [s]
        self._frames_per_period = max(1, round(period / frame_period))
        self._jump_thr = self.p.jump_MPa * MPA
        #: each sensor's step in the frames [Pa] (master, wheels); 0 where unknown
        self._quantum = [*frame_quantum_Pa, *[0.0] * (1 + channels)][: 1 + channels]
        self._times: tuple[tuple[int, float], list[float], float] | None = None
        self.reset()

    def reset(self) -> None:
        """A new operation cycle: forget every learnt line, noise statistic and history."""
        self._sensors = [_Sensor() for _ in range(1 + self.n)]
        self._lines = [self._prior(t) for t in self.tables]
        self._periods: list[deque[tuple[float, float, float | None]]] = [
            deque(maxlen=self.p.window + 1) for _ in range(self.n)]
        self._frames: list[tuple[float, float, list[float]]] = []
        self._open = [0] * self.n
        self._hi = [0] * self.n
        self._lo = [0] * self.n
        self._open_bad = [0] * self.n
        self._master_bad = 0
        self._held = [0] * self.n
        self._pending: list[tuple[str, int, str, str, float]] = []
        self._now = 0.0
        #: per channel the newest informative model residual over its threshold, and when
        self._lean: list[tuple[float, float, float] | None] = [None] * self.n
        self._lean_steady = [True] * self.n
        self.results: dict[tuple[str, int], bool] = {}
        self.found: set[tuple[str, int]] = set()

    def reset_line(self, ch: int, table: CalibrationTable) -> None:
        """Channel ``ch`` has a new table: its line starts again from it (noise statistics and findings kept)."""
        self.tables[ch] = table
        self._lines[ch] = self._prior(table)
        self._periods[ch].clear()

    def forget(self, kind: str, sensor: int) -> None:
        """A tester cleared this finding: test it again from scratch."""
        self.found.discard((kind, sensor))

    def forget_history(self) -> None:
        """A gap in the data (safe state, resume): windows start again; learnt lines and noise are kept."""
        self._held = [0] * self.n
        for s in self._sensors:
            s.recent.clear()
            s.last = None
            s.run = 1
        for h in self._periods:
            h.clear()
        self._frames.clear()
        self._open = [0] * self.n
        self._hi = [0] * self.n
        self._lo = [0] * self.n
        self._open_bad = [0] * self.n

    def _prior(self, table: CalibrationTable) -> _Line:
        b = 1.0 / (table.slope * MPA)  # MPa per A
        a = -table.offset * b
        p = self.p
        # independent priors on the level at the table's mid-range current and on the slope
        i_mid = table.offset + table.slope * 2.0 * MPA
        var_b = (p.prior_slope_frac * b) ** 2
        var_lvl = p.prior_offset_MPa ** 2
        # a = lvl - b * i_mid: var(a) = var_lvl + i_mid^2 var_b, cov(a, b) = -i_mid var_b
        P = [[var_lvl + i_mid * i_mid * var_b, -i_mid * var_b], [-i_mid * var_b, var_b]]
        return _Line(a, b, P)

    # -- per frame

    def feed(self, t: float, pm: float, pw: list[float], still: bool = False,
             raw: Sequence[float] | None = None) -> None:
        """One PlantPressures frame at bus time ``t`` [s]: master and wheel readings [Pa], zeros removed;
        ``still``: the rig holds its standstill (no pressure anywhere), where the sensors' noise is learnt;
        ``raw``: the readings as decoded (master, wheels; default: the ones given), for the frozen monitor,
        since a zero learnt in the middle of the standstill would look like a step of the sensor."""
        self._frames.append((t, pm, list(pw[: self.n])))
        values = (pm, *pw[: self.n])
        raws = values if raw is None else raw
        for j, v in enumerate(values):
            s = self._sensors[j]
            self._frozen(s, raws[j], still, self._quantum[j])
            if j > 0:
                self._jump(s, t, v)

    def _frozen(self, s: _Sensor, v: float, still: bool, quantum: float) -> None:
        p = self.p
        clipped = v >= p.full_scale_MPa * MPA * 0.995
        if still and s.frozen_n is None and s.pairs < p.noise_frames:
            s.pairs += 1
            d = v - s.mean
            s.mean += d / s.pairs
            s.m2 += d * (v - s.mean)
            if s.last is not None and v != s.last:
                s.step = min(s.step, abs(v - s.last))
        elif not still and s.pairs and s.frozen_n is None and not s.judged:
            s.judged = True
            self._arm(s, quantum)
        if s.last is not None:
            s.run = s.run + 1 if v == s.last and not clipped else 1
            if s.frozen_n is not None and s.run >= s.frozen_n:
                s.frozen = True
        s.last = v

    def _arm(self, s: _Sensor, frame_step: float) -> None:
        """At the end of the standstill: arm the frozen monitor if the noise shows through the frames.

        From the standstill's readings: the noise sigma (its lower 3-sigma confidence bound) and the smallest
        step between readings (the ADC's, or the frame's if coarser). Where the frame's step is not much finer
        than that step, the two quantisers beat and some frame values span two steps: the step is taken
        twice as wide. The chance that two readings are equal is then at most ``p`` (the worst position of
        the pressure within a step); ``n`` with ``p^(n-1)`` below ``frozen_false_rate`` arms the monitor."""
        p = self.p
        if s.pairs < p.noise_min_frames or not math.isfinite(s.step):
            return
        step = max(s.step, frame_step)
        # the readings' spread less the quantisation's own (step^2 / 12, Sheppard), at its lower 3-sigma bound
        var = s.m2 / (s.pairs - 1) - step * step / 12.0
        if not var > 0.0:
            return
        sigma = math.sqrt(var) * (1.0 - 3.0 / math.sqrt(2.0 * s.pairs))
        q = step * (1.0 if frame_step <= 0.25 * step else 2.0)
        worst = equal_pair_probability(sigma / q)
        if worst >= p.frozen_p_max:
            return
        need = math.ceil(math.log(p.frozen_false_rate) / math.log(worst)) + 1
        if need <= p.frozen_max_frames:
            s.frozen_n = max(10, need)

    def _jump(self, s: _Sensor, t: float, v: float) -> None:
        r = s.recent
        r.append((t, v))
        if len(r) < 6:
            return
        (t0, v0), (_, v1), (_, v2), (_, v3), (_, v4), (_, v5) = r
        if t - t0 > self._six_frames:  # a frame missing in the six: no judgement
            return
        before = v0 + v1 + v2 - min(v0, v1, v2) - max(v0, v1, v2)  # the medians of three
        after = v3 + v4 + v5 - min(v3, v4, v5) - max(v3, v4, v5)
        sb, sa = v2 - v0, v5 - v3  # two-frame slopes either side
        level = after - before
        thr = self._jump_thr
        if level - 1.5 * max(sb, sa, 0.0) > thr:
            s.jump = f"reading jumped up {level / MPA:+.3f} MPa within a sample"
        elif level - 1.5 * min(sb, sa, 0.0) < -thr:
            s.jump = f"reading jumped down {level / MPA:+.3f} MPa within a sample"

    # -- per period

    def step(self, t: float, currents: list[float | None], active: list[bool]) -> list[Finding]:
        """Judge the period just past; ``currents[ch]`` the coil current [A] applied on channel ch."""
        res: dict[tuple[str, int], bool] = {}
        new: list[Finding] = []
        frames, self._frames = self._frames, []

        def fail(kind: str, sensor: int, monitor: str, detail: str) -> None:
            res[(kind, sensor)] = True
            if (kind, sensor) not in self.found:
                self.found.add((kind, sensor))
                new.append(Finding(sensor, kind, monitor, t, detail))

        def ok(kind: str, sensor: int) -> None:
            res.setdefault((kind, sensor), False)

        # reading-level monitors
        for j, s in enumerate(self._sensors):
            if j > 0 and not active[j - 1]:
                s.jump, s.frozen = None, False
                continue
            if s.frozen_n is not None:
                if s.frozen:
                    fail("stuck", j, "frozen", f"{s.run} equal readings in a row (healthy: at most "
                         f"{s.frozen_n - 1} at 1e-12)")
                else:
                    ok("stuck", j)
            if j > 0 and s.jump:  # (no pass: a jump shows an offset's onset, not its absence)
                fail("bias", j, "jump", s.jump)
            s.jump, s.frozen = None, False
        if not frames:
            self.results = res
            return new
        m = len(frames)
        pm = sum(f[1] for f in frames) / m
        pm_rate = (frames[-1][1] - frames[0][1]) / max(frames[-1][0] - frames[0][0], 1e-3) if m > 1 else 0.0
        self._now = t
        for ch in range(self.n):
            pw = sum(f[2][ch] for f in frames) / m
            i = currents[ch]
            h = self._periods[ch]
            if not active[ch] or i is None:
                h.clear()
                self._open[ch] = self._hi[ch] = self._lo[ch] = self._open_bad[ch] = 0
                continue
            h.append((pm, pw, i))
            if not self._open_check(ch, pm, pw, i, pm_rate, frames, ok):
                self._line_check(ch, ok)
        self._master_vote(t, fail, ok)
        self.results = res
        return new

    def _open_check(self, ch: int, pm: float, pw: float, i: float, pm_rate: float,
                    frames: list[tuple[float, float, list[float]]], ok: Any) -> bool:
        """The valve is open: the wheel must follow the master. False when the valve is not open."""
        p = self.p
        line = self._lines[ch]
        offset = -line.a / line.b if line.b > 0 else self.tables[ch].offset
        if i >= p.open_frac * min(offset, self.tables[ch].offset):
            self._open[ch] = 0
            self._open_bad[ch] = 0
            return False
        self._open[ch] += 1
        if self._open[ch] < p.open_periods:
            return True
        allow = p.open_MPa + (abs(pm_rate) / MPA / 50.0) ** 2
        drop = (pm - pw) / MPA
        self._lean[ch] = (drop / allow, drop, self._now)
        if abs(drop) <= allow:
            self._open_bad[ch] = 0
            ok("bias", ch + 1)
            ok("stuck", ch + 1)
            return True
        self._open_bad[ch] += 1
        if self._open_bad[ch] >= p.persist:
            moved = max(f[2][ch] for f in frames) - min(f[2][ch] for f in frames)
            kind = "stuck" if moved <= 1e-6 and drop > 0 else "bias"
            self._pending.append((kind, ch + 1, "open", f"valve open ({i * 1e3:.0f} mA) yet the wheel reads "
                                  f"{drop:+.3f} MPa from the master", drop))
        return True

    def _line_check(self, ch: int, ok: Any) -> None:
        p = self.p
        h = self._periods[ch]
        if len(h) < h.maxlen:  # type: ignore[operator]
            return
        currents = [c for _, _, c in h]
        del currents[0]
        if None in currents:
            return
        cur = [float(c) for c in currents if c is not None]
        line = self._lines[ch]
        offset = -line.a / line.b if line.b > 0 else self.tables[ch].offset
        i_lo, i_hi = min(cur), max(cur)
        i_lo_win = i_lo
        if i_lo < 0.9 * offset:  # not energised throughout the window: the open monitor's domain
            self._hi[ch] = self._lo[ch] = 0
            return
        n = len(h)
        dts, den = self._window_times(n)
        pws = [pw for _, pw, _ in h]
        pw_mean = sum(pws) / n
        # the window's least-squares slope; the same sums, in the same order, as written out in full
        rise = sum([d * (y - pw_mean) for d, y in zip(dts, pws)]) / den / MPA
        a3, a2, a1 = h[-3], h[-2], h[-1]
        drop = sum([a3[0] - a3[1], a2[0] - a2[1], a1[0] - a1[1]]) / 3.0 / MPA  # sum(): the same rounding on 3.12+
        # the bounds: at the window's highest current the valve holds at most its line's drop; while flow rises
        # through it, at the lowest current it needs at least that line's drop (the low side just below)
        r_hi, thr_hi = self._residual(line, i_hi, drop)
        # the low side holds only while flow rises through the valve *now*: the drop is the last three periods,
        # so the rise must hold over them too, at their lowest current (after a demand step the wheel rises,
        # then the valve shuts and the wheel stands: the window's rise is the past, not the drop's moment)
        recent = (pws[-1] + pws[-2] - pws[-3] - pws[-4]) / (4.0 * self.period) / MPA
        i_lo = min(cur[-3:])
        r_lo, thr_lo = self._residual(line, i_lo, drop)
        # a window whose current moved more than steady_mA (a law that switches, a transient) counts a quarter:
        # the coil's current, and so the valve's hold, lags a moving command
        steady_win = i_hi - i_lo_win <= p.steady_mA * 1e-3
        self._hi[ch] = self._hi[ch] + (4 if steady_win else 1) if r_hi > thr_hi else 0
        tested_lo = rise > p.rise_MPa_s and recent > 2.0 * p.rise_MPa_s
        free = p.extrapolate_free_mA * 1e-3
        steady_now = max(cur[-3:]) - i_lo <= p.steady_mA * 1e-3
        if tested_lo:
            # while the current climbs (the law shutting the valve after a demand step) the wheel's rise dies
            # away over a few periods: a violation then counts a quarter, so it must last four times as long
            self._lo[ch] = self._lo[ch] + (4 if steady_now else 1) if r_lo < -thr_lo else 0
        else:
            self._lo[ch] = 0  # consecutive periods only: a shut valve says nothing about the low side
        # the vote takes residuals only where the line has been learnt (a master fault shows at every
        # operating point; far beyond the learnt currents eq (21)'s straight line itself is in doubt), and the
        # low side only at a steady current
        known = line.samples > 0 and line.i_min - free <= i_lo and i_hi <= line.i_max + free
        if not known:
            pass
        elif r_hi > 0.0:
            self._lean[ch] = (r_hi / thr_hi, r_hi, self._now)
            self._lean_steady[ch] = True
        elif tested_lo and steady_now:
            self._lean[ch] = (min(r_lo / thr_lo, 0.0), min(r_lo, 0.0), self._now)
            self._lean_steady[ch] = True
        bad = 1 if r_hi > thr_hi else -1 if (tested_lo and r_lo < -thr_lo) else 0
        if bad == 0:
            ok("drift", ch + 1)
        elif (self._hi[ch] if bad > 0 else self._lo[ch]) // 4 >= p.persist:
            r, thr, i = (r_hi, thr_hi, i_hi) if bad > 0 else (r_lo, thr_lo, i_lo)
            what = "more than the energised valve holds" if bad > 0 else "less than the valve needs to pass flow"
            # a reading that did not move at all over the window, where the model says it must: stuck
            moved = max(pws) - min(pws)
            kind = "stuck" if moved <= 1e-6 else "drift"
            self._pending.append((kind, ch + 1, "line",
                                  f"drop {drop:.3f} MPa at {i * 1e3:.1f} mA, {r:+.3f} MPa from eq (21)'s line "
                                  f"(threshold {thr:.3f}): {what}", r))
        steady = i_hi - i_lo <= p.steady_mA * 1e-3
        # learnt only near the equilibrium: a wheel rising fast has the valve opened past it (the drop then
        # exceeds eq (21)'s by what the flow needs), as laws that do not hold the valve at its edge do
        if steady and bad == 0 and p.learn_rise_MPa_s < rise < p.learn_rise_max_MPa_s and drop > p.learn_drop_MPa:
            i = sum(cur) / len(cur)
            r, thr = self._residual(line, i, drop)
            if abs(r) < 0.25 * thr:
                self._learn(line, i, drop)

    def _window_times(self, n: int) -> tuple[list[float], float]:
        """The line window's period times less their mean, and the sum of their squares (for ``n`` periods)."""
        key = (n, self.period)
        cached = self._times
        if cached is None or cached[0] != key:
            ts = [k * self.period for k in range(n)]
            tm = sum(ts) / n
            cached = self._times = (key, [x - tm for x in ts], sum((x - tm) ** 2 for x in ts))
        return cached[1], cached[2]

    def _residual(self, line: _Line, i: float, drop: float) -> tuple[float, float]:
        """Measured drop less eq (21)'s line at current ``i`` [MPa], and the threshold there [MPa].

        More than ``extrapolate_free_mA`` beyond the currents the line was learnt at, the threshold grows by
        ``extrapolate_frac`` of the drop between there and ``i``: eq (21) is a straight line only near its
        operating points (measured: a valve driven to hold 5.7 MPa after a master step held 0.8 MPa less than
        the line learnt at 0.2..1.7 MPa predicted)."""
        P = line.P
        var = P[0][0] + 2.0 * i * P[0][1] + i * i * P[1][1] + self.p.line_noise_MPa ** 2
        thr = self.p.line_MPa + 3.0 * math.sqrt(var)
        if line.samples:
            beyond = max(line.i_min - i, i - line.i_max, 0.0) - self.p.extrapolate_free_mA * 1e-3
            beyond = max(beyond, 0.0)
            thr += self.p.extrapolate_frac * beyond * line.b
        return drop - (line.a + line.b * i), thr

    def _learn(self, line: _Line, i: float, drop: float) -> None:
        P = line.P
        R = self.p.line_noise_MPa ** 2
        Pphi = (P[0][0] + P[0][1] * i, P[1][0] + P[1][1] * i)
        s = R + Pphi[0] + Pphi[1] * i
        k = (Pphi[0] / s, Pphi[1] / s)
        e = drop - (line.a + line.b * i)
        line.a += k[0] * e
        line.b += k[1] * e
        line.P = [[P[r][c] - k[r] * Pphi[c] for c in range(2)] for r in range(2)]
        line.samples += 1
        line.i_min = min(line.i_min, i)
        line.i_max = max(line.i_max, i)

    #: how long a channel's residual counts in the vote after it was last informative [s]
    LEAN_AGE_S = 0.2

    def _master_vote(self, t: float, fail: Any, ok: Any) -> None:
        """Blame the master sensor when every channel that has told anything lately disagrees with it the same
        way (two or more), else the wheel whose own residual persists."""
        pending, self._pending = self._pending, []
        recent = [x if x is not None and t - x[2] <= self.LEAN_AGE_S else None for x in self._lean]
        told = [x[0] for x in recent if x is not None]
        shifts = [abs(x[1]) for x in recent if x is not None]
        # a master fault shifts every channel's drop by the same amount: the channels must agree in sign and,
        # within a factor of two, in size (one wheel far out while the others lean a little is that wheel)
        master_like = len(told) >= 2 and (all(v >= 0.5 for v in told) or all(v <= -0.5 for v in told)) \
            and any(abs(x[0]) >= 1.0 and x[2] >= t - 1e-9 for x in recent if x is not None) \
            and min(shifts) >= 0.5 * max(shifts)
        if master_like:
            # as for a wheel's low side: leaning at a climbing current counts a quarter
            steady = all(self._lean_steady[j] for j, x in enumerate(recent) if x is not None)
            self._master_bad += 4 if steady else 1
            if self._master_bad >= 4 * self.p.persist:
                # a master reading that has not changed for ten periods is stuck, else it is offset
                kind = "stuck" if self._sensors[0].run >= 10 * self._frames_per_period else "bias"
                fail(kind, 0, "vote", f"{len(told)} channels disagree with the master sensor the same way "
                     f"({'drops too large' if told[0] > 0 else 'drops too small'}: residuals "
                     + ", ".join(f"{v:+.2f}" for v in told) + " x threshold)")
            return
        self._master_bad = 0
        if len(told) >= 2:
            ok("bias", 0)
        for kind, sensor, monitor, detail, r in pending:
            # another channel leaning the same way makes the master the likelier culprit: wait for the vote
            others = [x[1] for j, x in enumerate(recent) if j != sensor - 1 and x is not None]
            if any(v * r > 0 and abs(v) >= 0.5 * abs(r) for v in others):
                continue
            if self.n > 1 and not others and monitor == "line":
                # no other channel has said anything lately: give the vote half a second before a wheel is
                # blamed for what may be the master's drift
                self._held[sensor - 1] += 1
                if self._held[sensor - 1] < round(self.LEAN_AGE_S / self.period):
                    continue
            self._held[sensor - 1] = 0
            fail(kind, sensor, monitor, detail)

    def report(self) -> dict[str, Any]:
        """What the monitors learnt: per sensor the run of equal readings that means stuck (None: not armed),
        per channel the identified line of eq (21)."""
        lines = []
        for ln in self._lines:
            ok = ln.b > 0
            lines.append({"slope_mA_per_MPa": round(1e3 / ln.b, 3) if ok else None,
                          "offset_mA": round(-ln.a / ln.b * 1e3, 3) if ok else None, "samples": ln.samples})
        return {"frozen_frames": [s.frozen_n for s in self._sensors], "lines": lines,
                "found": sorted(f"{kind}:{sensor}" for kind, sensor in self.found)}


ALPHA_CU = 3.93e-3  #: copper's resistance temperature coefficient [1/K] (the coil's wire; a property of copper)


def coil_current(command: float, temperature_C: float) -> float:
    """The current [A] a voltage-mode coil driver calibrated at 20 degC drives for ``command`` [A] at an
    ambient ``temperature_C``: the command / (1 + alpha_Cu (T - 20)). Over -40..125 degC that is the command
    x 1.31..0.64; the valve's force, and so eq (21), is the real current's."""
    return command / (1.0 + ALPHA_CU * (temperature_C - 20.0))


def equal_pair_probability(ratio: float) -> float:
    """The largest chance that two readings are equal, over the pressure's position within a quantisation
    step, for white noise of ``ratio`` = sigma / step (Gaussian bins; 0.383 at 0.683, 0.995 at 0.167)."""

    def phi(x: float) -> float:
        return 0.5 * (1.0 + math.erf(x / math.sqrt(2.0)))

    worst = 0.0
    for j in range(21):
        u = j / 20.0
        total = 0.0
        for k in range(-12, 13):
            total += (phi((k + 0.5 - u) / ratio) - phi((k - 0.5 - u) / ratio)) ** 2
        worst = max(worst, total)
    return worst


def with_params(params: MonitorParams, **kw: Any) -> MonitorParams:
    """``params`` with some fields replaced (ConfigError naming an unknown one)."""
    unknown = sorted(set(kw) - set(MonitorParams.__dataclass_fields__))
    if unknown:
        raise ConfigError(f"unknown monitor parameter(s) {', '.join(unknown)}; known: "
                          f"{', '.join(MonitorParams.__dataclass_fields__)}")
    return replace(params, **kw)
