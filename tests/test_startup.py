"""Start-up cost: importing hil before can keeps python-can from importing asammdf (and pandas), and takes
nothing away: asammdf stays importable, and python-can's MF4 reader and writer work on first use. And the
`hil` command's start-up guard: a Ctrl-C while the package imports is an interrupt, for that command alone."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _py(code: str) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120)


def test_hil_first_keeps_asammdf_and_pandas_out_of_import_can() -> None:
    res = _py("import hil, can, sys; print('asammdf' in sys.modules, 'pandas' in sys.modules)")
    assert res.returncode == 0, res.stderr
    assert res.stdout.split() == ["False", "False"]


def test_other_code_can_still_import_asammdf() -> None:
    res = _py("import hil, can; import asammdf; print(asammdf.MDF.__name__)")
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip() == "MDF"


def test_python_can_mf4_works_on_first_use(tmp_path: Path) -> None:
    path = tmp_path / "x.mf4"
    res = _py(
        "import hil, can\n"
        f"w = can.io.MF4Writer({str(path)!r})\n"
        "w.on_message_received(can.Message(timestamp=1.0, arbitration_id=0x100, data=b'12345678'))\n"
        "w.stop()\n"
        f"print([m.arbitration_id for m in can.LogReader({str(path)!r})])\n"
    )
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip() == "[256]"


def test_can_first_is_left_alone() -> None:
    res = _py("import can, hil, sys; print(sys.modules.get('asammdf') is not None)")
    assert res.returncode == 0 and res.stdout.strip() == "True", res.stderr


@pytest.mark.parametrize(("orig_argv", "argv0", "cli"), [
    (["/usr/bin/python3", "-m", "hil.cli", "run"], "-m", True),
    (["/usr/bin/python3", "/venv/bin/hil", "run", "--out", "r"], "/venv/bin/hil", True),
    (["/usr/bin/python3", "-m", "pytest", "-q"], "-m", False),
    (["/usr/bin/python3", "-c", "import hil"], "-c", False),
    (["/usr/bin/python3", "script.py"], "script.py", False),
    # a multiprocessing "spawn" child of the console script: sys.argv is the parent's, the command line is not
    (["/usr/bin/python3", "-c", "from multiprocessing.spawn import spawn_main; spawn_main(tracker_fd=5)",
      "--multiprocessing-fork"], "/venv/bin/hil", False),
])
def test_the_start_up_guard_is_for_the_hil_command_alone(monkeypatch: pytest.MonkeyPatch, orig_argv: list[str],
                                                         argv0: str, cli: bool) -> None:
    import hil

    monkeypatch.setattr(sys, "orig_argv", orig_argv)
    monkeypatch.setattr(sys, "argv", [argv0, *orig_argv[2:]])
    assert hil._is_cli() is cli


def test_a_library_import_keeps_pythons_signal_handlers() -> None:
    code = ("import signal, hil; print(signal.getsignal(signal.SIGINT) is signal.default_int_handler, "
            "signal.getsignal(signal.SIGTERM) is signal.SIG_DFL)")
    res = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=60,
                         env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert res.stdout.split() == ["True", "True"], res.stderr


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_a_signal_while_the_package_imports_is_an_interrupt(sig: int) -> None:
    # the guard's handler itself, called as the signal would call it: one line, status 130, nothing else
    code = ("import signal, hil; hil._guard_start_up(); import os; "
            f"os.kill(os.getpid(), {int(sig)}); import time; time.sleep(5); print('not stopped')")
    res = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=60,
                         env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert (res.returncode, res.stderr, res.stdout) == (130, "interrupted\n", "")
