"""The candump reader is strict: every line is a frame or a problem with its line number, time runs forward,
one channel, FD frames are not classic ones, every input is read with a bound, and memory stays small.

``python3 tests/test_log_strict.py LINES OUT.log`` writes a synthetic log of LINES lines with the codec
(the traffic mix of a run: PlantPressures at 1 kHz, the 10 ms and 100 ms messages), as used for the
figures in docs/bus.md ("Checking logs").
"""

from __future__ import annotations

import itertools
import json
import os
import resource
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from hil.analysis.candump import (
    CAN_EFF_FLAG,
    assert_cycle_time,
    assert_latency,
    assert_signal_in_band,
    assert_tracking_rmse,
    cycle_stats,
    load_log,
    tracking_rmse,
)
from hil.cli import main
from hil.errors import LogError
from hil.wire.codec import Codec, load_database
from hil.wire.e2e import next_counter

ROOT = Path(__file__).resolve().parent.parent
SAMPLE = ROOT / "tests" / "data" / "sample_candump.log"
CODEC = Codec(load_database())
START_US = 1_700_000_000_000_000

_PLAN = [("PlantPressures", 1, 0), ("ValveCommandA", 10, 300), ("EcuStatusA", 10, 350),
         ("PlantStatusA", 10, 520), ("BrakePressureDemand", 10, 600), ("BrakePressureDemandNext", 10, 610),
         ("AmbientTemperature", 100, 740)]  # (message, every N ms, phase in us)


def _traffic(channel: str, start_us: int) -> Iterator[str]:
    counters: dict[str, int] = {}
    ms = 0
    while True:
        x = (ms % 4000) / 1000.0
        for name, every, phase in _PLAN:
            if ms % every:
                continue
            counter = counters.get(name, 0)
            counters[name] = next_counter(counter)
            signals = {"PlantPressures": {"MasterPressure": 5.0, "WheelPressure1": x},
                       "EcuStatusA": {"PressureRef1": x, "EcuState": 1},
                       "BrakePressureDemand": {"PressureDemand1": x, "RigState": 1 if ms else 0},
                       "ValveCommandA": {"CoilCurrentCmd1": 100.0 * x}}.get(name, {})
            data = CODEC.encode(name, signals, counter).hex().upper()
            t = start_us + ms * 1000 + phase
            yield f"({t // 1_000_000}.{t % 1_000_000:06d}) {channel} {CODEC.frame_id(name):03X}#{data} R\n"
        ms += 1


def synthetic_lines(lines: int, channel: str = "vcan0", start_us: int = START_US, end: bool = True) -> list[str]:
    """``lines`` candump -L lines of plausible traffic (ramps 0..4 MPa every 4 s), as python-can writes: a rig's
    scenario (RigState wait in the first demand frame, then run), and if ``end`` its last demand frame the end
    frame (RigState end), so that `hil check-log` sees a whole run."""
    out = list(itertools.islice(_traffic(channel, start_us), lines))
    tag = f" {CODEC.frame_id('BrakePressureDemand'):03X}#"
    last = max((i for i, ln in enumerate(out) if tag in ln), default=None)
    if end and last is not None and last > 0:
        head, data = out[last].split("#")
        counter = int(data.split()[0][-4], 16)  # hil.wire.e2e.counter_of: the high nibble of the second last byte
        out[last] = f"{head}#{CODEC.encode('BrakePressureDemand', {'RigState': 2}, counter).hex().upper()} R\n"
    return out


def write_synthetic_log(path: Path, lines: int) -> Path:
    with path.open("w", encoding="ascii") as handle:
        handle.writelines(itertools.islice(_traffic("vcan0", START_US), lines))
    return path


def _write(path: Path, lines: list[str], end: str = "") -> Path:
    path.write_text("".join(lines) + end, encoding="ascii")
    return path


def _hil(*args: str, timeout: float = 60) -> subprocess.CompletedProcess[str]:
    """``hil`` in a child with its address space capped at 2 GiB, so an unbounded read fails, not the host."""

    def cap() -> None:
        resource.setrlimit(resource.RLIMIT_AS, (2 << 30, 2 << 30))

    env = {**os.environ, "PYTHONPATH": str(ROOT), "OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1"}
    return subprocess.run([sys.executable, "-m", "hil.cli", *args], capture_output=True, text=True,
                          timeout=timeout, cwd=ROOT, env=env, preexec_fn=cap)


# --- one line at a time, nothing silently cut ------------------------------------------------------


