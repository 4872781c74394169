"""Fault injection: the schedule format, the FaultBus and sensor hook, and what a faulted run shows."""

from __future__ import annotations

import json
from pathlib import Path

import can
import pytest

from hil.analysis.candump import load_log
from hil.bus.sim import SimHub
from hil.run.faultbus import FaultBus, SensorFaults
from hil.run.faults import Fault, FaultError, FaultSchedule, InjectionLog, load_injections
from hil.run.lockstep import run_lockstep
from hil.run.runner import run
from hil.scenarios import scenario
from hil.wire import e2e
from hil.wire.codec import Codec, load_database

CODEC = Codec(load_database())
PP = CODEC.frame_id("PlantPressures")


# ------------------------------------------------------------------------------------------------ format

GOOD_TOML = """
seed = 4
[[fault]]
kind = "drop"
message = "PlantPressures"
at = 0.5
count = 3

[[fault]]
kind = "unknown_id"
node = "ecu"
id = 0x7E5
at = 0.7
repeat = 2
every = 0.1

[[fault]]
kind = "sensor_bias"
channel = 2
value = 1.5
at = 1.0
duration = 0.2
"""


def test_toml_schedule_loads(tmp_path: Path) -> None:
    path = tmp_path / "f.toml"
    path.write_text(GOOD_TOML)
    sched = FaultSchedule.load(path, CODEC)
    assert sched.seed == 4 and len(sched.faults) == 3
    assert sched.faults[1].frame_id == 0x7E5
    ev = sched.expanded()
    assert [f.at for f in ev] == [0.5, 0.7, 0.8, 1.0]
    assert [i for i, _ in sched.for_bus("plant", CODEC)] == [0]
    assert [i for i, _ in sched.for_bus("ecu", CODEC)] == [1, 2]
    assert [i for i, _ in sched.sensor()] == [3]


def test_yaml_schedule_loads(tmp_path: Path) -> None:
    pytest.importorskip("yaml")
    path = tmp_path / "f.yaml"
    path.write_text("fault:\n  - kind: corrupt_crc\n    message: ValveCommandA\n    at: 0.3\n")
    sched = FaultSchedule.load(path, CODEC)
    assert sched.faults[0].kind == "corrupt_crc"


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("[[fault]]\nkind = \"dorp\"\nat = 1.0\n", "unknown fault kind 'dorp' (did you mean 'drop'?)"),
        ("[[fault]]\nkind = \"drop\"\nmessage = \"PlantPressures\"\nat = 1.0\ncout = 2\n",
         "unknown key 'cout' (did you mean 'count'?)"),
        ("[[fault]]\nkind = \"drop\"\nmessage = \"PlantPressures\"\n", "missing 'at'"),
        ("[[fault]]\nkind = \"drop\"\nmessage = \"PlantPressures\"\nat = -1.0\n", "before the run starts"),
        ("[[fault]]\nkind = \"drop\"\nmessage = \"PlantPresures\"\nat = 1.0\n",
         "not in the DBC (did you mean 'PlantPressures'?)"),
        ("[[fault]]\nkind = \"drop\"\nat = 1.0\n", "needs 'message'"),
        ("[[fault]]\nkind = \"drop\"\nmessage = \"PlantPressures\"\nat = \"soon\"\n", "'at' must be a finite number"),
        ("[[fault]]\nkind = \"drop\"\nmessage = \"PlantPressures\"\nat = 1.0\nrepeat = 3\n", "needs 'every'"),
        ("[[fault]]\nkind = \"wrong_dlc\"\nmessage = \"PlantPressures\"\nat = 1.0\ndlc = 8\n", "right length"),
        ("[[fault]]\nkind = \"bus_off\"\nnode = \"gateway\"\nat = 1.0\nduration = 0.1\n", "needs node"),
        ("[[fault]]\nkind = \"ecu_restart\"\nat = 1.0\n", "needs 'down' > 0"),
        ("[[fault]]\nkind = \"delay\"\nmessage = \"PlantPressures\"\nat = 1.0\n", "needs 'delay_ms' > 0"),
        ("[[fault]\nkind = \"drop\"\n", "not valid TOML"),
        ("seed = 1\n", "no faults"),
        ("[fault]\nkind = \"drop\"\n", "no faults"),
        ("[[faults]]\nkind = \"drop\"\nat = 1.0\n", "unknown top-level key(s) faults"),
    ],
)
def test_malformed_schedules_are_refused(tmp_path: Path, text: str, expected: str) -> None:
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(FaultError) as info:
        FaultSchedule.load(path, CODEC)
    msg = str(info.value)
    assert expected in msg and str(path) in msg and "\n" not in msg


