"""Open-loop experiments on the plant alone: fixed-current runs and calibration sweeps (Figs 7-12, 14).

These drive the pure plant directly (no ECU): a constant coil current, a master-pressure ramp, and the
settled pressure drop read at the end, as the rig did for Figs 7 and 14 on valve 1.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from ecu.calibration import CalibrationTable
from plant.model import Plant, ValveCommand
from plant.params import PlantConfig, ValveParams
from plant.profiles import Profile

MPA = 1.0e6


@dataclass
class FixedCurrentRun:
    t: np.ndarray
    pm: np.ndarray
    pw: np.ndarray
    pm_meas: np.ndarray
    pw_meas: np.ndarray
    x: np.ndarray
    i: np.ndarray
    seat: np.ndarray

    @property
    def dp(self) -> np.ndarray:
        return self.pm - self.pw

    def steady(self, tail: float = 0.1) -> tuple[float, float]:
        """Mean (drop, wheel pressure) over the last `tail` seconds [Pa]."""
        sel = self.t >= self.t[-1] - tail
        return float(np.mean(self.dp[sel])), float(np.mean(self.pw[sel]))

    def steady_measured(self, tail: float = 0.2) -> float:
        sel = self.t >= self.t[-1] - tail
        return float(np.mean(self.pm_meas[sel] - self.pw_meas[sel]))

    def settle_time(self, tol: float = 0.01 * MPA) -> float:
        """Last time pw was further than tol from its final value [s]."""
        far = np.abs(self.pw - self.pw[-1]) > tol
        idx = np.nonzero(far)[0]
        return float(self.t[idx[-1]]) if idx.size else 0.0


def ramp_to(pm_final: float, rate: float = 10.0 * MPA, start: float = 0.1) -> Profile:
    """Master pressure: zero until `start`, a ramp at `rate` [Pa/s], then held (Figs 8-11)."""
    return Profile.from_points([(0.0, 0.0), (start, 0.0), (start + pm_final / rate, pm_final)])


def fixed_current(
    valve: ValveParams,
    current: float,
    master: Profile,
    duration: float = 1.0,
    temperature_C: float = 20.0,
    seed: int = 0,
) -> FixedCurrentRun:
    """Hold one coil current [A] on one channel while the master pressure follows its profile."""
    plant = Plant(PlantConfig(valves=(valve,), temperature_C=temperature_C, seed=seed), master)
    plant.apply([ValveCommand.current_mode(current)])
    n = int(round(duration / plant.config.tick))
    cols = np.empty((8, n))
    for k in range(n):
        o = plant.step()
        cols[:, k] = (o.t, o.pm, o.pw[0], o.pm_meas, o.pw_meas[0], o.x[0], o.i[0], o.seat[0])
    return FixedCurrentRun(*cols)


def sweep(
    valve: ValveParams,
    currents: Sequence[float],
    pm_final: float = 6.0 * MPA,
    temperature_C: float = 20.0,
    duration: float = 1.2,
) -> list[float]:
    """Settled pressure drop, as the two sensors read it [Pa], for each current [A] (Figs 7, 12, 14)."""
    master = ramp_to(pm_final)
    return [fixed_current(valve, i, master, duration, temperature_C, seed=k).steady_measured()
            for k, i in enumerate(currents)]


def calibrate(valve: ValveParams, currents: Sequence[float] | None = None,
              temperature_C: float = 20.0) -> CalibrationTable:
    """The rig's calibration of eq (21) on one valve: a current sweep, then a straight-line fit."""
    cur = list(currents) if currents is not None else [0.12 + 0.02 * k for k in range(8)]
    drops = sweep(valve, cur, temperature_C=temperature_C)
    return CalibrationTable.fit(cur, drops)
