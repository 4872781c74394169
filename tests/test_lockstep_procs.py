"""Lockstep across processes over the local bus: the in-process lockstep's frames exactly, whoever starts first;
a missing peer or a lost sync frame is an error, never a hang or a quiet log."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import can
import pytest
from support import FakeBus

from hil.errors import BusError
from hil.run.busstep import Link
from hil.wire import sync

ROOT = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "PYTHONPATH": str(ROOT)}


def hil(*args: str, timeout: float = 240) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "hil.cli", *args], cwd=ROOT, env=ENV, capture_output=True,
                          text=True, timeout=timeout)


def start(*args: str) -> subprocess.Popen[str]:
    return subprocess.Popen([sys.executable, "-m", "hil.cli", *args], cwd=ROOT, env=ENV, text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)


class Apart:
    """A `hil bus` of its own and the parts a test starts on it, as a user would in separate terminals; every
    process is killed when the block ends, whatever happened."""

    def __init__(self) -> None:
        self.procs: list[subprocess.Popen[str]] = []

    def __enter__(self) -> Apart:
        bus = self.start("bus")
        assert bus.stdout is not None
        self.channel = bus.stdout.readline().strip()
        self.common = ["--bus", "local", "-c", self.channel]
        return self

    def start(self, *args: str) -> subprocess.Popen[str]:
        p = start(*args)
        self.procs.append(p)
        return p

    def all_succeed(self) -> None:
        """Every part but the bus ends by itself with status 0."""
        for p in self.procs[1:]:
            p.wait(timeout=120)
            assert p.returncode == 0, p.stderr.read() if p.stderr else ""

    def __exit__(self, *exc: object) -> None:
        for p in self.procs:
            p.kill()
            p.wait()


@pytest.fixture(scope="module")
def reference(tmp_path_factory: pytest.TempPathFactory) -> bytes:
    out = tmp_path_factory.mktemp("inproc")
    res = hil("run", "--lockstep", "--duration", "1.5", "--out", str(out), "--no-progress")
    assert res.returncode == 0, res.stderr
    return (out / "candump.log").read_bytes()


def payloads(log: bytes) -> list[tuple[str, str]]:
    return [tuple(line.split()[2].split("#")) for line in log.decode().splitlines()]  # type: ignore[misc]


def test_hil_run_lockstep_over_the_local_bus_gives_the_in_process_frames(tmp_path: Path, reference: bytes) -> None:
    res = hil("run", "--lockstep", "--bus", "local", "--duration", "1.5", "--out", str(tmp_path), "--no-progress")
    assert res.returncode == 0, res.stderr
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["timing"]["processes"] is True
    pids = summary["pids"]
    assert len({pids["plant"], pids["ecu"], pids["recorder"], pids["runner"]}) == 4  # four processes
    log = (tmp_path / "candump.log").read_bytes()
    assert payloads(log) == payloads(reference)  # the frames, byte for byte
    assert log == reference  # and the simulated timestamps
    print(f"cross-process lockstep, local bus: {summary['timing']['speedup']}x real time")


@pytest.mark.parametrize("order", [("ecu", "plant"), ("plant", "ecu")])
def test_parts_launched_apart_in_either_order_give_the_same_log(tmp_path: Path, reference: bytes,
                                                               order: tuple[str, str]) -> None:
    log = tmp_path / "log.txt"
    with Apart() as rig:
        rig.start("record", "--lockstep", *rig.common, "--out", str(log))
        time.sleep(1.0)  # the recorder must be on the bus before the rig starts
        cmds = {"plant": ["plant", "--lockstep", "--wait-recorder", *rig.common, "--duration", "1.5"],
                "ecu": ["ecu", "--lockstep", *rig.common, "--channels", "3"]}
        rig.start(*cmds[order[0]])
        time.sleep(1.5)  # the first one waits for the other
        rig.start(*cmds[order[1]])
        rig.all_succeed()
    assert log.read_bytes() == reference


def test_a_rig_without_an_ecu_says_so_after_the_timeout(tmp_path: Path) -> None:
    with Apart() as rig:
        t0 = time.monotonic()
        res = hil("plant", "--lockstep", *rig.common, "--duration", "1", "--sync-timeout", "1.5")
        assert time.monotonic() - t0 < 30
    assert res.returncode == 2
    assert "no ECU answered the rig's hello within 1.5 s" in res.stderr, res.stderr
    assert "Traceback" not in res.stderr


@pytest.mark.parametrize("bad", ["abc", "nan", "-1", "0"])
def test_a_bad_sync_timeout_is_one_line(bad: str) -> None:
    res = hil("ecu", "--lockstep", "--bus", "local", "-c", "127.0.0.1:1", "--sync-timeout", bad)
    assert res.returncode == 2 and "Traceback" not in res.stderr
    assert "--sync-timeout" in res.stderr


def test_lockstep_with_faults_over_a_bus_is_refused_with_the_way_out(tmp_path: Path) -> None:
    faults = tmp_path / "f.toml"
    faults.write_text('[[fault]]\nkind = "drop"\nmessage = "PlantPressures"\nat = 0.5\nduration = 0.1\n')
    res = hil("run", "--lockstep", "--bus", "local", "--faults", str(faults), "--duration", "1", "--out",
              str(tmp_path / "o"), "--no-progress")
    assert res.returncode != 0 and "Traceback" not in res.stderr
    assert "in-process lockstep" in res.stderr + res.stdout


# --------------------------------------------------------------------------- the protocol, without processes


_Wire = FakeBus  # the frames given are what the link reads, in order


def _tick(k: int, flags: int = 0) -> can.Message:
    return can.Message(arbitration_id=sync.TICK_ID, data=sync.encode(k, flags), is_extended_id=False)


def test_frames_are_stamped_with_the_tick_they_belong_to_and_lost_syncs_counted() -> None:
    data = can.Message(arbitration_id=0x100, data=bytes(8), is_extended_id=False, timestamp=123.0)
    wire = _Wire([_tick(0, sync.HELLO), data, _tick(0), can.Message(arbitration_id=0x100, data=bytes(8)),
                  _tick(3)])
    with wire:
        link = Link(wire, 0.001, timeout=0.5)
        link.pump(lambda: link.tick_done >= 3, "tick 3")
        assert link.hello
        stamps = [m.timestamp for m in link.queue]
        assert stamps == [0.0, 0.001]  # before tick 0's sync: tick 0; after it: tick 1
        assert link.sync_gaps == 2  # ticks 1 and 2 never came


def test_a_peer_that_never_answers_is_a_bus_error_not_a_hang() -> None:
    with _Wire([]) as wire:
        link = Link(wire, 0.001, timeout=0.3)
        t0 = time.monotonic()
        with pytest.raises(BusError, match="did not come within 0.3 s"):
            link.pump(lambda: link.step_done >= 0, "the ECU's step 0")
        assert time.monotonic() - t0 < 5


@pytest.mark.parametrize("payload", [bytes(7), bytes([0, 0, 0, 0, 0, 1, 0, 0]), bytes([0, 0, 0, 0, 0x80, 0, 0, 0])])
def test_a_malformed_sync_frame_stops_the_run_with_what_is_wrong(payload: bytes) -> None:
    with pytest.raises(BusError, match="sync frame"):
        sync.decode(sync.TICK_ID, payload)


def _link(frames: list[can.Message], role: str, fingerprint: int | None = None) -> tuple[Link, _Wire]:
    wire = _Wire(frames)
    return Link(wire, 0.001, timeout=0.5, every=10, role=role, fingerprint=fingerprint), wire


def _step(j: int) -> can.Message:
    return can.Message(arbitration_id=sync.STEP_ID, data=sync.encode(j), is_extended_id=False)


def test_a_second_rig_or_ecu_on_the_bus_stops_the_run() -> None:
    link, wire = _link([_tick(0), _tick(1), _tick(1)], "recorder")
    with wire, pytest.raises(BusError, match="a second rig on this bus"):
        link.pump(lambda: False, "never")
    link, wire = _link([_step(0), _step(0)], "recorder")
    with wire, pytest.raises(BusError, match="a second ECU on this bus"):
        link.pump(lambda: False, "never")


@pytest.mark.parametrize(("role", "frame", "says"), [
    ("ecu", _tick(0xFFFFFFFF), "LockstepTick 4294967295 cannot have been sent yet"),
    ("rig", _step(0x7FFFFFFF), "LockstepStep 2147483647 cannot have been sent yet"),
    ("rig", can.Message(arbitration_id=sync.RECORDED_ID, data=sync.encode(0x7FFFFFFF), is_extended_id=False),
     "LockstepRecorded 2147483647 cannot have been sent yet"),
])
def test_a_sync_index_from_the_future_is_forged_and_refused(role: str, frame: can.Message, says: str) -> None:
    link, wire = _link([frame], role)
    with wire, pytest.raises(BusError, match=says):
        link.pump(lambda: False, "never")


def test_a_rig_with_another_dbc_is_refused_at_its_hello() -> None:
    hello = can.Message(arbitration_id=sync.TICK_ID, data=sync.encode(0, sync.HELLO, 0xABCDEF), is_extended_id=False)
    link, wire = _link([hello], "ecu", fingerprint=0x123456)
    with wire, pytest.raises(BusError, match="the rig's DBC is not this ecu's .fingerprint abcdef, ours 123456"):
        link.pump(lambda: link.hello, "hello")
    link, wire = _link([hello], "ecu", fingerprint=0xABCDEF)
    with wire:
        link.pump(lambda: link.hello, "hello")


def test_rig_and_ecu_with_different_dbcs_fail_at_once(tmp_path: Path) -> None:
    with Apart() as rig:
        common = [*rig.common, "--sync-timeout", "5"]
        ecu = rig.start("ecu", "--lockstep", *common, "--channels", "3")
        plant = rig.start("plant", "--lockstep", *common, "--dbc", "fd", "--duration", "1")
        _, err = ecu.communicate(timeout=60)
        plant.communicate(timeout=60)
    assert ecu.returncode == 2 and "the rig's DBC is not this ecu's" in err, err
    assert plant.returncode != 0


def test_a_run_shorter_than_one_tick_is_refused() -> None:
    from hil.errors import ConfigError
    from hil.run.busstep import plant_lockstep

    link, wire = _link([], "rig")
    with wire, pytest.raises(ConfigError, match="at least one tick"):
        plant_lockstep(link, lambda k, t: None, 0, 10)


def test_a_rig_that_waits_for_the_recorder_waits_even_when_it_comes_last(tmp_path: Path, reference: bytes) -> None:
    log = tmp_path / "late.log"
    with Apart() as rig:
        rig.start("plant", "--lockstep", "--wait-recorder", *rig.common, "--duration", "1.5")
        rig.start("ecu", "--lockstep", *rig.common, "--channels", "3")
        time.sleep(2.0)  # rig and ECU up; nothing may have started without the recorder
        rig.start("record", "--lockstep", *rig.common, "--out", str(log))
        rig.all_succeed()
    assert log.read_bytes() == reference  # the ECU's step-0 frames included


def test_a_recorder_hello_carries_its_dbc_and_a_waiting_rig_checks_it() -> None:
    hello = can.Message(arbitration_id=sync.RECORDED_ID, data=sync.encode(0, sync.HELLO, 0x111111),
                        is_extended_id=False)
    link, wire = _link([hello], "rig", fingerprint=0x222222)
    with wire, pytest.raises(BusError, match="the recorder's DBC is not the rig's"):
        link.pump(lambda: link.recorder_hello, "recorder")
    link, wire = _link([hello], "ecu", fingerprint=0x222222)  # the ECU does not care about recorders
    with wire:
        assert not link.pump(lambda: False, "", 0.2, soft=True) and not link.hello
