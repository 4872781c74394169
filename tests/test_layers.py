"""The layers point down: the physics and the control laws are pure, and the ECU never sees the plant.

Read from the source with ``ast`` (nothing is imported): every import of ``plant/`` and ``ecu/`` must be in an
allowed set: the standard library's pure modules, numpy, their own package, and (for now) ``hil.errors``,
the one upward import left (its move to a lower layer is part of the "one house" issue). No I/O, no clock, no
CAN, no processes; ``ecu/`` never imports ``plant/`` (a real ECU does not know the valve it drives).
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

PURE_STDLIB = {"__future__", "math", "dataclasses", "typing", "collections", "enum", "abc", "bisect", "functools",
               "itertools", "numbers", "statistics", "random"}
ALLOWED = {
    "plant": PURE_STDLIB | {"numpy", "plant", "hil.errors"},
    "ecu": PURE_STDLIB | {"numpy", "ecu", "hil.errors"},
}
FORBIDDEN_CALLS = {"open", "print", "input"}


def _imports(path: Path) -> list[tuple[int, str]]:
    tree = ast.parse(path.read_text(encoding="utf-8"), str(path))
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found += [(node.lineno, alias.name) for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            found.append((node.lineno, node.module))
    return found


def _allowed(module: str, allowed: set[str]) -> bool:
    return any(module == a or module.startswith(a + ".") for a in allowed)


@pytest.mark.parametrize("package", sorted(ALLOWED))
def test_pure_packages_import_only_pure_things(package: str) -> None:
    bad = []
    for path in sorted((ROOT / package).glob("*.py")):
        for line, module in _imports(path):
            if not _allowed(module, ALLOWED[package]):
                bad.append(f"{path.relative_to(ROOT)}:{line}: imports {module}")
    assert not bad, "\n".join(bad)


@pytest.mark.parametrize("package", sorted(ALLOWED))
def test_pure_packages_do_no_io(package: str) -> None:
    bad = []
    for path in sorted((ROOT / package).glob("*.py")):
        tree = ast.parse(path.read_text(encoding="utf-8"), str(path))
        for node in ast.walk(tree):
            if isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id in FORBIDDEN_CALLS:
                bad.append(f"{path.relative_to(ROOT)}:{node.lineno}: calls {node.func.id}()")
    assert not bad, "\n".join(bad)


def test_the_check_can_fail(tmp_path: Path) -> None:
    bad = tmp_path / "bad.py"
    bad.write_text("import time\nfrom plant.params import VALVE1\nopen('x')\n")
    modules = [m for _, m in _imports(bad)]
    assert not _allowed(modules[0], ALLOWED["ecu"]) and not _allowed(modules[1], ALLOWED["ecu"])
