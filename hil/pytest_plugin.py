"""pytest fixtures for assertions on candump logs (see hil.analysis.candump).

pytest loads this module through the ``pytest11`` entry point ``hil_candump`` once brake-hil is installed
(``pip install -e .``); nothing needs to list it in ``pytest_plugins``. hil.analysis.candump (numpy, python-can,
cantools) is imported only when a fixture is used, so the plugin costs nothing in sessions that do not.

Fixtures:

* ``candump_log(path, dbc=None) -> Log``: load and decode a ``candump -L`` log; a relative ``path`` is
  taken relative to the directory of the requesting test file, so ``candump_log("data/run.log")`` works
  from any working directory;
* ``hil_assert``: :class:`hil.analysis.candump.Assertions`, the assertions as methods, e.g.
  ``hil_assert.assert_cycle_time(log, "PlantPressures", 0.001)``;
* ``hil_stack(controller="smc-lpd", scenario="tracking", duration=2.0, lockstep=True, faults=None) -> Log``
  (``faults``: a :class:`hil.run.faults.FaultSchedule`, or a list of :class:`hil.run.faults.Fault`): run a
  whole stack (plant, ECU, recorder; in simulated time, or as real processes on the default bus with
  ``lockstep=False``) into the test's temporary folder and hand back its decoded log. The summary is
  on ``log.summary``. The fixture fails the test if any child process outlives it.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

import pytest

if TYPE_CHECKING:
    from hil.analysis.candump import Assertions, Log


@pytest.fixture
def candump_log(request: pytest.FixtureRequest) -> Callable[..., Log]:
    """Factory: ``candump_log(path, dbc=None)`` returns the decoded :class:`hil.analysis.candump.Log`."""
    from hil.analysis.candump import load_log

    base = Path(request.path).parent

    def load(path: str | os.PathLike[str], dbc: Any = None) -> Log:
        resolved = Path(path)
        if not resolved.is_absolute():
            resolved = base / resolved
        return load_log(resolved, dbc)

    return load


@pytest.fixture
def hil_assert() -> Assertions:
    """The hil.analysis.candump assertions and measurements as methods of one object."""
    from hil.analysis.candump import Assertions

    return Assertions()


@pytest.fixture
def hil_stack(tmp_path: Path) -> Any:
    """Factory: run plant + ECU + recorder and return the decoded log of the run (see module docstring)."""
    import multiprocessing

    from hil.analysis.candump import load_log
    from hil.run.runner import run
    from hil.scenarios import scenario

    runs = 0

    def start(controller: str = "smc-lpd", scenario_name: str = "tracking", duration: float = 2.0,
              lockstep: bool = True, faults: Any = None) -> Log:
        nonlocal runs
        runs += 1
        if isinstance(faults, (list, tuple)):  # Fault objects as they are written: a schedule of them
            from hil.run.faults import FaultSchedule

            faults = FaultSchedule.of(*faults)
        out = tmp_path / f"hil_stack_{runs}"
        summary = run(scenario(scenario_name), [controller], out, lockstep=lockstep, duration=duration,
                      progress=False, faults=faults)
        log = load_log(out / "candump.log")
        log.summary = summary
        return log

    yield start
    leftovers = multiprocessing.active_children()
    for p in leftovers:
        p.kill()
    assert not leftovers, f"hil_stack left child processes running: {leftovers}"
