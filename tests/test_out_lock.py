"""One run at a time per output folder: a run holds a lock on its ``--out`` (an flock on DIR/.hil-lock, taken
before it writes anything and held until its last summary); a second run into it ends at once with one line
``error: --out DIR: another hil run is writing into it (pid N); ...`` and exit status 2, and leaves the first
run's files alone. Before, both ran, both printed a verdict, and the first run's results were gone.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
import uuid
from pathlib import Path

import pytest
from support import marked_pids

from hil.errors import ConfigError
from hil.files import LOCK_NAME, lock_out_dir, unlock_out_dir

ROOT = Path(__file__).resolve().parents[1]


def _env(marker: str) -> dict[str, str]:
    return {**os.environ, "HIL_TEST_MARKER": marker, "PYTHONPATH": str(ROOT)}


def _hil(*args: str) -> list[str]:
    return [sys.executable, "-m", "hil.cli", *args]


def test_a_folder_locked_by_another_process_is_one_line_naming_it(tmp_path: Path) -> None:
    holder = subprocess.Popen([sys.executable, "-c", "import sys, time; from pathlib import Path; "
                               "from hil.files import lock_out_dir; lock_out_dir(Path(sys.argv[1])); "
                               "print('locked', flush=True); time.sleep(60)", str(tmp_path)],
                              cwd=ROOT, stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout is not None and holder.stdout.readline().strip() == "locked"
        with pytest.raises(ConfigError) as info:
            lock_out_dir(tmp_path)
        assert str(info.value) == (f"--out {tmp_path}: another hil run is writing into it (pid {holder.pid}); "
                                   "choose another folder or wait")
    finally:
        holder.kill()
        holder.wait()
    lock_out_dir(tmp_path)  # the kernel let go of a dead holder's lock
    try:
        lock_out_dir(tmp_path)  # this process holds it already: no error
        assert (tmp_path / LOCK_NAME).read_text().strip() == str(os.getpid())
    finally:
        unlock_out_dir(tmp_path)
    assert (tmp_path / LOCK_NAME).read_text() == ""  # no stale pid left for the next message


def test_a_run_lets_go_of_its_folder_when_it_ends(tmp_path: Path) -> None:
    from hil import files
    from hil.run.runner import run
    from hil.scenarios import scenario

    for _ in range(2):  # the same process, twice into one folder
        run(scenario("tracking"), ["smc-lpd"], tmp_path, lockstep=True, duration=0.2, progress=False)
        assert str(tmp_path.resolve()) not in files._held_locks
    other = subprocess.run(_hil("run", "--lockstep", "--duration", "0.5", "--out", str(tmp_path), "--no-progress"),
                           cwd=ROOT, env=_env(uuid.uuid4().hex), capture_output=True, text=True, timeout=120)
    assert other.returncode == 0, other.stderr
    assert not (tmp_path / ".hil-summary-reserve").exists()


@pytest.mark.realtime
@pytest.mark.slow
def test_a_second_run_into_a_folder_in_use_is_refused_and_the_first_keeps_its_results(tmp_path: Path) -> None:
    out = tmp_path / "run"
    marker = uuid.uuid4().hex
    first = subprocess.Popen(_hil("run", "--duration", "3", "--seed", "7", "--out", str(out), "--no-progress"),
                             cwd=ROOT, env=_env(marker), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and not (out / "candump.log").exists():
            time.sleep(0.05)
        assert (out / "candump.log").exists() and first.poll() is None
        second = subprocess.run(_hil("run", "--duration", "3", "--seed", "8", "--out", str(out), "--no-progress"),
                                cwd=ROOT, env=_env(marker), capture_output=True, text=True, timeout=120)
        still_running = first.poll() is None
        first_out, first_err = first.communicate(timeout=120)
    finally:
        if first.poll() is None:
            first.kill()
        for pid in marked_pids(marker):
            os.kill(pid, 9)
    assert second.returncode == 2, second.stdout + second.stderr
    assert still_running, "the first run ended before the second was refused: the test proves nothing"
    assert second.stdout == "" and second.stderr == (
        f"error: --out {out}: another hil run is writing into it (pid {first.pid}); choose another folder or wait\n")
    assert first.returncode in (0, 1), first_err  # ok, or degraded by a loaded machine: its own verdict
    summary = json.loads((out / "summary.json").read_text())
    assert summary["seed"] == 7 and summary["status"] in ("ok", "degraded")
    assert (out / "report.png").exists() and (out / "events.jsonl").exists()
    assert "wrote" in first_out
