"""`hil check-log` judges what a log shows of its run (hil.analysis.runlog): a run cut short, begun late, run
twice, a sender that died, an ECU that was not controlling, a clock that stood still. A hostile tester found
each of these judged "ok" on logs of parts launched apart; every case here is such a log, made by editing a
clean lockstep run's log as the failure would have left it."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest

from hil.cli import main
from hil.run.faults import Fault, FaultSchedule
from hil.run.lockstep import run_lockstep
from hil.scenarios import scenario
from hil.wire.codec import Codec, load_database

CODEC = Codec(load_database())


@pytest.fixture(scope="module")
def clean(tmp_path_factory: pytest.TempPathFactory) -> list[str]:
    out = tmp_path_factory.mktemp("clean")
    run_lockstep(scenario("tracking"), "smc-lpd", out, duration=1.5)
    return (out / "candump.log").read_text().splitlines(keepends=True)


def _check(tmp_path: Path, capsys: pytest.CaptureFixture[str], lines: list[str], name: str = "x.log"
           ) -> tuple[int, list[dict[str, Any]]]:
    path = tmp_path / name
    path.write_text("".join(lines))
    rc = main(["check-log", str(path)])
    out = json.loads(capsys.readouterr().out)
    return rc, out["problems"]


def _t(line: str) -> float:
    return float(line.split(")")[0].strip("("))


def _kinds(problems: list[dict[str, Any]]) -> list[str]:
    return [p["kind"] for p in problems]


def test_a_clean_lockstep_run_ends_with_the_rig_s_end_frame_and_is_ok(clean: list[str], tmp_path: Path,
                                                                    capsys: pytest.CaptureFixture[str]) -> None:
    end_id = f" {CODEC.frame_id('BrakePressureDemand'):03X}#"
    last_demand = [ln for ln in clean if end_id in ln][-1]
    _, values = CODEC.decode(CODEC.frame_id("BrakePressureDemand"), bytes.fromhex(last_demand.split("#")[1].split()[0]))
    assert values["RigState"] == 2
    assert _check(tmp_path, capsys, clean) == (0, [])


def test_a_log_cut_short_or_begun_late_says_so(clean: list[str], tmp_path: Path,
                                                capsys: pytest.CaptureFixture[str]) -> None:
    n = len(clean)
    rc, problems = _check(tmp_path, capsys, clean[: n * 2 // 3], "cut.log")  # the recorder killed mid-run
    assert rc == 1 and _kinds(problems) == ["scenario"], problems
    assert "does not end in the log" in problems[0]["message"]
    rc, problems = _check(tmp_path, capsys, clean[n // 2:], "late.log")  # the recorder started mid-run
    assert rc == 1 and _kinds(problems) == ["scenario"], problems
    assert "the log begins inside the rig's scenario" in problems[0]["message"]


def test_an_ecu_that_died_mid_run_is_a_stream_that_stops(clean: list[str], tmp_path: Path,
                                                          capsys: pytest.CaptureFixture[str]) -> None:
    ecu_ids = {f" {CODEC.frame_id(m):03X}#" for m in ("ValveCommandA", "ValveCommandB", "EcuStatusA", "EcuStatusB")}
    died = _t(clean[0]) + 1.0
    lines = [ln for ln in clean if not (_t(ln) > died and any(i in ln for i in ecu_ids))]
    rc, problems = _check(tmp_path, capsys, lines)
    stops = [p["message"] for p in problems if p["kind"] == "stream"]
    assert rc == 1 and len(stops) == 4, problems
    assert all("before the scenario's end (its sender died or left the bus)" in m for m in stops)
    assert any(m.startswith("ValveCommandA stops at t=1.000 s") for m in stops), stops


def test_a_rig_run_twice_in_one_log_is_named(clean: list[str], tmp_path: Path,
                                             capsys: pytest.CaptureFixture[str]) -> None:
    span = _t(clean[-1]) - _t(clean[0]) + 0.5  # the second run 0.5 s after the first (its alive counters too)
    again = []
    for ln in clean:
        stamp, rest = ln.split(" ", 1)
        t = _t(ln) + span
        again.append(f"({t:.6f}) {rest}")
    rc, problems = _check(tmp_path, capsys, clean + again)
    assert rc == 1 and "scenario" in _kinds(problems), problems
    assert any("runs 2 times in the log" in p["message"] for p in problems), problems


def test_frames_all_at_one_time_are_a_problem(clean: list[str], tmp_path: Path,
                                              capsys: pytest.CaptureFixture[str]) -> None:
    # what a lockstep recorder on a real-time bus wrote: every frame at 0 (no sync frame ever came)
    rc, problems = _check(tmp_path, capsys, ["(0.000000) " + ln.split(" ", 1)[1] for ln in clean])
    assert rc == 1 and _kinds(problems) == ["timestamps"], problems


def test_an_ecu_in_its_safe_state_and_a_sensor_gap_are_problems(tmp_path: Path,
                                                                 capsys: pytest.CaptureFixture[str]) -> None:
    # 40 ms of PlantPressures lost at 1 s: the ECU's sensor timeout takes it to its safe state, then back
    faults = FaultSchedule.of(Fault("drop", at=1.0, message="PlantPressures", repeat=40, every=0.001))
    run_lockstep(scenario("tracking"), "smc-lpd", tmp_path, duration=1.5, faults=faults)
    rc = main(["check-log", str(tmp_path / "candump.log")])
    problems = json.loads(capsys.readouterr().out)["problems"]
    kinds = _kinds(problems)
    assert rc == 1 and "ecu_state" in kinds and "gap" in kinds, problems
    safe = next(p["message"] for p in problems if p["kind"] == "ecu_state")
    assert safe.startswith("the ECU was in state safe for ") and "EcuFaults 0x" in safe, safe


def test_a_rig_without_a_standstill_is_ok_from_its_first_frame(tmp_path: Path,
                                                               capsys: pytest.CaptureFixture[str]) -> None:
    # the calibration scenario (standstill_s 0): its first demand frame already says run, the ECU is in init for
    # its first periods and the valves wait for their first command; none of that is a late recorder (review)
    run_lockstep(scenario("calibration"), "smc-lpd", tmp_path, duration=1.0)
    lines = (tmp_path / "candump.log").read_text().splitlines(keepends=True)
    assert _check(tmp_path, capsys, lines, "cal.log") == (0, [])
    rc, problems = _check(tmp_path, capsys, lines[len(lines) // 3:], "late.log")  # this one is late
    assert rc == 1 and "the log begins inside the rig's scenario" in problems[0]["message"], problems


def test_a_rig_restarted_mid_run_runs_twice(clean: list[str], tmp_path: Path,
                                            capsys: pytest.CaptureFixture[str]) -> None:
    # killed mid-scenario and started again: RigState goes back from run to wait
    part = clean[: len(clean) // 2]
    offset = _t(part[-1]) + 0.2
    again = [f"({_t(ln) + offset:.6f}) {ln.split(' ', 1)[1]}" for ln in clean]
    rc, problems = _check(tmp_path, capsys, part + again)
    assert rc == 1 and any("runs 2 times in the log" in p["message"] for p in problems), problems


def test_a_valve_the_ecu_never_controls_is_named(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    # a 4-channel rig and an ECU run with --channels 3: channel 4 is commanded Off all run, so it never times out
    # (made here by setting Deenergised4 in the rig's frames, their E2E kept valid)
    run_lockstep(scenario("tracking-4ch"), "smc-lpd", tmp_path, duration=1.0)
    fid = CODEC.frame_id("PlantStatusB")
    out = []
    for ln in (tmp_path / "candump.log").read_text().splitlines(keepends=True):
        head, _, rest = ln.partition("#")
        if head.endswith(f" {fid:03X}"):
            data = bytes.fromhex(rest.split()[0])
            _, values = CODEC.decode(fid, data)
            values = {k: v for k, v in values.items() if k not in ("AliveCounter", "Crc")}
            values["Deenergised4"] = 1
            counter = data[-2] >> 4
            ln = f"{head}#{CODEC.encode('PlantStatusB', values, counter).hex().upper()} R\n"
        out.append(ln)
    rc, problems = _check(tmp_path, capsys, out)
    assert rc == 1 and _kinds(problems) == ["deenergised"], problems
    assert problems[0]["message"].startswith("valve 4 was de-energised all through the scenario while its demand")


@pytest.mark.realtime
def test_a_real_time_run_ends_its_log_with_the_end_frame(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    # the plant process of `hil run` never sent it: check-log called every clean real-time run cut short
    import subprocess
    import sys

    root = Path(__file__).resolve().parent.parent
    res = subprocess.run([sys.executable, "-m", "hil.cli", "run", "--duration", "0.5", "--no-progress", "--out",
                          str(tmp_path / "rt")], cwd=root, capture_output=True, text=True, timeout=120)
    assert res.returncode in (0, 1), res.stdout + res.stderr  # (degraded: this VM's timing, judged elsewhere)
    lines = (tmp_path / "rt" / "candump.log").read_text().splitlines(keepends=True)
    demand_id = f" {CODEC.frame_id('BrakePressureDemand'):03X}#"
    last = [ln for ln in lines if demand_id in ln][-1]
    _, values = CODEC.decode(CODEC.frame_id("BrakePressureDemand"), bytes.fromhex(last.split("#")[1].split()[0]))
    assert values["RigState"] == 2
    _, problems = _check(tmp_path, capsys, lines)
    assert "scenario" not in _kinds(problems) and "stream" not in _kinds(problems), problems
