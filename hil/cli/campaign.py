"""`hil campaign`: every controller over many drawn valves."""

from __future__ import annotations

import argparse
import sys
from typing import Any

from ecu import make_controller
from hil.analysis.campaign import BLOCK, CHUNK, effective_jobs, run_campaign


def add_subparser(subparsers: Any) -> None:
    p = subparsers.add_parser("campaign", help="Monte Carlo tolerance campaign on the vectorised plant")
    p.add_argument("--valves", type=int, default=1000, help="number of valves to draw (default 1000)")
    p.add_argument("--controllers", default="pwm,ol-lpd,smc,smc-lpd,smc-lpd-adaptive",
                   help="comma-separated controllers")
    p.add_argument("--seed", type=int, default=0, help="seed of the drawn valves and the sensor noise (default 0)")
    p.add_argument("--duration", type=float, default=6.0, help="simulated seconds per valve (default 6)")
    p.add_argument("--out", default="out/campaign", help="output folder (default out/campaign)")
    p.add_argument("--jobs", type=int, default=None,
                   help="worker processes of the embedded Dask cluster (default: one per CPU, never more); "
                        "1 runs in this process")
    p.add_argument("--scheduler", default=None, metavar="tcp://HOST:PORT",
                   help="run on an existing Dask cluster (`dask scheduler`, `dask worker`s), not the embedded one")
    p.add_argument("--chunk", type=int, default=CHUNK,
                   help=f"valves per task, a multiple of {BLOCK} (default {CHUNK}); the results do not depend on it")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_main)


def cmd_main(args: argparse.Namespace) -> int:
    controllers = [c.strip() for c in args.controllers.split(",") if c.strip()]
    for c in controllers:
        make_controller(c)  # fails early with the list of known names
    if args.scheduler is None:
        _, note = effective_jobs(args.jobs, controllers)
        if note:
            print(f"note: {note}", file=sys.stderr)
    elif args.jobs is not None:
        print("note: --jobs is for the embedded cluster; the cluster at --scheduler has its own workers",
              file=sys.stderr)
    res = run_campaign(args.valves, controllers, args.seed, args.duration, args.out,
                       progress=not args.no_progress, jobs=args.jobs, scheduler=args.scheduler, chunk=args.chunk)
    print(f"{'controller':<12}{'mean':>10}{'median':>10}{'p95':>10}{'max':>10}   RMSE [MPa]")
    for c, r in res["controllers"].items():
        print(f"{c:<12}{r['rmse_MPa_mean']:>10.4f}{r['rmse_MPa_median']:>10.4f}{r['rmse_MPa_p95']:>10.4f}"
              f"{r['rmse_MPa_max']:>10.4f}")
    where = "in this process" if res["engine"] == "in-process" else (
        f"{res['workers']} Dask worker{'s' if res['workers'] > 1 else ''}, {res['scheduler']}")
    print(f"{args.valves} valves x {len(controllers)} controllers in {res['elapsed_s']:.1f} s ({where}), "
          f"{res['valve_steps_per_s']:.3g} valve-steps/s -> {args.out}")
    return 0
