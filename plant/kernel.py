"""The plant's inner loop: one channel advanced through the substeps of one tick (eqs (1)-(16) written out).

This module is the part of the plant that is worth compiling. It is plain, fully typed Python, and the same
file is compiled with mypyc when the package is installed (``setup.py``; a C compiler is needed). When the
build cannot compile it, or with ``HIL_PURE_PYTHON=1`` at install time, Python runs this file as it is.
Compiled or not, the arithmetic is the same IEEE double operations in the same order (the build turns off
floating-point contraction), so the scalar plant's results are bit-identical either way; a test checks it.
``COMPILED`` tells which one was imported.

The update is the semi-implicit Euler step of :mod:`plant.model` (spool: symplectic Euler, contact spring
and damper implicit; wheel pressure: explicit Euler; coil: exact exponential toward V/R).
"""

from __future__ import annotations

from math import sqrt


def advance(
    x: float, v: float, i: float, pw: float,
    pm_a: float, dpm: float, h: float, nsub: int, i_inf: float, decay: float,
    kA: float, A0: float, flow_k: float, dpt2: float, inv_C: float, cv_k: float, cv_crack: float, Ki: float,
    A_st: float, rho_L: float, B: float, f0: float, ks_kxe: float, flow_cos: float, inv_m: float, xm: float,
    k_c: float, c_c: float, km: float, den: float,
) -> tuple[float, float, float, float]:
    """``nsub`` substeps of length ``h`` of one channel; returns the new (x, v, i, pw).

    The master pressure is linear over the tick: pm_a at its start, slope dpm. The constants are those of
    :class:`plant.hydraulics.ChannelConstants`, folded as in ``Plant.set_temperature``.
    """
    for k in range(nsub):
        dp = pm_a + dpm * (k * h) - pw
        if x <= 0.0:
            aj = 0.0
            daj = 0.0
        else:
            aj = kA * x
            daj = kA
            if aj > A0:
                aj = A0
                daj = 0.0
        dp2 = dp * dp
        r2 = dp2 + dpt2
        r4 = sqrt(sqrt(r2))
        g = dp / r4
        q = flow_k * aj * g  # (9), regularised
        dpc = -dp - cv_crack
        if dpc > 0.0:  # the return check valve
            q -= cv_k * dpc / sqrt(sqrt(dpc * dpc + dpt2))
        dpw = inv_C * q  # (14)
        dq = flow_k * (daj * v * g + aj * (0.5 * dp2 + dpt2) / (r2 * r4) * (dpm - dpw))
        # -Fe + Fs + Fh - FB of eq (1), with (3), (4), (10), (5)
        f = (-Ki * i + f0 - ks_kxe * x + A_st * dp - flow_cos * aj * dp * (1.0 - aj / A0)
             - rho_L * dq - B * v)
        if 0.0 <= x <= xm:
            v += h * f * inv_m
            x += h * v
        else:  # seat or end stop: the contact spring and damper taken implicitly, stable at any h
            wall = 0.0 if x < 0.0 else xm
            a_free = f * inv_m
            v_new = (v + h * (a_free - km * (x - wall))) / den
            fc1 = -k_c * (x + h * v_new - wall) - c_c * v_new
            if (wall == 0.0 and fc1 < 0.0) or (wall != 0.0 and fc1 > 0.0):
                v_new = v + h * a_free  # it would pull: the spool leaves the wall
            v = v_new
            x += h * v
        pw += h * dpw
        i = i_inf + (i - i_inf) * decay
    return x, v, i, pw


def _compiled() -> bool:
    # a compiled module has no Python code objects behind its functions
    return not hasattr(advance, "__code__")


COMPILED: bool = _compiled()
