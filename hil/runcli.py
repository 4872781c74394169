"""The CAN subcommands of `hil`: run, plant, ecu, record, bus, vcan.

Each handler checks its options first and raises :class:`hil.errors.ConfigError` with the fix; the CLI prints
that as ``error: ...`` with exit status 2. Bus options are python-can's: ``-i/--interface``, ``-c/--channel``,
``-b/--bitrate`` go to ``can.Bus(...)``; with ``--bus python-can`` and no ``-i``, python-can's own config file
and ``CAN_INTERFACE``/``CAN_CHANNEL``/``CAN_BITRATE`` environment variables apply.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from hil.errors import BusError, ConfigError, HilError

__all__ = ["add_subparsers"]

#: the subcommands this module and the modules it loads define (hil.cli builds only these for them)
COMMANDS = frozenset({"run", "plant", "ecu", "record", "bus", "vcan", "check-log", "faults", "soak", "calibrate"})

VCAN_COMMANDS = ("modprobe vcan", "ip link add dev vcan0 type vcan", "ip link set up vcan0")


def _bus_options(p: argparse.ArgumentParser) -> None:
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
    g.add_argument("--connect-timeout", type=float, default=10.0, metavar="S",
                   help="keep trying to reach the bus this long, e.g. while `hil bus` starts (default: 10)")


def _param_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--param", action="append", default=[], metavar="K=V",
                   help="controller gain, e.g. --param lam=3 --param k=0.1 (repeatable)")
    p.add_argument("--params", metavar="FILE.toml", help="controller gains from a TOML file of key = number")


def _scenario_options(p: argparse.ArgumentParser, duration_help: str) -> None:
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
                   help="ambient temperature in degC, -40..125 (default: the scenario's)")
    p.add_argument("--no-fifo", action="store_true", help="do not ask for SCHED_FIFO (same as HIL_NO_FIFO=1)")


def add_subparsers(sub: Any) -> None:
    """Add run, plant, ecu, record, bus and vcan to the `hil` subparsers."""
    p = sub.add_parser(
        "run", help="plant + ECU + recorder over CAN; writes candump.log, summary.json, report.png"
    )
    p.add_argument("--controller", default="smc-lpd", help="controller name or 'all' (default: smc-lpd)")
    _scenario_options(p, "seconds to run (default: the scenario's duration)")
    p.add_argument("--out", default="hil-run", help="output directory (default: ./hil-run)")
    p.add_argument("--lockstep", action="store_true", help="one process, virtual bus, simulated time")
    p.add_argument("--faults", metavar="FILE",
                   help="fault schedule (TOML, or YAML with pyyaml); see docs/reliability.md")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--table", metavar="TABLE.json",
                   help="the ECU's calibration table from `hil calibrate` (default: the packaged nominal table)")
    _param_options(p)
    _bus_options(p)
    p.set_defaults(func=cmd_run)

    p = sub.add_parser("plant", help="the rig: plant emulator and scenario sequencer (demand on the bus)")
    _scenario_options(p, "scenario seconds to run, counted from the scenario start (default: the scenario's)")
    p.add_argument("--start", choices=("ecu", "now"), default="ecu",
                   help="ecu: start the scenario clock at the first valid EcuStatusA (default); now: at once")
    p.add_argument("--list-scenarios", action="store_true", help="list the built-in scenarios and exit")
    p.add_argument("--faults", metavar="FILE", help="fault schedule (TOML/YAML); the plant side's faults apply")
    _bus_options(p)
    p.set_defaults(func=cmd_plant)

    p = sub.add_parser("ecu", help="the ECU alone on a bus: tracks the BrakePressureDemand it receives")
    p.add_argument("--controller", default="smc-lpd", help="controller name (default: smc-lpd)")
    p.add_argument("--channels", type=int, default=4, help="valve channels the ECU drives, 1..4 (default: 4)")
    p.add_argument("--table", metavar="TABLE.json",
                   help="calibration table from `hil calibrate` (default: the packaged nominal table)")
    _param_options(p)
    p.add_argument("--dbc", help="DBC file (default: the packaged dbc/brake_hil.dbc); checked before anything runs")
    p.add_argument("--duration", type=float, help="seconds to run (default: until Ctrl-C)")
    p.add_argument("--faults", metavar="FILE", help="fault schedule (TOML/YAML); the ECU side's faults apply")
    p.add_argument("--no-fifo", action="store_true", help="do not ask for SCHED_FIFO (same as HIL_NO_FIFO=1)")
    _bus_options(p)
    p.set_defaults(func=cmd_ecu)

    p = sub.add_parser("record", help="write every frame on a bus to a candump -L log until Ctrl-C")
    p.add_argument("--out", default="candump.log", help="log file (default: ./candump.log)")
    p.add_argument("--duration", type=float, help="seconds to record (default: until Ctrl-C)")
    _bus_options(p)
    p.set_defaults(func=cmd_record)

    p = sub.add_parser("bus", help="start the local loopback bus broker and print its channel string")
    p.add_argument("--port", type=int, default=0, help="TCP port on 127.0.0.1 (default: chosen by the OS)")
    p.add_argument("--latency", action="store_true", help="measure one-way latency at 1000 frames/s and exit")
    p.set_defaults(func=cmd_bus)

    p = sub.add_parser("vcan", help="print (or with --apply, run) the commands that create vcan0")
    p.add_argument("--apply", action="store_true", help="run them (needs root and a kernel with vcan)")
    p.set_defaults(func=cmd_vcan)

    p = sub.add_parser("check-log", help="read a candump -L log: frames, E2E failures, lost frames, unknown IDs")
    p.add_argument("log", help="candump -L log file")
    p.add_argument("--dbc", help="DBC file (default: the packaged dbc/brake_hil.dbc)")
    p.add_argument("--channels", type=int,
                   help="channels to judge tracking on (default: those the rig sent a non-zero demand for)")
    p.set_defaults(func=cmd_check_log)

    from hil import calibrate, faultmatrix, soak

    faultmatrix.add_subparser(sub)
    calibrate.add_subparser(sub)
    soak.add_subparser(sub)


# ----------------------------------------------------------------------------------------- helpers


MAX_CHANNELS = 4  #: the DBC carries wheel pressures and commands for four channels
MIN_RUN_S = 0.1  #: the shortest `hil run`: ten ECU periods


def _scenario(args: argparse.Namespace) -> Any:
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
        names = tuple(v.strip() for v in valves.split(",") if v.strip())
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
        if not (math.isfinite(temperature) and -40.0 <= temperature <= 125.0):
            raise ConfigError(f"--temperature {temperature} degC is outside the plant's -40..125 degC")
        sc = sc.with_(temperature_C=temperature)
    return sc


def _out_dir(path: str) -> Path:
    """Create the output directory now; an unwritable one is a one-line error, not a traceback later."""
    if not str(path).strip():
        raise ConfigError("--out '': give a directory, e.g. --out out/run (an empty path would write into the "
                          "current directory)")
    out = Path(path)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise ConfigError(f"--out {path}: cannot create the directory ({err.strerror or err}); choose another") from err
    probe = out / ".hil-write-test"
    try:  # os.access says yes to root even on a read-only file system: try it
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as err:
        raise ConfigError(f"--out {path}: the directory is not writable ({err.strerror or err}); choose another") \
            from err
    return out


def _dbc(args: argparse.Namespace) -> str | None:
    """Load and validate --dbc now, so a bad file is a one-line error before any process starts.

    cantools logs a warning of its own for some problems (a duplicate frame ID); validate_database reports
    them as the one-line error, so the warning is held back here rather than printed as a second line.
    """
    import logging

    from hil.codec import load_database

    path = getattr(args, "dbc", None)
    logger = logging.getLogger("cantools")
    level = logger.level
    logger.setLevel(logging.ERROR)
    try:
        load_database(path)
    finally:
        logger.setLevel(level)
    return path


def _faults(args: argparse.Namespace, dbc: str | None) -> Any:
    path = getattr(args, "faults", None)
    if path is None:
        return None
    from hil.codec import Codec, load_database
    from hil.faults import FaultSchedule

    return FaultSchedule.load(path, Codec(load_database(dbc)))


def _duration(value: float | None, default: float | None) -> float | None:
    if value is None:
        return default
    if not (math.isfinite(value) and value > 0):
        raise ConfigError(f"--duration {value} must be a positive number of seconds, e.g. --duration 6")
    return value


def _controller(name: str, allow_all: bool) -> list[str]:
    from ecu import controller_names
    from hil.runner import ALL_CONTROLLERS

    if allow_all and name == "all":
        return list(ALL_CONTROLLERS)
    known = controller_names()
    if name not in known:
        extra = ", all" if allow_all else ""
        raise ConfigError(f"unknown controller {name!r}; choose one of {', '.join(known)}{extra}")
    return [name]


def _spec(args: argparse.Namespace, may_start_broker: bool) -> Any:
    from hil.runner import resolve_bus

    if args.no_fifo if hasattr(args, "no_fifo") else False:
        os.environ["HIL_NO_FIFO"] = "1"
    return resolve_bus(
        args.bus, args.interface, args.channel, args.bitrate, may_start_broker=may_start_broker
    )


# ---------------------------------------------------------------------------------------- commands


def cmd_run(args: argparse.Namespace) -> int:
    from hil.runner import run, sigterm_as_interrupt

    with sigterm_as_interrupt():  # SIGTERM anywhere in the run, analysis included, ends it as Ctrl-C does
        return _cmd_run(args, run)


def _cmd_run(args: argparse.Namespace, run: Any) -> int:
    controllers = _controller(args.controller, allow_all=True)
    sc = _scenario(args)
    duration = _duration(args.duration, sc.duration)
    if duration < MIN_RUN_S:
        raise ConfigError(f"--duration {duration:g}: a run needs at least {MIN_RUN_S:g} s (the ECU has to see "
                          "valid pressures and demand before it controls), e.g. --duration 6")
    if args.lockstep and (args.interface or args.channel or args.bus != "auto" or args.bitrate is not None):
        raise ConfigError("--lockstep runs on its own virtual bus; drop --bus/-i/-c/-b or drop --lockstep")
    dbc = _dbc(args)
    faults = _faults(args, dbc)
    params = _params(args, controllers)
    table, table_source = _table(args, sc.channels)
    spec = None if args.lockstep else _spec(args, may_start_broker=True)
    out = _out_dir(args.out)
    summary = run(
        sc,
        controllers,
        out,
        lockstep=args.lockstep,
        spec=spec,
        duration=duration,
        progress=not args.no_progress and sys.stderr.isatty(),
        faults=faults,
        dbc=dbc,
        table=table,
        table_source=table_source,
        params=params,
    )
    for name, entry in summary["controllers"].items():
        if "rmse_MPa" not in entry:
            print(f"{name}: {entry.get('status')}: no readable log")
            continue
        rates = entry.get("rates_hz", {})
        by_ch = ", ".join(f"{v:.4f}" for v in entry["rmse_MPa_by_channel"])
        print(
            f"{name}: RMSE {entry['rmse_MPa']:.4f} MPa (channels {by_ch}); "
            f"PlantPressures {rates.get('PlantPressures', 0):.1f} Hz, "
            f"ValveCommandA {rates.get('ValveCommandA', 0):.1f} Hz"
        )
        for role, rep in entry.get("nodes", {}).items():
            parts = []
            for message, block in rep.get("e2e", {}).items():
                odd = {k: v for k, v in block["counts"].items() if v and k != "OK"}
                shown = ", ".join(f"{k} {v}" for k, v in odd.items())
                parts.append(f"{message} {block['state']} (OK {block['counts']['OK']}{', ' + shown if shown else ''})")
            safety = rep.get("safety", {})
            extra = (f"; safe entries {safety.get('safe_entries', 0)}" if role == "ecu"
                     else f"; channel timeouts {safety.get('timeouts', 0)}")
            print(f"  {role} E2E: {'; '.join(parts)}{extra}")
    if faults is not None:
        for name, entry in summary["controllers"].items():
            inj = entry.get("injections", {})
            print(f"{name}: {inj.get('events', 0)} of {faults.n_events} scheduled fault event(s) injected "
                  f"({inj.get('records', 0)} records in faults.jsonl)")
    from hil.verdict import EXIT_CODES

    status = summary.get("status", "failed")
    print(f"run {status}" + (":" if summary.get("problems") else ""), file=sys.stderr if status != "ok" else sys.stdout)
    for problem in summary.get("problems", []):
        print(f"  - {problem}", file=sys.stderr)
    print(f"wrote {Path(args.out) / 'summary.json'}")
    return EXIT_CODES.get(status, 3)


def _params(args: argparse.Namespace, controllers: list[str]) -> dict[str, float]:
    """--params FILE then --param K=V (the command line wins), checked against every chosen law's gains."""
    from ecu.base import _REGISTRY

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
        known = getattr(_REGISTRY.get(name), "defaults", {})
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


