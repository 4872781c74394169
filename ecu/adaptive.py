"""`smc-lpd-adaptive`: the sliding-mode law of eq (29) with eq (21)'s line identified online, per channel.

Eq (21) says that in the valve's critical open equilibrium the pressure drop across it is a straight line of
the coil current: dp = (Ki i - Ks (x0 + xm)) / (pi Rv^2 cos^2 a), or i = offset + slope * dp. The paper
measures the line once, on one valve (Fig 7), and Figs 12 and 16 show why that is not enough: another valve
of the same type, or the same valve at another temperature, has another line, and the feed-forward of eq
(27) then holds the wrong drop. This law starts from the table it is given and identifies the line of the
valve actually on its channel from the points the valve passes through while it works.

Which samples lie on the line: the valve is in its critical open equilibrium when it is energised and the
wheel pressure rises through it while a drop stands across it (flow passes, the spool floats at the edge of
its seat). The wheel pressure's rise over ``id_window`` periods must exceed ``id_rise_MPa_s`` (a window,
so that the sensor noise does not pass as a rise), the drop ``id_drop_MPa``, and the current the law held over
that window must be steady (within ``id_di_mA``): a closed valve (wheel pressure held) says nothing about the
line, and a fully open one (current below the preload) holds no drop to speak of at these flows.

How: recursive least squares with exponential forgetting (``forget`` per accepted sample) of the drop on
the current, dp = a + b i, so that the noisy quantity (the drop, from two pressure sensors) is the one
regressed and the estimate is not biased by it; slope = 1 / b, offset = -a / b. The estimate starts at the
table's line, with a covariance that lets about a second of good samples move it; it is bounded to
``bound_frac`` of the table's slope and ``bound_mA`` of its offset (a projection: a step out of bounds is
clipped to them), and the covariance's trace is capped so that long stretches without excitation do not
make one sample jump the line. The identification's state is in :attr:`components`: ``id_slope_mA_MPa``,
``id_offset_mA``, ``id_samples``, ``id_trace``.

Pure: no clock, no I/O; SI inside (Pa, A), MPa and mA in the components.
"""

from __future__ import annotations

import math
from collections import deque
from typing import Any

from core.errors import ConfigError
from ecu.base import MODE_CURRENT, Command, Measurement, register
from ecu.smc import MPA, SmcLpd

__all__ = ["SmcLpdAdaptive"]

MA = 1.0e-3


