"""What the rig runs, as data: a :class:`Scenario` (profiles in SI, valves, temperature, seed, duration).

Pure; the TOML files and their loader are :mod:`hil.scenarios`.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any

from plant.profiles import Profile

__all__ = ["Scenario"]


@dataclass(frozen=True)
class Scenario:
    """Everything the rig runs. Profiles in SI (Pa against seconds of scenario time)."""

    name: str
    valves: tuple[str, ...]
    master: Profile
    demand: Profile
    duration: float
    temperature_C: float = 20.0
    seed: int = 0
    description: str = ""
    source: str = ""  #: the TOML file it came from ("" when built in Python)

    @property
    def reference(self) -> Profile:
        """The demand, under the name the offline experiments (no CAN) use for it."""
        return self.demand

    @property
    def channels(self) -> int:
        return len(self.valves)

    def with_(self, **changes: Any) -> Scenario:
        return replace(self, **changes)
