"""The plant and ECU nodes in lockstep on python-can's virtual bus: frame rates, channels, robustness."""

from __future__ import annotations

import uuid
from collections import Counter
from collections.abc import Callable
from pathlib import Path

import can
import pytest

from hil.nodes import EcuNode, PlantNode
from hil.run.lockstep import run_lockstep
from hil.scenarios import scenario
from hil.sim.kernel import Schedule, simulate
from hil.wire.codec import Codec, load_database

CODEC = Codec(load_database())


def _buses(n: int) -> list[can.BusABC]:
    channel = f"test-{uuid.uuid4().hex}"
    return [can.Bus(interface="virtual", channel=channel, preserve_timestamps=True) for _ in range(n)]


def _lockstep(sc_name: str, controller: str, ticks: int, garbage: bool = False):
    sc = scenario(sc_name)
    pbus, ebus, rbus, xbus = _buses(4)
    frames: Counter[str] = Counter()
    times: dict[str, list[float]] = {}
    try:
        plant = PlantNode(pbus, CODEC, sc)
        ecu = EcuNode(ebus, CODEC, sc.channels, controller)

        def foreign(k: int, t: float) -> None:
            if garbage and k % 7 == 0:  # foreign IDs, bad CRC, wrong length: counted, never fatal
                xbus.send(can.Message(arbitration_id=0x200, data=b"\xff" * 8, is_extended_id=False))
                xbus.send(can.Message(arbitration_id=0x100, data=b"\x00" * 3, is_extended_id=False))
                xbus.send(can.Message(arbitration_id=0x7FF, data=b"", is_extended_id=False))

        def record(k: int, t: float) -> None:
            msg = rbus.recv(0.0)
            while msg is not None:
                name = CODEC.name_of(msg.arbitration_id)
                if name is not None and msg.dlc == 8:
                    frames[name] += 1
                    times.setdefault(name, []).append(msg.timestamp)
                msg = rbus.recv(0.0)

        simulate(Schedule.from_codec(CODEC), ticks, before=foreign, ecu=lambda j, t: ecu.step(t),
                 plant=lambda k, t: plant.step(t), after=record)
    finally:
        for bus in (pbus, ebus, rbus, xbus):
            bus.shutdown()
    return plant, ecu, frames, times


def test_frame_rates_three_channels() -> None:
    plant, ecu, frames, times = _lockstep("tracking", "smc", 1000)
    assert frames == {
        "PlantPressures": 1000,
        "PlantStatusA": 100,
        "PlantStatusB": 100,
        "AmbientTemperature": 10,
        "ValveCommandA": 100,
        "ValveCommandB": 100,
        "EcuStatusA": 100,
        "EcuStatusB": 100,
        "BrakePressureDemand": 100,
        "BrakePressureDemandNext": 100,
    }
    assert times["PlantPressures"][1] - times["PlantPressures"][0] == pytest.approx(0.001)
    assert times["ValveCommandA"][1] - times["ValveCommandA"][0] == pytest.approx(0.010)
    assert ecu.state == 1 and ecu.faults == 0  # running, no sensor timeout
    # the first frame of each command message only moves its receiver NODATA -> INIT; the rest are used
    assert plant.stats["rx_used"] == 198 and not any(plant.timed_out)
    assert plant.receiver("ValveCommandA").summary()["transitions"] == {"INIT->VALID": 1, "NODATA->INIT": 1}


def test_one_channel_sends_no_b_frames() -> None:
    _, _, frames, _ = _lockstep("tracking-1ch", "smc", 200)
    assert "PlantStatusB" not in frames and "ValveCommandB" not in frames and "EcuStatusB" not in frames
    assert frames["PlantPressures"] == 200 and frames["ValveCommandA"] == 20


def test_bad_frames_are_counted_not_fatal() -> None:
    plant, ecu, frames, _ = _lockstep("tracking", "smc", 300, garbage=True)
    assert frames["PlantPressures"] == 300
    assert plant.stats["rx_crc_errors"] > 0
    assert ecu.stats["rx_decode_errors"] > 0 and ecu.stats["rx_unknown"] > 0
    assert ecu.state == 1


