"""The local bus: a small loopback-only frame broker and the python-can bus class that talks to it.

Where SocketCAN's vcan0 does not exist (kernels built without CONFIG_CAN, as on the project's VMs), the plant,
the ECU and the recorder still need to be separate processes on one shared bus. This module provides that bus:

* :class:`Broker` listens on a TCP port of 127.0.0.1 and relays every frame one client sends to every other
  client (never back to the sender, as on a CAN bus without local echo), stamped with the broker's receive
  time, so the broker's clock plays the part of the kernel's receive timestamps.
* :class:`LocalBus` is a :class:`can.BusABC`; ``can.Bus(interface="hil-local", channel="127.0.0.1:PORT")``
  opens one once this module is imported (it registers itself with python-can below).

Why not an existing interface (docs/hil.md has the measurements): python-can-remote listens on all addresses by
default, takes the bus configuration from the client and serves files from disk; udp_multicast goes onto the LAN
unless confined and echoes a sender's frames back to it. This broker binds loopback only unless the caller
passes ``allow_remote=True``, serves nothing but frames, and gives the client no say in anything on the
server side: the wire carries fixed-size binary records (:data:`RECORD`) and nothing else, no pickle, no
configuration, no file names.

Wire record, little-endian, 24 bytes, the same in both directions::

    float64 timestamp   seconds since the epoch (the broker overwrites it with its receive time)
    uint32  arbitration_id
    uint8   flags       bit 0 extended ID, bit 1 remote frame, bit 2 error frame; other bits must be 0
    uint8   dlc         0..8 (classic CAN only)
    uint16  reserved    0
    8 bytes data        zero-padded beyond dlc

A client that sends a malformed record is disconnected, and so is one that leaves an incomplete record
waiting for more than a second (an HTTP request, a port scanner). A client that does not read its frames loses the
newest ones once :attr:`Broker.max_backlog` bytes are queued for it (as a CAN controller's full receive FIFO
would), and the loss is counted in :attr:`Broker.stats`; one that reads nothing at all for
:data:`STALL_TIMEOUT_S` with its queue full is disconnected, so it does not hold a slot. At most
:data:`MAX_CLIENTS` clients at once: the next one is sent a notice (a record with ID :data:`NOTICE_ID`, then
text) saying so, and closed. A client sending more than :data:`MAX_RATE_FPS` frames/s is read no faster (TCP
holds the rest back in the sender) and is listed in ``Broker.stats["floods"]``.

A :class:`LocalBus` whose broker goes away reconnects to the same HOST:PORT without blocking its caller, and
after ``reconnect_timeout`` seconds gives up with a one-line reason in ``bus.dead``; see :class:`LocalBus`.
"""

from __future__ import annotations

import errno
import ipaddress
import math
import multiprocessing
import os
import select
import selectors
import socket
import struct
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import can
import can.interfaces
import can.util

from hil.errors import BusError, ConfigError

__all__ = [
    "INTERFACE",
    "MAX_CLIENTS",
    "MAX_RATE_FPS",
    "RECONNECT_TIMEOUT_S",
    "RECORD",
    "STALL_TIMEOUT_S",
    "Broker",
    "LocalBus",
    "dead_reason",
    "measure_latency",
    "parse_channel",
    "register",
]

INTERFACE = "hil-local"
"""The python-can interface name of :class:`LocalBus`."""

RECORD = struct.Struct("<dIBBH8s")
"""One frame on the wire; see the module docstring."""

_FLAG_EXTENDED, _FLAG_REMOTE, _FLAG_ERROR = 1, 2, 4
_FLAGS_KNOWN = _FLAG_EXTENDED | _FLAG_REMOTE | _FLAG_ERROR


def register() -> None:
    """Make ``can.Bus(interface="hil-local", ...)`` find :class:`LocalBus`.

    python-can reads its backends from ``can.interfaces.BACKENDS`` (a dict, looked up by ``can.Bus``) and
    validates configuration against ``VALID_INTERFACES``, a frozenset bound by name in ``can.interfaces``,
    ``can.util`` and ``can`` itself; all four are updated. An installed entry point
    (``[project.entry-points."can.interface"] hil-local = "hil.bus.local:LocalBus"``) makes this unnecessary:
    nothing calls it on import; :func:`hil.run.buses.open_bus` calls it only when python-can does not know the
    interface (the package used from a source tree without being installed).
    """
    can.interfaces.BACKENDS[INTERFACE] = ("hil.bus.local", "LocalBus")
    valid = frozenset(can.interfaces.VALID_INTERFACES | {INTERFACE})
    can.interfaces.VALID_INTERFACES = valid
    can.util.VALID_INTERFACES = valid  # type: ignore[attr-defined]
    can.VALID_INTERFACES = valid  # type: ignore[misc]



