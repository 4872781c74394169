"""Candump log reading and the assertions on it: each assertion is shown to pass and to fail readably."""

from __future__ import annotations

import importlib.util
import math
from pathlib import Path
from types import ModuleType

import can
import numpy as np
import pytest

from hil.analysis import candump
from hil.analysis.candump import (
    CAN_EFF_FLAG,
    assert_cycle_time,
    assert_latency,
    assert_no_error_frames,
    assert_no_unknown_ids,
    assert_signal_in_band,
    assert_tracking_rmse,
    command_to_response_latency,
    cycle_stats,
    load_log,
    open_writer,
    tracking_rmse,
)
from hil.errors import LogError
from hil.wire.codec import Codec, load_database

DATA = Path(__file__).parent / "data"
SAMPLE = DATA / "sample_candump.log"
CODEC = Codec(load_database())


@pytest.fixture(scope="module")
def log() -> candump.Log:
    return load_log(SAMPLE, CODEC)


def _generator() -> ModuleType:
    spec = importlib.util.spec_from_file_location("make_sample_log", DATA / "make_sample_log.py")
    assert spec and spec.loader
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


# --- reading -----------------------------------------------------------------------------------------


def test_sample_log_is_what_the_generator_writes(tmp_path: Path) -> None:
    out = tmp_path / "regenerated.log"
    _generator().write(out)
    assert out.read_bytes() == SAMPLE.read_bytes(), "re-run tests/data/make_sample_log.py and commit the log"


def test_sample_log_contents(log: candump.Log) -> None:
    assert log.time_origin == 1_700_000_000.0
    assert log.counts() == {
        "PlantPressures": 499,
        "PlantStatusA": 50,
        "PlantStatusB": 0,
        "AmbientTemperature": 5,
        "ValveCommandA": 50,
        "ValveCommandB": 0,
        "EcuStatusA": 50,
        "EcuStatusB": 0,
        "BrakePressureDemand": 0,  # the sample log predates the demand frames
        "BrakePressureDemandNext": 0,
        "DiagRequest": 0,  # ... and the diagnostic frames
        "DiagResponse": 0,
        "DiagFunctionalRequest": 0,
    }
    assert len(log.frames) == 654
    first = log.frames[0]
    assert (first.t, first.id, len(first.data), first.is_error) == (0.0, 0x100, 8, False)
    assert (
        log.unknown_ids == () and log.error_frames == [] and log.undecodable == [] and log.crc_failures == []
    )
    assert 0.49 < log.duration < 0.5


def test_series_by_bare_and_qualified_name(log: candump.Log) -> None:
    t, v = log.series("MasterPressure")
    assert len(t) == len(v) == 499
    assert np.all(np.diff(t) > 0)
    np.testing.assert_allclose(v, 5.0, atol=0.02)
    t2, v2 = log.series("PlantPressures.MasterPressure")
    assert np.array_equal(t, t2) and np.array_equal(v, v2)
    _, counter = log.series("EcuStatusA.AliveCounter")
    assert list(counter[:16]) == [*range(15), 0]
    assert log.unit("WheelPressure1") == "MPa"
    assert np.array_equal(log.messages("EcuStatusA"), log.series("PressureRef1")[0])


@pytest.mark.parametrize(
    ("name", "expected"),
    [
        ("AliveCounter", "is in several messages .*qualify it, e.g. 'PlantPressures.AliveCounter'"),
        ("WheelPresure1", "no signal 'WheelPresure1' in the DBC; did you mean 'WheelPressure1'"),
        ("EcuStatusA.Nope", "message 'EcuStatusA' has no signal 'Nope'"),
    ],
)
def test_series_lookup_errors(log: candump.Log, name: str, expected: str) -> None:
    with pytest.raises(LogError, match=expected):
        log.series(name)


def test_unknown_message_name(log: candump.Log) -> None:
    with pytest.raises(LogError, match="no message 'PlantPresures'; did you mean 'PlantPressures'"):
        log.messages("PlantPresures")


# --- cycle time --------------------------------------------------------------------------------------


def test_cycle_stats(log: candump.Log) -> None:
    stats = cycle_stats(log, "PlantPressures")
    assert stats["count"] == 499
    assert stats["mean"] == pytest.approx(0.001, rel=0.005)
    assert stats["max"] == pytest.approx(0.002, abs=1e-4)
    assert stats["worst_gap_at"] == pytest.approx(0.251, abs=1e-4)
    assert stats["rate_hz"] == pytest.approx(998, abs=1)
    assert cycle_stats(log, "PlantStatusB")["count"] == 0


