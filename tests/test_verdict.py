"""A run never lies: every run ends with a verdict that follows what it saw, and a folder never mixes two runs.

The real-process cases are marked realtime and slow: a recorder killed mid-run, a runner killed mid-run over
an older run's folder, a run ended by SIGTERM.
"""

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
from support import interrupt_when, marked_pids, start_run

from hil.run.verdict import EXIT_CODES, judge, worst
from hil.wire.codec import default_dbc_path

ROOT = Path(__file__).resolve().parents[1]


def _entry(**changes: object) -> dict:
    entry = {
        "frames": {"PlantPressures": 4000, "ValveCommandA": 400},
        "rates_hz": {"PlantPressures": 1000.0, "ValveCommandA": 100.0, "BrakePressureDemand": 100.0},
        "max_gap_ms": {"PlantPressures": 1.2},
        "log_span_s": 4.0,
        "tracking": {"span_s": 4.0},
        "unknown_ids": [],
        "bad_frames": 0,
        "nodes": {"ecu": {"e2e": {"PlantPressures": {"counts": {"OK": 3990}}}, "safety": {"safe_entries": 0}}},
    }
    entry.update(changes)
    return entry


REALTIME = {"timing": {"mode": "realtime", "plant": {"ticks": 4000, "overruns": 0}},
            "bus": {"broker": {"frames_dropped": 0, "clients_total": 3}}}


def test_a_clean_run_is_ok() -> None:
    assert judge(_entry(), REALTIME, 4.0, faults=False)[:2] == ("ok", [])


@pytest.mark.parametrize(
    ("changes", "info", "status", "words"),
    [
        ({"frames": {"PlantPressures": 2483}, "log_span_s": 2.5}, {}, "failed", "2483 of the 4000"),
        ({"frames": {"PlantPressures": 3900}}, {}, "degraded", "3900 of the 4000"),
        ({"max_gap_ms": {"PlantPressures": 12.0}}, {}, "degraded", "12.0 ms gap"),
        ({"rates_hz": {"PlantPressures": 615.0, "ValveCommandA": 100.0, "BrakePressureDemand": 100.0}}, {},
         "degraded", "615.0 Hz"),
        ({"unknown_ids": ["0x7ff"]}, {}, "degraded", "foreign senders"),
        ({}, {"problems": ["the recorder process (pid 1) ended with status -9"]}, "failed", "recorder"),
        ({}, {"bus": {"broker": {"clients_total": 5}}}, "degraded", "someone else"),
        ({}, {"timing": {"mode": "realtime", "plant": {"ticks": 4000, "overruns": 1630}}}, "degraded", "1630"),
    ],
)
def test_what_the_run_saw_sets_the_verdict(changes: dict, info: dict, status: str, words: str) -> None:
    got, problems, _ = judge(_entry(**changes), {**REALTIME, **info}, 4.0, faults=False)
    assert got == status and any(words in p for p in problems), problems


def test_the_standstill_counts_in_the_frames_and_the_span_a_run_must_have() -> None:
    # a 4 s scenario after a 0.3 s standstill: 4300 frames over 4.3 s, the scenario window 4 s
    whole = _entry(frames={"PlantPressures": 4300, "ValveCommandA": 430}, log_span_s=4.3)
    assert judge(whole, REALTIME, 4.0, faults=False, standstill=0.3)[:2] == ("ok", [])
    short = _entry(frames={"PlantPressures": 4000, "ValveCommandA": 400}, log_span_s=4.0)  # 300 frames lost
    status, problems, _ = judge(short, REALTIME, 4.0, faults=False, standstill=0.3)
    assert status == "degraded", problems
    assert any("4000 of the 4300 PlantPressures" in p for p in problems)
    assert any("spans 4.000 s of a 4.3 s run" in p for p in problems)


def test_a_refused_sensor_zero_degrades_the_run_even_with_faults_injected() -> None:
    nodes = {"ecu": {"e2e": {}, "safety": {"safe_entries": 0, "sensor_zero": {
        "state": "learnt", "refused": [False, False, True, False], "offsets_MPa": [0.001, 0.0, 0.0, 0.002],
        "limit_MPa": 0.02}}}}
    for faults in (False, True):
        status, problems, _ = judge(_entry(nodes=nodes), REALTIME, 4.0, faults=faults)
        assert status == "degraded" and any("zero of the wheel 2 sensor" in p for p in problems), problems