@register
class SmcLpdAdaptive(SmcLpd):
    """`smc-lpd-adaptive`: `smc-lpd` whose eq (21) line is identified online (RLS with forgetting)."""

    name = "smc-lpd-adaptive"
    defaults = {**SmcLpd.defaults, "forget": 0.99, "id_window": 5.0, "id_rise_MPa_s": 0.3, "id_drop_MPa": 0.1,
                "id_di_mA": 5.0, "p0": 1.0, "trace_max": 10.0, "bound_frac": 0.5, "bound_mA": 30.0}

    def __init__(self, **kw: Any) -> None:
        super().__init__(**kw)
        f = self.params["forget"]
        if not 0.5 <= f <= 1.0:
            raise ConfigError(f"controller {self.name!r}: parameter forget={f:g} must be in 0.5..1 "
                              "(1: no forgetting; 0.99: about 100 samples of memory)")
        if self.params["bound_frac"] >= 1.0:
            raise ConfigError(f"controller {self.name!r}: parameter bound_frac={self.params['bound_frac']:g} "
                              "must be below 1 (the slope stays within (1 -+ bound_frac) x the table's)")

    def reset(self) -> None:
        """Forget the sliding surface and the sample window; keep the identified line (it is the valve's, not
        the transient's: a sensor timeout or a lost demand must not throw it away). :meth:`forget_line`
        goes back to the table."""
        super().reset()
        self._hist: deque[tuple[float, float, float]] = deque(maxlen=int(self.params["id_window"]) + 1)
        self._i_prev: float | None = None
        if not hasattr(self, "_line"):
            self.forget_line()

    def forget_line(self) -> None:
        """Start the identification again from the table's line."""
        slope, offset = self.table.slope, self.table.offset
        # dp [MPa] = a + b * i [A]: the table's line, inverted
        b = 1.0 / (slope * MPA)
        self._theta = [-offset * b, b]
        p0 = self.params["p0"]
        # a start covariance in the regression's own scale: b is about 23 MPa/A, i about 0.1 A
        self._P = [[p0, 0.0], [0.0, p0 * 1e4]]
        self._samples = 0
        self._line = (slope, offset)

    def line(self, meas: Measurement) -> tuple[float, float]:
        before = self._line
        self._identify(meas)
        after = self._line
        if after != before:
            # Bumpless: the sliding surface's integral had been making up for the old line's error at this
            # operating point; move that share into the feed-forward, so the command does not jump when the
            # line does (the integral's share of the current is k * lambda * integral, eq (29)).
            gain = self.params["k"] * self.params["lam"]  # A per (MPa s)
            if gain > 0.0:
                dp = max(meas.pm - meas.pw_ref, 0.0)
                di = (after[1] - before[1]) + (after[0] - before[0]) * dp
                self.surface.integral -= di / gain
        return self._line

    def _identify(self, meas: Measurement) -> None:
        """Feed this step's measurement and the current held over the last period to the estimator."""
        p = self.params
        h = self._hist
        h.append((meas.pw, meas.pm, -1.0 if self._i_prev is None else self._i_prev))
        if len(h) < h.maxlen:  # type: ignore[operator]
            return
        currents = [c for _, _, c in h][1:]  # the currents held over the window's periods
        if min(currents) <= 0.0:
            return  # de-energised, or the first period: the valve was not modulating
        total = 0.0
        for c in currents:  # left to right (sum() of floats rounds otherwise from Python 3.12 on)
            total += c
        i = total / len(currents)
        if (max(currents) - min(currents)) > p["id_di_mA"] * MA:
            return
        span = self.period * (len(h) - 1)
        rise = (h[-1][0] - h[0][0]) / MPA / span
        if rise < p["id_rise_MPa_s"]:
            return  # the wheel pressure stands: the valve is closed (or the master falls)
        dp = (meas.pm - meas.pw) / MPA
        if dp < p["id_drop_MPa"]:
            return
        self._rls(i, dp)

    def _rls(self, i: float, dp: float) -> None:
        p = self.params
        lam = p["forget"]
        th, P = self._theta, self._P
        phi = (1.0, i)
        Pphi = (P[0][0] * phi[0] + P[0][1] * phi[1], P[1][0] * phi[0] + P[1][1] * phi[1])
        denom = lam + phi[0] * Pphi[0] + phi[1] * Pphi[1]
        k = (Pphi[0] / denom, Pphi[1] / denom)
        err = dp - (th[0] + th[1] * i)
        a, b = th[0] + k[0] * err, th[1] + k[1] * err
        P = [[(P[r][c] - k[r] * Pphi[c]) / lam for c in range(2)] for r in range(2)]
        trace = P[0][0] + P[1][1] / 1e4
        cap = p["trace_max"]
        if trace > cap:
            P = [[v * cap / trace for v in row] for row in P]
        self._P = P
        # back to eq (21)'s line, projected into the bounds around the table's
        if b <= 0.0 or not (math.isfinite(a) and math.isfinite(b)):
            return
        slope, offset = 1.0 / (b * MPA), -a / b
        t_slope, t_offset = self.table.slope, self.table.offset
        lo, hi = t_slope * (1.0 - p["bound_frac"]), t_slope * (1.0 + p["bound_frac"])
        slope = min(max(slope, lo), hi)
        bound = p["bound_mA"] * MA
        offset = min(max(offset, t_offset - bound), t_offset + bound)
        self._line = (slope, offset)
        b = 1.0 / (slope * MPA)
        self._theta = [-offset * b, b]
        self._samples += 1

    def step(self, meas: Measurement) -> Command:
        cmd = super().step(meas)
        self._i_prev = cmd.current if cmd.mode == MODE_CURRENT else 0.0
        slope, offset = self._line
        self.components.update(
            id_slope_mA_MPa=slope * MPA / MA, id_offset_mA=offset / MA, id_samples=float(self._samples),
            id_trace=self._P[0][0] + self._P[1][1] / 1e4)
        return cmd
