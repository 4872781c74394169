"""The compiled plant kernel (plant/kernel.py built by mypyc at install) against the same file interpreted.

The install compiles plant/kernel.py where a C compiler is; the interpreted source is loaded here under
another name, so both run in one process. They must agree to the bit: the scalar plant's results may not
depend on whether the build could compile. Where the install could not compile (no compiler, or
HIL_PURE_PYTHON=1), the comparison is of the file with itself and the tests say so in their skip/xfail
reasons.
"""

from __future__ import annotations

import hashlib
import importlib.util
import os
import random
import shutil
import struct
from pathlib import Path
from types import ModuleType
from typing import Any

import pytest

import plant.kernel
import plant.model
from core.command import ValveMode
from hil.sim.experiments import ramp_to
from plant import VALVE1, Plant, PlantConfig, ValveCommand, valve_preset


def _interpreted() -> ModuleType:
    path = Path(plant.kernel.__file__).with_name("kernel.py")
    spec = importlib.util.spec_from_file_location("_kernel_interpreted", path)
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    assert not mod.COMPILED
    return mod


PURE = _interpreted()


def test_kernel_is_compiled_where_the_install_can_compile() -> None:
    if os.environ.get("HIL_PURE_PYTHON") == "1":
        pytest.skip("HIL_PURE_PYTHON=1: the install was asked not to compile")
    if shutil.which(os.environ.get("CC", "gcc")) is None:
        pytest.skip("no C compiler here: the kernel runs interpreted, as the install's fallback")
    assert plant.kernel.COMPILED, (
        "plant/kernel.py runs interpreted although a C compiler is here: run `pip install -e '.[test]'` again "
        "(it builds the module with mypyc; a warning in `pip install -v` says why when it cannot)")


def _plant_hash(advance: Any) -> str:
    """Every output of three valves over 3000 ticks, current and PWM mode, as one digest."""
    saved = plant.model.advance
    plant.model.advance = advance
    try:
        h = hashlib.sha256()
        for cmd in (ValveCommand.current_mode(0.15), ValveCommand.current_mode(1.2),
                    ValveCommand(ValveMode.PWM, 0.8, 0.4), ValveCommand()):
            p = Plant(PlantConfig(valves=(VALVE1, valve_preset("valve2"), valve_preset("valve3")), seed=5),
                      ramp_to(8.0e6))
            p.apply([cmd] * 3)
            for _ in range(3000):
                o = p.step()
                h.update(struct.pack("<13d", *o.pw, *o.x, *o.i, *o.pw_meas, o.pm_meas))
        return h.hexdigest()
    finally:
        plant.model.advance = saved


def test_compiled_plant_equals_interpreted_to_the_bit() -> None:
    assert _plant_hash(plant.kernel.advance) == _plant_hash(PURE.advance)


def test_compiled_kernel_equals_interpreted_on_any_state() -> None:
    """Random states and inputs, the seat and the end stop included, through both: the same four floats."""
    rng = random.Random(11)
    p = Plant(PlantConfig(), ramp_to(3.0e6))
    consts = p._fast[0]
    xm = consts[15]
    for _ in range(20000):
        args = (rng.uniform(-0.2, 1.2) * xm, rng.uniform(-0.5, 0.5), rng.uniform(0.0, 1.5),
                rng.uniform(0.0, 12e6), rng.uniform(0.0, 12e6), rng.uniform(-5e8, 5e8), 1.25e-4,
                rng.choice((1, 8)), rng.uniform(0.0, 1.6), rng.uniform(0.5, 1.0))
        assert plant.kernel.advance(*args, *consts) == PURE.advance(*args, *consts)


def test_the_comparison_can_fail() -> None:
    """A kernel off by one ulp in one place gives another digest: the bit-level test above would see it."""

    def off(*a: Any) -> tuple[float, float, float, float]:
        x, v, i, pw = PURE.advance(*a)
        return x, v, i, pw + pw * 2.0**-52

    assert _plant_hash(off) != _plant_hash(PURE.advance)
