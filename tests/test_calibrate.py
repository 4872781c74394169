"""`hil calibrate`: eq (21) calibrated through CAN, then used by the ECU.

The real-time tests launch what a user would, as separate processes on one local bus: `hil bus`, `hil plant
--scenario calibration --valves valve2,valve3` and `hil calibrate`; the table must match eq (21) for each
valve (slope within 3 %, offset within 3 mA). Then `hil ecu --controller ol-lpd --table` tracks the demand of
`hil plant --scenario tracking` on those valves within 0.03 MPa RMSE per channel, judged from a `hil record`
log, where the nominal (valve 1) table misses by more than 0.1 MPa on at least one channel.

The lockstep tests run the same CalibrateNode against the PlantNode on the in-process bus in simulated time
(valves 1, 2 and 3; the abort paths).
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
import uuid
from collections.abc import Iterator
from pathlib import Path

import pytest
from support import ended_well_but_for_timing, marked_pids

from hil.bus.sim import SimHub
from hil.errors import BusError, ConfigError
from hil.run.calibrate import CalibrateNode, CalibrationAborted, fit_channels
from hil.wire.codec import Codec, load_database

ROOT = Path(__file__).resolve().parents[1]
# `hil calibrate` is the ECU side: it runs here with the plant's and the rig's modules unimportable
_FORBIDDEN = ("plant", "hil.scenarios", "hil.nodes.rig", "hil.sim.lockstep", "hil.sim.experiments",
              "hil.analysis.paper")
_ECU_SIDE = (
    "import sys\n"
    "class _Block:\n"
    "    def find_spec(self, name, path=None, target=None):\n"
    f"        if name in {_FORBIDDEN!r} or name.split('.')[0] == 'plant':\n"
    "            raise ImportError(f'hil calibrate imported {name}: the ECU side knows no plant')\n"
    "        return None\n"
    "sys.meta_path.insert(0, _Block())\n"
    "from hil.cli import main\n"
    "sys.exit(main(sys.argv[1:]))\n"
)
CHANNELS_VALVES = ("valve2", "valve3")
SLOPE_TOL = 0.03  # relative, the criterion
OFFSET_TOL_MA = 3.0  # the criterion


def eq21(name: str) -> tuple[float, float]:
    """Eq (21) for a valve preset: slope [mA/MPa] and offset [mA]."""
    from plant.params import valve_preset  # the test may know the plant; hil.run.calibrate must not

    v = valve_preset(name)
    return v.A_static / v.Ki * 1e9, v.preload_force / v.Ki * 1e3


def check_line(name: str, slope_mA_per_MPa: float, offset_mA: float) -> None:
    s, o = eq21(name)
    assert abs(slope_mA_per_MPa / s - 1.0) <= SLOPE_TOL, f"{name}: slope {slope_mA_per_MPa:.3f} vs eq (21) {s:.3f}"
    assert abs(offset_mA - o) <= OFFSET_TOL_MA, f"{name}: offset {offset_mA:.3f} mA vs eq (21) {o:.3f} mA"


# ------------------------------------------------------------------------ lockstep (simulated time)


def _lockstep(valves: tuple[str, ...], *, plant_until: float | None = None, plant: bool = True,
              other_ecu: bool = False, commands_until: float | None = None, **node_kw: object) -> CalibrateNode:
    """CalibrateNode (every 10 ms) against the rig (every 1 ms) on the in-process bus, until the node ends.

    ``other_ecu``: an EcuNode on the bus too; ``commands_until``: the node's ValveCommand frames get lost
    from then on (its EcuStatusA still goes out).
    """
    from hil.nodes import EcuNode
    from hil.nodes.rig import PlantNode
    from hil.scenarios import scenario

    codec = Codec(load_database())
    hub = SimHub()
    sc = scenario("calibration").with_(valves=valves)
    rig = PlantNode(hub.bus(), codec, sc, start="ecu", duration=60.0) if plant else None
    node = CalibrateNode(hub.bus(), codec, len(valves), **node_kw)  # type: ignore[arg-type]
    other = EcuNode(hub.bus(), codec, len(valves), "ol-lpd") if other_ecu else None
    if commands_until is not None:
        send = node.send
        node.send = lambda name, sig, t: (  # type: ignore[method-assign]
            False if name.startswith("ValveCommand") and t > commands_until else send(name, sig, t))
    k = 0
    while k < 120_000:
        t = k * 0.001
        if rig is not None and (plant_until is None or t < plant_until):
            rig.step(t)
        if k % 10 == 5:
            if not node.step(t):
                break
            if other is not None:
                other.step(t)
        k += 1
    return node


def test_lockstep_valves_1_2_3_match_eq21() -> None:
    valves = ("valve1", "valve2", "valve3")
    node = _lockstep(valves)
    assert node.error is None
    assert len(node.points) == 7 and all(all(p.settled) for p in node.points)
    for name, fit in zip(valves, fit_channels(node.points, 3)):
        assert not fit["excluded"], f"{name}: default currents must all give usable drops: {fit['excluded']}"
        check_line(name, fit["table"].slope_mA_per_MPa, fit["table"].offset * 1e3)
        assert fit["residual_MPa"] < 0.005


def test_lockstep_a_stepped_sweep_is_biased() -> None:
    """Why the command is ramped between points: a 20 mA step lets the wheel overshoot for good."""
    node = _lockstep(("valve1",), ramp_s=0.0)
    fit = fit_channels(node.points, 1)[0]
    s, o = eq21("valve1")
    assert fit["table"].offset * 1e3 - o > OFFSET_TOL_MA  # about +6.6 mA


def test_lockstep_no_plant_times_out_and_turns_off() -> None:
    node = _lockstep(("valve1",), plant=False, data_timeout_s=0.5)
    assert isinstance(node.error, BusError) and "no valid PlantPressures within 0.5 s" in str(node.error)
    assert node.points == [] and node.mode == 0 and node.command_mA == 0.0


def test_lockstep_plant_gone_mid_sweep_aborts() -> None:
    node = _lockstep(("valve1",), plant_until=3.0)
    assert isinstance(node.error, CalibrationAborted), node.error
    assert "PlantPressures" in str(node.error) and "mid-sweep" in str(node.error)
    assert 0 < len(node.points) < 7


def test_lockstep_another_ecu_on_the_bus_aborts() -> None:
    node = _lockstep(("valve1",), other_ecu=True)
    assert isinstance(node.error, BusError) and "another ECU is on the bus" in str(node.error)


def test_lockstep_a_channel_the_plant_deenergises_aborts() -> None:
    """Commands lost for longer than the plant's timeout: the wheel follows the master, the sweep is void."""
    node = _lockstep(("valve1", "valve2"), commands_until=3.0)
    assert isinstance(node.error, CalibrationAborted)
    assert "the plant de-energised channel 1 mid-sweep (command timeout" in str(node.error)


