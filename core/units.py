"""Factors between SI (used inside every package) and the units at the edges (DBC, CLI, reports).

Multiply an edge value by the factor to get SI, divide SI by it for the edge: ``p_Pa = p_MPa * MPA``.
:data:`CONVERSIONS` says how each unit of the DBC is converted, as the codec's SI interface does it.
"""

from __future__ import annotations

MPA = 1.0e6  #: Pa per MPa
KPA = 1.0e3  #: Pa per kPa
MA = 1.0e-3  #: A per mA
MM = 1.0e-3  #: m per mm
MS = 1.0e-3  #: s per ms

#: unit of a DBC signal -> ((mul, div) to SI, (mul, div) from SI): a value converts as ``x * mul / div``.
#: Each direction uses the exact one of multiply or divide (1e6, 1000.0 and 100.0 are exact binary numbers,
#: 1e-3 and 1e-6 are not), so a converted value is the one a hand-written ``p / 1e6`` or ``i * 1000.0``
#: gives, to the last bit. A unit not listed (degC, "") is used as it is.
CONVERSIONS: dict[str, tuple[tuple[float, float], tuple[float, float]]] = {
    "MPa": ((MPA, 1.0), (1.0, MPA)),
    "kPa": ((KPA, 1.0), (1.0, KPA)),
    "mA": ((MA, 1.0), (1000.0, 1.0)),
    "mm": ((MM, 1.0), (1000.0, 1.0)),
    "ms": ((MS, 1.0), (1000.0, 1.0)),
    "%": ((1.0, 100.0), (100.0, 1.0)),
}
