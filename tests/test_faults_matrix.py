"""`hil faults`: the whole matrix in lockstep, judged from faults.json (about 10 s)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from hil.cli import main
from hil.run.faultmatrix import CASES, frame_accounting

KEYS = {"fault", "injected", "detected", "reaction_ms", "lost_frames", "outcome"}


@pytest.fixture(scope="module")
def matrix(tmp_path_factory: pytest.TempPathFactory) -> tuple[dict, str]:
    import contextlib
    import io

    out = tmp_path_factory.mktemp("faults")
    buf = io.StringIO()  # capsys is function-scoped: the module-scoped run captures its own stdout
    with contextlib.redirect_stdout(buf):
        rc = main(["faults", "--out", str(out)])
    assert rc == 0, buf.getvalue()
    return json.loads((out / "faults.json").read_text()), buf.getvalue()


def test_every_case_is_reported(matrix: tuple[dict, str]) -> None:
    result, printed = matrix
    assert result["mode"] == "lockstep"
    assert [c["fault"] for c in result["cases"]] == [c.name for c in CASES]
    for c in result["cases"]:
        assert KEYS <= c.keys()
        assert c["fault"] in printed
    assert printed.splitlines()[1].split()[:6] == ["fault", "injected", "detected", "reaction_ms", "lost_frames",
                                                    "outcome"]


def test_every_protected_fault_is_detected(matrix: tuple[dict, str]) -> None:
    result, _ = matrix
    for c in result["cases"]:
        if c["protected"]:
            assert c["injected"] > 0 and c["detected"] == c["injected"], c
        assert c["pass"], c
    assert result["all_pass"]


def test_reaction_bounds(matrix: tuple[dict, str]) -> None:
    by = {c["fault"]: c for c in matrix[0]["cases"]}
    loss = by["command loss: drop ValveCommandA 100 ms"]
    assert loss["reaction_ms"] <= 31.0 and loss["since_last_valid_ms"] <= 31.0  # 3 ECU periods + 1 plant tick
    sensor = by["sensor loss: drop PlantPressures 100 ms"]
    assert sensor["reaction_ms"] <= 30.0  # 3 ECU periods
    for name in ("ECU bus-off 100 ms (emulated)", "ECU kill and restart (down 200 ms)"):
        assert by[name]["reaction_ms"] <= 31.0
    for name in ("plant bus-off 100 ms (emulated)", "plant restart (down 200 ms)"):
        assert by[name]["reaction_ms"] <= 30.0


def test_no_frame_lost_beyond_the_injected(matrix: tuple[dict, str]) -> None:
    for c in matrix[0]["cases"]:
        assert c["unexpected_lost"] == 0, c
        assert c["false_alarms"] == 0, c
    by = {c["fault"]: c for c in matrix[0]["cases"]}
    assert by["drop PlantPressures (burst of 5)"]["lost_frames"] == 25
    assert by["duplicate PlantPressures"]["lost_frames"] == 0 and by["duplicate PlantPressures"]["duplicated"] == 5
    assert by["delay PlantPressures 3 ms (reorder)"]["reordered"] == 5


def test_frame_accounting_on_a_clean_log() -> None:
    from hil.analysis.candump import load_log

    log = load_log(Path(__file__).parent / "data" / "sample_candump.log")
    acc = frame_accounting(log)
    assert acc["duplicated"] == 0 and acc["reordered"] == 0


def test_every_case_has_a_folder_of_its_own_and_a_sign_is_spelt_out() -> None:
    from hil.run.faultmatrix import CASES, case_folder

    folders = [case_folder(c.name) for c in CASES]
    assert len(set(folders)) == len(folders)  # +0.3 and -0.3 MPa differed only in their numbers before
    assert case_folder("sensor bias -0.3 MPa on wheel 1") == "sensor-bias-minus-0-3-mpa-on-wheel-1"
    assert case_folder("sensor drift +10 MPa/s on wheel 1") == "sensor-drift-plus-10-mpa-s-on-wheel-1"
    assert case_folder("ECU bus-off 100 ms (emulated)") == "ecu-bus-off-100-ms-emulated"  # a dash in a word
    assert all(len(f) <= 40 and not f.endswith("-") for f in folders)
