"""`hil faults`: the fault matrix, lockstep by default."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from hil.errors import ConfigError
from hil.run.faultmatrix import run_matrix, table


def add_subparser(sub: Any) -> None:
    """``hil faults``; found by :data:`hil.cli.COMMANDS`."""
    p = sub.add_parser("faults", help="run the fault matrix (lockstep by default) and write DIR/faults.json")
    p.add_argument("--out", default="hil-faults", help="output directory (default: ./hil-faults)")
    p.add_argument("--controller", default="smc-lpd", help="controller (default: smc-lpd)")
    p.add_argument("--scenario", default="tracking", help="scenario (default: tracking, 3 channels)")
    p.add_argument("--duration", type=float, default=2.0, help="seconds per case (default: 2; faults from 0.6 s)")
    p.add_argument("--realtime", action="store_true",
                   help="real processes over the default bus instead of lockstep (slower, timing not exact)")
    p.set_defaults(func=cmd_faults)


def cmd_faults(args: argparse.Namespace) -> int:
    from hil.cli.common import out_dir, pick_controllers, positive_duration
    from hil.scenarios import scenario

    controller = pick_controllers(args.controller, allow_all=False)[0]
    scenario(args.scenario)
    duration = positive_duration(args.duration, 2.0)
    assert duration is not None
    if duration < 1.8:
        raise ConfigError(f"--duration {duration} is too short: the matrix injects faults up to 1.6 s; use >= 1.8")
    out = out_dir(args.out)
    result = run_matrix(out, controller=controller, scenario_name=args.scenario,
                        duration=duration, realtime=args.realtime)
    print(f"fault matrix ({result['mode']}, {controller}, {args.scenario}, {duration:g} s per case)")
    print(table(result))
    print(f"wrote {Path(args.out) / 'faults.json'}")
    return 0 if result["all_pass"] else 1
