"""Sliding-mode pressure control, eqs (23)-(29), and the SMC baseline without the eq (21) feed-forward.

Error and surface, eqs (23)-(24): e = pw - pw_ref, S = e + lambda * integral(e) dt. The paper's gains are
lambda = 3 1/s and k = 0.1; k only makes sense with S in MPa and the current in A (0.1 A/MPa), so the
laws below evaluate S in MPa and convert at the edge.

`smc-lpd-printed` is eq (29) exactly as printed:
    i = (A/Ki) (lambda^-1 dpref/dt - lambda^-1 dpw/dt + pm - pw + Ks(x0+xm)/A) + k S
`smc-lpd` (the default) is eq (29) with these changes, each measured in docs/model.md ("Eq (29)"):

* the sign of the derivative bracket (``derivative_sign = -1``): on this plant more current means a larger
  drop and a lower pw, and deriving dS/dt = 0 from eq (22) with that direction gives
  lambda^-1 (dpw/dt - dpref/dt); the printed sign feeds a rising pw back as *less* current. With the tuned
  gains below the bracket is then switched off altogether (``d_gain = 0``): the 100 Hz finite difference of
  the measured pressure only adds noise;
* the feed-forward holds the drop pm - pw_ref wanted, not pm - pw (``ff_ref = 1``), a period ahead while pm
  moves (``lead_s = 0.015``);
* lambda = 200 1/s and k = 0.02 A/MPa instead of the paper's 3 and 0.1;
* no integration while pw cannot rise (``rise_thr_MPa``, ``rise_window``): an inlet valve cannot lower pw,
  so overshoot is not wound into the surface; on readings coarser than the threshold (``reading_lsb_MPa``,
  which the ECU node sets from the DBC) the rise is judged on the period's mean reading over
  ``coarse_rise_window`` periods, so that a one-step flicker does not count as one.
"""

from __future__ import annotations

import math
from collections import deque
from typing import Any

from ecu.base import I_MAX, MODE_CURRENT, MODE_OFF, Command, Controller, Measurement, register
from ecu.calibration import CalibrationTable
from ecu.lpd import default_table

MPA = 1.0e6


class _SlidingSurface:
    """S = e + lambda * integral(e) with clamped (anti-windup) integral; e in MPa."""

    def __init__(self, lam: float, int_limit: float) -> None:
        self.lam = lam
        self.int_limit = int_limit
        self.integral = 0.0

    def update(self, e: float, dt: float, freeze: bool) -> float:
        if not freeze:
            self.integral += e * dt
            lim = self.int_limit
            if self.integral > lim:
                self.integral = lim
            elif self.integral < -lim:
                self.integral = -lim
        return e + self.lam * self.integral


class _SmcBase(Controller):
    def reset(self) -> None:
        lim = self.params.get("int_limit_MPa_s", math.inf)
        self.surface = _SlidingSurface(self.params["lam"], lim)
        self._pw_prev: float | None = None
        self._ref_prev: float | None = None
        self._dpw_f = 0.0
        lsb, thr = self.params.get("reading_lsb_MPa", 0.0), self.params["rise_thr_MPa"]
        self._coarse = lsb > thr  # readings in steps coarser than the rise threshold (_stuck)
        self._rise_thr = max(thr, 0.5 * lsb) if self._coarse else thr
        window = self.params.get("coarse_rise_window", 1.0) if self._coarse else self.params.get("rise_window", 1.0)
        self._pw_hist: deque[float] = deque(maxlen=int(window) + 1)
        self._pm_hist: deque[float] = deque(maxlen=int(self.params.get("rate_window", 1.0)) + 1)
        self._sat = 0  # -1 / +1 when the previous command was clamped at 0 / I_MAX
        self._S = 0.0
        self.components = {}

    def _rates(self, meas: Measurement) -> tuple[float, float]:
        """Backward differences of pw and p_ref [MPa/s]; pw's through a first-order filter if asked."""
        T = self.period
        dpw = 0.0 if self._pw_prev is None else (meas.pw - self._pw_prev) / MPA / T
        if meas.pw_ref_rate is not None:
            dref = meas.pw_ref_rate / MPA
        else:
            dref = 0.0 if self._ref_prev is None else (meas.pw_ref - self._ref_prev) / MPA / T
        self._pw_prev, self._ref_prev = meas.pw, meas.pw_ref
        tau = self.params.get("dpw_filter_s", 0.0)
        if tau > 0.0:
            a = T / (tau + T)
            self._dpw_f += a * (dpw - self._dpw_f)
            dpw = self._dpw_f
        return dpw, dref

    def _stuck(self, meas: Measurement, e: float) -> bool:
        """An inlet valve cannot lower pw: a positive error while pw stands still is overshoot that no
        current can remove, and integrating it only winds the surface up. pw counts as standing still when
        it rose less than rise_thr_MPa over the last rise_window periods (a window, so that a slow leak
        stands out of the sensor noise).

        Readings coarser than that threshold (``reading_lsb_MPa``, the sensor signal's resolution: 10 kPa
        on the classic CAN frame) flicker by a whole step while the pressure sits near a step's edge, and
        every upward flick passed for a rise. There the rise is taken from the mean of the period's readings
        (``meas.pw_mean``, which moves by a fraction of a step as the noise dithers the edge) over
        ``coarse_rise_window`` periods, and must reach half a step."""
        h = self._pw_hist
        h.append(meas.pw_mean if self._coarse and meas.pw_mean is not None else meas.pw)
        if e <= 0.0:
            return False
        return len(h) < 2 or (h[-1] - h[0]) / MPA < self._rise_thr

    def _finish(self, i_raw: float, **terms: float) -> Command:
        i = self.clamp_current(i_raw)
        self._sat = 1 if i_raw > I_MAX else (-1 if i_raw < 0.0 else 0)
        self.components = {"i_raw": i_raw, "i": i, "S": self._S, "integral": self.surface.integral, **terms}
        return Command(MODE_CURRENT if i > 0.0 else MODE_OFF, i)


