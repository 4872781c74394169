"""Bounded resources ("a run never lies", item 6): workers, fault events, per-frame cost, input file sizes.

Every case here failed on the code before the bounds (campaign --jobs forked one worker per job asked for,
a fault schedule expanded every repetition up front and FaultBus/SensorFaults looked at every scheduled
fault per frame, --dbc/--faults were read to the end whatever they were), except the behaviour guard
``test_overlapping_faults_keep_their_order``. CLI cases run ``python3 -m hil.cli`` under an address-space
limit and a timeout, so that an unbounded read fails the test instead of the machine.
"""

from __future__ import annotations

import os
import resource
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import can
import pytest

import hil.run.faults as faults_mod
from hil.bus.sim import SimHub
from hil.errors import ConfigError
from hil.run.faultbus import FaultBus, SensorFaults
from hil.run.faults import Fault, FaultError, FaultSchedule, InjectionLog
from hil.wire.codec import Codec, load_database

ROOT = Path(__file__).resolve().parents[1]
CODEC = Codec(load_database())
LIMIT = 100_000  # hil.run.faults.MAX_EVENTS, the limit the issue asked for


def _limits() -> None:
    resource.setrlimit(resource.RLIMIT_AS, (4 << 30, 4 << 30))  # an unbounded read dies, the machine lives


def _hil(*argv: str, cwd: Path = ROOT, timeout: float = 60) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    return subprocess.run([sys.executable, "-m", "hil.cli", *argv], cwd=cwd, env=env, capture_output=True,
                          text=True, timeout=timeout, preexec_fn=_limits)


def _one_error(res: subprocess.CompletedProcess[str], *expected: str) -> str:
    lines = [line for line in res.stderr.splitlines() if line.strip()]
    assert res.returncode == 2, res.stderr[-2000:]
    assert "Traceback" not in res.stderr and len(lines) == 1 and lines[0].startswith("error: "), res.stderr
    for text in expected:
        assert text in lines[0], lines[0]
    return lines[0]


# ----------------------------------------------------------------------------------- campaign --jobs


def test_campaign_jobs_are_capped_at_the_cpus(monkeypatch: pytest.MonkeyPatch) -> None:
    import contextlib

    from hil.analysis.campaign import run_campaign
    from hil.run import cluster

    asked: list[int] = []

    @contextlib.contextmanager
    def no_cluster(scheduler: str | None, jobs: int) -> Any:
        asked.append(jobs)
        raise ConfigError("stopped here: the test only looks at the workers asked for")
        yield  # pragma: no cover

    monkeypatch.setattr(os, "cpu_count", lambda: 2)
    monkeypatch.setattr(cluster, "client", no_cluster)
    with pytest.raises(ConfigError, match="stopped here"):
        run_campaign(1, ["pwm", "smc", "ol-lpd"], duration=0.11, progress=False, jobs=100_000)
    assert asked == [2]  # was 100000 workers forked at once


def test_campaign_says_when_jobs_are_capped(tmp_path: Path) -> None:
    # one controller: the code before the cap ran it in-process, so this is safe to run against it too
    res = _hil("campaign", "--valves", "1", "--controllers", "pwm", "--duration", "0.11", "--jobs", "100000",
               "--no-progress", "--out", str(tmp_path / "c"))
    assert res.returncode == 0, res.stderr
    cpus = os.cpu_count() or 1
    assert f"note: --jobs 100000 is more than the {cpus} CPU(s) here; using {cpus}" in res.stderr
    assert "Traceback" not in res.stderr


# ------------------------------------------------------------------------------ fault schedule size


