"""The vectorised channels give the scalar plant's trajectories on the same inputs."""

from __future__ import annotations

import numpy as np
import pytest

from hil.analysis.campaign import draw_valves
from hil.sim.experiments import ramp_to
from plant import Plant, PlantConfig, Profile, ValveCommand, ValveMode, valve_preset
from plant.vector import VectorChannels

MPA = 1e6


def test_vector_equals_scalar() -> None:
    names = ["valve1", "valve2", "valve3", "sphere1.488"]
    temps = [20.0, -3.0, 24.0, 13.0]
    currents = [0.15, 0.18, 0.13, 0.0]
    master = ramp_to(3 * MPA)
    vec = VectorChannels([valve_preset(n) for n in names], temperature_C=temps)
    scalars = []
    for n, T, cur in zip(names, temps, currents):
        p = Plant(PlantConfig(valves=(valve_preset(n),), temperature_C=T), master)
        p.apply([ValveCommand.current_mode(cur)])
        scalars.append(p)
    volt = vec.driver_voltage(np.array(currents))
    for k in range(600):
        vec.step(master.value(k * 1e-3), master.value((k + 1) * 1e-3), volt)
        for p in scalars:
            p.step()
    pw_s = np.array([p.states[0].pw for p in scalars])
    x_s = np.array([p.states[0].x for p in scalars])
    np.testing.assert_allclose(vec.pw, pw_s, rtol=1e-9, atol=1e-6)
    # spool position: the stiff end-stop contact amplifies last-bit differences (np.exp vs math.exp)
    np.testing.assert_allclose(vec.x, x_s, rtol=0, atol=1e-8)
    assert len(set(np.round(vec.pw / 1e3))) == 4  # four different valves really ran


def _scalar_state(p: Plant) -> tuple[float, float, float, float]:
    s = p.states[0]
    return s.x, s.v, s.i, s.pw


@pytest.mark.parametrize("seed", [1, 7])
def test_vector_follows_scalar_trajectories_of_drawn_valves(seed: int) -> None:
    """Toleranced valves and temperatures, commands changing every 10 ms, the master rising and falling
    (so that spools sit on the seat and on the end stop and the return check valve opens): the whole
    trajectory, sampled every tick, matches the scalar plant."""
    n = 12
    valves, temps = draw_valves(n, seed)
    master = Profile.from_points([(0.0, 0.0), (0.3, 4.0 * MPA), (0.5, 4.0 * MPA), (0.6, 0.5 * MPA)])
    rng = np.random.default_rng(seed)
    vec = VectorChannels(valves, temperature_C=temps)
    scalars = [Plant(PlantConfig(valves=(v,), temperature_C=float(t)), master) for v, t in zip(valves, temps)]
    cur = np.zeros(n)
    worst = {"x": 0.0, "v": 0.0, "i": 0.0, "pw": 0.0}
    check_valve_open = False
    for k in range(800):
        if k % 10 == 0:
            cur = rng.uniform(0.0, 0.3, n)
            cur[rng.random(n) < 0.2] = 0.0  # some channels off
            for p, c in zip(scalars, cur):
                p.apply([ValveCommand(ValveMode.CURRENT if c > 0 else ValveMode.OFF, float(c))])
        pm_a, pm_b = master.value(k * 1e-3), master.value((k + 1) * 1e-3)
        vec.step(pm_a, pm_b, np.where(cur > 0, vec.driver_voltage(cur), 0.0))
        ref = np.array([_scalar_state(p) for p in (q for q in scalars if q.step() is not None)]).T
        check_valve_open |= bool(np.any(ref[3] > pm_b + 0.02 * MPA))
        for name, got, want in zip(("x", "v", "i", "pw"), (vec.x, vec.v, vec.i, vec.pw), ref):
            worst[name] = max(worst[name], float(np.max(np.abs(got - want))))
    assert check_valve_open  # the return path was exercised
    assert worst["pw"] < 1e-3  # Pa, on pressures of MPa
    assert worst["i"] < 1e-12  # A
    assert worst["x"] < 1e-10  # m, on a 0.3 mm stroke (rounding gives about 1e-18)
    assert worst["v"] < 1e-7  # m/s


def test_uniform_and_mixed_parameters_agree() -> None:
    """Constants equal for all valves are kept as scalars; the result is the same as with arrays."""
    v1, v2 = valve_preset("valve1"), valve_preset("valve2")
    same = VectorChannels([v1, v1, v1], temperature_C=5.0)
    mixed = VectorChannels([v1, v2, v1], temperature_C=[5.0, 20.0, 5.0])
    master = ramp_to(3 * MPA)
    cur = np.array([0.16, 0.16, 0.16])
    for k in range(300):
        pm_a, pm_b = master.value(k * 1e-3), master.value((k + 1) * 1e-3)
        same.step(pm_a, pm_b, same.driver_voltage(cur))
        mixed.step(pm_a, pm_b, mixed.driver_voltage(cur))
    np.testing.assert_allclose(mixed.pw[[0, 2]], same.pw[[0, 2]], rtol=1e-12)
    np.testing.assert_allclose(mixed.x[[0, 2]], same.x[[0, 2]], rtol=0, atol=1e-12)
    assert abs(mixed.pw[1] - same.pw[1]) > 1e3  # the other valve really differs


def test_default_substeps_are_the_plants() -> None:
    assert VectorChannels([valve_preset("valve1")]).substeps == PlantConfig().substeps


@pytest.mark.parametrize("seed", [2, 5])
def test_vector_plant_takes_commands_as_the_scalar_plant_does(seed: int) -> None:
    """VectorPlant and Plant fed the same commands (current, PWM, off; changing every 10 ms) from the same master
    profile: the driver (plant.driver) and the master's evaluation are shared, so the wheel pressures match."""
    from plant.vector import VectorPlant

    n = 6
    valves, temps = draw_valves(n, seed)
    master = Profile.from_points([(0.0, 0.0), (0.3, 4.0 * MPA), (0.6, 4.0 * MPA)])
    rng = np.random.default_rng(seed)
    vec = VectorPlant(VectorChannels(valves, temperature_C=temps), master)
    scalars = [Plant(PlantConfig(valves=(v,), temperature_C=float(t)), master) for v, t in zip(valves, temps)]
    worst = 0.0
    pwm_seen = False
    for k in range(600):
        if k % 10 == 0:
            mode = rng.choice([ValveMode.OFF, ValveMode.CURRENT, ValveMode.PWM], n)
            cur, duty = rng.uniform(0.05, 0.3, n), rng.uniform(0.0, 1.0, n)
            pwm_seen |= bool(np.any(mode == ValveMode.PWM))
            vec.apply(mode, cur, duty)
            for p, m, c, d in zip(scalars, mode, cur, duty):
                p.apply([ValveCommand(ValveMode(int(m)), float(c), float(d))])
        vec.step()
        for p in scalars:
            p.step()
        assert vec.pm == scalars[0].outputs.pm
        worst = max(worst, float(np.max(np.abs(vec.channels.pw - [p.states[0].pw for p in scalars]))))
    assert pwm_seen and worst < 1e-3  # Pa
