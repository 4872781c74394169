"""`hil export` and `hil run --mf4`: every format read back with an independent library (asammdf for MF4,
python-can's BLFReader/ASCReader, the csv module), against the log decoded independently (python-can's
candump reader and cantools); and hostile input: one `error:` line, exit 2, no file."""

from __future__ import annotations

import csv
import json
import os
import re
import subprocess
import sys
from pathlib import Path
from typing import Any

import can
import cantools
import numpy as np
import pytest

from hil import restore_asammdf
from hil.analysis.export import export_log
from hil.cli import main
from hil.wire.dbcfile import default_dbc_path

restore_asammdf()  # hil hides asammdf from python-can's import (hil/__init__.py); this test reads MF4 with it
import asammdf  # noqa: E402  (a dependency of the package: missing, the test must fail, not skip)

ROOT = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "PYTHONPATH": str(ROOT)}
EPOCH = 1_700_000_000  # the hostile log's absolute time origin, so absolute timestamps are exercised


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A real run, `hil run --lockstep --mf4` as a user types it (0.3 s standstill + 0.5 s)."""
    out = tmp_path_factory.mktemp("run")
    res = subprocess.run([sys.executable, "-m", "hil.cli", "run", "--lockstep", "--duration", "0.5", "--mf4",
                          "--no-progress", "--out", str(out)], cwd=ROOT, env=ENV, capture_output=True, text=True,
                         timeout=120)
    assert res.returncode == 0, res.stdout + res.stderr
    assert f"wrote {out / 'candump.mf4'}" in res.stdout
    return out


@pytest.fixture(scope="module")
def fd_log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from hil.run.lockstep import run_lockstep
    from hil.scenarios import scenario

    out = tmp_path_factory.mktemp("fd")
    run_lockstep(scenario("tracking"), "smc-lpd", out, duration=0.2, dbc="fd")
    return out / "candump.log"


def _line(t_ns: int, frame: str) -> str:
    return f"({t_ns // 10**9}.{t_ns % 10**9 // 1000:06d}) vcan0 {frame} R"


@pytest.fixture(scope="module")
def hostile_log(run_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The run's first 300 frames moved to an absolute epoch, then frames no DBC decodes: unknown 11- and 29-bit
    IDs, a known ID at the wrong length, a remote frame, an error frame, an FD frame with BRS and ESI, and a
    PlantPressures frame whose CRC is broken (decoded anyway)."""
    lines = (run_dir / "candump.log").read_text().splitlines()[:300]
    out = []
    t = 0
    for ln in lines:
        stamp, rest = ln.split(" ", 1)
        sec, frac = stamp.strip("()").split(".")
        t = (EPOCH + int(sec)) * 10**9 + int(frac) * 1000
        out.append(f"({t // 10**9}.{t % 10**9 // 1000:06d}) {rest}")
    pp = next(ln for ln in lines if " 100#" in ln).split("#")[1].split()[0]
    broken = pp[:-2] + f"{int(pp[-2:], 16) ^ 0xFF:02X}"
    extra = ["7FF#0102", "100#0102", "123#R3", "20000080#0000000000000000", "1ABCDE12#DEADBEEF",
             "7E0##3000102030405060708090A0B", f"100#{broken}"]
    for k, frame in enumerate(extra):
        out.append(_line(t + (k + 1) * 100_000, frame))
    path = tmp_path_factory.mktemp("hostile") / "hostile.log"
    path.write_text("\n".join(out) + "\n")
    return path


