"""Scenarios: what the rig runs (valves per channel, master-pressure profile, demand profile, temperature,
sensor seed, duration), kept as TOML files.

A scenario belongs to the rig side only: the plant emulator (``hil plant``) runs it and sends the demand on
the bus as ``BrakePressureDemand``; the ECU never sees a scenario. The built-in scenarios are the ``*.toml``
files next to this module (``hil plant --list-scenarios``); a user's own is any file with the same keys
(``--scenario my.toml``). Keys, units at the edge (MPa, s, degC):

``description``  text
``duration_s``   scenario time the rig runs [s], > 0
``temperature_C`` ambient temperature [degC], -40..125
``seed``         sensor-noise seed, integer >= 0
``standstill_s`` seconds the rig stands still before scenario time 0, 0..60 (default 0): master and demand
                 held at their first values, RigState wait; an ECU learns its sensors' zeros there
``valves``       one valve preset per channel, 1..4 of them (``plant.params.VALVE_PRESETS``)
``master_MPa``   master-cylinder pressure profile: ``[[t_s, p_MPa], [t_s, p_MPa, "smooth"], ...]``, times >= 0
``demand_MPa``   the pressure demand, the same form; one profile for every channel

A point's optional third entry is the shape of the segment that ends there: ``linear`` (default),
``smooth`` (raised cosine) or ``step``; the value is held after the last point. A malformed file is refused
with one line naming the file, the key and the fix.
"""

from __future__ import annotations

import difflib
import importlib.resources
import math
import tomllib
from pathlib import Path
from typing import Any

from hil.errors import ConfigError
from hil.sim.scenario import Scenario
from plant.params import TEMPERATURE_RANGE_C
from plant.profiles import Profile

__all__ = ["BUILTIN", "Scenario", "builtin_names", "load_scenario", "scenario", "tracking_master",
           "tracking_reference"]

MPA = 1.0e6
T_MIN_C, T_MAX_C = TEMPERATURE_RANGE_C  #: the plant's temperature range
MAX_CHANNELS = 4  #: the DBC carries demands, pressures and commands for four channels
MAX_FILE_BYTES = 1024 * 1024  #: a scenario file is read only if it is a regular file of at most this size

_KEYS = {
    "description": "text",
    "duration_s": "seconds > 0",
    "temperature_C": f"degC in {T_MIN_C:g}..{T_MAX_C:g}",
    "seed": "an integer >= 0",
    "standstill_s": "seconds in 0..60 the rig stands still (pressures zero) before scenario time 0",
    "valves": 'a list of 1..4 valve presets, e.g. ["valve1", "valve2"]',
    "master_MPa": 'a list of [t_s, p_MPa] or [t_s, p_MPa, "smooth"] points',
    "demand_MPa": 'a list of [t_s, p_MPa] or [t_s, p_MPa, "smooth"] points',
}
_REQUIRED = ("duration_s", "valves", "master_MPa", "demand_MPa")


def _builtin_dir() -> Path:
    return Path(str(importlib.resources.files("hil.scenarios")))


def builtin_names() -> list[str]:
    """Names of the scenarios shipped with the package (the ``*.toml`` files of this package)."""
    return sorted(p.stem for p in _builtin_dir().glob("*.toml"))


def _fail(where: str, key: str, problem: str) -> ConfigError:
    return ConfigError(f"{where}: key '{key}' {problem}; expected {_KEYS.get(key, '?')}")


def _number(where: str, key: str, v: Any) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise _fail(where, key, f"is {v!r}, not a finite number")
    return float(v)


def _profile(where: str, key: str, v: Any) -> Profile:
    if not isinstance(v, list) or not v:
        raise _fail(where, key, f"is {v!r}, not a non-empty list of points")
    points: list[tuple[float, float] | tuple[float, float, str]] = []
    for j, p in enumerate(v):
        if not isinstance(p, list) or len(p) not in (2, 3):
            raise _fail(where, key, f"point {j + 1} is {p!r}, not [t_s, p_MPa] or [t_s, p_MPa, shape]")
        t = _number(where, key, p[0])
        if t < 0.0:  # scenario time starts at 0 (a standstill comes before it: standstill_s)
            raise _fail(where, key, f"point {j + 1} is at {t:g} s, before scenario time 0; start the profile at "
                                    "0 s (for time at rest before it, use standstill_s)")
        pv = _number(where, key, p[1])
        if not 0.0 <= pv <= 10.0:
            raise _fail(where, key, f"point {j + 1} has pressure {pv} MPa, outside the sensors' 0..10 MPa")
        if len(p) == 3:
            points.append((t, pv * MPA, p[2]))
        else:
            points.append((t, pv * MPA))
    try:
        return Profile.from_points(points)
    except ConfigError as err:
        raise _fail(where, key, str(err)) from None