def test_fit_refuses_a_channel_without_usable_points() -> None:
    node = _lockstep(("valve1",), currents_mA=(80.0, 60.0), min_hold_s=0.3)  # below the preload: wide open
    with pytest.raises(ConfigError, match="channel 1: only 0 of 2 points"):
        fit_channels(node.points, 1)


def test_fit_refuses_a_line_no_ecu_would_take() -> None:
    """Drops that fall as the current rises (a valve wired the wrong way, a swapped sensor): the fit's slope is
    negative. Before, `hil calibrate` wrote that table, a later `--table` refused it, and the ECU's calibration
    routine put it into the laws; now the fit is refused with the points, by the rule of a UDS write."""
    from hil.run.calibrate import SweepPoint

    points = [SweepPoint(i, 1.0, [True], [d], 6.0, [6.0 - d]) for i, d in ((230.0, 0.5), (180.0, 2.0), (130.0, 3.5))]
    with pytest.raises(ConfigError, match=r"channel 1: the fitted line -33.33333 mA/MPa \+ 246.6667 mA is not a "
                                          r"valve's line \(slope 5..500 mA/MPa, offset 0..1000 mA\); the points "
                                          r"were 230 mA"):
        fit_channels(points, 1)
    good = [SweepPoint(i, 1.0, [True], [d], 6.0, [6.0 - d]) for i, d in ((230.0, 3.5), (180.0, 2.0), (130.0, 0.5))]
    assert fit_channels(good, 1)[0]["table"].slope_mA_per_MPa == pytest.approx(100.0 / 3)


