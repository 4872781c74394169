"""The layers point down, read from the source with ``ast`` (nothing is imported).

* ``core/`` (errors, the valve command, units) imports only the standard library;
* ``plant/`` and ``ecu/`` import the standard library's pure modules, numpy, ``core`` and their own package:
  no ``hil``, no I/O, no clock, no CAN, no processes; ``ecu/`` never imports ``plant/`` (a real ECU does not
  know the valve it drives);
* no module of the project imports another in a circle (imports inside functions count: a lazy import is
  still a dependency), and none imports another module's private (``_``) names: what is shared is public.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("core", "plant", "ecu", "hil")

PURE_STDLIB = {"__future__", "math", "dataclasses", "typing", "collections", "enum", "abc", "bisect", "functools",
               "itertools", "numbers", "statistics", "random"}
ALLOWED = {
    "core": PURE_STDLIB | {"core"},
    "plant": PURE_STDLIB | {"numpy", "plant", "core"},
    "ecu": PURE_STDLIB | {"numpy", "ecu", "core"},
}
FORBIDDEN_CALLS = {"open", "print", "input"}


def _imports(path: Path) -> list[tuple[int, str, list[str]]]:
    """(line, module, names imported from it) for every absolute import in the file, at any depth."""
    tree = ast.parse(path.read_text(encoding="utf-8"), str(path))
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found += [(node.lineno, alias.name, []) for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            found.append((node.lineno, node.module, [alias.name for alias in node.names]))
    return found


def _allowed(module: str, allowed: set[str]) -> bool:
    return any(module == a or module.startswith(a + ".") for a in allowed)


def project_modules(root: Path = ROOT) -> dict[str, Path]:
    mods = {}
    for pkg in PACKAGES:
        for path in sorted((root / pkg).rglob("*.py")):
            parts = path.relative_to(root).with_suffix("").parts
            name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
            mods[name] = path
    return mods


def import_graph(mods: dict[str, Path]) -> tuple[dict[str, set[str]], list[str]]:
    """Module -> project modules it imports; and every import of another module's private name."""

    def resolve(name: str) -> str | None:
        while name and name not in mods:
            name = name.rpartition(".")[0]
        return name or None

    edges: dict[str, set[str]] = {m: set() for m in mods}
    private = []
    for mod, path in mods.items():
        for line, target, names in _imports(path):
            targets = [resolve(target)]
            targets += [resolve(f"{target}.{n}") for n in names if f"{target}.{n}" in mods]
            for t in targets:
                if t is not None and t != mod and not mod.startswith(t + "."):  # a package's own parents
                    edges[mod].add(t)
            if resolve(target) not in (None, mod):
                private += [f"{mods[mod].relative_to(ROOT)}:{line}: imports {target}.{n}"
                            for n in names if n.startswith("_") and not n.startswith("__")]
    return edges, private


def circles(edges: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components of more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    found: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in sorted(edges[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                found.append(sorted(comp))

    for v in sorted(edges):
        if v not in index:
            visit(v)
    return found


@pytest.mark.parametrize("package", sorted(ALLOWED))
def test_lower_packages_import_only_pure_things(package: str) -> None:
    bad = []
    for path in sorted((ROOT / package).rglob("*.py")):
        for line, module, _ in _imports(path):
            if not _allowed(module, ALLOWED[package]):
                bad.append(f"{path.relative_to(ROOT)}:{line}: imports {module}")
    assert not bad, "\n".join(bad)


@pytest.mark.parametrize("package", sorted(ALLOWED))
def test_lower_packages_do_no_io(package: str) -> None:
    bad = []
    for path in sorted((ROOT / package).rglob("*.py")):
        tree = ast.parse(path.read_text(encoding="utf-8"), str(path))
        for node in ast.walk(tree):
            if isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id in FORBIDDEN_CALLS:
                bad.append(f"{path.relative_to(ROOT)}:{node.lineno}: calls {node.func.id}()")
    assert not bad, "\n".join(bad)


def test_no_module_imports_another_in_a_circle() -> None:
    edges, _ = import_graph(project_modules())
    found = circles(edges)
    assert not found, "import circles (break them with a lower shared module):\n" + "\n".join(map(str, found))


def test_no_module_imports_another_modules_private_names() -> None:
    _, private = import_graph(project_modules())
    assert not private, "private names used across modules (make them public where they are shared):\n" + \
        "\n".join(private)


def test_the_checks_can_fail(tmp_path: Path) -> None:
    bad = tmp_path / "bad.py"
    bad.write_text("import time\nfrom plant.params import VALVE1\nopen('x')\n")
    modules = [m for _, m, _ in _imports(bad)]
    assert not _allowed(modules[0], ALLOWED["ecu"]) and not _allowed(modules[1], ALLOWED["ecu"])
    assert not _allowed("hil.errors", ALLOWED["plant"])
    for pkg in PACKAGES:
        (tmp_path / pkg).mkdir()
    (tmp_path / "hil" / "a.py").write_text("def f():\n    from hil.b import _g\n")
    (tmp_path / "hil" / "b.py").write_text("import hil.a\n")
    mods = project_modules(tmp_path)
    global ROOT
    saved, ROOT = ROOT, tmp_path
    try:
        edges, private = import_graph(mods)
    finally:
        ROOT = saved
    assert circles(edges) == [["hil.a", "hil.b"]]
    assert private == ["hil/a.py:2: imports hil.b._g"]


MAX_LINES = 600  #: a module longer than this does more than one thing: split it


def test_no_module_is_over_600_lines() -> None:
    long = {str(p.relative_to(ROOT)): n for p in project_modules().values()
            if (n := len(p.read_text(encoding="utf-8").splitlines())) > MAX_LINES}
    assert not long, f"modules over {MAX_LINES} lines (split them by what they do): {long}"


#: modules of hil/ that are pure (no bus, no clock, no file, no process): what they may import
PURE_HIL = {
    "hil/sim": PURE_STDLIB | {"numpy", "core", "plant", "ecu", "hil.errors", "hil.sim"},
    "hil/wire/e2e.py": PURE_STDLIB | {"crccheck", "hil.errors"},
    "hil/wire/e2e_receiver.py": PURE_STDLIB | {"hil.wire.e2e"},
    "hil/wire/plausibility.py": PURE_STDLIB | {"ecu", "hil.errors"},
}


@pytest.mark.parametrize("where", sorted(PURE_HIL))
def test_pure_parts_of_hil_stay_pure(where: str) -> None:
    path = ROOT / where
    files = sorted(path.rglob("*.py")) if path.is_dir() else [path]
    bad = [f"{p.relative_to(ROOT)}:{line}: imports {module}" for p in files for line, module, _ in _imports(p)
           if not _allowed(module, PURE_HIL[where])]
    assert files and not bad, "\n".join(bad)
