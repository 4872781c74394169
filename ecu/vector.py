"""The control laws stepped for many channels at once (numpy arrays), for the tolerance campaign.

Each class here is the scalar law of the same name (``ecu.pwm``, ``ecu.lpd``, ``ecu.smc``) written over
arrays: one element per valve, the same expressions in the same order, so every element's command is the
one the scalar law gives, to the bit (``tests/test_vector_laws.py`` steps both side by side). The scalar law
is built once to check the parameters and to hold them; only its parameters and table are used.

Only what the campaign feeds is covered: the reference's rate is always given (``Measurement.pw_ref_rate``),
and the temperature is not an input of these laws. A law without a vector form here gets None from
:func:`vector_law`, and the campaign steps the scalar law per valve.
"""

from __future__ import annotations

from collections import deque
from typing import Any

import numpy as np

from ecu.base import I_MAX, MODE_CURRENT, MODE_OFF, MODE_PWM, make_controller

MPA = 1.0e6

__all__ = ["VECTOR_LAWS", "VectorLaw", "vector_law"]

Arrays = tuple[np.ndarray, np.ndarray, np.ndarray]  #: (mode, current [A], duty) per channel


class VectorLaw:
    """``n`` channels of one law: ``step(pm, pw, ref, ref_rate)`` -> (mode, current, duty) arrays."""

    name = ""

    def __init__(self, n: int, **kw: Any) -> None:
        self.proto = make_controller(self.name, **kw)  # the parameter checks and defaults of the scalar law
        self.p = self.proto.params
        self.T = self.proto.period
        self.n = n
        self.reset()

    def reset(self) -> None:
        raise NotImplementedError

    def step(self, pm: np.ndarray, pw: np.ndarray, ref: float, ref_rate: float) -> Arrays:
        raise NotImplementedError


def _pymin(a: Any, b: Any) -> Any:
    """Python's ``min(a, b)`` element by element (b only where b < a: NaN handled as min() handles it)."""
    return np.where(b < a, b, a)


def _pymax(a: Any, b: Any) -> Any:
    """Python's ``max(a, b)`` element by element (b only where b > a)."""
    return np.where(b > a, b, a)


def _clamp_current(i: np.ndarray) -> np.ndarray:
    return _pymin(_pymax(i, 0.0), I_MAX)  # Controller.clamp_current: min(max(i, 0.0), I_MAX)


class VectorPwm(VectorLaw):
    """`pwm` (ecu.pwm.PwmPressure) over arrays."""

    name = "pwm"

    def reset(self) -> None:
        self.integral = np.zeros(self.n)
        self._pw_hist: deque[np.ndarray] = deque(maxlen=int(self.p["rise_window"]) + 1)

    def step(self, pm: np.ndarray, pw: np.ndarray, ref: float, ref_rate: float) -> Arrays:
        p = self.p
        T = self.T
        dref = ref_rate
        e = (ref - pw) / MPA
        lim = p["int_limit_MPa_s"]
        h = self._pw_hist
        h.append(pw.copy())
        if len(h) < 2:
            stuck = e < 0.0
        else:
            stuck = (e < 0.0) & ((h[-1] - h[0]) / MPA < p["rise_thr_MPa"])
        self.integral = np.where(stuck, self.integral, _pymax(-lim, _pymin(lim, self.integral + e * T)))
        wanted = (p["kp"] * e + p["ki"] * self.integral) * MPA + dref * T
        dp = pm - pw
        pos = dp > 0.0
        rate = np.where(pos, p["g"] * np.sqrt(np.where(pos, dp, 0.0)), 0.0)
        ok = (wanted > 0.0) & (rate > 0.0)
        open_frac = np.where(ok, _pymin(1.0, wanted / np.where(ok, rate * T, 1.0)), 0.0)
        open_frac = np.where(open_frac < p["min_open"], 0.0, open_frac)
        n = self.n
        return np.full(n, int(MODE_PWM)), np.full(n, p["i_on"]), 1.0 - open_frac