def test_a_timestamp_without_parentheses_is_a_problem_not_a_cut_number(tmp_path: Path) -> None:
    # python-can's reader cut the first and last character: 1797425954.0 became 797425954.0
    good = synthetic_lines(5, start_us=1_797_425_953_000_000)
    bare = good[2].replace("(", "").replace(")", "")
    path = _write(tmp_path / "bare.log", [*good[:2], bare, *good[3:]])
    with pytest.raises(LogError, match=r"bare\.log:3: malformed candump -L line .*not in parentheses"):
        load_log(path, CODEC)
    log = load_log(path, CODEC, strict=False)
    assert len(log.frames) == 4 and [f.line for f in log.frames] == [1, 2, 4, 5]
    assert log.time_origin == pytest.approx(1_797_425_953.0)
    assert [(p.kind, p.line) for p in log.problems] == [("malformed", 3)]


def test_every_malformed_line_is_recorded_with_its_number(tmp_path: Path) -> None:
    lines = synthetic_lines(6)
    lines[1] = "(1700000000.001) vcan0 10Z#00\n"
    lines[3] = "(1700000000.002) vcan0 100#ABC\n"
    lines[4] = "(1700000000.003) vcan0 800#00\n"  # 11-bit IDs end at 7FF
    log = load_log(_write(tmp_path / "bad.log", lines), CODEC, strict=False)
    assert [(p.kind, p.line) for p in log.problems] == [("malformed", 2), ("malformed", 4), ("malformed", 5)]
    assert "odd number of hex digits" in log.problems[1].message
    assert "above 7FF" in log.problems[2].message
    assert len(log.frames) == 3


def test_the_format_remote_extended_error_frames(tmp_path: Path) -> None:
    lines = [
        "(1.000000) vcan0 100#R\n",
        "(1.000100) vcan0 1ABCDE00#0102\n",
        "(1.000200) vcan0 20000004#0004000000000000\n",
        "(1.000300) vcan0 123#R3 T\n",
        "(1.5) vcan0 7FF#\n",
    ]
    log = load_log(_write(tmp_path / "kinds.log", lines), CODEC)
    assert [f.is_remote for f in log.frames] == [True, False, False, True, False]
    assert log.unknown_ids == (0x123, 0x7FF, CAN_EFF_FLAG | 0x1ABCDE00)
    assert [f.line for f in log.error_frames] == [3] and log.error_frames[0].data == bytes((0, 4, 0, 0, 0, 0, 0, 0))
    assert log.undecodable[0][1] == "remote frame"
    assert log.frames[-1].t == pytest.approx(0.5, abs=1e-12)


def test_the_vectorised_decode_is_the_codec_s(tmp_path: Path) -> None:
    log = load_log(SAMPLE, CODEC)
    by_message: dict[str, list[dict[str, float]]] = {}
    for frame in log.frames:
        name, values = CODEC.decode(frame.id, frame.data)
        by_message.setdefault(name, []).append(values)
    for name, rows in by_message.items():
        for signal in CODEC.signal_names(name):
            expected = np.array([row[signal] for row in rows], dtype=float)
            assert np.array_equal(log.series(f"{name}.{signal}")[1], expected), f"{name}.{signal}"


# --- time runs forward ------------------------------------------------------------------------------


def _valve_commands(seconds: float) -> list[str]:
    return [line for line in synthetic_lines(int(seconds * 1000 * 1.61)) if " 200#" in line]


def test_a_block_out_of_time_order_is_reported_and_assert_cycle_time_refuses(tmp_path: Path) -> None:
    lines = _valve_commands(2.0)
    assert len(lines) >= 190
    moved = lines[:50] + lines[150:170] + lines[50:150] + lines[170:]  # a block of 20 written too early
    path = _write(tmp_path / "block.log", moved)
    log = load_log(path, CODEC)
    refused = r"ValveCommandA cycle time: cannot judge: .*block\.log:71: out of time order"
    with pytest.raises(AssertionError, match=refused):
        assert_cycle_time(log, "ValveCommandA", 0.010, tol_frac=0.02)  # the mean period alone looks right
    assert log.out_of_order and len(log.frames) == len(lines)
    assert log.reordering is not None
    assert log.reordering["count"] == 100 and log.reordering["first_line"] == 71
    assert log.reordering["worst_step_back_s"] == pytest.approx(1.69 - 0.50, abs=1e-9)  # 169th to 50th
    assert [p.kind for p in log.problems] == ["out_of_order"]
    assert [f.line for f in log.frames[:3]] == [1, 2, 3]  # file order is kept
    with pytest.raises(LogError, match="out of time order"):
        cycle_stats(log, "ValveCommandA")


