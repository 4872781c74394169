"""Plausibility checks: what a received value must satisfy before it may reach a control law or a valve.

E2E protection (:mod:`hil.wire.e2e_receiver`) proves that a frame arrived whole, in order and in time; it says
nothing about whether the sender's numbers make sense. A sensor that reads 10.23 MPa (its raw all-ones
value), a wheel pressure far above the master pressure that feeds it, a NaN from a diverging model or a
ValveMode the DBC leaves undefined all pass a CRC. These checks stop them at the edge of each node:

* the ECU builds every :class:`ecu.Measurement` through :func:`measurement`, which refuses NaN, inf and
  out-of-range pressures and temperatures (so no control law ever sees one, whatever path made the values);
* :func:`pressure_problem` judges one frame of PlantPressures: each reading finite and inside the sensor's
  range, and a wheel pressure at most ``wheel_above_master`` above the master pressure (an inlet valve can
  only lower the pressure it passes on; its return check valve opens at 0.02 MPa);
* :func:`command_problem` judges a decoded ValveCommand channel at the plant.

Pure functions of their arguments; no I/O, no clock. Limits are a frozen dataclass, SI units (Pa, degC, A).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from ecu import Measurement
from hil.errors import HilError

__all__ = ["DEFAULT_LIMITS", "Limits", "PlausibilityError", "command_problem", "finite", "master_problem",
           "measurement", "pressure_problem", "temperature_ok"]


class PlausibilityError(HilError):
    """A value is NaN, infinite or outside its plausible range; it must not reach a control law."""


@dataclass(frozen=True)
class Limits:
    """Plausible ranges of what the ECU and the plant receive."""

    #: lowest plausible pressure reading [Pa]: the sensors read down to -0.1 MPa, but a healthy one at rest reads
    #: at most its offset (5 kPa) and noise below zero
    p_min: float = -0.05e6
    p_max: float = 10.0e6  #: highest plausible reading [Pa]: the sensors' full scale (the DBC's max is 10.13 MPa)
    wheel_above_master: float = 0.5e6  #: a wheel pressure this far above the master is implausible [Pa]
    #: largest pressure reference [Pa]; a node sets it to its DBC's PressureDemand range (hil.nodes.base.dbc_limits)
    ref_max: float = math.inf
    t_min_C: float = -40.0  #: ambient temperature range [degC]
    t_max_C: float = 150.0
    #: largest coil-current command [A]; a node sets it to its DBC's CoilCurrentCmd range
    i_max: float = math.inf


DEFAULT_LIMITS = Limits()


def _finite_in(v: float, lo: float, hi: float) -> bool:
    # one chained comparison is False for NaN as well as for values outside [lo, hi]
    return lo <= v <= hi


def pressure_problem(pm: float, pw: float, limits: Limits = DEFAULT_LIMITS) -> str | None:
    """Why (``pm``, ``pw``) [Pa] is implausible for one channel, or None when it is plausible."""
    if not _finite_in(pm, limits.p_min, limits.p_max):
        return f"master pressure {pm / 1e6!r} MPa outside {limits.p_min / 1e6}..{limits.p_max / 1e6} MPa"
    if not _finite_in(pw, limits.p_min, limits.p_max):
        return f"wheel pressure {pw / 1e6!r} MPa outside {limits.p_min / 1e6}..{limits.p_max / 1e6} MPa"
    if pw - pm > limits.wheel_above_master:
        return (f"wheel pressure {pw / 1e6:.3f} MPa exceeds the master pressure {pm / 1e6:.3f} MPa by more "
                f"than {limits.wheel_above_master / 1e6} MPa")
    return None


def master_problem(pm: float, limits: Limits = DEFAULT_LIMITS) -> str | None:
    """Why the master pressure reading ``pm`` [Pa] is implausible, or None."""
    if not _finite_in(pm, limits.p_min, limits.p_max):
        return f"master pressure {pm / 1e6!r} MPa outside {limits.p_min / 1e6}..{limits.p_max / 1e6} MPa"
    return None


def temperature_ok(t_C: float, limits: Limits = DEFAULT_LIMITS) -> bool:
    return _finite_in(t_C, limits.t_min_C, limits.t_max_C)


def command_problem(mode: float, current: float, duty: float, limits: Limits = DEFAULT_LIMITS) -> str | None:
    """Why a decoded valve command (mode number, current [A], duty 0..1) is implausible, or None."""
    if mode not in (0, 1, 2):
        return f"ValveMode {mode!r} is not 0 (Off), 1 (Current) or 2 (Pwm)"
    if not _finite_in(current, 0.0, limits.i_max):
        return f"coil current {current!r} A outside 0..{limits.i_max} A"
    if not _finite_in(duty, 0.0, 1.0):
        return f"PWM duty {duty * 100.0!r} % outside 0..100 %"
    return None


def measurement(pm: float, pw: float, pw_ref: float, temperature_C: float = 20.0,
                limits: Limits = DEFAULT_LIMITS, pw_ref_rate: float | None = None,
                pw_mean: float | None = None) -> Measurement:
    """A :class:`ecu.Measurement`, or :class:`PlausibilityError` if any value is NaN, inf or out of range.

    The one way the ECU node makes a measurement, so a control law never sees an implausible input.
    """
    problem = pressure_problem(pm, pw, limits)
    if problem is None and not _finite_in(pw_ref, 0.0, limits.ref_max):
        problem = f"pressure reference {pw_ref / 1e6!r} MPa outside 0..{limits.ref_max / 1e6} MPa"
    if problem is None and not temperature_ok(temperature_C, limits):
        problem = f"temperature {temperature_C!r} degC outside {limits.t_min_C}..{limits.t_max_C} degC"
    if problem is None and pw_ref_rate is not None and not math.isfinite(pw_ref_rate):
        problem = f"pressure reference rate {pw_ref_rate!r} Pa/s is not finite"
    if problem is None and pw_mean is not None and not math.isfinite(pw_mean):
        problem = f"mean wheel pressure {pw_mean!r} Pa is not finite"
    if problem is not None:
        raise PlausibilityError(problem)
    return Measurement(pm, pw, pw_ref, temperature_C, pw_ref_rate, pw_mean)


def finite(*values: float) -> bool:
    """True when every value is a finite number."""
    return all(math.isfinite(v) for v in values)