class VectorOpenLoopLpd(VectorLaw):
    """`ol-lpd` (ecu.lpd.OpenLoopLPD) over arrays."""

    name = "ol-lpd"

    def reset(self) -> None:
        pass

    def step(self, pm: np.ndarray, pw: np.ndarray, ref: float, ref_rate: float) -> Arrays:
        table = self.proto.table  # type: ignore[attr-defined]
        dp_des = pm - ref
        i = np.where(dp_des <= 0.0, 0.0, _clamp_current(table.offset + table.slope * dp_des))
        return np.where(i > 0.0, int(MODE_CURRENT), int(MODE_OFF)), i, np.zeros(self.n)


class _VectorSmcBase(VectorLaw):
    """The state the sliding-mode laws share (ecu.smc._SmcBase): surface, rates, windows, saturation."""

    def reset(self) -> None:
        n = self.n
        self.integral = np.zeros(n)
        self._lim = self.p.get("int_limit_MPa_s", np.inf)
        self._pw_prev: np.ndarray | None = None
        self._dpw_f = np.zeros(n)
        # as _SmcBase.reset; these arrays carry no period mean, so coarse readings only change the window
        lsb, thr = self.p.get("reading_lsb_MPa", 0.0), self.p["rise_thr_MPa"]
        self._coarse = lsb > thr
        self._rise_thr = max(thr, 0.5 * lsb) if self._coarse else thr
        window = self.p.get("coarse_rise_window", 1.0) if self._coarse else self.p.get("rise_window", 1.0)
        self._pw_hist: deque[np.ndarray] = deque(maxlen=int(window) + 1)
        self._pm_hist: deque[np.ndarray] = deque(maxlen=int(self.p.get("rate_window", 1.0)) + 1)
        self._sat = np.zeros(n, dtype=int)

    def _dpw(self, pw: np.ndarray) -> np.ndarray:
        T = self.T
        dpw = np.zeros(self.n) if self._pw_prev is None else (pw - self._pw_prev) / MPA / T
        self._pw_prev = pw.copy()
        tau = self.p.get("dpw_filter_s", 0.0)
        if tau > 0.0:
            a = T / (tau + T)
            self._dpw_f = self._dpw_f + a * (dpw - self._dpw_f)
            dpw = self._dpw_f
        return dpw

    def _surface(self, pw: np.ndarray, e: np.ndarray) -> np.ndarray:
        """The anti-windup freeze (saturation, pw standing still) and S = e + lambda integral(e), eq (24)."""
        h = self._pw_hist
        h.append(pw.copy())
        pos = ~(e <= 0.0)  # _SmcBase._stuck returns False only where e <= 0 (a NaN error goes on)
        if len(h) < 2:
            stuck = pos
        else:
            stuck = pos & ((h[-1] - h[0]) / MPA < self._rise_thr)
        freeze = ((self._sat > 0) & (e > 0.0)) | ((self._sat < 0) & (e < 0.0)) | stuck
        lim = self._lim
        nxt = self.integral + e * self.T
        nxt = np.where(nxt > lim, lim, np.where(nxt < -lim, -lim, nxt))
        self.integral = np.where(freeze, self.integral, nxt)
        return e + self.p["lam"] * self.integral

    def _finish(self, i_raw: np.ndarray) -> Arrays:
        i = _clamp_current(i_raw)
        self._sat = np.where(i_raw > I_MAX, 1, np.where(i_raw < 0.0, -1, 0))
        return np.where(i > 0.0, int(MODE_CURRENT), int(MODE_OFF)), i, np.zeros(self.n)


