"""What the `hil` subcommands share: the bus, scenario and gain options, and the checks of their values.

Every check raises :class:`hil.errors.ConfigError` with the fix before anything runs; the CLI prints it as
``error: ...`` with exit status 2. Bus options are python-can's: ``-i/--interface``, ``-c/--channel``,
``-b/--bitrate`` go to ``can.Bus(...)``; with ``--bus python-can`` and no ``-i``, python-can's own config file
and ``CAN_INTERFACE``/``CAN_CHANNEL``/``CAN_BITRATE`` environment variables apply.
"""

from __future__ import annotations

import argparse
import math
import os
from pathlib import Path
from typing import Any

from hil.errors import ConfigError
from hil.files import out_dir
from hil.run.settings import MAX_DURATION_S

__all__ = [
    "MAX_CHANNELS",
    "MIN_RUN_S",
    "bus_options",
    "bus_spec",
    "dbc_path",
    "fault_schedule",
    "gains_from_args",
    "list_scenarios",
    "node_fault_schedule",
    "out_dir",
    "param_options",
    "pick_controllers",
    "positive_duration",
    "scenario_from_args",
    "scenario_options",
    "table_from_args",
    "term_as_interrupt",
]


def bus_options(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("bus")
    g.add_argument(
        "--bus",
        choices=("auto", "local", "python-can"),
        default="auto",
        help="auto: vcan0 if it exists, else the local loopback bus (default); python-can: -i/-c/-b "
        "or python-can's configuration",
    )
    g.add_argument("-i", "--interface", help="python-can interface, e.g. socketcan, pcan, kvaser, hil-local")
    g.add_argument("-c", "--channel", help="channel, e.g. vcan0, can0, PCAN_USBBUS1, 0, 127.0.0.1:PORT")
    g.add_argument("-b", "--bitrate", type=int, help="bit rate in bit/s, e.g. 500000")
    g.add_argument("--fd", action="store_true",
                   help="open the bus for CAN FD (python-can's fd=True; implied by a DBC with FD frames, --dbc fd)")
    g.add_argument("--data-bitrate", type=int, metavar="BPS",
                   help="CAN FD data-phase bit rate, e.g. 2000000 (python-can's data_bitrate)")
    g.add_argument("--connect-timeout", type=float, default=10.0, metavar="S",
                   help="keep trying to reach the bus this long, e.g. while `hil bus` starts (default: 10)")


def param_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--param", action="append", default=[], metavar="K=V",
                   help="controller gain, e.g. --param lam=3 --param k=0.1 (repeatable)")
    p.add_argument("--params", metavar="FILE.toml", help="controller gains from a TOML file of key = number")


def scenario_options(p: argparse.ArgumentParser, duration_help: str) -> None:
    p.add_argument("--scenario", default="tracking", metavar="NAME|FILE.toml",
                   help="built-in scenario name or a scenario TOML file (default: tracking; "
                   "`hil plant --list-scenarios` lists them)")
    p.add_argument("--dbc", help="DBC file (default: the packaged dbc/brake_hil.dbc); checked before anything runs")
    p.add_argument("--duration", type=float, help=duration_help)
    p.add_argument("--seed", type=int, help="sensor-noise seed (default: the scenario's)")
    p.add_argument("--valves", metavar="LIST",
                   help="comma-separated valve presets, one channel each (1..4), e.g. valve1,valve2; "
                   "default: the scenario's")
    p.add_argument("--temperature", type=float, metavar="DEGC",
                   help="ambient temperature in degC, within the plant's -40..125 (default: the scenario's)")
    p.add_argument("--no-fifo", action="store_true", help="do not ask for SCHED_FIFO (same as HIL_NO_FIFO=1)")


MAX_CHANNELS = 4  #: the DBC carries wheel pressures and commands for four channels


MIN_RUN_S = 0.1  #: the shortest `hil run`: ten ECU periods