def test_an_unreadable_log_fails_and_statuses_order() -> None:
    assert judge(None, {}, 4.0, faults=False)[0] == "failed"
    assert worst(["ok", "degraded", "ok"]) == "degraded" and worst(["degraded", "failed"]) == "failed"
    assert EXIT_CODES["ok"] == 0 and len(set(EXIT_CODES.values())) == 4 and 2 not in EXIT_CODES.values()


def _env(marker: str) -> dict:
    return {**os.environ, "HIL_TEST_MARKER": marker, "PYTHONPATH": str(ROOT)}


def _children_holding(path: Path, marker: str) -> list[int]:
    """PIDs of the marked processes that have ``path`` open (the recorder has the log open)."""
    found = []
    for pid in marked_pids(marker):
        try:
            fds = os.listdir(f"/proc/{pid}/fd")
            if any(os.readlink(f"/proc/{pid}/fd/{fd}") == str(path) for fd in fds):
                found.append(pid)
        except OSError:
            continue
    return found


@pytest.mark.realtime
@pytest.mark.slow
def test_a_dead_recorder_fails_the_run(tmp_path: Path) -> None:
    marker = uuid.uuid4().hex
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "hil.cli", "run", "--duration", "4", "--out", str(out), "--no-progress"]
    p = subprocess.Popen(cmd, cwd=ROOT, env=_env(marker), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        log = (out / "candump.log").resolve()
        deadline = time.monotonic() + 30
        rec: list[int] = []
        while time.monotonic() < deadline and not rec:
            time.sleep(0.1)
            rec = _children_holding(log, marker) if log.exists() else []
        assert rec, "no recorder process found"
        time.sleep(3.0)
        os.kill(rec[0], signal.SIGKILL)
        # the runner's own bounds come first: the nodes' deadline (start delay + run + 30 s), 10 s for the
        # recorder's last word, the reaping; this harness waits longer than all of them together
        _, err = p.communicate(timeout=150)
    finally:
        if p.poll() is None:
            p.kill()
        for pid in marked_pids(marker):
            os.kill(pid, signal.SIGKILL)
    summary = json.loads((out / "summary.json").read_text())
    assert p.returncode == EXIT_CODES["failed"], err
    assert summary["status"] == "failed"
    assert any("recorder" in x for x in summary["problems"]), summary["problems"]
    assert "run failed" in err


@pytest.mark.realtime
@pytest.mark.slow
def test_a_folder_never_mixes_two_runs(tmp_path: Path) -> None:
    out = tmp_path / "run"
    env = _env(uuid.uuid4().hex)
    first = subprocess.run([sys.executable, "-m", "hil.cli", "run", "--lockstep", "--duration", "1", "--seed", "7",
                            "--out", str(out), "--no-progress"], cwd=ROOT, env=env, capture_output=True, text=True,
                           timeout=120)
    assert first.returncode == 0, first.stderr
    assert (out / "report.png").exists() and (out / "events.jsonl").exists()
    marker = uuid.uuid4().hex
    p = subprocess.Popen([sys.executable, "-m", "hil.cli", "run", "--duration", "4", "--seed", "8", "--out", str(out),
                          "--no-progress"], cwd=ROOT, env=_env(marker), stdout=subprocess.DEVNULL,
                         stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and not (out / "candump.log").exists():
            time.sleep(0.1)
        time.sleep(1.0)
        p.kill()  # the runner dies outright: it cannot tidy anything
        p.wait(10)
    finally:
        for pid in marked_pids(marker):
            os.kill(pid, signal.SIGKILL)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["seed"] == 8 and summary["status"] == "running"  # says it never finished, not seed 7's result
    assert not (out / "report.png").exists() and not (out / "events.jsonl").exists()


@pytest.mark.realtime
@pytest.mark.slow
def test_sigterm_gives_an_interrupted_verdict(tmp_path: Path) -> None:
    out = tmp_path / "run"
    marker = uuid.uuid4().hex
    p = start_run(marker, out, "--duration", "4")
    err = interrupt_when(p, (out / "candump.log").exists, signal.SIGTERM, settle_s=1.5, wait_s=30)
    assert p.returncode == 130, err
    assert marked_pids(marker) == []
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "interrupted" and summary["interrupted"] is True


@pytest.mark.realtime
@pytest.mark.slow
@pytest.mark.parametrize("delay", [0.15, 0.5, 1.0])
def test_sigint_during_start_up_is_an_interrupt_not_a_traceback(tmp_path: Path, delay: float) -> None:
    marker = uuid.uuid4().hex
    p = subprocess.Popen([sys.executable, "-m", "hil.cli", "run", "--duration", "4", "--out", str(tmp_path / "r"),
                          "--no-progress"], cwd=ROOT, env=_env(marker), stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True)
    time.sleep(delay)
    p.send_signal(signal.SIGINT)
    _, err = p.communicate(timeout=60)
    assert p.returncode == 130, err
    assert "Traceback" not in err and err.strip().splitlines()[-1] == "interrupted"
    time.sleep(0.5)
    assert marked_pids(marker) == []


def test_rates_are_judged_against_the_run_dbc(tmp_path: Path) -> None:
    """A DBC with the ECU at 7 ms: the nodes follow it, and so does the verdict (not a fixed 100 Hz)."""
    dbc = tmp_path / "ecu7.dbc"
    dbc.write_text(default_dbc_path().read_text().replace('BA_ "GenMsgCycleTime" BO_ 512 10;',
                                                          'BA_ "GenMsgCycleTime" BO_ 512 7;'))
    from hil.cli import main

    assert main(["run", "--lockstep", "--duration", "1", "--dbc", str(dbc), "--out", str(tmp_path / "r"),
                 "--no-progress"]) == 0
    entry = json.loads((tmp_path / "r" / "summary.json").read_text())["controllers"]["smc-lpd"]
    assert entry["status"] == "ok", entry["problems"]
    assert abs(entry["rates_hz"]["ValveCommandA"] - 1000 / 7) < 1.0
    # and the same log judged with the packaged DBC's rates is off
    status, problems, _ = judge(entry, {}, 1.0, faults=False)
    assert status == "degraded" and any("ValveCommandA at 142.9 Hz, outside 100 Hz" in p for p in problems)


def test_a_lockstep_run_over_its_own_bus_is_judged_on_that_bus_too() -> None:
    lockstep = {"timing": {"mode": "lockstep", "processes": True}}
    dropped = {**lockstep, "bus": {"broker": {"frames_dropped": 7, "clients_total": 3}}}
    status, problems, _ = judge(_entry(), dropped, 4.0, faults=False)
    assert status == "degraded" and any("dropped 7 frame" in p for p in problems)
    extra = {**lockstep, "bus": {"broker": {"clients_total": 4}}}
    assert judge(_entry(), extra, 4.0, faults=False)[0] == "degraded"
    # faster than real time is what a lockstep run is for: its own nodes' rate is no flood
    fast = {**lockstep, "bus": {"broker": {"clients_total": 3, "floods": [{"client": "x", "frames_per_s": 1e5}]}}}
    assert judge(_entry(), fast, 4.0, faults=False)[:2] == ("ok", [])
    drops = {**lockstep, "recorder": {"kernel_drops": 3}}
    assert "the recorder's socket dropped 3 frame(s)" in " ".join(judge(_entry(), drops, 4.0, faults=False)[1])


def test_a_runs_own_replacements_and_a_plant_restarts_down_time_are_not_held_against_it() -> None:
    restarted = {**REALTIME, "bus": {"broker": {"frames_dropped": 0, "clients_total": 4}},
                 "restarts": {"replacements": 1, "schedule_not_kept": [], "plant_down_s": 0.2,
                              "plant_catch_up_ticks": 30},
                 "timing": {"mode": "realtime", "plant": {"ticks": 3770, "overruns": 30}}}
    # 200 frames the plant was down for, 30 its replacement caught up at its start: what the fault does
    status, problems, skipped = judge(_entry(frames={"PlantPressures": 3770}), restarted, 4.0, faults=True)
    assert (status, problems) == ("ok", []), problems
    assert any("200 PlantPressures frames" in s for s in skipped) and any("30 plant deadlines" in s for s in skipped)
    # a fifth client is still someone else's; frames lost beyond the down time are still lost
    extra = {**restarted, "bus": {"broker": {"clients_total": 5}}}
    assert any("the run has 4 (3 and 1 replacement(s))" in p for p in judge(_entry(), extra, 4.0, faults=True)[1])
    status, problems, _ = judge(_entry(frames={"PlantPressures": 3600}), restarted, 4.0, faults=True)
    assert status == "degraded" and any("3600 of the 3800" in p for p in problems), problems
    late = {**restarted, "restarts": {**restarted["restarts"], "schedule_not_kept": ["ecu_restart event 1: late"]}}
    status, problems, _ = judge(_entry(frames={"PlantPressures": 3770}), late, 4.0, faults=True)
    assert status == "degraded" and any("restart not as scheduled: ecu_restart event 1" in p for p in problems)
