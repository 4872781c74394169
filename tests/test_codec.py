"""The compiled codec: bit-exact with cantools, strict about values, E2E trailer filled."""

from __future__ import annotations

import math

import cantools
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hil.errors import CodecError, DbcError, HilError
from hil.wire import e2e
from hil.wire.codec import E2E_SIGNALS, Codec, benchmark, load_database

DB = load_database()
CODEC = Codec(DB)
NAMES = [msg.name for msg in DB.messages]


def _value(sig: cantools.database.can.Signal) -> st.SearchStrategy[float]:
    assert sig.minimum is not None and sig.maximum is not None
    if sig.scale == 1 and sig.offset == 0:
        return st.integers(int(sig.minimum), int(sig.maximum))
    return st.floats(sig.minimum, sig.maximum, allow_nan=False, allow_infinity=False)


def _payload(msg: cantools.database.can.Message) -> st.SearchStrategy[dict[str, float]]:
    return st.fixed_dictionaries(
        {sig.name: _value(sig) for sig in msg.signals if sig.name not in E2E_SIGNALS}
    )


def _cantools_reference(msg: cantools.database.can.Message, values: dict[str, float], counter: int) -> bytes:
    # cantools packs the payload and the counter; the CRC is then computed over cantools' own bytes.
    if "Crc" not in [sig.name for sig in msg.signals]:  # the diagnostic frames carry no E2E trailer
        return bytes(msg.encode(values, strict=True))
    frame = bytearray(msg.encode({**values, "AliveCounter": counter, "Crc": 0}, strict=True))
    e2e.protect(msg.frame_id, frame, counter)
    return bytes(frame)


@pytest.mark.parametrize("name", NAMES)
@settings(max_examples=150, deadline=None)
@given(data=st.data())
def test_encode_bit_exact_with_cantools(name: str, data: st.DataObject) -> None:
    msg = DB.get_message_by_name(name)
    values = data.draw(_payload(msg))
    counter = data.draw(st.integers(0, e2e.COUNTER_MAX))
    encoded = CODEC.encode(name, values, counter)
    assert encoded == _cantools_reference(msg, values, counter)
    decoded_name, decoded = CODEC.decode(msg.frame_id, encoded)
    assert decoded_name == name
    assert decoded == msg.decode(encoded, decode_choices=False)


@pytest.mark.parametrize("name", NAMES)
@settings(max_examples=150, deadline=None)
@given(raw=st.binary(min_size=8, max_size=8))
def test_decode_bit_exact_with_cantools_on_any_payload(name: str, raw: bytes) -> None:
    msg = DB.get_message_by_name(name)
    _, decoded = CODEC.decode(msg.frame_id, raw)
    expected = msg.decode(raw, decode_choices=False)
    assert decoded == expected
    assert [type(v) for v in decoded.values()] == [type(v) for v in expected.values()]


SIGNED_DBC = """VERSION ""
NS_ :
BS_:
BU_: A
BO_ 1 Mixed: 8 A
 SG_ Temp : 3|9@1- (0.5,-10) [-138|117.5] "degC" Vector__XXX
 SG_ Steer : 12|16@1- (0.01,0) [-327.68|327.67] "deg" Vector__XXX
 SG_ Count : 28|20@1+ (1,0) [0|1048575] "" Vector__XXX
BO_ 2 Short: 3 A
 SG_ Flag : 0|1@1+ (1,0) [0|1] "" Vector__XXX
 SG_ Level : 1|12@1- (2,4) [-4092|4098] "" Vector__XXX
"""


@settings(max_examples=200, deadline=None)
@given(data=st.data())
def test_signed_and_unprotected_messages_bit_exact(data: st.DataObject) -> None:
    db = cantools.database.load_string(SIGNED_DBC, database_format="dbc")
    assert isinstance(db, cantools.database.can.Database)
    codec = Codec(db)
    for msg in db.messages:
        values = data.draw(_payload(msg))
        encoded = codec.encode(msg.name, values, 0)
        assert encoded == msg.encode(values, strict=True)
        assert codec.decode(msg.frame_id, encoded)[1] == msg.decode(encoded, decode_choices=False)
        raw = data.draw(st.binary(min_size=msg.length, max_size=msg.length))
        assert codec.decode(msg.frame_id, raw)[1] == msg.decode(raw, decode_choices=False)
    assert not codec.has_e2e("Mixed")


