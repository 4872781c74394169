"""`hil run` end to end: real processes over a real bus, judged from candump.log alone.

Marked realtime (reads the wall clock, runs about 15 s); the vcan variant also needs SocketCAN's vcan0.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import uuid
from pathlib import Path

import can
import cantools
import numpy as np
import pytest
from support import ended_well_but_for_timing, interrupt_when, marked_pids, start_run

from hil.wire.codec import default_dbc_path

ROOT = Path(__file__).resolve().parents[1]
VCAN = Path("/sys/class/net/vcan0").exists()


def _run(out: Path, *extra: str) -> dict:
    marker = uuid.uuid4().hex
    env = {**os.environ, "HIL_TEST_MARKER": marker, "PYTHONPATH": str(ROOT)}
    # `python -m hil.cli` is the `hil` console script without depending on where pip put the entry point.
    cmd = [
        sys.executable,
        "-m",
        "hil.cli",
        "run",
        "--controller",
        "smc-lpd",
        "--duration",
        "6",
        "--out",
        str(out),
        "--no-progress",
        *extra,
    ]
    res = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=120)
    assert marked_pids(marker) == [], "a child process outlived the run"
    summary = json.loads((out / "summary.json").read_text())
    # ok (exit 0), or degraded (exit 1) by the shared machine's scheduling only: a gap, missed deadlines or a
    # rate off by the load; anything else (a lost part, foreign frames, E2E errors) fails this test
    assert (res.returncode, summary["status"]) in ((0, "ok"), (1, "degraded")), res.stderr
    scheduling = ("gap in PlantPressures", "missed", " Hz, outside")
    assert all(any(w in p for w in scheduling) for p in summary["problems"]), summary["problems"]
    for pid in summary["pids"].values():
        assert not Path(f"/proc/{pid}").exists() or pid == os.getpid()
    return summary


def _check_log(out: Path, summary: dict) -> None:
    db = cantools.database.load_file(default_dbc_path())
    assert isinstance(db, cantools.database.can.Database)
    ids = {
        db.get_message_by_name(n).frame_id: n
        for n in ("PlantPressures", "ValveCommandA", "EcuStatusA", "EcuStatusB", "BrakePressureDemand")
    }
    times: dict[str, list[float]] = {n: [] for n in ids.values()}
    wheel: dict[int, list[tuple[float, float]]] = {1: [], 2: [], 3: []}
    refs: dict[int, list[tuple[float, float]]] = {1: [], 2: [], 3: []}  # the rig's demand
    running: list[float] = []  # demand frames sent while the scenario ran
    for msg in can.CanutilsLogReader(str(out / "candump.log")):
        name = ids.get(msg.arbitration_id)
        if name is None:
            continue
        times[name].append(msg.timestamp)
        decoded = db.decode_message(msg.arbitration_id, bytes(msg.data), decode_choices=False)
        assert isinstance(decoded, dict)
        values: dict[str, float] = {k: float(v) for k, v in decoded.items()}  # type: ignore[arg-type]
        for ch in (1, 2, 3):
            if f"WheelPressure{ch}" in values:
                wheel[ch].append((msg.timestamp, values[f"WheelPressure{ch}"]))
            if f"PressureDemand{ch}" in values:
                refs[ch].append((msg.timestamp, values[f"PressureDemand{ch}"]))
        if "RigState" in values and values["RigState"] == 1:
            running.append(msg.timestamp)

    def rate(ts: list[float]) -> float:
        return (len(ts) - 1) / (ts[-1] - ts[0])

    assert rate(times["PlantPressures"]) == pytest.approx(1000.0, rel=0.02)
    assert rate(times["ValveCommandA"]) == pytest.approx(100.0, rel=0.02)
    assert len(times["PlantPressures"]) >= 0.98 * 6000
    # the scenario window: first demand frame of the running scenario to one period after the last
    t0, t1 = running[0], running[-1] + 0.010
    assert t1 - t0 == pytest.approx(6.0, abs=0.011)
    for ch in (1, 2, 3):
        tw, pw = np.array(wheel[ch]).T
        tr, pr = np.array(refs[ch]).T
        idx = np.searchsorted(tr, tw, side="right") - 1
        ok = (idx >= 0) & (tw >= t0) & (tw <= t1)
        rmse = float(np.sqrt(np.mean((pw[ok] - pr[idx[ok]]) ** 2)))
        assert rmse <= 0.02, (f"channel {ch}: RMSE {rmse:.4f} MPa over CAN; the ECU: "
                              f"{summary.get('nodes', {}).get('ecu', {}).get('safety')}; {summary['problems']}")
        assert rmse == pytest.approx(
            summary["controllers"]["smc-lpd"]["rmse_MPa_by_channel"][ch - 1], abs=1e-9
        )
    assert summary["pids"]["plant"] != summary["pids"]["ecu"]
    assert summary["pids"]["plant"] != summary["pids"]["runner"]
    assert (out / "report.png").stat().st_size > 10_000


def _run_ok(tmp: Path, *extra: str, attempts: int = 3) -> tuple[Path, dict]:
    """A run judged ok: a run the shared machine's scheduling degraded (a gap, missed deadlines; the run says
    so) is tried again, up to ``attempts`` times, since one stall that puts the ECU in its safe state opens the
    valves and no inlet valve takes the pressure back: the tracking bound below means nothing for that run."""
    seen = []
    for k in range(attempts):
        out = tmp / f"try{k}"
        summary = _run(out, *extra)
        if summary["status"] == "ok":
            return out, summary
        seen.append(summary["problems"])
        print(f"attempt {k + 1}: degraded by scheduling: {summary['problems']}")
    raise AssertionError(f"no run of {attempts} was ok: {seen}")


@pytest.mark.realtime
def test_run_over_local_bus(tmp_path: Path) -> None:
    out, summary = _run_ok(tmp_path, "--bus", "local")
    assert summary["bus"]["kind"] == "local"
    assert summary["bus"]["broker"]["frames_dropped"] == 0
    _check_log(out, summary)


@pytest.mark.realtime
@pytest.mark.skipif(not VCAN, reason="a 1 kHz real-time run needs the host's own vcan0: in the user-mode Linux "
                    "guest of the vcan tier every system call traps and the plant reached 442 Hz (measured)")
def test_run_over_vcan(tmp_path: Path) -> None:
    out, summary = _run_ok(tmp_path, "-i", "socketcan", "-c", "vcan0")
    assert summary["bus"]["interface"] == "socketcan"
    _check_log(out, summary)


INTERRUPT_FAULTS = """
[[fault]]
kind = "drop"
message = "PlantPressures"
at = 0.5
count = 3

