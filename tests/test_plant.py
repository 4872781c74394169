"""The plant against the paper's statements: eq (21), Figs 8, 9, 11, 12, 14, and the model's edges."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hil.errors import ConfigError
from hil.sim.experiments import fixed_current, ramp_to, sweep
from plant import VALVE1, Plant, PlantConfig, Profile, ValveCommand, valve_preset
from plant.params import SensorParams

MPA = 1e6


def test_eq21_slope_and_offset_from_table1() -> None:
    # docs/model.md, MN 1: with the half angle 57 deg eq (21) gives 43.52 mA/MPa and 85.6 mA.
    slope = VALVE1.A_static / VALVE1.Ki * 1e9
    assert slope == pytest.approx(43.52, abs=0.01)
    assert VALVE1.preload_force / VALVE1.Ki * 1e3 == pytest.approx(85.63, abs=0.01)
    assert VALVE1.critical_drop(VALVE1.critical_current(2.0 * MPA)) == pytest.approx(2.0 * MPA)


def test_fig8_steady_drop_is_linear_in_current() -> None:
    currents = [0.150, 0.180, 0.210]
    drops = [fixed_current(VALVE1, i, ramp_to(3 * MPA)).steady()[0] for i in currents]
    slope, _ = np.polyfit(np.array(drops) / MPA, np.array(currents) * 1e3, 1)
    assert slope == pytest.approx(43.5, rel=0.05)
    # linear: the middle point sits on the line through the outer two
    assert drops[1] == pytest.approx(0.5 * (drops[0] + drops[2]), abs=0.01 * MPA)
    assert abs(drops[0] / MPA - 1.39) <= 0.15
    assert abs(drops[2] / MPA - 2.77) <= 0.15


def test_fig9_input_pressure() -> None:
    r1 = fixed_current(VALVE1, 0.150, ramp_to(1 * MPA))
    r2 = fixed_current(VALVE1, 0.150, ramp_to(2 * MPA))
    r3 = fixed_current(VALVE1, 0.150, ramp_to(3 * MPA))
    assert r1.steady()[1] < 0.05 * MPA  # 1 MPa is below the 1.48 MPa the current holds: valve stays shut
    assert abs(r2.steady()[0] - r3.steady()[0]) <= 0.05 * MPA
    assert r3.settle_time() > r2.settle_time()


def test_fig11_directions() -> None:
    def drop(preset: str) -> float:
        return fixed_current(valve_preset(preset), 0.150, ramp_to(3 * MPA)).steady()[0]

    assert drop("cone112") < drop("cone114") < drop("cone116")  # larger cone angle: larger drop
    assert drop("spring330") > drop("spring340") > drop("spring350")  # stiffer spring: smaller drop
    assert drop("sphere1.488") > drop("sphere1.588") > drop("sphere1.688")  # larger sphere: smaller drop
    # the sphere is the sensitive one (the paper: "very sensitive")
    assert drop("sphere1.588") - drop("sphere1.688") > 2 * (drop("spring330") - drop("spring340"))


def test_fig12_line_moves_up_as_temperature_falls() -> None:
    currents = [0.15, 0.20]
    lines = [sweep(VALVE1, currents, temperature_C=T) for T in (24.0, 13.0, 3.0, -3.0)]
    for warmer, colder in zip(lines, lines[1:]):
        assert all(c > w + 0.02 * MPA for w, c in zip(warmer, colder))


def test_fig14_three_distinct_lines() -> None:
    currents = [0.15, 0.20, 0.25]
    lines = {v: np.array(sweep(valve_preset(v), currents)) for v in ("valve1", "valve2", "valve3")}
    # valve 2 (bigger sphere) holds less drop than valve 1, valve 3 (Ki 14.8) more
    assert np.all(lines["valve2"] < lines["valve1"] - 0.1 * MPA)
    assert np.all(lines["valve3"] > lines["valve1"] + 0.1 * MPA)


def test_reverse_flow_has_no_nan_and_pw_follows_pm_down() -> None:
    master = Profile.from_points([(0.0, 0.0), (0.3, 3 * MPA), (0.6, 3 * MPA), (0.9, 0.0)])
    r = fixed_current(VALVE1, 0.0, master, duration=1.2)
    assert np.all(np.isfinite(r.pw)) and np.all(np.isfinite(r.x))
    assert r.pw.max() == pytest.approx(3 * MPA, rel=0.01)
    assert r.pw[-1] < 0.05 * MPA  # emptied back through the valve and the check valve


def test_closed_valve_traps_pressure_when_master_falls_below() -> None:
    # dp < 0 with the coil energised: the check valve lets pw fall to about pm + its cracking pressure.
    master = Profile.from_points([(0.0, 2 * MPA), (0.2, 2 * MPA), (0.4, 0.5 * MPA)])
    plant = Plant(PlantConfig(), master)
    plant.apply([ValveCommand.current_mode(1.0)])
    out = [plant.step() for _ in range(800)][-1]
    assert math.isfinite(out.pw[0])
    assert 0.5 * MPA < out.pw[0] < 0.6 * MPA


@pytest.mark.parametrize("n", [1, 2, 3, 4])
def test_channels_share_the_master(n: int) -> None:
    plant = Plant(PlantConfig(valves=(VALVE1,) * n), ramp_to(2 * MPA))
    plant.apply([ValveCommand.current_mode(0.15)] * n)
    for _ in range(500):
        out = plant.step()
    assert len(out.pw) == n
    assert all(p == pytest.approx(out.pw[0]) for p in out.pw)


def test_channel_count_is_checked() -> None:
    with pytest.raises(ConfigError, match="1 to 4 channels"):
        PlantConfig(valves=(VALVE1,) * 5)
    plant = Plant(PlantConfig(), ramp_to(1 * MPA))
    with pytest.raises(ConfigError, match="1 channels, got 2 commands"):
        plant.apply([ValveCommand()] * 2)


def test_sensor_quantisation_band_and_seed() -> None:
    sp = SensorParams()
    runs = [fixed_current(VALVE1, 0.0, Profile.constant(5 * MPA), duration=0.3, seed=s) for s in (1, 1, 2)]
    meas = runs[0].pm_meas
    assert np.allclose(meas / sp.lsb, np.round(meas / sp.lsb))
    assert np.max(np.abs(meas - 5 * MPA)) <= sp.accuracy * sp.full_scale + sp.lsb
    assert np.array_equal(runs[0].pm_meas, runs[1].pm_meas)
    assert not np.array_equal(runs[0].pm_meas, runs[2].pm_meas)


def test_unknown_preset_and_bad_temperature() -> None:
    with pytest.raises(ConfigError, match="unknown valve preset 'valve9'"):
        valve_preset("valve9")
    with pytest.raises(ConfigError, match="temperature"):
        PlantConfig(temperature_C=float("nan"))
