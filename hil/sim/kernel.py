"""The one simulation kernel: plant ticks and ECU periods in simulated time, in one fixed order.

Every lockstep simulation of the project is this loop (FMPy's master loop in miniature): the CAN-less runs of
``hil paper`` (:mod:`hil.sim.lockstep`), the node lockstep run of ``hil run --lockstep`` and ``hil faults``
(:mod:`hil.run.lockstep`), the campaign, the bench and the tests. What differs between them is only what a
step does: a control law called directly (a direct link) or a node on a bus (CAN).

Order within plant tick ``k`` (time ``t = k * tick``):

1. ``before(k, t)``, if given: scheduled events (process restarts, injected faults);
2. at the first tick of an ECU period (``k % every == 0``): ``ecu(k // every, t)``. The ECU sees what the
   plant published at the end of the tick before, and its command acts from this tick on;
3. ``plant(k, t)``: one plant tick;
4. ``after(k, t)``, if given: e.g. the recorder drains the bus.

The periods come from the DBC where there is one (:meth:`Schedule.from_codec`: the cycle times of
PlantPressures and ValveCommandA), and the ECU period must be a whole number of plant ticks. Pure: no clock,
no I/O; the callbacks do whatever they do.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

from core.errors import ConfigError

__all__ = ["MAX_ECU_PERIOD_S", "Schedule", "Step", "simulate"]

MAX_ECU_PERIOD_S = 0.015  #: longest ECU period: the rig's 30 ms command timeout spans at least two of them

Step = Callable[[int, float], None]
"""A callback of the kernel: (index, simulated time [s])."""


class _Cycles(Protocol):
    def cycle_time_s(self, name: str) -> float | None: ...


@dataclass(frozen=True)
class Schedule:
    """The time base of a simulation: the plant's tick [s] and the plant ticks per ECU period."""

    tick: float
    every: int

    @classmethod
    def of(cls, tick: float, ecu_period: float) -> Schedule:
        """From a plant tick and an ECU period [s]; the period must be a whole number (>= 1) of ticks."""
        if not (math.isfinite(tick) and tick > 0 and math.isfinite(ecu_period) and ecu_period > 0):
            raise ConfigError(f"a plant tick of {tick!r} s and an ECU period of {ecu_period!r} s: both must be "
                              "positive numbers of seconds")
        every = round(ecu_period / tick)
        if every < 1 or abs(every * tick - ecu_period) > 1e-9 * ecu_period:
            raise ConfigError(f"the ECU period {ecu_period:g} s is not a whole number of plant ticks of {tick:g} s; "
                              "make the DBC's cycle times multiples of each other")
        return cls(tick, every)

    @classmethod
    def from_codec(cls, codec: _Cycles) -> Schedule:
        """From the DBC: the plant publishes PlantPressures every tick, the ECU sends ValveCommandA every period.

        The period must be a whole number of ticks, and at most :data:`MAX_ECU_PERIOD_S`: the rig de-energises a
        valve whose newest command is 30 ms old, so a slower ECU would be timed out between its own frames."""
        tick = codec.cycle_time_s("PlantPressures")
        period = codec.cycle_time_s("ValveCommandA")
        if tick is None or period is None:
            raise ConfigError("the DBC gives PlantPressures or ValveCommandA no cycle time (GenMsgCycleTime); "
                              "the nodes and the lockstep runs are scheduled from them")
        if period > MAX_ECU_PERIOD_S + 1e-12:
            raise ConfigError(f"the DBC gives ValveCommandA a cycle of {period * 1e3:g} ms; the rig times out a "
                              f"command after 30 ms, so the ECU must send at least every {MAX_ECU_PERIOD_S * 1e3:g} "
                              "ms (the packaged DBC: 10 ms)")
        return cls.of(tick, period)

    @property
    def ecu_period(self) -> float:
        return self.every * self.tick

    def ticks(self, duration: float) -> int:
        """Plant ticks in ``duration`` seconds."""
        return int(round(duration / self.tick))


def simulate(schedule: Schedule, ticks: int, *, ecu: Step, plant: Step, before: Step | None = None,
             after: Step | None = None) -> None:
    """Run ``ticks`` plant ticks in the kernel's order (module docstring)."""
    tick, every = schedule.tick, schedule.every
    for k in range(ticks):
        t = k * tick
        if before is not None:
            before(k, t)
        if k % every == 0:
            ecu(k // every, t)
        plant(k, t)
        if after is not None:
            after(k, t)