def test_a_reversed_log_has_a_positive_duration_and_no_tracking(tmp_path: Path) -> None:
    lines = synthetic_lines(6000)  # 4 s of traffic
    forward = load_log(_write(tmp_path / "forward.log", lines), CODEC)
    log = load_log(_write(tmp_path / "reversed.log", lines[::-1]), CODEC)
    assert log.duration == forward.duration > 3.9 and log.out_of_order and not forward.out_of_order
    assert log.reordering is not None and log.reordering["count"] == len(lines) - 1
    assert log.reordering["first_line"] == 2
    for measure in (
        lambda: tracking_rmse(log, "WheelPressure1", "PressureDemand1"),
        lambda: cycle_stats(log, "PlantPressures"),
    ):
        with pytest.raises(LogError, match="out of time order"):
            measure()
    for check in (
        lambda: assert_tracking_rmse(log, "WheelPressure1", "PressureDemand1", 1.0),
        lambda: assert_latency(log, "PressureDemand1", "WheelPressure1", 1.0, 0.1),
        lambda: assert_signal_in_band(log, "MasterPressure", 0.0, 10.0),
    ):
        with pytest.raises(AssertionError, match="out of time order"):
            check()


# --- one channel, classic frames --------------------------------------------------------------------


def test_two_channels_are_never_merged(tmp_path: Path) -> None:
    a = synthetic_lines(300, channel="vcan0")
    b = synthetic_lines(200, channel="vcan1")
    path = _write(tmp_path / "two.log", sorted(a + b))
    with pytest.raises(LogError, match=r"frames on 2 channels: vcan0 \(300 frames\), vcan1 \(200 frames\).*channel="):
        load_log(path, CODEC)
    one = load_log(path, CODEC, channel="vcan1")
    assert one.channel == "vcan1" and len(one.frames) == 200 and not one.problems
    assert one.channels == {"vcan0": 300, "vcan1": 200}
    with pytest.raises(LogError, match="no frames on channel 'vcan2'; the log has: vcan0, vcan1"):
        load_log(path, CODEC, channel="vcan2")
    lenient = load_log(path, CODEC, strict=False)
    assert lenient.channel == "vcan0" and len(lenient.frames) == 300
    assert [p.kind for p in lenient.problems] == ["channels"]


def test_fd_frames_are_recognised_and_never_decoded_as_classic(tmp_path: Path) -> None:
    lines = synthetic_lines(10)
    data = lines[0].split()[2].split("#")[1]  # PlantPressures, 8 bytes
    fd_same = f"(1700000000.100000) vcan0 100##1{data}\n"
    fd_long = f"(1700000000.100001) vcan0 7A0##0{'AB' * 64}\n"
    log = load_log(_write(tmp_path / "fd.log", [*lines, fd_same, fd_long]), CODEC)
    counts = load_log(_write(tmp_path / "classic.log", lines), CODEC).counts()
    assert log.counts() == counts  # the FD frame with PlantPressures' ID is not a PlantPressures frame
    assert [f.is_fd for f in log.frames] == [False] * 10 + [True, True]
    assert [f.line for f in log.fd_frames] == [11, 12]
    assert log.fd_frames[1].data == b"\xab" * 64
    assert [(f.line, why) for f, why in log.undecodable] == [
        (11, "CAN FD frame; the DBC defines PlantPressures as a classic CAN frame")]
    assert log.unknown_ids == (0x7A0,)
    assert [(p.kind, p.count) for p in log.problems] == [("fd", 2), ("undecodable", 1)]


# --- a log cut short -------------------------------------------------------------------------------


def test_a_truncated_last_line_is_reported_and_the_rest_read(tmp_path: Path) -> None:
    *lines, following = synthetic_lines(101)
    path = _write(tmp_path / "cut.log", lines, end=following[:35])  # the disk filled up mid-line
    log = load_log(path, CODEC)
    assert len(log.frames) == 100 and log.truncated
    assert [(p.kind, p.line) for p in log.problems] == [("truncated", 101)]
    res = _hil("check-log", str(path))
    assert res.returncode == 1, res.stderr
    out = json.loads(res.stdout)
    assert out["verdict"] == "problems" and out["frames"] == 100
    assert [p["kind"] for p in out["problems"]] == ["truncated"]
    assert "cut.log:101: the last line is cut short" in res.stderr
    complete = _write(tmp_path / "no_newline.log", [*lines, following.rstrip("\n")])  # whole, just no newline
    assert len(load_log(complete, CODEC).frames) == 101 and not load_log(complete, CODEC).problems


