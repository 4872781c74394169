"""Factors between SI (used inside every package) and the units at the edges (DBC, CLI, reports).

Multiply an edge value by the factor to get SI, divide SI by it for the edge: ``p_Pa = p_MPa * MPA``.
"""

from __future__ import annotations

MPA = 1.0e6  #: Pa per MPa
KPA = 1.0e3  #: Pa per kPa
MA = 1.0e-3  #: A per mA
MS = 1.0e-3  #: s per ms

#: the DBC's unit strings and their factor to SI; a signal whose unit is not here is used as it is
SI_FACTOR = {"MPa": MPA, "kPa": KPA, "mA": MA, "ms": MS}