@pytest.mark.parametrize(
    ("message", "period"), [("PlantPressures", 1e-3), ("EcuStatusA", 1e-2), ("AmbientTemperature", 0.1)]
)
def test_cycle_time_passes(log: candump.Log, message: str, period: float) -> None:
    assert_cycle_time(log, message, period, tol_frac=0.02, jitter_max_s=1e-4)


def test_cycle_time_fails_on_wrong_period(log: candump.Log) -> None:
    with pytest.raises(AssertionError) as info:
        assert_cycle_time(log, "PlantPressures", 0.002)
    text = str(info.value)
    assert (
        "PlantPressures cycle time: expected 2.000 ms; mean period 1.002 ms is -49.90 % off (allowed ±2 %)"
        in text
    )
    assert "499 frames" in text and "jitter (std)" in text
    assert "worst gap 2.00" in text and "ending at t=0.2509" in text


def test_cycle_time_fails_on_a_dropped_frame_only_when_gaps_are_bounded(log: candump.Log) -> None:
    assert_cycle_time(log, "PlantPressures", 1e-3)  # one missing frame barely moves the mean
    with pytest.raises(AssertionError, match=r"longest gap 2\.00\d ms exceeds 1\.500 ms"):
        assert_cycle_time(log, "PlantPressures", 1e-3, max_gap_s=1.5e-3)
    assert_cycle_time(log, "PlantPressures", 1e-3, max_gap_s=1.5e-3, window=(0.3, None))


def test_cycle_time_fails_on_jitter(log: candump.Log) -> None:
    with pytest.raises(AssertionError, match=r"jitter \(std\) 0\.0\d\d ms exceeds 0\.010 ms"):
        assert_cycle_time(log, "PlantPressures", 1e-3, jitter_max_s=1e-5)


def test_cycle_time_fails_on_absent_message(log: candump.Log) -> None:
    with pytest.raises(
        AssertionError, match="the log has 0 frame.s. of it in the whole log; is the sender running"
    ):
        assert_cycle_time(log, "PlantStatusB", 1e-2)


# --- band, tracking ----------------------------------------------------------------------------------


def test_signal_in_band_passes(log: candump.Log) -> None:
    assert_signal_in_band(log, "MasterPressure", 4.9, 5.1)
    assert_signal_in_band(log, "WheelPressure1", 0.0, 4.1)
    assert_signal_in_band(log, "WheelPressure1", 0.0, 0.05, t1=0.1)


def test_signal_in_band_fails(log: candump.Log) -> None:
    with pytest.raises(AssertionError) as info:
        assert_signal_in_band(log, "WheelPressure1", 0.0, 2.0, t0=0.2)
    text = str(info.value)
    assert "WheelPressure1: expected within [0, 2] MPa between t=0.2000 s and end;" in text
    assert "samples are outside" in text
    assert "first at t=0.25" in text and "worst at t=0.4" in text


def test_signal_in_band_fails_on_an_empty_window(log: candump.Log) -> None:
    with pytest.raises(
        AssertionError, match="there are none; the message is missing from the log or the window"
    ):
        assert_signal_in_band(log, "PressureRef3", 0.0, 10.0)


def test_tracking_rmse_values(log: candump.Log) -> None:
    whole = tracking_rmse(log, "WheelPressure1", "PressureRef1")
    settled = tracking_rmse(log, "WheelPressure1", "PressureRef1", t0=0.45)
    assert 0.02 < whole < 0.05
    assert settled < 0.015
    constant = (np.array([0.0]), np.array([5.0]))
    assert tracking_rmse(log, "MasterPressure", constant) < 0.01


def test_tracking_rmse_holds_the_newest_reference(tmp_path: Path) -> None:
    # Reference 0 from t=0, 1 from t=1; samples 0, 1, 0 at t=0.5, 1.0, 1.5: errors 0, 0 (the reference
    # sent at the same instant counts), -1. RMSE sqrt(1/3).
    def frame(t: float, name: str, signals: dict[str, float]) -> can.Message:
        data = CODEC.encode(name, signals, 0)
        return can.Message(timestamp=t, arbitration_id=CODEC.frame_id(name), is_extended_id=False, data=data)

    messages = [
        frame(0.0, "EcuStatusA", {"PressureRef1": 0.0}),
        frame(0.5, "PlantPressures", {"WheelPressure1": 0.0}),
        frame(1.0, "EcuStatusA", {"PressureRef1": 1.0}),
        frame(1.0, "PlantPressures", {"WheelPressure1": 1.0}),
        frame(1.5, "PlantPressures", {"WheelPressure1": 0.0}),
    ]
    small = load_log(_write_log(tmp_path / "hold.log", messages), CODEC)
    assert tracking_rmse(small, "WheelPressure1", "PressureRef1") == pytest.approx(np.sqrt(1 / 3))
    assert tracking_rmse(small, "WheelPressure1", "PressureRef1", t1=1.2) == pytest.approx(0.0)


