"""Real time's ways of shortening the ECU's path from sensor frame to command, and that none changes what it does.

* ``EcuNode.prefetch``: between steps the ECU takes its frames as they come (the loop's ``idle``), so that at
  its deadline only the newest frame is left to take. The frames and their order are the ones its drain would
  have taken, so every output must be the same as without it.
* ``Node.hand_over``: after the frame the other side waits for, the node yields its CPU to the bus relay.
* ``Node.wait_for_frame`` polls (and yields) instead of sleeping in the bus's poll.
* ``PeriodicLoop(idle=...)``: the loop hands its waiting time to ``idle`` and still keeps its deadlines.
"""

from __future__ import annotations

import time
from collections import deque
from typing import Any

import can
import pytest

import hil.nodes.base as node_base
from hil.bus.sim import SimHub
from hil.nodes import EcuNode, PlantNode
from hil.run.rt import PeriodicLoop
from hil.scenarios import scenario
from hil.wire.codec import Codec, load_database

CODEC = Codec(load_database())


class _Tap(can.BusABC):  # type: ignore[misc]
    """Passes through; keeps the bytes of every frame sent (what the ECU put on the bus)."""

    def __init__(self, inner: can.BusABC) -> None:
        self.inner = inner
        self.sent: list[tuple[int, bytes]] = []
        super().__init__(channel="tap")

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self.sent.append((msg.arbitration_id, bytes(msg.data)))
        self.inner.send(msg)

    def recv(self, timeout: float | None = None) -> can.Message | None:
        return self.inner.recv(timeout)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        return self.inner.recv(timeout), False