[[fault]]
kind = "corrupt_crc"
message = "ValveCommandA"
at = 0.7
"""


@pytest.mark.realtime
def test_ctrl_c_stops_every_process_and_keeps_the_log(tmp_path: Path) -> None:
    import signal
    import time

    from hil.analysis.candump import load_log
    from hil.run.faults import load_injections

    faults = tmp_path / "faults.toml"
    faults.write_text(INTERRUPT_FAULTS)
    out = tmp_path / "run"
    marker = uuid.uuid4().hex
    env = {**os.environ, "HIL_TEST_MARKER": marker, "PYTHONPATH": str(ROOT)}
    cmd = [sys.executable, "-m", "hil.cli", "run", "--controller", "smc", "--duration", "30",
           "--out", str(out), "--no-progress", "--faults", str(faults)]  # fmt: skip
    # A new session, so the SIGINT below goes to the whole process group as a terminal's Ctrl-C would.
    proc = subprocess.Popen(cmd, cwd=ROOT, env=env, start_new_session=True, stderr=subprocess.PIPE, text=True)
    log = out / "candump.log"
    try:
        deadline = time.monotonic() + 40
        while time.monotonic() < deadline and (not log.exists() or log.stat().st_size < 250_000):
            time.sleep(0.1)  # about 2 s of traffic: both faults are behind us
        os.killpg(proc.pid, signal.SIGINT)
        _, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    assert proc.returncode == 130, err
    assert "Traceback" not in err
    assert marked_pids(marker) == []
    lines = log.read_text().splitlines()
    assert len(lines) > 2000 and lines[-1].startswith("(") and lines[-1].rstrip()[-1] in "0123456789ABCDEFTR"
    # Nothing recorded is lost: every PlantPressures counter follows its predecessor, up to the last frame,
    # except for exactly the three frames the schedule dropped.
    decoded = load_log(log)
    counters = [f.data[6] >> 4 for f in decoded.frames if f.id == 0x100]
    gaps = sum((b - a - 1) % 15 for a, b in zip(counters, counters[1:]))
    assert gaps == 3
    assert len(decoded.crc_failures) == 1
    injections = load_injections(out / "faults.jsonl")  # merged from the node processes on the way out
    assert [r["action"] for r in injections] == ["dropped", "dropped", "dropped", "mutated"]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["interrupted"] is True and summary["frames_in_log"] == len(lines)


@pytest.mark.realtime
def test_standalone_plant_and_ecu_on_a_local_bus(tmp_path: Path) -> None:
    from hil.bus.local import Broker

    env = {**os.environ, "PYTHONPATH": str(ROOT), "HIL_NO_FIFO": "1"}
    with Broker().start() as broker:
        base = [sys.executable, "-m", "hil.cli"]
        bus = ["--bus", "local", "-c", broker.channel]
        rec = subprocess.Popen([*base, "record", *bus, "--duration", "3", "--out", str(tmp_path / "r.log")],
                               cwd=ROOT, env=env, stderr=subprocess.PIPE, text=True)  # fmt: skip
        assert rec.stderr is not None
        ready = rec.stderr.readline()  # the recorder says it is on the bus before any rig is started
        assert ready.startswith("recording ") and "r.log" in ready, ready
        plant = subprocess.Popen([*base, "plant", *bus, "--duration", "2"], cwd=ROOT, env=env,
                                 stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)  # fmt: skip
        # the ECU outlives the rig's run (0.3 s standstill + 2 s): a rig whose ECU left first reports command
        # timeouts, a problem of its run (exit 1)
        ecu_cmd = [*base, "ecu", *bus, "--controller", "smc", "--duration", "3"]
        ecu = subprocess.run(ecu_cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=60)
        out, plant_err = plant.communicate(timeout=60)
        _, rec_err = rec.communicate(timeout=60)
    # timing is not judged here (below): a node that says it missed deadlines (exit 1) for that alone ran
    for proc, err in ((plant, plant_err), (ecu, ecu.stderr)):
        assert ended_well_but_for_timing(proc.returncode, err), err
    assert rec.returncode == 0, rec_err
    assert "frames received" in rec_err
    stats = json.loads(out)
    assert stats["scenario"]["completed"] and "bus was lost" not in plant_err, plant_err  # it ran its scenario out
    # Timing is not judged here (FIFO off, the ECU starting up beside it): that the nodes ran and talked is.
    # (a loaded 2-core VM without FIFO can lose a third of the ticks to overruns; they are counted, not judged)
    assert stats["ticks"] >= 1000 and stats["fifo"] is False and stats["node"]["rx_used"] > 100
    ids = [msg.arbitration_id for msg in can.CanutilsLogReader(str(tmp_path / "r.log"))]
    assert ids.count(0x100) > 900 and ids.count(0x200) > 100


def test_an_interrupted_lockstep_run_says_what_its_log_kept(tmp_path: Path) -> None:
    """As the real-time run above: summary.json names the log and its frames (it said neither in lockstep), and
    the nodes' buses are closed on the way out (python-can warned of two unclosed ones)."""
    out = tmp_path / "ls"
    log = out / "candump.log"
    proc = start_run(uuid.uuid4().hex, out, "--lockstep", "--duration", "100")
    err = interrupt_when(proc, lambda: log.exists() and log.stat().st_size >= 250_000)
    assert proc.returncode == 130, err
    assert "Traceback" not in err and "not properly shut down" not in err, err
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "interrupted"
    assert summary["log"] == str(log) and summary["frames_in_log"] == len(log.read_text().splitlines()) > 1000
