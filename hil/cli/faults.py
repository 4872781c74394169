"""`hil faults`: the fault matrix, lockstep by default."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from hil.errors import ConfigError
from hil.run.faultmatrix import run_matrix, table

_FALSE_ALARM_LAWS = "smc-lpd,smc-lpd-adaptive,ol-lpd,smc,pwm"  #: --false-alarms: the laws of the scenario sweep


def add_subparser(sub: Any) -> None:
    """``hil faults``; found by :data:`hil.cli.COMMANDS`."""
    p = sub.add_parser("faults", help="run the fault matrix (lockstep by default) and write DIR/faults.json")
    p.add_argument("--out", default="hil-faults", help="output directory (default: ./hil-faults)")
    p.add_argument("--controller", default="smc-lpd", help="controller (default: smc-lpd)")
    p.add_argument("--scenario", default="tracking", help="scenario (default: tracking, 3 channels)")
    p.add_argument("--duration", type=float, default=2.0, help="seconds per case (default: 2; faults from 0.6 s)")
    p.add_argument("--realtime", action="store_true",
                   help="real processes over the default bus instead of lockstep (slower, timing not exact)")
    p.add_argument("--false-alarms", action="store_true",
                   help="instead of the matrix: run healthy rigs and count the sensor monitors' alarms (goal 0): "
                        "every built-in scenario x --seeds x both DBCs x --controllers, and --valves valves drawn "
                        "from the campaign's tolerances and temperatures (tracking, three per run); writes "
                        "DIR/false_alarms.json")
    p.add_argument("--seeds", type=int, default=None, metavar="N",
                   help="with --false-alarms: seeds 0..N-1 (default 8)")
    p.add_argument("--valves", type=int, default=None, metavar="N",
                   help="with --false-alarms: drawn valves (default 999; 0: none)")
    p.add_argument("--controllers", default=None,
                   help="with --false-alarms: comma-separated laws for the scenario sweep "
                        f"(default {_FALSE_ALARM_LAWS})")
    p.add_argument("--jobs", type=int, default=None, help="with --false-alarms: worker processes (default: CPUs)")
    p.set_defaults(func=cmd_faults)


def cmd_false_alarms(args: argparse.Namespace) -> int:
    import json
    import time

    from hil.analysis.diagcheck import sweep, tolerance_sweep
    from hil.cli.common import out_dir, pick_controllers
    from hil.scenarios import builtin_names

    args.seeds = 8 if args.seeds is None else args.seeds
    args.valves = 999 if args.valves is None else args.valves
    text = _FALSE_ALARM_LAWS if args.controllers is None else args.controllers
    laws = [pick_controllers(c.strip(), allow_all=False)[0] for c in text.split(",") if c.strip()]
    if not laws:
        raise ConfigError(f"--controllers {text!r} names no law; give at least one, e.g. --controllers smc-lpd")
    if not 0 <= args.seeds <= 1000 or not 0 <= args.valves <= 100_000:
        raise ConfigError("--seeds 0..1000 and --valves 0..100000")
    if args.jobs is not None and not 1 <= args.jobs <= 64:
        raise ConfigError(f"--jobs {args.jobs}: give 1..64")
    out = out_dir(args.out)
    t0 = time.monotonic()
    runs = sweep(list(builtin_names()), list(range(args.seeds)), [None, "fd"], laws, args.jobs)
    t1 = time.monotonic()
    drawn: list[dict[str, Any]] = []
    for dbc, law in ((None, "smc-lpd"), ("fd", "smc-lpd"), ("fd", "smc-lpd-adaptive")):
        if args.valves >= 3:
            drawn += tolerance_sweep(args.valves, dbc=dbc, controller=law, workers=args.jobs)
    t2 = time.monotonic()
    bad = [r for r in runs + drawn if r["sensor_faults"]]
    result = {"scenario_runs": len(runs), "tolerance_runs": len(drawn), "valves": args.valves,
              "runs_with_alarms": len(bad), "alarms": sum(len(r["sensor_faults"]) for r in bad),
              "seconds": {"scenarios": round(t1 - t0, 1), "tolerances": round(t2 - t1, 1)},
              "with_alarms": bad, "runs": runs, "tolerance": drawn}
    import os

    tmp = out / "false_alarms.json.tmp"
    tmp.write_text(json.dumps(result, indent=1) + "\n")
    os.replace(tmp, out / "false_alarms.json")
    print(f"false alarms of the sensor monitors: {len(runs)} scenario runs ({len(builtin_names())} scenarios x "
          f"{args.seeds} seeds x 2 DBCs x {len(laws)} laws) in {t1 - t0:.0f} s, {len(drawn)} tolerance runs "
          f"({args.valves} drawn valves, three per run, for each of 3 DBC/law pairs) in {t2 - t1:.0f} s: "
          f"{len(bad)} run(s) with alarms")
    for r in bad[:20]:
        print("  " + json.dumps({k: r[k] for k in ("scenario", "seed", "dbc", "controller", "sensor_faults")}))
    print(f"wrote {Path(args.out) / 'false_alarms.json'}")
    return 0 if not bad else 1


def cmd_faults(args: argparse.Namespace) -> int:
    if args.false_alarms:
        return cmd_false_alarms(args)
    given = [f"--{k}" for k in ("seeds", "valves", "controllers", "jobs") if getattr(args, k) is not None]
    if given:  # they were ignored: the matrix runs one --controller
        one = len(given) == 1
        raise ConfigError(f"{', '.join(given)} {'is' if one else 'are'} for --false-alarms; add --false-alarms, "
                          f"or drop {'it' if one else 'them'} (the fault matrix takes --controller)")
    from hil.cli.common import out_dir, pick_controllers, positive_duration
    from hil.scenarios import scenario

    controller = pick_controllers(args.controller, allow_all=False)[0]
    scenario(args.scenario)
    duration = positive_duration(args.duration, 2.0)
    assert duration is not None
    if duration < 1.8:
        raise ConfigError(f"--duration {duration} is too short: the matrix injects faults up to 1.6 s; use >= 1.8")
    out = out_dir(args.out)
    try:
        result = run_matrix(out, controller=controller, scenario_name=args.scenario,
                            duration=duration, realtime=args.realtime)
    except OSError as err:  # a full disk: the matrix stops at the case whose files could not be written
        raise ConfigError(f"--out {out}: writing the fault matrix's files failed ({err.strerror or err}); the "
                          "cases run so far are in their folders, faults.json was not written; free space or "
                          "choose another --out") from err
    print(f"fault matrix ({result['mode']}, {controller}, {args.scenario}, {duration:g} s per case)")
    print(table(result))
    print(f"wrote {Path(args.out) / 'faults.json'}")
    return 0 if result["all_pass"] else 1
