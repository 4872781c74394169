"""Worst-case CAN bus load of the frames in the DBC, for the budget in docs/bus.md.

Classic CAN (ISO 11898-1) frame length with worst-case bit stuffing, after Davis, Burns, Bril and Lukkien,
"Controller Area Network (CAN) schedulability analysis: refuted, revisited and revised" (2007), eq. (1):

    bits(n) = g + 8 n + 13 + floor((g + 8 n - 1) / 4)

with n data bytes, g = 34 control bits exposed to stuffing for an 11-bit identifier (54 for 29-bit), and
13 bits never stuffed (CRC delimiter, ACK, end of frame, intermission). Load is the sum over periodic
messages of bits(dlc) / period, divided by the bit rate.
"""

from __future__ import annotations

from typing import Any

from cantools.database.can import Database

from hil.errors import ConfigError

__all__ = ["SECOND_PAIR_MESSAGES", "bus_load", "format_budget", "worst_case_frame_bits"]

SECOND_PAIR_MESSAGES = frozenset({"PlantStatusB", "ValveCommandB", "EcuStatusB"})
"""Messages that carry only channels 3 and 4; a set-up with one or two channels does not send them."""

_STUFFED_CONTROL_BITS = {False: 34, True: 54}
_UNSTUFFED_BITS = 13


def worst_case_frame_bits(dlc: int, extended: bool = False) -> int:
    """Bits on the wire of a classic CAN data frame with ``dlc`` bytes under worst-case stuffing.

    An 8-byte frame with an 11-bit ID is 135 bits (111 without stuffing).
    """
    if not 0 <= dlc <= 8:
        raise ConfigError(f"classic CAN carries 0..8 data bytes, not {dlc}; CAN FD is not modelled here")
    exposed = _STUFFED_CONTROL_BITS[bool(extended)] + 8 * dlc
    return exposed + _UNSTUFFED_BITS + (exposed - 1) // 4


def bus_load(db: Database, bitrate: int = 500_000, channels: int = 4) -> dict[str, Any]:
    """Worst-case load of the periodic messages a set-up with ``channels`` wheel channels sends.

    Returns ``{"bitrate", "channels", "total", "bits_per_s", "frames_per_s", "messages", "skipped"}``:
    ``total`` is the load as a fraction of ``bitrate``; ``messages`` maps each counted message name to
    ``{"frame_id", "dlc", "cycle_ms", "frame_bits", "bits_per_s", "load"}`` in DBC order; ``skipped``
    lists messages left out (not periodic, or serving channels 3 and 4 when ``channels`` < 3).
    """
    if not 1 <= channels <= 4:
        raise ConfigError(f"channels must be 1..4 (one per wheel), not {channels}")
    if bitrate <= 0:
        raise ConfigError(f"bitrate must be a positive number of bit/s, not {bitrate}")
    messages: dict[str, dict[str, Any]] = {}
    skipped: list[str] = []
    for msg in db.messages:
        if not msg.cycle_time or (channels < 3 and msg.name in SECOND_PAIR_MESSAGES):
            skipped.append(msg.name)
            continue
        bits = worst_case_frame_bits(msg.length, msg.is_extended_frame)
        per_s = bits * 1000.0 / msg.cycle_time
        messages[msg.name] = {
            "frame_id": msg.frame_id,
            "dlc": msg.length,
            "cycle_ms": msg.cycle_time,
            "frame_bits": bits,
            "bits_per_s": per_s,
            "load": per_s / bitrate,
        }
    total_bits = sum(m["bits_per_s"] for m in messages.values())
    return {
        "bitrate": bitrate,
        "channels": channels,
        "total": total_bits / bitrate,
        "bits_per_s": total_bits,
        "frames_per_s": sum(1000.0 / m["cycle_ms"] for m in messages.values()),
        "messages": messages,
        "skipped": skipped,
    }


def format_budget(report: dict[str, Any]) -> str:
    """A Markdown table of a :func:`bus_load` report, as docs/bus.md shows it."""
    rows = [
        "| ID | Message | DLC | Period | Frame bits (worst case) | bit/s | Load |",
        "|---:|---|---:|---:|---:|---:|---:|",
    ]
    for name, m in report["messages"].items():
        rows.append(
            f"| 0x{m['frame_id']:03X} | {name} | {m['dlc']} | {m['cycle_ms']} ms | {m['frame_bits']} "
            f"| {m['bits_per_s']:,.0f} | {100 * m['load']:.2f} % |"
        )
    rows.append(
        f"| | **Total** ({report['channels']} channels, {report['bitrate'] / 1000:g} kbit/s) | | | "
        f"| **{report['bits_per_s']:,.0f}** | **{100 * report['total']:.2f} %** |"
    )
    return "\n".join(rows)