def _check_host(host: str, allow_remote: bool) -> str:
    """Resolve ``host`` to an IP literal; refuse anything but loopback unless ``allow_remote``."""
    if host in ("", "localhost"):
        host = "127.0.0.1"
    try:
        addr = ipaddress.ip_address(host)
    except ValueError:
        raise ConfigError(
            f"local bus host {host!r} is not an IP address; use 127.0.0.1 (or pass allow_remote=True "
            "with an explicit address to leave the machine, at your own risk)"
        ) from None
    if not addr.is_loopback and not allow_remote:
        raise ConfigError(
            f"the local bus only uses loopback addresses, not {host}: it has no authentication; "
            "use 127.0.0.1, or pass allow_remote=True explicitly if you really mean to expose it"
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
    return _check_host(host, allow_remote), port


def _pack(msg: can.Message, timestamp: float) -> bytes:
    if msg.is_fd or msg.dlc > 8 or len(msg.data) > 8:
        raise can.CanOperationError("the local bus carries classic CAN frames only (dlc <= 8, no CAN FD)")
    flags = (
        (_FLAG_EXTENDED if msg.is_extended_id else 0)
        | (_FLAG_REMOTE if msg.is_remote_frame else 0)
        | (_FLAG_ERROR if msg.is_error_frame else 0)
    )
    limit = 0x1FFFFFFF if msg.is_extended_id else 0x7FF
    if not 0 <= msg.arbitration_id <= limit:
        raise can.CanOperationError(f"arbitration ID {msg.arbitration_id:#x} does not fit its ID format")
    return RECORD.pack(timestamp, msg.arbitration_id, flags, msg.dlc, 0, bytes(msg.data))


def _record_ok(record: bytes | memoryview) -> bool:
    _, arb, flags, dlc, reserved, _ = RECORD.unpack(record)
    if flags & ~_FLAGS_KNOWN or dlc > 8 or reserved:
        return False
    return arb <= (0x1FFFFFFF if flags & _FLAG_EXTENDED else 0x7FF)


# --------------------------------------------------------------------------------------------- broker

MAX_CLIENTS = 16
"""Clients one broker serves at once; the next one is refused with a notice that says so."""

LISTEN_BACKLOG = 1024
"""Connections the kernel queues before the broker accepts them (capped by net.core.somaxconn): a burst of
connects never waits for a SYN retry (1 s), even while the broker is not scheduled for a few milliseconds."""

STALL_TIMEOUT_S = 3.0
"""A client whose queue is full and that has read nothing for this long is disconnected (it holds a slot)."""

MAX_RATE_FPS = 10_000
"""Frames per second one client may send: more than a 1 Mbit/s CAN bus carries with 8-byte frames (about 8 800).
A client over it is read no faster (TCP pushes back on it) and is listed in ``Broker.stats["floods"]``."""

RATE_WINDOW_S = 0.1
"""The rate limit is enforced per window of this length (``MAX_RATE_FPS * RATE_WINDOW_S`` frames each)."""

CLIENT_SNDBUF = 1 << 16
"""Kernel send buffer per client (a stalled reader is noticed after about 160 kB, not the default 4 MB)."""

NOTICE_ID = 0xFFFFFFFF
NOTICE_FLAG = 0x80
"""A record from the broker with this ID and flag is a notice, not a frame: ``reserved`` bytes of UTF-8 text
follow it. The broker sends one only to a client it refuses, just before it closes that connection."""

HOUSEKEEPING_S = 0.01  # timers (stalls, incomplete records, accounting) are looked at this often
_REFUSING_MAX = 64  # refused connections kept open for a moment so their notice arrives intact
_REFUSING_S = 1.0
_CLIENT_HISTORY = 64  # departed clients kept in stats["clients"]
_FLOODS_MAX = 100


def _notice(text: str) -> bytes:
    raw = text.encode("utf-8")[:0xFFFF]
    return RECORD.pack(0.0, NOTICE_ID, NOTICE_FLAG, 0, len(raw), bytes(8)) + raw


@dataclass(eq=False)  # hashable by identity (kept in a set while paused)
class _Client:
    sock: socket.socket
    peer: str
    info: dict[str, Any]  # this client's entry in Broker.stats["clients"]
    inbuf: bytearray = field(default_factory=bytearray)
    outbuf: bytearray = field(default_factory=bytearray)
    events: int = selectors.EVENT_READ  # what the selector watches (0: unregistered)
    partial_since: float | None = None  # monotonic time since when an incomplete record has waited
    stalled_since: float | None = None  # queued frames and no byte taken by the kernel since then
    win_t0: float = 0.0  # rate-limit window start, frames read in it
    win_n: int = 0
    paused_until: float | None = None  # not read until then (over its rate)
    rate_t0: float = 0.0  # 1-second accounting window for the floods list
    rate_n: int = 0
    throttled: bool = False  # paused at least once in the current accounting window
    flood: dict[str, Any] | None = None  # its open entry in Broker.stats["floods"]


class Broker:
    """Relays frames between TCP clients on loopback; one thread, one selector, no per-client threads.

    ``port=0`` lets the OS choose; :attr:`channel` is the string to give :class:`LocalBus`. Use
    :meth:`start` to serve from a daemon thread (tests, ``measure_latency``) or :meth:`serve_forever` in a
    process of its own (``hil bus``, ``hil run``). :meth:`stop` is idempotent and thread-safe.

    Limits (keyword arguments, defaults the module constants): ``max_clients`` clients at once (the next is sent
    a notice "the local bus has N clients already (limit N); ..." and closed); a client that reads nothing for
    ``stall_timeout`` s while frames wait for it is disconnected; a client sending more than ``max_rate``
    frames/s is read no faster and listed in ``stats["floods"]`` (``max_rate=0``: no limit).

    :attr:`stats`: counters ``clients_total``, ``clients_refused``, ``clients_dropped_stalled``, ``frames_in``,
    ``frames_out``, ``frames_dropped``, ``bad_records``, ``throttled`` (times a client was paused for its
    rate); ``floods``, a list of ``{"client", "at", "t_s", "frames_per_s", "seconds", "frames"}`` (one per
    episode: wall-clock start, seconds since the broker started, the rate the broker took from it over the
    episode (the limit caps it), how long, frames); ``clients``, per peer ``{"frames_in", "frames_out",
    "frames_dropped", "connected_at", "closed"}`` (open ones and the last 64 gone, ``closed`` None or why);
    ``limits``.
    """

    def __init__(
        self,
        host: str = "127.0.0.1",
        port: int = 0,
        *,
        allow_remote: bool = False,
        max_clients: int = MAX_CLIENTS,
        max_backlog: int = 1 << 18,
        partial_timeout: float = 1.0,
        stall_timeout: float = STALL_TIMEOUT_S,
        max_rate: float = MAX_RATE_FPS,
        listen_backlog: int = LISTEN_BACKLOG,
        clock: Callable[[], float] = time.time,
    ) -> None:
        host = _check_host(host, allow_remote)
        try:
            self._listener = socket.create_server((host, port), backlog=max(listen_backlog, max_clients))
        except OSError as err:
            raise BusError(
                f"cannot listen on {host}:{port} ({err.strerror or err}); choose another port or 0"
            ) from err
        self._listener.setblocking(False)
        self.host, self.port = self._listener.getsockname()[:2]
        self.max_clients = max_clients
        self.max_backlog = max_backlog
        self.partial_timeout = partial_timeout
        self.stall_timeout = stall_timeout
        self.max_rate = max_rate
        self._budget = max(1, int(max_rate * RATE_WINDOW_S)) if max_rate else 0
        self._clock = clock
        self._t0 = time.monotonic()
        self._sel = selectors.DefaultSelector()
        self._sel.register(self._listener, selectors.EVENT_READ, None)
        self._wake_r, self._wake_w = socket.socketpair()
        self._wake_r.setblocking(False)
        self._sel.register(self._wake_r, selectors.EVENT_READ, "wake")
        self._clients: dict[socket.socket, _Client] = {}
        self._refusing: dict[socket.socket, float] = {}
        self._paused: set[_Client] = set()
        self._next_housekeeping = 0.0
        self._stopping = threading.Event()
        self._closed = False
        self._thread: threading.Thread | None = None
        self.stats: dict[str, Any] = {
            "clients_total": 0,
            "clients_refused": 0,
            "clients_dropped_stalled": 0,
            "frames_in": 0,
            "frames_out": 0,
            "frames_dropped": 0,
            "bad_records": 0,
            "throttled": 0,
            "floods": [],
            "clients": {},
            "limits": {"max_clients": max_clients, "max_rate_fps": max_rate, "stall_timeout_s": stall_timeout,
                       "max_backlog_bytes": max_backlog},
        }

    @property
    def channel(self) -> str:
        """``HOST:PORT``, the channel string of :class:`LocalBus`."""
        return f"{self.host}:{self.port}"

    @property
    def client_count(self) -> int:
        return len(self._clients)

    def refusal_text(self) -> str:
        """What a client beyond :attr:`max_clients` is told before its connection is closed."""
        return (f"the local bus has {len(self._clients)} clients already (limit {self.max_clients}); "
                "stop one of them (a leftover `hil record`, `hil plant`, `hil ecu` or test) or start another "
                "broker (`hil bus`)")

    # -- lifecycle

    def start(self) -> Broker:
        """Serve from a daemon thread; returns self."""
        if self._thread is None:
            self._thread = threading.Thread(target=self.serve_forever, name="hil-broker", daemon=True)
            self._thread.start()
        return self

    def stop(self) -> None:
        """Stop serving, disconnect every client and close the port. Safe to call more than once."""
        self._stopping.set()
        try:
            self._wake_w.send(b"x")
        except OSError:
            pass
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=5.0)
        if self._thread is None:
            self._close()

    def __enter__(self) -> Broker:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def serve_forever(self, should_stop: Callable[[], bool] | None = None, poll_s: float = 0.2) -> None:
        """Relay until :meth:`stop` is called or ``should_stop()`` (polled every ``poll_s``) is true.

        The relaying thread asks for SCHED_FIFO (as the nodes' loops do; not with ``HIL_NO_FIFO=1``): every
        frame of a run passes through it, and at normal priority two spinning FIFO node loops on a two-core
        machine could keep it off the CPU longer than the plant's 30 ms command timeout. It sleeps in
        ``select`` between frames and a sender is capped at :data:`MAX_RATE_FPS`, so it cannot hog a core.
        """
        self.fifo = _thread_fifo(BROKER_PRIORITY)
        try:
            while not self._stopping.is_set():
                if should_stop is not None and should_stop():
                    break
                timeout = poll_s
                if self._paused:  # wake up when a paused sender may be read again
                    timeout = min(timeout, max(0.0, min(c.paused_until or 0.0 for c in self._paused)
                                               - time.monotonic()))
                for key, events in self._sel.select(timeout=timeout):
                    data = key.data
                    if data is None:
                        self._accept()
                    elif data == "wake":
                        try:
                            self._wake_r.recv(64)
                        except OSError:
                            pass
                    elif data == "refusing":
                        self._drain_refused(key.fileobj)  # type: ignore[arg-type]
                    else:
                        client: _Client = data
                        if events & selectors.EVENT_READ and client.sock in self._clients:
                            self._read(client)
                        if events & selectors.EVENT_WRITE and client.sock in self._clients:
                            self._flush(client)
                now = time.monotonic()
                if now >= self._next_housekeeping or self._paused:
                    self._next_housekeeping = now + HOUSEKEEPING_S
                    self._housekeeping()
        finally:
            self._close()

    def _housekeeping(self) -> None:
        """Timers: incomplete records, stalled readers, paused senders, flood accounting, refused sockets."""
        now = time.monotonic()
        for client in list(self._clients.values()):
            if client.partial_since is not None and now - client.partial_since > self.partial_timeout:
                # a record split by TCP completes within milliseconds; a fragment left for longer is not ours
                self.stats["bad_records"] += 1
                self._drop(client, "incomplete record")
                continue
            if client.stalled_since is not None and now - client.stalled_since > self.stall_timeout:
                self.stats["clients_dropped_stalled"] += 1
                self._drop(client, f"read nothing for {self.stall_timeout:g} s with its queue full")
                continue
            if client.paused_until is not None and now >= client.paused_until:
                client.paused_until = None
                self._paused.discard(client)
                self._set_events(client)
            if now - client.rate_t0 >= 1.0:
                self._close_rate_window(client, now)
        for sock, until in list(self._refusing.items()):
            if now >= until:
                self._close_refused(sock)

    def _close_rate_window(self, client: _Client, now: float) -> None:
        elapsed = now - client.rate_t0
        if client.throttled and elapsed > 0:
            flood = client.flood
            if flood is None and len(self.stats["floods"]) < _FLOODS_MAX:
                start = now - elapsed
                flood = client.flood = {
                    "client": client.peer,
                    "at": round(self._clock() - elapsed, 3),
                    "t_s": round(start - self._t0, 3),
                    "frames_per_s": 0,
                    "seconds": 0.0,
                    "frames": 0,
                }
                self.stats["floods"].append(flood)
            if flood is not None:
                flood["seconds"] = round(flood["seconds"] + elapsed, 3)
                flood["frames"] += client.rate_n
                flood["frames_per_s"] = round(flood["frames"] / max(flood["seconds"], RATE_WINDOW_S))
        else:
            client.flood = None  # a second within its rate ends an episode
        client.rate_t0, client.rate_n, client.throttled = now, 0, False

    def _close(self) -> None:
        if self._closed:
            return
        self._closed = True
        for client in list(self._clients.values()):
            self._drop(client, "broker stopped")
        for sock in list(self._refusing):
            self._close_refused(sock)
        for sock in (self._listener, self._wake_r, self._wake_w):
            try:
                self._sel.unregister(sock)
            except (KeyError, ValueError):
                pass
            sock.close()
        self._sel.close()

    # -- clients

    def _accept(self) -> None:
        for _ in range(256):  # all that wait, not one per wake-up: a burst of connects is served at once
            try:
                sock, peer = self._listener.accept()
            except (BlockingIOError, InterruptedError):
                return
            except OSError:  # out of descriptors, say: try again on the next wake-up
                return
            if len(self._clients) >= self.max_clients:
                self._refuse(sock)
                continue
            sock.setblocking(False)
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            try:
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, CLIENT_SNDBUF)
            except OSError:
                pass
            name = f"{peer[0]}:{peer[1]}"
            info = {"frames_in": 0, "frames_out": 0, "frames_dropped": 0,
                    "connected_at": round(self._clock(), 3), "closed": None}
            known = self.stats["clients"]
            known.pop(name, None)
            known[name] = info
            gone = [k for k, v in known.items() if v["closed"] is not None]
            for k in gone[: max(0, len(gone) - _CLIENT_HISTORY)]:
                del known[k]
            now = time.monotonic()
            client = _Client(sock, name, info, win_t0=now, rate_t0=now)
            self._clients[sock] = client
            self._sel.register(sock, selectors.EVENT_READ, client)
            self.stats["clients_total"] += 1

    def _refuse(self, sock: socket.socket) -> None:
        """Tell a client beyond the limit why, then close it (after a moment, so the notice is not reset away)."""
        self.stats["clients_refused"] += 1
        try:
            sock.setblocking(False)
            sock.send(_notice(self.refusal_text()))
            sock.shutdown(socket.SHUT_WR)
        except OSError:
            sock.close()
            return
        if len(self._refusing) >= _REFUSING_MAX:
            sock.close()
            return
        self._refusing[sock] = time.monotonic() + _REFUSING_S
        self._sel.register(sock, selectors.EVENT_READ, "refusing")

    def _drain_refused(self, sock: socket.socket) -> None:
        data = _recv_now(sock, 65536)  # whatever it sent is discarded, unread
        if data == b"":
            self._close_refused(sock)

    def _close_refused(self, sock: socket.socket) -> None:
        self._refusing.pop(sock, None)
        try:
            self._sel.unregister(sock)
        except (KeyError, ValueError):
            pass
        sock.close()

    def _drop(self, client: _Client, why: str = "left") -> None:
        if self._clients.pop(client.sock, None) is None:
            return
        self._paused.discard(client)
        if client.throttled:
            self._close_rate_window(client, time.monotonic())
        client.info["closed"] = why
        if client.events:
            try:
                self._sel.unregister(client.sock)
            except (KeyError, ValueError):
                pass
        client.sock.close()

    def _set_events(self, client: _Client) -> None:
        """Watch reads unless the client is paused, writes while its queue is not empty."""
        events = (0 if client.paused_until is not None else selectors.EVENT_READ) | (
            selectors.EVENT_WRITE if client.outbuf else 0
        )
        if events == client.events:
            return
        if not events:
            self._sel.unregister(client.sock)
        elif not client.events:
            self._sel.register(client.sock, events, client)
        else:
            self._sel.modify(client.sock, events, client)
        client.events = events

    def _read(self, client: _Client) -> None:
        size = RECORD.size
        want = 65536
        if self._budget:
            now = time.monotonic()
            if now - client.win_t0 >= RATE_WINDOW_S:
                client.win_t0, client.win_n = now, 0
            room = self._budget - client.win_n
            if room <= 0:  # readable although its window's frames are all taken: it sends faster than max_rate
                client.paused_until = client.win_t0 + RATE_WINDOW_S
                self._paused.add(client)
                client.throttled = True
                self.stats["throttled"] += 1
                self._set_events(client)
                return
            want = min(want, room * size - len(client.inbuf))
        data = _recv_now(client.sock, want)
        if data is None:
            return
        if not data:
            self._drop(client)
            return
        buf = client.inbuf
        buf += data
        whole = len(buf) - len(buf) % size
        if whole < len(buf):
            if client.partial_since is None:
                client.partial_since = time.monotonic()
        else:
            client.partial_since = None
        if not whole:
            return
        stamp = self._clock()
        stamped = bytearray(buf[:whole])
        del buf[:whole]
        for off in range(0, whole, size):
            if not _record_ok(memoryview(stamped)[off : off + size]):
                self.stats["bad_records"] += 1
                self._drop(client, "malformed record")
                return
            struct.pack_into("<d", stamped, off, stamp)
        count = whole // size
        self.stats["frames_in"] += count
        client.info["frames_in"] += count
        client.win_n += count
        client.rate_n += count
        for other in list(self._clients.values()):
            if other is client:
                continue
            if len(other.outbuf) + whole > self.max_backlog:
                self.stats["frames_dropped"] += count
                other.info["frames_dropped"] += count
                if other.stalled_since is None:
                    other.stalled_since = time.monotonic()
                continue
            other.outbuf += stamped
            self.stats["frames_out"] += count
            other.info["frames_out"] += count
            self._flush(other)

    def _flush(self, client: _Client) -> None:
        if client.outbuf:
            try:
                sent = client.sock.send(client.outbuf)
            except (BlockingIOError, InterruptedError):
                sent = 0
            except OSError:
                self._drop(client, "connection lost")
                return
            del client.outbuf[:sent]
            if not client.outbuf:
                client.stalled_since = None
            elif sent or client.stalled_since is None:
                client.stalled_since = time.monotonic()  # queued, and the last byte the kernel took was now
        self._set_events(client)


