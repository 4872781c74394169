"""The README's candump-assertion example runs as written, and its commands parse."""

from __future__ import annotations

import re
import shlex
from pathlib import Path
from typing import Any

from hil.cli import build_parser

README = Path(__file__).resolve().parent.parent / "README.md"


def _python_blocks() -> list[str]:
    return re.findall(r"```python\n(.*?)```", README.read_text(), flags=re.S)


def test_readme_assertion_example_runs(hil_stack: Any, hil_assert: Any, candump_log: Any) -> None:
    (code,) = _python_blocks()
    ns: dict[str, Any] = {}
    exec(compile(code, str(README), "exec"), ns)
    ns["test_pressure_tracking"](hil_stack, hil_assert)
    ns["test_recorded_run"](candump_log, hil_assert)


def test_readme_hil_command_lines_parse() -> None:
    # the indented command examples (four spaces), not the picture
    lines = [ln.strip() for ln in README.read_text().splitlines() if re.match(r"^    hil ", ln)]
    lines += [m.group(1) for m in re.finditer(r"&& (hil [^`\n]+)", README.read_text())]
    assert len(lines) >= 4
    parser = build_parser()
    for line in lines:
        parser.parse_args(shlex.split(line, comments=True)[1:])
