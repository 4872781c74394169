"""The vcan tier: SocketCAN for real, with can-utils as the independent witness and the kernel as fault injector.

Every test here is marked ``vcan``: it runs natively where vcan0 and vcan1 exist (or can be created), else in
a user-mode Linux guest (``tests/vcan_tier.py``), else skips with the reason. Inside the guest every system
call traps, so a real-time loop runs at a fraction of its rate: the tests that assert on exact frames use
lockstep runs across processes; the real-time ones assert only what does not depend on the pace (the same
frames seen by two recorders, counts of injected errors, counted losses).
"""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from collections import Counter
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import can
import pytest

from hil.wire import sync

pytestmark = pytest.mark.vcan

ROOT = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "PYTHONPATH": str(ROOT), "HIL_NO_FIFO": "1"}
MARKER_ID = 0x7FE  #: the tests' own readiness frame, taken out before any comparison
LINE = re.compile(r"^\((\d+\.\d+)\) (\S+) ([0-9A-Fa-f]+)#(#?)([0-9A-Fa-f]*)")


def hil(*args: str, timeout: float = 300, check: bool = True) -> subprocess.CompletedProcess[str]:
    res = subprocess.run([sys.executable, "-m", "hil.cli", *args], cwd=ROOT, env=ENV, capture_output=True,
                         text=True, timeout=timeout)
    if check:
        assert res.returncode in (0, 1), f"hil {' '.join(args)} -> {res.returncode}\n{res.stderr[-3000:]}"
    return res


def start(*args: str) -> subprocess.Popen[str]:
    return subprocess.Popen([sys.executable, "-m", "hil.cli", *args], cwd=ROOT, env=ENV, text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)


def _missing(why: str) -> None:
    """In the guest or where the tier is required, a missing tool is a failure; on a user's host, a skip."""
    if os.environ.get("HIL_IN_GUEST") == "1" or os.environ.get("HIL_VCAN_REQUIRED") == "1":
        pytest.fail(why)
    pytest.skip(why)


def need(tool: str) -> str:
    path = shutil.which(tool)
    if path is None:
        _missing(f"{tool} (can-utils) is not installed: apt-get install can-utils")
    assert path is not None
    return path


def frames(path: Path, drop: frozenset[int] = frozenset()) -> list[tuple[int, str]]:
    """(ID, payload hex) of every frame of a candump -L log, in order, without the IDs in ``drop``."""
    out = []
    for line in path.read_text().splitlines():
        m = LINE.match(line)
        assert m, f"{path}: not a candump -L line: {line!r}"
        fid = int(m.group(3), 16)
        if fid in drop or fid == MARKER_ID:
            continue
        payload = m.group(5)[1:] if m.group(4) else m.group(5)  # FD: "##<flags><data>"
        out.append((fid, payload.upper()))
    return out


def receivers(iface: str) -> int:
    """Raw CAN sockets bound to ``iface`` with the catch-all filter (the kernel's receive list)."""
    text = Path("/proc/net/can/rcvlist_all").read_text()
    return sum(1 for line in text.splitlines() if line.split()[:1] == [iface])


def wait_receivers(iface: str, n: int, timeout: float = 60.0) -> None:
    deadline = time.monotonic() + timeout
    while receivers(iface) < n:
        assert time.monotonic() < deadline, f"{n} receiver(s) on {iface} never came up"
        time.sleep(0.05)


@contextmanager
def candump(path: Path, iface: str = "vcan0", *extra: str) -> Iterator[subprocess.Popen[bytes]]:
    """can-utils' candump -L recording ``iface`` into ``path`` while the block runs."""
    before = receivers(iface)
    with open(path, "wb") as out:
        proc = subprocess.Popen([need("candump"), "-L", *extra, iface], stdout=out, stderr=subprocess.PIPE)
        try:
            wait_receivers(iface, before + 1)
            yield proc
        finally:
            time.sleep(0.3)  # frames still in the socket queue
            proc.send_signal(signal.SIGINT)
            proc.wait(timeout=10)


@pytest.fixture()
def gateway() -> Iterator[list[str]]:
    """A clean kernel gateway; the rules added are flushed afterwards."""
    tool = need("cangw")
    res = subprocess.run([tool, "-F"], capture_output=True, text=True)
    if res.returncode != 0:
        _missing(f"cangw -F failed ({res.stderr.strip()}): the kernel lacks can-gw (modprobe can-gw)")
    rules: list[str] = []
    yield rules
    subprocess.run([tool, "-F"], capture_output=True)