def test_tracking_leaves_out_frames_that_fail_their_crc(tmp_path: Path) -> None:
    # Samples 1.0, 1.0 against a reference of 1.0, and between them a PlantPressures frame whose payload was
    # corrupted on the wire (its CRC fails): decoded, it reads garbage. A receiver discards it; so does the RMSE.
    def frame(t: float, name: str, signals: dict[str, float]) -> can.Message:
        data = CODEC.encode(name, signals, 0)
        return can.Message(timestamp=t, arbitration_id=CODEC.frame_id(name), is_extended_id=False, data=data)

    corrupt = frame(0.7, "PlantPressures", {"WheelPressure1": 1.0})
    corrupt.data[2] ^= 0x3F  # WheelPressure1 is bits 12..21: 1.0 MPa no longer
    messages = [
        frame(0.0, "EcuStatusA", {"PressureRef1": 1.0}),
        frame(0.5, "PlantPressures", {"WheelPressure1": 1.0}),
        corrupt,
        frame(1.0, "PlantPressures", {"WheelPressure1": 1.0}),
    ]
    small = load_log(_write_log(tmp_path / "crc.log", messages), CODEC)
    assert len(small.crc_failures) == 1 and len(small.series("WheelPressure1")[1]) == 3  # still decoded
    assert abs(small.series("WheelPressure1")[1][1] - 1.0) > 0.1  # ... and the value is garbage
    assert len(small.series("WheelPressure1", checked=True)[1]) == 2
    assert tracking_rmse(small, "WheelPressure1", "PressureRef1") == pytest.approx(0.0, abs=1e-9)


def test_the_scenario_window_and_its_sample_count_leave_out_frames_that_fail_their_crc(tmp_path: Path) -> None:
    # The rig waits (RigState 0) until t=0.1, then runs; a demand frame at 0.05 whose CRC fails decodes as
    # "run" and must not open the window early, and a corrupt PlantPressures frame in it is counted apart.
    from hil.analysis.report import demand_tracking, scenario_window

    def frame(t: float, name: str, signals: dict[str, float], bad_crc: bool = False) -> can.Message:
        data = bytearray(CODEC.encode(name, signals, 0))
        if bad_crc:
            data[7] ^= 0xFF
        return can.Message(timestamp=t, arbitration_id=CODEC.frame_id(name), is_extended_id=False, data=data)

    messages = [frame(0.0, "BrakePressureDemand", {"RigState": 0}),
                frame(0.05, "BrakePressureDemand", {"RigState": 1}, bad_crc=True)]
    for k in range(10, 31):
        t = k / 100
        messages.append(frame(t, "BrakePressureDemand", {"RigState": 1, "PressureDemand1": 1.0}))
        messages.append(frame(t, "PlantPressures", {"WheelPressure1": 1.0}, bad_crc=(k == 20)))
    small = load_log(_write_log(tmp_path / "window.log", messages), CODEC)
    assert scenario_window(small) == pytest.approx((0.1, 0.31))
    tracking = demand_tracking(small, 1)
    assert tracking is not None
    assert (tracking["samples"], tracking["samples_failing_crc"]) == (20, 1)


def test_assert_tracking_rmse(log: candump.Log) -> None:
    assert assert_tracking_rmse(log, "WheelPressure1", "PressureRef1", 0.05) < 0.05
    with pytest.raises(AssertionError) as info:
        assert_tracking_rmse(log, "WheelPressure1", "PressureRef1", 0.01, t0=0.1, t1=0.4)
    text = str(info.value)
    assert "WheelPressure1 tracking PressureRef1: expected RMSE <= 0.01 MPa, seen 0.0" in text
    assert "between t=0.1000 s and t=0.4000 s" in text and "largest error" in text and "bias" in text


def test_tracking_without_overlap(log: candump.Log) -> None:
    with pytest.raises(LogError, match="has a reference value"):
        tracking_rmse(log, "WheelPressure1", (np.array([10.0]), np.array([1.0])))


# --- latency -----------------------------------------------------------------------------------------


def test_latency_value(log: candump.Log) -> None:
    latency = command_to_response_latency(log, "CoilCurrentCmd1", "CoilCurrent1", 400.0)
    assert 0.004 < latency < 0.006
    assert assert_latency(log, "CoilCurrentCmd1", "CoilCurrent1", 400.0, max_latency_s=0.01) == latency