def test_e2e_trailer_is_filled_and_verifies() -> None:
    for counter in range(e2e.COUNTER_MAX + 1):
        data = CODEC.encode("PlantPressures", {"MasterPressure": 3.0, "WheelPressure2": 1.25}, counter)
        assert len(data) == 8
        assert e2e.counter_of(data) == counter
        assert e2e.crc_ok(0x100, data)
        assert CODEC.decode(0x100, data)[1]["AliveCounter"] == counter


def test_missing_signals_encode_as_zero() -> None:
    _, values = CODEC.decode(0x200, CODEC.encode("ValveCommandA", {"PwmDuty2": 40}, 1))
    assert values["PwmDuty2"] == 40
    assert values["CoilCurrentCmd1"] == 0 and values["ValveMode1"] == 0


def test_value_labels_are_accepted() -> None:
    by_label = CODEC.encode("ValveCommandA", {"ValveMode1": "Current", "ValveMode2": "Pwm"}, 2)
    by_number = CODEC.encode("ValveCommandA", {"ValveMode1": 1, "ValveMode2": 2}, 2)
    assert by_label == by_number


def test_a_hair_beyond_the_limit_still_encodes() -> None:
    # 10.1375 computed in Pa and scaled back can land one ulp above the DBC maximum.
    above = math.nextafter(10.1375, math.inf)
    assert CODEC.encode("PlantPressures", {"MasterPressure": above}, 0) == CODEC.encode(
        "PlantPressures", {"MasterPressure": 10.1375}, 0
    )


@pytest.mark.parametrize(
    ("value", "expected"),
    [
        (math.nan, "PlantPressures.WheelPressure1 is NaN outside its range -0.1..10.13 MPa"),
        (math.inf, "PlantPressures.WheelPressure1 is inf outside its range -0.1..10.13 MPa"),
        (-math.inf, "PlantPressures.WheelPressure1 is -inf outside its range -0.1..10.13 MPa"),
        (10.14, "PlantPressures.WheelPressure1 = 10.14 MPa is outside its range -0.1..10.13 MPa"),
        (-0.11, "PlantPressures.WheelPressure1 = -0.11 MPa is outside its range -0.1..10.13 MPa"),
    ],
)
def test_bad_values_raise(value: float, expected: str) -> None:
    with pytest.raises(CodecError) as info:
        CODEC.encode("PlantPressures", {"WheelPressure1": value}, 0)
    assert expected in str(info.value)
    assert "clamp or fix the value" in str(info.value)


def test_offset_signal_range() -> None:
    CODEC.encode("AmbientTemperature", {"AmbientTemperature": -40.0}, 0)
    with pytest.raises(CodecError, match=r"-40\.1 degC is outside its range -40\.\.164\.7 degC"):
        CODEC.encode("AmbientTemperature", {"AmbientTemperature": -40.1}, 0)


def test_unknown_signal_names_the_near_miss() -> None:
    with pytest.raises(CodecError) as info:
        CODEC.encode("PlantPressures", {"WheelPresure1": 1.0}, 0)
    message = str(info.value)
    assert "message 'PlantPressures' has no signal(s) 'WheelPresure1'" in message
    assert "did you mean 'WheelPressure1'?" in message


@pytest.mark.parametrize("signal", ["AliveCounter", "Crc"])
def test_trailer_signals_are_not_user_settable(signal: str) -> None:
    with pytest.raises(CodecError, match="filled in by the codec"):
        CODEC.encode("PlantPressures", {signal: 1}, 0)


def test_unknown_message() -> None:
    with pytest.raises(CodecError, match="unknown message 'PlantPressure' .did you mean 'PlantPressures'"):
        CODEC.encode("PlantPressure", {}, 0)


@pytest.mark.parametrize("counter", [-1, 15, 3.0, None])
def test_bad_counter(counter: object) -> None:
    with pytest.raises(CodecError, match="alive counter"):
        CODEC.encode("PlantPressures", {}, counter)  # type: ignore[arg-type]


@pytest.mark.parametrize("value", ["Half", b"\x01", [1], 1j])
def test_non_numbers_are_refused(value: object) -> None:
    with pytest.raises(
        CodecError, match=r"ValveCommandA\.ValveMode1 = .*; give one of 'Off', 'Current', 'Pwm'"
    ):
        CODEC.encode("ValveCommandA", {"ValveMode1": value}, 0)  # type: ignore[dict-item]


def test_decode_unknown_id_and_wrong_length() -> None:
    with pytest.raises(CodecError, match="unknown frame ID 0x7ff"):
        CODEC.decode(0x7FF, bytes(8))
    with pytest.raises(CodecError, match=r"PlantPressures \(0x100\) must be 8 bytes, got 7"):
        CODEC.decode(0x100, bytes(7))