def cangw(*args: str) -> str:
    res = subprocess.run(["cangw", *args], capture_output=True, text=True)
    # can-utils' cangw -L ends with a non-zero status even when it listed the rules
    assert res.returncode == 0 or args == ("-L",), f"cangw {' '.join(args)}: {res.stderr}"
    return res.stdout


def handled(rules: str, needle: str) -> int:
    for line in rules.splitlines():
        if needle in line:
            m = re.search(r"# (\d+) handled", line)
            assert m, line
            return int(m.group(1))
    raise AssertionError(f"no rule with {needle!r} in:\n{rules}")


# ---------------------------------------------------------------------------------------------------- tests


def test_socketcan_delivers_every_frame_in_order_with_kernel_timestamps() -> None:
    with can.Bus(interface="socketcan", channel="vcan0") as a, \
            can.Bus(interface="socketcan", channel="vcan0", receive_own_messages=True) as b:
        t0 = time.time()
        for i in range(200):
            a.send(can.Message(arbitration_id=0x123, data=i.to_bytes(2, "little"), is_extended_id=False))
        got = [b.recv(5.0) for _ in range(200)]
        assert all(m is not None for m in got)
        assert [int.from_bytes(m.data, "little") for m in got if m] == list(range(200))
        stamps = [m.timestamp for m in got if m]
        assert stamps == sorted(stamps) and t0 - 1 < stamps[0] and stamps[-1] < time.time() + 1
        assert a.recv(0.2) is None  # a socket does not hear itself by default
        b.send(can.Message(arbitration_id=0x124, data=b"\x01", is_extended_id=False))
        own = b.recv(2.0)
        assert own is not None and own.arbitration_id == 0x124 and not own.is_rx  # ... unless it asks


def _in_process(tmp: Path, duration: str) -> Path:
    hil("run", "--lockstep", "--duration", duration, "--out", str(tmp / "inproc"), "--no-progress")
    return tmp / "inproc" / "candump.log"


def test_lockstep_across_processes_over_vcan_is_the_in_process_lockstep(tmp_path: Path) -> None:
    ref = _in_process(tmp_path, "1.5")
    res = hil("run", "--lockstep", "-i", "socketcan", "-c", "vcan0", "--duration", "1.5",
              "--out", str(tmp_path / "vcan"), "--no-progress")
    summary = json.loads((tmp_path / "vcan" / "summary.json").read_text())
    assert summary["status"] == "ok", (summary["problems"], res.stderr[-2000:])
    assert summary["bus"]["interface"] == "socketcan"
    assert (tmp_path / "vcan" / "candump.log").read_bytes() == ref.read_bytes()
    print(f"cross-process lockstep over vcan0: {summary['timing']['speedup']}x real time "
          f"({summary['timing']['wall_s']} s for 1.5 s)")


def test_a_can_fd_run_over_vcan_is_the_in_process_fd_run(tmp_path: Path) -> None:
    from hil.analysis.candump import load_log

    hil("run", "--lockstep", "--dbc", "fd", "--duration", "1", "--out", str(tmp_path / "inproc"), "--no-progress")
    witness = tmp_path / "witness.log"
    with candump(witness):
        res = hil("run", "--lockstep", "--dbc", "fd", "-i", "socketcan", "-c", "vcan0", "--duration", "1",
                  "--out", str(tmp_path / "vcan"), "--no-progress")
    summary = json.loads((tmp_path / "vcan" / "summary.json").read_text())
    assert summary["status"] == "ok", (summary["problems"], res.stderr[-2000:])
    assert summary["bus"].get("fd") is True  # opened with python-can's fd=True, from the DBC
    ours = (tmp_path / "vcan" / "candump.log").read_bytes()
    assert ours == (tmp_path / "inproc" / "candump.log").read_bytes()
    fd_lines = [ln for ln in witness.read_text().splitlines() if " 100##" in ln]
    # 1.3 s of node time: the tracking scenario's 0.3 s standstill, then 1 s
    assert len(fd_lines) == 1300 and all(len(ln.split("##")[1]) == 1 + 24 for ln in fd_lines)  # flags + 12 bytes
    assert frames(witness, drop=sync.SYNC_IDS) == frames(tmp_path / "vcan" / "candump.log")
    log = load_log(tmp_path / "vcan" / "candump.log", "fd")
    assert len(log.messages("PlantPressures")) == 1300 and len(log.crc_failures) == 0


