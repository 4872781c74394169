"""What the rig runs, as data: a :class:`Scenario` (profiles in SI, valves, temperature, seed, duration).

Pure; the TOML files and their loader are :mod:`hil.scenarios`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Any

from plant.profiles import Profile

__all__ = ["STANDSTILL_SLOT_S", "Scenario"]

#: the rig's demand slot (BrakePressureDemand's 10 ms cycle in the packaged DBCs): a standstill is whole slots
STANDSTILL_SLOT_S = 0.01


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
    #: seconds the rig stands still before scenario time 0 (master and demand at their first values, RigState
    #: wait): the ECU learns its sensors' zeros there, as a vehicle stands before the driver brakes
    standstill_s: float = 0.0
    source: str = ""  #: the TOML file it came from ("" when built in Python)

    @property
    def reference(self) -> Profile:
        """The demand, under the name the offline experiments (no CAN) use for it."""
        return self.demand

    def standstill(self, slot: float = STANDSTILL_SLOT_S) -> float:
        """The standstill [s] as the rig holds it: rounded up to whole demand slots, so that scenario time 0
        falls on a slot and the first running demand frame carries t = 0."""
        n = round(self.standstill_s / slot, 9)
        return math.ceil(n) * slot

    def node_time(self, duration: float | None = None) -> float:
        """Seconds a rig runs for ``duration`` (default: the scenario's) of scenario time: standstill first."""
        return self.standstill() + (self.duration if duration is None else duration)

    @property
    def channels(self) -> int:
        return len(self.valves)

    def with_(self, **changes: Any) -> Scenario:
        return replace(self, **changes)
