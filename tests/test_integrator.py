"""The fixed-step plant integrator against scipy's solve_ivp on the same right-hand side.

Tolerance: over a Fig 8-like run (master ramp to 3 MPa, the coil stepped 0 -> 150 mA -> 100 mA), the wheel
pressure of the 1 kHz integrator (8 substeps) stays within 5 kPa of an adaptive Radau solution
(rtol 1e-8) at every tick, and the settled drop within 1 kPa.
"""

from __future__ import annotations

import numpy as np
from scipy.integrate import solve_ivp

from hil.sim.experiments import ramp_to
from plant import Plant, PlantConfig, ValveCommand
from plant.hydraulics import derivatives

MPA = 1e6
PW_TOL = 5.0e3
DROP_TOL = 1.0e3


def _schedule(k: int) -> float:
    return 0.150 if k < 300 else 0.100


def test_fixed_step_matches_solve_ivp() -> None:
    master = ramp_to(3 * MPA, start=0.05)
    plant = Plant(PlantConfig(), master)
    c = plant._consts[0]
    R = plant._R[0]
    ticks = 450
    fixed = np.empty(ticks)
    ref = np.empty(ticks)
    s = plant.states[0]
    y = np.array([s.x, s.v, s.i, s.pw])
    for k in range(ticks):
        plant.apply([ValveCommand.current_mode(_schedule(k))])
        volt = plant.voltage(0, 0)
        fixed[k] = plant.step().pw[0]
        t0 = k * 1e-3

        def rhs(t: float, yy: np.ndarray, volt: float = volt) -> list[float]:
            pm = master.value(t)
            return list(derivatives(c, yy[0], yy[1], yy[2], yy[3], pm, master.rate(t), volt, R))

        sol = solve_ivp(rhs, (t0, t0 + 1e-3), y, method="Radau", rtol=1e-8, atol=[1e-10, 1e-7, 1e-8, 1e-2])
        assert sol.success
        y = sol.y[:, -1]
        ref[k] = y[3]
    err = np.abs(fixed - ref)
    print(f"max |pw_fixed - pw_ivp| = {err.max():.1f} Pa, final {err[-1]:.1f} Pa")
    assert err.max() < PW_TOL
    assert err[-1] < DROP_TOL
    assert ref.max() > 1.0 * MPA  # the run exercised the valve opening, not only a shut valve
