"""The vectorised laws (ecu.vector) give, element by element, the commands of the scalar laws, to the bit."""

from __future__ import annotations

import numpy as np
import pytest

from ecu import Measurement, make_controller
from ecu.calibration import CalibrationTable
from ecu.vector import VECTOR_LAWS, vector_law

MPA = 1.0e6
TABLE = CalibrationTable.from_line(43.0e-3 / MPA, 0.0858)


def _inputs(seed: int, n: int, steps: int) -> list[tuple[np.ndarray, np.ndarray, float, float]]:
    """Random walks of master and wheel pressure around a moving reference, held values and jumps included:
    every branch of the laws (saturation both ways, pw standing still, no drop, full opening) is visited."""
    rng = np.random.default_rng(seed)
    pm = rng.uniform(0.0, 8.0, n) * MPA
    pw = pm * rng.uniform(0.0, 1.0, n)
    out = []
    ref = 2.0 * MPA
    for k in range(steps):
        pm = np.clip(pm + rng.normal(0.0, 0.05 * MPA, n), 0.0, 10.0 * MPA)
        hold = rng.random(n) < 0.3  # a third of the wheels stand still this period
        pw = np.where(hold, pw, np.clip(pw + rng.normal(0.0, 0.08 * MPA, n), 0.0, 10.0 * MPA))
        if k % 97 == 0:
            pw = np.where(rng.random(n) < 0.2, pm + 0.3 * MPA, pw)  # above the master: no drop
        rate = float(rng.normal(0.0, 2.0 * MPA))
        ref = float(np.clip(ref + rate * 0.01, 0.0, 9.0 * MPA))
        out.append((pm.copy(), pw.copy(), ref, rate))
    return out


@pytest.mark.parametrize("name", sorted(VECTOR_LAWS))
@pytest.mark.parametrize("gains", [{}, {"lam": 3.0, "k": 0.1}, {"int_limit_MPa_s": 0.05}])
def test_vector_law_is_the_scalar_law_per_element(name: str, gains: dict[str, float]) -> None:
    kw: dict[str, object] = {}
    if name in ("ol-lpd", "smc-lpd", "smc-lpd-printed"):
        kw["table"] = TABLE
    defaults = make_controller(name, **kw).params  # type: ignore[arg-type]
    kw.update({k: v for k, v in gains.items() if k in defaults})
    n, steps = 24, 600
    vec = vector_law(name, n, **kw)
    assert vec is not None
    scalars = [make_controller(name, **kw) for _ in range(n)]  # type: ignore[arg-type]
    modes_seen = set()
    for pm, pw, ref, rate in _inputs(hash(name) % 1000, n, steps):
        mode, cur, duty = vec.step(pm, pw, ref, rate)
        for j, c in enumerate(scalars):
            cmd = c.step(Measurement(float(pm[j]), float(pw[j]), ref, 20.0, rate))
            assert (int(mode[j]), float(cur[j]), float(duty[j])) == (int(cmd.mode), cmd.current, cmd.duty), (
                f"{name} channel {j}: vector {(mode[j], cur[j], duty[j])} != scalar {cmd}")
            modes_seen.add(int(cmd.mode))
    if name != "pwm":
        assert modes_seen == {0, 1}, "the inputs must drive the law to both Off and Current"


def test_the_comparison_sees_a_difference() -> None:
    """A vector law one ulp off in its gain fails the element-wise comparison above."""
    k = make_controller("smc").params["k"]
    vec = vector_law("smc", 4, k=float(np.nextafter(k, 1.0)))
    ref_law = make_controller("smc")
    assert vec is not None
    differs = False
    for pm, pw, ref, rate in _inputs(1, 4, 50):
        _, cur, _ = vec.step(pm, pw, ref, rate)
        cmd = ref_law.step(Measurement(float(pm[0]), float(pw[0]), ref, 20.0, rate))
        differs |= float(cur[0]) != cmd.current
    assert differs


@pytest.mark.parametrize("name", sorted(VECTOR_LAWS))
def test_a_nan_reading_is_handled_as_the_scalar_law_handles_it(name: str) -> None:
    """min()/max() of Python and numpy part ways on NaN; the vector laws follow Python's, so one NaN reading
    leaves each element where the scalar law is (both recover or neither)."""
    n = 3
    vec = vector_law(name, n)
    assert vec is not None
    scalars = [make_controller(name) for _ in range(n)]
    inputs = _inputs(7, n, 60)
    pm, pw, ref, rate = inputs[20]
    inputs[20] = (pm, np.array([np.nan, pw[1], pw[2]]), ref, rate)
    for pm, pw, ref, rate in inputs:
        mode, cur, duty = vec.step(pm, pw, ref, rate)
        for j, c in enumerate(scalars):
            cmd = c.step(Measurement(float(pm[j]), float(pw[j]), ref, 20.0, rate))
            got = (int(mode[j]), float(cur[j]), float(duty[j]))
            want = (int(cmd.mode), cmd.current, cmd.duty)
            assert got == want or (np.isnan(got[1]) and np.isnan(want[1]) and got[0] == want[0]), (name, j, got, want)