def _table(args: argparse.Namespace, channels: int) -> tuple[Any, str | None]:
    path = getattr(args, "table", None)
    if path is None:
        return None, None
    from hil.tables import load_table

    tables, meta = load_table(path)
    if len(tables) not in (1, channels) and len(tables) < channels:
        raise ConfigError(f"--table {path} holds {len(tables)} channel(s) but the ECU drives {channels}; "
                          f"calibrate {channels} channels or give --channels {len(tables)}")
    return tables[:channels] if len(tables) >= channels else tables, f"{path} ({meta})"


def _node_faults(args: argparse.Namespace, dbc: str | None, role: str, channels: int | None = None) -> Any:
    schedule = _faults(args, dbc)
    if schedule is None:
        return None
    if channels is not None:
        from hil.codec import Codec, load_database

        schedule.validate(Codec(load_database(dbc)), channels=channels)
    if schedule.restarts():
        raise ConfigError(f"--faults {args.faults}: process restarts (ecu_restart, plant_restart) are carried out "
                          "by `hil run --faults`, not by one node; remove them here")
    if role == "ecu" and schedule.sensor():
        raise ConfigError(f"--faults {args.faults}: sensor faults belong to the plant side; give them to "
                          "`hil plant --faults`")
    return schedule


def _list_scenarios() -> int:
    from hil.scenarios import describe_builtins

    for name, desc in describe_builtins():
        print(f"{name:14s} {desc}")
    return 0