def test_missing_schedule_file(tmp_path: Path) -> None:
    with pytest.raises(FaultError, match="cannot read the faults file"):
        FaultSchedule.load(tmp_path / "absent.toml")


# ------------------------------------------------------------------------------------------- FaultBus


def _frame(counter: int, name: str = "PlantPressures", value: float = 1.0) -> can.Message:
    data = CODEC.encode(name, {"MasterPressure": value} if name == "PlantPressures" else {}, counter)
    return can.Message(arbitration_id=CODEC.frame_id(name), data=data, is_extended_id=False)


def _wrapped(*faults: Fault) -> tuple[FaultBus, can.BusABC, InjectionLog]:
    hub = SimHub()
    inner, rx = hub.bus(), hub.bus()
    log = InjectionLog()
    sched = FaultSchedule.of(*faults)
    fb = FaultBus(inner, sched.for_bus("plant", CODEC), CODEC, log, "plant")
    return fb, rx, log


def _drain(bus: can.BusABC) -> list[can.Message]:
    out = []
    msg = bus.recv(0.0)
    while msg is not None:
        out.append(msg)
        msg = bus.recv(0.0)
    return out


def _send_ticks(fb: FaultBus, ticks: range) -> None:
    for k in ticks:
        fb.advance(k * 0.001)
        fb.send(_frame(k % 15))


def test_drop_burst_removes_exactly_count_frames() -> None:
    fb, rx, log = _wrapped(Fault("drop", at=0.003, message="PlantPressures", count=2))
    _send_ticks(fb, range(8))
    counters = [m.data[6] >> 4 for m in _drain(rx)]
    assert counters == [0, 1, 2, 5, 6, 7]
    assert [(r["t"], r["action"], r["counter"]) for r in log.records] == [(0.003, "dropped", 3), (0.004, "dropped", 4)]
    fb.shutdown()


def test_drop_window_and_delay_reorders() -> None:
    fb, rx, log = _wrapped(Fault("delay", at=0.002, message="PlantPressures", delay_ms=2.5))
    _send_ticks(fb, range(8))
    got = _drain(rx)
    assert [m.data[6] >> 4 for m in got] == [0, 1, 3, 4, 2, 5, 6, 7]  # released at 4.5 ms: before tick 5
    assert got[4].timestamp == pytest.approx(0.0045)
    assert log.records[0]["until"] == pytest.approx(0.0045)
    fb.shutdown()


def test_duplicate_stale_counter_crc_payload_dlc() -> None:
    fb, rx, log = _wrapped(
        Fault("duplicate", at=0.001, message="PlantPressures"),
        Fault("stale_counter", at=0.002, message="PlantPressures"),
        Fault("corrupt_crc", at=0.003, message="PlantPressures"),
        Fault("corrupt_payload", at=0.004, message="PlantPressures", bit=9),
        Fault("corrupt_payload", at=0.005, message="PlantPressures", bit=9, fix_crc=True),
        Fault("wrong_dlc", at=0.006, message="PlantPressures", dlc=5),
    )
    _send_ticks(fb, range(8))
    got = _drain(rx)
    data = [bytes(m.data) for m in got]
    assert len(got) == 9
    assert data[1] == data[2]  # duplicate
    assert data[3][6] >> 4 == 1 and e2e.crc_ok(PP, data[3])  # stale: the previous counter, a valid CRC
    assert not e2e.crc_ok(PP, data[4])  # corrupt CRC
    assert not e2e.crc_ok(PP, data[5]) and data[5][1] != bytes(_frame(4).data)[1]
    assert e2e.crc_ok(PP, data[6]) and data[6][1] != bytes(_frame(5).data)[1]  # sender-side corruption
    assert len(data[7]) == 5 and got[7].dlc == 5
    assert [r["kind"] for r in log.records] == ["duplicate", "stale_counter", "corrupt_crc", "corrupt_payload",
                                                 "corrupt_payload", "wrong_dlc"]
    fb.shutdown()


def test_inserts_and_bus_off() -> None:
    fb, rx, log = _wrapped(
        Fault("unknown_id", at=0.001, node="plant", frame_id=0x7E5),
        Fault("error_frame", at=0.002, node="plant"),
        Fault("bus_off", at=0.004, node="plant", duration=0.002),
    )
    sent_ok = 0
    for k in range(8):
        fb.advance(k * 0.001)
        try:
            fb.send(_frame(k % 15))
            sent_ok += 1
        except can.CanOperationError as err:
            assert "bus-off" in str(err)
    got = _drain(rx)
    assert sent_ok == 6
    assert [m.arbitration_id for m in got if not m.is_error_frame].count(0x7E5) == 1
    assert sum(m.is_error_frame for m in got) == 2  # inserted, and the one that announces bus-off
    actions = [r["action"] for r in log.records]
    assert actions.count("suppressed") == 2 and "bus-off left (emulated)" in actions
    fb.shutdown()