def from_mapping(data: dict[str, Any], name: str, where: str) -> Scenario:
    """A :class:`Scenario` from the keys of a scenario file; ConfigError naming ``where`` and the key."""
    from plant.params import VALVE_PRESETS

    for key in data:
        if key not in _KEYS:
            close = difflib.get_close_matches(key, list(_KEYS), n=1)
            hint = f"did you mean '{close[0]}'?" if close else f"known keys: {', '.join(_KEYS)}"
            raise ConfigError(f"{where}: unknown key '{key}'; {hint}")
    for key in _REQUIRED:
        if key not in data:
            raise ConfigError(f"{where}: key '{key}' is missing; add it ({_KEYS[key]})")
    duration = _number(where, "duration_s", data["duration_s"])
    if duration <= 0:
        raise _fail(where, "duration_s", f"is {duration}, not positive")
    from hil.run.settings import MAX_DURATION_S

    if duration > MAX_DURATION_S:  # as --duration: 1e300 ran until it was killed, a megabyte of log a second
        raise _fail(where, "duration_s", f"is {duration:g} s, beyond the longest run this tool takes "
                    f"({MAX_DURATION_S:g} s, a week)")
    temperature = _number(where, "temperature_C", data.get("temperature_C", 20.0))
    if not T_MIN_C <= temperature <= T_MAX_C:
        raise _fail(where, "temperature_C", f"is {temperature}, outside the range")
    seed = data.get("seed", 0)
    if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed < 2**63:
        raise _fail(where, "seed", f"is {seed!r}")
    standstill = _number(where, "standstill_s", data.get("standstill_s", 0.0))
    if not 0.0 <= standstill <= 60.0:
        raise _fail(where, "standstill_s", f"is {standstill}, outside 0..60")
    valves = data["valves"]
    if not isinstance(valves, list) or not 1 <= len(valves) <= MAX_CHANNELS:
        raise _fail(where, "valves", f"is {valves!r}")
    for v in valves:
        if v not in VALVE_PRESETS:
            close = difflib.get_close_matches(str(v), list(VALVE_PRESETS), n=1)
            hint = f"did you mean '{close[0]}'?" if close else f"known: {', '.join(sorted(VALVE_PRESETS))}"
            raise ConfigError(f"{where}: key 'valves' names unknown valve preset {v!r}; {hint}")
    description = data.get("description", "")
    if not isinstance(description, str):
        raise _fail(where, "description", f"is {description!r}")
    return Scenario(
        name=name,
        valves=tuple(valves),
        master=_profile(where, "master_MPa", data["master_MPa"]),
        demand=_profile(where, "demand_MPa", data["demand_MPa"]),
        duration=duration,
        temperature_C=temperature,
        seed=seed,
        description=description,
        standstill_s=standstill,
        source=where,
    )


def load_scenario(path: str | Path, name: str | None = None) -> Scenario:
    """Read a scenario file; ConfigError with the file, the key and the fix when it is malformed."""
    from hil.files import read_regular

    p = Path(path)
    if not p.exists():
        raise ConfigError(f"{p}: no such scenario file; give a .toml path or one of {', '.join(builtin_names())}")
    raw = read_regular(p, "scenario file", MAX_FILE_BYTES, ConfigError)
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as err:
        raise ConfigError(f"{p}: not a UTF-8 text file ({err.reason}); give a scenario TOML file") from err
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise ConfigError(f"{p}: not valid TOML ({err}); fix the syntax there") from err
    return from_mapping(data, name or p.stem, str(p))


def scenario(name_or_path: str) -> Scenario:
    """A built-in scenario by name (``tracking``), or a scenario file by path (``my.toml``)."""
    known = builtin_names()
    if name_or_path in known:
        return load_scenario(_builtin_dir() / f"{name_or_path}.toml", name_or_path)
    if name_or_path.endswith(".toml") or "/" in name_or_path or Path(name_or_path).is_file():
        return load_scenario(name_or_path)
    close = difflib.get_close_matches(name_or_path, known, n=1)
    hint = f"did you mean {close[0]!r}? " if close else ""
    raise ConfigError(f"unknown scenario {name_or_path!r}; {hint}known: {', '.join(known)}, or a path to a .toml file")


def describe_builtins() -> list[tuple[str, str]]:
    """(name, description) of every built-in scenario."""
    return [(n, scenario(n).description) for n in builtin_names()]


def tracking_master() -> Profile:
    """The tracking scenario's master-pressure profile (the driver presses at 1 MPa/s, then holds)."""
    return scenario("tracking").master


def tracking_reference() -> Profile:
    """The tracking scenario's demand (Fig 15's dynamical reference)."""
    return scenario("tracking").demand


class _Builtins(dict[str, Scenario]):
    """``BUILTIN[name]``: the built-in scenarios, read from their files on first use."""

    def __missing__(self, key: str) -> Scenario:
        if key not in builtin_names():
            raise KeyError(key)
        sc = scenario(key)
        self[key] = sc
        return sc


BUILTIN: dict[str, Scenario] = _Builtins()
