"""ecu.monitor on its own: each monitor fires on the fault it is for and stays quiet on physics it must accept.

Synthetic readings where the point is a monitor's arithmetic, the plant model where the point is physics a
healthy rig produces (the fastest rise of an open valve). The whole ECU against injected faults is
tests/test_faults_matrix.py; false alarms over scenarios, seeds and valve tolerances tests/test_diag_false_alarms.py.
"""

from __future__ import annotations

import numpy as np
import pytest

from ecu.calibration import nominal
from ecu.monitor import MonitorParams, SensorMonitor, equal_pair_probability, with_params

MPA = 1e6
ADC = 10e6 / 4095  # the packaged sensor's ADC step [Pa]
SIGMA = 10e6 * 1e-3 * 0.5 / 3  # its noise [Pa]
PERIOD = 0.01


def reading(rng: np.random.Generator, p: float, step: float = ADC) -> float:
    return float(np.round((p + SIGMA * rng.standard_normal()) / step) * step)


def monitor(channels: int = 1, frame_step: float = 250.0) -> SensorMonitor:
    return SensorMonitor(channels, [nominal()] * channels, PERIOD, frame_quantum_Pa=[frame_step] * (1 + channels))


def feed_period(m: SensorMonitor, rng: np.random.Generator, t0: float, pm: float, pws: list[float],
                still: bool = False, step: float = ADC) -> None:
    for k in range(10):
        t = t0 + k * 0.001
        m.feed(t, reading(rng, pm, step), [reading(rng, p, step) for p in pws], still)


