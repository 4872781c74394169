"""The packaged DBC matches the frame specification and the bus-load budget; broken DBCs are refused."""

from __future__ import annotations

from pathlib import Path

import pytest
from cantools.database.can import Database

from hil.errors import ConfigError, DbcError
from hil.wire.busload import bus_load, format_budget, worst_case_frame_bits
from hil.wire.codec import E2E_SIGNALS, REQUIRED_SIGNALS, default_dbc_path, load_database

# message: (frame ID, sender, cycle time ms)
MESSAGES = {
    "PlantPressures": (0x100, "PLANT", 1),
    "PlantStatusA": (0x110, "PLANT", 10),
    "PlantStatusB": (0x111, "PLANT", 10),
    "AmbientTemperature": (0x120, "PLANT", 100),
    "ValveCommandA": (0x200, "ECU", 10),
    "ValveCommandB": (0x201, "ECU", 10),
    "EcuStatusA": (0x210, "ECU", 10),
    "EcuStatusB": (0x211, "ECU", 10),
    "BrakePressureDemand": (0x180, "PLANT", 10),
    "BrakePressureDemandNext": (0x181, "PLANT", 10),
}

# (message, signal, start, length, scale, offset, minimum, maximum): the layout the specification fixes.
LAYOUT = [
    # pressures read down to -0.1 MPa, so that a sensor offset below zero shows at standstill (ecu.zero)
    ("PlantPressures", "MasterPressure", 0, 12, 0.0025, -0.1, -0.1, 10.1375),
    *[("PlantPressures", f"WheelPressure{i + 1}", 12 + 10 * i, 10, 0.01, -0.1, -0.1, 10.13) for i in range(4)],
    *[
        row
        for msg, a, b in (("PlantStatusA", 1, 2), ("PlantStatusB", 3, 4))
        for row in (
            (msg, f"CoilCurrent{a}", 0, 14, 0.1, 0, 0, 1638.3),
            (msg, f"SpoolPosition{a}", 14, 10, 0.0003, 0, 0, 0.3069),
            (msg, f"CoilCurrent{b}", 24, 14, 0.1, 0, 0, 1638.3),
            (msg, f"SpoolPosition{b}", 38, 10, 0.0003, 0, 0, 0.3069),
            (msg, f"Deenergised{a}", 48, 1, 1, 0, 0, 1),
            (msg, f"Deenergised{b}", 49, 1, 1, 0, 0, 1),
            (msg, f"CommandTimeout{a}", 50, 1, 1, 0, 0, 1),
            (msg, f"CommandTimeout{b}", 51, 1, 1, 0, 0, 1),
        )
    ],
    ("AmbientTemperature", "AmbientTemperature", 0, 11, 0.1, -40, -40, 164.7),
    *[
        row
        for msg, a, b in (("ValveCommandA", 1, 2), ("ValveCommandB", 3, 4))
        for row in (
            (msg, f"CoilCurrentCmd{a}", 0, 14, 0.1, 0, 0, 1638.3),
            (msg, f"ValveMode{a}", 14, 2, 1, 0, 0, 2),
            (msg, f"PwmDuty{a}", 16, 7, 1, 0, 0, 100),
            (msg, f"CoilCurrentCmd{b}", 23, 14, 0.1, 0, 0, 1638.3),
            (msg, f"ValveMode{b}", 37, 2, 1, 0, 0, 2),
            (msg, f"PwmDuty{b}", 39, 7, 1, 0, 0, 100),
        )
    ],
    ("EcuStatusA", "ActiveController", 0, 4, 1, 0, 0, 6),
    ("EcuStatusA", "EcuFaults", 4, 8, 1, 0, 0, 127),
    ("EcuStatusA", "PressureRef1", 12, 12, 0.0025, 0, 0, 10.2375),
    ("EcuStatusA", "PressureRef2", 24, 12, 0.0025, 0, 0, 10.2375),
    ("EcuStatusA", "EcuState", 36, 3, 1, 0, 0, 2),
    ("EcuStatusB", "PressureRef3", 0, 12, 0.0025, 0, 0, 10.2375),
    ("EcuStatusB", "PressureRef4", 12, 12, 0.0025, 0, 0, 10.2375),
    *[("BrakePressureDemand", f"PressureDemand{i + 1}", 12 * i, 12, 0.0025, 0, 0, 10.2375) for i in range(4)],
    ("BrakePressureDemand", "RigState", 48, 2, 1, 0, 0, 2),
    *[("BrakePressureDemandNext", f"PressureDemandNext{i + 1}", 12 * i, 12, 0.0025, 0, 0, 10.2375)
      for i in range(4)],
]


@pytest.fixture(scope="module")
def db() -> Database:
    return load_database()


def test_default_path_is_the_packaged_file() -> None:
    path = default_dbc_path()
    assert path.is_file()
    assert path.parts[-2:] == ("dbc", "brake_hil.dbc")


DIAG = ["DiagRequest", "DiagResponse", "DiagFunctionalRequest"]