def _twin(prefetch: bool, seconds: float = 4.0, bad_every: int = 0) -> tuple[EcuNode, _Tap]:
    """Plant and ECU in lockstep order; with ``prefetch`` the ECU takes each plant frame as soon as it is on the
    bus, as in real time, for the step that comes next. ``bad_every``: every that many ticks a wheel reading far
    out of range (an implausible frame, a channel turned off and on again)."""
    sc = scenario("tracking")
    hub = SimHub()
    pbus, ebus = hub.bus(), hub.bus()
    tap = _Tap(ebus)
    plant = PlantNode(pbus, CODEC, sc)
    if bad_every:
        def poison(t_s: float, readings: list[float]) -> list[float]:
            k = int(round(t_s * 1000))
            return [r * 40.0 if j == 2 and k % bad_every == 0 else r for j, r in enumerate(readings)]
        plant.sensor_hook = poison
    ecu = EcuNode(tap, CODEC, sc.channels, "smc-lpd")
    end = 10 * int(round(sc.node_time(seconds) * 100))  # the run ends with an ECU step: nothing taken is left
    for k in range(end):
        if k % 10 == 0:
            ecu.step(k * 0.001)
        plant.step(k * 0.001)
        if prefetch:
            ecu.prefetch((k // 10 + 1) * 0.010, 0.0)
    ecu.step(end * 0.001)
    for bus in (pbus, ebus, tap):
        bus.shutdown()
    return ecu, tap


def _outputs(ecu: EcuNode, tap: _Tap) -> dict[str, Any]:
    return {"sent": tap.sent, "events": ecu.events, "stats": dict(ecu.stats), "faults_seen": ecu.faults_seen,
            "state": ecu.state, "safety": ecu.safety()}


@pytest.mark.parametrize("bad_every", [0, 997])
def test_taking_frames_ahead_changes_nothing_the_ecu_sends_or_reports(bad_every: int) -> None:
    plain = _outputs(*_twin(False, bad_every=bad_every))
    ahead = _outputs(*_twin(True, bad_every=bad_every))
    assert len(plain["sent"]) > 1000
    if bad_every:
        assert any(e[1] == "IMPLAUSIBLE" for e in plain["events"]), "the poisoned readings were not seen"
    for key in plain:
        assert ahead[key] == plain[key], key


def test_the_comparison_sees_a_prefetch_that_forgets_the_period(monkeypatch: pytest.MonkeyPatch) -> None:
    # The check above can fail: a prefetch whose frames the step then discards (the period's state reset at
    # the step, as before prefetch existed) leaves the ECU without fresh readings, and it goes safe.
    plain = _outputs(*_twin(False, seconds=2.0))

    def forgetful(self: EcuNode, t_s: float) -> bool:
        return self.diag is None or self.diag.calibration is None  # takes frames, opens no period

    monkeypatch.setattr(EcuNode, "_prefetching", forgetful)
    ahead = _outputs(*_twin(True, seconds=2.0))
    assert ahead["sent"] != plain["sent"]


def test_the_node_yields_after_the_frames_its_peer_waits_for(monkeypatch: pytest.MonkeyPatch) -> None:
    yields: list[int] = []
    monkeypatch.setattr(node_base, "_give_way", lambda: yields.append(1))
    hub = SimHub()
    pbus, ebus = hub.bus(), hub.bus()
    for channels, last in ((3, "ValveCommandB"), (1, "ValveCommandA")):
        ecu = EcuNode(ebus, CODEC, channels, "smc-lpd")
        assert ecu.peer_waits_for() == frozenset({last})
    plant = PlantNode(pbus, CODEC, scenario("tracking"))
    assert plant.peer_waits_for() == frozenset({"PlantPressures"})
    ecu = EcuNode(ebus, CODEC, 3, "smc-lpd")
    for k in range(40):
        if k % 10 == 0:
            ecu.step(k * 0.001)
        plant.step(k * 0.001)
    assert not yields  # lockstep: no hand-over unless real time asks for it
    ecu.hand_over = ecu.peer_waits_for()
    sent_before = ecu.stats["tx"]
    for k in range(40, 80):
        if k % 10 == 0:
            ecu.step(k * 0.001)
        plant.step(k * 0.001)
    assert len(yields) == 4  # once per period, after ValveCommandB, not for the period's other frames
    assert ecu.stats["tx"] - sent_before == 4 * 4
    plant.hand_over = plant.peer_waits_for()
    yields.clear()
    sent_before = plant.stats["tx"]
    for k in range(80, 100):
        plant.step(k * 0.001)
    assert len(yields) == 20  # once per PlantPressures frame, not for the tick's other frames
    assert plant.stats["tx"] - sent_before > 20


class _Delayed(can.BusABC):  # type: ignore[misc]
    """Hands out each queued frame only once ``delay_s`` of wall time has passed since it was queued."""

    def __init__(self, delay_s: float) -> None:
        self.delay_s = delay_s
        self.queue: deque[tuple[float, can.Message]] = deque()
        self.recv_timeouts: list[float | None] = []
        super().__init__(channel="delayed")

    def put(self, msg: can.Message) -> None:
        self.queue.append((time.perf_counter() + self.delay_s, msg))

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        pass

    def recv(self, timeout: float | None = None) -> can.Message | None:
        self.recv_timeouts.append(timeout)
        if self.queue and self.queue[0][0] <= time.perf_counter():
            return self.queue.popleft()[1]
        return None

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        return self.recv(timeout), False


def _pressures_frame(stamp: float) -> can.Message:
    hub = SimHub()
    pbus, rx = hub.bus(), hub.bus()
    plant = PlantNode(pbus, CODEC, scenario("tracking"))
    plant.step(0.0)
    fid = CODEC.database.get_message_by_name("PlantPressures").frame_id
    while (msg := rx.recv(0.0)) is not None:
        if msg.arbitration_id == fid:
            msg.timestamp = stamp
            return msg
    raise AssertionError("the plant sent no PlantPressures frame")


@pytest.mark.parametrize("wait_s, delay_s, arrives", [(0.050, 0.003, True), (0.002, 0.020, False)])
def test_waiting_for_the_fresh_frame_polls_until_it_comes_or_the_wait_ends(
        wait_s: float, delay_s: float, arrives: bool) -> None:
    bus = _Delayed(delay_s)
    ecu = EcuNode(bus, CODEC, 3, "smc-lpd")
    fid = CODEC.database.get_message_by_name("PlantPressures").frame_id
    bus.put(_pressures_frame(stamp=100.0))
    t0 = time.perf_counter()
    got = ecu.wait_for_frame(0.0, fid, stamped_after=99.9995, wait_s=wait_s)
    took = time.perf_counter() - t0
    assert got is arrives
    assert ecu.stats["rx_waits_in_vain"] == (0 if arrives else 1)
    assert ecu.stats["rx"] == (1 if arrives else 0)
    assert set(bus.recv_timeouts) == {0.0}  # polled, never a blocking wait in the bus
    if arrives:
        assert delay_s <= took < wait_s
    else:
        assert wait_s <= took < delay_s


def test_the_loop_hands_its_waiting_time_to_idle_and_keeps_its_deadlines() -> None:
    calls: list[tuple[float, float, int]] = []
    steps: list[tuple[int, float, int]] = []
    clock = time.perf_counter_ns

    def idle(t_s: float, wait_s: float) -> bool:
        calls.append((t_s, wait_s, clock()))
        time.sleep(min(wait_s, 0.001))
        return True

    period = 0.010
    loop = PeriodicLoop(period, fifo=False, name="test")
    stats = loop.run(lambda k, t: steps.append((k, t, clock())) and None, ticks=8, idle=idle)
    assert stats["ticks"] == 8 and stats["overruns"] == 0, stats
    assert len(calls) > 8 * 3  # blocking calls while far from the deadline, polls during the spin
    for k, t, at in steps[1:]:  # the first deadline is the loop's start: nothing to wait for
        before = [c for c in calls if steps[k - 1][2] < c[2] < at]
        assert before, f"no idle call before step {k}"
        assert {c[0] for c in before} == {t}, "idle was told another step's time"
        # a blocking call never reaches into the spin (the bus's poll may round its timeout up to a ms)
        deadline_ns = loop.start_ns + k * loop.period_ns
        for _, wait_s, start_ns in before:
            if wait_s > 0:
                assert start_ns + wait_s * 1e9 <= deadline_ns - loop.margin_ns - 1_000_000


def test_an_idle_with_nothing_to_do_is_not_called_again_before_the_next_deadline() -> None:
    calls: list[float] = []

    def idle(t_s: float, wait_s: float) -> bool:
        calls.append(t_s)
        return False

    loop = PeriodicLoop(0.010, fifo=False, name="test")
    stats = loop.run(lambda k, t: None, ticks=5, idle=idle)
    assert stats["overruns"] == 0
    assert calls == [k * loop.period_ns * 1e-9 for k in range(1, 5)]  # once per wait; the first deadline is the start