def _recv_now(sock: socket.socket, n: int) -> bytes | None:
    """What a non-blocking socket has now (at most ``n`` bytes): None when nothing yet, ``b""`` when the peer
    closed or the socket failed."""
    try:
        return sock.recv(n)
    except (BlockingIOError, InterruptedError):
        return None
    except OSError:
        return b""


BROKER_PRIORITY = 10  #: SCHED_FIFO priority of the relaying thread (the nodes' loops use 10 as well)


def _thread_fifo(priority: int) -> bool:
    """SCHED_FIFO for the calling thread where permitted; False (and nothing changed) otherwise."""
    if os.environ.get("HIL_NO_FIFO", "").strip() not in ("", "0") or not hasattr(os, "sched_setscheduler"):
        return False
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except (OSError, PermissionError):
        return False
    return True


def serve_in_process(channel_out: Any, stop: Any, port: int = 0) -> None:
    """Child-process target: serve a broker; put its channel on ``channel_out``, and its stats at the end.

    Stops when the ``stop`` event is set or the parent process goes away (no orphan brokers).
    """
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent decides when the bus goes down
    parent = os.getppid()
    broker = Broker(port=port)
    channel_out.put(("broker", "broker", os.getpid(), broker.channel))
    broker.serve_forever(lambda: stop.is_set() or os.getppid() != parent)
    channel_out.put(("broker-stats", "broker", os.getpid(), dict(broker.stats)))