def standstill(m: SensorMonitor, rng: np.random.Generator, n: int = 300, step: float = ADC) -> float:
    for k in range(n // 10):
        feed_period(m, rng, k * PERIOD, 0.0, [0.0] * m.n, still=True, step=step)
        m.step(k * PERIOD, [0.0] * m.n, [False] * m.n)
    return n * 0.001


@pytest.mark.parametrize(("ratio", "p"), [(0.683, 0.383), (0.341, 0.745), (0.167, 0.995)])
def test_equal_pair_probability(ratio: float, p: float) -> None:
    assert equal_pair_probability(ratio) == pytest.approx(p, abs=0.002)


def test_frozen_arms_where_the_noise_shows_and_catches_a_stuck_reading() -> None:
    rng = np.random.default_rng(1)
    m = monitor(1)
    t = standstill(m, rng)
    feed_period(m, rng, t, 2 * MPA, [1 * MPA])  # the end of the standstill judges the noise
    m.step(t, [None], [False])  # (the synthetic pressures jump from 0: not a period under test)
    armed = m.report()["frozen_frames"]
    assert armed[0] is not None and 20 <= armed[0] <= 40 and armed[1] is not None  # 0.38 per pair -> ~30
    found = []  # (current None: no model checks here, only the readings)
    for k in range(1, 400):  # a healthy constant pressure, noisy: never 30 equal readings in a row
        found += m.step(t + k * PERIOD, [None], [True])
        feed_period(m, rng, t + k * PERIOD, 2 * MPA, [1 * MPA])
    assert found == []
    stuck = reading(rng, 1 * MPA)
    t += 400 * PERIOD
    for k in range(10):
        for j in range(10):
            m.feed(t + k * PERIOD + j * 0.001, reading(rng, 2 * MPA), [stuck])
        found += m.step(t + (k + 1) * PERIOD, [None], [True])
        if found:
            break
    assert [(f.sensor, f.kind, f.monitor) for f in found] == [(1, "stuck", "frozen")]
    assert k <= 4  # within ~40 frames of sticking


def test_frozen_does_not_arm_behind_a_coarse_frame_step() -> None:
    rng = np.random.default_rng(2)
    m = monitor(1, frame_step=10e3)  # the classic DBC's 10 kPa wheel step
    t = standstill(m, rng, step=10e3)
    feed_period(m, rng, t, 2 * MPA, [1 * MPA], step=10e3)
    assert m.report()["frozen_frames"][1] is None


def test_jump_is_a_bias_and_an_open_valve_s_fastest_rise_is_not() -> None:
    from plant.model import Plant
    from plant.params import VALVE1, PlantConfig
    from plant.profiles import Profile

    # the master stepped to 10 MPa with the valve open: the steepest rise the wheel cylinder can make
    plant = Plant(PlantConfig(valves=(VALVE1,)), Profile.from_points([(0.0, 0.0), (0.01, 10 * MPA, "step")]))
    m = monitor(1)
    rng = np.random.default_rng(3)
    found = []
    for k in range(300):
        out = plant.step()
        m.feed(k * 0.001, reading(rng, out.pm), [reading(rng, plant.states[0].pw)])
        if k % 10 == 9:
            found += m.step(k * 0.001, [0.0], [True])
    assert [f for f in found if f.monitor == "jump"] == []
    # a +0.3 MPa offset appearing in one sample on a slow ramp
    m = monitor(1)
    found = []
    for k in range(200):
        pw = 1 * MPA + 0.8 * MPA * k * 0.001 + (0.3 * MPA if k >= 100 else 0.0)
        m.feed(k * 0.001, reading(rng, 3 * MPA), [reading(rng, pw)])
        if k % 10 == 9:
            found += m.step(k * 0.001, [0.12], [True])
    assert [(f.sensor, f.kind, f.monitor) for f in found] == [(1, "bias", "jump")]


def _line_run(m: SensorMonitor, rng: np.random.Generator, periods: int, offset_of: list[object], k0: int = 0
              ) -> list:
    """Channels flowing through the critical open equilibrium: pm rises, each valve holds eq (21)'s drop at
    a steady current, so the wheels rise with the master; ``offset_of[ch](t)`` is added to wheel ch's reading
    (the master's with index -1 in a dict)."""
    table = nominal()
    i = 0.150  # A: a drop of (0.150 - offset) / slope
    drop = table.drop_for_current(i)
    found = []
    for k in range(k0, k0 + periods):
        t0 = k * PERIOD
        for j in range(10):
            t = t0 + j * 0.001
            pm = 2 * MPA + 1 * MPA * t
            pws = [pm - drop + f(t) for f in offset_of]  # type: ignore[operator]
            m.feed(t, reading(rng, pm), [reading(rng, p) for p in pws])
        found += m.step(t0 + PERIOD, [i] * m.n, [True] * m.n)
    return found


def test_line_learns_a_healthy_valve_and_catches_a_drift() -> None:
    rng = np.random.default_rng(4)
    m = monitor(2)
    assert _line_run(m, rng, 300, [lambda t: 0.0, lambda t: 0.0]) == []
    lines = m.report()["lines"]
    assert all(ln["samples"] > 100 for ln in lines)
    # wheel 1 reads ever higher (+0.5 MPa/s) from here: the drop looks smaller than its current holds
    found = _line_run(m, rng, 300, [lambda t: 0.5 * MPA * max(0.0, t - 3.0), lambda t: 0.0], k0=300)
    assert [(f.sensor, f.kind) for f in found] == [(1, "drift")], found
    assert 3.3 < found[0].t < 4.5  # the threshold (about 0.2 MPa once learnt) over 0.5 MPa/s, and persistence


def test_a_master_shift_seen_by_every_channel_blames_the_master() -> None:
    rng = np.random.default_rng(5)
    m = monitor(2)
    assert _line_run(m, rng, 300, [lambda t: 0.0, lambda t: 0.0]) == []
    # both wheels read 0.4 MPa low against the master: what a master sensor reading 0.4 MPa high looks like
    found = _line_run(m, rng, 200, [lambda t: -0.4 * MPA * min(1.0, max(0.0, (t - 3.0) / 0.5))] * 2, k0=300)
    kinds = {(f.sensor, f.monitor) for f in found if f.monitor != "jump"}
    assert kinds == {(0, "vote")}, found


def test_params_are_checked() -> None:
    with pytest.raises(Exception, match="jump_MPa"):
        MonitorParams(jump_MPa=-1.0)
    with pytest.raises(Exception, match="unknown monitor parameter"):
        with_params(MonitorParams(), jmp_MPa=0.2)