def test_latency_fails(log: candump.Log) -> None:
    with pytest.raises(AssertionError) as info:
        assert_latency(log, "CoilCurrentCmd1", "CoilCurrent1", 400.0, max_latency_s=0.002)
    text = str(info.value)
    assert "latency CoilCurrentCmd1 -> CoilCurrent1: expected <= 2.000 ms, seen 4.8" in text
    assert "command changed at t=0.100" in text and "crossed 400 mA (rising) at t=0.105" in text


@pytest.mark.parametrize("kwargs", [{"period_s": math.nan}, {"period_s": math.inf}, {"period_s": 0.0},
                                    {"period_s": 0.010, "tol_frac": math.nan},
                                    {"period_s": 0.010, "tol_frac": math.inf},
                                    {"period_s": 0.010, "jitter_max_s": math.nan},
                                    {"period_s": 0.010, "max_gap_s": math.nan}])
def test_a_bound_that_is_no_number_is_refused_not_passed(log: candump.Log, kwargs: dict[str, float]) -> None:
    # against NaN every comparison is false: `x > nan` passed whatever the log held (a 10x wrong period too)
    with pytest.raises(ValueError, match="give a finite number"):
        assert_cycle_time(log, "PlantPressures", **kwargs)


@pytest.mark.parametrize("bad", [math.nan, math.inf, -0.001])
def test_a_latency_bound_that_is_no_number_is_refused(log: candump.Log, bad: float) -> None:
    with pytest.raises(ValueError, match="max_latency_s"):
        assert_latency(log, "CoilCurrentCmd1", "CoilCurrent1", 400.0, max_latency_s=bad)
    with pytest.raises(ValueError, match="direction"):
        assert_latency(log, "CoilCurrentCmd1", "CoilCurrent1", 400.0, max_latency_s=0.01,
                       direction="up")  # type: ignore[arg-type]


def test_latency_needs_a_change_and_a_crossing(log: candump.Log) -> None:
    with pytest.raises(LogError, match="never changes from 800 after t=0.2000 s"):
        command_to_response_latency(log, "CoilCurrentCmd1", "CoilCurrent1", 400.0, t0=0.2)
    with pytest.raises(LogError, match="never goes up to 900"):
        command_to_response_latency(log, "CoilCurrentCmd1", "CoilCurrent1", 900.0)
    with pytest.raises(AssertionError, match="cannot measure: .*already above -1"):
        assert_latency(log, "CoilCurrentCmd1", "CoilCurrent1", -1.0, max_latency_s=0.01)


# --- bus hygiene, odd frames -------------------------------------------------------------------------


def _write_log(path: Path, messages: list[can.Message], extra_lines: str = "") -> Path:
    with open_writer(path) as writer:
        for msg in messages:
            writer.on_message_received(msg)
    if extra_lines:
        with path.open("a", encoding="ascii") as handle:
            handle.write(extra_lines)
    return path


def _pressures(t: float, counter: int = 0) -> can.Message:
    data = CODEC.encode("PlantPressures", {"MasterPressure": 1.0}, counter)
    return can.Message(timestamp=t, arbitration_id=0x100, is_extended_id=False, data=data)


def test_clean_log_passes_hygiene(log: candump.Log) -> None:
    assert_no_unknown_ids(log)
    assert_no_error_frames(log)


def test_unknown_ids_and_error_frames_are_reported(tmp_path: Path) -> None:
    messages = [
        _pressures(10.0),
        can.Message(timestamp=10.001, arbitration_id=0x7FF, is_extended_id=False, data=b"\x01"),
        can.Message(timestamp=10.002, arbitration_id=0x100, is_extended_id=True, data=bytes(8)),
        can.Message(timestamp=10.003, is_error_frame=True),
        can.Message(timestamp=10.004, arbitration_id=0x7FF, is_extended_id=False, data=b"\x02"),
    ]
    # A SocketCAN controller-problem error frame (class 0x4, no bus-error bit), as candump -L writes it.
    path = _write_log(tmp_path / "dirty.log", messages, "(10.005000) vcan0 20000004#0004000000000000\n")
    dirty = load_log(path, CODEC)
    assert dirty.unknown_ids == (0x7FF, CAN_EFF_FLAG | 0x100)
    assert [f.t for f in dirty.error_frames] == pytest.approx([0.003, 0.005])
    with pytest.raises(AssertionError) as info:
        assert_no_unknown_ids(dirty)
    text = str(info.value)
    assert "expected only IDs from the DBC, seen 2 unknown ID(s)" in text
    assert "ID 7FF: 2 frame(s), first at t=0.001000 s" in text
    assert "ID 00000100 (extended): 1 frame(s), first at t=0.002000 s" in text
    with pytest.raises(
        AssertionError, match=r"expected no error frames, seen 2 at t=0\.003000 s, t=0\.005000 s"
    ):
        assert_no_error_frames(dirty)