def test_can_utils_witness_of_a_lockstep_run_agrees_frame_for_frame(tmp_path: Path) -> None:
    from hil.analysis.assertions import assert_no_error_frames, assert_no_unknown_ids, assert_signal_in_band
    from hil.analysis.candump import load_log

    witness = tmp_path / "witness.log"
    with candump(witness):
        hil("run", "--lockstep", "-i", "socketcan", "-c", "vcan0", "--duration", "1.5",
            "--out", str(tmp_path / "run"), "--no-progress")
    ours = frames(tmp_path / "run" / "candump.log")
    theirs = frames(witness, drop=sync.SYNC_IDS)
    assert len(ours) > 2000
    assert theirs == ours  # same frames, same payloads, same order
    ticks = Counter(fid for fid, _ in frames(witness) if fid in sync.SYNC_IDS)
    # 1.8 s of node time: the 0.3 s standstill, then 1.5 s
    assert ticks[sync.TICK_ID] >= 1800 and ticks[sync.STEP_ID] == 180 and ticks[sync.RECORDED_ID] >= 180
    # the project's assertions on can-utils' own log
    log = load_log(witness)
    assert_no_unknown_ids(log, allow=sync.SYNC_IDS)
    assert_no_error_frames(log)
    assert len(log.crc_failures) == 0 and len(log.undecodable) == 0
    # MPa, as the DBC has it; at the standstill a sensor's negative offset reads a little below zero
    assert_signal_in_band(log, "MasterPressure", -0.05, 12.0)


def test_can_utils_witness_of_a_realtime_run_sees_what_the_recorder_wrote(tmp_path: Path) -> None:
    witness = tmp_path / "witness.log"
    with candump(witness):
        res = hil("run", "-i", "socketcan", "-c", "vcan0", "--duration", "2", "--out", str(tmp_path / "run"),
                  "--no-progress", check=False)
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert summary["status"] in ("ok", "degraded", "failed"), res.stderr  # the pace is the host's business
    drops = summary["controllers"]["smc-lpd"].get("kernel_drops") or summary.get("recorder_kernel_drops")
    ours = frames(tmp_path / "run" / "candump.log")
    theirs = frames(witness)
    assert len(ours) > 500
    assert abs(len(theirs) - len(ours)) <= 0.001 * len(theirs), (len(theirs), len(ours), drops)
    for fid in {f for f, _ in theirs}:
        assert [p for f, p in ours if f == fid] == [p for f, p in theirs if f == fid], hex(fid)


def test_frames_cansend_corrupts_are_counted_by_the_ecus_e2e_receiver(tmp_path: Path) -> None:
    from hil.wire.codec import Codec, load_database
    from hil.wire.e2e_receiver import E2EReceiver

    codec = Codec(load_database())
    fid = codec.frame_id("PlantPressures")
    sig = {"MasterPressure": 2e6, **{f"WheelPressure{i}": 1e6 for i in range(1, 5)}}
    sent: list[bytes] = []
    for counter in (0, 1, 2, 3, 3, 4, 6, 7, 14, 0, 1):  # a repeat, one lost, a jump
        sent.append(codec.encode_si("PlantPressures", sig, counter))
    bad = [bytearray(sent[2]), bytearray(sent[5]), bytearray(sent[8])]
    for b in bad:
        b[7] ^= 0x5A  # the CRC byte
    frames_out = sent[:3] + [bytes(bad[0])] + sent[3:6] + [bytes(bad[1]), bytes(bad[2])] + sent[6:]
    expected = E2EReceiver(fid)
    for data in frames_out:
        expected.check(data)
    want = expected.summary()["counts"]
    assert want["ERROR"] == 3 and want["REPEATED"] == 1 and want["OKSOMELOST"] >= 1
    before = receivers("vcan0")
    ecu = start("ecu", "-i", "socketcan", "-c", "vcan0", "--channels", "1", "--duration", "4", "--no-fifo")
    try:
        wait_receivers("vcan0", before + 1)
        time.sleep(0.5)
        script = "; ".join(f"cansend vcan0 {fid:03X}#{d.hex().upper()}" for d in frames_out)
        subprocess.run(["sh", "-c", script], check=True, timeout=120)
        out, err = ecu.communicate(timeout=120)
    finally:
        ecu.kill()
    stats = json.loads(out)
    got = stats["e2e"]["PlantPressures"]["counts"]
    for status in ("OK", "REPEATED", "OKSOMELOST", "WRONGSEQUENCE", "ERROR"):
        assert got[status] == want[status], (status, got, want, err[-1000:])
    assert stats["node"]["rx_crc_errors"] == 3


