"""The local bus's broker: relays every frame one client sends to every other, on 127.0.0.1 only (the rules:
:mod:`hil.bus.local`)."""

from __future__ import annotations

import os
import selectors
import socket
import struct
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from hil.bus.record import FLAG_ECHO, RECORD, check_host, notice, record_ok
from hil.errors import BusError

FLAGS_OFFSET = struct.calcsize("<dI")  #: byte of the flags in a record (after the timestamp and the ID)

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

HOUSEKEEPING_S = 0.01  # timers (stalls, incomplete records, accounting) are looked at this often

ACCEPT_BACKOFF_S = 0.1
"""After an accept that failed (out of file descriptors, say), the listener is not watched for this long: it stays
readable while the connection waits in the backlog, and watching it would spin the relay at full speed."""

_REFUSING_MAX = 64  # refused connections kept open for a moment so their notice arrives intact

_REFUSING_S = 1.0

_CLIENT_HISTORY = 64  # departed clients kept in stats["clients"]

_FLOODS_MAX = 100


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
    rate), ``accept_errors`` (accepts that failed, e.g. out of descriptors); ``floods``, a list of
    ``{"client", "at", "t_s", "frames_per_s", "seconds", "frames"}`` (one per episode: wall-clock start,
    seconds since the broker started, the rate the broker took from it over the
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
        host = check_host(host, allow_remote)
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
        self._accept_again: float | None = None  # the listener is unwatched until then (ACCEPT_BACKOFF_S)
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
            "accept_errors": 0,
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
        self.fifo = thread_fifo(BROKER_PRIORITY)
        try:
            while not self._stopping.is_set():
                if should_stop is not None and should_stop():
                    break
                timeout = poll_s
                if self._paused:  # wake up when a paused sender may be read again
                    timeout = min(timeout, max(0.0, min(c.paused_until or 0.0 for c in self._paused)
                                               - time.monotonic()))
                if self._accept_again is not None:  # ... or when the listener is to be watched again
                    timeout = min(timeout, max(0.0, self._accept_again - time.monotonic()))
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
                if self._accept_again is not None and now >= self._accept_again:
                    self._accept_again = None
                    self._sel.register(self._listener, selectors.EVENT_READ, None)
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
            except OSError:  # out of descriptors, say: the connection waits in the backlog; try again shortly
                self.stats["accept_errors"] += 1
                self._sel.unregister(self._listener)
                self._accept_again = time.monotonic() + ACCEPT_BACKOFF_S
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
            sock.send(notice(self.refusal_text()))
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
        data = recv_now(sock, 65536)  # whatever it sent is discarded, unread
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
        data = recv_now(client.sock, want)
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
        echo: bytearray | None = None  # the sender's own records it asked back (receive_own_messages)
        for off in range(0, whole, size):
            if not record_ok(memoryview(stamped)[off : off + size]):
                self.stats["bad_records"] += 1
                self._drop(client, "malformed record")
                return
            struct.pack_into("<d", stamped, off, stamp)
            if stamped[off + FLAGS_OFFSET] & FLAG_ECHO:
                if echo is None:
                    echo = bytearray()
                echo += stamped[off : off + size]
                stamped[off + FLAGS_OFFSET] &= ~FLAG_ECHO & 0xFF  # the others receive it as a frame of the bus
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
        if echo is not None:
            if len(client.outbuf) + len(echo) <= self.max_backlog:
                client.outbuf += echo  # after the others' copies: the sender hears its frame once it is on the bus
                self._flush(client)
            else:
                self.stats["frames_dropped"] += len(echo) // size
                client.info["frames_dropped"] += len(echo) // size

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


def recv_now(sock: socket.socket, n: int) -> bytes | None:
    """What a non-blocking socket has now (at most ``n`` bytes): None when nothing yet, ``b""`` when the peer
    closed or the socket failed."""
    try:
        return sock.recv(n)
    except (BlockingIOError, InterruptedError):
        return None
    except OSError:
        return b""

BROKER_PRIORITY = 10  #: SCHED_FIFO priority of the relaying thread (the nodes' loops use 10 as well)


def thread_fifo(priority: int) -> bool:
    """SCHED_FIFO for the calling thread where permitted; False (and nothing changed) otherwise."""
    if os.environ.get("HIL_NO_FIFO", "").strip() not in ("", "0") or not hasattr(os, "sched_setscheduler"):
        return False
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except (OSError, PermissionError):
        return False
    return True

