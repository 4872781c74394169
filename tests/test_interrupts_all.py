"""``hil run --lockstep --controller all`` interrupted while its pool of workers runs: no traceback, no worker
left running, and no controller sub-folder that summary.json does not list (real processes)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
import uuid
from pathlib import Path

import pytest
from support import marked_pids

ROOT = Path(__file__).resolve().parents[1]
CONTROLLERS = ("smc-lpd", "smc-lpd-adaptive", "smc", "ol-lpd", "pwm")


def _interrupt_mid_pool(out: Path, sig: int, group: bool) -> tuple[subprocess.Popen[str], str, str]:
    marker = uuid.uuid4().hex
    p = subprocess.Popen([sys.executable, "-m", "hil.cli", "run", "--lockstep", "--controller", "all", "--duration",
                          "3", "--out", str(out), "--no-progress"], cwd=ROOT,
                         env={**os.environ, "HIL_TEST_MARKER": marker, "PYTHONPATH": str(ROOT)},
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        deadline = time.monotonic() + 60
        # the workers are running once a controller's sub-folder has a log: interrupt them there
        while time.monotonic() < deadline and not any((out / c / "candump.log").exists() for c in CONTROLLERS):
            time.sleep(0.01)
        if group:
            os.killpg(p.pid, sig)  # Ctrl-C in a terminal: the whole process group
        else:
            os.kill(p.pid, sig)  # the runner only (kill, docker stop, a supervisor)
        _, err = p.communicate(timeout=60)
    finally:
        if p.poll() is None:
            p.kill()
    return p, err, marker


@pytest.mark.realtime
@pytest.mark.parametrize(("sig", "group"), [(signal.SIGINT, True), (signal.SIGINT, False), (signal.SIGTERM, False)])
def test_an_interrupted_pool_leaves_no_worker_no_traceback_and_no_unlisted_folder(
        tmp_path: Path, sig: int, group: bool) -> None:
    out = tmp_path / "all"
    p, err, marker = _interrupt_mid_pool(out, sig, group)
    assert p.returncode == 130, err
    assert "Traceback" not in err and err.strip().splitlines()[-1] == "interrupted", err
    assert marked_pids(marker) == [], "a pool worker outlived the runner"
    summary = json.loads((out / "summary.json").read_text())
    listed = set(summary["controllers"])
    time.sleep(2.5)  # a worker left running would write its controller's folder in this time
    assert summary["status"] == "interrupted"
    left = {d.name for d in out.iterdir() if d.is_dir()}
    assert left <= listed, f"sub-folders {sorted(left - listed)} are not in summary.json"
    for name in listed:
        assert (out / name / "candump.log").exists() and (out / name / "report.png").exists()