@pytest.mark.parametrize(("extra", "message"), [
    (["--out", "/nonexistent-dir/T.json"], "directory /nonexistent-dir does not exist"),
    (["--channels", "5"], "--channels 5: the DBC carries 1..4 channels"),
    (["--currents", "230"], "--currents: give at least two different currents"),
    (["--currents", "230,x"], "--currents 'x': give currents in mA"),
    (["--currents", "2000", "100"], "--currents: 2000 mA is outside"),
    (["--min-hold", "0.1"], "--min-hold 0.1 s: at least 0.3 s"),
    (["--hold", "0.3"], "--hold 0.3 s: at least the minimum hold"),
])
def test_bad_options_are_one_line_errors_before_the_bus(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                                         extra: list[str], message: str) -> None:
    from hil.cli import main

    args = ["calibrate", "--bus", "local", "-c", "127.0.0.1:9", "--connect-timeout", "0", "--channels", "1",
            "--out", str(tmp_path / "T.json")]
    assert main(args + extra) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and message in err and err.count("\n") == 1, err
    assert not (tmp_path / "T.json").exists()


def test_calibrate_imports_nothing_of_the_plant() -> None:
    code = ("import argparse, sys, hil.cli.calibrate; hil.cli.calibrate.add_subparser(argparse.ArgumentParser()"
            ".add_subparsers()); "
            "print(sorted(m for m in sys.modules if m.split('.')[0] == 'plant' or m.startswith(('hil.nodes.rig', "
            "'hil.scenarios'))))")
    res = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=60,
                         env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip() == "[]"


# ------------------------------------------------------------------------- real processes, real bus