def _run_node(role: str, args: argparse.Namespace) -> int:
    from hil.codec import Codec, load_database
    from hil.nodes import EcuNode
    from hil.rt import PeriodicLoop
    from hil.runner import ECU_PERIOD, PLANT_PERIOD, open_bus

    node: Any
    if role == "plant":
        if args.list_scenarios:
            return _list_scenarios()
        sc = _scenario(args)
        duration = _duration(args.duration, sc.duration)
        controllers: list[str] = []
    else:
        controllers = _controller(args.controller, allow_all=False)
        duration = _duration(args.duration, None)
        if not 1 <= args.channels <= MAX_CHANNELS:
            raise ConfigError(f"--channels {args.channels}: the DBC carries 1..{MAX_CHANNELS}, e.g. --channels 3")
        params = _params(args, controllers)
        table, table_source = _table(args, args.channels)
    dbc = _dbc(args)
    faults = _node_faults(args, dbc, role, sc.channels if role == "plant" else None)
    spec = _spec(args, may_start_broker=False)
    codec = Codec(load_database(dbc))
    from hil.faults import FaultBus, InjectionLog, SensorFaults

    bus_faults = faults.for_bus(role, codec) if faults is not None else []
    inj = InjectionLog()
    with open_bus(spec.kwargs, connect_timeout=args.connect_timeout) as raw_bus:
        bus: Any = FaultBus(raw_bus, bus_faults, codec, inj, role) if bus_faults else raw_bus
        if role == "plant":
            from hil.rig import PlantNode

            node = PlantNode(bus, codec, sc, start=args.start, duration=duration)
            if faults is not None and faults.sensor():
                node.sensor_hook = SensorFaults(faults.sensor(), inj, faults.seed)
            period = PLANT_PERIOD
            what = (f"rig: scenario {sc.name!r} ({sc.channels} channel(s), {duration:g} s"
                    f"{', starts when the ECU is on the bus' if args.start == 'ecu' else ''})")
        else:
            node = EcuNode(bus, codec, args.channels, controllers[0], table=table, table_source=table_source,
                           params=params)
            period = ECU_PERIOD
            what = f"ecu: {controllers[0]}, {args.channels} channel(s), table: {node.table_source}"
        node.epoch = time.time()
        inj.epoch = node.epoch
        loop = PeriodicLoop(period, name=role)
        print(f"{what}; on {spec.describe()}; Ctrl-C to stop", file=sys.stderr, flush=True)
        fbus = bus if isinstance(bus, FaultBus) else None

        from hil.localbus import dead_reason

        gone: list[str] = []

        def work(k: int, t: float) -> None:
            if fbus is not None:
                fbus.advance(t)
            node.step(t)
            if k % 10 == 0:
                reason = dead_reason(raw_bus)  # the local bus gave up reconnecting (None on other interfaces)
                if reason is not None:
                    gone.append(reason)

        ticks = None
        if role == "ecu" and duration is not None:
            ticks = int(round(duration / period))
        interrupted = False
        try:
            loop.run(work, ticks=ticks,
                     should_stop=(lambda: bool(gone) or node.finished) if role == "plant" else (lambda: bool(gone)))
        except KeyboardInterrupt:
            interrupted = True
        stats = loop.stats()
        stats["node"] = dict(node.stats)
        stats["e2e"] = node.e2e_summary()
        stats["safety"] = node.safety()
        if role == "plant":
            t_sc = node.scenario_time()
            stats["scenario"] = {"name": sc.name, "source": sc.source, "duration_s": duration,
                                 "started": node.start_tick is not None,
                                 "scenario_time_s": None if t_sc is None else round(t_sc, 6),
                                 "completed": bool(node.finished), "interrupted": interrupted}
        else:
            stats["table"] = node.table_source
            stats["params"] = params
        if inj.records:
            stats["injections"] = len(inj.records)
        link = getattr(raw_bus, "link_stats", None)
        if callable(link):
            stats["bus_link"] = link()
    print(json.dumps(stats, indent=2))
    if gone:
        raise BusError(gone[0])
    outages = int(stats.get("bus_link", {}).get("outages", 0) or 0)
    if outages:
        print(f"the bus was lost {outages} time(s) for {stats['bus_link'].get('outage_s', 0):.3f} s in all; "
              "frames were not sent meanwhile (see bus_link)", file=sys.stderr)
    if role == "plant" and not node.finished:
        why = "it never started (no valid EcuStatusA seen)" if node.start_tick is None else \
            f"stopped at scenario time {node.scenario_time():.3f} s of {duration:g} s"
        print(f"scenario {sc.name!r} did not complete: {why}", file=sys.stderr)
        return 1
    return 1 if outages else 0


