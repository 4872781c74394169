"""What the kernel knows about a SocketCAN socket that python-can does not say: frames it dropped.

A raw CAN socket whose receive queue is full drops the frames that arrive; the reader sees nothing but a gap.
The kernel counts them per socket (``sk_drops``) and gives the count to anyone who asks with ``SO_MEMINFO``
(Linux 3.17 and later, field ``SK_MEMINFO_DROPS``). python-can's socketcan reader cannot take the per-frame
``SO_RXQ_OVFL`` message (it insists on one ancillary item, the timestamp), so the recorder and the nodes ask
for the running total instead: a queue overrun is then a counted loss, never silence.
"""

from __future__ import annotations

import socket
import struct
from typing import Any

__all__ = ["socket_drops"]

_SO_MEMINFO = getattr(socket, "SO_MEMINFO", 55)
_SK_MEMINFO_VARS = 9
_SK_MEMINFO_DROPS = 8


def socket_drops(bus: Any) -> int | None:
    """Frames the kernel dropped at this bus's socket so far; None where there is no such count (not SocketCAN)."""
    sock = getattr(bus, "socket", None)
    if not isinstance(sock, socket.socket) or sock.family != getattr(socket, "AF_CAN", -1):
        return None
    try:
        raw = sock.getsockopt(socket.SOL_SOCKET, _SO_MEMINFO, 4 * _SK_MEMINFO_VARS)
    except OSError:
        return None
    if len(raw) < 4 * (_SK_MEMINFO_DROPS + 1):
        return None
    return int(struct.unpack_from("=I", raw, 4 * _SK_MEMINFO_DROPS)[0])
