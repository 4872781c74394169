"""The coil driver, one definition for the scalar plant and the vectorised campaign (docs/model.md, MN 6).

A voltage-mode driver calibrated at the valve's reference temperature applies V = R(T_ref) * i_cmd, limited to
[0, V_supply]; in PWM mode it switches between that on-voltage and 0 V at tick resolution, on for the first
round(duty * period) ticks of each PWM period.
"""

from __future__ import annotations

import numpy as np

__all__ = ["on_voltage", "on_voltage_array", "pwm_on_ticks", "pwm_on_ticks_array"]


def on_voltage(r_cal: float, current: float, v_supply: float) -> float:
    """The driver's output [V] for a commanded current [A] through a coil calibrated at ``r_cal`` [Ohm]."""
    v = r_cal * current
    return min(max(v, 0.0), v_supply)


def on_voltage_array(r_cal: np.ndarray, current: np.ndarray, v_supply: np.ndarray | float) -> np.ndarray:
    """:func:`on_voltage` element by element."""
    return np.clip(r_cal * current, 0.0, v_supply)


def pwm_on_ticks(duty: float, period_ticks: int) -> int:
    """Ticks the coil is on in each PWM period for a duty cycle 0..1 (clipped)."""
    return int(round(min(max(duty, 0.0), 1.0) * period_ticks))


def pwm_on_ticks_array(duty: np.ndarray, period_ticks: int) -> np.ndarray:
    """:func:`pwm_on_ticks` element by element (round half to even, as Python's ``round``)."""
    return np.rint(np.clip(duty, 0.0, 1.0) * period_ticks)