def test_check_log_calls_foreign_ids_and_error_frames_problems_as_hil_run_does(tmp_path: Path) -> None:
    """Not faults of the file (Log.problems leaves them out), but not a clean bus: the verdict says problems
    (it said ok, while `hil run` called the same frames degraded)."""
    lines = synthetic_lines(100)
    clean = _hil("check-log", str(_write(tmp_path / "clean.log", lines)))
    assert json.loads(clean.stdout)["problems"] == [], clean.stdout[-2000:]
    t = lines[-1].split(")")[0] + ")"
    extra = [f"{t} vcan0 7FF#00\n", f"{t} vcan0 12345678#00\n", f"{t} vcan0 20000004#0000000000000000\n",
             f"{t} vcan0 7F0#0000000000000000\n", f"{t} vcan0 7F2#0000000000000000\n"]  # the last two: a soak and
    # a lockstep sync frame, the project's own (a candump witness of a lockstep run has those): no problem
    res = _hil("check-log", str(_write(tmp_path / "foreign.log", [*lines, *extra])))
    assert res.returncode == 1, res.stderr
    out = json.loads(res.stdout)
    assert out["verdict"] == "problems"
    assert {p["kind"]: p["count"] for p in out["problems"]} == {"unknown_ids": 2, "error_frames": 1}
    assert "0x7ff" in res.stderr and "error frame" in res.stderr


# --- bounded input ---------------------------------------------------------------------------------


def test_dev_zero_and_a_fifo_end_with_one_error(tmp_path: Path) -> None:
    fifo = tmp_path / "fifo.log"
    os.mkfifo(fifo)
    for path, what in (("/dev/zero", "a character device"), (str(fifo), "a FIFO")):
        res = _hil("check-log", path, timeout=30)
        assert res.returncode == 2, res.stderr[-2000:]
        assert res.stderr.count("\n") == 1 and res.stderr.startswith(f"error: {path}: cannot read the log: ")
        assert what in res.stderr
        with pytest.raises(LogError, match="not a regular file"):
            load_log(path, CODEC)


def test_a_10_mb_single_line_is_refused_after_a_bounded_read(tmp_path: Path) -> None:
    path = tmp_path / "one_line.log"
    path.write_bytes(b"(1700000000.000000) vcan0 100#" + b"00" * 5_000_000)
    with pytest.raises(LogError, match=r"one_line\.log:1: a line runs on for more than 65536 bytes"):
        load_log(path, CODEC)
    res = _hil("check-log", str(path))
    assert res.returncode == 2 and res.stderr.count("\n") == 1 and res.stderr.startswith("error: ")
    assert "at most 256 characters" in res.stderr


# --- memory ------------------------------------------------------------------------------------------

_MEASURE = """
import resource, sys
from hil.analysis.candump import load_log
from hil.wire.codec import Codec, load_database
codec = Codec(load_database())
load_log(sys.argv[2], codec)  # warm up: lazily built tables, first allocations
with open("/proc/self/statm") as statm:  # resident now (pages); the peak so far may be higher: conservative
    before = int(statm.read().split()[1]) * resource.getpagesize()
log = load_log(sys.argv[1], codec)
log.series("WheelPressure1"); log.series("PressureDemand1")
# VmHWM: this process's own peak. Not ru_maxrss: Linux carries that across execve from the parent (pytest,
# hundreds of MB late in a full run), which made this measure depend on the tests run before it.
with open("/proc/self/status") as status:
    after = next(int(ln.split()[1]) for ln in status if ln.startswith("VmHWM:")) * 1024
print(len(log.frames), after - before)
"""


def test_memory_per_line_stays_small(tmp_path: Path) -> None:
    """Benchmark-style: peak RSS growth of reading 2e5 lines (python-can's reader: about 800 B a line)."""
    lines = 200_000
    path = write_synthetic_log(tmp_path / "big.log", lines)
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OPENBLAS_NUM_THREADS": "1"}
    res = subprocess.run([sys.executable, "-c", _MEASURE, str(path), str(SAMPLE)], capture_output=True,
                         text=True, timeout=300, cwd=ROOT, env=env)
    assert res.returncode == 0, res.stderr
    frames, grown = (int(x) for x in res.stdout.split())
    assert frames == lines
    per_line = grown / lines
    print(f"peak RSS growth {grown / 2**20:.1f} MiB for {lines} lines: {per_line:.0f} B/line")
    assert per_line < 250, f"{per_line:.0f} bytes of peak RSS per line; the arrays need about 40"


