"""What the ECU hands its laws: a line fitted to a period of PlantPressures frames where the frames carry the
sensors' resolution (CAN FD), the newest reading otherwise; the metrics keep the newest reading."""

from __future__ import annotations

import pytest

from ecu import Command, Measurement
from hil.bus.sim import SimHub
from hil.errors import ConfigError
from hil.nodes import EcuNode
from hil.run.lockstep import can_tracking
from hil.scenarios import scenario
from hil.wire.codec import Codec, load_database


@pytest.mark.parametrize(("dbc", "controller", "frames"), [
    ("fd", "smc-lpd", 10), ("fd", "smc-lpd-adaptive", 10), ("fd", "pwm", 1), ("fd", "smc", 1),
    (None, "smc-lpd", 1),  # classic: 10 kPa wheel steps, a line through them only spreads the rounding
])
def test_the_default_input_window(dbc, controller, frames) -> None:
    hub = SimHub()
    node = EcuNode(hub.bus(), Codec(load_database(dbc)), 3, controller)
    try:
        assert node.fit_frames == frames
    finally:
        node.bus.shutdown()


def test_a_bad_window_is_refused() -> None:
    hub = SimHub()
    with pytest.raises(ConfigError, match="fit_frames"):
        EcuNode(hub.bus(), Codec(load_database("fd")), 3, "smc-lpd", fit_frames=0)


def test_the_line_follows_a_ramp_without_lag_and_averages_the_noise() -> None:
    hub = SimHub()
    node = EcuNode(hub.bus(), Codec(load_database("fd")), 1, "smc-lpd")
    try:
        noise = [0.002e6, -0.002e6] * 5
        for k in range(10):  # a ramp of 1 MPa/s, one frame per millisecond, +-2 kPa of alternating noise
            p = 1.0e6 + 1.0e6 * k * 1e-3
            node._recent.append((k * 1e-3, [p + noise[k], p - noise[k]]))
        node.pm, node.pw[0] = 1.009e6 + noise[9], 1.009e6 - noise[9]  # the newest reading
        pm, pw = node._law_pressures()
        assert pm == pytest.approx(1.009e6, abs=0.0011e6)  # within about half of one reading's noise
        assert pw[0] == pytest.approx(1.009e6, abs=0.0011e6)
    finally:
        node.bus.shutdown()


def test_readings_from_before_a_gap_are_not_fitted() -> None:
    hub = SimHub()
    node = EcuNode(hub.bus(), Codec(load_database("fd")), 1, "smc-lpd")
    try:
        for k in range(8):  # 8 frames at 0.5 MPa, then frames stop for 100 ms
            node._recent.append((k * 1e-3, [0.5e6, 0.5e6]))
        for k in range(3):  # three frames at 0.9 MPa after the gap
            node._recent.append((0.108 + k * 1e-3, [0.9e6, 0.9e6]))
        node.pm, node.pw[0] = 0.9e6, 0.9e6
        pm, pw = node._law_pressures()
        assert pm == pytest.approx(0.9e6) and pw[0] == pytest.approx(0.9e6)  # a line across the gap would overshoot
        assert len(node._recent) == 3
    finally:
        node.bus.shutdown()


def test_fitting_the_input_tracks_the_true_pressure_closer_on_fd() -> None:
    sc = scenario("tracking")
    fitted = can_tracking(sc, "smc-lpd", dbc="fd")
    newest = can_tracking(sc, "smc-lpd", dbc="fd", ecu_options={"fit_frames": 1})
    assert fitted["rmse_true_MPa_can"] < 0.95 * newest["rmse_true_MPa_can"], (fitted, newest)


@pytest.mark.parametrize(("dbc", "controller", "coarse"), [
    (None, "smc-lpd", True), (None, "smc-lpd-adaptive", True),  # classic: 10 kPa wheel steps, over the 3 kPa threshold
    ("fd", "smc-lpd", False),  # 0.25 kPa
    (None, "smc", False),  # the baseline keeps the earlier rule (docs/model.md, section 6 (d))
])
def test_the_ecu_tells_its_law_how_coarse_its_wheel_readings_are(dbc: str | None, controller: str,
                                                                 coarse: bool) -> None:
    hub = SimHub()
    node = EcuNode(hub.bus(), Codec(load_database(dbc)), 3, controller)
    try:
        law = node.ctrls[0]
        assert getattr(law, "_coarse", False) is coarse
        if "reading_lsb_MPa" in law.params:
            assert law.params["reading_lsb_MPa"] == pytest.approx(0.01 if dbc is None else 0.00025)
        assert (node._mean_sums is not None) is coarse
    finally:
        node.bus.shutdown()


def test_a_coarse_law_gets_the_mean_of_its_periods_readings() -> None:
    """Through the classic CAN nodes in lockstep: at every step the law's ``pw_mean`` is the mean of the wheel
    readings the ECU took in that period (less the learnt zero), and it is not just the newest reading."""
    from hil.nodes import PlantNode
    from hil.sim.kernel import Schedule, simulate

    codec = Codec(load_database())
    sched = Schedule.from_codec(codec)
    hub = SimHub()
    sc = scenario("tracking")
    plant = PlantNode(hub.bus(), codec, sc)
    ecu = EcuNode(hub.bus(), codec, sc.channels, "smc-lpd")
    taken: list[float] = []
    seen: list[tuple[float, float | None, list[float]]] = []
    consume, law_step = ecu._consume, ecu.ctrls[0].step

    def spy_consume(name: str, v: dict[str, float], t: float) -> bool:
        ok = consume(name, v, t)
        if name == "PlantPressures" and ok:
            taken.append(ecu.pw[0])
        return ok

    def spy_step(meas: Measurement) -> Command:
        seen.append((meas.pw, meas.pw_mean, list(taken)))
        return law_step(meas)

    def ecu_step(j: int, t: float) -> None:
        taken.clear()
        ecu.step(t)

    ecu._consume, ecu.ctrls[0].step = spy_consume, spy_step
    try:
        simulate(sched, sched.ticks(sc.node_time(2.0)), ecu=ecu_step, plant=lambda k, t: plant.step(t))
    finally:
        plant.bus.shutdown()
        ecu.bus.shutdown()
    assert len(seen) > 150
    for pw, mean, readings in seen:
        assert len(readings) == 10
        assert mean == pytest.approx(sum(readings) / len(readings), abs=1e-6)
        assert pw == readings[-1]
    assert any(mean is not None and abs(mean - pw) > 100.0 for pw, mean, _ in seen)  # Pa: not the newest reading