def test_nodes(db: Database) -> None:
    assert {node.name for node in db.nodes} == {"PLANT", "ECU", "TESTER"}


@pytest.mark.parametrize("name", MESSAGES)
def test_message_header(db: Database, name: str) -> None:
    frame_id, sender, cycle = MESSAGES[name]
    msg = db.get_message_by_name(name)
    assert (msg.frame_id, msg.senders, msg.cycle_time, msg.length) == (frame_id, [sender], cycle, 8)
    assert not msg.is_extended_frame
    assert msg.comment, "every message is documented with a CM_"
    for sig in msg.signals:
        assert sig.byte_order == "little_endian" and not sig.is_signed


@pytest.mark.parametrize("name", MESSAGES)
def test_e2e_trailer(db: Database, name: str) -> None:
    msg = db.get_message_by_name(name)
    for sig_name, (start, length) in E2E_SIGNALS.items():
        sig = msg.get_signal_by_name(sig_name)
        assert (sig.start, sig.length) == (start, length)
    assert msg.get_signal_by_name("AliveCounter").maximum == 14


@pytest.mark.parametrize(("message", "signal", "start", "length", "scale", "offset", "lo", "hi"), LAYOUT)
def test_signal_layout(
    db: Database,
    message: str,
    signal: str,
    start: int,
    length: int,
    scale: float,
    offset: float,
    lo: float,
    hi: float,
) -> None:
    sig = db.get_message_by_name(message).get_signal_by_name(signal)
    assert (sig.start, sig.length, sig.scale, sig.offset, sig.minimum, sig.maximum) == (
        start,
        length,
        scale,
        offset,
        lo,
        hi,
    )


def test_layout_table_covers_every_required_signal() -> None:
    assert {(m, s) for m, s, *_ in LAYOUT} == {(m, s) for m, sigs in REQUIRED_SIGNALS.items() for s in sigs}


def test_value_tables(db: Database) -> None:
    mode = db.get_message_by_name("ValveCommandB").get_signal_by_name("ValveMode4")
    assert mode.choices is not None and dict(mode.choices) == {0: "Off", 1: "Current", 2: "Pwm"}
    ctrl = db.get_message_by_name("EcuStatusA").get_signal_by_name("ActiveController")
    assert ctrl.choices is not None
    assert [str(v) for v in ctrl.choices.values()] == [
        "none",
        "pwm",
        "ol-lpd",
        "smc",
        "smc-lpd",
        "smc-lpd-printed",
        "smc-lpd-adaptive",
    ]
    from ecu import controller_names

    assert set(controller_names()) <= {str(v) for v in ctrl.choices.values()}  # every law can say it is active


def test_no_duplicate_ids_or_names(db: Database) -> None:
    assert len({m.frame_id for m in db.messages}) == len(db.messages)
    assert len({m.name for m in db.messages}) == len(db.messages)


# --- broken files -------------------------------------------------------------------------------------


def _packaged() -> str:
    return default_dbc_path().read_text(encoding="cp1252")


def _write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "x.dbc"
    path.write_text(text, encoding="cp1252")
    return path


def _replace(text: str, old: str, new: str) -> str:
    assert old in text, old
    return text.replace(old, new, 1)


def _drop_line(text: str, start: str) -> str:
    lines = text.splitlines(keepends=True)
    hits = [i for i, line in enumerate(lines) if line.startswith(start)]
    assert len(hits) == 1, start
    del lines[hits[0]]
    return "".join(lines)


def _section(text: str, message_header: str, old: str, new: str) -> str:
    # Replace `old` only inside the BO_ block that starts with message_header.
    head, _, rest = text.partition(message_header)
    block, sep, tail = rest.partition("\n\n")
    return head + message_header + _replace(block, old, new) + sep + tail