class _PlainBus(can.BusABC):
    """Stands in for an interface that cannot carry error frames (SocketCAN, real hardware)."""

    def __init__(self) -> None:
        self.sent: list[can.Message] = []
        super().__init__(channel="plain")

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self.sent.append(msg)

    def _recv_internal(self, timeout: float | None) -> tuple[None, bool]:
        return None, False


def test_error_frames_are_skipped_where_the_interface_cannot_carry_them() -> None:
    log = InjectionLog()
    inner = _PlainBus()
    sched = FaultSchedule.of(Fault("error_frame", at=0.0, node="plant"))
    fb = FaultBus(inner, sched.for_bus("plant", CODEC), CODEC, log, "plant")
    fb.send(_frame(0))
    assert [m.is_error_frame for m in inner.sent] == [False]
    assert log.records[0]["action"] == "skipped" and "cannot carry" in log.records[0]["reason"]
    fb.shutdown()


def test_sensor_faults() -> None:
    log = InjectionLog()
    sched = FaultSchedule.of(
        Fault("sensor_stuck", at=0.1, channel=1, duration=0.1),
        Fault("sensor_bias", at=0.1, channel=2, value=1.0, duration=0.1),
        Fault("sensor_drift", at=0.1, channel=3, rate=10.0, duration=0.1),
        Fault("sensor_noise", at=0.1, channel=0, sigma=0.5, duration=0.1),
    )
    hook = SensorFaults(sched.sensor(), log, seed=1)  # readings in Pa, the schedule's values in MPa
    assert hook(0.05, [1e6, 2e6, 2e6, 2e6]) == [1e6, 2e6, 2e6, 2e6]
    first = hook(0.1, [1e6, 2e6, 2e6, 2e6])
    later = hook(0.15, [1e6, 2.5e6, 2e6, 2e6])
    assert first[1] == 2e6 and later[1] == 2e6  # stuck at the reading it had
    assert later[2] == pytest.approx(3e6) and later[3] == pytest.approx(2.5e6)
    assert later[0] != 1e6
    assert hook(0.25, [1e6, 2e6, 2e6, 2e6]) == [1e6, 2e6, 2e6, 2e6]
    assert [r["action"] for r in log.records].count("started") == 4
    assert [r["action"] for r in log.records].count("ended") == 4


# --------------------------------------------------------------------------------------------- in a run


def _lockstep(tmp_path: Path, *faults: Fault, duration: float = 1.5, controller: str = "smc") -> dict:
    return run_lockstep(scenario("tracking"), controller, tmp_path, duration=duration,
                        faults=FaultSchedule.of(*faults))


def test_injections_are_found_in_the_log(tmp_path: Path) -> None:
    info = _lockstep(tmp_path, Fault("corrupt_crc", at=0.5, message="PlantPressures", repeat=3, every=0.1))
    recs = load_injections(tmp_path / "faults.jsonl")
    assert [r["t"] for r in recs] == [0.5, 0.6, 0.7] == [r["t"] for r in info["injections"]]
    log = load_log(tmp_path / "candump.log")
    bad = [(round(f.t, 6), f.data[6] >> 4) for f in log.crc_failures]
    assert bad == [(round(r["timestamp"] - log.time_origin, 6), r["counter"]) for r in recs]
    e2e_counts = info["nodes"]["ecu"]["e2e"]["PlantPressures"]["counts"]
    assert e2e_counts["ERROR"] == 3 and e2e_counts["OKSOMELOST"] == 3


def _first(log, message: str, t0: float, pred) -> float:
    t, _ = log.series(f"{message}.AliveCounter")
    names = log.codec.signal_names(message)
    cols = {n: log.series(f"{message}.{n}")[1] for n in names}
    for i in range(len(t)):
        if t[i] >= t0 - 1e-9 and pred({n: cols[n][i] for n in names}):
            return float(t[i])
    raise AssertionError(f"no {message} frame after {t0} matches")


