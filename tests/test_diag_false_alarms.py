"""The sensor monitors raise nothing on healthy rigs: a sample of `hil faults --false-alarms` (the full sweep's
figures are in docs/diagnostics.md), and proof that the sweep sees an alarm when there is one."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from ecu.monitor import MonitorParams
from hil.cli import main
from hil.run.lockstep import can_tracking
from hil.scenarios import scenario

pytestmark = pytest.mark.slow


def test_healthy_rigs_raise_no_sensor_fault(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rc = main(["faults", "--false-alarms", "--seeds", "1", "--valves", "6", "--controllers", "smc-lpd,smc-lpd-adaptive",
               "--out", str(tmp_path)])
    result = json.loads((tmp_path / "false_alarms.json").read_text())
    from hil.scenarios import builtin_names

    assert result["scenario_runs"] == len(builtin_names()) * 1 * 2 * 2 and result["tolerance_runs"] == 3 * 2
    assert result["with_alarms"] == [] and rc == 0, result["with_alarms"]
    # every run was a real tracking run, not an empty one
    assert all(r["rmse_MPa_can"] < 0.05 for r in result["runs"] if r["scenario"] not in ("calibration", "steps"))
    assert all(0.0 < r["rmse_MPa_can"] < 1.0 for r in result["runs"] if r["scenario"] == "steps")  # steps: untrackable
    assert "0 run(s) with alarms" in capsys.readouterr().out


def test_the_sweep_counts_an_alarm_when_a_monitor_is_too_tight() -> None:
    # a jump threshold below the sensor noise: a healthy rig now "jumps"; the same counting must see it
    r = can_tracking(scenario("tracking"), "smc-lpd", ecu_options={"monitor": MonitorParams(jump_MPa=0.002)})
    assert r["sensor_faults"] and "jump" in r["sensor_faults"][0][3]