BROKEN = {
    "missing signal": (
        lambda t: _drop_line(t, " SG_ WheelPressure3 "),
        "message 'PlantPressures' lacks signal 'WheelPressure3'; add it or use the packaged "
        "dbc/brake_hil.dbc",
    ),
    "missing message": (
        lambda t: _replace(t, "BO_ 529 EcuStatusB", "BO_ 529 EcuStatusC"),
        "message 'EcuStatusB' is missing; add it",
    ),
    "duplicate id": (
        lambda t: _replace(t, "BO_ 273 PlantStatusB", "BO_ 272 PlantStatusB"),
        "frame ID 0x110 is used by both 'PlantStatusA' and 'PlantStatusB'; give each message its own ID",
    ),
    "overflow": (
        lambda t: _replace(t, "SG_ WheelPressure4 : 42|10@1+", "SG_ WheelPressure4 : 60|10@1+"),
        "message 'PlantPressures' signal 'WheelPressure4' occupies bits 60..69 but the message has "
        "only 8 bytes",
    ),
    "overlap": (
        lambda t: _replace(t, "SG_ WheelPressure4 : 42|10@1+", "SG_ WheelPressure4 : 40|10@1+"),
        "signal 'WheelPressure4' overlaps signal 'WheelPressure3' at bit 40",
    ),
    "missing crc": (
        lambda t: _section(t, "BO_ 288 AmbientTemperature", '\n SG_ Crc : 56|8@1+ (1,0) [0|255] "" ECU', ""),
        "message 'AmbientTemperature' is periodic (100 ms) but lacks E2E signal 'Crc' "
        "(start bit 56, length 8)",
    ),
    "misplaced counter": (
        lambda t: _section(
            t, "BO_ 528 EcuStatusA", "SG_ AliveCounter : 52|4@1+", "SG_ AliveCounter : 40|4@1+"
        ),
        "message 'EcuStatusA' E2E signal 'AliveCounter' is 40|4; hil.wire.e2e expects 52|4@1+ (1,0)",
    ),
    "big endian": (
        lambda t: _replace(t, "SG_ MasterPressure : 0|12@1+", "SG_ MasterPressure : 7|12@0+"),
        "signal 'MasterPressure' is big-endian (@0)",
    ),
    "range not representable": (
        lambda t: _replace(t, "SG_ PwmDuty1 : 16|7@1+ (1,0) [0|100]", "SG_ PwmDuty1 : 16|7@1+ (1,0) [0|200]"),
        "signal 'PwmDuty1' maximum 200 needs raw value 200, which 7 bits cannot hold (0..127)",
    ),
    "no cycle time": (
        lambda t: _drop_line(t, 'BA_ "GenMsgCycleTime" BO_ 529 '),
        "message 'EcuStatusB' has no cycle time; add BA_ \"GenMsgCycleTime\" BO_ 529 <ms>;",
    ),
    "syntax": (
        lambda t: _replace(t, "BO_ 256 PlantPressures: 8 PLANT", "BO_ 256 PlantPressures 8 PLANT"),
        "cannot parse the DBC (",
    ),
}


@pytest.mark.parametrize("case", BROKEN)
def test_broken_dbc_is_refused_clearly(tmp_path: Path, case: str) -> None:
    mutate, expected = BROKEN[case]
    path = _write(tmp_path, mutate(_packaged()))
    with pytest.raises(DbcError) as info:
        load_database(path)
    message = str(info.value)
    assert message.startswith(f"{path}: "), message
    assert expected in message
    assert "\n" not in message, "one line, so the CLI prints it as `error: ...`"


def test_missing_file(tmp_path: Path) -> None:
    with pytest.raises(DbcError, match="no such DBC file"):
        load_database(tmp_path / "absent.dbc")


def test_several_problems_are_counted(tmp_path: Path) -> None:
    text = _drop_line(_drop_line(_packaged(), " SG_ WheelPressure3 "), " SG_ WheelPressure2 ")
    with pytest.raises(DbcError, match=r"\(and 1 more problem\(s\)\)"):
        load_database(_write(tmp_path, text))


# --- bus load budget ----------------------------------------------------------------------------------


@pytest.mark.parametrize(("dlc", "extended", "bits"), [(8, False, 135), (0, False, 55), (8, True, 160)])
def test_worst_case_frame_bits(dlc: int, extended: bool, bits: int) -> None:
    assert worst_case_frame_bits(dlc, extended) == bits


def test_frame_bits_refuse_fd_lengths() -> None:
    with pytest.raises(ConfigError, match="0..8 data bytes"):
        worst_case_frame_bits(12)


def test_bus_load_four_channels_under_half(db: Database) -> None:
    report = bus_load(db, bitrate=500_000, channels=4)
    assert report["total"] <= 0.50
    assert report["total"] == pytest.approx((135_000 + 8 * 13_500 + 1_350) / 500_000)  # 0.4887
    assert report["messages"]["PlantPressures"]["load"] == pytest.approx(0.27)
    assert report["skipped"] == DIAG  # on request only: ISO-TP frames of a tester's session
    table = format_budget(report)
    assert "| 0x100 | PlantPressures | 8 | 1 ms | 135 | 135,000 | 27.00 % |" in table
    assert "**48.87 %**" in table


def test_bus_load_two_channels_drops_the_second_pair(db: Database) -> None:
    report = bus_load(db, channels=2)
    assert set(report["skipped"]) == {"PlantStatusB", "ValveCommandB", "EcuStatusB", *DIAG}
    assert report["total"] == pytest.approx((135_000 + 5 * 13_500 + 1_350) / 500_000)  # demand frames always


@pytest.mark.parametrize("channels", [0, 5])
def test_bus_load_channel_count(db: Database, channels: int) -> None:
    with pytest.raises(ConfigError, match="channels must be 1..4"):
        bus_load(db, channels=channels)


def test_the_calibration_option_check_matches_the_dbc() -> None:
    from hil.run.calibrate import _I_MAX_MA
    from hil.wire.codec import Codec

    assert _I_MAX_MA == Codec(load_database()).signal_range("ValveCommandA", "CoilCurrentCmd1")[1]