def test_plant_times_out_without_commands() -> None:
    sc = scenario("tracking")
    pbus, rbus = _buses(2)
    try:
        plant = PlantNode(pbus, CODEC, sc, command_timeout_s=0.05)
        for k in range(20):
            plant.step(k * 0.001)
        assert all(plant.timed_out)
        last = None
        msg = rbus.recv(0.0)
        while msg is not None:
            if msg.arbitration_id == CODEC.frame_id("PlantStatusA"):
                last = CODEC.decode(msg.arbitration_id, bytes(msg.data))[1]
            msg = rbus.recv(0.0)
        assert last is not None and last["CommandTimeout1"] == 1 and last["Deenergised1"] == 1
    finally:
        pbus.shutdown()
        rbus.shutdown()


def test_lockstep_log_is_deterministic(tmp_path: Path) -> None:
    sc = scenario("tracking").with_(seed=7)
    run_lockstep(sc, "smc", tmp_path / "a", duration=0.3)
    run_lockstep(sc, "smc", tmp_path / "b", duration=0.3)
    a = (tmp_path / "a" / "candump.log").read_text()
    assert a == (tmp_path / "b" / "candump.log").read_text()
    assert a.splitlines()[0].startswith("(0.000000) vcan0 ")


def test_plant_integrates_skipped_ticks_and_keeps_its_clock() -> None:
    sc = scenario("tracking")
    pbus, rbus = _buses(2)
    try:
        plant = PlantNode(pbus, CODEC, sc)
        for k in (0, 1, 2, 30, 31):  # deadlines 3..29 were missed by the driving loop
            plant.step(k * 0.001)
        assert plant.plant.ticks == 32 and plant.ticks == 5
        assert plant.stats["ticks_caught_up"] == 27
        names = []
        msg = rbus.recv(0.0)
        while msg is not None:
            names.append(CODEC.name_of(msg.arbitration_id))
            msg = rbus.recv(0.0)
        assert names.count("PlantPressures") == 5
        assert names.count("PlantStatusA") == 2  # slot 0, then slot 3 at its first tick run
    finally:
        pbus.shutdown()
        rbus.shutdown()


# ------------------------------------------------------------------------------ property tests: bad input

from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from hil.bus.sim import SimHub  # noqa: E402
from hil.wire import e2e  # noqa: E402

_RANDOM_FRAME = st.tuples(
    st.just("random"),
    st.sampled_from([0x100, 0x110, 0x111, 0x120, 0x200, 0x201, 0x210, 0x211, 0x000, 0x7FF, 0x7F0, 0x123]),
    st.binary(min_size=0, max_size=8),
    st.sampled_from(["data", "extended", "remote", "error"]),
)
_POISON = st.tuples(st.just("poison"), st.sampled_from(["crc", "repeated", "sequence", "length", "counter15"]))
_EVENTS = st.lists(
    st.one_of(st.just(("good",)), st.just(("step",)), _POISON, _RANDOM_FRAME), min_size=1, max_size=120
)


class _Injector:
    """Sends frames of one message the way a sender, or a faulty one, would; tracks what the receiver saw."""

    def __init__(self, bus: can.BusABC, name: str, good: dict[str, float], poison: dict[str, float]) -> None:
        self.bus, self.name, self.good, self.poison = bus, name, good, poison
        self.fid = CODEC.frame_id(name)
        self.last_seen: int | None = None  # the receiver's last counter (any frame with a valid CRC)
        self.sent = 0

    def _send(self, data: bytes, **kw: object) -> None:
        self.bus.send(can.Message(arbitration_id=self.fid, data=data, is_extended_id=False, check=False, **kw))
        self.sent += 1

    def good_frame(self) -> None:
        c = 0 if self.last_seen is None else e2e.next_counter(self.last_seen)
        self._send(CODEC.encode(self.name, self.good, c))
        self.last_seen = c

    def poison_frame(self, kind: str) -> None:
        last = 0 if self.last_seen is None else self.last_seen
        if kind == "repeated" and self.last_seen is not None:
            self._send(CODEC.encode(self.name, self.poison, last))
        elif kind == "sequence":
            c = (last + 5) % 15
            self._send(CODEC.encode(self.name, self.poison, c))
            self.last_seen = c
        elif kind == "length":
            self._send(CODEC.encode(self.name, self.poison, e2e.next_counter(last))[:7])
        elif kind == "counter15":
            buf = bytearray(CODEC.encode(self.name, self.poison, 0))
            buf[6] |= 0xF0
            buf[7] = e2e.profile11_crc(self.fid, bytes(buf[:7]))
            self._send(bytes(buf))
        else:  # crc
            buf = bytearray(CODEC.encode(self.name, self.poison, e2e.next_counter(last)))
            buf[7] ^= 0x5A
            self._send(bytes(buf))

    def random_frame(self, fid: int, data: bytes, kind: str) -> None:
        if kind == "error":
            msg = can.Message(is_error_frame=True, arbitration_id=0, data=data, check=False)
        elif kind == "remote":
            msg = can.Message(arbitration_id=fid, is_remote_frame=True, dlc=len(data), check=False)
        else:
            msg = can.Message(arbitration_id=fid, data=data, is_extended_id=kind == "extended", check=False)
        self.bus.send(msg)
        self.sent += 1
        if fid == self.fid and kind == "data" and len(data) == 8 and e2e.crc_ok(fid, data) and data[6] >> 4 <= 14:
            self.last_seen = data[6] >> 4  # a random frame that happens to be well-formed moves the counter


