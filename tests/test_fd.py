"""CAN FD: the FD variant of the DBC (PlantPressures as one 12-byte frame at 0.25 kPa), E2E at the end of any
FD length, the log reader, the bus load of both phases, and a run over it."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from hil.errors import DbcError
from hil.wire import e2e
from hil.wire.busload import bus_load, fd_frame_bits
from hil.wire.codec import Codec, load_database
from hil.wire.dbcfile import default_dbc_path

ROOT = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "PYTHONPATH": str(ROOT)}


def test_the_fd_variant_is_packaged_and_named_fd() -> None:
    codec = Codec(load_database("fd"))
    assert codec.is_fd("PlantPressures") and codec.has_fd and not codec.is_fd("ValveCommandA")
    sig = {"MasterPressure": 2.0e6, "WheelPressure1": 1.23456e6, "WheelPressure4": 9.999e6}
    data = codec.encode_si("PlantPressures", sig, 11)
    assert len(data) == 12 and e2e.crc_ok(0x100, data) and e2e.counter_of(data) == 11
    _, back = codec.decode_si(0x100, data)
    for k, v in sig.items():
        assert abs(back[k] - v) <= 125.0  # Pa: half of the 0.25 kPa step
    assert not Codec(load_database()).has_fd  # the default stays classic CAN


def test_a_long_frame_that_is_not_fd_is_refused_with_the_fix(tmp_path: Path) -> None:
    text = default_dbc_path("fd").read_text().replace('BA_ "VFrameFormat" BO_ 256 14;\n', "")
    bad = tmp_path / "bad.dbc"
    bad.write_text(text)
    with pytest.raises(DbcError, match="only CAN FD carries; give it BA_ \"VFrameFormat\" StandardCAN_FD"):
        load_database(bad)
    wrong = tmp_path / "trailer.dbc"
    wrong.write_text(default_dbc_path("fd").read_text().replace("SG_ AliveCounter : 84|4@1+",
                                                                "SG_ AliveCounter : 80|4@1+", 1))
    with pytest.raises(DbcError, match=r"hil.wire.e2e expects 84\|4"):
        load_database(wrong)


def test_fd_frame_bits_and_the_bus_load_of_both_phases() -> None:
    assert fd_frame_bits(12) == (33, 154)
    assert fd_frame_bits(64) == (33, 5 + 512 + 129 + 4 + 21 + 7 + 1)
    with pytest.raises(Exception, match="CAN FD carries"):
        fd_frame_bits(9)
    fd = bus_load(load_database("fd"), 500_000, 4)
    classic = bus_load(load_database(), 500_000, 4)
    pp = fd["messages"]["PlantPressures"]
    assert pp["fd"] and pp["data_bitrate"] == 2_000_000  # from the DBC's BaudRateCANFD
    assert pp["load"] == pytest.approx((33 / 500e3 + 154 / 2e6) / 1e-3)  # 14.3 % of the bus's time
    others = {k: v["load"] for k, v in classic["messages"].items() if k != "PlantPressures"}
    assert {k: v["load"] for k, v in fd["messages"].items() if k != "PlantPressures"} == others
    assert fd["total"] == pytest.approx(classic["total"] - classic["messages"]["PlantPressures"]["load"]
                                        + pp["load"])
    no_brs = bus_load(load_database("fd"), 500_000, 4, data_bitrate=500_000)
    assert no_brs["messages"]["PlantPressures"]["frame_bits"] == 33 + 154


def test_the_log_reader_decodes_fd_frames_of_an_fd_message_only(tmp_path: Path) -> None:
    from hil.analysis.candump import load_log

    codec = Codec(load_database("fd"))
    good = codec.encode_si("PlantPressures", {"MasterPressure": 3.0e6, "WheelPressure2": 0.75e6}, 0)
    log = tmp_path / "fd.log"
    log.write_text(f"(1.000000) vcan0 100##1{good.hex().upper()}\n"
                   f"(1.001000) vcan0 100#{bytes(8).hex().upper()}\n")
    read = load_log(log, "fd", strict=False)
    t, v = read.series("WheelPressure2")
    assert list(v) == [0.75] and len(read.crc_failures) == 0
    (frame, why), = read.undecodable
    assert "classic CAN frame; the DBC defines PlantPressures as a CAN FD frame" in why
    classic = load_log(log, None, strict=False)
    assert any(p.kind == "fd" for p in classic.problems)  # the classic DBC does not decode it, and says so


def test_an_fd_run_in_lockstep_across_processes_is_the_in_process_one(tmp_path: Path) -> None:
    def run(*extra: str) -> Path:
        out = tmp_path / ("bus" if extra else "inproc")
        res = subprocess.run([sys.executable, "-m", "hil.cli", "run", "--lockstep", "--dbc", "fd", "--duration",
                              "1.5", "--out", str(out), "--no-progress", *extra], cwd=ROOT, env=ENV,
                             capture_output=True, text=True, timeout=240)
        assert res.returncode == 0, res.stderr
        return out

    a, b = run(), run("--bus", "local")
    assert (a / "candump.log").read_bytes() == (b / "candump.log").read_bytes()
    summary = json.loads((b / "summary.json").read_text())
    assert summary["bus"]["fd"] is True and summary["status"] == "ok"
    lines = (a / "candump.log").read_text().splitlines()
    assert sum(" 100##" in ln for ln in lines) == 1800  # the tracking scenario's 0.3 s standstill, then 1.5 s
    rmse = summary["controllers"]["smc-lpd"]["rmse_MPa"]
    print(f"FD variant, smc-lpd, 1.5 s lockstep: RMSE {rmse}")


def test_a_message_without_the_bit_rate_switch_is_counted_and_sent_at_the_nominal_rate(tmp_path: Path) -> None:
    from support import FakeBus

    from hil.nodes.base import Node

    dbc = tmp_path / "nobrs.dbc"
    dbc.write_text(default_dbc_path("fd").read_text().replace('BA_DEF_DEF_ "CANFD_BRS" "1";',
                                                              'BA_DEF_DEF_ "CANFD_BRS" "0";'))
    db = load_database(dbc)
    assert bus_load(db, 500_000, 4)["messages"]["PlantPressures"]["frame_bits"] == 33 + 154
    codec = Codec(db)
    assert not codec.brs("PlantPressures")

    with FakeBus() as wire:
        node = Node(wire, codec, 0.0, {})
        node.send("PlantPressures", {"MasterPressure": 1e6}, 0.0)
        (msg,) = wire.sent
        assert msg.is_fd and not msg.bitrate_switch and len(msg.data) == 12