def test_soak_over_vcan_loses_nothing_counted_from_can_utils_side(tmp_path: Path) -> None:
    from hil.run.sequence import SequenceChecker
    from hil.wire.codec import Codec, load_database

    witness = tmp_path / "witness.log"
    with candump(witness, "vcan0", "-d"):
        hil("soak", "--duration", "3", "--out", str(tmp_path / "soak"), "--no-progress")
    report = json.loads((tmp_path / "soak" / "soak.json").read_text())
    assert report["bus"]["interface"] == "socketcan", report["bus"]
    checker = SequenceChecker(Codec(load_database()))
    for line in witness.read_text().splitlines():
        assert "DROPCOUNT" not in line, line  # candump -d: the witness itself lost frames
        m = LINE.match(line)
        assert m, line
        checker.on_message_received(can.Message(arbitration_id=int(m.group(3), 16),
                                                data=bytes.fromhex(m.group(5)), is_extended_id=False))
    theirs = checker.result()
    ours = report["sequence"]
    for role in ("plant", "ecu"):
        assert theirs[role]["sequence_frames"] > 100
        for k in ("sequence_frames", "lost", "duplicated", "reordered", "dbc_frames_lost", "dbc_frames_extra"):
            assert theirs[role][k] == ours[role][k], (role, k, theirs[role], ours[role])
        assert theirs[role]["lost"] == 0 and theirs[role]["dbc_frames_lost"] == 0
    assert report["recorder_kernel_drops"] == 0
    print(f"vcan soak 3 s: plant {theirs['plant']['sequence_frames']} / ecu {theirs['ecu']['sequence_frames']} "
          "sequence frames, 0 lost, both sides")


def test_a_receive_queue_overrun_is_counted_not_silent(tmp_path: Path) -> None:
    log = tmp_path / "flood.log"
    before = receivers("vcan0")
    rec = start("record", "-i", "socketcan", "-c", "vcan0", "--out", str(log))
    n = 5000
    try:
        wait_receivers("vcan0", before + 1)
        rec.send_signal(signal.SIGSTOP)  # a reader that stalls while a flood comes in
        subprocess.run([need("cangen"), "vcan0", "-g", "0", "-n", str(n), "-I", "123", "-L", "8", "-D", "i"],
                       check=True, timeout=300)
        rec.send_signal(signal.SIGCONT)
        time.sleep(2.0)
        rec.send_signal(signal.SIGINT)
        _, err = rec.communicate(timeout=60)
    finally:
        rec.kill()
    m = re.search(r"the kernel dropped (\d+) frame", err)
    assert rec.returncode == 1 and m, err
    written = len(frames(log))
    assert int(m.group(1)) > 0 and written + int(m.group(1)) == n, (written, m.group(1))


def _gateway_run(tmp: Path, duration: str, during: object = None, ecu_rc: int = 0, plant_rc: int = 0
                 ) -> tuple[Path, dict[str, object]]:
    """A lockstep run with the rig on vcan0 and the ECU on vcan1; the recorder on ``vcan0`` (the rig's side)."""
    log = tmp / "rig_side.log"
    before = receivers("vcan0")
    rec = start("record", "--lockstep", "-i", "socketcan", "-c", "vcan0", "--out", str(log))
    wait_receivers("vcan0", before + 1)
    ecu = start("ecu", "--lockstep", "-i", "socketcan", "-c", "vcan1", "--channels", "3")
    plant = start("plant", "--lockstep", "--wait-recorder", "-i", "socketcan", "-c", "vcan0",
                  "--duration", duration)
    try:
        if callable(during):
            during()
        p_out, p_err = plant.communicate(timeout=600)
        e_out, e_err = ecu.communicate(timeout=60)
        _, r_err = rec.communicate(timeout=60)
    finally:
        for p in (plant, ecu, rec):
            p.kill()
    assert plant.returncode == plant_rc and ecu.returncode == ecu_rc and rec.returncode == 0, (p_err, e_err, r_err)
    return log, {"plant": json.loads(p_out), "ecu": json.loads(e_out), "ecu_stderr": e_err, "plant_stderr": p_err}


