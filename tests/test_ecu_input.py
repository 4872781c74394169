"""What the ECU hands its laws: a line fitted to a period of PlantPressures frames where the frames carry the
sensors' resolution (CAN FD), the newest reading otherwise; the metrics keep the newest reading."""

from __future__ import annotations

import pytest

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