def _term_as_interrupt(fn: Any) -> Any:
    """SIGTERM (docker stop, kill, timeout) ends a standalone command the way Ctrl-C does: stats, flush."""

    def wrapped(args: argparse.Namespace) -> int:
        from hil.runner import sigterm_as_interrupt

        with sigterm_as_interrupt():
            return int(fn(args))

    return wrapped


@_term_as_interrupt
def cmd_plant(args: argparse.Namespace) -> int:
    return _run_node("plant", args)


@_term_as_interrupt
def cmd_ecu(args: argparse.Namespace) -> int:
    return _run_node("ecu", args)


@_term_as_interrupt
def cmd_record(args: argparse.Namespace) -> int:
    import can

    from hil.nodes import RecorderNode
    from hil.runner import open_bus

    duration = _duration(args.duration, None)
    if not str(args.out).strip():
        raise ConfigError("--out '': give a log file, e.g. --out run.log")
    spec = _spec(args, may_start_broker=False)
    out = Path(args.out)
    if out.parent and not out.parent.exists():
        raise ConfigError(f"--out {out}: directory {out.parent} does not exist; create it first")
    with open_bus(spec.kwargs, connect_timeout=args.connect_timeout) as bus:
        end = None if duration is None else time.monotonic() + duration
        from hil.localbus import dead_reason

        try:
            writer = can.CanutilsLogWriter(str(out), channel="vcan0")
        except OSError as err:
            raise ConfigError(f"--out {out}: cannot write the log ({err.strerror or err}); choose another") from err
        rec = RecorderNode(bus, writer)
        failure: HilError | None = None
        try:
            while end is None or time.monotonic() < end:
                rec.drain(0.1)
        except KeyboardInterrupt:
            pass
        except can.CanError as err:
            failure = BusError(f"recording stopped after {rec.frames} frames: {dead_reason(bus) or err}")
        except OSError as err:  # a full disk: what was written stays readable, whole lines but perhaps the last
            failure = ConfigError(f"--out {out}: writing the log failed after {rec.frames} frames received "
                                  f"({err.strerror or err}); the file keeps what was written before (the last "
                                  "line may be cut); free space or choose another --out")
        finally:
            try:
                writer.stop()
            except OSError as err:
                failure = failure or ConfigError(f"--out {out}: the log could not be completed ({err.strerror or err})")
    print(f"{rec.frames} frames received -> {out}", file=sys.stderr)
    if failure is not None:
        raise failure
    link = getattr(bus, "link_stats", None)
    stats = link() if callable(link) else {}
    if stats.get("outages"):
        print(f"the bus was lost {stats['outages']} time(s) for {stats.get('outage_s', 0):.3f} s in all: the log "
              "has a hole there (frames sent meanwhile were not recorded)", file=sys.stderr)
        return 1
    return 0


