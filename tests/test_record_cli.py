"""`hil record` on its own: one recorder per log file, a lockstep recorder on a real-time bus, the longest gap.

Both failures were found by a hostile tester: two recorders on one --out each said they had recorded, while the
file held NUL bytes and frames out of order; a lockstep recorder on a real-time bus wrote 80 099 frames, all at
time 0, and never said why."""

from __future__ import annotations

import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import can
import pytest

from hil.bus.local import INTERFACE, Broker

ROOT = Path(__file__).resolve().parent.parent
ENV = {**os.environ, "PYTHONPATH": str(ROOT)}


def _record(broker: Broker, *args: str) -> subprocess.Popen[str]:
    return subprocess.Popen([sys.executable, "-m", "hil.cli", "record", "--bus", "local", "-c",
                             f"127.0.0.1:{broker.port}", *args], cwd=ROOT, env=ENV, stderr=subprocess.PIPE,
                            stdout=subprocess.DEVNULL, text=True)


def _sender(broker: Broker, stop: threading.Event, hz: float = 200.0) -> threading.Thread:
    def run() -> None:
        with can.Bus(interface=INTERFACE, channel=f"127.0.0.1:{broker.port}") as bus:
            k = 0
            while not stop.is_set():
                bus.send(can.Message(arbitration_id=0x100, data=bytes([k & 0xFF] * 8), is_extended_id=False))
                k += 1
                time.sleep(1.0 / hz)
    th = threading.Thread(target=run, daemon=True)
    th.start()
    return th


@pytest.mark.realtime
def test_a_second_recorder_on_the_same_log_is_refused_and_the_first_keeps_its_log(tmp_path: Path) -> None:
    out = tmp_path / "run.log"
    stop = threading.Event()
    with Broker().start() as broker:
        first = _record(broker, "--out", str(out))
        assert first.stderr is not None and first.stderr.readline().startswith("recording ")
        sender = _sender(broker, stop)
        time.sleep(0.5)
        second = _record(broker, "--out", str(out))
        _, err = second.communicate(timeout=30)
        assert second.returncode == 2 and err.strip() == (f"error: --out {out}: another recorder is writing this "
                                                          "log now; give this one another file"), err
        time.sleep(0.3)
        first.send_signal(2)
        _, err1 = first.communicate(timeout=30)
        stop.set()
        sender.join(5)
    assert first.returncode == 0, err1
    frames = int(err1.split(" frames received")[0].split()[-1])
    lines = out.read_text().splitlines()
    assert frames > 100 and len(lines) == frames and "\0" not in "".join(lines)  # the first's log, whole
    times = [float(ln.split(")")[0].strip("(")) for ln in lines]
    assert times == sorted(times)


@pytest.mark.realtime
def test_a_lockstep_recorder_on_a_real_time_bus_says_so(tmp_path: Path) -> None:
    out = tmp_path / "ls.log"
    stop = threading.Event()
    with Broker().start() as broker:
        rec = _record(broker, "--lockstep", "--out", str(out))
        sender = _sender(broker, stop)
        try:
            _, err = rec.communicate(timeout=60)
        finally:
            stop.set()
            sender.join(5)
    assert rec.returncode == 2, err
    last = err.strip().splitlines()[-1]
    assert last.startswith("error: lockstep: ") and "but no lockstep sync frame: this bus runs in real time" in last
    assert "record it without --lockstep" in last and "Traceback" not in err


def test_the_longest_gap_of_the_recorded_frames() -> None:
    from hil.cli.record import _Gaps

    g = _Gaps()
    for t in (10.0, 10.001, 10.002, 14.09, 14.091, 14.5):
        g.on_message_received(can.Message(timestamp=t))
    assert g.longest == pytest.approx(4.088) and g.after == 10.002


def test_only_a_regular_log_file_is_locked(tmp_path: Path) -> None:
    # a FIFO opened read-write would not wait for its reader (frames lost into the pipe, exit 0: review), and a
    # lock on a device (/dev/null) would refuse every second user of it
    from hil.cli.record import _open_log
    from hil.errors import ConfigError

    fifo = tmp_path / "f.fifo"
    os.mkfifo(fifo)
    got: list[bytes] = []
    reader = threading.Thread(target=lambda: got.append(fifo.read_bytes()), daemon=True)
    reader.start()
    writer, keep = _open_log(fifo)  # waits for the reader, as the writer's own open always did
    assert keep == -1
    writer.stop()
    reader.join(5)
    nulls = [_open_log(Path(os.devnull)) for _ in range(2)]  # two writers of the null device, at once
    assert [k for _, k in nulls] == [-1, -1]
    for w, _ in nulls:
        w.stop()
    first = _open_log(tmp_path / "run.log")
    with pytest.raises(ConfigError, match="another recorder is writing this log now"):
        _open_log(tmp_path / "run.log")
    first[0].stop()
    os.close(first[1])
    second = _open_log(tmp_path / "run.log")  # the first has let go
    second[0].stop()
    os.close(second[1])
