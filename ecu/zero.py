"""Sensor zero learning at standstill: each pressure sensor's offset, learnt while every true pressure is zero.

A pressure sensor's fixed offset (up to +-5 kPa on the rig's 0.1 %-FS sensors) is an error no control law can
see: the loop closes on the reading, so the wheel settles at the demand minus the wheel sensor's offset. A
production brake ECU removes it the way this class does: at standstill, before the driver brakes (master
pressure zero, inlet valves de-energised, so every wheel cylinder is at the master's zero too), it averages
each sensor's reading over a window and takes the mean as that sensor's zero.

The caller says when the vehicle stands (here: the rig's sequencer holds its standstill, RigState wait, with
zero demand, while the ECU commands every valve off). The readings must agree that it does: a sample counts
as at rest when at least half of the sensors (master and wheels) read within ``rest_band`` of zero, so a
pressed pedal (all readings high) is not mistaken for one sensor's offset, and one sensor far off zero is.
A learnt offset beyond ``limit`` is refused: that sensor is faulty (a production ECU sets a DTC), and its
offset is not used.

Pure: readings in, offsets out; no clock (the window counts samples), no I/O. SI units (Pa).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

__all__ = ["ZeroLearner", "LEARNING", "LEARNT", "NOT_LEARNT", "OFF"]

LEARNING, LEARNT, NOT_LEARNT, OFF = "learning", "learnt", "not learnt", "off"

#: a sample is at rest when at least half of the sensors read within this of zero [Pa]
REST_BAND = 0.1e6
#: the largest zero offset accepted [Pa]: four times the datasheet's largest fixed offset (0.05 % of 10 MPa)
LIMIT = 0.02e6


@dataclass
class ZeroLearner:
    """Offsets of ``sensors`` sensors (index 0 the master, 1.. the wheels) from ``window`` samples at rest.

    Feed every frame's readings with :meth:`feed` while the vehicle stands; after ``window`` consecutive
    samples at rest :attr:`state` is ``learnt`` and :attr:`offsets` holds each sensor's mean reading (0 for a
    refused one, with :attr:`refused` true). :meth:`stop` ends learning (the standstill is over) without
    offsets if the window was not complete. ``window`` 0 turns learning off.
    """

    sensors: int
    window: int
    rest_band: float = REST_BAND
    limit: float = LIMIT
    state: str = LEARNING
    offsets: list[float] = field(default_factory=list)
    refused: list[bool] = field(default_factory=list)
    samples: int = 0  #: consecutive samples at rest in the current window
    restarts: int = 0  #: windows begun again because a sample was not at rest
    why: str = ""  #: why learning ended without offsets

    def __post_init__(self) -> None:
        if self.sensors < 1:
            raise ValueError("zero learning needs at least one sensor")
        if self.window < 0:
            raise ValueError("the zero-learning window counts samples: give 0 (off) or more")
        self.offsets = [0.0] * self.sensors
        self.refused = [False] * self.sensors
        self._sum = [0.0] * self.sensors
        if self.window == 0:
            self.state, self.why = OFF, "zero learning is off"

    @property
    def active(self) -> bool:
        return self.state == LEARNING

    def at_rest(self, readings: list[float]) -> bool:
        """Whether one sample's readings [Pa] agree that every true pressure is zero."""
        near = sum(1 for p in readings if math.isfinite(p) and abs(p) <= self.rest_band)
        return 2 * near >= len(readings)

    def feed(self, readings: list[float]) -> None:
        """One sample of every sensor [Pa], taken while the caller knows the vehicle stands."""
        if self.state != LEARNING:
            return
        if len(readings) != self.sensors or not all(math.isfinite(p) for p in readings) \
                or not self.at_rest(readings):
            self._begin_again()  # a sample not at rest, or one without a number, begins the window again
            return
        for j, p in enumerate(readings):
            self._sum[j] += p
        self.samples += 1
        if self.samples >= self.window:
            for j in range(self.sensors):
                mean = self._sum[j] / self.samples
                if abs(mean) <= self.limit:
                    self.offsets[j] = mean
                else:
                    self.refused[j] = True
            self.state = LEARNT

    def _begin_again(self) -> None:
        if self.samples:
            self.restarts += 1
        self.samples = 0
        self._sum = [0.0] * self.sensors

    def stop(self, why: str) -> None:
        """The standstill is over: learning ends; without a complete window no offset is used."""
        if self.state == LEARNING:
            self.state, self.why = NOT_LEARNT, f"{why} after {self.samples} of {self.window} samples at rest"
            self.samples = 0
            self._sum = [0.0] * self.sensors

    def correct(self, j: int, reading: float) -> float:
        """Sensor ``j``'s reading [Pa] with its learnt zero removed."""
        return reading - self.offsets[j]

    def report(self) -> dict[str, object]:
        """What was learnt, in MPa, for a run's summary."""
        return {
            "state": self.state,
            "offsets_MPa": [round(o / 1e6, 7) for o in self.offsets],
            "refused": list(self.refused),
            "window_samples": self.window,
            "limit_MPa": self.limit / 1e6,
            "restarts": self.restarts,
            **({"why": self.why} if self.why else {}),
        }
