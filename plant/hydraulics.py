"""Valve and wheel-cylinder dynamics of one channel: the right-hand side of the paper's eqs (1)-(16).

State of a channel: spool opening x [m] (0 = seated, positive = opening, eq (1)), spool velocity v [m/s],
coil current i [A] and wheel-cylinder pressure pw [Pa]. Inputs: master pressure pm [Pa], its rate
dpm/dt [Pa/s] and the coil voltage applied by the driver [V].

Forces on the spool (eq 1): m x'' = -Fe + Fs + Fh - FB + Fc, with
  Fe = Ki i + Kxe x                                            (3)
  Fs = Ks (x0 + xm - x)                                        (4)
  FB = B x'                                                    (5)
  Fh = pi Rv^2 cos^2(a) dp - 2 Cd^2 Aj dp cos(a) (1 - Aj/A0) - rho L dq/dt     (7)-(10)
  Fc = seat / end-stop contact force: while seated it is the supportive force F_N sin(a) of eq (15); it
       vanishes at the critical open equilibrium (16).
Flow (eq 9) q = Cd Aj sqrt(2 dp / rho) with the two-regime regularisation of Ellman & Piche (1999), so
that dp <= 0 gives reverse flow and no NaN (docs/model.md, MN 5). Throttle area (7-3) Aj = kA x, capped
at the inlet section A0. Wheel cylinder (14): dpw/dt = (kw / Aw^2) q, plus the return check valve that a
real modulator has in parallel with the inlet valve (flow back to the master cylinder when pw > pm).
Coil: L di/dt = V - R(T) i.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from plant.params import ValveParams, WheelParams


@dataclass(frozen=True)
class ChannelConstants:
    """Derived constants of one channel, computed once so that the 1 kHz path does only arithmetic."""

    m: float
    Ki: float
    Kxe: float
    Ks: float
    x0_xm: float
    xm: float
    B: float
    A_st: float
    kA: float
    A0: float
    cos_a: float
    flow_k: float  #: Cd sqrt(2 / rho)
    two_cd2: float  #: 2 Cd^2
    rho_L: float
    dpt2: float  #: square of the orifice transition pressure
    k_c: float
    c_c: float
    L_coil: float
    inv_C: float  #: kw / Aw^2 [Pa/m^3]
    cv_k: float  #: Cd * A_check * sqrt(2 / rho)
    cv_crack: float

    @classmethod
    def build(cls, valve: ValveParams, wheel: WheelParams) -> ChannelConstants:
        return cls(
            m=valve.m,
            Ki=valve.Ki,
            Kxe=valve.Kxe,
            Ks=valve.Ks,
            x0_xm=valve.x0 + valve.xm,
            xm=valve.xm,
            B=valve.B,
            A_st=valve.A_static,
            kA=valve.Aj_per_x,
            A0=valve.A0,
            cos_a=math.cos(valve.alpha),
            flow_k=valve.Cd * math.sqrt(2.0 / valve.rho),
            two_cd2=2.0 * valve.Cd**2,
            rho_L=valve.rho * valve.L_damp,
            dpt2=valve.dp_transition**2,
            k_c=valve.k_contact,
            c_c=valve.c_contact,
            L_coil=valve.L_coil,
            inv_C=1.0 / wheel.capacitance,
            cv_k=valve.Cd * wheel.check_area * math.sqrt(2.0 / valve.rho),
            cv_crack=wheel.check_crack,
        )


def derivatives(
    c: ChannelConstants, x: float, v: float, i: float, pw: float, pm: float, dpm: float, volt: float, R: float
) -> tuple[float, float, float, float]:
    """Time derivatives (dx, dv, di, dpw) of one channel. Pure arithmetic, no allocation beyond the tuple."""
    dp = pm - pw
    # Throttle area (7-3), zero while seated, capped at the inlet section.
    if x <= 0.0:
        aj = 0.0
        daj = 0.0
    else:
        aj = c.kA * x
        daj = c.kA
        if aj > c.A0:
            aj = c.A0
            daj = 0.0
    # Two-regime orifice law: q = flow_k * Aj * dp / (dp^2 + dpt^2)^(1/4)  ~ eq (9) for |dp| >> dpt.
    r2 = dp * dp + c.dpt2
    r4 = math.sqrt(math.sqrt(r2))
    g = dp / r4  # ~ sign(dp) sqrt(|dp|)
    q = c.flow_k * aj * g
    # Return check valve (opens when the wheel side is higher by its cracking pressure).
    dpc = -dp - c.cv_crack
    q_cv = 0.0
    if dpc > 0.0:
        q_cv = c.cv_k * dpc / math.sqrt(math.sqrt(dpc * dpc + c.dpt2))
    dpw = c.inv_C * (q - q_cv)  # eq (14)
    # dq/dt for the transient force (8): through the opening velocity and through d(dp)/dt.
    dg_ddp = (0.5 * dp * dp + c.dpt2) / (r2 * r4)
    dq = c.flow_k * (daj * v * g + aj * dg_ddp * (dpm - dpw))
    fe = c.Ki * i + c.Kxe * x  # (3)
    fs = c.Ks * (c.x0_xm - x)  # (4)
    fh = c.A_st * dp - c.two_cd2 * aj * dp * c.cos_a * (1.0 - aj / c.A0) - c.rho_L * dq  # (10)
    fb = c.B * v  # (5)
    acc = (-fe + fs + fh - fb + contact_force(c, x, v)) / c.m  # (1)
    di = (volt - R * i) / c.L_coil
    return v, acc, di, dpw


def contact_force(c: ChannelConstants, x: float, v: float) -> float:
    """Seat (x < 0) and end stop (x > xm): one-sided penalty contact, pushing only, never pulling."""
    if x < 0.0:
        fc = -c.k_c * x - c.c_c * v
        return fc if fc > 0.0 else 0.0
    if x > c.xm:
        fc = -c.k_c * (x - c.xm) - c.c_c * v
        return fc if fc < 0.0 else 0.0
    return 0.0


def flow(c: ChannelConstants, x: float, pm: float, pw: float) -> float:
    """Net flow into the wheel cylinder [m^3/s] (valve minus return check valve)."""
    dp = pm - pw
    aj = 0.0 if x <= 0.0 else min(c.kA * x, c.A0)
    q = c.flow_k * aj * dp / math.sqrt(math.sqrt(dp * dp + c.dpt2))
    dpc = -dp - c.cv_crack
    if dpc > 0.0:
        q -= c.cv_k * dpc / math.sqrt(math.sqrt(dpc * dpc + c.dpt2))
    return q


def seat_force(c: ChannelConstants, x: float, v: float) -> float:
    """Supportive force of the seat along the axis, F_N sin(a) of eq (15) [N]; 0 when lifted."""
    if x >= 0.0:
        return 0.0
    return max(0.0, -c.k_c * x - c.c_c * v)
