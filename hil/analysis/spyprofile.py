"""Where a lockstep run's time goes, by part, sampled with py-spy (an optional tool: ``pip install py-spy``).

``python -m hil.analysis.spyprofile [--repo DIR] [--scenario tracking-1ch] [--runs 4]`` times ``run_lockstep``
(smc-lpd, the calibration table built beforehand) ``--runs`` times as ``hil bench`` does (its own wall time,
best of the runs), then runs it again under ``py-spy record`` and puts each sampled stack into the first part
it passes through: the node whose step it is (rig, ECU, recorder), then the part of that step. The shares times
the measured cost give microseconds per simulated millisecond. ``--repo`` runs another checkout of the project
(its directory on PYTHONPATH), so that two commits can be measured one after the other in the same minutes.
Sampling does not slow the code down the way cProfile's per-call hooks do, so small functions are not
overcharged. Reads the wall clock: for reports, never for assertions.
"""

from __future__ import annotations

import argparse
import collections
import os
import re
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

PARTS = (
    "plant physics (Plant.step and below)",
    "rig: PlantPressures and its other frames out (encode, can.Message, bus)",
    "rig: the ECU's frames in (E2E, decode, checks)",
    "rig: per-tick bookkeeping (timeouts, sensor readings, demand, true tracking)",
    "recorder: receive and candump line",
    "ECU: frames in (E2E, decode, plausibility, zero, monitor feed)",
    "ECU: per period (laws, monitor judgement, DTCs, UDS, command frames)",
    "kernel, simulated bus, rest",
)

_RUNNER = """
import sys, tempfile
from pathlib import Path
from hil.run.lockstep import run_lockstep
from hil.scenarios import scenario
from hil.nodes.base import make_table
sc = scenario({scenario!r}); table = make_table()
best = 1e9
with tempfile.TemporaryDirectory() as d:
    for _ in range({runs}):
        res = run_lockstep(sc, "smc-lpd", Path(d), table=table)
        best = min(best, res["timing"]["wall_s"])
print(best / (sc.node_time(sc.duration) * 1000) * 1e6)
"""


def part_of(frames: list[str]) -> str:
    """The part a sampled stack (function names, outermost first) belongs to."""
    def has(name: str) -> bool:
        return any(f.startswith(name + " ") for f in frames)

    if has("PlantNode.step"):
        if has("Plant.step"):
            return PARTS[0]
        if has("Node.send"):
            return PARTS[1]
        return PARTS[2] if has("Node.drain") else PARTS[3]
    if has("RecorderNode.drain"):
        return PARTS[4]
    if has("EcuNode.step"):
        return PARTS[5] if has("Node.drain") or has("Node.wait_for_frame") else PARTS[6]
    return PARTS[7]


def profile(repo: Path, scenario: str, runs: int) -> dict[str, object]:
    """{"us_per_ms": cost per simulated ms, "parts": {part: us}} of ``run_lockstep`` in checkout ``repo``."""
    spy = shutil.which("py-spy")
    if spy is None:
        raise SystemExit("error: py-spy is not installed; pip install py-spy")
    env = {**os.environ, "PYTHONPATH": str(repo)}
    code = _RUNNER.format(scenario=scenario, runs=runs)
    out = subprocess.run([sys.executable, "-c", code], env=env, cwd=repo, capture_output=True, text=True, check=True)
    us = float(out.stdout.split()[-1])
    with tempfile.TemporaryDirectory() as d:
        raw = Path(d) / "raw.txt"
        subprocess.run([spy, "record", "-r", "1500", "-f", "raw", "-o", str(raw), "--", sys.executable, "-c", code],
                       env=env, cwd=repo, capture_output=True, check=True)
        counts: collections.Counter[str] = collections.Counter()
        total = 0
        for line in raw.read_text().splitlines():
            stack, _, n = line.rpartition(" ")
            frames = [re.sub(r" \(.*", " ", f) for f in stack.split(";")]
            if not any(f.startswith("simulate ") for f in frames):
                continue  # imports, set-up, the log written at the end
            total += int(n)
            counts[part_of(frames)] += int(n)
    return {"us_per_ms": us, "parts": {p: counts[p] / total * us for p in PARTS}}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m hil.analysis.spyprofile", description=__doc__.split("\n")[0])
    ap.add_argument("--repo", type=Path, default=Path(__file__).resolve().parents[2], help="checkout to run")
    ap.add_argument("--scenario", default="tracking-1ch")
    ap.add_argument("--runs", type=int, default=4)
    args = ap.parse_args(argv)
    res = profile(args.repo, args.scenario, args.runs)
    us = float(res["us_per_ms"])  # type: ignore[arg-type]
    print(f"{args.repo} {args.scenario}: {us:.1f} us per simulated ms ({1000 / us:.1f}x real time, "
          f"best of {args.runs})")
    for part, v in res["parts"].items():  # type: ignore[attr-defined]
        print(f"  {v:6.1f} us  {100 * v / us:5.1f} %  {part}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