def test_command_loss_deenergises_within_three_periods_and_resumes(tmp_path: Path) -> None:
    info = _lockstep(tmp_path, Fault("drop", at=0.8, message="ValveCommandA", duration=0.1))
    log = load_log(tmp_path / "candump.log")
    t_off = _first(log, "PlantStatusA", 0.8, lambda v: v["CommandTimeout1"] == 1 and v["Deenergised1"] == 1)
    cmd_t, _ = log.series("ValveCommandA.AliveCounter")
    last_good = max(t for t in cmd_t if t < 0.8)
    assert t_off - last_good == pytest.approx(0.031)  # 3 ECU periods + one plant tick
    t_on = _first(log, "PlantStatusA", 0.9, lambda v: v["CommandTimeout1"] == 0)
    assert 0.9 < t_on < 1.0  # back through the state machine
    plant = info["nodes"]["plant"]
    assert plant["stats"]["timeouts"] == 2  # channels 1 and 2 (ValveCommandA)
    assert plant["e2e"]["ValveCommandA"]["transitions"]["INVALID->VALID"] == 1
    assert not any(plant["safety"]["timed_out"])


@pytest.mark.parametrize("phase_ms", [0, 4, 9])
def test_sensor_loss_commands_zero_ma_within_three_periods_and_resumes(tmp_path: Path, phase_ms: int) -> None:
    at = 0.8 + phase_ms / 1000
    info = _lockstep(tmp_path, Fault("drop", at=at, message="PlantPressures", duration=0.1))
    log = load_log(tmp_path / "candump.log")
    t0 = _first(log, "ValveCommandA", at, lambda v: v["ValveMode1"] == 0 and v["CoilCurrentCmd1"] == 0)
    assert t0 - at <= 0.030 + 1e-9
    state_t, state = log.series("EcuStatusA.EcuState")
    faults_t, faults = log.series("EcuStatusA.EcuFaults")
    assert any(s == 2 and int(f) & 1 for s, f in zip(state[state_t >= t0], faults[faults_t >= t0]))
    assert state[-1] == 1 and faults[-1] == 0  # resumed, flag cleared: not latched
    ecu = info["nodes"]["ecu"]
    assert ecu["safety"]["safe_entries"] == 1 and ecu["safety"]["resumptions"] == 1
    assert ecu["safety"]["faults_seen"] & 1


def test_invalid_sensor_data_commands_zero_ma(tmp_path: Path) -> None:
    info = _lockstep(tmp_path, Fault("corrupt_crc", at=0.803, message="PlantPressures", duration=0.05))
    log = load_log(tmp_path / "candump.log")
    t0 = _first(log, "ValveCommandA", 0.803, lambda v: v["ValveMode1"] == 0)
    assert t0 - 0.803 <= 0.010 + 1e-9  # the first control step that sees the state machine INVALID
    faults_t, faults = log.series("EcuStatusA.EcuFaults")
    assert any(int(f) & 2 for f in faults[(faults_t > 0.8) & (faults_t < 0.9)])
    assert info["nodes"]["ecu"]["safety"]["state"] == 1


def test_implausible_wheel_pressure_turns_its_channel_off(tmp_path: Path) -> None:
    info = _lockstep(tmp_path, Fault("sensor_bias", at=0.803, channel=2, value=3.0, duration=0.2))
    log = load_log(tmp_path / "candump.log")
    t_off = _first(log, "ValveCommandA", 0.803, lambda v: v["ValveMode2"] == 0)
    assert t_off - 0.803 <= 0.010 + 1e-9
    t, mode1 = log.series("ValveCommandA.ValveMode1")
    assert all(mode1[(t > 0.8) & (t < 1.0)] == 1)  # the other channels go on
    t_on = _first(log, "ValveCommandA", 1.003, lambda v: v["ValveMode2"] == 1)
    assert t_on < 1.1
    assert info["nodes"]["ecu"]["stats"]["channel_off"] == 1


def test_restarts_in_lockstep(tmp_path: Path) -> None:
    info = _lockstep(tmp_path, Fault("ecu_restart", at=0.5, down=0.1), Fault("plant_restart", at=1.0, down=0.1))
    assert info["nodes"]["ecu"]["instances"] == 2 and info["nodes"]["plant"]["instances"] == 2
    actions = [(r["kind"], r["action"], r["t"]) for r in info["injections"]]
    assert actions == [("ecu_restart", "killed", 0.5), ("ecu_restart", "restarted", 0.6),
                       ("plant_restart", "killed", 1.0), ("plant_restart", "restarted", 1.1)]
    log = load_log(tmp_path / "candump.log")
    t, _ = log.series("PlantPressures.AliveCounter")
    assert not any((t > 1.0) & (t < 1.1)) and t[-1] > 1.4  # down, then back on its own time base
    assert info["nodes"]["ecu"]["safety"]["state"] == 1  # running again at the end


