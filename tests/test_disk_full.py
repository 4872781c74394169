"""A full disk (README, the verdict table: "a full disk" is exit status 2): one line ``error: ...`` on stderr,
exit status 2, the log left readable (whole lines), and for `hil run` the summary written if at all possible.

The disk is a real one: a 200 kB tmpfs mounted under the test's temporary folder (root only; the tests skip
saying why where it cannot be mounted) and unmounted after the test. Every candump line of these runs is 49
bytes and 200 kB is not a multiple of 49, so a writer that stops where the disk ends leaves half a line.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
import time
import uuid
from collections.abc import Iterator
from pathlib import Path

import can
import pytest
from support import marked_pids, marker_env, reap

from hil.analysis.log import load_log
from hil.bus.local import Broker, LocalBus

ROOT = Path(__file__).resolve().parents[1]
SIZE = "200k"
LINE = re.compile(rb"\(\d+\.\d{6}\) vcan0 [0-9A-F]{3}#[0-9A-F]*( [RT])?\n")


@pytest.fixture
def small_disk(tmp_path: Path) -> Iterator[Path]:
    """A 200 kB tmpfs, mounted for the test and unmounted after it."""
    if os.geteuid() != 0:
        pytest.skip("mounting a small tmpfs needs root; run as root to test a full disk")
    mnt = tmp_path / "disk"
    mnt.mkdir()
    res = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={SIZE}", "tmpfs", str(mnt)], capture_output=True,
                         text=True)
    if res.returncode != 0:
        pytest.skip(f"cannot mount a {SIZE} tmpfs here (a container without CAP_SYS_ADMIN?): "
                    f"{res.stderr.strip() or res.returncode}")
    try:
        yield mnt
    finally:
        if subprocess.run(["umount", str(mnt)], capture_output=True).returncode != 0:
            subprocess.run(["umount", "-l", str(mnt)], capture_output=True)  # a straggler still has a file open


def _whole_lines(path: Path) -> int:
    """Lines in a log, asserting that every one is a whole candump -L line and the file ends with a newline."""
    raw = path.read_bytes()
    assert raw, f"{path} is empty"
    assert raw.endswith(b"\n"), f"{path} ends in a cut line: {raw[-60:]!r}"
    lines = raw.splitlines(keepends=True)
    bad = [ln for ln in lines if not LINE.fullmatch(ln)]
    assert not bad, bad[:3]
    assert not load_log(path, strict=False).truncated
    return len(lines)


def _only_error(stderr: str) -> str:
    # besides the line a recorder prints when it is on the bus ("recording ... -> FILE; Ctrl-C to stop")
    lines = [ln for ln in stderr.splitlines() if ln.strip() and not ln.startswith("recording ")]
    assert len(lines) == 1 and lines[0].startswith("error: ") and "Traceback" not in stderr, stderr[-3000:]
    return lines[0]


def _run_into(out: Path, *extra: str) -> subprocess.CompletedProcess[str]:
    marker = uuid.uuid4().hex
    try:
        return subprocess.run([sys.executable, "-m", "hil.cli", "run", "--duration", "3", "--out", str(out),
                               "--no-progress", *extra], cwd=ROOT, env=marker_env(marker), capture_output=True,
                              text=True, timeout=150)
    finally:
        for pid in marked_pids(marker):
            os.kill(pid, 9)


@pytest.mark.realtime
@pytest.mark.slow
def test_a_run_into_a_full_disk_is_one_error_line_exit_2_whole_lines_and_a_summary(small_disk: Path) -> None:
    """One run into the full disk: one `error:` line, exit 2, the log cut back to whole lines by the run's
    recorder, and summary.json written (status failed) into the space held back for it."""
    import json

    out = small_disk / "run"
    res = _run_into(out)
    assert res.returncode == 2, res.stderr[-3000:]
    line = _only_error(res.stderr)
    assert "No space left on device" in line and "summary" in line, line
    _whole_lines(out / "candump.log")
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "failed", summary["status"]  # not the "running" of the run's start
    assert any("No space left on device" in p for p in summary["problems"]), summary["problems"]
    assert not (out / ".hil-summary-reserve").exists()


@pytest.mark.parametrize("mode", [["--lockstep"], ["--lockstep", "--bus", "local"]], ids=["in-process", "processes"])
def test_a_lockstep_run_into_a_full_disk_is_the_same(small_disk: Path, mode: list[str]) -> None:
    """The same in simulated time: in one process the run stops at the failed write (it was a traceback, with
    summary.json left "running" and half a line at the end of the log), across processes the recorder cuts
    its log back."""
    import json

    out = small_disk / "run"
    res = _run_into(out, *mode)
    assert res.returncode == 2, res.stderr[-3000:]
    line = _only_error(res.stderr)
    assert "No space left on device" in line and "summary" in line, line
    _whole_lines(out / "candump.log")
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "failed", summary["status"]
    assert any("No space left on device" in p for p in summary["problems"]), summary["problems"]
    assert not (out / ".hil-summary-reserve").exists()


@pytest.mark.slow
def test_record_on_a_full_disk_cuts_the_log_back_to_whole_lines(small_disk: Path) -> None:
    log = small_disk / "rec.log"
    with Broker().start() as broker, LocalBus(broker.channel) as feed:
        rec = subprocess.Popen([sys.executable, "-m", "hil.cli", "record", "--bus", "local", "-c", broker.channel,
                                "--out", str(log)], cwd=ROOT, env=marker_env(uuid.uuid4().hex),
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        try:
            deadline = time.monotonic() + 30
            while len(broker.stats["clients"]) < 2 and time.monotonic() < deadline:
                time.sleep(0.05)
            assert len(broker.stats["clients"]) >= 2, "the recorder never joined the bus"
            msg = can.Message(arbitration_id=0x100, data=bytes(range(8)), is_extended_id=False)
            sent = 0
            while rec.poll() is None and time.monotonic() < deadline:  # until the disk is full and it gives up
                try:
                    feed.send(msg, timeout=0.01)
                    sent += 1
                except can.CanError:
                    time.sleep(0.001)
            _, err = rec.communicate(timeout=30)
        finally:
            reap(rec)
    assert rec.returncode == 2, err
    line = _only_error(err)
    kept = _whole_lines(log)
    assert sent * 49 > 200 * 1024, sent  # the feed did fill the disk
    assert "No space left on device" in line and f"keeps the first {kept} frames, whole lines" in line, line


def test_an_atomic_write_that_fills_the_disk_keeps_the_old_file(small_disk: Path) -> None:
    """`hil bench --json`, calibration tables, faults.json, soak.json: a write that fails on a full disk leaves
    the previous file whole (it was cut to what fitted) and no temporary file behind."""
    import errno

    from hil.files import write_text_atomic

    target = small_disk / "bench.json"
    target.write_text('{"old": true}\n')
    (small_disk / "filler").write_bytes(b"x" * 150_000)
    with pytest.raises(OSError) as err:
        write_text_atomic(target, "y" * 100_000)
    assert err.value.errno == errno.ENOSPC
    assert target.read_text() == '{"old": true}\n'
    assert sorted(p.name for p in small_disk.iterdir()) == ["bench.json", "filler"]
    write_text_atomic(target, '{"new": true}\n')  # room enough: replaced
    assert target.read_text() == '{"new": true}\n'


def test_run_lockstep_raises_a_failed_write_unless_asked_to_report_it(small_disk: Path) -> None:
    """`hil bench`, `hil faults` and the profilers call run_lockstep too: a full disk must not hand them a run
    that stopped short as a result (a bench reported 31.8x from a third of the run)."""
    import errno

    from hil.run.lockstep import run_lockstep
    from hil.scenarios import scenario

    with pytest.raises(OSError) as err:
        run_lockstep(scenario("tracking"), "smc-lpd", small_disk / "a", duration=3.0)
    assert err.value.errno == errno.ENOSPC
    _whole_lines(small_disk / "a" / "candump.log")
    (small_disk / "a" / "candump.log").unlink()
    info = run_lockstep(scenario("tracking"), "smc-lpd", small_disk / "b", duration=3.0, write_errors="report")
    assert info["timing"]["speedup"] is None and "No space left on device" in info["problems"][0]


def test_an_atomic_write_follows_links_keeps_the_mode_and_leaves_devices_be(tmp_path: Path) -> None:
    import stat

    from hil.files import write_text_atomic

    real = tmp_path / "table.json"
    real.write_text("old\n")
    real.chmod(0o600)
    link = tmp_path / "link.json"
    link.symlink_to(real)
    write_text_atomic(link, "new\n")
    assert link.is_symlink() and real.read_text() == "new\n"  # the link kept, the file it names replaced
    assert stat.S_IMODE(real.stat().st_mode) == 0o600
    fifo = tmp_path / "fifo"
    os.mkfifo(fifo)
    import threading

    got: list[str] = []
    reader = threading.Thread(target=lambda: got.append(fifo.read_text()))
    reader.start()
    write_text_atomic(fifo, "through\n")  # written into, not replaced by a regular file
    reader.join(5)
    assert got == ["through\n"] and stat.S_ISFIFO(fifo.stat().st_mode)