_SC1 = scenario("tracking-1ch")


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(events=_EVENTS)
def test_random_and_bad_frames_never_crash_the_ecu_nor_reach_its_law(events: list) -> None:  # type: ignore[type-arg]
    hub = SimHub()
    with hub.bus() as ecu_bus, hub.bus() as tx:
        _ecu_case(events, ecu_bus, tx)


def _feed(inj: _Injector, events: list, step: Callable[[float], None], period: float) -> None:  # type: ignore[type-arg]
    """Play a drawn event list: frames into the node's bus, "step" events as node periods, one more at the end."""
    t = 0.0
    for ev in events:
        if ev[0] == "good":
            inj.good_frame()
        elif ev[0] == "poison":
            inj.poison_frame(ev[1])
        elif ev[0] == "random":
            inj.random_frame(ev[1], ev[2], ev[3])
        else:
            step(t)
            t += period
    step(t)


class _Demand:
    """The rig's side for an ECU under test: one good BrakePressureDemand and ...Next pair per period."""

    def __init__(self, bus: can.BusABC, demand_MPa: float = 1.4) -> None:
        self.inj = [_Injector(bus, "BrakePressureDemand", {"PressureDemand1": demand_MPa, "RigState": 1}, {}),
                    _Injector(bus, "BrakePressureDemandNext", {"PressureDemandNext1": demand_MPa}, {})]

    @property
    def sent(self) -> int:
        return sum(i.sent for i in self.inj)

    def __call__(self) -> None:
        for i in self.inj:
            i.good_frame()


def _ecu_case(events: list, ecu_bus: can.BusABC, tx: can.BusABC) -> None:  # type: ignore[type-arg]
    ecu = EcuNode(ecu_bus, CODEC, _SC1.channels, "smc")
    seen: list = []
    real_step = ecu.ctrls[0].step

    def spy(meas):  # type: ignore[no-untyped-def]
        seen.append(meas)
        return real_step(meas)

    ecu.ctrls[0].step = spy  # type: ignore[method-assign]
    inj = _Injector(tx, "PlantPressures", {"MasterPressure": 3.0, "WheelPressure1": 1.5},
                    {"MasterPressure": 9.9, "WheelPressure1": 9.87})
    demand = _Demand(tx)

    def step(t: float) -> None:
        demand()
        ecu.step(t)

    _feed(inj, events, step, 0.01)
    for meas in seen:
        assert meas.pm == pytest.approx(3.0e6) and meas.pw == pytest.approx(1.5e6)
        assert meas.pw_ref == pytest.approx(1.4e6)
    assert ecu.stats["rx"] == inj.sent + demand.sent  # every frame was looked at, none was fatal


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(events=_EVENTS)
def test_random_and_bad_frames_never_crash_the_plant_nor_reach_its_valves(events: list) -> None:  # type: ignore[type-arg]
    hub = SimHub()
    with hub.bus() as plant_bus, hub.bus() as tx:
        _plant_case(events, plant_bus, tx)


