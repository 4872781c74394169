"""Worst-case CAN bus load of the frames in the DBC, for the budget in docs/bus.md.

Classic CAN (ISO 11898-1) frame length with worst-case bit stuffing, after Davis, Burns, Bril and Lukkien,
"Controller Area Network (CAN) schedulability analysis: refuted, revisited and revised" (2007), eq. (1):

    bits(n) = g + 8 n + 13 + floor((g + 8 n - 1) / 4)

with n data bytes, g = 34 control bits exposed to stuffing for an 11-bit identifier (54 for 29-bit), and
13 bits never stuffed (CRC delimiter, ACK, end of frame, intermission). Load is the sum over periodic
messages of bits(dlc) / period, divided by the bit rate.

CAN FD (ISO 11898-1:2015) with the bit-rate switch has two phases. At the nominal (arbitration) rate: SOF, the
11-bit ID, RRS, IDE, FDF, res and BRS (17 bits, worst-case dynamic stuffing adds 4), then ACK slot, ACK
delimiter, end of frame and intermission (12 bits). At the data rate: ESI, the 4-bit DLC and the data
(5 + 8 n bits, worst-case dynamic stuffing floor((4 + 8 n) / 4)), the stuff count (4 bits), the CRC (17 bits up
to 16 data bytes, 21 above), its fixed stuff bits (one before the stuff count and one after every four bits:
6 or 7) and the CRC delimiter. A frame's time is arbitration bits / nominal rate + data bits / data rate; its
load is that time per period. Without BRS both phases run at the nominal rate.
"""

from __future__ import annotations

from typing import Any

from cantools.database.can import Database

from hil.errors import ConfigError

__all__ = ["SECOND_PAIR_MESSAGES", "bus_load", "fd_frame_bits", "format_budget", "worst_case_frame_bits"]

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


_FD_LENGTHS = (*range(9), 12, 16, 20, 24, 32, 48, 64)


def fd_frame_bits(length: int) -> tuple[int, int]:
    """(nominal-rate bits, data-rate bits) of a CAN FD data frame with an 11-bit ID and ``length`` bytes under
    worst-case stuffing (module docstring). 12 bytes: (33, 154)."""
    if length not in _FD_LENGTHS:
        raise ConfigError(f"CAN FD carries 0..8, 12, 16, 20, 24, 32, 48 or 64 data bytes, not {length}")
    arbitration = 17 + (17 - 1) // 4 + 12
    exposed = 5 + 8 * length
    crc = 17 if length <= 16 else 21
    fixed_stuff = 1 + (4 + crc) // 4
    return arbitration, exposed + (exposed - 1) // 4 + 4 + crc + fixed_stuff + 1


def bus_load(db: Database, bitrate: int = 500_000, channels: int = 4,
             data_bitrate: int | None = None) -> dict[str, Any]:
    """Worst-case load of the periodic messages a set-up with ``channels`` wheel channels sends.

    Returns ``{"bitrate", "data_bitrate", "channels", "total", "bits_per_s", "frames_per_s", "messages",
    "skipped"}``: ``total`` is the load as a fraction of the bus's time; ``bits_per_s`` is it in bits at the
    nominal rate; ``messages`` maps each counted message name to ``{"frame_id", "dlc", "cycle_ms",
    "frame_bits", "bits_per_s", "load"}`` in DBC order (CAN FD ones also ``"fd": True`` and the bits of each
    phase); ``skipped`` lists messages left out (not periodic, or serving channels 3 and 4 when ``channels``
    < 3). ``data_bitrate`` (FD frames' data phase): default the DBC's ``BaudRateCANFD``, else 2 Mbit/s.
    """
    if not 1 <= channels <= 4:
        raise ConfigError(f"channels must be 1..4 (one per wheel), not {channels}")
    if bitrate <= 0:
        raise ConfigError(f"bitrate must be a positive number of bit/s, not {bitrate}")
    if data_bitrate is None:
        attr = getattr(getattr(db, "dbc", None), "attributes", {}).get("BaudRateCANFD")
        data_bitrate = int(attr.value) if attr is not None and attr.value else 2_000_000
    if data_bitrate <= 0:
        raise ConfigError(f"data_bitrate must be a positive number of bit/s, not {data_bitrate}")
    messages: dict[str, dict[str, Any]] = {}
    skipped: list[str] = []
    for msg in db.messages:
        if not msg.cycle_time or (channels < 3 and msg.name in SECOND_PAIR_MESSAGES):
            skipped.append(msg.name)
            continue
        extra: dict[str, Any] = {}
        if msg.is_fd:
            from hil.wire.dbcfile import brs_of

            arb, data = fd_frame_bits(msg.length)
            rate = data_bitrate if brs_of(db, msg) else bitrate  # without BRS the data phase is nominal too
            # the frame's time in nominal bit times: the data phase runs rate / bitrate times faster
            bits = arb + data * bitrate / rate
            extra = {"fd": True, "brs": rate != bitrate or brs_of(db, msg), "arbitration_bits": arb,
                     "data_bits": data, "data_bitrate": rate}
        else:
            bits = worst_case_frame_bits(msg.length, msg.is_extended_frame)
        per_s = bits * 1000.0 / msg.cycle_time
        messages[msg.name] = {
            "frame_id": msg.frame_id,
            "dlc": msg.length,
            "cycle_ms": msg.cycle_time,
            "frame_bits": bits,
            "bits_per_s": per_s,
            "load": per_s / bitrate,
            **extra,
        }
    total_bits = sum(m["bits_per_s"] for m in messages.values())
    return {
        "bitrate": bitrate,
        "data_bitrate": data_bitrate,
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
            f"| 0x{m['frame_id']:03X} | {name}{' (FD)' if m.get('fd') else ''} | {m['dlc']} | {m['cycle_ms']} ms "
            f"| {m['frame_bits']:g} "
            f"| {m['bits_per_s']:,.0f} | {100 * m['load']:.2f} % |"
        )
    rows.append(
        f"| | **Total** ({report['channels']} channels, {report['bitrate'] / 1000:g} kbit/s) | | | "
        f"| **{report['bits_per_s']:,.0f}** | **{100 * report['total']:.2f} %** |"
    )
    return "\n".join(rows)