def test_decode_range_check_is_optional() -> None:
    raw = bytearray(8)
    raw[2] = 127  # PwmDuty1 (bits 16..22) = 127 %, beyond the DBC's 100 %
    _, values = CODEC.decode(0x200, raw)
    assert values["PwmDuty1"] == 127
    with pytest.raises(
        CodecError, match=r"ValveCommandA\.PwmDuty1 decoded to 127 %, outside its range 0\.\.100"
    ):
        CODEC.decode(0x200, raw, check_ranges=True)


def test_decode_range_check_catches_counter_15() -> None:
    raw = bytes(6) + b"\xf0\x00"
    with pytest.raises(CodecError, match="AliveCounter decoded to 15"):
        CODEC.decode(0x100, raw, check_ranges=True)


def test_lookups() -> None:
    assert CODEC.message_names == tuple(NAMES)
    assert CODEC.frame_id("EcuStatusB") == 0x211
    assert CODEC.name_of(0x211) == "EcuStatusB" and CODEC.name_of(0x7FF) is None
    assert CODEC.signal_names("EcuStatusB") == ("PressureRef3", "PressureRef4", "AliveCounter", "Crc")
    assert CODEC.cycle_time_s("PlantPressures") == 0.001
    assert CODEC.has_e2e("AmbientTemperature")


def test_codec_refuses_structurally_broken_databases() -> None:
    text = SIGNED_DBC.replace("SG_ Count : 28|20@1+", "SG_ Count : 50|20@1+")
    db = cantools.database.load_string(text, database_format="dbc", strict=False)
    assert isinstance(db, cantools.database.can.Database)
    with pytest.raises(DbcError, match="'Count' occupies bits 50..69"):
        Codec(db)


def test_errors_share_one_root() -> None:
    assert issubclass(CodecError, HilError) and issubclass(DbcError, HilError)


def test_benchmark_reports_every_figure() -> None:
    figures = benchmark(n=50, repeat=1)
    assert set(figures) >= {"encode_us", "decode_us", "cantools_encode_us", "cantools_decode_us"}
    assert all(v > 0 for v in figures.values())


def _si_reference(name: str, si: dict[str, float]) -> dict[str, float]:
    """SI values to the DBC's units, saturated to [min|max]: the rule of Codec.encode_si, written out here."""
    from core.units import CONVERSIONS

    msg = DB.get_message_by_name(name)
    out = {}
    for key, v in si.items():
        sig = msg.get_signal_by_name(key)
        _, (mul, div) = CONVERSIONS.get(sig.unit or "", ((1.0, 1.0), (1.0, 1.0)))
        x = v * mul / div
        out[key] = min(max(x, sig.minimum), sig.maximum)
    return out


@pytest.mark.parametrize("name", NAMES)
@settings(max_examples=100, deadline=None)
@given(data=st.data())
def test_generated_si_interface_equals_the_unit_rule(name: str, data: st.DataObject) -> None:
    """The generated SI encoder and decoder give the bytes and values of the unit conversion done by hand:
    values beyond the DBC's range saturate, a signal left out encodes as 0, decoding converts every unit."""
    from core.units import CONVERSIONS

    msg = DB.get_message_by_name(name)
    si: dict[str, float] = {}
    for sig in msg.signals:
        if sig.name in E2E_SIGNALS or not data.draw(st.booleans()):
            continue
        (mul, div), _ = CONVERSIONS.get(sig.unit or "", ((1.0, 1.0), (1.0, 1.0)))
        lo, hi = sig.minimum * mul / div, sig.maximum * mul / div
        span = hi - lo
        si[sig.name] = data.draw(st.floats(lo - span, hi + span, allow_nan=False, allow_infinity=False))
    counter = data.draw(st.integers(0, e2e.COUNTER_MAX))
    encoded = CODEC.encode_si(name, si, counter)
    assert encoded == CODEC.encode(name, _si_reference(name, si), counter)
    _, values = CODEC.decode_si(msg.frame_id, encoded)
    _, plain = CODEC.decode(msg.frame_id, encoded)
    expected = {}
    for key, v in plain.items():
        (mul, div), _ = CONVERSIONS.get(msg.get_signal_by_name(key).unit or "", ((1.0, 1.0), (1.0, 1.0)))
        expected[key] = v * mul / div
    assert values == expected
    with pytest.raises(CodecError):
        CODEC.encode_si(name, {**si, "NoSuchSignal": 1.0}, counter)
