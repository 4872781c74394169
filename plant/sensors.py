"""The pressure sensors' reading law, one definition for the scalar plant and the vectorised campaign.

A reading is the true pressure plus the sensor's fixed offset plus white noise, clipped to the sensor's output
range (full scale above, a little below zero: ``SensorParams.floor``) and quantised to its ADC step
(datasheet model: 0-10 MPa, 0.1 % FS, 12 bit; docs/model.md "sensors"). The
offset and the unit-variance noise come from the caller's random stream, so each caller keeps its own order
of draws (and so its results for a seed).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from plant.params import SensorParams

__all__ = ["PressureSensor"]


@dataclass(frozen=True)
class PressureSensor:
    """sigma [Pa] of the white noise, lsb [Pa] of the ADC, full_scale [Pa] and floor [Pa] of the output range."""

    sigma: float
    lsb: float
    full_scale: float
    floor: float = 0.0

    @classmethod
    def of(cls, sp: SensorParams) -> PressureSensor:
        return cls(sp.noise_sigma, sp.lsb, sp.full_scale, sp.floor)

    def read(self, p: float, offset: float, unit_noise: float) -> float:
        """One reading [Pa] of true pressure ``p`` [Pa]."""
        m = p + offset + self.sigma * unit_noise
        if m < self.floor:
            m = self.floor
        elif m > self.full_scale:
            m = self.full_scale
        return round(m / self.lsb) * self.lsb

    def read_array(self, p: np.ndarray, offsets: np.ndarray, unit_noise: np.ndarray) -> np.ndarray:
        """:meth:`read` element by element (the same arithmetic, so the same numbers)."""
        raw = p + offsets + self.sigma * unit_noise
        return np.round(np.clip(raw, self.floor, self.full_scale) / self.lsb) * self.lsb
