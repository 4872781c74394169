"""The tolerance campaign: valves drawn within tolerance, JSON and PNG written, SMC-LPD robust to them."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from hil.analysis.campaign import draw_valves, run_campaign
from hil.cli import main
from plant import VALVE1


def test_draws_are_seeded_and_within_three_sigma() -> None:
    a, ta = draw_valves(200, seed=3)
    b, tb = draw_valves(200, seed=3)
    assert a == b and np.array_equal(ta, tb)
    dv = np.array([v.dv for v in a])
    assert np.all(np.abs(dv - VALVE1.dv) <= 3 * 5e-6 + 1e-12)
    assert dv.std() > 2e-6  # they really vary
    assert ta.min() >= -3.0 and ta.max() <= 24.0


def test_campaign_small(tmp_path: Path) -> None:
    res = run_campaign(6, ["pwm", "smc-lpd"], seed=1, duration=3.0, out=tmp_path, progress=False)
    data = json.loads((tmp_path / "campaign.json").read_text())
    assert (tmp_path / "campaign.png").stat().st_size > 10_000
    assert len(data["controllers"]["smc-lpd"]["rmse_MPa"]) == 6
    assert res["controllers"]["smc-lpd"]["rmse_MPa_median"] < res["controllers"]["pwm"]["rmse_MPa_median"]


def test_campaign_results_do_not_depend_on_processes() -> None:
    one = run_campaign(3, ["pwm", "smc"], seed=2, duration=0.5, progress=False, jobs=1)
    two = run_campaign(3, ["pwm", "smc"], seed=2, duration=0.5, progress=False, jobs=2)
    assert two["jobs"] == 2
    for c in ("pwm", "smc"):
        assert one["controllers"][c]["rmse_MPa"] == two["controllers"][c]["rmse_MPa"]


def test_campaign_rejects_bad_input(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["campaign", "--valves", "0", "--no-progress"]) == 2
    assert "--valves must be at least 1" in capsys.readouterr().err
    assert main(["campaign", "--valves", "2", "--controllers", "smc-lpq", "--no-progress"]) == 2
    assert "unknown controller 'smc-lpq'" in capsys.readouterr().err
    assert main(["campaign", "--valves", "2", "--jobs", "0", "--no-progress"]) == 2
    assert "--jobs must be at least 1" in capsys.readouterr().err
