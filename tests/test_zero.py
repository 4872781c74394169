"""Sensor zero learning at standstill (ecu.zero, the ECU node): learnt, used, reported, refused out of bounds."""

from __future__ import annotations

import numpy as np
import pytest

from ecu.zero import LEARNING, LEARNT, NOT_LEARNT, OFF, ZeroLearner
from hil.bus.sim import SimHub
from hil.nodes import EcuNode, PlantNode
from hil.nodes.base import FAULT_SENSOR_ZERO, STATE_RUN
from hil.run.lockstep import can_tracking
from hil.scenarios import scenario
from hil.sim.kernel import Schedule, simulate
from hil.wire.codec import Codec, load_database

KPA = 1e3


def test_learner_finds_each_offset_within_noise() -> None:
    rng = np.random.default_rng(3)
    offsets = [4.2 * KPA, -3.9 * KPA, 0.4 * KPA]
    z = ZeroLearner(3, 200)
    for _ in range(200):
        assert z.state == LEARNING
        z.feed([o + 1.67 * KPA * rng.standard_normal() for o in offsets])
    assert z.state == LEARNT and not any(z.refused)
    for got, want in zip(z.offsets, offsets):
        assert abs(got - want) < 0.5 * KPA, (got, want)
    assert z.correct(1, -3.9 * KPA) == pytest.approx(-3.9 * KPA - z.offsets[1])


def test_learner_refuses_an_offset_out_of_bounds_and_keeps_the_others() -> None:
    z = ZeroLearner(3, 10)
    for _ in range(10):
        z.feed([1 * KPA, 60 * KPA, -2 * KPA])  # wheel 1 reads 60 kPa at rest: beyond the 20 kPa limit
    assert z.state == LEARNT
    assert z.refused == [False, True, False]
    assert z.offsets == [pytest.approx(1 * KPA), 0.0, pytest.approx(-2 * KPA)]


def test_a_pressed_pedal_is_not_rest_and_a_short_standstill_learns_nothing() -> None:
    z = ZeroLearner(3, 10)
    for _ in range(50):
        z.feed([0.5e6, 0.5e6, 0.49e6])  # every sensor high: the brake is applied, not three bad zeros
    assert z.state == LEARNING and z.samples == 0
    for _ in range(5):
        z.feed([0.0, 0.0, 0.0])
    z.feed([0.5e6, 0.5e6, 0.5e6])  # a sample not at rest begins the window again
    assert z.samples == 0 and z.restarts == 1
    for _ in range(4):
        z.feed([0.0, 0.0, 0.0])
    z.stop("the rig's standstill ended")
    assert z.state == NOT_LEARNT and z.offsets == [0.0, 0.0, 0.0]
    assert "4 of 10 samples" in z.why
    assert ZeroLearner(2, 0).state == OFF
    assert z.restarts == 1  # stopping is not a window begun again


def test_a_reading_without_a_number_begins_the_window_again() -> None:
    z = ZeroLearner(3, 5)
    z.feed([float("nan"), 0.0, 0.0])
    for _ in range(5):
        z.feed([1 * KPA, 0.0, 0.0])
    assert z.state == LEARNT and z.refused == [False, False, False]
    assert z.offsets[0] == pytest.approx(1 * KPA)


def _lockstep(sc, hook=None, dbc="fd", **ecu_kw):
    codec = Codec(load_database(dbc))
    sched = Schedule.from_codec(codec)
    hub = SimHub()
    plant = PlantNode(hub.bus(), codec, sc)
    if hook is not None:
        plant.sensor_hook = hook
    ecu = EcuNode(hub.bus(), codec, sc.channels, "smc-lpd", **ecu_kw)
    status = []

    def ecu_step(j: int, t: float) -> None:
        ecu.step(t)
        status.append((t, ecu.state, ecu.faults, [c.current for c in ecu.commands]))

    try:
        simulate(sched, sched.ticks(sc.node_time()), ecu=ecu_step, plant=lambda k, t: plant.step(t))
    finally:
        plant.bus.shutdown()
        ecu.bus.shutdown()
    return plant, ecu, status