# ------------------------------------------------------------------------------------------ bus class

RECONNECT_TIMEOUT_S = 5.0
"""How long :class:`LocalBus` keeps reconnecting to a broker that went away before it gives up."""

RECONNECT_FIRST_S = 0.1
RECONNECT_MAX_S = 0.2
"""Reconnect attempts: the first at once, then after 0.1, 0.2, 0.2, ... s."""

CONFIRM_S = 0.5
"""A new connection counts as back once a frame arrives or this long passes without a refusal notice."""

TX_QUEUE_BYTES = 1 << 16
"""Frames the kernel would not take yet are queued up to this many bytes; beyond, ``send`` raises."""


def dead_reason(bus: Any) -> str | None:
    """Why ``bus`` gave up for good (``LocalBus.dead``), looking through wrappers with an ``inner`` bus
    (``hil.run.faults.FaultBus``); None while it is alive or reconnecting, and for every other interface."""
    for _ in range(8):
        if bus is None:
            return None
        reason = getattr(bus, "dead", None)
        if isinstance(reason, str) and reason:
            return reason
        bus = getattr(bus, "inner", None)
    return None


class LocalBus(can.BusABC):
    """A python-can bus on a :class:`Broker`: ``can.Bus(interface="hil-local", channel="127.0.0.1:PORT")``.

    Frames sent are relayed to every other client; a bus never receives its own frames. Received frames
    carry the broker's timestamp. Thread-safe for one receiving and any number of sending threads.

    A broker that goes away (killed, restarted, this client dropped or refused) is an outage, not an error:
    ``recv`` returns None (it waits out its timeout as usual), ``send`` raises :class:`can.CanOperationError`
    at once (the frame is counted in :attr:`frames_unsent`), and a new connection to the same HOST:PORT is
    tried at once, then every 0.1-0.2 s, never blocking a call for it. When the broker is back the bus
    carries on (:attr:`outages`, :attr:`outage_s`, :attr:`reconnects` count it). After ``reconnect_timeout``
    seconds (default :data:`RECONNECT_TIMEOUT_S`; ``can.Bus(..., reconnect_timeout=S)``; 0: at the first
    failure) without a connection it gives up: :attr:`dead` becomes a one-line reason with the fix, and
    ``send`` and ``recv`` raise ``can.CanOperationError(bus.dead)`` from then on. ``send`` never waits for
    the socket (``timeout`` > 0: up to that long when its queue is full).
    """

    def __init__(
        self,
        channel: Any = None,
        can_filters: can.typechecking.CanFilters | None = None,
        *,
        allow_remote: bool = False,
        connect_timeout: float = 5.0,
        reconnect_timeout: float = RECONNECT_TIMEOUT_S,
        **kwargs: object,
    ) -> None:
        if channel is None:
            raise can.CanInitializationError(
                "the hil-local bus needs channel='127.0.0.1:PORT'; start a broker with `hil bus`"
            )
        try:
            host, port = parse_channel(channel, allow_remote)
        except ConfigError as err:
            raise can.CanInitializationError(str(err)) from err
        try:
            self.reconnect_timeout = float(reconnect_timeout)  # python-can config files give strings
        except (TypeError, ValueError):
            self.reconnect_timeout = math.nan
        if not (math.isfinite(self.reconnect_timeout) and self.reconnect_timeout >= 0):
            raise can.CanInitializationError(
                f"reconnect_timeout={reconnect_timeout!r} must be a number of seconds >= 0"
            )
        # bitrate and similar options of real interfaces are accepted and ignored: the broker has no bit time.
        kwargs.pop("bitrate", None)
        kwargs.pop("receive_own_messages", None)
        try:
            sock = socket.create_connection((host, port), timeout=connect_timeout)
        except OSError as err:
            raise can.CanInitializationError(
                f"cannot connect to the local bus at {host}:{port} ({err.strerror or err}); "
                "is the broker (`hil bus`) running?"
            ) from err
        self._addr = (host, port)
        self.channel = f"{host}:{port}"
        self.channel_info = f"hil-local broker at {self.channel}"
        self._lock = threading.RLock()  # socket changes, sending, counters
        self._buf = bytearray()  # received bytes (the receiving thread's)
        self._rx_sock: socket.socket | None = None  # the connection _buf's bytes came from
        self._txbuf = bytearray()  # what the kernel did not take yet
        self._sock: socket.socket | None = None
        self._pending: socket.socket | None = None  # a reconnect under way
        self._pending_since = 0.0
        self._next_attempt = 0.0
        self._retry_delay = RECONNECT_FIRST_S
        self._down_since: float | None = None  # start of the current outage (monotonic)
        self._connected_at = 0.0
        self._unconfirmed_until: float | None = None
        self._cause = ""  # what took the link down
        self._attempt_error = ""  # why the last reconnect failed
        self._notice_text: str | None = None  # the broker's notice on the current connection
        self._refused = False  # the last connection was refused by the broker (its notice is the reason)
        self._outage_done_s = 0.0
        self.outages = 0
        """Times the connection was lost (a refused connection counts)."""
        self.reconnects = 0
        """Outages that ended with the bus back."""
        self.frames_unsent = 0
        """Frames ``send`` refused (the link down, or its queue full) or that were queued when the link went."""
        self.dead: str | None = None
        """None, or why this bus gave up (one line, with the fix); ``send``/``recv`` then raise with it."""
        self._install(sock, time.monotonic())
        super().__init__(channel=self.channel, can_filters=can_filters, **kwargs)

    # -- the link

    @property
    def outage_s(self) -> float:
        """Seconds without a broker so far, the current outage included."""
        with self._lock:
            ongoing = 0.0 if self._down_since is None else time.monotonic() - self._down_since
            return self._outage_done_s + ongoing

    @property
    def connected(self) -> bool:
        """True while a connection is up (it may still turn out to be a refusal for :data:`CONFIRM_S`)."""
        return self._sock is not None and self.dead is None

    def link_stats(self) -> dict[str, Any]:
        """``outages``, ``outage_s``, ``reconnects``, ``frames_unsent``, ``down`` (now), ``last_error``, ``dead``."""
        with self._lock:
            self._maybe_confirm(time.monotonic())
            return {
                "outages": self.outages,
                "outage_s": round(self.outage_s, 3),
                "reconnects": self.reconnects,
                "frames_unsent": self.frames_unsent,
                "down": self._down_since is not None,
                "last_error": self._attempt_error or self._cause or None,
                "dead": self.dead,
            }

    def _install(self, sock: socket.socket, now: float) -> None:
        sock.setblocking(False)
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self._sock = sock
        self._connected_at = now
        self._unconfirmed_until = now + CONFIRM_S
        self._notice_text = None

    def _maybe_confirm(self, now: float, got_frame: bool = False) -> None:
        """End the outage once the new connection proved itself (a frame, or no refusal for a while)."""
        until = self._unconfirmed_until
        if until is None or self._sock is None or not (got_frame or now >= until):
            return
        with self._lock:
            sock = self._sock
            if self._unconfirmed_until is None or sock is None:
                return
            if not got_frame and self._rx_sock is not sock:  # a client that does not read: look for a notice
                self._peek_notice(sock)
                if self._notice_text is not None:
                    self._mark_down(sock, "refused")
                    return
            self._unconfirmed_until = None
            if self._down_since is not None:
                self._outage_done_s += max(0.0, self._connected_at - self._down_since)
                self._down_since = None
                self.reconnects += 1
            self._retry_delay = RECONNECT_FIRST_S
            self._attempt_error = ""
            self._refused = False

    def _mark_down(self, sock: socket.socket | None, reason: str) -> None:
        """The connection ``sock`` is gone: close it, start (or continue) an outage."""
        with self._lock:
            if sock is None or self._sock is not sock:
                return  # another thread got there first
            if self._notice_text is None and self._rx_sock is not sock:
                self._peek_notice(sock)  # a refusal the receiving thread has not read (or does not read)
            if self._notice_text is not None:
                reason = f"refused: {self._notice_text}"
                self._refused = True
            self._sock = None
            try:
                sock.shutdown(socket.SHUT_RDWR)  # wakes a receiving thread waiting on it
            except OSError:
                pass
            sock.close()
            if self._txbuf:
                self.frames_unsent += -(-len(self._txbuf) // RECORD.size)
                self._txbuf.clear()
            now = time.monotonic()
            if self._down_since is None:
                refused_at_once = self._unconfirmed_until is not None and self._notice_text is not None
                self._down_since = self._connected_at if refused_at_once else now  # a refusal never was a link
                self.outages += 1
                self._cause = reason
                self._attempt_error = ""
                self._retry_delay = RECONNECT_FIRST_S
                self._next_attempt = now  # at once: a dropped client is welcome straight back
            else:
                self._attempt_error = reason  # a reconnect that did not hold (refused)
            self._unconfirmed_until = None

    def _peek_notice(self, sock: socket.socket) -> None:
        try:
            head = sock.recv(4096, socket.MSG_PEEK | socket.MSG_DONTWAIT)
        except OSError:
            return
        if len(head) >= RECORD.size:
            _, arb, flags, _, length, _ = RECORD.unpack_from(head)
            text = bytes(head[RECORD.size : RECORD.size + length]).decode("utf-8", "replace")
            if arb == NOTICE_ID and flags == NOTICE_FLAG and text.startswith("the local bus"):
                self._notice_text = text

    def _give_up(self, now: float) -> None:
        waited = now - (self._down_since if self._down_since is not None else now)
        port = self._addr[1]
        if self._refused:
            why = (self._attempt_error or self._cause).removeprefix("refused: ")
            self.dead = (f"the local bus at {self.channel} refused this client for {waited:.1f} s "
                         f"(reconnect_timeout {self.reconnect_timeout:g} s): {why}")
        else:
            last = f"; last try: {self._attempt_error}" if self._attempt_error else ""
            self.dead = (f"the local bus at {self.channel} is gone ({self._cause}) and was not back within "
                         f"{self.reconnect_timeout:g} s{last}; start the broker again on that port "
                         f"(`hil bus --port {port}`, or the `hil run` that owned it) and restart this node")
        for s in (self._pending, self._sock):
            if s is not None:
                s.close()
        self._pending = self._sock = None

    def _reconnect(self, now: float) -> None:
        """One non-blocking step towards a new connection: start a connect, or see whether one finished."""
        with self._lock:
            if self._sock is not None or self.dead is not None or self._is_shutdown:
                return
            if self._down_since is not None and now - self._down_since >= self.reconnect_timeout:
                self._give_up(now)
                return
            pending = self._pending
            if pending is not None:
                try:
                    ready = select.select([], [pending], [], 0)[1]
                except (OSError, ValueError):
                    ready = [pending]
                if not ready:
                    if now - self._pending_since > 1.0:
                        self._pending = None
                        pending.close()
                        self._attempt_error = "connect timed out"
                    return
                self._pending = None
                err = pending.getsockopt(socket.SOL_SOCKET, socket.SO_ERROR)
                if err:
                    pending.close()
                    self._attempt_error = f"connect: {os.strerror(err)}"
                    return
                self._install(pending, now)
                return
            if now < self._next_attempt:
                return
            self._next_attempt = now + self._retry_delay
            self._retry_delay = min(self._retry_delay * 2, RECONNECT_MAX_S)
            host = self._addr[0]
            sock = socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET, socket.SOCK_STREAM)
            sock.setblocking(False)
            rc = sock.connect_ex(self._addr)
            if rc == 0:
                self._install(sock, now)
            elif rc in (errno.EINPROGRESS, errno.EWOULDBLOCK, errno.EALREADY, errno.EINTR):
                self._pending, self._pending_since = sock, now
            else:
                sock.close()
                self._attempt_error = f"connect: {os.strerror(rc)}"

    def _down_text(self) -> str:
        with self._lock:
            since = 0.0 if self._down_since is None else time.monotonic() - self._down_since
            return (f"the local bus at {self.channel} is down ({self._cause}) for {since:.2f} s: frame not "
                    f"sent; reconnecting (gives up after {self.reconnect_timeout:g} s)")

    # -- receiving

    def _take(self) -> can.Message | None:
        """The next frame from the buffer, or None; broker notices are consumed on the way."""
        buf = self._buf
        size = RECORD.size
        while len(buf) >= size:
            stamp, arb, flags, dlc, reserved, data8 = RECORD.unpack_from(buf)
            if arb == NOTICE_ID and flags == NOTICE_FLAG:
                if len(buf) < size + reserved:
                    return None
                self._notice_text = bytes(buf[size : size + reserved]).decode("utf-8", "replace")
                del buf[: size + reserved]
                continue
            del buf[:size]
            return can.Message(
                timestamp=stamp,
                arbitration_id=arb,
                is_extended_id=bool(flags & _FLAG_EXTENDED),
                is_remote_frame=bool(flags & _FLAG_REMOTE),
                is_error_frame=bool(flags & _FLAG_ERROR),
                dlc=dlc,
                data=data8[:dlc],
                channel=self.channel,
                is_rx=True,
            )
        return None

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        deadline = None if timeout is None else time.monotonic() + max(0.0, timeout)
        while True:
            msg = self._take()
            if msg is not None:
                if self._unconfirmed_until is not None:
                    self._maybe_confirm(time.monotonic(), got_frame=True)
                return msg, False
            if self.dead is not None:
                raise can.CanOperationError(self.dead)
            if self._is_shutdown:
                return None, False
            now = time.monotonic()
            sock = self._sock
            if sock is None:
                self._reconnect(now)
                if self.dead is not None:
                    raise can.CanOperationError(self.dead)
                sock = self._sock
                if sock is None:
                    if deadline is not None and now >= deadline:
                        return None, False
                    wait = 0.002 if self._pending is not None else max(0.001, self._next_attempt - now)
                    if deadline is not None:
                        wait = min(wait, deadline - now)
                    time.sleep(max(0.0, wait))
                    continue
            if sock is not self._rx_sock:  # a new connection: a fragment of the old one is no frame
                del self._buf[len(self._buf) - len(self._buf) % RECORD.size :]
                self._rx_sock = sock
            if self._unconfirmed_until is not None:
                self._maybe_confirm(now)
            if self._txbuf:
                self._flush_tx(sock)
            try:
                data = sock.recv(65536)
            except (BlockingIOError, InterruptedError):
                if deadline is not None and now >= deadline:
                    return None, False
                wait = None if deadline is None else deadline - now
                if self._unconfirmed_until is not None or self._txbuf:
                    wait = 0.05 if wait is None else min(wait, 0.05)
                try:
                    poller = select.poll()
                    poller.register(sock, select.POLLIN | (select.POLLOUT if self._txbuf else 0))
                    poller.poll(None if wait is None else math.ceil(wait * 1000))
                except (OSError, ValueError):
                    pass  # closed meanwhile by a sending thread; the next round sees it
                continue
            except OSError as err:
                if self._is_shutdown:
                    return None, False
                self._mark_down(sock, f"receive failed: {err.strerror or err}")
                continue
            if not data:
                self._mark_down(sock, "the broker closed the connection")
                continue
            self._buf += data

    # -- sending

    def _flush_tx(self, sock: socket.socket) -> None:
        with self._lock:
            if not self._txbuf or self._sock is not sock:
                return
            try:
                sent = sock.send(self._txbuf)
            except (BlockingIOError, InterruptedError):
                return
            except OSError as err:
                self._mark_down(sock, f"send failed: {err.strerror or err}")
                return
            del self._txbuf[:sent]

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        record = _pack(msg, msg.timestamp or time.time())
        with self._lock:
            if self.dead is not None:
                raise can.CanOperationError(self.dead)
            if self._is_shutdown:
                raise can.CanOperationError("the local bus is shut down")
            sock = self._sock
            if sock is None:
                self._reconnect(time.monotonic())
                if self.dead is not None:
                    raise can.CanOperationError(self.dead)
                sock = self._sock
                if sock is None:
                    self.frames_unsent += 1
                    raise can.CanOperationError(self._down_text())
            if self._unconfirmed_until is not None:
                self._maybe_confirm(time.monotonic())
            if self._txbuf:
                self._flush_tx(sock)
                if self._sock is not sock:
                    self.frames_unsent += 1
                    raise can.CanOperationError(self._down_text())
            tx = self._txbuf
            if tx:  # the kernel is full: queue behind what waits, within bounds
                if len(tx) + len(record) > TX_QUEUE_BYTES and timeout:
                    end = time.monotonic() + timeout
                    while len(tx) + len(record) > TX_QUEUE_BYTES and self._sock is sock:
                        left = end - time.monotonic()
                        if left <= 0:
                            break
                        try:
                            poller = select.poll()
                            poller.register(sock, select.POLLOUT)
                            poller.poll(math.ceil(left * 1000))
                        except (OSError, ValueError):
                            break
                        self._flush_tx(sock)
                    if self._sock is not sock:
                        self.frames_unsent += 1
                        raise can.CanOperationError(self._down_text())
                if len(tx) + len(record) > TX_QUEUE_BYTES:
                    self.frames_unsent += 1
                    raise can.CanOperationError(
                        f"the local bus at {self.channel} has not taken {len(tx)} bytes of frames from this "
                        "client: the broker is not reading (stopped, or this client sends faster than the "
                        f"broker's rate limit, {MAX_RATE_FPS} frames/s by default); frame not sent"
                    )
                tx += record
                return
            try:
                sent = sock.send(record)
            except (BlockingIOError, InterruptedError):
                sent = 0
            except OSError as err:
                self._mark_down(sock, f"send failed: {err.strerror or err}")
                self.frames_unsent += 1
                raise can.CanOperationError(self._down_text()) from err
            if sent < len(record):
                tx += record[sent:]

    def shutdown(self) -> None:
        if self._is_shutdown:
            return
        super().shutdown()
        with self._lock:
            for sock in (self._sock, self._pending):
                if sock is None:
                    continue
                try:
                    sock.shutdown(socket.SHUT_RDWR)
                except OSError:
                    pass
                sock.close()
            self._sock = self._pending = None