class _SmcLpdBase(_SmcBase):
    derivative_sign = 1.0  # +1: as printed; -1: corrected

    defaults = {"lam": 3.0, "k": 0.1, "int_limit_MPa_s": math.inf, "dpw_filter_s": 0.0, "d_gain": 1.0,
                "rise_thr_MPa": math.inf, "rise_window": 1.0, "reading_lsb_MPa": 0.0, "coarse_rise_window": 15.0,
                "ff_ref": 0.0, "lead_s": 0.0, "rate_window": 5.0}

    def __init__(self, table: CalibrationTable | None = None, **kw: Any) -> None:
        self.table = table or default_table()
        super().__init__(**kw)

    def line(self, meas: Measurement) -> tuple[float, float]:
        """Eq (21)'s line for this step: (slope [A/Pa], offset [A]), here the calibration table's."""
        return self.table.slope, self.table.offset

    def step(self, meas: Measurement) -> Command:
        p = self.params
        e = (meas.pw - meas.pw_ref) / MPA  # eq (23), MPa
        dpw, dref = self._rates(meas)
        slope, offset = self.line(meas)
        # Anti-windup: do not integrate while the command sits on a limit and the error pushes further.
        sat_hi = self._sat > 0 and e > 0.0
        sat_lo = self._sat < 0 and e < 0.0
        stuck = self._stuck(meas, e)
        S = self.surface.update(e, self.period, freeze=sat_hi or sat_lo or stuck)  # eq (24)
        self._S = S
        slope_mpa = slope * MPA  # A per MPa: pi Rv^2 cos^2 a / Ki
        deriv = self.derivative_sign * p["d_gain"] * (dref - dpw) / p["lam"]
        hold = (meas.pm - (meas.pw_ref if p["ff_ref"] else meas.pw)) / MPA
        if p["lead_s"] > 0.0:
            # Hold the drop wanted at the end of the period, not at its start: the valve holds a drop,
            # so while pm rises at constant current pw rises with it.
            h = self._pm_hist
            h.append(meas.pm)
            dpm = (h[-1] - h[0]) / MPA / (self.period * (len(h) - 1)) if len(h) > 1 else 0.0
            hold += p["lead_s"] * (dpm - dref)
        i_eq = slope_mpa * (deriv + hold) + offset  # eq (27)
        i_sw = p["k"] * S  # eq (29), continuous term
        return self._finish(i_eq + i_sw, e=e, i_eq=i_eq, i_sw=i_sw, deriv=deriv, dpw=dpw, dref=dref)


@register
class SmcLpdPrinted(_SmcLpdBase):
    """`smc-lpd-printed`: eq (29) exactly as printed (lambda = 3, k = 0.1)."""

    name = "smc-lpd-printed"
    derivative_sign = 1.0
    defaults = {**_SmcLpdBase.defaults}


@register
class SmcLpd(_SmcLpdBase):
    """`smc-lpd`: eq (29) with the derivative bracket's sign matched to the plant (docs/model.md)."""

    name = "smc-lpd"
    derivative_sign = -1.0
    #: the measured changes against eq (29) as printed; docs/model.md gives the RMSE of each step
    defaults = {**_SmcLpdBase.defaults, "lam": 200.0, "k": 0.02, "d_gain": 0.0, "ff_ref": 1.0,
                "rise_thr_MPa": 0.003, "rise_window": 10.0, "lead_s": 0.015}
    #: one control period of readings: its near dead-beat integral (k lambda T = 0.04 A/MPa per period, about
    #: 0.9 of an error corrected each step) otherwise turns each reading's noise into a current step
    input_window_s = 0.01


@register
class Smc(_SmcBase):
    """`smc`: sliding-mode pressure control without the linear pressure-drop feed-forward (ref. [17]).

    i = i0 + k S + eta * sat(S / phi): the current is found by the surface alone; i0 is the spring-preload
    current (the only valve knowledge the baseline keeps), the boundary layer phi avoids chatter.
    """

    name = "smc"
    defaults = {"lam": 400.0, "k": 0.02, "eta": 0.0, "phi": 0.05, "i0": 0.0856, "int_limit_MPa_s": math.inf,
                "dpw_filter_s": 0.0, "rise_thr_MPa": 0.003, "rise_window": 10.0}

    def step(self, meas: Measurement) -> Command:
        p = self.params
        e = (meas.pw - meas.pw_ref) / MPA
        dpw, _ = self._rates(meas)
        sat_hi = self._sat > 0 and e > 0.0
        sat_lo = self._sat < 0 and e < 0.0
        stuck = self._stuck(meas, e)  # same anti-windup as smc-lpd
        S = self.surface.update(e, self.period, freeze=sat_hi or sat_lo or stuck)
        self._S = S
        sat = max(-1.0, min(1.0, S / p["phi"]))
        i = p["i0"] + p["k"] * S + p["eta"] * sat
        return self._finish(i, e=e, i_sw=p["k"] * S + p["eta"] * sat)
