"""The generated tables of docs/diagnostics.md: the DTC catalogue, the status bits, the DIDs, the routines.

The codes are data (:data:`ecu.dtc.CATALOGUE`, :data:`ecu.uds.DIDS`, :data:`ecu.uds.ROUTINES`); the document holds
them between ``<!-- generated: NAME -->`` and ``<!-- end: NAME -->`` markers. ``python -m hil.analysis.diagdocs``
rewrites those sections from the data; ``tests/test_diag_docs.py`` fails when the document and the data differ.
"""

from __future__ import annotations

import re
import sys
from collections.abc import Callable
from pathlib import Path

__all__ = ["SECTIONS", "render"]


def _sections() -> dict[str, Callable[[], str]]:
    from ecu.dtc import catalogue_markdown, status_markdown
    from ecu.uds import did_markdown, routine_markdown

    return {"dtc-catalogue": catalogue_markdown, "dtc-status": status_markdown, "dids": did_markdown,
            "routines": routine_markdown}


SECTIONS = ("dtc-catalogue", "dtc-status", "dids", "routines")


def render(text: str) -> str:
    """``text`` with every generated section replaced by the data's current table; KeyError naming a
    section the document lacks."""
    makers = _sections()
    for name in SECTIONS:
        pattern = re.compile(rf"(<!-- generated: {name} -->\n).*?(<!-- end: {name} -->)", re.S)
        if not pattern.search(text):
            raise KeyError(f"docs/diagnostics.md has no '<!-- generated: {name} -->' ... '<!-- end: {name} -->'")
        table = makers[name]().rstrip("\n") + "\n"

        def put(m: re.Match[str], t: str = table) -> str:
            return m.group(1) + t + m.group(2)

        text = pattern.sub(put, text)
    return text


def main() -> int:
    path = Path(__file__).resolve().parents[2] / "docs" / "diagnostics.md"
    old = path.read_text(encoding="utf-8")
    new = render(old)
    if new != old:
        path.write_text(new, encoding="utf-8")
        print(f"rewrote the generated tables of {path}")
    else:
        print(f"{path}: up to date")
    return 0


if __name__ == "__main__":
    sys.exit(main())