@_term_as_interrupt
def cmd_bus(args: argparse.Namespace) -> int:
    from hil.localbus import Broker, measure_latency

    if args.latency:
        print(json.dumps(measure_latency(), indent=2))
        return 0
    if not 0 <= args.port < 65536:
        raise ConfigError(f"--port {args.port} must be 0 (let the OS choose) or 1..65535")
    broker = Broker(port=args.port)
    try:  # from the first line printed on, a stop (Ctrl-C, SIGTERM) is the normal end of a bus
        print(broker.channel, flush=True)
        print(
            f"local bus on {broker.channel}; use --bus local -c {broker.channel}; Ctrl-C to stop",
            file=sys.stderr,
        )
        broker.serve_forever()
    except KeyboardInterrupt:
        pass
    finally:
        broker.stop()
    print(json.dumps(broker.stats), file=sys.stderr)
    return 0


def cmd_vcan(args: argparse.Namespace) -> int:
    if not args.apply:
        for line in VCAN_COMMANDS:
            print(line)
        return 0
    if os.geteuid() != 0:
        raise ConfigError(
            "--apply needs root; run `sudo hil vcan --apply`, or run the printed commands yourself"
        )
    if Path("/sys/class/net/vcan0").exists():
        print("vcan0 already exists", file=sys.stderr)
        return 0
    no_vcan = (
        "this kernel has no vcan module (CONFIG_CAN_VCAN); "
        "use the local bus instead (`hil run` picks it when vcan0 is absent)"
    )
    for line in VCAN_COMMANDS:
        tool, *rest = line.split()
        exe = shutil.which(tool)
        if exe is None:
            if tool == "modprobe":  # vcan may be built into the kernel: let `ip link add` decide
                continue
            raise BusError(f"`{tool}` not found; install iproute2 (the `ip` command)")
        res = subprocess.run([exe, *rest], capture_output=True, text=True, check=False)
        if res.returncode != 0:
            msg = " ".join((res.stderr or res.stdout).split())
            if tool == "modprobe" or "Unknown device type" in msg or "not supported" in msg.lower():
                raise BusError(f"`{line}` failed ({msg}): {no_vcan}")
            raise BusError(f"`{line}` failed: {msg}")
    print("vcan0 is up", file=sys.stderr)
    return 0