def scenario_from_args(args: argparse.Namespace) -> Any:
    from hil.scenarios import scenario
    from plant.params import valve_preset

    sc = scenario(args.scenario)
    seed = getattr(args, "seed", None)
    if seed is not None:
        if not 0 <= seed < 2**63:
            raise ConfigError(f"--seed {seed} must be a non-negative integer below 2**63")
        sc = sc.with_(seed=seed)
    valves = getattr(args, "valves", None)
    if valves is not None:
        names = tuple(v.strip() for v in valves.split(","))
        if "" in names and any(names):
            raise ConfigError(f"--valves {valves!r} has an empty entry; give one preset per channel, "
                              "e.g. --valves valve1,valve2")
        names = tuple(n for n in names if n)
        if not 1 <= len(names) <= MAX_CHANNELS:
            raise ConfigError(
                f"--valves gives {len(names)} channel(s); the DBC carries 1..{MAX_CHANNELS}, "
                "e.g. --valves valve1,valve2"
            )
        for name in names:
            valve_preset(name)  # unknown preset: ConfigError listing the known ones
        sc = sc.with_(valves=names)
    temperature = getattr(args, "temperature", None)
    if temperature is not None:
        from plant.params import TEMPERATURE_RANGE_C

        lo, hi = TEMPERATURE_RANGE_C
        if not (math.isfinite(temperature) and lo <= temperature <= hi):
            raise ConfigError(f"--temperature {temperature} degC is outside the plant's {lo:g}..{hi:g} degC")
        sc = sc.with_(temperature_C=temperature)
    return sc


def dbc_path(args: argparse.Namespace) -> str | None:
    """Load and validate --dbc now, so a bad file is a one-line error before any process starts.

    cantools logs a warning of its own for some problems (a duplicate frame ID); validate_database reports
    them as the one-line error, so the warning is held back here rather than printed as a second line.
    """
    import logging

    from hil.wire.codec import load_database

    path = getattr(args, "dbc", None)
    logger = logging.getLogger("cantools")
    level = logger.level
    logger.setLevel(logging.ERROR)
    try:
        db = load_database(path)
    finally:
        logger.setLevel(level)
    from hil.sim.kernel import Schedule
    from hil.wire.codec import Codec

    try:  # the nodes take their periods from it: a schedule the rig cannot run is refused here, not mid-run
        Schedule.from_codec(Codec(db))
    except ConfigError as err:
        raise ConfigError(f"--dbc {path or 'dbc/brake_hil.dbc'}: {err}") from err
    return path


def fault_schedule(args: argparse.Namespace, dbc: str | None) -> Any:
    path = getattr(args, "faults", None)
    if path is None:
        return None
    from hil.run.faults import FaultSchedule
    from hil.wire.codec import Codec, load_database

    return FaultSchedule.load(path, Codec(load_database(dbc)))


# MAX_DURATION_S (hil.run.settings): the longest --duration any command takes, a week (a soak's log at 1 kHz
# grows by about 4 GB a day)


def positive_duration(value: float | None, default: float | None) -> float | None:
    if value is None:
        return default
    if not (math.isfinite(value) and value > 0):
        raise ConfigError(f"--duration {value} must be a positive number of seconds, e.g. --duration 6")
    if value > MAX_DURATION_S:
        raise ConfigError(f"--duration {value:g} s is beyond the longest run this tool takes ({MAX_DURATION_S:g} s, "
                          "a week); run it in parts")
    return value


def pick_controllers(name: str, allow_all: bool) -> list[str]:
    from ecu import controller_names
    from hil.run.settings import ALL_CONTROLLERS

    if allow_all and name == "all":
        return list(ALL_CONTROLLERS)
    known = controller_names()
    if name not in known:
        extra = ", all" if allow_all else ""
        raise ConfigError(f"unknown controller {name!r}; choose one of {', '.join(known)}{extra}")
    return [name]


def bus_spec(args: argparse.Namespace, may_start_broker: bool) -> Any:
    from hil.run.buses import resolve_bus

    if args.no_fifo if hasattr(args, "no_fifo") else False:
        os.environ["HIL_NO_FIFO"] = "1"
    timeout = getattr(args, "connect_timeout", 0.0)
    if not (math.isfinite(timeout) and timeout >= 0):
        raise ConfigError(f"--connect-timeout {timeout} must be a number of seconds >= 0, e.g. --connect-timeout 10")
    spec = resolve_bus(
        args.bus, args.interface, args.channel, args.bitrate, may_start_broker=may_start_broker
    )
    data_bitrate = getattr(args, "data_bitrate", None)
    if data_bitrate is not None and data_bitrate <= 0:
        raise ConfigError(f"--data-bitrate {data_bitrate} must be positive, e.g. --data-bitrate 2000000")
    fd = bool(getattr(args, "fd", False)) or data_bitrate is not None
    if not fd and getattr(args, "dbc", None) is not None:
        from hil.wire.codec import Codec, load_database

        fd = Codec(load_database(args.dbc)).has_fd  # the DBC sends FD frames: the bus must carry them
    if fd:
        spec.kwargs["fd"] = True
        if data_bitrate is not None:
            spec.kwargs["data_bitrate"] = data_bitrate
    return spec


