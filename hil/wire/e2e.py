"""End-to-end (E2E) protection of our CAN frames, after AUTOSAR E2E profile 11.

Every periodic frame of dbc/brake_hil.dbc ends with a trailer:

* ``AliveCounter``: bits 52..55, i.e. the high nibble of byte 6, counting 0..14 and wrapping to 0
  (15 is never sent, as in profiles 1 and 11, so a stuck-at-ones nibble is detectable);
* ``Crc``: byte 7, CRC-8 SAE J1850 (polynomial 0x1D) over the 16-bit data ID, low byte then high byte
  (profile-11 data-ID mode BOTH), followed by payload bytes 0..6. The data ID is the frame's arbitration ID.

A CAN FD frame (12, 16, 20, 24, 32, 48 or 64 bytes) carries the same trailer at its end: the counter in the
high nibble of its second-to-last byte, the CRC in its last byte, over the data ID and every byte before it
(:func:`trailer_bits`). The 8-byte layout above is that rule for eight bytes.

Profile 11 itself puts the CRC in byte 0 and the counter in the low nibble of byte 1; we keep the payload
at the front of the frame instead so the signal layout stays readable, and :func:`profile11_crc` is the
layout-free core that both the standard layout (tested against the published vector) and ours use.

This module is pure: no I/O, no clock, no state. The receiver's state machine (OK / REPEATED / WRONGSEQUENCE
..., NODATA -> INIT -> VALID) is deliberately not here; it belongs to the receiving node.
"""

from __future__ import annotations

from collections.abc import Iterable

from crccheck.crc import Crc8SaeJ1850

from hil.errors import CodecError

__all__ = [
    "COUNTER_MAX",
    "COUNTER_BYTE",
    "CRC_BYTE",
    "E2E_LENGTHS",
    "FRAME_LENGTH",
    "counter_of",
    "crc8_sae_j1850",
    "crc_continue",
    "crc_ok",
    "data_id_register",
    "next_counter",
    "profile11_crc",
    "protect",
    "trailer_bits",
]

COUNTER_MAX = 14
"""Largest alive-counter value; the counter wraps from 14 to 0."""
COUNTER_BYTE = 6
"""Byte holding the alive counter in its high nibble (DBC start bit 52, length 4)."""
CRC_BYTE = 7
"""Byte holding the CRC (DBC start bit 56, length 8)."""
FRAME_LENGTH = 8
"""Length of a classic CAN frame with the trailer."""
E2E_LENGTHS = (8, 12, 16, 20, 24, 32, 48, 64)
"""Frame lengths that may carry the trailer: classic CAN's 8 and the CAN FD lengths above it."""


def trailer_bits(length: int) -> dict[str, tuple[int, int]]:
    """(start bit, length) of AliveCounter and Crc in a frame of ``length`` bytes (DBC Intel numbering)."""
    return {"AliveCounter": (8 * (length - 2) + 4, 4), "Crc": (8 * (length - 1), 8)}


def crc8_sae_j1850(data: bytes) -> int:
    """CRC-8 SAE J1850 as catalogued (init 0xFF, final XOR 0xFF); CRC of ``b"123456789"`` is 0x4B."""
    return int(Crc8SaeJ1850.calc(data))


def _register_table() -> tuple[int, ...]:
    # The table is derived from crccheck rather than typed in, so the polynomial has one source. With
    # initvalue 0 crccheck returns (register after one byte) XOR 0xFF, its final XOR; undo that.
    return tuple(int(Crc8SaeJ1850.calc(bytes((b,)), initvalue=0)) ^ 0xFF for b in range(256))


_TABLE = _register_table()


def _feed(register: int, data: Iterable[int]) -> int:
    table = _TABLE
    for byte in data:
        register = table[register ^ byte]
    return register


def data_id_register(data_id: int) -> int:
    """CRC register after the two data-ID bytes; constant per frame, so a sender can compute it once."""
    if not 0 <= data_id <= 0xFFFF:
        raise CodecError(
            f"E2E data ID {data_id:#x} does not fit 16 bits; use the frame's 11-bit arbitration ID"
        )
    return _feed(0x00, (data_id & 0xFF, data_id >> 8))


def crc_continue(register: int, data: bytes | bytearray) -> int:
    """Feed ``data`` into a CRC register from :func:`data_id_register`; the result is the profile-11 CRC."""
    return _feed(register, data)


def profile11_crc(data_id: int, payload_without_crc: bytes) -> int:
    """CRC of AUTOSAR E2E profiles 1/11, data-ID mode BOTH: over ID low byte, ID high byte, then the payload.

    Why not simply :func:`crc8_sae_j1850` over the concatenation: AUTOSAR feeds the data ID with
    ``Crc_CalculateCRC8(..., StartValue=0xFF, IsFirstCall=FALSE)``, which XORs the start value with 0xFF, so
    the register really starts at 0x00; the chained calls cancel the per-call final XOR and the profile XORs
    the result once more, so there is no final XOR either. Hence: polynomial 0x1D, init 0x00, no final XOR.
    Check: data ID 0x123 and seven zero bytes give 0xCC.
    """
    return _feed(data_id_register(data_id), payload_without_crc)


def _check_length(payload: bytes | bytearray) -> None:
    if len(payload) not in E2E_LENGTHS:
        raise CodecError(
            f"E2E trailer needs a payload of {', '.join(map(str, E2E_LENGTHS))} bytes, got {len(payload)}; "
            "every periodic frame of the DBC has DLC 8 (classic) or a CAN FD length"
        )


def protect(frame_id: int, payload: bytearray, counter: int) -> None:
    """Write ``counter`` into the high nibble of the second-to-last byte and the CRC into the last byte of
    ``payload`` (bytes 6 and 7 of a classic frame), in place.

    The low nibble of the counter's byte belongs to the signals and is kept. Raises :class:`CodecError` on a
    payload of a length not in :data:`E2E_LENGTHS` or a counter outside 0..14.
    """
    _check_length(payload)
    if not 0 <= counter <= COUNTER_MAX:
        raise CodecError(f"alive counter {counter} outside 0..{COUNTER_MAX}; wrap it with next_counter()")
    payload[-2] = (payload[-2] & 0x0F) | (counter << 4)
    payload[-1] = profile11_crc(frame_id, bytes(payload[:-1]))


def crc_ok(frame_id: int, payload: bytes | bytearray) -> bool:
    """True when the last byte holds the CRC of ``payload`` for ``frame_id``; a payload of a length not in
    :data:`E2E_LENGTHS` is never ok.

    Only the CRC is judged here; whether the counter moved as it should is the receiver's business.
    """
    if len(payload) not in E2E_LENGTHS:
        return False
    return payload[-1] == profile11_crc(frame_id, bytes(payload[:-1]))


def counter_of(payload: bytes | bytearray) -> int:
    """The alive counter carried in ``payload`` (may be 15 if the sender is broken; not checked here)."""
    _check_length(payload)
    return payload[-2] >> 4


def next_counter(counter: int) -> int:
    """The counter a sender uses for its next frame: 0, 1, ..., 14, 0, ..."""
    return (counter + 1) % (COUNTER_MAX + 1)