def test_payload_bits_flipped_by_the_kernel_gateway_fail_the_crc_one_for_one(tmp_path: Path,
                                                                          gateway: list[str]) -> None:
    # PlantPressures (0x100) reaches the ECU with bit 0 of byte 1 flipped; everything else passes unchanged
    cangw("-A", "-s", "vcan0", "-d", "vcan1", "-e", "-f", "100:7FF", "-m", "XOR:D:0.0.0001000000000000")
    cangw("-A", "-s", "vcan0", "-d", "vcan1", "-e", "-f", "100~7FF")
    cangw("-A", "-s", "vcan1", "-d", "vcan0", "-e")
    _, reports = _gateway_run(tmp_path, "1", ecu_rc=1)  # 1: it never received a valid sensor frame, and says so
    assert "never received a valid PlantPressures" in str(reports["ecu_stderr"])
    flipped = handled(cangw("-L"), "XOR:D")
    ecu = reports["ecu"]
    assert flipped == 1300  # every PlantPressures frame of the run (0.3 s standstill + 1 s), one per plant tick
    # the ECU's last step (tick (steps - 1) * 10) holds the frames of the ticks before it; the last ten
    # frames of the run come after the ECU's last look, as in the in-process lockstep
    seen = (int(ecu["steps"]) - 1) * 10  # type: ignore[call-overload]
    assert seen == 1290
    assert ecu["node"]["rx_crc_errors"] == seen  # type: ignore[index]
    counts = ecu["e2e"]  # type: ignore[index]
    assert counts["PlantPressures"]["counts"]["ERROR"] == seen
    for name, block in counts.items():
        if name != "PlantPressures":
            assert block["counts"]["ERROR"] == 0, name
    # never a valid sensor frame: the receiver never passes one, the ECU never leaves init (0 mA throughout)
    assert counts["PlantPressures"]["state"] != "VALID"
    assert ecu["safety"]["state"] == 0  # type: ignore[index]  # STATE_INIT


def test_a_route_removed_from_the_gateway_is_command_loss_and_de_energises_in_time(tmp_path: Path,
                                                                                  gateway: list[str]) -> None:
    from hil.analysis.candump import load_log

    cangw("-A", "-s", "vcan0", "-d", "vcan1", "-e")
    cangw("-A", "-s", "vcan1", "-d", "vcan0", "-e", "-f", "200:7FF")  # ValveCommandA
    cangw("-A", "-s", "vcan1", "-d", "vcan0", "-e", "-f", "200~7FF")  # the rest, sync frames included

    def remove_after_a_while() -> None:
        deadline = time.monotonic() + 300
        while handled(cangw("-L"), "-f 200:7FF") < 100:  # one second of simulated time
            assert time.monotonic() < deadline
            time.sleep(0.02)
        cangw("-D", "-s", "vcan1", "-d", "vcan0", "-e", "-f", "200:7FF")

    # 1: the rig says its valves were de-energised for a command timeout (what the route's removal is for)
    log_path, reports = _gateway_run(tmp_path, "3", remove_after_a_while, plant_rc=1)
    assert "problem: the rig de-energised valves " in str(reports["plant_stderr"])
    log = load_log(log_path)
    cmd_t = log.messages("ValveCommandA")
    assert 100 <= len(cmd_t) < 290, len(cmd_t)
    last = float(cmd_t[-1])
    t_status, flags = log.series("PlantStatusA.CommandTimeout1")
    _, off = log.series("PlantStatusA.Deenergised1")
    after = [(float(t), int(c), int(d)) for t, c, d in zip(t_status, flags, off) if t > last]
    first = next(t for t, c, d in after if c and d)
    # 30 ms without a command: the plant de-energises on the next tick and says so at once
    assert last + 0.030 < first <= last + 0.032 + 1e-9, (last, first)
    assert all(c and d for t, c, d in after if t >= first)
    assert reports["plant"]["safety"]["timeouts"] >= 2  # type: ignore[index]  # channels 1 and 2
