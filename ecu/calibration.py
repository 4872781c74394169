"""The current <-> pressure-drop table of eq (21), derived from a sweep of a valve (Figs 7 and 14).

The sweep itself (run a plant at fixed currents, read the settled drop) lives in hil.sim.lockstep; this module
only fits and interpolates the table, so it is pure.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from core.errors import ConfigError

SLOPE_RANGE = (5.0e-9, 500.0e-9)
"""The eq (21) slopes [A/Pa] a valve's line may have (5..500 mA/MPa; the reference valve's is 43.5)."""
OFFSET_RANGE = (0.0, 1.0)
"""The currents at zero drop [A] a valve's line may have (0..1000 mA; the reference valve's is 85.8 mA)."""


def line_problem(slope: float, offset: float) -> str | None:
    """Why a line of eq (21) (``slope`` [A/Pa], ``offset`` [A]) is not a valve's, or None when it may be one:
    the one rule for a table read from a file, written over UDS and fitted by a calibration."""
    if SLOPE_RANGE[0] <= slope <= SLOPE_RANGE[1] and OFFSET_RANGE[0] <= offset <= OFFSET_RANGE[1]:
        return None
    sign = "-" if offset < 0 else "+"
    return (f"{slope * 1e9:.7g} mA/MPa {sign} {abs(offset) * 1e3:.7g} mA is not a valve's line (slope "
            f"{SLOPE_RANGE[0] * 1e9:g}..{SLOPE_RANGE[1] * 1e9:g} mA/MPa, offset {OFFSET_RANGE[0] * 1e3:g}.."
            f"{OFFSET_RANGE[1] * 1e3:g} mA)")


@dataclass(frozen=True)
class CalibrationTable:
    """Pairs (coil current [A], steady pressure drop [Pa]) and the straight line of eq (21) fitted to them.

    `slope` is dI/d(dp) [A/Pa] (pi Rv^2 cos^2 a / Ki in eq (21)); `offset` is the current at zero drop [A]
    (Ks (x0 + xm) / Ki).
    """

    currents: tuple[float, ...]
    drops: tuple[float, ...]
    slope: float
    offset: float

    @classmethod
    def fit(cls, currents: Sequence[float], drops: Sequence[float]) -> CalibrationTable:
        i = np.asarray(currents, dtype=float)
        d = np.asarray(drops, dtype=float)
        if i.size < 2 or i.size != d.size or not (np.all(np.isfinite(i)) and np.all(np.isfinite(d))):
            raise ConfigError("a calibration table needs at least two finite (current, drop) pairs")
        slope, offset = np.polyfit(d, i, 1)
        order = np.argsort(i)
        return cls(tuple(i[order].tolist()), tuple(d[order].tolist()), float(slope), float(offset))

    @classmethod
    def from_line(cls, slope: float, offset: float) -> CalibrationTable:
        """A table that is exactly eq (21) for a given slope [A/Pa] and offset [A]."""
        drops = (0.0, 10.0e6)
        return cls((offset, offset + slope * drops[1]), drops, slope, offset)

    def current_for_drop(self, dp: float) -> float:
        """Eq (21) through the table: current [A] that holds drop dp [Pa]."""
        return self.offset + self.slope * dp

    def drop_for_current(self, i: float) -> float:
        return (i - self.offset) / self.slope

    @property
    def slope_mA_per_MPa(self) -> float:
        return self.slope * 1e3 * 1e6


#: The packaged nominal table: the calibration sweep of the reference valve (valve 1 of the paper, Table 1
#: parameters, 20 degC), as the paper's rig used one table measured on valve 1 for every channel. The points
#: were measured on the emulated valve 1 by the offline sweep (``hil.sim.experiments.calibrate(VALVE1,
#: hil.analysis.paper.SWEEP_CURRENTS)``: fixed current, master ramp to 6 MPa, settled drop as the sensors read it);
#: they are data here so that the ECU never needs the plant's parameters. The fitted line is 43.46 mA/MPa
#: and 85.79 mA. ``tests/test_ecu.py`` checks they still match that sweep.
NOMINAL_POINTS: tuple[tuple[float, float], ...] = (
    (0.10, 326304.98302140104),
    (0.12, 785595.8303719495),
    (0.14, 1249333.3090348016),
    (0.16, 1707457.8268608123),
    (0.18, 2172519.5755046504),
    (0.20, 2628104.896761613),
    (0.22, 3089351.7759189405),
    (0.24, 3544402.5294771562),
    (0.26, 4000194.3882540897),
    (0.28, 4472217.666247518),
    (0.30, 4933185.112289591),
)


def nominal() -> CalibrationTable:
    """The packaged nominal table (:data:`NOMINAL_POINTS` fitted with eq (21)'s straight line)."""
    return CalibrationTable.fit([i for i, _ in NOMINAL_POINTS], [d for _, d in NOMINAL_POINTS])


def nominal_table(valve: object) -> CalibrationTable:
    """Eq (21) evaluated from a valve's parameters (used where no sweep was run)."""
    A = valve.A_static  # type: ignore[attr-defined]
    return CalibrationTable.from_line(A / valve.Ki, valve.preload_force / valve.Ki)  # type: ignore[attr-defined]
