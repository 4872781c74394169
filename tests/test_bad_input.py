"""Bad input: every case ends in one line `error: ...` on stderr and exit status 2, never a traceback."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from hil.cli import main
from hil.wire.codec import default_dbc_path

ROOT = Path(__file__).resolve().parents[1]
DBC = default_dbc_path().read_text(encoding="cp1252")


def _dbc(tmp_path: Path, text: str, name: str = "bad.dbc") -> str:
    path = tmp_path / name
    path.write_text(text, encoding="cp1252")
    return str(path)


def _without_block(text: str, header: str) -> str:
    lines = text.splitlines()
    i = next(n for n, line in enumerate(lines) if line.startswith(header))
    j = i + 1
    while j < len(lines) and lines[j].startswith(" SG_"):
        j += 1
    fid = header.split()[1]
    rest = [line for line in lines[:i] + lines[j:] if f" {fid} " not in line]
    return "\n".join(rest) + "\n"


DBC_CASES = {
    "syntax": (DBC.replace("BO_ 256 PlantPressures: 8 PLANT", "BO_ 256 PlantPressures 8 PLANT"), "cannot parse"),
    "missing message": (_without_block(DBC, "BO_ 288 AmbientTemperature"),
                        "message 'AmbientTemperature' is missing"),
    "missing signal": ("\n".join(line for line in DBC.splitlines() if "SG_ WheelPressure3 :" not in line),
                       "lacks signal 'WheelPressure3'"),
    "duplicate id": (DBC.replace("BO_ 273 PlantStatusB: 8 PLANT", "BO_ 272 PlantStatusB: 8 PLANT"),
                     "frame ID 0x110 is used by both"),
    "overflow": (DBC.replace("SG_ MasterPressure : 0|12@1+ (0.0025,-0.1) [-0.1|10.1375]",
                             "SG_ MasterPressure : 0|12@1+ (0.0025,-0.1) [-0.1|20.0]"), "12 bits cannot hold"),
    "beyond dlc": (DBC.replace("SG_ WheelPressure4 : 42|10@1+", "SG_ WheelPressure4 : 60|10@1+"),
                   "but the message has only 8 bytes"),
    "not a file": (None, "no such DBC file"),
    # the nodes take their periods from the DBC: one the rig cannot run is refused before anything starts
    "ecu period too long": (DBC.replace('BA_ "GenMsgCycleTime" BO_ 512 10;', 'BA_ "GenMsgCycleTime" BO_ 512 65535;'),
                            "the ECU must send at least every 15 ms"),
    "ecu period not whole ticks": (DBC.replace('BA_ "GenMsgCycleTime" BO_ 256 1;', 'BA_ "GenMsgCycleTime" BO_ 256 3;'),
                                   "not a whole number of plant ticks"),
}


def _err(capsys: pytest.CaptureFixture[str]) -> str:
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1, err
    assert lines[0].startswith("error: ") and "Traceback" not in err
    return lines[0]


@pytest.mark.parametrize("case", sorted(DBC_CASES))
@pytest.mark.parametrize("command", ["run", "plant", "ecu"])
def test_bad_dbc(tmp_path: Path, capsys: pytest.CaptureFixture[str], case: str, command: str) -> None:
    text, expected = DBC_CASES[case]
    path = str(tmp_path / "absent.dbc") if text is None else _dbc(tmp_path, text)
    argv = [command, "--dbc", path, "--duration", "0.1"]
    if command == "run":
        argv += ["--lockstep", "--out", str(tmp_path / "out")]
    assert main(argv) == 2
    line = _err(capsys)
    assert expected in line and "bad.dbc" in line or "absent.dbc" in line


@pytest.mark.parametrize(
    ("argv", "expected"),
    [
        (["run", "--controller", "nope"], "unknown controller 'nope'"),
        (["ecu", "--controller", "all"], "unknown controller 'all'"),
        (["run", "--scenario", "nope"], "unknown scenario 'nope'"),
        (["plant", "--scenario", "nope"], "unknown scenario 'nope'"),
        (["run", "--valves", "valve1,valve9"], "unknown valve preset 'valve9'"),
        (["run", "--valves", "valve1,valve1,valve1,valve1,valve1"], "gives 5 channel(s)"),
        (["run", "--duration", "-1"], "--duration -1.0 must be a positive"),
        (["run", "--duration", "nan"], "must be a positive"),
        (["run", "--lockstep", "--duration", "1e7"], "beyond the longest run this tool takes"),  # before: days of work
        (["record", "--duration", "1e9"], "beyond the longest run this tool takes"),
        (["plant", "--duration", "0"], "must be a positive"),
        (["record", "--duration", "-2"], "must be a positive"),
        (["soak", "--duration", "-5"], "must be a positive"),
        (["faults", "--duration", "1"], "too short"),
        (["run", "-b", "0"], "bitrate 0 must be positive"),
        (["run", "-b", "-500000", "-i", "pcan"], "bitrate -500000 must be positive"),
        (["run", "--lockstep", "-b", "500000"], "the in-process lockstep has its own virtual bus"),
        (["plant", "--bus", "local", "-c", "127.0.0.1:0"], "port 0 is outside 1..65535"),
        (["plant", "--bus", "local", "-c", "10.1.2.3:5000"], "only uses loopback"),
        (["plant", "--bus", "local", "-c", "localhost:http"], "must be HOST:PORT"),
        (["bus", "--port", "70000"], "--port 70000"),
        (["run", "--seed", "-1"], "--seed -1"),
        (["run", "--temperature", "300"], "outside the plant's -40..125"),
        (["run", "--lockstep", "--out", "/proc/hil-cannot-be-here"], "cannot create the directory"),
        (["run", "--bus", "python-can", "-i", "nosuchiface"], "-i nosuchiface: python-can has no such interface"),
        (["ecu", "-i", "socketcn", "-c", "vcan0"], "did you mean socketcan?"),
        (["plant", "--bus", "local"], "--bus local needs the broker's channel"),
        (["run", "--valves", "valve1,,valve2"], "has an empty entry"),
        (["run", "--connect-timeout", "-1"], "--connect-timeout -1.0 must be a number of seconds >= 0"),
        (["run", "--bus", "python-can", "-i", "socketcan", "-c", "nosuchcan9", "--connect-timeout", "0"],
         "cannot open the CAN bus"),
        (["record", "--bus", "local", "-c", "10.0.0.1:5000"], "the command line has no way to expose it"),
        (["run", "-i", "hil-local", "-c", "127.0.0.1:abc"], "127.0.0.1:abc"),  # it was retried for 10 s
        (["bus", "--latency", "--port", "-5"], "drop --port"),
        (["faults", "--seeds", "3"], "--seeds is for --false-alarms"),  # it was ignored
        (["faults", "--false-alarms", "--controllers", ","], "names no law"),  # it ran with no law at all
        (["paper", ""], "unknown experiment(s) ''"),
        (["soak", "--duration", "0.01"], "a soak needs at least 0.1 s"),  # it ran and passed
    ],
)
def test_bad_options(argv: list[str], expected: str, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(argv) == 2
    assert expected in _err(capsys)


def test_unreadable_logs(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    garbage = tmp_path / "garbage.log"
    garbage.write_bytes(b"\x00\xff\xfe binary \x80\x81\n")
    malformed = tmp_path / "malformed.log"
    malformed.write_text("(0.000000) vcan0 100#0011223344556677\nthis is not a candump line\n")
    odd = tmp_path / "odd.log"
    odd.write_text("(0.000000) vcan0 100#001\n")
    cases = [
        (tmp_path / "absent.log", "cannot open the log"),
        (tmp_path, "cannot open the log"),
        (garbage, "not ASCII"),
        (odd, "odd number of hex digits"),
    ]
    for path, expected in cases:
        assert main(["check-log", str(path)]) == 2
        assert expected in _err(capsys)
    # a log with readable frames and a bad line is read, and the bad line makes it fail the check (exit 1)
    assert main(["check-log", str(malformed)]) == 1
    err = capsys.readouterr().err
    assert "malformed.log:2: malformed candump -L line" in err and "Traceback" not in err


def test_check_log_reads_a_good_log(capsys: pytest.CaptureFixture[str]) -> None:
    import json

    assert main(["check-log", str(ROOT / "tests" / "data" / "sample_candump.log")]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["frames"] > 0 and "PlantPressures" in out["by_message"]


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("[[fault]]\nkind = \"explode\"\nat = 1\n", "unknown fault kind 'explode'"),
        ("[[fault]]\nkind = \"drop\"\nmessage = \"Nope\"\nat = 1\n", "message 'Nope' is not in the DBC"),
        ("not toml at all [[[\n", "not valid TOML"),
        ("[[fault]]\nkind = \"drop\"\nmessage = \"PlantPressures\"\nat = 1\ncount = 0\n", "at least 1"),
        # after the run's end (6.3 s with the standstill): it was accepted, never injected, and the run said ok
        ("[[fault]]\nkind = \"sensor_stuck\"\nchannel = 1\nat = 50\n", "at = 50 s is not before the run's end"),
    ],
)
def test_bad_faults_file(tmp_path: Path, capsys: pytest.CaptureFixture[str], text: str, expected: str) -> None:
    path = tmp_path / "f.toml"
    path.write_text(text)
    assert main(["run", "--lockstep", "--faults", str(path), "--out", str(tmp_path / "o")]) == 2
    line = _err(capsys)
    assert expected in line and "f.toml" in line


def test_missing_faults_file(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["run", "--lockstep", "--faults", str(tmp_path / "nope.toml")]) == 2
    assert "cannot read the faults file" in _err(capsys)


def _subprocess(*argv: str) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    return subprocess.run([sys.executable, "-m", "hil.cli", *argv], cwd=ROOT, env=env, capture_output=True,
                          text=True, timeout=120)


def test_real_process_bad_dbc_and_bad_faults(tmp_path: Path) -> None:
    text, _ = DBC_CASES["duplicate id"]
    res = _subprocess("run", "--dbc", _dbc(tmp_path, text), "--duration", "1")
    assert res.returncode == 2
    assert res.stderr.strip().count("\n") == 0 and res.stderr.startswith("error: ")
    assert "frame ID 0x110 is used by both" in res.stderr and "Traceback" not in res.stderr
    bad = tmp_path / "f.toml"
    bad.write_text("[[fault]]\nkind = \"drop\"\n")
    res = _subprocess("run", "--faults", str(bad), "--lockstep")
    assert res.returncode == 2 and res.stderr.startswith("error: ") and "missing 'at'" in res.stderr
    res = _subprocess("check-log", str(tmp_path / "absent.log"))
    assert res.returncode == 2 and res.stderr.startswith("error: ") and "Traceback" not in res.stderr


# ------------------------------------- offline commands: every --out problem and bad campaign option
# ("a run never lies", item 9). Each case failed before: a traceback (FileExistsError, FileNotFoundError,
# IsADirectoryError after the whole computation, OverflowError, numpy's ValueError), or exit 0 with files
# written into the current directory (--out '') or a campaign RMSE of 0.0 from no samples at all.

_OFFLINE = {  # the cheapest run of each command that writes into --out (or --json)
    "paper": ["paper", "fig7"],
    "campaign": ["campaign", "--valves", "1", "--controllers", "pwm", "--duration", "0.2"],  # progress bar on
    "faults": ["faults"],
    "soak": ["soak", "--duration", "1"],
}


def _offline(*argv: str, cwd: Path = ROOT) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    return subprocess.run([sys.executable, "-m", "hil.cli", *argv], cwd=cwd, env=env, capture_output=True,
                          text=True, timeout=120)


def _only_error(res: subprocess.CompletedProcess[str], *expected: str) -> None:
    """Exit status 2 and exactly one stderr line, `error: ...` (a progress bar would be a second line)."""
    lines = [line for line in res.stderr.splitlines() if line.strip()]
    assert res.returncode == 2, res.stderr[-2000:]
    assert "Traceback" not in res.stderr and len(lines) == 1 and lines[0].startswith("error: "), res.stderr[-2000:]
    assert res.stdout == "", res.stdout[-2000:]  # nothing computed, nothing reported
    for text in expected:
        assert text in lines[0], lines[0]


@pytest.mark.parametrize("command", sorted(_OFFLINE))
def test_offline_out_on_a_file(tmp_path: Path, command: str) -> None:
    target = tmp_path / "a-file"
    target.write_text("keep me\n")
    _only_error(_offline(*_OFFLINE[command], "--out", str(target)), "--out", "not a directory")
    assert target.read_text() == "keep me\n"


@pytest.mark.parametrize("command", sorted(_OFFLINE))
def test_offline_out_that_cannot_be_created(command: str) -> None:
    _only_error(_offline(*_OFFLINE[command], "--out", "/proc/hil-cannot-be-here/out"), "--out",
                "cannot create the directory")


@pytest.mark.parametrize("command", sorted(_OFFLINE))
def test_offline_empty_out_is_refused(tmp_path: Path, command: str) -> None:
    _only_error(_offline(*_OFFLINE[command], "--out", "", cwd=tmp_path), "--out '' is empty")
    assert list(tmp_path.iterdir()) == []  # before: the results landed in the current directory


@pytest.mark.parametrize(
    ("argv", "taken"),
    [(["run", "--lockstep", "--duration", "0.2"], "candump.log"),
     (["run", "--lockstep", "--duration", "0.2"], "events.jsonl"),
     (_OFFLINE["campaign"], "rmse.npy")],
)
def test_an_output_file_name_taken_by_a_directory_is_one_line(tmp_path: Path, argv: list[str], taken: str) -> None:
    out = tmp_path / "out"
    (out / taken).mkdir(parents=True)
    (out / taken / "mine.txt").write_text("keep me\n")
    _only_error(_offline(*argv, "--out", str(out)), f"{taken} there is a directory", "remove or rename it")
    assert (out / taken / "mine.txt").read_text() == "keep me\n"


@pytest.mark.parametrize(
    ("json_path", "expected"),
    [("{tmp}", "is a directory"), ("{tmp}/absent/bench.json", "does not exist"),
     ("/proc/hil-cannot-be-here.json", "cannot write the file"), ("", "--json '' is empty")],
)
def test_bench_json_is_checked_before_measuring(tmp_path: Path, json_path: str, expected: str) -> None:
    _only_error(_offline("bench", "--smoke", "--json", json_path.format(tmp=tmp_path), cwd=tmp_path), expected)
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize(
    ("extra", "expected"),
    [
        (["--duration", "inf"], "must be a positive, finite number"),
        (["--duration", "nan"], "must be a positive, finite number"),
        (["--seed", "-1"], "--seed -1 must be a non-negative integer"),
        (["--seed", str(2**63)], "below 2**63"),
        (["--duration", "0.0001"], "gives 0 tracking sample(s)"),  # before: RMSE 0.0000 written as a result
        (["--duration", "0.05"], "an RMSE needs at least 10"),
        (["--controllers", ","], "--controllers is empty"),
        (["--valves", "100000000"], "beyond the largest campaign"),  # before: a MemoryError traceback
        (["--duration", "1e4"], "per valve is beyond 600 s"),
        (["--chunk", "1000"], "must be a multiple of 256"),
        (["--controllers", "pwm,smc,pwm"], "pwm given more than once"),  # it ran pwm twice
    ],
)
def test_bad_campaign_options(tmp_path: Path, extra: list[str], expected: str) -> None:
    argv = ["campaign", "--valves", "1", "--controllers", "pwm", "--out", str(tmp_path / "c"), *extra]
    _only_error(_offline(*argv), expected)
    assert not (tmp_path / "c" / "campaign.json").exists()


@pytest.mark.parametrize("param", ["lam=-5", "lam=0", "k=1e300", "rise_window=-1", "rise_window=2.5", "k=inf",
                                   "coarse_rise_window=0", "coarse_rise_window=2.5", "reading_lsb_MPa=-0.01"])
def test_a_gain_out_of_its_range_is_one_line(param: str, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["run", "--lockstep", "--duration", "0.5", "--param", param, "--out", "/nonexistent-not-used"]) == 2
    assert "param" in _err(capsys)


def test_a_zero_boundary_layer_is_refused(capsys: pytest.CaptureFixture[str]) -> None:
    # the classic SMC divides by phi: with phi=0 the run died in a ZeroDivisionError, summary left "running"
    argv = ["run", "--lockstep", "--controller", "smc", "--duration", "0.5", "--param", "phi=0"]
    assert main([*argv, "--out", "/nonexistent-not-used"]) == 2
    assert "phi=0 must be positive" in _err(capsys)


@pytest.mark.parametrize("option", ["--scenario", "--table"])
def test_scenario_and_table_files_are_read_with_a_bound(option: str, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["run", "--lockstep", option, "/dev/zero", "--out", "/nonexistent-not-used"]) == 2
    assert "not a regular file" in _err(capsys)


def test_a_table_nested_too_deeply_is_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    deep = tmp_path / "deep.json"
    deep.write_text("[" * 100_000 + "]" * 100_000)  # under the 1 MiB bound: it was a RecursionError traceback
    assert main(["run", "--lockstep", "--table", str(deep), "--out", str(tmp_path / "o")]) == 2
    assert "nested too deeply" in _err(capsys)


@pytest.mark.parametrize(("text", "expected"), [
    ('{"channels": [{"channel": 1, "slop": 43.5, "offset_mA": 85.8}]}', "unknown key 'slop'; the keys are"),
    ('{"temperature_C": "hot", "channels": [{"channel": 1, "slope_mA_per_MPa": 43.5, "offset_mA": 85.8}]}',
     "'temperature_C' is 'hot'"),
    # accepted before (the file's range was 1..1000 mA/MPa, -1000..1500 mA), though a UDS write refused it
    ('{"channels": [{"channel": 1, "slope_mA_per_MPa": 800, "offset_mA": 85.8}]}',
     "800 mA/MPa + 85.8 mA is not a valve's line (slope 5..500 mA/MPa, offset 0..1000 mA); recalibrate"),
    ('{"channels": [{"channel": 1, "slope_mA_per_MPa": 43.5, "offset_mA": -20}]}',
     "43.5 mA/MPa - 20 mA is not a valve's"),
])
def test_a_table_with_a_typo_is_refused(tmp_path: Path, capsys: pytest.CaptureFixture[str], text: str,
                                        expected: str) -> None:
    # both were read silently: the typo's value left unread (then a missing-slope error at best)
    table = tmp_path / "t.json"
    table.write_text(text)
    assert main(["run", "--lockstep", "--table", str(table), "--out", str(tmp_path / "o")]) == 2
    assert expected in _err(capsys)


def test_version_is_answered(capsys: pytest.CaptureFixture[str]) -> None:
    from importlib.metadata import version

    with pytest.raises(SystemExit) as e:
        main(["--version"])
    assert e.value.code == 0
    assert capsys.readouterr().out.strip() == f"hil (brake-hil) {version('brake-hil')}"