class _Procs:
    """Processes of one test, all carrying one HIL_TEST_MARKER; whatever is left at the end is killed."""

    def __init__(self, tmp: Path) -> None:
        self.tmp = tmp
        self.marker = uuid.uuid4().hex
        self.env = {**os.environ, "HIL_TEST_MARKER": self.marker, "PYTHONPATH": str(ROOT)}
        self.procs: list[subprocess.Popen[bytes]] = []
        self.n = 0

    def start(self, name: str, *args: str, ecu_side: bool = False) -> subprocess.Popen[bytes]:
        """``hil ARGS...`` as its own process; ``ecu_side``: with the plant's modules unimportable."""
        self.n += 1
        out = open(self.tmp / f"{self.n:02d}-{name}.out", "wb")
        err = open(self.tmp / f"{self.n:02d}-{name}.err", "wb")
        cmd = [sys.executable, "-c", _ECU_SIDE] if ecu_side else [sys.executable, "-m", "hil.cli"]
        p = subprocess.Popen([*cmd, *args], cwd=ROOT, env=self.env, stdout=out, stderr=err)
        p.out_path, p.err_path = out.name, err.name  # type: ignore[attr-defined]
        out.close()
        err.close()
        self.procs.append(p)
        return p

    @staticmethod
    def stderr(p: subprocess.Popen[bytes]) -> str:
        return Path(p.err_path).read_text(errors="replace")  # type: ignore[attr-defined]

    def wait_for(self, p: subprocess.Popen[bytes], text: str, timeout: float = 20.0) -> None:
        end = time.monotonic() + timeout
        while text not in self.stderr(p):
            assert p.poll() is None, f"exited {p.returncode}: {self.stderr(p)}"
            assert time.monotonic() < end, f"no {text!r} within {timeout} s: {self.stderr(p)}"
            time.sleep(0.05)

    @staticmethod
    def stop(p: subprocess.Popen[bytes], timeout: float = 10.0) -> int:
        if p.poll() is None:
            p.send_signal(signal.SIGINT)
            try:
                p.wait(timeout)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(5)
        return p.returncode

    def cleanup(self) -> None:
        for p in reversed(self.procs):
            self.stop(p, 5.0)
        for pid in marked_pids(self.marker):
            if pid != os.getpid():
                try:
                    os.kill(pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass


@pytest.fixture(scope="module")
def rig(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[_Procs, str]]:
    """One `hil bus --port 0` for the module's real-time tests: (process helper, its channel)."""
    procs = _Procs(tmp_path_factory.mktemp("calibrate"))
    try:
        bus = procs.start("bus", "bus", "--port", "0")
        end = time.monotonic() + 20.0
        channel = ""
        while not channel:
            lines = Path(bus.out_path).read_text().splitlines()  # type: ignore[attr-defined]
            channel = lines[0].strip() if lines else ""
            assert bus.poll() is None, procs.stderr(bus)
            assert time.monotonic() < end, "hil bus printed no channel"
            time.sleep(0.05)
        assert channel.startswith("127.0.0.1:")
        yield procs, channel
    finally:
        procs.cleanup()
    assert marked_pids(procs.marker) == [], "a process outlived the tests"


def _bus(channel: str) -> list[str]:
    return ["--bus", "local", "-c", channel]


@pytest.fixture(scope="module")
def table(rig: tuple[_Procs, str]) -> dict:
    """`hil calibrate --channels 2` against `hil plant --scenario calibration --valves valve2,valve3`."""
    procs, ch = rig
    out = procs.tmp / "T.json"
    plant = procs.start("plant-cal", "plant", *_bus(ch), "--scenario", "calibration", "--valves",
                        ",".join(CHANNELS_VALVES), "--temperature", "20", "--duration", "60")
    try:
        t0 = time.monotonic()
        cal = procs.start("calibrate", "calibrate", *_bus(ch), "--channels", "2", "--out", str(out),
                          ecu_side=True)
        cal.wait(60)
        took = time.monotonic() - t0
        err = procs.stderr(cal)
        assert cal.returncode == 0, err
    finally:
        procs.stop(plant)
    doc = json.loads(out.read_text())
    doc["_stderr"], doc["_path"], doc["_took_s"] = err, out, took
    return doc


@pytest.mark.realtime
@pytest.mark.slow
def test_calibration_over_can_matches_eq21(table: dict) -> None:
    assert table["source"] == "hil calibrate over CAN"
    assert table["temperature_C"] == pytest.approx(20.0, abs=0.2)
    assert table["master_MPa"] == pytest.approx(4.0, abs=0.05)
    assert [c["channel"] for c in table["channels"]] == [1, 2]
    for name, entry in zip(CHANNELS_VALVES, table["channels"]):
        check_line(name, entry["slope_mA_per_MPa"], entry["offset_mA"])
        assert len(entry["points"]) >= 5 and entry["residual_MPa"] < 0.01
        assert all(entry["settled"])
    err = table["_stderr"]
    assert err.count("calibrate: point ") == 7  # one progress line per point
    assert "channel 1: i = " in err and "channel 2: i = " in err
    # the format `hil ecu --table` reads
    from hil.tables import load_table

    tables, desc = load_table(table["_path"])
    assert len(tables) == 2 and "calibrated at 20 degC" in desc


def _tracking(procs: _Procs, ch: str, name: str, *ecu_extra: str) -> list[float]:
    """`hil plant --scenario tracking` + `hil ecu --controller ol-lpd` + `hil record`; RMSE per channel."""
    from hil.analysis.candump import load_log
    from hil.analysis.report import demand_tracking

    log_path = procs.tmp / f"{name}.log"
    rec = procs.start(f"record-{name}", "record", *_bus(ch), "--out", str(log_path))
    plant = procs.start(f"plant-{name}", "plant", *_bus(ch), "--scenario", "tracking", "--valves",
                        ",".join(CHANNELS_VALVES), "--duration", "6")
    ecu = None
    try:
        end = time.monotonic() + 20.0
        while not log_path.exists():  # the recorder is on the bus
            assert rec.poll() is None, procs.stderr(rec)
            assert time.monotonic() < end, "the recorder did not start"
            time.sleep(0.05)
        procs.wait_for(plant, "Ctrl-C to stop")
        ecu = procs.start(f"ecu-{name}", "ecu", *_bus(ch), "--channels", "2", "--controller", "ol-lpd", *ecu_extra)
        plant.wait(40)  # the rig ends its scenario 6 s after the ECU's first status frame
        assert ended_well_but_for_timing(plant.returncode, procs.stderr(plant)), procs.stderr(plant)
        time.sleep(0.1)
    finally:
        if ecu is not None:
            procs.stop(ecu)
        procs.stop(plant)
        procs.stop(rec)
    if ecu_extra:
        assert "table: " + ecu_extra[-1] in procs.stderr(ecu)
    tracking = demand_tracking(load_log(log_path), 2)
    assert tracking is not None and tracking["span_s"] == pytest.approx(6.0, abs=0.05)
    rmse = [float(v) for v in tracking["rmse_MPa_by_channel"]]  # type: ignore[union-attr]
    # what the ECU said, for a failure's message: its state, faults, learnt zeros, E2E counts
    procs.last_ecu = "" if ecu is None else (  # type: ignore[attr-defined]
        procs.stderr(ecu)[-1500:] + Path(ecu.out_path).read_text(errors="replace")[-3000:])  # type: ignore[attr-defined]
    return rmse


@pytest.mark.realtime
@pytest.mark.slow
def test_ol_lpd_tracks_with_the_calibrated_table(rig: tuple[_Procs, str], table: dict) -> None:
    procs, ch = rig
    with_table = _tracking(procs, ch, "with-table", "--table", str(table["_path"]))
    ecu_said = procs.last_ecu  # type: ignore[attr-defined]
    nominal = _tracking(procs, ch, "nominal")
    print(f"ol-lpd RMSE per channel: with the table {with_table}, nominal table {nominal}")
    assert max(with_table) <= 0.03, (with_table, ecu_said)
    assert max(nominal) > 0.1, nominal  # the criterion can fail: the valve-1 table does not fit valves 2, 3


@pytest.mark.realtime
@pytest.mark.slow
def test_no_plant_is_an_error_and_writes_nothing(rig: tuple[_Procs, str]) -> None:
    procs, ch = rig
    out = procs.tmp / "none.json"
    cal = procs.start("calibrate-alone", "calibrate", *_bus(ch), "--channels", "2", "--out", str(out),
                      "--timeout", "1", ecu_side=True)
    assert cal.wait(30) == 2
    err = procs.stderr(cal)
    assert f"error: calibration aborted, nothing written to {out}: no valid PlantPressures within 1 s" in err
    assert not out.exists()


@pytest.mark.realtime
@pytest.mark.slow
def test_ctrl_c_mid_sweep_is_an_error_and_writes_nothing(rig: tuple[_Procs, str]) -> None:
    procs, ch = rig
    out = procs.tmp / "interrupted.json"
    plant = procs.start("plant-int", "plant", *_bus(ch), "--scenario", "calibration", "--valves", "valve1",
                        "--duration", "60")
    try:
        cal = procs.start("calibrate-int", "calibrate", *_bus(ch), "--channels", "1", "--out", str(out),
                          ecu_side=True)
        procs.wait_for(cal, "calibrate: point 1/7", timeout=30)
        cal.send_signal(signal.SIGINT)
        assert cal.wait(10) == 2
    finally:
        procs.stop(plant)
    err = procs.stderr(cal)
    # interrupted after point 1 was reported: at point 2, or later if this machine was slow to deliver the signal
    assert re.search(rf"error: calibration aborted, nothing written to {re.escape(str(out))}: interrupted at point "
                     r"[2-7] of 7", err), err
    assert not out.exists() and not list(procs.tmp.glob(".interrupted.json.*"))