def _plant_case(events: list, plant_bus: can.BusABC, tx: can.BusABC) -> None:  # type: ignore[type-arg]
    plant = PlantNode(plant_bus, CODEC, _SC1)
    applied: list = []
    real_apply = plant.plant.apply

    def spy(commands):  # type: ignore[no-untyped-def]
        applied.extend(commands)
        return real_apply(commands)

    plant.plant.apply = spy  # type: ignore[method-assign]
    inj = _Injector(tx, "ValveCommandA", {"ValveMode1": 1, "CoilCurrentCmd1": 500.0},
                    {"ValveMode1": 2, "CoilCurrentCmd1": 1234.5, "PwmDuty1": 77})
    _feed(inj, events, plant.step, 0.001)
    for cmd in applied:
        assert cmd.current in (0.0, pytest.approx(0.5)) and cmd.duty == 0.0
    assert plant.stats["rx"] == inj.sent


def test_the_property_is_not_vacuous() -> None:
    """Good frames reach the law and the valves; each kind of poison right after them does not."""
    for kind in ("crc", "repeated", "sequence", "length", "counter15"):
        events = [("good",), ("good",), ("step",), ("poison", kind), ("step",), ("good",), ("good",), ("good",),
                  ("step",), ("poison", kind), ("poison", kind), ("step",)]
        hub = SimHub()
        with hub.bus() as ebus, hub.bus() as tx:
            ecu = EcuNode(ebus, CODEC, _SC1.channels, "smc")
            seen: list = []
            real = ecu.ctrls[0].step
            ecu.ctrls[0].step = lambda m, real=real, seen=seen: (seen.append(m), real(m))[1]  # type: ignore[method-assign]
            inj = _Injector(tx, "PlantPressures", {"MasterPressure": 3.0, "WheelPressure1": 1.5},
                            {"MasterPressure": 9.9, "WheelPressure1": 9.87})
            demand = _Demand(tx)
            for i, ev in enumerate(events):
                if ev[0] == "good":
                    inj.good_frame()
                elif ev[0] == "poison":
                    inj.poison_frame(ev[1])
                else:
                    demand()
                    ecu.step(i * 0.01)
            assert seen and all(m.pw == pytest.approx(1.5e6) for m in seen), kind


@settings(max_examples=300, deadline=None)
@given(fid=st.integers(0, 0x7FF), data=st.binary(min_size=0, max_size=8))
def test_codec_decode_of_any_frame_is_values_or_a_codec_error(fid: int, data: bytes) -> None:
    from hil.errors import CodecError

    try:
        name, values = CODEC.decode(fid, data)
    except CodecError:
        assert CODEC.name_of(fid) is None or len(data) != 8
    else:
        assert name == CODEC.name_of(fid) and len(data) == 8
        assert all(v == v for v in values.values())  # never NaN: integers times a scale


def _step_both(plant: PlantNode, ecu: EcuNode, ticks: range, ecu_until: int | None = None) -> None:
    """Plant ticks of 1 ms, the ECU every 10th of them (up to tick ``ecu_until``), in lockstep order."""
    for k in ticks:
        if k % 10 == 0 and (ecu_until is None or k <= ecu_until):
            ecu.step(k * 0.001)
        plant.step(k * 0.001)


def test_a_stall_of_the_plant_itself_is_not_a_command_timeout() -> None:
    """Commands that queued up while the plant process was stalled count from when they are read."""
    hub = SimHub()
    with hub.bus() as pbus, hub.bus() as ebus:
        plant = PlantNode(pbus, CODEC, _SC1)
        ecu = EcuNode(ebus, CODEC, _SC1.channels, "smc")
        _step_both(plant, ecu, range(100))
        assert not any(plant.timed_out)
        for k in range(100, 140, 10):  # the plant misses 40 ms; the ECU keeps sending
            ecu.step(k * 0.001)
        plant.step(0.140)
        assert not any(plant.timed_out) and plant.stats["timeouts"] == 0


class _Late(can.BusABC):  # type: ignore[misc]
    """A bus whose received frames are not visible yet while ``hold`` (a real bus's reader thread that has not
    pulled them from the socket when the stalled process runs again)."""

    def __init__(self, inner: can.BusABC) -> None:
        super().__init__(channel="late")
        self.inner = inner
        self.hold = False

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self.inner.send(msg, timeout)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        return (None if self.hold else self.inner.recv(0.0)), False

    def shutdown(self) -> None:
        self.inner.shutdown()


