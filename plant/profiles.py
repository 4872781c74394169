"""Time profiles for the plant inputs (master-cylinder pressure) and the ECU references.

A profile is a pure function of time: piecewise segments between breakpoints, each either a straight ramp
or a smooth (raised-cosine) transition, held constant after the last breakpoint. Values are SI (Pa).
"""

from __future__ import annotations

import bisect
import math
from collections.abc import Sequence
from dataclasses import dataclass

from core.errors import ConfigError

_SHAPES = ("linear", "smooth", "step")


@dataclass(frozen=True)
class Profile:
    """Breakpoints (t_k, value_k); segment k runs from t_{k-1} to t_k with shapes[k]."""

    times: tuple[float, ...]
    values: tuple[float, ...]
    shapes: tuple[str, ...]

    @classmethod
    def from_points(cls, points: Sequence[tuple[float, float] | tuple[float, float, str]]) -> Profile:
        if not points:
            raise ConfigError("a profile needs at least one (time, value) point")
        ts: list[float] = []
        vs: list[float] = []
        shapes: list[str] = []
        for p in points:
            t, v = float(p[0]), float(p[1])
            shape = p[2] if len(p) > 2 else "linear"
            if shape not in _SHAPES:
                raise ConfigError(f"profile shape {shape!r} unknown; use one of {', '.join(_SHAPES)}")
            if not (math.isfinite(t) and math.isfinite(v)):
                raise ConfigError(f"profile point ({t}, {v}) is not finite")
            if ts and t <= ts[-1]:
                raise ConfigError(f"profile times must increase strictly; {t} follows {ts[-1]}")
            ts.append(t)
            vs.append(v)
            shapes.append(str(shape))
        return cls(tuple(ts), tuple(vs), tuple(shapes))

    @classmethod
    def constant(cls, value: float) -> Profile:
        return cls.from_points([(0.0, value)])

    def value(self, t: float) -> float:
        ts = self.times
        if t <= ts[0]:
            return self.values[0]
        k = bisect.bisect_right(ts, t)
        if k >= len(ts):
            return self.values[-1]
        t0, t1 = ts[k - 1], ts[k]
        v0, v1 = self.values[k - 1], self.values[k]
        s = (t - t0) / (t1 - t0)
        shape = self.shapes[k]
        if shape == "smooth":
            s = 0.5 - 0.5 * math.cos(math.pi * s)
        elif shape == "step":
            s = 0.0
        return v0 + (v1 - v0) * s

    def rate(self, t: float) -> float:
        """Time derivative [unit/s] (right derivative at breakpoints)."""
        ts = self.times
        if t < ts[0]:
            return 0.0
        k = bisect.bisect_right(ts, t)
        if k >= len(ts):
            return 0.0
        t0, t1 = ts[k - 1], ts[k]
        v0, v1 = self.values[k - 1], self.values[k]
        shape = self.shapes[k]
        if shape == "step":
            return 0.0
        if shape == "smooth":
            s = (t - t0) / (t1 - t0)
            return (v1 - v0) * 0.5 * math.pi * math.sin(math.pi * s) / (t1 - t0)
        return (v1 - v0) / (t1 - t0)

    def shifted(self, dt: float) -> Profile:
        """The same profile starting ``dt`` seconds later (held at its first value before that)."""
        return Profile(tuple(t + dt for t in self.times), self.values, self.shapes)

    def scaled(self, factor: float) -> Profile:
        return Profile(self.times, tuple(v * factor for v in self.values), self.shapes)