def gains_from_args(args: argparse.Namespace, controllers: list[str]) -> dict[str, float]:
    """--params FILE then --param K=V (the command line wins), checked against every chosen law's gains."""
    from ecu import controller_defaults

    out: dict[str, float] = {}
    path = getattr(args, "params", None)
    if path:
        import tomllib

        try:
            data = tomllib.loads(Path(path).read_text(encoding="utf-8"))
        except FileNotFoundError:
            raise ConfigError(f"--params {path}: no such file; give a TOML file of `name = number` lines") from None
        except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as err:
            raise ConfigError(f"--params {path}: cannot read it as TOML ({err}); fix the file") from err
        for k, v in data.items():
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise ConfigError(f"--params {path}: key '{k}' is {v!r}; give a finite number, e.g. {k} = 3.0")
            out[k] = float(v)
    for item in getattr(args, "param", []) or []:
        key, sep, value = item.partition("=")
        key = key.strip()
        try:
            num = float(value)
        except ValueError:
            num = math.nan
        if not sep or not key or not math.isfinite(num):
            raise ConfigError(f"--param {item!r}: write NAME=NUMBER, e.g. --param lam=3")
        out[key] = num
    for name in controllers:
        known = controller_defaults(name)
        unknown = sorted(set(out) - set(known))
        if unknown:
            import difflib

            hints = [f"{u} (did you mean {m[0]}?)" if (m := difflib.get_close_matches(u, list(known), n=1)) else u
                     for u in unknown]
            raise ConfigError(f"controller {name!r} has no gain {', '.join(hints)}; its gains: "
                              f"{', '.join(f'{k}={v:g}' for k, v in known.items()) or 'none'}")
        from ecu import make_controller

        make_controller(name, **out)  # the values, checked by the law itself, before any bus is opened
    return out


def table_from_args(args: argparse.Namespace, channels: int) -> tuple[Any, str | None]:
    path = getattr(args, "table", None)
    if path is None:
        return None, None
    from hil.tables import load_table

    tables, meta = load_table(path)
    if len(tables) not in (1, channels) and len(tables) < channels:
        raise ConfigError(f"--table {path} holds {len(tables)} channel(s) but the ECU drives {channels}; "
                          f"calibrate {channels} channels or give --channels {len(tables)}")
    return tables[:channels] if len(tables) >= channels else tables, f"{path} ({meta})"


def node_fault_schedule(args: argparse.Namespace, dbc: str | None, role: str, channels: int | None = None) -> Any:
    schedule = fault_schedule(args, dbc)
    if schedule is None:
        return None
    if channels is not None:
        from hil.wire.codec import Codec, load_database

        schedule.validate(Codec(load_database(dbc)), channels=channels)
    if schedule.restarts():
        raise ConfigError(f"--faults {args.faults}: process restarts (ecu_restart, plant_restart) are carried out "
                          "by `hil run --faults`, not by one node; remove them here")
    if role == "ecu" and schedule.sensor():
        raise ConfigError(f"--faults {args.faults}: sensor faults belong to the plant side; give them to "
                          "`hil plant --faults`")
    return schedule


def list_scenarios() -> int:
    from hil.scenarios import describe_builtins

    for name, desc in describe_builtins():
        print(f"{name:14s} {desc}")
    return 0


def term_as_interrupt(fn: Any) -> Any:
    """SIGTERM (docker stop, kill, timeout) ends a standalone command the way Ctrl-C does: stats, flush."""

    def wrapped(args: argparse.Namespace) -> int:
        from hil.run.interrupts import sigterm_as_interrupt

        with sigterm_as_interrupt():
            return int(fn(args))

    return wrapped
