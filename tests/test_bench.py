"""`hil bench --smoke`: every key of the issue is produced, printed and written (figures not judged here).

Speed targets are read from the output of a full `hil bench` (docs/performance.md), never asserted in tests.
"""

from __future__ import annotations

import json
import multiprocessing
from pathlib import Path

import pytest

from hil.cli import main

KEYS = (
    "plant_kernel_compiled", "plant_tick_us", "ecu_step_us", "codec_encode_us", "codec_decode_us",
    "lockstep_x_realtime_1ch", "lockstep_x_realtime_4ch",
    "rt_p99_lateness_us", "rt_max_lateness_us", "rt_miss_ratio", "rt_sched_fifo",
    "rt_nofifo_p99_lateness_us", "rt_nofifo_max_lateness_us", "rt_nofifo_miss_ratio", "rt_nofifo_sched_fifo",
    "e2e_latency_p50_ms", "e2e_latency_p99_ms", "e2e_plant_missed_deadlines", "e2e_commands_lost",
    "bus_load_500k", "vector_valve_steps_per_s",
    "vector_matches_scalar", "export_read_bytes_per_frame", "export_csv_bytes_per_frame", "export_blf_bytes_per_frame",
    "export_mf4_bytes_per_frame",
)


@pytest.mark.realtime
def test_bench_smoke_prints_and_writes_every_key(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "bench.json"
    assert main(["bench", "--smoke", "--json", str(out)]) == 0
    printed = capsys.readouterr().out
    data = json.loads(out.read_text())
    for key in KEYS:
        assert key in data, key
        assert key in printed, key
    assert data["mode"] == "smoke"
    assert data["plant_tick_us"] > 0 and data["lockstep_x_realtime_1ch"] > 0
    assert data["rt_nofifo_sched_fifo"] is False  # the child really ran with HIL_NO_FIFO=1
    assert data["e2e_commands"] > 0 and data["e2e_latency_p50_ms"] > 0
    assert data["e2e_plant_missed_deadlines"] == data["details"]["e2e"]["plant_overruns"] >= 0
    # not timing: deterministic results of the same run
    assert data["vector_matches_scalar"] is True
    assert data["bus_load_500k"] == pytest.approx(0.4887, abs=1e-3)
    assert data["details"]["machine"]["cpus"] >= 1
    em = data["details"]["export_memory"]
    assert em["frames"][1] > em["frames"][0] > 0 and em["held_bytes_per_frame"] > 0
    assert data["export_csv_bytes_per_frame"] > 0  # short logs: the rows of one chunk grow with the frames
    assert not multiprocessing.active_children()  # every child of the e2e harness was reaped


def test_bench_modes_are_exclusive(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit):
        main(["bench", "--quick", "--smoke"])
    assert "not allowed with" in capsys.readouterr().err