def test_bad_crc_and_wrong_length_are_kept_apart(tmp_path: Path) -> None:
    corrupt = bytearray(CODEC.encode("PlantPressures", {"MasterPressure": 1.0}, 1))
    corrupt[0] ^= 0x01
    messages = [
        _pressures(1.0),
        can.Message(timestamp=1.001, arbitration_id=0x100, is_extended_id=False, data=corrupt),
        can.Message(timestamp=1.002, arbitration_id=0x100, is_extended_id=False, data=bytes(7)),
    ]
    odd = load_log(_write_log(tmp_path / "odd.log", messages), CODEC)
    assert [f.t for f in odd.crc_failures] == pytest.approx([0.001])
    assert len(odd.undecodable) == 1 and "must be 8 bytes, got 7" in odd.undecodable[0][1]
    assert odd.counts()["PlantPressures"] == 2


# --- malformed input ---------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("line", "expected"),
    [
        ("this is not a frame", r":2: malformed candump -L line 'this is not a frame'"),
        ("(1.5) vcan0 10Z#00", r":2: malformed candump -L line"),
        ("(abc) vcan0 100#00", r":2: malformed candump -L line"),
        ("(99999999999.000000) vcan0 7FF#00", r":2: .*is beyond 9000000000 s"),  # it overflowed the int64 ns
        ("(1.5) vcan0 100#ABC", r":2: data field has an odd number of hex digits"),
        ("(1.5) vcan0 100#00112233445566778899", r":2: classic CAN frame with 10 data bytes"),
    ],
)
def test_malformed_lines(tmp_path: Path, line: str, expected: str) -> None:
    path = tmp_path / "bad.log"
    path.write_text(f"(1.000000) vcan0 100#0000000000000000\n{line}\n(2.0) vcan0 100#00\n", encoding="ascii")
    with pytest.raises(LogError, match=expected) as info:
        load_log(path, CODEC)
    assert str(info.value).startswith(f"{path}:")


def test_unreadable_logs(tmp_path: Path) -> None:
    with pytest.raises(LogError, match="cannot open the log"):
        load_log(tmp_path / "absent.log", CODEC)
    binary = tmp_path / "binary.log"
    binary.write_bytes(b"\x89PNG\r\n\x1a\n" * 4)
    with pytest.raises(LogError, match="not ASCII text; is this a candump -L log"):
        load_log(binary, CODEC)
    with pytest.raises(LogError, match="cannot write the log"):
        open_writer(tmp_path / "no" / "such" / "dir.log")


def test_empty_log(tmp_path: Path) -> None:
    path = tmp_path / "empty.log"
    path.write_text("\n", encoding="ascii")
    empty = load_log(path)
    assert empty.frames == [] and empty.duration == 0.0
    with pytest.raises(AssertionError, match="0 frame"):
        assert_cycle_time(empty, "PlantPressures", 1e-3)


# --- pytest plugin -----------------------------------------------------------------------------------


def test_plugin_fixtures(pytester: pytest.Pytester, monkeypatch: pytest.MonkeyPatch) -> None:
    # Autoload off and -p on: the plugin is loaded exactly once whether or not brake-hil is installed.
    monkeypatch.setenv("PYTEST_DISABLE_PLUGIN_AUTOLOAD", "1")
    (pytester.path / "data").mkdir()
    (pytester.path / "data" / "run.log").write_bytes(SAMPLE.read_bytes())
    pytester.makepyfile(
        """
        import pytest

        def test_pass(candump_log, hil_assert):
            log = candump_log("data/run.log")
            hil_assert.assert_cycle_time(log, "PlantPressures", 0.001)
            hil_assert.assert_no_error_frames(log)
            assert hil_assert.tracking_rmse(log, "WheelPressure1", "PressureRef1") < 0.05

        def test_fail(candump_log, hil_assert):
            hil_assert.assert_signal_in_band(candump_log("data/run.log"), "WheelPressure1", 0, 1)
        """
    )
    result = pytester.runpytest("-p", "hil.pytest_plugin", "-q")
    result.assert_outcomes(passed=1, failed=1)
    result.stdout.fnmatch_lines(["*WheelPressure1: expected within [[]0, 1[]] MPa in the whole log*"])
