"""The public JSON files conform to their typed structures (hil.results), checked on files real commands wrote."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest

from hil.cli import main
from hil.results import Campaign, FaultsReport, RunSummary, Table2, problems


def _check(path: Path, schema: Any) -> dict[str, Any]:
    data = json.loads(path.read_text())
    assert problems(data, schema) == [], path
    return data


def test_summary_json_of_a_lockstep_run(tmp_path: Path) -> None:
    assert main(["run", "--lockstep", "--duration", "1", "--out", str(tmp_path), "--no-progress"]) == 0
    data = _check(tmp_path / "summary.json", RunSummary)
    assert data["status"] == "ok" and data["mode"] == "lockstep"


def test_table2_and_campaign_json(tmp_path: Path) -> None:
    assert main(["paper", "table2", "--out", str(tmp_path), "--no-progress"]) == 0
    _check(tmp_path / "table2.json", Table2)
    assert main(["campaign", "--valves", "4", "--duration", "1", "--controllers", "smc", "--out", str(tmp_path),
                 "--no-progress", "--jobs", "1"]) == 0
    _check(tmp_path / "campaign.json", Campaign)


def test_faults_json(tmp_path: Path) -> None:
    from hil.run.faultmatrix import run_matrix

    run_matrix(tmp_path, duration=1.8)
    _check(tmp_path / "faults.json", FaultsReport)


@pytest.mark.parametrize("bad,where", [
    ({"status": "fine"}, "$.status"),
    ({"duration_s": "6"}, "$.duration_s"),
    ({"controllers": {"smc": {"status": "ok", "problems": [], "rmse_MPa_by_channel": [0.1, None]}}},
     "$.controllers.smc.rmse_MPa_by_channel[1]"),
])
def test_the_check_finds_what_departs(bad: dict[str, Any], where: str) -> None:
    good = {"status": "ok", "problems": [], "duration_s": 6.0, "scenario": "tracking", "seed": 0, "mode": "lockstep",
            "controllers": {}}
    assert problems(good, RunSummary) == []
    found = problems({**good, **bad}, RunSummary)
    assert found and all(p.startswith(where) for p in found), found
    missing = dict(good)
    del missing["seed"]
    assert problems(missing, RunSummary) == ["$: missing key 'seed'"]