def test_a_schedule_over_the_event_limit_is_refused_when_built() -> None:
    assert getattr(faults_mod, "MAX_EVENTS", None) == LIMIT
    t0 = time.perf_counter()
    with pytest.raises(FaultError) as info:
        FaultSchedule.of(Fault("drop", at=0.5, message="PlantPressures", repeat=10**8, every=0.001))
    msg = str(info.value)
    assert "100000000 fault events" in msg and f"limit of {LIMIT}" in msg and "repeat" in msg and "\n" not in msg
    assert time.perf_counter() - t0 < 1.0  # refused from the counts, nothing expanded
    FaultSchedule.of(Fault("drop", at=0.5, message="PlantPressures", repeat=LIMIT, every=0.001))  # the limit: fine
    with pytest.raises(FaultError, match="limit of"):
        FaultSchedule.of(Fault("drop", at=0.5, message="PlantPressures", repeat=LIMIT // 2, every=0.001),
                         Fault("delay", at=0.5, message="ValveCommandA", repeat=LIMIT // 2 + 1, every=0.001,
                               delay_ms=1.0))


def test_a_huge_schedule_file_is_refused_at_load(tmp_path: Path) -> None:
    path = tmp_path / "big.toml"
    path.write_text('[[fault]]\nkind = "drop"\nmessage = "PlantPressures"\nat = 0.5\nrepeat = 100000000\n'
                    "every = 0.001\n")
    with pytest.raises(FaultError, match=f"limit of {LIMIT}") as info:
        FaultSchedule.load(path, CODEC)
    assert str(path) in str(info.value)


def test_run_refuses_a_huge_schedule_in_one_line(tmp_path: Path) -> None:
    path = tmp_path / "big.toml"
    path.write_text(f'[[fault]]\nkind = "drop"\nmessage = "PlantPressures"\nat = 0.05\nrepeat = {2 * LIMIT + 1}\n'
                    "every = 0.0001\n")
    res = _hil("run", "--lockstep", "--faults", str(path), "--duration", "0.1", "--out", str(tmp_path / "o"))
    _one_error(res, "big.toml", f"limit of {LIMIT}")


def test_a_scenario_file_cannot_run_for_ever(tmp_path: Path) -> None:
    # duration_s 1e300 ran until it was killed, writing a megabyte of log a second; --duration has its limit
    path = tmp_path / "long.toml"
    path.write_text('duration_s = 1e300\nvalves = ["valve1"]\nmaster_MPa = [[0, 5]]\ndemand_MPa = [[0, 1]]\n')
    res = _hil("run", "--lockstep", "--scenario", str(path), "--out", str(tmp_path / "o"))
    _one_error(res, "long.toml", "beyond the longest run this tool takes")


@pytest.mark.parametrize("key", ["master_MPa", "demand_MPa"])
def test_a_profile_before_scenario_time_0_is_refused(tmp_path: Path, key: str) -> None:
    # accepted before: the point before 0 s bent the profile's first segment, and nothing said so
    profiles = {"master_MPa": "[[0, 5]]", "demand_MPa": "[[0, 1]]"}
    profiles[key] = "[[-1, 0], [1, 2]]"
    path = tmp_path / "early.toml"
    path.write_text('duration_s = 1\nvalves = ["valve1"]\n' + "".join(f"{k} = {v}\n" for k, v in profiles.items()))
    res = _hil("run", "--lockstep", "--scenario", str(path), "--out", str(tmp_path / "o"))
    _one_error(res, "early.toml", f"key '{key}' point 1 is at -1 s, before scenario time 0")
    assert not (tmp_path / "o").exists()


def test_events_are_generated_lazily_in_the_logged_order() -> None:
    sched = FaultSchedule.of(
        Fault("drop", at=0.3, message="PlantPressures", repeat=3, every=0.2),
        Fault("corrupt_crc", at=0.5, message="ValveCommandA"),
        Fault("sensor_bias", at=0.1, channel=1, value=0.5, repeat=4, every=0.2),
        Fault("unknown_id", at=0.5, node="ecu", repeat=2, every=0.2),
    )
    events = sched.events()
    assert not isinstance(events, list)
    naive = []
    for f in sched.faults:
        for r in range(f.repeat):
            naive.append((round(f.at + r * f.every, 9), f.kind))
    naive.sort(key=lambda e: e[0])  # stable: equal times keep the schedule's order, as the log's event numbers
    assert [(f.at, f.kind) for f in events] == naive
    assert [(f.at, f.kind) for f in sched.expanded()] == naive
    assert all(f.repeat == 1 and f.every == 0.0 for f in sched.expanded())
    big = FaultSchedule.of(Fault("drop", at=0.5, message="PlantPressures", repeat=LIMIT, every=0.001))
    t0 = time.perf_counter()
    first = next(iter(big.events()))
    assert first.at == 0.5 and time.perf_counter() - t0 < 0.05  # one event made, not a hundred thousand
    assert big.n_events == LIMIT


# ------------------------------------------------------------------------------------- per-frame cost


def _frame(counter: int) -> can.Message:
    data = CODEC.encode("PlantPressures", {"MasterPressure": 1.0}, counter)
    return can.Message(arbitration_id=CODEC.frame_id("PlantPressures"), data=data, is_extended_id=False)


def test_faultbus_cost_per_frame_does_not_grow_with_the_schedule() -> None:
    hub = SimHub()
    inner, rx = hub.bus(), hub.bus()
    sched = FaultSchedule.of(Fault("drop", at=100.0, message="PlantPressures", repeat=50_000, every=0.01),
                             Fault("unknown_id", at=100.0, node="plant", repeat=5, every=0.01),
                             Fault("bus_off", at=100.0, node="plant", duration=0.001, repeat=5, every=0.01))
    fb = FaultBus(inner, sched.for_bus("plant", CODEC), CODEC, InjectionLog(), "plant")
    frames = [_frame(k % 15) for k in range(200)]
    t0 = time.perf_counter()
    for k, msg in enumerate(frames):
        fb.advance(k * 1e-3)
        fb.send(msg)
    per_frame = (time.perf_counter() - t0) / len(frames)
    assert len([m for m in iter(lambda: rx.recv(0.0), None)]) == len(frames)
    # measured: about 5 us here; the code before looked at all 50 000 faults per frame, about 5 ms
    assert per_frame < 300e-6, f"{per_frame * 1e6:.0f} us per frame"
    fb.shutdown()
    rx.shutdown()


def test_sensor_hook_cost_per_sample_does_not_grow_with_the_schedule() -> None:
    sched = FaultSchedule.of(Fault("sensor_bias", at=100.0, channel=1, value=0.1, duration=0.001,
                                   repeat=50_000, every=0.01))
    hook = SensorFaults(sched.sensor(), InjectionLog())
    t0 = time.perf_counter()
    for k in range(200):
        assert hook(k * 1e-3, [1.0, 2.0]) == [1.0, 2.0]
    per_sample = (time.perf_counter() - t0) / 200
    assert per_sample < 300e-6, f"{per_sample * 1e6:.0f} us per sample"


def test_overlapping_faults_keep_their_order() -> None:
    """Behaviour guard for the indexed FaultBus (passes before and after): the earlier event takes the frame."""
    hub = SimHub()
    inner, rx = hub.bus(), hub.bus()
    log = InjectionLog()
    sched = FaultSchedule.of(
        Fault("drop", at=0.0, message="PlantPressures", count=2),
        Fault("corrupt_crc", at=0.0, message="PlantPressures", duration=0.004),
        Fault("duplicate", at=0.003, message="PlantPressures", count=1),
        Fault("unknown_id", at=0.001, node="plant", count=2),
        Fault("bus_off", at=0.006, node="plant", duration=0.002),
    )
    fb = FaultBus(inner, sched.for_bus("plant", CODEC), CODEC, log, "plant")
    refused = 0
    for k in range(10):
        fb.advance(k * 1e-3)
        try:
            fb.send(_frame(k))
        except can.CanOperationError:
            refused += 1
    got = [(r["t"], r["kind"], r["action"]) for r in log.records]
    assert got == [
        (0.0, "drop", "dropped"), (0.001, "unknown_id", "inserted"), (0.001, "drop", "dropped"),
        (0.002, "unknown_id", "inserted"), (0.002, "corrupt_crc", "mutated"), (0.003, "corrupt_crc", "mutated"),
        (0.004, "duplicate", "duplicated"), (0.006, "bus_off", "bus-off entered (emulated)"),
        (0.006, "bus_off", "suppressed"), (0.007, "bus_off", "suppressed"),
        (0.008, "bus_off", "bus-off left (emulated)"),
    ]
    assert refused == 2
    fb.shutdown()
    rx.shutdown()


# ---------------------------------------------------------------------------------- bounded file reads


@pytest.mark.parametrize("option", ["--dbc", "--faults"])
def test_dev_zero_is_refused_without_reading_it(tmp_path: Path, option: str) -> None:
    res = _hil("run", "--lockstep", option, "/dev/zero", "--duration", "0.1", "--out", str(tmp_path / "o"))
    _one_error(res, "/dev/zero", "not a regular file")


@pytest.mark.parametrize("option", ["--dbc", "--faults"])
def test_a_file_over_10_mib_is_refused(tmp_path: Path, option: str) -> None:
    big = tmp_path / ("big.dbc" if option == "--dbc" else "big.toml")
    with open(big, "wb") as fh:
        fh.truncate(11 * 1024 * 1024)  # sparse: no disk used
    res = _hil("run", "--lockstep", option, str(big), "--duration", "0.1", "--out", str(tmp_path / "o"))
    _one_error(res, big.name, "10 MiB")


def test_a_fifo_or_directory_is_refused_without_blocking(tmp_path: Path) -> None:
    fifo = tmp_path / "faults.toml"
    os.mkfifo(fifo)
    res = _hil("run", "--lockstep", "--faults", str(fifo), "--duration", "0.1", "--out", str(tmp_path / "o"),
               timeout=20)  # before: the open waited for a writer
    _one_error(res, "faults.toml", "not a regular file")
    res = _hil("check-log", str(ROOT / "tests" / "data" / "sample_candump.log"), "--dbc", str(tmp_path), timeout=20)
    _one_error(res, "not a regular file")


# --------------------------------------------------------------- sensor faults against the scenario


def test_a_sensor_fault_on_a_channel_the_scenario_lacks_is_refused() -> None:
    sched = FaultSchedule.of(Fault("sensor_bias", at=0.1, channel=3, value=1.0))
    with pytest.raises(FaultError) as info:
        sched.validate(CODEC, channels=2)
    msg = str(info.value)
    assert "'channel' 3 is not in the scenario" in msg and "2 wheel channel(s)" in msg and "\n" not in msg
    sched.validate(CODEC, channels=3)
    sched.validate(CODEC)  # no scenario at hand: only the DBC
    FaultSchedule.of(Fault("sensor_stuck", at=0.1, channel=0)).validate(CODEC, channels=1)  # master sensor


def test_run_refuses_a_sensor_fault_on_a_channel_the_scenario_lacks(tmp_path: Path) -> None:
    """Needs hil/run/runner.py's run() to call ``faults.validate(codec, channels=sc.channels)``."""
    path = tmp_path / "f.toml"
    path.write_text('[[fault]]\nkind = "sensor_bias"\nchannel = 3\nvalue = 1.0\nat = 0.05\n')
    res = _hil("run", "--lockstep", "--scenario", "tracking-1ch", "--faults", str(path), "--duration", "0.1",
               "--out", str(tmp_path / "o"))
    _one_error(res, "f.toml", "'channel' 3 is not in the scenario")


def test_campaign_refuses_too_few_samples_instead_of_rmse_zero() -> None:
    from hil.analysis.campaign import run_campaign, run_chunk

    with pytest.raises(ConfigError, match="at least 10"):
        run_campaign(1, ["pwm"], duration=0.05, progress=False)
    with pytest.raises(ConfigError, match="tracking sample"):
        run_chunk(0, 1, "pwm", 0, 0.0001)
