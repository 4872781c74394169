"""The rig separates like a real one: bus, recorder, plant (the rig) and ECU launched apart, judged from the log.

Each part is its own `hil` command in its own process, as a user starts them in four terminals; nothing hands
them a common start instant or a scenario. The rig starts its scenario clock when the ECU is on the bus, so
either launch order gives the same tracking. Marked realtime and slow (about 12 s per launch order).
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

import numpy as np
import pytest
from support import marked_pids

from hil.analysis.candump import load_log
from hil.analysis.report import demand_tracking, scenario_window
from hil.run.verdict import MAX_OVERRUN_FRACTION

ROOT = Path(__file__).resolve().parents[1]
pytestmark = [pytest.mark.realtime, pytest.mark.slow]

# Modules the ECU's code path must never load: the scenario, the rig, the plant model and its parameters.
FORBIDDEN = ("plant", "hil.scenarios", "hil.nodes.rig", "hil.sim.lockstep", "hil.sim.experiments", "hil.analysis.paper")
_BLOCKER = (
    "import sys\n"
    "class _Block:\n"
    "    def find_spec(self, name, path=None, target=None):\n"
    f"        if name in {FORBIDDEN!r} or name.split('.')[0] == 'plant':\n"
    "            raise ImportError(f'the ECU imported {name}: it must know no scenario and no plant')\n"
    "        return None\n"
    "sys.meta_path.insert(0, _Block())\n"
    # nor may it read them by path: any file under hil/scenarios/ or plant/ opened is a failure
    f"_FORBIDDEN_DIRS = ({str(ROOT / 'hil' / 'scenarios')!r}, {str(ROOT / 'plant')!r})\n"
    "def _audit(event, args):\n"
    "    if event == 'open' and isinstance(args[0], str) and args[0].startswith(_FORBIDDEN_DIRS):\n"
    "        raise PermissionError(f'the ECU opened {args[0]}: it must know no scenario and no plant')\n"
    "sys.addaudithook(_audit)\n"
    "from hil.cli import main\n"
    "sys.exit(main(sys.argv[1:]))\n"
)


class Parts:
    """Separately launched `hil` processes; every one is stopped and reaped, whatever happens."""

    def __init__(self, tmp: Path) -> None:
        self.tmp = tmp
        self.marker = uuid.uuid4().hex
        self.env = {**os.environ, "HIL_TEST_MARKER": self.marker, "PYTHONPATH": str(ROOT)}
        self.procs: dict[str, subprocess.Popen[str]] = {}

    def start(self, name: str, *args: str, python: list[str] | None = None) -> subprocess.Popen[str]:
        cmd = python or [sys.executable, "-m", "hil.cli"]
        p = subprocess.Popen([*cmd, *args], cwd=ROOT, env=self.env, text=True, stdout=subprocess.PIPE,
                             stderr=open(self.tmp / f"{name}.err", "w"))  # noqa: SIM115 - closed with the process
        self.procs[name] = p
        return p

    def bus(self) -> str:
        p = self.start("bus", "bus", "--port", "0")
        assert p.stdout is not None
        channel = p.stdout.readline().strip()
        assert channel.startswith("127.0.0.1:"), channel
        return channel

    def stop(self, name: str, timeout: float = 10.0) -> tuple[int, str]:
        p = self.procs[name]
        if p.poll() is None:
            p.send_signal(signal.SIGINT)
        out, _ = p.communicate(timeout=timeout)
        return p.returncode, out

    def err(self, name: str) -> str:
        return (self.tmp / f"{name}.err").read_text()

    def close(self) -> None:
        for p in self.procs.values():
            if p.poll() is None:
                p.kill()
            p.wait(5)
        for pid in marked_pids(self.marker):
            os.kill(pid, signal.SIGKILL)


def _separated(tmp: Path, first: str, ecu_cmd: list[str] | None = None) -> tuple[Path, dict, dict]:
    parts = Parts(tmp)
    log_path = tmp / "candump.log"
    try:
        ch = parts.bus()
        bus = ["--bus", "local", "-c", ch]
        parts.start("recorder", "record", *bus, "--out", str(log_path))
        time.sleep(0.5)
        plant = ["plant", *bus, "--scenario", "tracking", "--duration", "6"]
        ecu = ["ecu", *bus, "--channels", "3", "--controller", "smc-lpd"]
        order = [("plant", plant, None), ("ecu", ecu, ecu_cmd)]
        if first == "ecu":
            order.reverse()
        for k, (name, args, python) in enumerate(order):
            parts.start(name, *args, python=python)
            if k == 0:
                time.sleep(2.0)
        p = parts.procs["plant"]
        deadline = time.monotonic() + 40
        while p.poll() is None and time.monotonic() < deadline:
            other = parts.procs["ecu"]
            assert other.poll() is None, f"the ECU died: {parts.err('ecu')}"
            time.sleep(0.2)
        rc = p.wait(timeout=1)
        plant_out = p.stdout.read() if p.stdout else ""
        # exit 1 with problems the node's own report shows (judged in _clean_run: a stall of the machine, or not)
        assert rc in (0, 1) and plant_out, f"the rig did not complete its scenario: {parts.err('plant')}"
        time.sleep(0.3)
        rc_e, ecu_out = parts.stop("ecu")
        assert rc_e in (0, 1) and ecu_out, parts.err("ecu")
        rc_r, _ = parts.stop("recorder")
        assert rc_r == 0, parts.err("recorder")
        parts.stop("bus")
        assert "Traceback" not in parts.err("ecu") + parts.err("plant") + parts.err("recorder")
        plant, ecu = json.loads(plant_out), json.loads(ecu_out)
        plant["rc"], plant["err"], ecu["rc"], ecu["err"] = rc, parts.err("plant"), rc_e, parts.err("ecu")
        return log_path, plant, ecu
    finally:
        parts.close()
        assert marked_pids(parts.marker) == []


def _stalled(log_path: Path, plant: dict, ecu: dict | None = None) -> str | None:
    """Why the machine spoilt this attempt, by the run verdict's own limits, or None.

    A real-time run on a shared VM: a stall of a process longer than one ECU period (a gap in PlantPressures,
    or the plant missing more than 0.5 % of its deadlines) is a degraded run, which `hil run` would report as
    such, not a measurement of the rig; the ECU then goes safe after two empty periods and the wheels follow
    the master. Such an attempt is tried again. The judgement itself (_judge) is never relaxed."""
    over, ticks = int(plant.get("overruns", 0)), int(plant.get("ticks", 0))
    if over > MAX_OVERRUN_FRACTION * (ticks + over):
        return f"the plant missed {over} of {ticks + over} deadlines"
    if ecu is not None:
        e_over, e_ticks = int(ecu.get("overruns", 0)), int(ecu.get("ticks", 0))
        if e_over > MAX_OVERRUN_FRACTION * (e_ticks + e_over):
            return f"the ECU missed {e_over} of {e_ticks + e_over} deadlines"
        if plant.get("safety", {}).get("timeouts") and e_over >= 3:  # three periods of commands: a timeout
            return f"the ECU missed {e_over} deadlines and its commands timed out at the rig"
    log = load_log(log_path)
    window = scenario_window(log)
    ts = log.messages("PlantPressures")
    if window is not None and ts.size > 1:
        sel = ts[(ts >= window[0]) & (ts <= window[1])]
        gap = float(np.max(np.diff(sel))) if sel.size > 1 else 0.0
        if gap > 0.010:
            return f"a {gap * 1e3:.1f} ms gap in PlantPressures"
    return None


def _clean_run(tmp: Path, first: str, ecu_cmd: list[str] | None = None) -> tuple[Path, dict, dict]:
    """The first of up to three separated launches that no stall of the machine spoilt (see _stalled)."""
    why = []
    for attempt in range(3):
        folder = tmp / f"attempt{attempt}"
        folder.mkdir()
        log_path, plant, ecu = _separated(folder, first, ecu_cmd)
        reason = _stalled(log_path, plant, ecu)
        if reason is None:  # not spoilt: then neither node may report a problem of its run
            assert plant["rc"] == 0 and "problem:" not in plant["err"], plant["err"]
            assert ecu["rc"] == 0 and "problem:" not in ecu["err"], ecu["err"]
            return log_path, plant, ecu
        why.append(reason)
        print(f"attempt {attempt + 1} spoilt by the machine: {reason}")
    raise AssertionError(f"every attempt was spoilt by a stall of the machine: {why}")


def _judge(log_path: Path) -> dict:
    log = load_log(log_path)
    tracking = demand_tracking(log, 3)
    assert tracking is not None, "no demand frames with RigState run in the log"
    t0, t1 = tracking["window_s"]
    # the whole 6 s scenario ran, and no more (5 ms of scheduling allowance: bunched frames at the start
    # of a rig launched after the ECU showed up here as a 15-33 ms short window)
    assert t1 - t0 == pytest.approx(6.0, abs=0.005)
    for ch, rmse in enumerate(tracking["rmse_MPa_by_channel"], start=1):
        assert rmse <= 0.015, f"channel {ch}: WheelPressure{ch} vs PressureDemand{ch} RMSE {rmse:.4f} MPa"
    for name, hz in (("PlantPressures", 1000.0), ("ValveCommandA", 100.0), ("BrakePressureDemand", 100.0)):
        ts = log.messages(name)
        sel = ts[(ts >= t0) & (ts <= t1)]
        rate = (sel.size - 1) / (sel[-1] - sel[0])
        assert rate == pytest.approx(hz, rel=0.02), f"{name} at {rate:.1f} Hz in the scenario window"
    # the ECU echoed the demand it tracked: PressureRef1 is the demand of the newest or the previous demand
    # period (frames of unrelated phase), half a period ahead: within 20 kPa on the steepest part (1.57 MPa/s)
    tr, ref = log.series("PressureRef1")
    td, dem = log.series("PressureDemand1")
    sel = (tr >= t0 + 0.05) & (tr <= t1)
    idx = np.searchsorted(td, tr[sel], side="right") - 1
    assert np.max(np.abs(ref[sel] - dem[idx])) <= 0.020 + 1e-9
    assert np.mean(np.abs(ref[sel] - dem[idx])) <= 0.005
    return tracking


@pytest.mark.parametrize("first", ["plant", "ecu"])
def test_separated_launch_tracks_in_either_order(tmp_path: Path, first: str) -> None:
    log_path, plant, ecu = _clean_run(tmp_path, first)
    tracking = _judge(log_path)
    assert plant["scenario"]["completed"] and plant["scenario"]["started"]
    assert ecu["safety"]["table"].startswith("nominal")  # no --table: it says so in its summary
    # the ECU's time 0 is its loop's first deadline, so the demand frames' ages are plausible: with the epoch
    # taken before the loop's set-up (17 ms earlier, measured) every one of them was not, and the reference
    # fell back to the midpoint of the two demand frames
    bad_ages = ecu["node"].get("demand_age_implausible", 0)
    assert bad_ages <= 0.05 * ecu["ticks"], f"{bad_ages} implausible demand ages in {ecu['ticks']} ECU periods"
    print(f"{first} first: RMSE by channel {tracking['rmse_MPa_by_channel']} MPa over {tracking['span_s']} s")


def test_the_ecu_code_path_reads_no_scenario_and_no_plant(tmp_path: Path) -> None:
    """`hil ecu` with every plant/scenario module made unimportable still tracks: it learns all from the bus."""
    log_path, _, ecu = _clean_run(tmp_path, "plant", ecu_cmd=[sys.executable, "-c", _BLOCKER])
    assert ecu["safety"]["state"] == 2  # safe at the end: the rig stopped sending
    assert ecu["e2e"]["BrakePressureDemand"]["counts"]["OK"] >= 590
    _judge(log_path)


def test_the_import_blocker_can_fail(tmp_path: Path) -> None:
    """The blocker above is not vacuous: the rig's own command dies under it."""
    res = subprocess.run([sys.executable, "-c", _BLOCKER, "plant", "--list-scenarios"], cwd=ROOT,
                         capture_output=True, text=True, timeout=30,
                         env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert res.returncode != 0 and "must know no scenario" in res.stderr


def test_the_file_blocker_can_fail(tmp_path: Path) -> None:
    """Reading a scenario by path, without importing anything, is caught too (a test of the blocker itself)."""
    toml = ROOT / "hil" / "scenarios" / "tracking.toml"
    code = _BLOCKER.replace("from hil.cli import main\n", f"open({str(toml)!r})\nfrom hil.cli import main\n")
    res = subprocess.run([sys.executable, "-c", code, "--help"], cwd=ROOT, capture_output=True, text=True,
                         timeout=30, env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert res.returncode != 0 and "the ECU opened" in res.stderr
