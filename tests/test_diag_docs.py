"""docs/diagnostics.md holds the DTC catalogue, status bits, DIDs and routines as the data has them."""

from __future__ import annotations

from pathlib import Path

from hil.analysis.diagdocs import SECTIONS, render

DOC = Path(__file__).resolve().parents[1] / "docs" / "diagnostics.md"


def test_the_generated_tables_match_the_data() -> None:
    text = DOC.read_text(encoding="utf-8")
    assert render(text) == text, "run `python -m hil.analysis.diagdocs` to regenerate docs/diagnostics.md's tables"
    for name in SECTIONS:
        body = text.split(f"<!-- generated: {name} -->")[1].split(f"<!-- end: {name} -->")[0]
        assert body.count("\n|") >= 3, name  # a table, not an empty section


def test_a_changed_table_is_noticed() -> None:
    text = DOC.read_text(encoding="utf-8").replace("C1011-2A", "C1011-2B", 1)
    assert render(text) != text
