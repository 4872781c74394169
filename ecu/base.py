"""The one interface every control law implements, and the registry that finds a law by name.

A controller runs at a fixed period (10 ms, 100 Hz, as on the paper's rig). Each call to `step()` gets the
newest measurement of one channel and returns that channel's valve command. Controllers never read a clock:
time is the step count times the period. Units are SI inside (Pa, A, s).
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, ClassVar

from core.command import SAFE_COMMAND as SAFE_COMMAND  # re-exported: the safe state is a law's too
from core.command import ValveCommand, ValveMode
from core.errors import ConfigError

ECU_PERIOD = 0.01  #: control period [s]
I_MAX = 1.5  #: largest coil current a controller may command [A]

MODE_OFF, MODE_CURRENT, MODE_PWM = ValveMode.OFF, ValveMode.CURRENT, ValveMode.PWM


@dataclass(frozen=True)
class Measurement:
    """Newest values seen by the ECU for one channel (SI)."""

    pm: float  #: master pressure [Pa]
    pw: float  #: wheel pressure [Pa]
    pw_ref: float  #: reference wheel pressure [Pa]
    temperature_C: float = 20.0
    #: rate of the reference [Pa/s] when the reference generator provides it; laws that need it fall
    #: back to a backward difference of pw_ref otherwise
    pw_ref_rate: float | None = None
    #: mean of the wheel readings the ECU received this period [Pa], where the node gives it: on readings
    #: coarser than the sensor noise it moves by less than one step (ecu.smc._SmcBase._stuck)
    pw_mean: float | None = None


#: a law's output: the valve command of :mod:`core.command`, the same type the plant's driver takes
Command = ValveCommand


class Controller(ABC):
    """Base class: `step(meas) -> Command`, `reset()`, `components` (the law's internal terms)."""

    name: ClassVar[str] = ""
    #: tunable parameters and their defaults; unknown keyword arguments are rejected
    defaults: ClassVar[dict[str, float]] = {}
    #: how much of the newest sensor data the law's input is fitted to [s] (0: the newest reading alone).
    #: The ECU draws a straight line through the readings of this window and hands the law its value at the
    #: newest one: the sensor noise averaged down without the lag of a mean.
    input_window_s: ClassVar[float] = 0.0

    def __init__(self, period: float = ECU_PERIOD, **params: float) -> None:
        unknown = sorted(set(params) - set(self.defaults))
        if unknown:
            known = ", ".join(sorted(self.defaults)) or "none"
            raise ConfigError(f"controller {self.name!r}: unknown parameter(s) {', '.join(unknown)}; known: {known}")
        self.period = period
        self.params: dict[str, float] = {**self.defaults, **{k: float(v) for k, v in params.items()}}
        for k, v in self.params.items():
            problem = _param_problem(k, v, self.defaults[k])
            if problem is not None:
                raise ConfigError(f"controller {self.name!r}: parameter {k}={v:g} {problem}")
        self.components: dict[str, float] = {}
        self.reset()

    @abstractmethod
    def reset(self) -> None:
        """Forget all history (integrators, previous samples)."""

    @abstractmethod
    def step(self, meas: Measurement) -> Command:
        """One control period: newest measurement in, command out."""

    @staticmethod
    def clamp_current(i: float) -> float:
        return min(max(i, 0.0), I_MAX)


PARAM_MAX = 1.0e9  #: no gain, time or threshold of these laws is meaningful beyond this


def _param_problem(name: str, v: float, default: float) -> str | None:
    """Why a law's parameter value cannot be used, or None. Every gain, time constant and threshold of the
    laws here is non-negative; ``lam`` (the sliding surface's lambda, eq 24, divided by in eq 27) and ``phi``
    (the boundary layer of the classic SMC's saturation, divided by) are positive;
    ``*_window`` parameters count ECU periods (whole numbers >= 1); only limits and thresholds (a default
    that is infinite, or ``_thr_`` / ``_limit_`` in the name) may be +inf, which turns them off."""
    if math.isnan(v):
        return "must be a number"
    can_be_off = math.isinf(default) or "_thr_" in name or "_limit_" in name
    if math.isinf(v) and not (can_be_off and v > 0):
        return f"must be finite (at most {PARAM_MAX:g})"
    if not math.isinf(v) and abs(v) > PARAM_MAX:
        return f"is beyond {PARAM_MAX:g}"
    if name.endswith("_window"):
        if v < 1 or v != int(v):
            return "counts ECU periods: give a whole number >= 1"
    elif name in ("lam", "lambda"):
        if v <= 0:
            return "must be positive (eq 27 divides by it)"
    elif name == "phi":
        if v <= 0:
            return "must be positive (the saturation S/phi divides by it)"
    elif v < 0:
        return "must not be negative"
    return None


param_problem = _param_problem  #: the same rule for a value written at run time (hil.nodes.diag's UDS writes)

_REGISTRY: dict[str, Callable[..., Controller]] = {}


def register(cls: type[Controller]) -> type[Controller]:
    """Class decorator: make a controller findable by its `name`."""
    _REGISTRY[cls.name] = cls
    return cls


def controller_names() -> list[str]:
    return list(_REGISTRY)


def controller_defaults(name: str) -> dict[str, float]:
    """The tunable parameters of a registered law and their defaults (empty for an unknown name)."""
    factory = _REGISTRY.get(name)
    return dict(getattr(factory, "defaults", {}))


def controller_input_window(name: str) -> float:
    """A registered law's :attr:`Controller.input_window_s` [s] (0 for an unknown name)."""
    return float(getattr(_REGISTRY.get(name), "input_window_s", 0.0))


def make_controller(name: str, **kwargs: Any) -> Controller:
    """Build a registered controller by name; a clear error lists the known names."""
    try:
        factory = _REGISTRY[name]
    except KeyError:
        raise ConfigError(f"unknown controller {name!r}; known: {', '.join(_REGISTRY)}") from None
    return factory(**kwargs)
