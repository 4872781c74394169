"""The local bus's wire: the fixed 80-byte frame record (classic CAN and CAN FD), the notice record, the
loopback-only channel string (the format: :mod:`hil.bus.local`)."""

from __future__ import annotations

import ipaddress
import struct

import can
import can.interfaces
import can.util

from hil.errors import ConfigError

INTERFACE = "hil-local"
"""The python-can interface name of :class:`LocalBus`."""

RECORD = struct.Struct("<dIBBH64s")
"""One frame on the wire; see :mod:`hil.bus.local`'s docstring."""

FLAG_EXTENDED, FLAG_REMOTE, FLAG_ERROR = 1, 2, 4
FLAG_ECHO = 8  #: sender asks for its own frame back (receive_own_messages); set on that copy only
FLAG_FD, FLAG_BRS, FLAG_ESI = 0x10, 0x20, 0x40

FLAGS_KNOWN = FLAG_EXTENDED | FLAG_REMOTE | FLAG_ERROR | FLAG_ECHO | FLAG_FD | FLAG_BRS | FLAG_ESI
FD_LENGTHS = frozenset((*range(9), 12, 16, 20, 24, 32, 48, 64))


def check_host(host: str, allow_remote: bool) -> str:
    """Resolve ``host`` to an IP literal; refuse anything but loopback unless ``allow_remote``."""
    if host in ("", "localhost"):
        host = "127.0.0.1"
    try:
        addr = ipaddress.ip_address(host)
    except ValueError:
        raise ConfigError(
            f"local bus host {host!r} is not an IP address; use -c 127.0.0.1:PORT (from Python, Broker and LocalBus "
            "take allow_remote=True with an explicit address to leave the machine, at your own risk)"
        ) from None
    if not addr.is_loopback and not allow_remote:
        raise ConfigError(
            f"the local bus only uses loopback addresses, not {host}: it has no authentication; use -c "
            "127.0.0.1:PORT (the command line has no way to expose it; from Python, allow_remote=True does)"
        )
    return str(addr)


def parse_channel(channel: object, allow_remote: bool = False) -> tuple[str, int]:
    """``"127.0.0.1:PORT"`` (or ``"PORT"``) -> (host, port), checked."""
    text = str(channel).strip()
    host, sep, port_text = text.rpartition(":")
    if not sep:
        host, port_text = "127.0.0.1", text
    host = host.strip("[]")
    try:
        port = int(port_text)
    except ValueError:
        raise ConfigError(
            f"local bus channel {text!r} must be HOST:PORT, e.g. 127.0.0.1:29536 "
            "(the string `hil bus` prints)"
        ) from None
    if not 0 < port < 65536:
        raise ConfigError(f"local bus port {port} is outside 1..65535; give the port `hil bus` printed")
    return check_host(host, allow_remote), port


def pack(msg: can.Message, timestamp: float, echo: bool = False) -> bytes:
    """The record of ``msg``: classic (dlc <= 8) or CAN FD (``is_fd``: 0..64 bytes in the FD lengths, BRS, ESI)."""
    if msg.is_fd:
        length = len(msg.data)
        if length not in FD_LENGTHS or msg.is_remote_frame:
            raise can.CanOperationError(f"a CAN FD frame carries 0..8, 12, 16, 20, 24, 32, 48 or 64 bytes and no "
                                        f"remote request, not {length} bytes")
    elif msg.dlc > 8 or len(msg.data) > 8:
        raise can.CanOperationError("a classic CAN frame carries at most 8 bytes; send CAN FD with is_fd=True")
    else:
        length = msg.dlc
    flags = (
        (FLAG_EXTENDED if msg.is_extended_id else 0)
        | (FLAG_REMOTE if msg.is_remote_frame else 0)
        | (FLAG_ERROR if msg.is_error_frame else 0)
        | (FLAG_ECHO if echo else 0)
        | ((FLAG_FD | (FLAG_BRS if msg.bitrate_switch else 0) | (FLAG_ESI if msg.error_state_indicator else 0))
           if msg.is_fd else 0)
    )
    limit = 0x1FFFFFFF if msg.is_extended_id else 0x7FF
    if not 0 <= msg.arbitration_id <= limit:
        raise can.CanOperationError(f"arbitration ID {msg.arbitration_id:#x} does not fit its ID format")
    return RECORD.pack(timestamp, msg.arbitration_id, flags, length, 0, bytes(msg.data))


def record_ok(record: bytes | memoryview) -> bool:
    _, arb, flags, dlc, reserved, _ = RECORD.unpack(record)
    if flags & ~FLAGS_KNOWN or reserved:
        return False
    if flags & FLAG_FD:
        if dlc not in FD_LENGTHS or flags & FLAG_REMOTE:
            return False
    elif dlc > 8 or flags & (FLAG_BRS | FLAG_ESI):
        return False
    return arb <= (0x1FFFFFFF if flags & FLAG_EXTENDED else 0x7FF)

NOTICE_ID = 0xFFFFFFFF

NOTICE_FLAG = 0x80
"""A record from the broker with this ID and flag is a notice, not a frame: ``reserved`` bytes of UTF-8 text
follow it. The broker sends one only to a client it refuses, just before it closes that connection."""


def notice(text: str) -> bytes:
    raw = text.encode("utf-8")[:0xFFFF]
    return RECORD.pack(0.0, NOTICE_ID, NOTICE_FLAG, 0, len(raw), bytes(64)) + raw
