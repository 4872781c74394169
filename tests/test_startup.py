"""Start-up cost: importing hil before can keeps python-can from importing asammdf (and pandas), and takes
nothing away: asammdf stays importable, and python-can's MF4 reader and writer work on first use."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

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