class VectorSmcLpd(_VectorSmcBase):
    """`smc-lpd` (ecu.smc.SmcLpd): eq (29) with the feed-forward of eq (27), over arrays."""

    name = "smc-lpd"

    def _line(self, pm: np.ndarray, pw: np.ndarray, ref: float) -> tuple[Any, Any]:
        """Eq (21)'s line for this step (ecu.smc._SmcLpdBase.line): the table's."""
        table = self.proto.table  # type: ignore[attr-defined]
        return table.slope, table.offset

    def step(self, pm: np.ndarray, pw: np.ndarray, ref: float, ref_rate: float) -> Arrays:
        p = self.p
        e = (pw - ref) / MPA  # eq (23)
        dpw = self._dpw(pw)
        dref = ref_rate / MPA
        slope, offset = self._line(pm, pw, ref)
        S = self._surface(pw, e)
        slope_mpa = slope * MPA
        deriv = self.proto.derivative_sign * p["d_gain"] * (dref - dpw) / p["lam"]  # type: ignore[attr-defined]
        hold = (pm - (ref if p["ff_ref"] else pw)) / MPA
        if p["lead_s"] > 0.0:
            h = self._pm_hist
            h.append(pm.copy())
            dpm = (h[-1] - h[0]) / MPA / (self.T * (len(h) - 1)) if len(h) > 1 else np.zeros(self.n)
            hold = hold + p["lead_s"] * (dpm - dref)
        i_eq = slope_mpa * (deriv + hold) + offset  # eq (27)
        return self._finish(i_eq + p["k"] * S)  # eq (29)