# --------------------------------------------------------------------------------------------- latency


def _latency_sender(channel: str, rate_hz: float, count: int, ready: Any) -> None:
    from hil.run.rt import PeriodicLoop

    with can.Bus(interface=INTERFACE, channel=channel) as bus:
        ready.wait(10.0)

        def tick(k: int, _t: float) -> bool:
            stamp = time.perf_counter_ns()
            bus.send(
                can.Message(arbitration_id=0x7F0, data=stamp.to_bytes(8, "little"), is_extended_id=False)
            )
            return k + 1 < count

        PeriodicLoop(1.0 / rate_hz, spin_margin_s=0.0003).run(tick)


def measure_latency(rate_hz: float = 1000.0, seconds: float = 3.0, warmup: int = 200) -> dict[str, float]:
    """One-way latency through a broker, sender and receiver in separate processes [us].

    The sender (a spawned process, paced by :class:`hil.run.rt.PeriodicLoop`) puts ``perf_counter_ns()`` into each
    frame; the receiver (this process) subtracts it from its own ``perf_counter_ns()`` on receipt. Both are
    CLOCK_MONOTONIC on Linux, one clock for every process. The broker runs in a third process. Reads the wall
    clock: for reports, not for assertions.
    """
    import numpy as np

    ctx = multiprocessing.get_context("spawn")
    info: Any = ctx.Queue()
    stop = ctx.Event()
    ready = ctx.Event()
    broker = ctx.Process(target=serve_in_process, args=(info, stop), daemon=True)
    broker.start()
    sender = None
    try:
        _, _, _, channel = info.get(timeout=20.0)
        count = int(rate_hz * seconds) + warmup
        lat: list[int] = []
        with can.Bus(interface=INTERFACE, channel=channel) as bus:
            sender = ctx.Process(target=_latency_sender, args=(channel, rate_hz, count, ready), daemon=True)
            sender.start()
            ready.set()
            while len(lat) < count:
                msg = bus.recv(timeout=10.0)
                if msg is None:
                    break
                lat.append(time.perf_counter_ns() - int.from_bytes(msg.data, "little"))
        sender.join(10.0)
    finally:
        stop.set()
        for proc in (sender, broker):
            if proc is not None:
                proc.join(5.0)
                if proc.is_alive():
                    proc.kill()
                    proc.join(2.0)
    arr = np.array(lat[warmup:], dtype=float) / 1000.0
    if not arr.size:
        raise BusError("no frames came back through the local bus; is loopback TCP available?")
    return {
        "rate_hz": rate_hz,
        "frames": int(arr.size),
        "p50_us": float(np.percentile(arr, 50)),
        "p99_us": float(np.percentile(arr, 99)),
        "max_us": float(arr.max()),
    }
