"""`hil paper` end to end: every experiment writes its PNG and JSON; the JSON keys are a public interface."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from hil.analysis.paper import EXPERIMENTS
from hil.cli import main


@pytest.fixture(scope="module")
def paper_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("paper")
    assert main(["paper", "--out", str(out), "--no-progress"]) == 0
    return out


def _load(d: Path, name: str) -> dict:
    return json.loads((d / f"{name}.json").read_text())


def test_every_experiment_writes_png_and_json(paper_dir: Path) -> None:
    for name in EXPERIMENTS:
        assert (paper_dir / f"{name}.png").stat().st_size > 10_000
        assert _load(paper_dir, name)["experiment"] == name


def test_fig8_fig9_json(paper_dir: Path) -> None:
    f8 = _load(paper_dir, "fig8")
    assert [(c["current_mA"], c["pm_MPa"]) for c in f8["cases"]] == [(150.0, 3.0), (180.0, 3.0), (210.0, 3.0)]
    assert abs(f8["cases"][0]["dp_MPa"] - 1.39) <= 0.15 and abs(f8["cases"][2]["dp_MPa"] - 2.77) <= 0.15
    assert abs(f8["slope_mA_per_MPa"] - 43.5) <= 0.05 * 43.5
    f9 = _load(paper_dir, "fig9")
    assert [(c["current_mA"], c["pm_MPa"]) for c in f9["cases"]] == [(150.0, 1.0), (150.0, 2.0), (150.0, 3.0)]
    c1, c2, c3 = f9["cases"]
    assert c1["pw_MPa"] < 0.05
    assert abs(c2["dp_MPa"] - c3["dp_MPa"]) <= 0.05 and c3["settle_s"] > c2["settle_s"]
    for c in f8["cases"] + f9["cases"]:
        assert c["pw_MPa"] == pytest.approx(c["pm_MPa"] - c["dp_MPa"], abs=1e-9)


def test_fig16_current_rises_with_temperature(paper_dir: Path) -> None:
    runs = {r["temperature_C"]: r for r in _load(paper_dir, "fig16")["runs"]}
    assert runs[24.0]["mean_command_mA"] > runs[13.0]["mean_command_mA"] > runs[3.0]["mean_command_mA"]
    assert max(r["rmse_MPa"] for r in runs.values()) < 0.02  # the control effect stays the same


def _table2(paper_dir: Path) -> dict[str, dict]:
    rows = _load(paper_dir, "table2")["rows"]
    assert [r["method"] for r in rows] == ["pwm", "ol-lpd", "smc", "smc-lpd", "smc-lpd-adaptive"]
    for r in rows:
        assert len(r["rmse_MPa_by_channel"]) == 3
    return {r["method"]: r for r in rows}


PAPER_METHODS = ("pwm", "ol-lpd", "smc", "smc-lpd")


def test_table2_smc_lpd_is_best(paper_dir: Path) -> None:
    t = _table2(paper_dir)
    best = min((t[m] for m in PAPER_METHODS), key=lambda r: r["rmse_MPa"])
    assert best["method"] == "smc-lpd"
    assert t["smc-lpd"]["improvement_vs_pwm"] > 0.0
    # the open-loop table from valve 1 leaves valves 2 and 3 far off (Fig 15 a)
    ol = t["ol-lpd"]["rmse_MPa_by_channel"]
    assert ol[1] > 5 * ol[0] and ol[2] > 5 * ol[0]


def test_table2_through_can(paper_dir: Path) -> None:
    t = _table2(paper_dir)
    for r in t.values():
        # through CAN is no better than without it on the frames; the FD variant re-rounds less than classic
        assert r["rmse_MPa_can"] > 0 and r["rmse_true_MPa_can"] > 0
    s = t["smc-lpd"]
    assert s["rmse_MPa_can_fd"] < s["rmse_MPa_can"]  # the 10 kPa wheel step of the classic frame costs
    for key in ("rmse_MPa_can", "rmse_MPa_can_fd", "rmse_true_MPa_can_fd"):  # still the best of the paper's four
        assert min((t[m] for m in PAPER_METHODS), key=lambda r: r[key])["method"] == "smc-lpd", key


def test_table2_through_can_fd_meets_the_paper(paper_dir: Path) -> None:
    # issue 12: through the CAN nodes (FD frames at the sensors' resolution, zeros learnt at the standstill)
    # smc-lpd is within the paper's 5.866e-3 MPa on what the ECU measured, on the frames and in true pressure
    s = _table2(paper_dir)["smc-lpd"]
    for key in ("rmse_MPa_can_fd", "rmse_MPa_frames_can_fd", "rmse_true_MPa_can_fd"):
        assert s[key] <= 5.866e-3, (key, s[key])


def test_table2_adaptive_row(paper_dir: Path) -> None:
    from ecu.calibration import nominal_table
    from plant.params import valve_preset

    t = _table2(paper_dir)
    a = t["smc-lpd-adaptive"]
    assert a["paper_rmse_MPa"] is None
    assert a["rmse_true_MPa_can_fd"] <= 5e-3  # issue 12's bound (its goal is 4e-3)
    assert a["rmse_true_MPa_can_fd"] < t["smc-lpd"]["rmse_true_MPa_can_fd"]
    lines = a["identified_lines_can_fd"]
    for ch, valve in ((1, "valve2"), (2, "valve3")):
        want = nominal_table(valve_preset(valve)).slope_mA_per_MPa
        assert abs(lines[ch]["slope_mA_per_MPa"] - want) <= 0.05 * want


def test_table2_smc_lpd_rmse_target(paper_dir: Path) -> None:
    t = _table2(paper_dir)
    assert t["smc-lpd"]["rmse_MPa"] <= 1e-2
    assert t["smc-lpd"]["rmse_MPa_1kHz"] <= 1e-2
    assert all(v <= 1.2e-2 for v in t["smc-lpd"]["rmse_MPa_by_channel"])


@pytest.mark.xfail(strict=True, reason="issue 2 target not reached: the tuned PWM baseline is better than the "
                   "paper's; see docs/model.md, 'Where this falls short'")
def test_table2_improvement_over_pwm_target(paper_dir: Path) -> None:
    assert _table2(paper_dir)["smc-lpd"]["improvement_vs_pwm"] >= 0.80


def test_the_ablation_runs_and_every_step_it_lists_is_accepted(tmp_path: Path) -> None:
    # its steps turn thresholds off with +inf; the laws' parameter check must take that
    assert main(["paper", "ablation", "--out", str(tmp_path), "--no-progress"]) == 0
    steps = _load(tmp_path, "ablation")["steps"]
    assert steps[0]["controller"] == "smc-lpd-printed" and steps[-1]["params"] == {}
    assert steps[-1]["rmse_MPa_mean"] < 0.1 * steps[0]["rmse_MPa_mean"]