# --- hil check-log --------------------------------------------------------------------------------


def test_check_log_exit_codes_and_verdict(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["check-log", str(SAMPLE)]) == 0
    clean = json.loads(capsys.readouterr().out)
    assert clean["verdict"] == "ok" and clean["problems"] == [] and clean["channel"] == "vcan0"
    for key in ("frames", "duration_s", "by_message", "lost_by_counter", "crc_failures", "undecodable",
                "unknown_ids", "error_frames", "tracking"):
        assert key in clean
    lines = synthetic_lines(2000)
    reordered = _write(tmp_path / "reordered.log", [*lines[:500], *lines[600:700], *lines[500:600], *lines[700:]])
    assert main(["check-log", str(reordered)]) == 1
    captured = capsys.readouterr()
    out = json.loads(captured.out)
    assert out["verdict"] == "problems" and [p["kind"] for p in out["problems"]] == ["out_of_order"]
    assert out["tracking"] is None and out["problems"][0]["line"] == 601
    assert "problem: " in captured.err and "out of time order" in captured.err
    two = sorted(synthetic_lines(50) + synthetic_lines(9, "vcan1"))  # each a whole (short) run
    assert main(["check-log", str(_write(tmp_path / "two.log", two))]) == 1
    assert [p["kind"] for p in json.loads(capsys.readouterr().out)["problems"]] == ["channels"]
    junk = _write(tmp_path / "junk.log", ["not a log\n"] * 3)
    assert main(["check-log", str(junk)]) == 2
    assert "junk.log:1: malformed candump -L line" in capsys.readouterr().err


def test_check_log_max_rmse_judges_every_channel(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from hil.run.lockstep import run_lockstep
    from hil.scenarios import scenario

    run_lockstep(scenario("tracking"), "smc-lpd", tmp_path, duration=1.5)
    log = str(tmp_path / "candump.log")
    assert main(["check-log", log]) == 0
    by_ch = json.loads(capsys.readouterr().out)["tracking"]["rmse_MPa_by_channel"]
    assert len(by_ch) == 3 and 0 < min(by_ch) < max(by_ch)
    assert main(["check-log", log, "--max-rmse", f"{max(by_ch) * 1.01}"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["verdict"] == "ok" and out["max_rmse_MPa"] == pytest.approx(max(by_ch) * 1.01)
    between = (min(by_ch) + max(by_ch)) / 2  # some channels pass it, the worst does not
    assert main(["check-log", log, "--max-rmse", f"{between}"]) == 1
    captured = capsys.readouterr()
    failing = [ch for ch, r in enumerate(by_ch, 1) if r > between]
    out = json.loads(captured.out)
    assert out["verdict"] == "problems" and [p["kind"] for p in out["problems"]] == ["tracking_rmse"] * len(failing)
    for ch in failing:
        assert f"problem: channel {ch}: tracking RMSE {by_ch[ch - 1]:.4f} MPa is above --max-rmse" in captured.err
    # a log without a scenario's demand: the threshold cannot be met by saying nothing
    assert main(["check-log", str(SAMPLE), "--max-rmse", "0.02"]) == 1
    out = json.loads(capsys.readouterr().out)
    assert [p["kind"] for p in out["problems"]] == ["tracking_rmse"] and "not judged" in out["problems"][0]["message"]
    for bad in ("0", "-1", "nan", "inf"):
        assert main(["check-log", log, "--max-rmse", bad]) == 2
        assert f"--max-rmse {bad}: give the largest tracking RMSE to accept" in capsys.readouterr().err


if __name__ == "__main__":
    count, out_path = int(float(sys.argv[1])), Path(sys.argv[2])
    write_synthetic_log(out_path, count)
    print(f"{count} lines -> {out_path}")


def test_check_log_refuses_an_empty_file(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    empty = tmp_path / "empty.log"
    empty.write_bytes(b"")
    assert main(["check-log", str(empty)]) == 2  # no frame is no verdict, not an "ok"
    err = capsys.readouterr().err
    assert err.startswith("error: ") and "holds no frame at all" in err