def cmd_check_log(args: argparse.Namespace) -> int:
    """Summarise a candump log: frames per message, CRC failures, lost frames, unknown IDs, error frames.

    Exit 0 only for a clean log; 1 when it has problems (malformed or cut-short lines, time out of order,
    several channels, FD frames, undecodable frames, CRC failures, frames missing by the alive counters, gaps
    longer than the counter can count (14 cycles): listed under ``problems``, verdict
    ``problems``); 2 (a HilError) when it cannot be read at all.
    """
    from hil.candump import load_log
    from hil.faultmatrix import frame_accounting

    dbc = _dbc(args)
    log = load_log(args.log, dbc, strict=False)  # every malformed line a problem, not the end of the read
    acc = frame_accounting(log, clock=False)  # any log: a sender's overrun is a gap, not a loss
    import numpy as np

    from hil import e2e
    from hil.codec import Codec, load_database

    codec = Codec(load_database(dbc))
    codec_cycle = {n: codec.cycle_time_s(n) for n in codec.message_names}
    out = {
        "log": str(args.log),
        "channel": log.channel,
        "frames": len(log.frames),
        "duration_s": round(log.duration, 6),
        "by_message": acc["by_message"],
        "lost_by_counter": acc["lost"],
        "gaps_over_7_cycles": acc["long_gaps"],
        "duplicated": acc["duplicated"],
        "reordered": acc["reordered"],
        "crc_failures": len(log.crc_failures),
        "undecodable": len(log.undecodable),
        "unknown_ids": [hex(i) for i in log.unknown_ids],
        "error_frames": len(log.error_frames),
    }
    from hil.report import demand_tracking

    channels = args.channels
    if channels is None:
        channels = 1
        if log.counts().get("BrakePressureDemand"):
            for ch in range(1, MAX_CHANNELS + 1):
                if (log.series(f"PressureDemand{ch}")[1] > 0).any():
                    channels = ch
    if not 1 <= channels <= MAX_CHANNELS:
        raise ConfigError(f"--channels {channels}: give 1..{MAX_CHANNELS}")
    # None: the log has no running scenario's demand, or (a problem below) its time runs backwards
    out["tracking"] = None if log.out_of_order else demand_tracking(log, channels)
    problems = list(log.problems)
    from hil.candump import Problem

    for name, block in ([] if log.out_of_order else acc["by_message"].items()):
        # (not judged on a log out of time order: that is its problem, and the counters' sequence means nothing)
        # frames the alive counters prove missing, and gaps too long for a 4-bit counter to tell: either a
        # sender that stopped or frames lost; the log alone cannot say which, so it is not a clean log
        cycle = codec_cycle.get(name)
        if block.get("lost"):
            problems.append(Problem("lost", None, f"{name}: {block['lost']} frame(s) missing by the alive counter",
                                    int(block["lost"])))
        ts = log.messages(name)
        if cycle and ts.size > 1:
            # the 4-bit alive counter (0..14) counts up to 14 missing frames; past that it cannot tell a sender
            # that paused from frames that were lost, so such a gap is a problem of the log
            gaps = np.diff(ts)
            blind = int(np.count_nonzero(gaps > (e2e.COUNTER_MAX + 0.5) * cycle))
            if blind:
                worst = int(np.argmax(gaps))
                problems.append(Problem(
                    "gap", None, f"{name}: {blind} gap(s) longer than {e2e.COUNTER_MAX} cycles of {cycle * 1e3:g} ms, "
                    f"the longest {gaps[worst] * 1e3:.1f} ms at t={ts[worst]:.6f} s (frames lost, or the sender "
                    "stopped: the alive counter cannot tell)", blind))
    out["problems"] = [p.as_dict() for p in problems]
    out["verdict"] = "problems" if problems else "ok"
    print(json.dumps(out, indent=2))
    for p in problems[:20]:
        print(f"problem: {p.message}", file=sys.stderr)
    if len(problems) > 20:
        print(f"problem: ... {len(problems) - 20} more in the JSON", file=sys.stderr)
    return 1 if problems else 0
