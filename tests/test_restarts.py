"""Restarts in real time: one standby process at a time, a late restart said to be late, a run's own
replacement processes not taken for foreign clients, a plant restart's missing frames not counted as lost, and a
full local bus named as the reason a run failed (real processes, a few seconds each)."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path

import pytest
from support import marked_pids

from hil.bus.broker import Broker

ROOT = Path(__file__).resolve().parents[1]


def _run(tmp_path: Path, faults: str, duration: float, *extra: str, watch: bool = False
         ) -> tuple[subprocess.CompletedProcess[str], dict, int]:
    sched = tmp_path / "faults.toml"
    sched.write_text(faults)
    out = tmp_path / "run"
    marker = uuid.uuid4().hex
    cmd = [sys.executable, "-m", "hil.cli", "run", "--duration", str(duration), "--faults", str(sched),
           "--out", str(out), "--no-progress", *extra]
    most = [0]
    done = threading.Event()

    def count() -> None:
        while not done.is_set():
            most[0] = max(most[0], len(marked_pids(marker)))
            time.sleep(0.05)

    watcher = threading.Thread(target=count, daemon=True)
    if watch:
        watcher.start()
    try:
        r = subprocess.run(cmd, cwd=ROOT, env={**os.environ, "HIL_TEST_MARKER": marker, "PYTHONPATH": str(ROOT)},
                           capture_output=True, text=True, timeout=120)
    finally:
        done.set()
        if watch:
            watcher.join()
    return r, json.loads((out / "summary.json").read_text()), most[0]


def _injections(tmp_path: Path) -> list[dict]:
    text = (tmp_path / "run" / "faults.jsonl").read_text()
    return [json.loads(line) for line in text.splitlines() if line.strip()]


@pytest.mark.realtime
def test_one_standby_process_at_a_time_and_a_late_restart_says_so(tmp_path: Path) -> None:
    # 8 restarts 0.15 s apart: a standby takes longer than that to initialise, so most restarts come late
    r, summary, most = _run(tmp_path, '[[fault]]\nkind = "ecu_restart"\nat = 0.5\ndown = 0.05\nrepeat = 8\n'
                            'every = 0.15\n', 2.0, watch=True)
    # the runner, the broker, the recorder, the plant, the ECU and one standby (and multiprocessing's resource
    # tracker); spawning every standby up front made that 14 or more
    assert most <= 7, f"{most} processes of the run alive at once"
    recs = _injections(tmp_path)
    starts = [x for x in recs if x["action"] == "restart ordered"]
    assert starts and all("scheduled_t" in x for x in recs if x["action"] in ("killed", "restart ordered"))
    late = [x for x in starts if "late_s" in x]
    assert late, "no restart was recorded as late"
    for x in late:
        assert abs(x["t"] - x["scheduled_t"] - x["late_s"]) < 1e-5 and x["late"]
    assert summary["status"] == "degraded" and r.returncode == 1
    assert any("restart not as scheduled" in p for p in summary["problems"]), summary["problems"]


@pytest.mark.realtime
@pytest.mark.parametrize("kind", ["ecu_restart", "plant_restart"])
def test_a_restart_on_schedule_leaves_the_run_ok(tmp_path: Path, kind: str) -> None:
    for _attempt in range(3):  # a real-time run on a shared machine: a stall of the VM may degrade one
        r, summary, _ = _run(tmp_path, f'[[fault]]\nkind = "{kind}"\nat = 0.8\ndown = 0.2\n', 2.0)
        problems = summary["problems"]
        assert not any("someone else" in p for p in problems), problems  # its own replacement is no stranger
        # nor are the frames a plant restart removes counted as lost; frames a stall of the VM cost (the verdict
        # then names the plant's missed deadlines too) are real losses, and such an attempt is tried again
        stalled = any("missed" in p and "deadlines" in p for p in problems)
        if not stalled:
            assert not any("PlantPressures frames" in p for p in problems), problems
        if r.returncode == 0:
            break
    assert r.returncode == 0 and summary["status"] == "ok", (r.stderr, problems)
    block = summary["controllers"]["smc-lpd"]
    if kind == "plant_restart":
        assert any("PlantPressures frames" in c and "down for its restarts" in c for c in block["checks_left_out"])
    recs = _injections(tmp_path)
    assert [x["action"] for x in recs if x["kind"] == kind] == ["killed", "restart ordered"]


def test_a_full_local_bus_is_named_as_the_reason(tmp_path: Path) -> None:
    broker = Broker(port=0, max_clients=2).start()
    idle = [socket.create_connection(("127.0.0.1", int(broker.channel.rpartition(":")[2]))) for _ in range(2)]
    try:
        time.sleep(0.2)
        out = tmp_path / "idle"
        r = subprocess.run([sys.executable, "-m", "hil.cli", "run", "--bus", "local", "-c", broker.channel,
                            "--duration", "1", "--out", str(out), "--no-progress"], cwd=ROOT,
                           env={**os.environ, "PYTHONPATH": str(ROOT)}, capture_output=True, text=True, timeout=60)
    finally:
        for s in idle:
            s.close()
        broker.stop()
    assert r.returncode == 3, r.stderr
    first = json.loads((out / "summary.json").read_text())["problems"][0]
    assert "refused the run's clients" in first and "2 clients already (limit 2)" in first, first
