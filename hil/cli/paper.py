"""`hil paper`: the paper's figures and Table 2, CAN-less."""

from __future__ import annotations

import argparse
import time
from typing import Any

from hil.analysis.paper import EXPERIMENTS, run_experiments, summary_line, table2_text


def add_subparser(subparsers: Any) -> None:
    p = subparsers.add_parser("paper", help="reproduce the paper's figures and Table 2 (no CAN)",
                              description="Reproduce the paper's experiments; writes DIR/<name>.png and .json.")
    p.add_argument("experiments", nargs="*", metavar="EXPERIMENT",
                   help=f"any of {', '.join(EXPERIMENTS)} (default: all); also 'ablation'")
    p.add_argument("--out", default="out/paper", help="output folder (default: out/paper)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_main)


def cmd_main(args: argparse.Namespace) -> int:
    names = args.experiments or list(EXPERIMENTS)
    t0 = time.perf_counter()
    results = run_experiments(names, args.out, progress=not args.no_progress)
    for name, data in results.items():
        print(summary_line(data))
        if name == "table2":
            print(table2_text(data))
    print(f"wrote {len(results)} experiment(s) to {args.out} in {time.perf_counter() - t0:.1f} s")
    return 0