@pytest.mark.parametrize("stall_ms", [40, 60])
def test_a_stall_of_the_plant_is_not_taken_for_lost_commands_when_they_come_late(stall_ms: int) -> None:
    """The same stall when the queued commands become visible only a tick after the plant runs again: its
    receivers must not count the cycles it could not watch as empty (which made ValveCommandA INVALID and
    timed the channels out, opening every valve), and the command timeout must not count the stall."""
    hub = SimHub()
    with hub.bus() as inner, hub.bus() as ebus:
        pbus = _Late(inner)
        plant = PlantNode(pbus, CODEC, _SC1)
        ecu = EcuNode(ebus, CODEC, _SC1.channels, "smc")
        _step_both(plant, ecu, range(200))
        assert not any(plant.timed_out)
        for k in range(200, 200 + stall_ms, 10):  # the plant misses stall_ms; the ECU keeps sending
            ecu.step(k * 0.001)
        pbus.hold = True
        plant.step((200 + stall_ms) * 0.001)  # runs again before its bus shows the queued frames
        pbus.hold = False
        _step_both(plant, ecu, range(201 + stall_ms, 260 + stall_ms))
        transitions = plant.receiver("ValveCommandA").transitions
        assert plant.stats["timeouts"] == 0 and not any(plant.timed_out), plant.events
        assert "VALID->INVALID" not in transitions, transitions
        assert plant.stats["own_stalls"] == 1


def test_demand_loss_is_a_safe_state_and_the_ecu_resumes() -> None:
    """A demand that stops is handled as lost sensors: 0 mA, EcuFaults bit 4, then back on valid frames."""
    from hil.nodes.base import FAULT_DEMAND_LOST, STATE_RUN, STATE_SAFE

    hub = SimHub()
    with hub.bus() as ebus, hub.bus() as tx:
        ecu = EcuNode(ebus, CODEC, 1, "smc")
        pp = _Injector(tx, "PlantPressures", {"MasterPressure": 3.0, "WheelPressure1": 1.0}, {})
        demand = _Demand(tx, 0.8)  # below the wheel pressure: the law must close the valve (current > 0)
        states, currents = [], []
        for period in range(30):
            for _ in range(10):
                pp.good_frame()
            if not 10 <= period < 15:  # the rig's demand stops for five periods
                demand()
            ecu.step(period * 0.01)
            states.append(ecu.state)
            currents.append(ecu.commands[0].current)
        assert states[9] == STATE_RUN and currents[9] > 0.0
        assert STATE_SAFE in states[10:16] and ecu.faults_seen & FAULT_DEMAND_LOST
        safe = [i for i, s in enumerate(states) if s == STATE_SAFE]
        assert all(currents[i] == 0.0 for i in safe)
        assert states[-1] == STATE_RUN and ecu.stats["resumptions"] == 1 and ecu.stats["demand_safe_entries"] == 1


def test_a_plant_lagging_after_a_long_stall_ages_its_commands_once() -> None:
    """After a stall longer than a catch-up call can integrate, the commands' age is shifted by the stall once,
    not again on every tick while the plant catches up: a dead ECU still times out one limit after the stall."""
    hub = SimHub()
    with hub.bus() as pbus, hub.bus() as ebus:
        plant = PlantNode(pbus, CODEC, _SC1)
        ecu = EcuNode(ebus, CODEC, _SC1.channels, "smc")
        _step_both(plant, ecu, range(200), ecu_until=190)  # the ECU dies after tick 190
        assert not any(plant.timed_out)
        stall = 300  # six times what one catch-up call integrates (PlantNode.MAX_CATCH_UP)
        k = 200 + stall
        while not any(plant.timed_out) and k < 200 + stall + 200:
            plant.step(k * 0.001)
            k += 1
        limit = plant.timeout_ticks
        # the last command came at tick 190; not aged by the stall, it times out `limit` ticks after the stall
        assert k - 1 <= 190 + stall + limit + 2, (k - 1, 190 + stall + limit)
