"""E2E trailer: CRC vectors, the standard profile-11 layout and ours."""

from __future__ import annotations

import pytest
from crccheck.crc import Crc8SaeJ1850
from hypothesis import given
from hypothesis import strategies as st

from hil.errors import CodecError, HilError
from hil.wire import e2e


def _bitwise_crc(data: bytes) -> int:
    # Independent of the module's table: polynomial 0x1D, register init 0x00, no final XOR.
    register = 0
    for byte in data:
        register ^= byte
        for _ in range(8):
            register = ((register << 1) ^ 0x1D) & 0xFF if register & 0x80 else (register << 1) & 0xFF
    return register


def _standard_p11_protect(data_id: int, frame: bytearray, counter: int) -> None:
    # The layout of the AUTOSAR profile-11 vector: CRC in byte 0, counter in the low nibble of byte 1.
    frame[1] = (frame[1] & 0xF0) | counter
    frame[0] = e2e.profile11_crc(data_id, bytes(frame[1:]))


def test_crc8_sae_j1850_check_value() -> None:
    assert e2e.crc8_sae_j1850(b"123456789") == 0x4B


def test_profile11_vector_in_standard_layout() -> None:
    frame = bytearray(8)
    _standard_p11_protect(0x123, frame, counter=0)
    assert frame[0] == 0xCC
    assert frame[1:] == bytes(7)


@given(st.integers(0, 0xFFFF), st.binary(min_size=0, max_size=12))
def test_profile11_crc_matches_bitwise_and_crccheck(data_id: int, payload: bytes) -> None:
    stream = bytes((data_id & 0xFF, data_id >> 8)) + payload
    expected = _bitwise_crc(stream)
    assert e2e.profile11_crc(data_id, payload) == expected
    # The same CRC said with crccheck's own parameters: init 0 and undo its final XOR.
    assert int(Crc8SaeJ1850.calc(stream, initvalue=0)) ^ 0xFF == expected


@pytest.mark.parametrize(
    ("frame_id", "counter", "expected"),
    [(0x100, 0, "000000000000005f"), (0x210, 5, "000000000000507e")],
)
def test_our_layout_pinned_vectors(frame_id: int, counter: int, expected: str) -> None:
    frame = bytearray(8)
    e2e.protect(frame_id, frame, counter)
    assert frame.hex() == expected
    assert frame[7] == _bitwise_crc(bytes((frame_id & 0xFF, frame_id >> 8)) + bytes(frame[:7]))


@given(st.integers(0, 0x7FF), st.binary(min_size=8, max_size=8), st.integers(0, e2e.COUNTER_MAX))
def test_protect_then_check(frame_id: int, raw: bytes, counter: int) -> None:
    frame = bytearray(raw)
    e2e.protect(frame_id, frame, counter)
    assert e2e.counter_of(frame) == counter
    assert frame[6] & 0x0F == raw[6] & 0x0F, "the low nibble of byte 6 belongs to the signals"
    assert frame[:6] == raw[:6]
    assert e2e.crc_ok(frame_id, frame)


@given(st.integers(0, 0x7FF), st.binary(min_size=8, max_size=8), st.integers(0, 63))
def test_any_single_bit_flip_is_detected(frame_id: int, raw: bytes, bit: int) -> None:
    frame = bytearray(raw)
    e2e.protect(frame_id, frame, 3)
    frame[bit // 8] ^= 1 << (bit % 8)
    assert not e2e.crc_ok(frame_id, frame)


def test_crc_depends_on_data_id() -> None:
    frame = bytearray(8)
    e2e.protect(0x100, frame, 0)
    assert not e2e.crc_ok(0x110, frame)


def test_wrong_length_is_never_ok() -> None:
    assert not e2e.crc_ok(0x100, bytes(7))
    assert not e2e.crc_ok(0x100, bytes(9))  # neither classic nor a CAN FD length
    for n in (7, 9, 13, 65):
        with pytest.raises(CodecError, match="E2E trailer needs a payload of 8, 12, 16"):
            e2e.protect(0x100, bytearray(n), 0)


@pytest.mark.parametrize("length", e2e.E2E_LENGTHS)
def test_the_trailer_ends_every_frame_length(length: int) -> None:
    buf = bytearray(range(length))
    e2e.protect(0x100, buf, 9)
    assert e2e.counter_of(buf) == 9 and buf[-2] & 0x0F == (length - 2) & 0x0F  # the signals' nibble is kept
    assert e2e.crc_ok(0x100, buf) and buf[-1] == e2e.profile11_crc(0x100, bytes(buf[:-1]))
    for bit in range(8 * length):  # every single-bit flip is caught (CRC-8 detects all of them)
        bad = bytearray(buf)
        bad[bit // 8] ^= 1 << (bit % 8)
        assert not e2e.crc_ok(0x100, bad)
    if length == 8:  # the classic layout is the documented one: counter in byte 6, CRC in byte 7
        assert buf[e2e.COUNTER_BYTE] >> 4 == 9 and buf[e2e.CRC_BYTE] == buf[-1]
    assert e2e.trailer_bits(length) == {"AliveCounter": (8 * length - 12, 4), "Crc": (8 * length - 8, 8)}


@pytest.mark.parametrize("counter", [-1, 15, 16])
def test_counter_out_of_range(counter: int) -> None:
    with pytest.raises(CodecError, match=r"0\.\.14"):
        e2e.protect(0x100, bytearray(8), counter)


def test_data_id_must_fit_16_bits() -> None:
    with pytest.raises(HilError, match="16 bits"):
        e2e.profile11_crc(0x10000, b"")


def test_next_counter_wraps_after_14() -> None:
    seq = [0]
    for _ in range(16):
        seq.append(e2e.next_counter(seq[-1]))
    assert seq == [*range(15), 0, 1]