@pytest.fixture(scope="module")
def odd_log(hostile_log: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The hostile log with 20 more remote frames and 20 more error frames: several chunks of 7 of each."""
    lines = hostile_log.read_text().splitlines()
    stamp = lines[-1].split(" ", 1)[0].strip("()")
    t = int(stamp.split(".")[0]) * 10**9 + int(stamp.split(".")[1]) * 1000
    for k in range(40):
        lines.append(_line(t + (k + 1) * 100_000, "123#R3" if k % 2 else "20000080#0000000000000000"))
    path = tmp_path_factory.mktemp("odd") / "odd.log"
    path.write_text("\n".join(lines) + "\n")
    return path


def _independent(path: Path, dbc: Path) -> tuple[list[can.Message], dict[str, Any]]:
    """The log read by python-can's candump reader and decoded by cantools: no code of this project."""
    msgs = list(can.CanutilsLogReader(path))
    db = cantools.database.load_file(dbc)
    by_id = {m.frame_id: m for m in db.messages}
    decoded: dict[str, list[tuple[float, dict[str, float]]]] = {}
    for m in msgs:
        spec = by_id.get(m.arbitration_id)
        if spec is None or m.is_error_frame or m.is_remote_frame or len(m.data) != spec.length \
                or m.is_fd != spec.is_fd:
            continue
        values = spec.decode(bytes(m.data), decode_choices=False)
        decoded.setdefault(spec.name, []).append((m.timestamp, values))
    return msgs, decoded


def _export(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str, str]:
    rc = main(["export", *argv])
    out, err = capsys.readouterr()
    return rc, out, err


# --- MF4 -----------------------------------------------------------------------------------------------------


def test_run_mf4_has_the_wheel_pressures_in_mpa_as_the_log_decodes_them(run_dir: Path) -> None:
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["status"] == "ok"
    assert summary["controllers"]["smc-lpd"]["mf4"] == str(run_dir / "candump.mf4")
    msgs, decoded = _independent(run_dir / "candump.log", default_dbc_path())
    t0 = msgs[0].timestamp
    with asammdf.MDF(run_dir / "candump.mf4") as mdf:
        for name, signal, unit, step in (("PlantPressures", "WheelPressure1", "MPa", 0.01),
                                         ("ValveCommandA", "CoilCurrentCmd1", "mA", 0.1),
                                         ("PlantPressures", "MasterPressure", "MPa", 0.0025)):
            got = mdf.get(signal)
            want_t = np.array([t for t, _ in decoded[name]]) - t0
            want = np.array([v[signal] for _, v in decoded[name]])
            assert got.unit == unit
            assert len(got.samples) == len(want) > 50
            np.testing.assert_allclose(got.timestamps, want_t, atol=1e-6)
            np.testing.assert_allclose(got.samples, want, atol=step / 2)
        # one channel group per message, its own time base: the 1 ms and the 10 ms messages differ in length
        assert len(mdf.get("WheelPressure1").timestamps) == 10 * len(mdf.get("CoilCurrentCmd1").timestamps)
        assert np.ptp(np.asarray(mdf.get("WheelPressure1").samples)) > 0.3  # the run braked: not all zeros


def test_export_mf4_keeps_the_raw_frames_and_the_dbc(run_dir: Path, tmp_path: Path,
                                                     capsys: pytest.CaptureFixture[str]) -> None:
    log = run_dir / "candump.log"
    frames = len(log.read_text().splitlines())
    out = tmp_path / "x.mf4"
    rc, text, err = _export(capsys, str(log), "--out", str(out))  # the format from the suffix
    assert rc == 0, err
    dbc = default_dbc_path()
    seen = {m.arbitration_id for m in can.CanutilsLogReader(log)}
    present = [m for m in cantools.database.load_file(dbc).messages if m.frame_id in seen and m.signals]
    assert len(present) >= 10  # the run's periodic messages, one channel group each
    assert f"wrote {out} (MF4, {out.stat().st_size} bytes): {frames} frames; {len(present)} messages, " \
           f"{sum(len(m.signals) for m in present)} signals; 0 frames not decoded" in text
    assert f"all {frames} frames raw as ASAM CAN bus-logging records; brake_hil.dbc attached" in text
    with asammdf.MDF(out) as mdf:
        raw = mdf.get("CAN_DataFrame.ID")
        assert len(raw.samples) == frames
        assert sorted({int(i) for i in raw.samples}) == sorted({m.arbitration_id for m in can.CanutilsLogReader(log)})
        data, name, _ = mdf.extract_attachment(0)
        assert name.name == "brake_hil.dbc" and data == dbc.read_bytes()
        groups = [g.channel_group.acq_name for g in mdf.groups]
        assert groups == [m.name for m in present] + ["CAN1"]  # DBC order, then the raw frames
        assert {"PlantPressures", "ValveCommandA", "EcuStatusA"} <= set(groups)
        assert mdf.get("PlantPressures.AliveCounter").samples.max() == 14  # qualified names for shared signals
        mine = mdf.get("WheelPressure1")
        again = mdf.extract_bus_logging({"CAN": [(str(dbc), 0)]})  # the raw part decodes on its own
        theirs = again.get("WheelPressure1")
        np.testing.assert_allclose(np.asarray(theirs.samples, dtype=float), mine.samples, atol=1e-9)
        np.testing.assert_allclose(theirs.timestamps, mine.timestamps, atol=1e-9)


def test_mf4_of_a_can_fd_log(fd_log: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "fd.mf4"
    rc, text, err = _export(capsys, str(fd_log), "--dbc", "fd", "--format", "mf4", "--out", str(out))
    assert rc == 0, err
    assert "0 frames not decoded" in text and " CAN FD" in text
    dbc = default_dbc_path("fd")
    _, decoded = _independent(fd_log, dbc)
    want = np.array([v["WheelPressure1"] for _, v in decoded["PlantPressures"]])
    with asammdf.MDF(out) as mdf:
        got = mdf.get("WheelPressure1")
        assert got.unit == "MPa" and len(got.samples) == len(want) == 500
        np.testing.assert_allclose(got.samples, want, atol=0.00025 / 2)
        ids = np.asarray(mdf.get("CAN_DataFrame.ID").samples)
        edl = np.asarray(mdf.get("CAN_DataFrame.EDL").samples)
        brs = np.asarray(mdf.get("CAN_DataFrame.BRS").samples)
        lengths = np.asarray(mdf.get("CAN_DataFrame.DataLength").samples)
        assert (edl[ids == 0x100] == 1).all() and (brs[ids == 0x100] == 1).all() and (edl[ids != 0x100] == 0).all()
        assert (lengths[ids == 0x100] == 12).all()
        again = mdf.extract_bus_logging({"CAN": [(str(dbc), 0)]})
        np.testing.assert_allclose(np.asarray(again.get("WheelPressure1").samples, dtype=float), got.samples,
                                   atol=1e-9)
    # read with the classic DBC, the FD frames are kept raw, counted and explained
    rc, text, err = _export(capsys, str(fd_log), "--out", str(tmp_path / "classic.mf4"))
    assert rc == 0 and "500 frames not decoded (0 of IDs the DBC does not know, 500 undecodable)" in text
    assert "is exported with --dbc fd" in err


def test_mf4_counts_what_the_dbc_does_not_decode(hostile_log: Path, tmp_path: Path) -> None:
    result = export_log(hostile_log, tmp_path / "h.mf4", "mf4")
    assert (result.frames, result.unknown_id, result.undecodable, result.error_frames, result.crc_failures) == \
        (307, 4, 1, 1, 1)
    assert result.decoded == 300 + 1  # the run's frames and the broken-CRC one
    with asammdf.MDF(tmp_path / "h.mf4") as mdf:
        assert mdf.header.start_time.timestamp() == pytest.approx(EPOCH, abs=1)
        ids = [int(i) for i in mdf.get("CAN_DataFrame.ID").samples]
        assert ids[-5:] == [0x7FF, 0x100, 0x1ABCDE12, 0x7E0, 0x100] and len(ids) == 305  # all but remote and error
        assert [int(i) for i in mdf.get("CAN_RemoteFrame.ID").samples] == [0x123]
        assert len(mdf.get("CAN_ErrorFrame.ID").samples) == 1
        ide = dict(zip(ids, (int(v) for v in mdf.get("CAN_DataFrame.IDE").samples)))
        assert ide[0x1ABCDE12] == 1 and ide[0x7FF] == 0


def test_messages_without_signals_and_a_raw_payload(tmp_path: Path, run_dir: Path) -> None:
    """Diagnostic frames declared in the DBC with no signals (0x740) or one raw payload signal (0x748)."""
    dbc = tmp_path / "diag.dbc"
    # the packaged DBC's own diagnostic messages (with a 64-bit payload signal) give way to this test's pair
    text = re.sub(r"BO_ (1856|1864|2015) .*?\n\n", "", default_dbc_path().read_text(), flags=re.S)
    text = "".join(line for line in text.splitlines(keepends=True)
                   if not re.search(r"BO_ (1856|1864|2015)\b", line))
    dbc.write_text(text.replace(
        "BO_ 256 PlantPressures:", 'BO_ 1856 DiagRequest: 8 Vector__XXX\n\nBO_ 1864 DiagResponse: 8 ECU\n'
        ' SG_ Payload : 0|56@1+ (1,0) [0|0] "" Vector__XXX\n\nBO_ 256 PlantPressures:', 1))
    lines = (run_dir / "candump.log").read_text().splitlines()[:50]
    lines += ["(0.100000) vcan0 740#0322F19000000000 R", "(0.101000) vcan0 748#0662F19001020300 R",
              "(0.102000) vcan0 748#0662 R"]  # the last one unpadded: wrong length, kept raw
    log = tmp_path / "diag.log"
    log.write_text("\n".join(lines) + "\n")
    result = export_log(log, tmp_path / "d.mf4", "mf4", str(dbc))
    assert (result.without_signals, result.undecodable, result.unknown_id) == (1, 1, 0)
    with asammdf.MDF(tmp_path / "d.mf4") as mdf:
        assert "DiagRequest" not in [g.channel_group.acq_name for g in mdf.groups]
        assert [int(v) for v in mdf.get("Payload").samples] == [0x3020190F16206]
        assert list(mdf.get("CAN_DataFrame.ID").samples).count(0x748) == 2
    csv_result = export_log(log, tmp_path / "d.csv", "csv", str(dbc))
    rows = list(csv.DictReader((tmp_path / "d.csv").open()))
    assert csv_result.without_signals == 1 and rows[-3]["message"] == "DiagRequest"
    assert rows[-2]["DiagResponse.Payload"] == str(0x3020190F16206) and rows[-1]["message"] == ""


# --- BLF and ASC ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("fmt", ["blf", "asc"])
@pytest.mark.parametrize("which", ["run", "fd", "hostile"])
def test_blf_and_asc_hold_every_frame(fmt: str, which: str, run_dir: Path, fd_log: Path, hostile_log: Path,
                                      tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    log = {"run": run_dir / "candump.log", "fd": fd_log, "hostile": hostile_log}[which]
    out = tmp_path / f"x.{fmt}"
    rc, text, err = _export(capsys, str(log), "--format", fmt, "--out", str(out))
    assert rc == 0, err
    want = list(can.CanutilsLogReader(log))
    got = list(can.BLFReader(out) if fmt == "blf" else can.ASCReader(out))
    assert f"{len(want)} frames" in text and len(got) == len(want)
    t0 = want[0].timestamp
    for w, g in zip(want, got):
        assert g.is_error_frame == w.is_error_frame
        if w.is_error_frame:  # python-can's candump reader drops the error class (ID) and data; its ASC writer too
            assert (g.arbitration_id, bytes(g.data)) == ((0x80, bytes(8)) if fmt == "blf" else (0, b""))
            continue
        assert (g.arbitration_id, g.is_extended_id, g.is_remote_frame, g.is_fd) == \
            (w.arbitration_id, w.is_extended_id, w.is_remote_frame, w.is_fd), (w, g)
        assert (g.bitrate_switch, g.error_state_indicator) == (w.bitrate_switch, w.error_state_indicator)
        assert bytes(g.data) == bytes(w.data) and g.dlc == w.dlc
        if fmt == "blf":  # absolute, nanoseconds from a start time kept to the millisecond
            assert g.timestamp == pytest.approx(w.timestamp, abs=1e-6)
        else:  # relative to the first frame, microseconds
            assert g.timestamp == pytest.approx(w.timestamp - t0, abs=1e-6)
    if which == "fd":
        assert sum(m.is_fd and m.bitrate_switch for m in got) == 500
    if which == "hostile":
        assert sum(m.error_state_indicator for m in got) == 1 and got[-2].is_fd


# --- CSV -----------------------------------------------------------------------------------------------------


def test_csv_one_row_per_frame_with_units(hostile_log: Path, tmp_path: Path,
                                          capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "h.csv"
    rc, text, err = _export(capsys, str(hostile_log), "--out", str(out))
    assert rc == 0, err
    assert "5 frames not decoded (4 of IDs the DBC does not know, 1 undecodable)" in text
    assert "1 with a failing CRC" in text and "fail their E2E CRC" in err
    with out.open(newline="") as fh:
        rows = list(csv.reader(fh))
    header, body = rows[0], rows[1:]
    assert header[:5] == ["time [s]", "id", "message", "flags", "data"]
    assert "PlantPressures.WheelPressure1 [MPa]" in header and "ValveCommandA.CoilCurrentCmd1 [mA]" in header
    assert "PlantPressures.AliveCounter" in header  # no unit, no brackets
    msgs, decoded = _independent(hostile_log, default_dbc_path())
    assert len(body) == len(msgs) == 307
    col = header.index("PlantPressures.WheelPressure1 [MPa]")
    t0 = msgs[0].timestamp
    pp = [r for r in body if r[2] == "PlantPressures"]
    want = decoded["PlantPressures"]
    assert len(pp) == len(want)
    for r, (t, values) in zip(pp, want):
        assert float(r[0]) == pytest.approx(t - t0, abs=1e-6)
        assert float(r[col]) == pytest.approx(values["WheelPressure1"], abs=1e-9)  # exact to the resolution
    for r, m in zip(body, msgs):
        assert r[4] == bytes(m.data).hex().upper() or m.is_remote_frame or m.is_error_frame
    others = [r for r in body if r[2] != "PlantPressures"]
    assert all(r[col] == "" for r in others)
    tail = {r[1]: r for r in body[-7:]}
    assert tail["1ABCDE12"][3] == "EXT" and tail["7E0"][3] == "FD BRS ESI" and tail["123"][3] == "RTR"
    assert tail["7FF"][2] == "" and all(c == "" for c in tail["7FF"][5:])
    assert tail["080"][3] == "ERR" and tail["080"][4] == "00" * 8  # the error class kept, as candump logs it


# --- hostile input -------------------------------------------------------------------------------------------


def _no_file(d: Path, name: str) -> None:
    assert not (d / name).exists()
    assert not [p.name for p in d.iterdir() if p.name.endswith(".part")]


def test_a_malformed_log_is_one_error_line_and_no_file(run_dir: Path, tmp_path: Path,
                                                       capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "bad.log"
    lines = (run_dir / "candump.log").read_text().splitlines()[:20]
    bad.write_text("\n".join(lines[:10] + ["(0.004000) vcan0 100#ZZ R"] + lines[10:]) + "\n")
    for fmt in ("mf4", "blf", "asc", "csv"):
        rc, out, err = _export(capsys, str(bad), "--format", fmt, "--out", str(tmp_path / f"bad.{fmt}"))
        assert rc == 2 and out == ""
        assert err.startswith(f"error: {bad}:11: malformed candump -L line") and err.count("\n") == 1, err
        _no_file(tmp_path, f"bad.{fmt}")
    for content, what in ((b"", "holds no frame"), (b"\x00\xff binary\n", "not ASCII")):
        bad.write_bytes(content)
        rc, _, err = _export(capsys, str(bad), "--out", str(tmp_path / "e.mf4"))
        assert rc == 2 and what in err and err.count("\n") == 1, err
        _no_file(tmp_path, "e.mf4")


def test_bad_options_are_one_error_line(run_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    log = str(run_dir / "candump.log")
    with pytest.raises(SystemExit) as exc:
        main(["export", log, "--format", "mdf3", "--out", str(tmp_path / "x.mf4")])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert err.startswith("error: hil export: argument --format: invalid choice: 'mdf3'") and err.count("\n") == 1
    cases = [
        (["--out", str(tmp_path / "nodir" / "x.mf4")], "does not exist; create it first"),
        (["--format", "mf4", "--out", str(tmp_path)], "is a directory"),
        (["--format", "blf", "--out", str(tmp_path / "x.mf4")], "has the suffix of the mf4 format"),
        (["--out", str(tmp_path / "x.dat")], "give --format"),
        (["--format", "csv", "--out", log], "is the log itself"),
        (["--format", "mf4", "--out", str(tmp_path / "x.mf4"), "--dbc", str(tmp_path / "none.dbc")], "none.dbc"),
    ]
    for extra, what in cases:
        rc, out, err = _export(capsys, log, *extra)
        assert rc == 2 and out == "" and err.startswith("error: ") and what in err and err.count("\n") == 1, err
    assert not (tmp_path / "x.mf4").exists() and not (tmp_path / "nodir").exists()
    assert (run_dir / "candump.log").read_text().startswith("(0.000000) vcan0 ")  # the log itself untouched


@pytest.mark.parametrize("fmt", ["csv", "blf", "asc"])
def test_an_export_made_in_small_chunks_is_the_same_file(fmt: str, odd_log: Path, fd_log: Path, tmp_path: Path,
                                                        monkeypatch: pytest.MonkeyPatch) -> None:
    """CSV, BLF and ASC are written a chunk of frames at a time (memory that does not grow with the log): chunks
    of 7 frames, whose edges fall everywhere (between a message's frames, among the odd frames at the end of the
    hostile log), give the same bytes as one chunk for the whole log."""
    import hil.analysis.export as export

    for k, (log, dbc) in enumerate(((odd_log, None), (fd_log, "fd"))):
        made = []
        for chunk in (10**9, 7):
            monkeypatch.setattr(export, "CHUNK", chunk)
            out = tmp_path / f"{k}-{chunk}.{fmt}"
            export_log(log, out, fmt, dbc=dbc)
            data = out.read_bytes()
            made.append(data.split(b"\n", 1)[1] if fmt == "asc" else data)  # ASC's first line: the time of writing
        assert len(made[0]) > 1000 and made[1] == made[0], (log.name, fmt)


def _mf4_content(path: Path) -> list[tuple[str, str, bytes, bytes]]:
    """Every channel of every group of an MF4 file: (group, channel, samples, timestamps) as bytes."""
    out = []
    with asammdf.MDF(path) as mdf:
        for gi, group in enumerate(mdf.groups):
            for ci, ch in enumerate(group.channels):
                sig = mdf.get(group=gi, index=ci, raw=True)
                out.append((group.channel_group.acq_name, ch.name, sig.samples.tobytes(), sig.timestamps.tobytes()))
    return out


def test_an_mf4_appended_in_small_chunks_holds_the_same_data(odd_log: Path, fd_log: Path, tmp_path: Path,
                                                             monkeypatch: pytest.MonkeyPatch) -> None:
    """An MF4 channel group is appended a chunk of samples at a time (asammdf holds about three copies of one
    append): chunks of 7 give every channel, signals and raw records alike, the same samples and times."""
    import hil.analysis.export as export

    for k, (log, dbc) in enumerate(((odd_log, None), (fd_log, "fd"))):
        made = []
        for chunk in (10**9, 7):
            monkeypatch.setattr(export, "CHUNK", chunk)
            out = tmp_path / f"{k}-{chunk}.mf4"
            export_log(log, out, "mf4", dbc=dbc)
            made.append(_mf4_content(out))
        assert len(made[0]) > 20 and made[1] == made[0], log.name


@pytest.mark.parametrize("fmt", ["blf", "mf4"])
def test_an_interrupted_export_leaves_the_old_file(fmt: str, run_dir: Path, tmp_path: Path,
                                                   monkeypatch: pytest.MonkeyPatch) -> None:
    out = tmp_path / f"keep.{fmt}"
    out.write_bytes(b"the old file")
    calls = [0]

    def interrupt(*_: Any, **__: Any) -> None:
        calls[0] += 1
        if calls[0] > 100 or fmt == "mf4":
            raise KeyboardInterrupt

    if fmt == "blf":
        monkeypatch.setattr(can.BLFWriter, "on_message_received", interrupt)
    else:
        monkeypatch.setattr(asammdf.MDF, "save", interrupt)
    with pytest.raises(KeyboardInterrupt):
        export_log(run_dir / "candump.log", out, fmt)
    assert calls[0] > 0 and out.read_bytes() == b"the old file"
    assert [p.name for p in tmp_path.iterdir()] == [out.name]


def test_run_mf4_that_cannot_be_written_degrades_the_run_and_is_not_claimed(tmp_path: Path,
                                                                           monkeypatch: pytest.MonkeyPatch) -> None:
    import hil.analysis.export as export
    from hil.errors import ConfigError
    from hil.run.runner import run
    from hil.scenarios import scenario

    def full_disk(*_: Any, **__: Any) -> None:
        raise ConfigError("--out candump.mf4: cannot write the file (No space left on device)")

    monkeypatch.setattr(export, "export_log", full_disk)
    summary = run(scenario("tracking"), ["smc-lpd"], tmp_path, lockstep=True, duration=0.2, progress=False, mf4=True)
    entry = summary["controllers"]["smc-lpd"]
    assert "mf4" not in entry and not (tmp_path / "candump.mf4").exists()
    assert summary["status"] == "degraded"
    assert any("candump.mf4: not written" in p and "No space left" in p for p in summary["problems"])
    on_disk = json.loads((tmp_path / "summary.json").read_text())
    assert "mf4" not in on_disk["controllers"]["smc-lpd"] and on_disk["status"] == "degraded"
