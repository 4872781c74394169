"""What a standalone node's own report makes it say on exit (hil.cli.node._own_problems): a rig whose ECU died,
a second ECU on the bus, an ECU on the wrong DBC, a loop that missed deadlines. All of these exited 0, the
figures only in the JSON (hostile tester); the limits are hil run's (hil.run.verdict)."""

from __future__ import annotations

from typing import Any

from hil.cli.node import _own_problems


def _plant(**extra: Any) -> dict[str, Any]:
    base: dict[str, Any] = {"safety": {"timed_out": [False] * 3, "timeouts": 0, "command_timeout_ms": 30.0},
                            "scenario": {"started": True}, "e2e": {"ValveCommandA": {"counts": {"OK": 600}}},
                            "overruns": 0, "ticks": 6300}
    base.update(extra)
    return base


def test_a_clean_rig_and_ecu_say_nothing() -> None:
    assert _own_problems("plant", _plant()) == []
    assert _own_problems("ecu", {"safety": {"state": 2}, "node": {}, "overruns": 3, "ticks": 900,
                                 "e2e": {"PlantPressures": {"counts": {"OK": 6300, "NONEWDATA": 40}}}}) == []


def test_the_rig_s_problems() -> None:
    died = _own_problems("plant", _plant(safety={"timed_out": [True] * 3, "timeouts": 3, "command_timeout_ms": 30.0}))
    assert died[0].startswith("the rig de-energised valves 3 time(s) for a command timeout (no valid ValveCommand "
                              "within 30 ms") and died[1].startswith("valve(s) 1, 2, 3 ended the run de-energised")
    fewer = _own_problems("plant", _plant(safety={"timed_out": [False, False, True], "timeouts": 0}))
    assert fewer == ["valve(s) 3 ended the run de-energised, without valid commands (no ECU ran, the ECU stopped, "
                     "or it runs fewer --channels than the rig has)"]
    two = _own_problems("plant", _plant(e2e={"ValveCommandA": {"counts": {"OK": 10, "WRONGSEQUENCE": 1911}}}))
    assert two == ["the rig received ValveCommandA with WRONGSEQUENCE 1911 (frames lost, or a second sender of them)"]
    # 0.5 % of the deadlines: 31 of 6331 is within, 32 of 6332 is not
    assert _own_problems("plant", _plant(overruns=31, ticks=6300)) == []
    assert _own_problems("plant", _plant(overruns=32, ticks=6300)) == [
        "the rig missed 32 of its 6332 deadlines, ran 6300 (limit 0.5%)"]


def test_the_ecu_s_problems() -> None:
    wrong_dbc = {"safety": {"state": 0}, "node": {"rx_decode_errors": 3290}, "e2e": {}, "overruns": 0, "ticks": 600}
    assert _own_problems("ecu", wrong_dbc) == [
        "the ECU never left init: 3290 frames could not be decoded: is the rig's DBC this one (--dbc)?"]
    alone = {"safety": {"state": 0}, "node": {}, "e2e": {}, "overruns": 0, "ticks": 300}
    assert _own_problems("ecu", alone) == ["the ECU never left init: no rig's valid PlantPressures and demand came"]
    # an ECU that served one rig after another sees the new rig's counters start again: not judged here (the log
    # is: hil check-log), nor is a rig that stops before the ECU does
    second_rig = {"safety": {"state": 2}, "node": {}, "overruns": 0, "ticks": 900,
                  "e2e": {"PlantPressures": {"counts": {"OK": 100, "WRONGSEQUENCE": 1}},
                          "BrakePressureDemand": {"counts": {"OK": 60, "REPEATED": 1}}}}
    assert _own_problems("ecu", second_rig) == []
    assert _own_problems("ecu", {**second_rig, "overruns": 10}) == [
        "the ECU missed 10 of its 910 deadlines, ran 900 (limit 0.5%)"]


def test_a_rig_without_demand_leaves_its_valves_to_the_calibrator() -> None:
    # the calibration rig: `hil calibrate` leaves once it has its table, and the rig runs on (exit 0 again)
    left = _plant(safety={"timed_out": [True] * 2, "timeouts": 2, "command_timeout_ms": 30.0},
                  scenario={"started": True, "demand_used": False})
    assert _own_problems("plant", left) == []
    assert len(_own_problems("plant", {**left, "scenario": {"started": True, "demand_used": True}})) == 2
