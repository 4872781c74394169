"""smc-lpd-adaptive (ecu.adaptive): eq (21)'s line identified online converges to each valve's own line,
follows temperature, stays bounded, shows its state, and tracks better than smc-lpd through CAN."""

from __future__ import annotations

import pytest

from ecu import Measurement, make_controller
from ecu.calibration import CalibrationTable, nominal, nominal_table
from hil.errors import ConfigError
from hil.run.lockstep import can_tracking
from hil.scenarios import scenario
from hil.sim.experiments import calibrate
from plant.params import valve_preset

MPA = 1e6


@pytest.fixture(scope="module")
def tracking_fd() -> dict:
    return {c: can_tracking(scenario("tracking"), c, dbc="fd") for c in ("smc-lpd", "smc-lpd-adaptive")}


def test_the_identified_lines_of_valves_2_and_3_come_within_5_percent_of_eq_21(tracking_fd) -> None:
    comps = tracking_fd["smc-lpd-adaptive"]["components"]
    start = nominal().slope_mA_per_MPa
    for ch, valve in ((1, "valve2"), (2, "valve3")):
        want = nominal_table(valve_preset(valve)).slope_mA_per_MPa
        got = comps[ch]["id_slope_mA_MPa"]
        assert abs(got - want) <= 0.05 * want, (valve, got, want)
        assert abs(start - want) > 0.05 * want  # the table it started from was not already there
        assert comps[ch]["id_samples"] > 50
        want_off = nominal_table(valve_preset(valve)).offset * 1e3
        assert abs(comps[ch]["id_offset_mA"] - want_off) < 2.0, (valve, comps[ch]["id_offset_mA"], want_off)


def test_it_tracks_the_true_pressure_better_than_smc_lpd_through_can(tracking_fd) -> None:
    a, b = tracking_fd["smc-lpd-adaptive"], tracking_fd["smc-lpd"]
    assert a["rmse_true_MPa_can"] < 0.95 * b["rmse_true_MPa_can"], (a["rmse_true_MPa_can"], b["rmse_true_MPa_can"])
    assert a["safe_entries"] == 0


def test_it_follows_temperature_towards_the_cold_valves_own_line() -> None:
    T = -20.0
    sc = scenario("tracking-1ch").with_(temperature_C=T)
    r = can_tracking(sc, "smc-lpd-adaptive", dbc="fd")
    cold = calibrate(valve_preset("valve1"), temperature_C=T)
    got = r["components"][0]["id_slope_mA_MPa"]
    assert abs(got - cold.slope_mA_per_MPa) <= 0.05 * cold.slope_mA_per_MPa, (got, cold.slope_mA_per_MPa)
    assert abs(nominal().slope_mA_per_MPa - cold.slope_mA_per_MPa) > 0.1 * cold.slope_mA_per_MPa


def test_the_line_stays_within_its_bounds_from_a_table_far_off() -> None:
    wrong = CalibrationTable.from_line(3.0 * nominal().slope, nominal().offset)
    c = make_controller("smc-lpd-adaptive", table=wrong, bound_frac=0.2)
    c.step(Measurement(1.0e6, 0.5e6, 0.6e6))
    for k in range(400):  # a valve whose drop is far below what the table says for its current
        pw = 0.2e6 + 0.008e6 * k
        c.step(Measurement(pw + 0.3e6, pw, pw + 0.01e6, pw_ref_rate=0.8e6))
    slope = c.components["id_slope_mA_MPa"]
    # the samples pull the line beyond the bounds: it stops on them (slope +20 %, offset -30 mA)
    assert slope == pytest.approx(1.2 * wrong.slope_mA_per_MPa)
    assert c.components["id_offset_mA"] == pytest.approx(wrong.offset * 1e3 - 30.0)
    assert c.components["id_samples"] > 100
    for key in ("id_slope_mA_MPa", "id_offset_mA", "id_samples", "id_trace"):
        assert key in c.components


def test_a_steady_hold_teaches_it_nothing() -> None:
    c = make_controller("smc-lpd-adaptive")
    for _ in range(200):  # the wheel pressure stands: the valve is closed, no point lies on the line
        c.step(Measurement(2.0e6, 1.0e6, 1.0e6))
    assert c.components["id_samples"] == 0
    assert c.components["id_slope_mA_MPa"] == pytest.approx(nominal().slope_mA_per_MPa)


@pytest.mark.parametrize("bad", [{"forget": 1.5}, {"forget": 0.1}, {"bound_frac": 1.0}, {"p0": -1.0}])
def test_bad_identification_parameters_are_refused(bad) -> None:
    with pytest.raises(ConfigError, match=next(iter(bad))):
        make_controller("smc-lpd-adaptive", **bad)


def test_a_reset_keeps_the_identified_line_and_forget_line_goes_back_to_the_table() -> None:
    c = make_controller("smc-lpd-adaptive")
    # drive one law by hand through the same identification, then reset it as the ECU does on RESUME
    for k in range(300):
        pw = 0.3e6 + 0.008e6 * k
        c.step(Measurement(pw + 0.25e6, pw, pw + 0.004e6, pw_ref_rate=0.8e6))
    learnt = (c.components["id_slope_mA_MPa"], c.components["id_offset_mA"], c.components["id_samples"])
    assert learnt[2] > 100 and learnt[:2] != pytest.approx((nominal().slope_mA_per_MPa, nominal().offset * 1e3))
    c.reset()
    c.step(Measurement(2.0e6, 1.0e6, 1.0e6))
    assert (c.components["id_slope_mA_MPa"], c.components["id_offset_mA"]) == pytest.approx(learnt[:2])
    c.forget_line()
    c.step(Measurement(2.0e6, 1.0e6, 1.0e6))
    assert c.components["id_slope_mA_MPa"] == pytest.approx(nominal().slope_mA_per_MPa)
    assert c.components["id_samples"] == 0
