"""`hil run`: plant, ECU and recorder over CAN (or in lockstep); the run's verdict as the exit status."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from hil.cli.common import (
    MIN_RUN_S,
    bus_options,
    bus_spec,
    dbc_path,
    fault_schedule,
    gains_from_args,
    out_dir,
    param_options,
    pick_controllers,
    positive_duration,
    scenario_from_args,
    scenario_options,
    table_from_args,
)
from hil.errors import ConfigError


def add_subparser(sub: Any) -> None:
    p = sub.add_parser(
        "run", help="plant + ECU + recorder over CAN; writes candump.log, summary.json, report.png, events.jsonl"
    )
    p.add_argument("--controller", default="smc-lpd", help="controller name or 'all' (default: smc-lpd)")
    scenario_options(p, "seconds to run (default: the scenario's duration)")
    p.add_argument("--out", default="hil-run", help="output directory (default: ./hil-run)")
    p.add_argument("--lockstep", action="store_true",
                   help="simulated time: one process on a virtual bus, or, with bus options (--bus local, -i, -c), "
                        "recorder, ECU and plant as separate processes over that bus")
    p.add_argument("--faults", metavar="FILE",
                   help="fault schedule (TOML, or YAML with pyyaml); see docs/reliability.md")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--mf4", action="store_true",
                   help="also write candump.mf4 beside candump.log: the decoded signals with units, the raw frames and "
                        "the DBC (`hil export`)")
    p.add_argument("--table", metavar="TABLE.json",
                   help="the ECU's calibration table from `hil calibrate` (default: the packaged nominal table)")
    param_options(p)
    bus_options(p)
    p.set_defaults(func=cmd_run)


def cmd_run(args: argparse.Namespace) -> int:
    from hil.run.interrupts import sigterm_as_interrupt
    from hil.run.runner import run

    with sigterm_as_interrupt():  # SIGTERM anywhere in the run, analysis included, ends it as Ctrl-C does
        return _cmd_run(args, run)


def _cmd_run(args: argparse.Namespace, run: Any) -> int:
    controllers = pick_controllers(args.controller, allow_all=True)
    sc = scenario_from_args(args)
    duration = positive_duration(args.duration, sc.duration)
    assert duration is not None  # the scenario always has one
    if duration < MIN_RUN_S:
        raise ConfigError(f"--duration {duration:g}: a run needs at least {MIN_RUN_S:g} s (the ECU has to see "
                          "valid pressures and demand before it controls), e.g. --duration 6")
    # --lockstep alone: one process on its own virtual bus; with bus options: separate processes over that bus
    over_bus = bool(args.interface or args.channel or args.bus != "auto")
    if args.lockstep and not over_bus and args.bitrate is not None:
        raise ConfigError("-b with --lockstep alone: the in-process lockstep has its own virtual bus; name a bus "
                          "(--bus local, -i, -c) to run the parts as processes over it, or drop -b")
    dbc = dbc_path(args)
    faults = fault_schedule(args, dbc)
    if args.lockstep and over_bus and faults is not None and faults.faults:  # before any output is written
        raise ConfigError("--faults with --lockstep over a bus is not supported yet; run the fault schedule in the "
                          "in-process lockstep (drop the bus options) or in real time (drop --lockstep)")
    params = gains_from_args(args, controllers)
    table, table_source = table_from_args(args, sc.channels)
    spec = None if args.lockstep and not over_bus else bus_spec(args, may_start_broker=True)
    if spec is not None and spec.kind != "local":
        # a bus that cannot be opened (no vcan0, an unplugged adapter) is one line now, not three failed children;
        # the local bus is left out: a test connection would count as a client of the run
        from hil.run.buses import open_bus

        with open_bus(spec.kwargs, connect_timeout=args.connect_timeout):
            pass
    out = out_dir(args.out)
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
        mf4=args.mf4,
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
    from hil.run.verdict import EXIT_CODES

    status = summary.get("status", "failed")
    print(f"run {status}" + (":" if summary.get("problems") else ""), file=sys.stderr if status != "ok" else sys.stdout)
    for problem in summary.get("problems", []):
        print(f"  - {problem}", file=sys.stderr)
    for entry in summary["controllers"].values():
        if entry.get("mf4"):
            print(f"wrote {entry['mf4']}")
    print(f"wrote {Path(args.out) / 'summary.json'}")
    return EXIT_CODES.get(status, 3)