class VectorSmcLpdAdaptive(VectorSmcLpd):
    """`smc-lpd-adaptive` (ecu.adaptive.SmcLpdAdaptive): eq (21)'s line identified per channel, over arrays."""

    name = "smc-lpd-adaptive"

    def reset(self) -> None:
        super().reset()
        n = self.n
        table = self.proto.table  # type: ignore[attr-defined]
        slope, offset = table.slope, table.offset
        b = 1.0 / (slope * MPA)
        self._a = np.full(n, -offset * b)
        self._b = np.full(n, b)
        p0 = self.p["p0"]
        self._P = [np.full(n, p0), np.zeros(n), np.zeros(n), np.full(n, p0 * 1e4)]  # P00, P01, P10, P11
        self.samples = np.zeros(n, dtype=int)
        self._slope = np.full(n, slope)
        self._offset = np.full(n, offset)
        self._hist: deque[tuple[np.ndarray, np.ndarray, np.ndarray]] = deque(maxlen=int(self.p["id_window"]) + 1)
        self._i_prev = np.full(n, -1.0)  # the scalar law's "no period yet"

    def _line(self, pm: np.ndarray, pw: np.ndarray, ref: float) -> tuple[Any, Any]:
        before_s, before_o = self._slope, self._offset
        self._identify(pm, pw)
        changed = (self._slope != before_s) | (self._offset != before_o)
        gain = self.p["k"] * self.p["lam"]
        if gain > 0.0 and changed.any():  # bumpless, as SmcLpdAdaptive.line
            dp = _pymax(pm - ref, 0.0)
            di = (self._offset - before_o) + (self._slope - before_s) * dp
            self.integral = np.where(changed, self.integral - di / gain, self.integral)
        return self._slope, self._offset

    def _identify(self, pm: np.ndarray, pw: np.ndarray) -> None:
        p = self.p
        h = self._hist
        h.append((pw.copy(), pm.copy(), self._i_prev.copy()))
        if len(h) < (h.maxlen or 0):
            return
        currents = [c for _, _, c in h][1:]
        lo = currents[0]
        hi = currents[0]
        total = currents[0]  # summed left to right, as SmcLpdAdaptive._identify does
        for c in currents[1:]:
            lo = _pymin(lo, c)
            hi = _pymax(hi, c)
            total = total + c
        i = total / len(currents)
        span = self.T * (len(h) - 1)
        rise = (h[-1][0] - h[0][0]) / MPA / span
        dp = (pm - pw) / MPA
        ok = (lo > 0.0) & ~((hi - lo) > p["id_di_mA"] * 1.0e-3)  # energised, at a steady current
        ok &= ~(rise < p["id_rise_MPa_s"]) & ~(dp < p["id_drop_MPa"])  # the wheel rises through a standing drop
        if ok.any():
            self._rls(ok, i, dp)

    def _rls(self, ok: np.ndarray, i: np.ndarray, dp: np.ndarray) -> None:
        p = self.p
        lam = p["forget"]
        a, b = self._a, self._b
        P00, P01, P10, P11 = self._P
        Pphi0 = P00 * 1.0 + P01 * i
        Pphi1 = P10 * 1.0 + P11 * i
        denom = lam + 1.0 * Pphi0 + i * Pphi1
        k0 = Pphi0 / denom
        k1 = Pphi1 / denom
        err = dp - (a + b * i)
        a2, b2 = a + k0 * err, b + k1 * err
        N00 = (P00 - k0 * Pphi0) / lam
        N01 = (P01 - k0 * Pphi1) / lam
        N10 = (P10 - k1 * Pphi0) / lam
        N11 = (P11 - k1 * Pphi1) / lam
        trace = N00 + N11 / 1e4
        cap = p["trace_max"]
        over = trace > cap
        N = [np.where(over, v * cap / np.where(over, trace, 1.0), v) for v in (N00, N01, N10, N11)]
        self._P = [np.where(ok, new, old) for new, old in zip(N, self._P)]
        with np.errstate(divide="ignore", invalid="ignore"):
            good = ok & (b2 > 0.0) & np.isfinite(a2) & np.isfinite(b2)
            slope = 1.0 / (np.where(good, b2, 1.0) * MPA)
            offset = -a2 / np.where(good, b2, 1.0)
        table = self.proto.table  # type: ignore[attr-defined]
        t_slope, t_offset = table.slope, table.offset
        lo, hi = t_slope * (1.0 - p["bound_frac"]), t_slope * (1.0 + p["bound_frac"])
        slope = _pymin(_pymax(slope, lo), hi)
        bound = p["bound_mA"] * 1.0e-3
        offset = _pymin(_pymax(offset, t_offset - bound), t_offset + bound)
        self._slope = np.where(good, slope, self._slope)
        self._offset = np.where(good, offset, self._offset)
        bb = 1.0 / (self._slope * MPA)
        self._a = np.where(good, -self._offset * bb, self._a)
        self._b = np.where(good, bb, self._b)
        self.samples = self.samples + good

    def step(self, pm: np.ndarray, pw: np.ndarray, ref: float, ref_rate: float) -> Arrays:
        mode, cur, duty = super().step(pm, pw, ref, ref_rate)
        self._i_prev = np.where(mode == int(MODE_CURRENT), cur, 0.0)
        return mode, cur, duty


class VectorSmcLpdPrinted(VectorSmcLpd):
    name = "smc-lpd-printed"


class VectorSmc(_VectorSmcBase):
    """`smc` (ecu.smc.Smc): the sliding-mode baseline without the eq (21) feed-forward, over arrays."""

    name = "smc"

    def step(self, pm: np.ndarray, pw: np.ndarray, ref: float, ref_rate: float) -> Arrays:
        p = self.p
        e = (pw - ref) / MPA
        self._dpw(pw)
        S = self._surface(pw, e)
        sat = _pymax(-1.0, _pymin(1.0, S / p["phi"]))
        return self._finish(p["i0"] + p["k"] * S + p["eta"] * sat)


VECTOR_LAWS: dict[str, type[VectorLaw]] = {
    cls.name: cls for cls in (VectorPwm, VectorOpenLoopLpd, VectorSmcLpd, VectorSmcLpdAdaptive, VectorSmcLpdPrinted,
                              VectorSmc)
}


def vector_law(name: str, n: int, **kw: Any) -> VectorLaw | None:
    """The vector form of law ``name`` for ``n`` channels, or None where there is none (step the scalar law)."""
    cls = VECTOR_LAWS.get(name)
    return None if cls is None else cls(n, **kw)
