"""An interrupt is never lost and never turns a clean "interrupted" (exit 130) into a death by SIGINT."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from hil.run import interrupts

ROOT = Path(__file__).resolve().parents[1]

# A KeyboardInterrupt raised inside code that exec() runs from a string, caught, then a normal exit 130.
_SCRIPT = """
import os, signal, sys
sys.path.insert(0, {root!r})
from hil.run import interrupts
interrupts.install()
try:
    exec("import os, signal; os.kill(os.getpid(), signal.SIGINT)\\nfor _ in range(10**7): pass")
except KeyboardInterrupt:
    if {forget}:
        interrupts.forget_caught()
sys.exit(130)
"""


@pytest.mark.parametrize("forget,status", [(False, -signal.SIGINT), (True, 130)])
def test_a_caught_interrupt_inside_exec_ends_with_130_once_forgotten(tmp_path: Path, forget: bool, status: int
                                                                     ) -> None:
    # run as `python -m` (as `python -m hil.cli` is): without forget_caught CPython 3.11 then kills the process by
    # SIGINT at exit although the exception was caught; a CPython that no longer does gives 130 both ways, and
    # the first case is then skipped
    pkg = tmp_path / "interrupted_pkg"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "__main__.py").write_text(_SCRIPT.format(root=str(ROOT), forget=forget))
    res = subprocess.run([sys.executable, "-m", "interrupted_pkg"], cwd=tmp_path, capture_output=True, text=True,
                         timeout=60, env={**os.environ, "PYTHONPATH": str(ROOT)})
    if not forget and res.returncode == 130:
        pytest.skip("this CPython does not mark a caught KeyboardInterrupt raised under exec()")
    assert res.returncode == status, res.stderr


def test_a_swallowed_interrupt_is_raised_again_until_taken() -> None:
    interrupts.consume()
    interrupts.check()  # nothing pending: quiet
    with pytest.raises(KeyboardInterrupt):
        interrupts.handler(signal.SIGINT, None)
    # say a finaliser swallowed it: the next waiting point raises it again, until the runner takes it
    with pytest.raises(KeyboardInterrupt):
        interrupts.check()
    interrupts.consume()
    interrupts.check()
