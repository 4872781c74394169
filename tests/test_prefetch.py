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


def test_taking_frames_ahead_during_the_calibration_routine_changes_nothing() -> None:
    # The UDS calibration routine has the valves and its own frames: the ECU takes none ahead while it runs
    # (without that guard the routine ended with status 4, aborted, instead of 2, completed).
    import struct

    from udsoncan.client import Client

    from hil.run.diaglink import LockstepIsoTpConnection, LockstepRig, client_config

    def routine(ahead: bool) -> tuple[Any, ...]:
        rig = LockstepRig(scenario("calibration"), "ol-lpd")
        plain_tick = rig.tick

        def tick() -> None:
            plain_tick()
            if ahead:
                every = rig.schedule.every
                rig.ecu.prefetch(((rig.k - 1) // every + 1) * every * rig.schedule.tick, 0.0)

        rig.tick = tick  # type: ignore[method-assign]
        sent: list[tuple[int, bytes]] = []
        send = rig.ecu.bus.send

        def tap(msg: can.Message, timeout: float | None = None) -> None:
            sent.append((msg.arbitration_id, bytes(msg.data)))
            send(msg, timeout)

        rig.ecu.bus.send = tap  # type: ignore[method-assign]
        rig.advance(0.3)
        with Client(LockstepIsoTpConnection(rig), config=client_config()) as c:  # type: ignore[arg-type]
            c.change_session(3)
            c.start_routine(0x0301)
            for _ in range(60):
                rig.advance(0.5)
                c.tester_present()
                res = c.get_routine_result(0x0301).service_data.routine_status_record
                if res[0] != 1:
                    break
            rig.advance(0.5)
        while rig.k % rig.schedule.every:
            rig.tick()
        rig.ecu.step(rig.t)
        return res[0], struct.unpack(">2f", res[1:9]), sent, list(rig.ecu.events), dict(rig.ecu.stats)

    plain, ahead = routine(False), routine(True)
    assert plain[0] == 2, plain[:2]  # completed
    assert ahead == plain


class _Flaky(can.BusABC):  # type: ignore[misc]
    """Raises on the first ``fail`` receives (all of them with ``fail=-1``), then passes through."""

    def __init__(self, inner: can.BusABC, fail: int) -> None:
        self.inner, self.fail = inner, fail
        super().__init__(channel="flaky")

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self.inner.send(msg)

    def recv(self, timeout: float | None = None) -> can.Message | None:
        if self.fail:
            self.fail -= 1
            raise can.CanOperationError("the bus failed")
        return self.inner.recv(timeout)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        return self.recv(timeout), False


@pytest.mark.parametrize("fail", [1, -1])
def test_a_bus_error_met_ahead_is_counted_once_as_the_drain_would(fail: int) -> None:
    counts = []
    for ahead in (False, True):
        ecu = EcuNode(_Flaky(SimHub().bus(), fail), CODEC, 1, "smc-lpd")
        for period in range(3):
            if ahead:
                for _ in range(5):  # a loop calls idle again and again while it waits
                    ecu.prefetch(period * 0.010, 0.0)
            ecu.step(period * 0.010)
        counts.append(ecu.stats["rx_bus_errors"])
        ecu.bus.shutdown()
    assert counts[1] == counts[0] == (1 if fail == 1 else 3), counts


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


class _Clock:
    """A simulated perf_counter for wait_for_frame: each poll costs ``poll_cost_s``, a blocking wait its time."""

    def __init__(self, poll_cost_s: float = 20e-6) -> None:
        self.now = 1000.0
        self.poll_cost_s = poll_cost_s

    def perf_counter(self) -> float:
        return self.now


class _Delayed(can.BusABC):  # type: ignore[misc]
    """Hands out its frame once ``delay_s`` of simulated time has passed; waits like a real bus."""

    def __init__(self, clock: _Clock, delay_s: float) -> None:
        self.clock = clock
        self.due = clock.now + delay_s
        self.msg: can.Message | None = None
        self.recv_timeouts: list[float | None] = []
        super().__init__(channel="delayed")

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        pass

    def recv(self, timeout: float | None = None) -> can.Message | None:
        self.recv_timeouts.append(timeout)
        clock = self.clock
        if not timeout:
            clock.now += clock.poll_cost_s
        elif self.msg is not None and self.due <= clock.now + timeout:
            clock.now = max(clock.now, self.due)
        else:
            clock.now += timeout
        if self.msg is not None and self.due <= clock.now:
            msg, self.msg = self.msg, None
            return msg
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


@pytest.mark.parametrize("wait_s, delay_s, arrives", [(0.0006, 0.0001, True), (0.0006, 0.0004, True),
                                                     (0.0006, 0.0009, False), (0.0001, 0.0004, False)])
def test_waiting_for_the_fresh_frame_polls_then_waits_until_it_comes_or_the_wait_ends(
        monkeypatch: pytest.MonkeyPatch, wait_s: float, delay_s: float, arrives: bool) -> None:
    clock = _Clock()
    monkeypatch.setattr(node_base, "time", clock)  # the node's clock only; the test's own time is untouched
    yields: list[float] = []
    monkeypatch.setattr(node_base, "_give_way", lambda: yields.append(clock.now))
    bus = _Delayed(clock, delay_s)
    ecu = EcuNode(bus, CODEC, 3, "smc-lpd")
    fid = CODEC.database.get_message_by_name("PlantPressures").frame_id
    bus.msg = _pressures_frame(stamp=100.0)
    t0 = clock.now
    got = ecu.wait_for_frame(0.0, fid, stamped_after=99.9995, wait_s=wait_s)
    took = clock.now - t0
    assert got is arrives
    assert ecu.stats["rx_waits_in_vain"] == (0 if arrives else 1)
    assert ecu.stats["rx"] == (1 if arrives else 0)
    poll_window = min(wait_s, node_base.WAIT_POLL_S)
    polls = [t for t in bus.recv_timeouts if t == 0.0]
    blocking = [t for t in bus.recv_timeouts if t != 0.0]
    # it polls first, yielding after each empty poll, for the poll window and no longer...
    assert polls and bus.recv_timeouts[: len(polls)] == polls
    assert len(yields) == len(polls) - (1 if delay_s < poll_window and arrives else 0)
    assert len(polls) <= poll_window / clock.poll_cost_s + 2
    if delay_s < poll_window:
        assert not blocking  # ... a frame that comes meanwhile is taken by a poll
    elif wait_s > poll_window:
        # ... then it waits in the bus for the rest of the wait, once
        assert len(blocking) == 1 and blocking[0] == pytest.approx(wait_s - poll_window, abs=2 * clock.poll_cost_s)
    else:
        assert not blocking  # the whole wait was the poll window
    if arrives:
        assert took == pytest.approx(delay_s, abs=2 * clock.poll_cost_s)
    else:
        assert wait_s - 1e-9 <= took < wait_s + 2 * clock.poll_cost_s
    bus.shutdown()


def test_the_loop_hands_its_waiting_time_to_idle_and_keeps_its_deadlines() -> None:
    calls: list[tuple[float, float, int]] = []
    steps: list[tuple[int, float, int]] = []
    clock = time.perf_counter_ns

    def idle(t_s: float, wait_s: float) -> bool:
        calls.append((t_s, wait_s, clock()))
        time.sleep(min(wait_s, 0.001))
        return True

    def work(k: int, t: float) -> None:
        steps.append((k, t, clock()))

    loop = PeriodicLoop(0.010, fifo=False, name="test")
    stats = loop.run(work, ticks=8, idle=idle)
    # (a stall of the machine may skip a deadline; what is checked below holds for every step that ran)
    assert stats["ticks"] == len(steps) >= 4, stats
    assert len(calls) > 3 * len(steps)  # blocking calls while far from the deadline, polls during the spin
    assert any(w == 0.0 for _, w, _ in calls) and any(w > 0.0 for _, w, _ in calls)
    for i in range(1, len(steps)):  # the first deadline is the loop's start: nothing to wait for
        k, t, at = steps[i]
        before = [c for c in calls if steps[i - 1][2] < c[2] < at]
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
