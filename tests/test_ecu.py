"""Control laws: registry, interface, eq (21)/(29) arithmetic, limits and anti-windup, calibration."""

from __future__ import annotations

import math

import numpy as np
import pytest

from ecu import (
    I_MAX,
    MODE_CURRENT,
    MODE_PWM,
    CalibrationTable,
    Measurement,
    controller_names,
    make_controller,
)
from ecu.calibration import nominal
from ecu.lpd import default_table
from hil.errors import ConfigError
from hil.sim.experiments import calibrate
from plant import VALVE1

MPA = 1e6


def test_registry_has_every_law() -> None:
    assert {"ol-lpd", "smc-lpd", "smc-lpd-printed", "smc", "pwm"} <= set(controller_names())
    with pytest.raises(ConfigError, match="unknown controller 'smc-lqd'; known:"):
        make_controller("smc-lqd")
    with pytest.raises(ConfigError, match="unknown parameter"):
        make_controller("smc-lpd", lamda=3.0)
    with pytest.raises(ConfigError, match="must be a number"):
        make_controller("smc-lpd", k=float("nan"))


@pytest.mark.parametrize("name", ["ol-lpd", "smc-lpd", "smc-lpd-printed", "smc", "pwm"])
def test_interface_limits_and_components(name: str) -> None:
    c = make_controller(name)
    for pm, pw, ref in [(5e6, 0.0, 0.0), (5e6, 4e6, 1e6), (1e6, 0.0, 3e6), (9e6, 0.0, 0.0), (0.0, 0.0, 0.0)]:
        cmd = c.step(Measurement(pm, pw, ref))
        assert 0.0 <= cmd.current <= I_MAX
        assert 0.0 <= cmd.duty <= 1.0
        assert cmd.mode in (0, 1, 2)
        assert c.components and all(math.isfinite(v) for v in c.components.values())
    c.reset()


def test_ol_lpd_is_eq21() -> None:
    c = make_controller("ol-lpd")
    cmd = c.step(Measurement(3.0 * MPA, 0.0, 1.5 * MPA))
    assert cmd.mode == MODE_CURRENT
    # the packaged nominal table is valve 1's sweep, within 0.1 % of eq (21) for valve 1
    assert cmd.current == pytest.approx(VALVE1.critical_current(1.5 * MPA), rel=1e-3)
    assert cmd.current == pytest.approx(nominal().current_for_drop(1.5 * MPA), rel=1e-12)
    assert c.step(Measurement(1.0 * MPA, 0.0, 1.5 * MPA)).current == 0.0  # no drop wanted: valve open


def test_nominal_table_is_still_valve1s_sweep() -> None:
    """The data in ecu.calibration came from the offline sweep; it must match the plant as it is now."""
    from hil.analysis.paper import SWEEP_CURRENTS
    from hil.sim.experiments import calibrate

    swept = calibrate(VALVE1, SWEEP_CURRENTS)
    table = nominal()
    assert np.allclose(table.drops, swept.drops, rtol=0, atol=1.0)  # Pa
    assert table.slope == pytest.approx(swept.slope, rel=1e-9)


def test_smc_lpd_printed_is_eq29_as_printed() -> None:
    table = default_table()
    c = make_controller("smc-lpd-printed", table=table)
    T = 0.01
    m1 = Measurement(4.0 * MPA, 1.00 * MPA, 1.10 * MPA)
    m2 = Measurement(4.0 * MPA, 1.02 * MPA, 1.12 * MPA)
    c.step(m1)
    i2 = c.step(m2).current
    lam, k = 3.0, 0.1
    e1, e2 = -0.10, -0.10
    S = e2 + lam * (e1 + e2) * T
    dref, dpw = 0.02 / T, 0.02 / T
    A_over_Ki = table.slope * MPA
    expected = A_over_Ki * ((dref - dpw) / lam + (4.0 - 1.02)) + table.offset + k * S
    assert i2 == pytest.approx(expected, rel=1e-9)
    # the printed bracket: a rising pw lowers the current (the sign docs/model.md discusses)
    c2 = make_controller("smc-lpd-printed", table=table)
    c2.step(m1)
    c2.step(Measurement(4.0 * MPA, 1.10 * MPA, 1.10 * MPA))
    rising = c2.components["deriv"]
    assert rising < 0


