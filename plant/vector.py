"""The channel dynamics of plant/hydraulics.py vectorised with numpy: N valves stepped at once.

Same equations ((1)-(16), see plant/hydraulics.py) and the same integrator as the scalar `Plant` (semi-implicit
Euler on the spool with the seat / end-stop contact taken implicitly, exact exponential on the coil, explicit
Euler on the wheel pressure, `PlantConfig().substeps` substeps per tick), so both give the same trajectories
to rounding; tests/test_vector.py checks it. Used for Monte Carlo tolerance campaigns, where thousands of
valves run the same scenario.

Why the code looks the way it does (the speed target is 2e6 valve steps per second, docs/performance.md):

* numpy spends about a microsecond per call beside the arithmetic, so the substep is written as a fixed
  sequence of in-place ufuncs on preallocated float64 buffers (``out=``), no temporaries, no ``np.where``
  (a masked ufunc is 5-10x slower than a plain one here);
* the constants are folded once: every force term is pre-multiplied by h/m so the loop produces the new
  velocity directly; a parameter equal for every valve is kept as a Python float (array * scalar reads one
  array instead of two);
* the coil current, whose voltage is held for the whole tick, is taken in closed form
  i_k = i_inf + (i_0 - i_inf) decay^k with the powers of decay tabulated once;
* the contact update uses that the implicit velocity equals v_free + (h/m) F_contact: the contact applies
  where that correction pushes the spool out of the wall (correction * penetration < 0), which is the scalar
  plant's "it would pull" test without branches;
* the return check valve opens only when a wheel is above the master pressure by its cracking pressure,
  which one reduction (``dp.min()``) rules out in most substeps.

These rearrangements change results only in the last bits; at exact ties (a spool exactly at x = 0, a contact
force exactly 0) the branchless form may pick the other, equally valid side of the scalar plant's branch.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence

import numpy as np

from core.command import ValveMode
from plant.driver import on_voltage_array, pwm_on_ticks_array
from plant.hydraulics import ChannelConstants
from plant.params import PlantConfig, ValveParams, WheelParams
from plant.profiles import Profile

__all__ = ["VectorChannels", "VectorPlant"]

Coef = float | np.ndarray


def _fold(values: np.ndarray) -> Coef:
    """A Python float when every valve has the same value (cheaper in the loop), else a contiguous array."""
    if values.size and np.all(values == values[0]):
        return float(values[0])
    return np.ascontiguousarray(values, dtype=np.float64)


class VectorChannels:
    """N independent channels (valve + wheel cylinder), each with its own parameters and temperature.

    The state arrays ``x``, ``v``, ``i``, ``pw`` (SI units, as in ``plant.model.ChannelState``) are updated in
    place by :meth:`step`; copy them to keep a snapshot.
    """

    def __init__(
        self,
        valves: Sequence[ValveParams],
        wheel: WheelParams | None = None,
        temperature_C: float | Sequence[float] | np.ndarray = 20.0,
        tick: float = 1.0e-3,
        substeps: int | None = None,
    ) -> None:
        wheel = wheel or WheelParams()
        substeps = PlantConfig().substeps if substeps is None else int(substeps)
        if substeps < 1:
            raise ValueError(f"substeps must be >= 1, got {substeps}")
        consts = [ChannelConstants.build(v, wheel) for v in valves]
        self.n = n = len(consts)
        if n == 0:
            raise ValueError("VectorChannels needs at least one valve")
        #: the per-valve constants of plant.hydraulics.ChannelConstants, one array each
        self.constants: dict[str, np.ndarray] = {
            f.name: np.array([getattr(c, f.name) for c in consts], dtype=np.float64)
            for f in dataclasses.fields(ChannelConstants)
        }
        self.xm = self.constants["xm"]
        temps = np.broadcast_to(np.asarray(temperature_C, dtype=np.float64), (n,))
        self.R = np.array([v.resistance(float(t)) for v, t in zip(valves, temps)])
        self.Rcal = np.array([v.R20 for v in valves])
        self.V_supply = np.array([v.V_supply for v in valves])
        self.tick = tick
        self.substeps = substeps
        h = tick / substeps
        self.h = h
        # math.exp per valve, as the scalar plant computes it, so that the coil matches to the last bit
        self.decay = np.array([math.exp(-R * h / k.L_coil) for R, k in zip(self.R.tolist(), consts)])
        self._build_coefficients()
        self._buffers()
        self.x = np.empty(n)
        self.v = np.empty(n)
        self.i = np.empty(n)
        self.pw = np.empty(n)
        self.reset()

    # --- set-up ------------------------------------------------------------------------------------------
    def _build_coefficients(self) -> None:
        c = self.constants
        h = self.h
        hm = h / c["m"]  # every force is turned into a velocity increment once, here
        km = c["k_c"] / c["m"]
        den = 1.0 + h * c["c_c"] / c["m"] + h * h * km
        fold = _fold
        self._kA = fold(c["kA"])
        self._A0 = fold(c["A0"])
        self._dpt2 = fold(c["dpt2"])
        self._xm = fold(c["xm"])
        self._crack = fold(c["cv_crack"])
        self._crack_min = float(np.min(c["cv_crack"]))
        self._q_h = fold(h * c["inv_C"] * c["flow_k"])  # h dpw/dt per unit (Aj * g), eq (9), (14)
        self._cv_h = fold(h * c["inv_C"] * c["cv_k"])  # the same for the return check valve
        self._hKi = fold(hm * c["Ki"])  # coil force (3)
        self._hf0 = fold(hm * c["Ks"] * c["x0_xm"])  # spring force at the seat, (4)
        self._v_keep = fold(1.0 - hm * c["B"])  # viscous damping (5)
        self._x_gain = fold(hm * (c["Ks"] + c["Kxe"]))  # spring and displacement force
        self._hA_st = fold(hm * c["A_st"])  # static pressure force (7-1)
        flow_cos = c["two_cd2"] * c["cos_a"]
        self._hfc = fold(hm * flow_cos)  # steady flow force (7-2): hfc Aj dp (1 - Aj / A0)
        self._hfcA = fold(hm * flow_cos / c["A0"])
        # transient flow force (8): -rho L dq/dt, dq/dt = flow_k (daj v g + Aj g' (dpm - dpw)),
        # g' = (0.5 dp^2 + dpt2) / (r2 r4) = 0.5 (r2 + dpt2) / (r2 r4); (dpm - dpw) enters as h (dpm - dpw)
        self._hrd = fold(hm * c["rho_L"] * c["flow_k"] * c["kA"])
        self._hrg = fold(hm * c["rho_L"] * c["flow_k"] * 0.5 / h)
        # contact: v_implicit - v_free = a v_free + b (x - wall)
        self._ca = fold(1.0 / den - 1.0)
        self._cb = fold(-h * km / den)
        # powers of the coil decay over one tick, row k = decay^k, k = 0..substeps
        pw = np.empty((self.substeps + 1, self.n))
        pw[0] = 1.0
        for k in range(1, self.substeps + 1):
            np.multiply(pw[k - 1], self.decay, out=pw[k])
        self._dpow = [fold(row) for row in pw]

    def _buffers(self) -> None:
        n = self.n
        (self._dp, self._aj, self._r2, self._r4, self._g, self._hdpw, self._t1, self._t2, self._t3,
         self._vf, self._base, self._coil, self._iinf, self._di) = (np.empty(n) for _ in range(14))
        self._m1 = np.empty(n, dtype=bool)
        self._m2 = np.empty(n, dtype=bool)

    def reset(self, pw0: float = 0.0) -> None:
        """Spools on their end stop (open), coils off, wheel cylinders at ``pw0`` [Pa]."""
        np.copyto(self.x, self.xm)
        self.v.fill(0.0)
        self.i.fill(0.0)
        self.pw.fill(pw0)

    def driver_voltage(self, current_cmd: np.ndarray) -> np.ndarray:
        """Voltage-mode driver calibrated at the reference temperature (see plant/model.py)."""
        return on_voltage_array(self.Rcal, current_cmd, self.V_supply)

    # --- stepping ----------------------------------------------------------------------------------------
    def step(self, pm_a: float, pm_b: float, volt: np.ndarray) -> None:
        """One tick: master pressure goes linearly from pm_a to pm_b [Pa]; coil voltages [V] held."""
        nsub = self.substeps
        h = self.h
        dpm = (pm_b - pm_a) / self.tick
        hdpm = h * dpm
        x, v, pw = self.x, self.v, self.pw
        dp, aj, r2, r4, g, hdpw = self._dp, self._aj, self._r2, self._r4, self._g, self._hdpw
        t1, t2, t3, vf, base, coil = self._t1, self._t2, self._t3, self._vf, self._base, self._coil
        m1, m2 = self._m1, self._m2
        kA, A0, dpt2, xm = self._kA, self._A0, self._dpt2, self._xm
        q_h, hfc, hfcA, hA_st, hrd, hrg = self._q_h, self._hfc, self._hfcA, self._hA_st, self._hrd, self._hrg
        v_keep, x_gain, ca, cb = self._v_keep, self._x_gain, self._ca, self._cb
        mul, add, sub, sqrt = np.multiply, np.add, np.subtract, np.sqrt
        # coil: i_k = i_inf + di decay^k; its force -Ki i_k, as a velocity increment, is base + coil decay^k
        i_inf = np.divide(volt, self.R, out=self._iinf)
        di = sub(self.i, i_inf, out=self._di)
        mul(di, self._hKi, out=coil)
        np.negative(coil, out=coil)
        mul(i_inf, self._hKi, out=base)
        sub(self._hf0, base, out=base)
        for k in range(nsub):
            sub(pm_a + dpm * (k * h), pw, out=dp)
            mul(x, kA, out=aj)
            np.greater(aj, 0.0, out=m1)  # where the opening moves with x: seated and capped do not
            np.less(aj, A0, out=m2)
            np.logical_and(m1, m2, out=m1)
            np.maximum(aj, 0.0, out=aj)  # zero while seated, capped at the inlet section (7-3)
            np.minimum(aj, A0, out=aj)
            mul(dp, dp, out=r2)
            add(r2, dpt2, out=r2)
            sqrt(r2, out=r4)
            sqrt(r4, out=r4)
            np.divide(dp, r4, out=g)  # orifice law, regularised (9)
            mul(aj, g, out=hdpw)
            mul(hdpw, q_h, out=hdpw)
            if dp.min() < -self._crack_min:  # some wheel above the master: the check valve may open
                self._check_valve(dp, hdpw)
            # transient flow force, the Aj g' (dpm - dpw) part, and the steady flow force
            add(r2, dpt2, out=t1)
            mul(r2, r4, out=r2)
            np.divide(t1, r2, out=t1)
            sub(hdpm, hdpw, out=t2)
            mul(t1, t2, out=t1)
            mul(t1, hrg, out=t1)
            mul(aj, hfcA, out=t2)
            sub(hfc, t2, out=t2)
            mul(t2, dp, out=t2)
            add(t2, t1, out=t2)
            mul(t2, aj, out=t2)
            # free velocity: v + h/m (-Fe + Fs + Fh - FB), eq (1)
            mul(v, v_keep, out=vf)
            mul(x, x_gain, out=t1)
            sub(vf, t1, out=vf)
            sub(vf, t2, out=vf)
            mul(dp, hA_st, out=t1)
            add(vf, t1, out=vf)
            add(vf, base, out=vf)
            mul(coil, self._dpow[k], out=t1)
            add(vf, t1, out=vf)
            mul(v, g, out=t1)  # the daj v g part of the transient flow force
            mul(t1, hrd, out=t1)
            mul(t1, m1, out=t1)
            sub(vf, t1, out=vf)
            # seat / end-stop contact, implicit: correction a vf + b pen where it pushes out of the wall
            np.maximum(x, 0.0, out=t1)
            np.minimum(t1, xm, out=t1)
            sub(x, t1, out=t1)  # penetration: < 0 into the seat, > 0 into the end stop, 0 between
            mul(vf, ca, out=t2)
            mul(t1, cb, out=t3)
            add(t2, t3, out=t2)
            mul(t2, t1, out=t3)
            np.less(t3, 0.0, out=m2)
            mul(t2, m2, out=t2)
            add(vf, t2, out=v)
            mul(v, h, out=t1)
            add(x, t1, out=x)
            add(pw, hdpw, out=pw)
        # coil current at the end of the tick
        mul(di, self._dpow[nsub], out=t1)
        add(i_inf, t1, out=self.i)

    def _check_valve(self, dp: np.ndarray, hdpw: np.ndarray) -> None:
        """Return check valve (flow back to the master when pw > pm + crack): subtract its h dpw/dt."""
        t3 = self._t3
        dpc = np.negative(dp, out=t3)
        np.subtract(dpc, self._crack, out=dpc)
        np.maximum(dpc, 0.0, out=dpc)
        r = np.multiply(dpc, dpc, out=self._vf)  # vf is free until the force terms
        np.add(r, self._dpt2, out=r)
        np.sqrt(r, out=r)
        np.sqrt(r, out=r)
        np.divide(dpc, r, out=dpc)
        np.multiply(dpc, self._cv_h, out=dpc)
        np.subtract(hdpw, dpc, out=hdpw)


class VectorPlant:
    """N channels driven the way :class:`plant.model.Plant` is: a master-pressure profile evaluated at the
    plant's own tick count, commands latched by :meth:`apply`, one tick per :meth:`step`, the coil driver of
    :mod:`plant.driver` (PWM at tick resolution, on for the first round(duty * period) ticks of each period).

    Commands come as arrays (one element per channel) of what a :class:`~core.command.ValveCommand` holds.
    """

    def __init__(self, channels: VectorChannels, master: Profile, pwm_period_ticks: int | None = None) -> None:
        self.channels = channels
        self.master = master
        self.n = channels.n
        self.tick = channels.tick
        self.pwm_period = PlantConfig.pwm_period_ticks if pwm_period_ticks is None else int(pwm_period_ticks)
        self.ticks = 0
        self.pm = master.value(0.0)  #: master pressure at the end of the last tick [Pa]
        self._drive = np.zeros(self.n)
        self._on_ticks = np.zeros(self.n)
        self._volt = np.zeros(self.n)
        self._pwm = False
        self._latched = True

    def apply(self, mode: np.ndarray, current: np.ndarray, duty: np.ndarray) -> None:
        """Latch commands (ValveMode values, coil currents [A], PWM duties 0..1); they hold until the next."""
        self._drive = self.channels.driver_voltage(current)
        self._on_ticks = np.where(mode == ValveMode.CURRENT, self.pwm_period,
                                  np.where(mode == ValveMode.PWM, pwm_on_ticks_array(duty, self.pwm_period), 0))
        self._pwm = bool(np.any(mode == ValveMode.PWM))
        self._latched = True

    def step(self) -> None:
        """Advance one tick."""
        t = self.ticks * self.tick
        phase = self.ticks % self.pwm_period
        if self._latched or (phase and self._pwm):
            self._volt = np.where(phase < self._on_ticks, self._drive, 0.0)
            self._latched = False
        pm_b = self.master.value(t + self.tick)
        self.channels.step(self.master.value(t), pm_b, self._volt)
        self.pm = pm_b
        self.ticks += 1