def test_run_writes_faults_and_events_and_e2e_blocks(tmp_path: Path) -> None:
    sched = FaultSchedule.of(Fault("duplicate", at=0.3, message="ValveCommandA"))
    summary = run(scenario("tracking-1ch"), ["smc"], tmp_path, lockstep=True, duration=0.6, faults=sched)
    assert (tmp_path / "faults.jsonl").exists() and (tmp_path / "events.jsonl").exists()
    saved = json.loads((tmp_path / "summary.json").read_text())
    for role in ("plant", "ecu"):
        assert "e2e" in saved["nodes"][role]
    counts = saved["nodes"]["plant"]["e2e"]["ValveCommandA"]["counts"]
    assert counts["REPEATED"] == 1
    assert set(counts) == {"OK", "REPEATED", "OKSOMELOST", "WRONGSEQUENCE", "ERROR", "NONEWDATA"}
    assert saved["nodes"]["ecu"]["e2e"]["PlantPressures"]["transitions"] == {"INIT->VALID": 1, "NODATA->INIT": 1}
    assert summary["controllers"]["smc"]["injections"] == {"records": 1, "events": 1}
    events = [json.loads(line) for line in (tmp_path / "events.jsonl").read_text().splitlines()]
    assert {"t": 0.3, "node": "plant", "what": "REPEATED", "where": "ValveCommandA", "detail": ""} in events


@pytest.mark.parametrize(("fault", "missing"), [
    (Fault("drop", at=0.895, message="ValveCommandA"), 1),  # the ECU's last frame of the run went out at 0.89 s
    (Fault("drop", at=0.7, message="PlantPressures", repeat=5, every=0.1), 3),  # 0.7, 0.8 in; 0.9.. past the end
])
def test_a_scheduled_fault_that_never_acted_makes_the_run_degraded(tmp_path: Path, fault: Fault, missing: int) -> None:
    """Before: `run ok` with "0 of 1 scheduled fault event(s) injected": a test of a fault that never happened."""
    summary = run(scenario("tracking-1ch"), ["smc"], tmp_path, lockstep=True, duration=0.6,
                  faults=FaultSchedule.of(fault))
    block = summary["controllers"]["smc"]
    assert block["status"] == "degraded", block["problems"]
    text = f"{missing} of {fault.repeat} scheduled fault event(s) were not injected"
    assert any(text in p for p in block["problems"])


@pytest.mark.realtime
def test_faults_in_a_real_time_run_with_an_ecu_restart(tmp_path: Path) -> None:
    from hil.run.buses import resolve_bus
    from hil.run.children import RunOptions
    from hil.run.realtime import run_realtime

    sched = FaultSchedule.of(
        Fault("corrupt_crc", at=0.5, message="PlantPressures"),
        Fault("sensor_bias", at=0.8, channel=1, value=2.0, duration=0.1),
        Fault("ecu_restart", at=1.2, down=0.3),
    )
    info = run_realtime(scenario("tracking"), "smc", tmp_path, resolve_bus("local"), duration=2.5, progress=False,
                        options=RunOptions(faults=sched))
    recs = load_injections(tmp_path / "faults.jsonl")
    kinds = [(r["kind"], r["action"]) for r in recs]
    assert ("corrupt_crc", "mutated") in kinds and ("sensor_bias", "started") in kinds
    assert ("ecu_restart", "killed") in kinds and ("ecu_restart", "restart ordered") in kinds
    killed = next(r for r in recs if r["action"] == "killed")
    log = load_log(tmp_path / "candump.log")
    t_kill = killed["timestamp"] - log.time_origin
    t_off = _first(log, "PlantStatusA", t_kill, lambda v: v["CommandTimeout1"] == 1)
    cmd_t, _ = log.series("ValveCommandA.AliveCounter")
    last_cmd = max(t for t in cmd_t if t <= t_kill)
    # The exact bound (3 ECU periods + 1 plant tick) is asserted deterministically by the lockstep fault
    # tests; here, on a shared 2-core VM, the real processes get a scheduling allowance of 2 periods.
    assert t_off - last_cmd <= 0.031 + 0.020
    assert any(t > t_kill + 0.3 for t in cmd_t)  # the standby ECU took over
    assert info["nodes"]["ecu"]["safety"]["state"] == 1
    assert info["nodes"]["ecu"]["killed_instances_not_reported"] == 1
    assert info["bus"]["broker"]["frames_dropped"] == 0
