"""`hil bench`: speed figures of the plant, the laws, the nodes and lockstep."""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any

from hil.analysis.bench import measure
from hil.errors import ConfigError


def add_subparser(subparsers: Any) -> None:
    p = subparsers.add_parser("bench", help="measure timing, latency, lockstep speed, the vectorised plant")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--quick", action="store_true", help="shorter runs (about a minute; rt loop 10 s)")
    g.add_argument("--smoke", action="store_true", help="seconds only: every key, meaningless figures (tests)")
    p.add_argument("--json", metavar="FILE", help="also write the figures as JSON")
    p.add_argument("--breakdown", action="store_true", help="also time the parts of a lockstep run")
    p.set_defaults(func=cmd_main)


def _fmt(v: Any) -> str:
    if isinstance(v, bool) or not isinstance(v, float):
        return str(v)
    return f"{v:.4g}" if abs(v) < 1e6 else f"{v:.3e}"


def cmd_main(args: argparse.Namespace) -> int:
    mode = "smoke" if args.smoke else "quick" if args.quick else "full"
    if args.json is not None:
        from hil.files import out_file

        out_file(args.json, "--json")  # a bad path is a one-line error now, not a traceback after the runs

    def say(what: str) -> None:
        print(f"# {what} ...", file=sys.stderr, flush=True)

    try:
        res = measure(mode, say, breakdown=args.breakdown)
    except OSError as err:  # the lockstep runs write their logs to a temporary folder; a full one ends them
        import tempfile

        raise ConfigError(f"a benchmark could not write its files ({err.strerror or err}) in the temporary "
                          f"folder {tempfile.gettempdir()}: no figure is reported; free space there or set TMPDIR "
                          "to a folder with room") from err
    mach = res["details"]["machine"]
    print(f"# hil bench ({mode}) on {mach['cpu']}, {mach['cpus']} CPUs, {mach['os']}, Python {mach['python']}")
    for k, v in res.items():
        if k != "details":
            print(f"{k:<32} {_fmt(v)}")
    bd = res["details"].get("lockstep_breakdown_1ch")
    if bd:
        print(f"# lockstep 1ch breakdown, us per simulated ms (instrumented: "
              f"{bd['instrumented_wall_us_per_tick']:.1f} us per tick)")
        for label, us in bd["us_per_tick"].items():
            print(f"#   {label:<40} {us:7.2f}")
    if args.json is not None:
        try:
            from hil.files import write_text_atomic

            write_text_atomic(args.json, json.dumps(res, indent=2) + "\n")  # a failed write keeps the old file
        except OSError as err:
            raise ConfigError(f"--json {args.json}: cannot write the file ({err.strerror or err})") from err
    return 0