def test_smc_lpd_does_not_wind_up_on_a_shut_valve() -> None:
    # pw above the reference and standing still: an inlet valve cannot remove that, so no integration
    c = make_controller("smc-lpd")
    for _ in range(100):
        c.step(Measurement(4.0 * MPA, 1.5 * MPA, 1.0 * MPA))
    assert c.components["integral"] == 0.0
    # below the reference the integral acts
    for _ in range(10):
        c.step(Measurement(4.0 * MPA, 1.0 * MPA, 1.2 * MPA))
    assert c.components["integral"] < 0.0



def _integral_after(name: str, readings: list[tuple[float, float]], **params: float) -> float:
    """The integral after steps at (newest reading, the period's mean reading) [MPa], 10 kPa above a
    1.80 MPa reference."""
    c = make_controller(name, **params)
    for pw, mean in readings:
        c.step(Measurement(4.0 * MPA, pw * MPA, 1.80 * MPA, pw_mean=mean * MPA))
    return float(c.components["integral"])


def _periods(true_MPa: list[float], seed: int) -> list[tuple[float, float]]:
    """(newest reading, mean reading) per 10 ms period: ten 1 kHz readings of the true pressure with the
    sensor noise (sigma 1.67 kPa) on the classic frame's 10 kPa steps (edges at x.xx5 MPa)."""
    rng = np.random.default_rng(seed)
    out = []
    for p in true_MPa:
        r = np.round((p + 0.00167 * rng.standard_normal(10) + 0.1) / 0.01) * 0.01 - 0.1
        out.append((float(r[-1]), float(np.mean(r))))
    return out


def test_smc_lpd_takes_a_flickering_reading_for_standing_still_and_a_creep_for_a_leak() -> None:
    # A wheel held at 1.815 MPa, on the edge of a 10 kPa step, 15 kPa above the reference: the newest
    # reading flickers between 1.81 and 1.82. That is overshoot, and integrating it winds the current up
    # (seen through CAN: +25 mA over a 1 s hold, then a 115 kPa lag when the demand rose again).
    coarse = {"reading_lsb_MPa": 0.01}
    flicker = _periods([1.815] * 300, seed=3)
    on_newest = _integral_after("smc-lpd", flicker)  # the rule for fine readings: every upward flick counts
    on_mean = _integral_after("smc-lpd", flicker, **coarse)
    assert on_newest > 0.0
    assert on_mean <= 0.25 * on_newest, (on_mean, on_newest)
    # a leak: the wheel creeps up at 70 kPa/s; that is integrated on coarse readings as on fine ones
    creep = _periods([1.815 + 0.0007 * k for k in range(60)], seed=4)
    assert _integral_after("smc-lpd", creep, **coarse) >= 0.5 * _integral_after("smc-lpd", creep) > 0.0
    # the CAN FD frame's 0.25 kPa is finer than the 3 kPa threshold: the rule for fine readings applies
    assert not make_controller("smc-lpd", reading_lsb_MPa=0.00025)._coarse
    assert make_controller("smc-lpd", **coarse)._coarse


def test_current_is_clamped() -> None:
    c = make_controller("smc-lpd")
    cmd = c.step(Measurement(9.9 * MPA, 0.0, 0.0))
    assert cmd.current <= I_MAX
    for _ in range(50):
        cmd = c.step(Measurement(0.0, 5.0 * MPA, 0.0))
    assert cmd.current >= 0.0


def test_pwm_opens_more_for_a_larger_error() -> None:
    small = make_controller("pwm").step(Measurement(4 * MPA, 1.0 * MPA, 1.01 * MPA))
    large = make_controller("pwm").step(Measurement(4 * MPA, 1.0 * MPA, 1.2 * MPA))
    assert small.mode == large.mode == MODE_PWM
    assert large.duty < small.duty  # duty is the energised (closed) share
    shut = make_controller("pwm").step(Measurement(4 * MPA, 1.2 * MPA, 1.0 * MPA))
    assert shut.duty == 1.0


def test_calibration_recovers_eq21_on_valve1() -> None:
    table = calibrate(VALVE1, [0.12, 0.16, 0.20, 0.24])
    assert table.slope_mA_per_MPa == pytest.approx(43.52, rel=0.01)
    assert table.offset * 1e3 == pytest.approx(85.6, abs=1.0)
    with pytest.raises(ConfigError):
        CalibrationTable.fit([0.1], [1.0])