def test_the_ecu_learns_the_plants_sensor_offsets_at_the_rigs_standstill() -> None:
    sc = scenario("tracking").with_(duration=1.0)
    plant, ecu, status = _lockstep(sc)
    rep = ecu.zero.report()
    assert rep["state"] == LEARNT, rep
    truth = plant.plant._offsets  # the plant's fixed offsets, master first
    for got, want in zip(ecu.zero.offsets, truth):
        assert abs(got - want) < 0.5 * KPA, (ecu.zero.offsets, truth)
    # valves off and state init while it learns; running afterwards
    learning = [s for s in status if s[0] < 0.2]
    assert all(state != STATE_RUN and not any(c) for _, state, _, c in learning)
    assert status[-1][1] == STATE_RUN
    assert ecu.safety()["sensor_zero"]["state"] == LEARNT
    events = [e[1] for e in ecu.event_list()]
    assert "ZERO_LEARNT" in events


def test_an_offset_out_of_bounds_is_a_sensor_fault_that_holds_its_channel_off() -> None:
    sc = scenario("tracking").with_(duration=1.5)

    def hook(t_s: float, readings: list[float]) -> list[float]:
        return [r + (0.05e6 if j == 2 else 0.0) for j, r in enumerate(readings)]  # wheel 2 reads +50 kPa

    _, ecu, status = _lockstep(sc, hook)
    assert ecu.zero.refused == [False, False, True, False]
    t, state, faults, currents = status[-1]
    assert state == STATE_RUN and faults & FAULT_SENSOR_ZERO
    assert currents[1] == 0.0 and currents[0] > 0.0 and currents[2] > 0.0
    assert ecu.faults_seen & FAULT_SENSOR_ZERO
    assert "ZERO_REFUSED" in [e[1] for e in ecu.event_list()]


def test_a_standstill_too_short_leaves_the_zeros_unlearnt_and_the_ecu_runs() -> None:
    sc = scenario("tracking").with_(duration=1.0, standstill_s=0.05)
    _, ecu, status = _lockstep(sc)
    assert ecu.zero.state == NOT_LEARNT and ecu.zero.offsets == [0.0] * 4
    assert "standstill ended" in ecu.zero.why
    assert status[-1][1] == STATE_RUN and not status[-1][2] & FAULT_SENSOR_ZERO


def test_learnt_zeros_bring_the_true_pressure_closer_to_the_demand() -> None:
    sc = scenario("tracking")
    learnt = can_tracking(sc, "smc-lpd", dbc="fd")
    raw = can_tracking(sc, "smc-lpd", dbc="fd", ecu_options={"zero_window_s": 0.0})
    assert raw["sensor_zero"]["state"] == OFF and learnt["sensor_zero"]["state"] == LEARNT
    assert learnt["rmse_true_MPa_can"] < 0.9 * raw["rmse_true_MPa_can"], (learnt, raw)


def test_the_scenario_file_refuses_a_bad_standstill(tmp_path) -> None:
    from hil.errors import ConfigError
    from hil.scenarios import load_scenario

    p = tmp_path / "s.toml"
    p.write_text('duration_s = 1.0\nvalves = ["valve1"]\nmaster_MPa = [[0, 0]]\ndemand_MPa = [[0, 0]]\n'
                 "standstill_s = -1\n")
    with pytest.raises(ConfigError, match="standstill_s.*outside 0..60"):
        load_scenario(p)


@pytest.mark.parametrize("bad", ["-1", "nan", "11"])
def test_a_bad_zero_window_on_the_command_line_is_one_clean_line(bad, capsys) -> None:
    from hil.cli import main

    assert main(["ecu", "--zero-window", bad, "--duration", "0.1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err and "--zero-window" in err[-1] and "Traceback" not in "\n".join(err)
