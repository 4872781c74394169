"""The hil_stack fixture: a whole stack from a test, asserted on through its candump log."""

from __future__ import annotations

from typing import Any


def test_lockstep_stack_through_the_fixture(hil_stack: Any, hil_assert: Any) -> None:
    log = hil_stack("smc-lpd", duration=2.0)
    hil_assert.assert_cycle_time(log, "PlantPressures", 0.001, tol_frac=0.02)
    hil_assert.assert_cycle_time(log, "ValveCommandA", 0.010, tol_frac=0.02)
    hil_assert.assert_no_unknown_ids(log)
    hil_assert.assert_no_error_frames(log)
    for ch in (1, 2, 3):
        hil_assert.assert_tracking_rmse(log, f"WheelPressure{ch}", f"PressureRef{ch}", 0.02)
    assert log.summary["mode"] == "lockstep"


def test_lockstep_ranking_matches_table2(hil_stack: Any, hil_assert: Any) -> None:
    # Table 2's ranking through CAN frames (simulated time): smc-lpd < smc < pwm < ol-lpd
    rmse = {}
    for c in ("pwm", "ol-lpd", "smc", "smc-lpd"):
        log = hil_stack(c, duration=6.0)
        rmse[c] = sum(hil_assert.tracking_rmse(log, f"WheelPressure{ch}", f"PressureRef{ch}") for ch in (1, 2, 3))
    assert sorted(rmse, key=rmse.get) == ["smc-lpd", "smc", "pwm", "ol-lpd"], rmse


def test_faults_as_a_list_of_faults(hil_stack: Any) -> None:
    # a list of Fault was an AttributeError traceback ('list' object has no attribute 'validate')
    from hil.run.faults import Fault

    log = hil_stack("smc-lpd", duration=1.0, faults=[Fault("drop", at=0.8, message="PlantPressures", repeat=5,
                                                           every=0.001)])
    assert log.summary["controllers"]["smc-lpd"]["injections"]["records"] == 5
    assert log.summary["faults"]["schedule"][0]["kind"] == "drop"
