"""`hil soak`: a long run with sequence frames, every frame accounted for."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from hil.errors import ConfigError
from hil.run.soak import run_soak


def add_subparser(sub: Any) -> None:
    """``hil soak``; found by :data:`hil.cli.COMMANDS`."""
    p = sub.add_parser("soak", help="long real-time run counting lost/duplicated/reordered frames and RSS")
    p.add_argument("--duration", type=float, default=600.0, help="seconds (default: 600)")
    p.add_argument("--out", default="hil-soak", help="output directory (default: ./hil-soak)")
    p.add_argument("--controller", default="smc-lpd", help="controller (default: smc-lpd)")
    p.add_argument("--scenario", default="tracking", help="scenario (default: tracking; held after its end)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_soak)


def cmd_soak(args: argparse.Namespace) -> int:
    from hil.cli.common import MIN_RUN_S, pick_controllers, positive_duration
    from hil.scenarios import scenario

    duration = positive_duration(args.duration, 600.0)
    assert duration is not None
    if duration < MIN_RUN_S:  # 0.01 s ran and "passed" a soak that saw nothing
        raise ConfigError(f"--duration {duration:g}: a soak needs at least {MIN_RUN_S:g} s (the ECU has to see "
                          "valid pressures and demand before it controls), e.g. --duration 600")
    from hil.files import out_dir

    controller = pick_controllers(args.controller, allow_all=False)[0]
    scenario(args.scenario)
    out = out_dir(args.out)
    report = run_soak(duration, out, controller, args.scenario,
                      progress=not args.no_progress and sys.stderr.isatty())
    t = report["totals"] or {}
    print(f"soak {duration:.0f} s: lost {t.get('lost')}, duplicated {t.get('duplicated')}, "
          f"reordered {t.get('reordered')}")
    ecu = (report.get("safety") or {}).get("ecu") or {}
    plant = (report.get("safety") or {}).get("plant") or {}
    print(f"  ECU safe entries {ecu.get('safe_entries')}, plant channel timeouts {plant.get('timeouts')} "
          "(CPU stalls longer than the timeouts show here, not as lost frames)")
    for role, v in report["rss_kB"].items():
        g = report["rss_growth_kB"].get(role)
        print(f"  {role:9s} RSS {v.get('start')} kB -> {v.get('end')} kB"
              + (f" ({g:+d} kB)" if g is not None else ""))
    print(f"wrote {Path(args.out) / 'soak.json'}")
    return 0
