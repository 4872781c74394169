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

Wire record, little-endian, 80 bytes, the same in both directions, classic CAN and CAN FD alike::

    float64 timestamp   seconds since the epoch (the broker overwrites it with its receive time)
    uint32  arbitration_id
    uint8   flags       bit 0 extended ID, bit 1 remote frame, bit 2 error frame, bit 3 echo (the sender's own
                        frame coming back: receive_own_messages), bit 4 CAN FD, bit 5 BRS, bit 6 ESI (FD only);
                        bit 7 must be 0
    uint8   length      data bytes: 0..8 classic, 0..8, 12, 16, 20, 24, 32, 48, 64 CAN FD
    uint16  reserved    0
    64 bytes data       zero-padded beyond length

One size for every frame keeps the broker a relay of fixed records (it never parses a stream); 80 bytes
instead of 24 costs nothing measurable on loopback. ``receive_own_messages=True`` (python-can's option): the
sender marks its records with the echo bit and the broker sends each back to it, in bus order, stamped like
everyone else's copy; the bus returns it with ``is_rx=False``, as SocketCAN does.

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
import math
import os
import select
import socket
import threading
import time
from typing import Any

import can
import can.interfaces
import can.util

from hil.bus.broker import MAX_CLIENTS, MAX_RATE_FPS, STALL_TIMEOUT_S, Broker
from hil.bus.record import (
    FLAG_BRS,
    FLAG_ECHO,
    FLAG_ERROR,
    FLAG_ESI,
    FLAG_EXTENDED,
    FLAG_FD,
    FLAG_REMOTE,
    INTERFACE,
    NOTICE_FLAG,
    NOTICE_ID,
    RECORD,
    pack,
    parse_channel,
)
from hil.errors import ConfigError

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
    "parse_channel",
    "register",
]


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
    can.util.VALID_INTERFACES = valid
    can.VALID_INTERFACES = valid


# --------------------------------------------------------------------------------------------- broker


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
        # python-can's CAN FD convention: FD frames only on a bus opened with fd=True; no bit timing here
        self.fd = bool(kwargs.pop("fd", False))
        for option in ("bitrate", "data_bitrate"):
            kwargs.pop(option, None)
        self.receive_own_messages = bool(kwargs.pop("receive_own_messages", False))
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
            fd = bool(flags & FLAG_FD)
            return can.Message(
                timestamp=stamp,
                arbitration_id=arb,
                is_extended_id=bool(flags & FLAG_EXTENDED),
                is_remote_frame=bool(flags & FLAG_REMOTE),
                is_error_frame=bool(flags & FLAG_ERROR),
                is_fd=fd,
                bitrate_switch=fd and bool(flags & FLAG_BRS),
                error_state_indicator=fd and bool(flags & FLAG_ESI),
                dlc=dlc,
                data=data8[:dlc],
                channel=self.channel,
                is_rx=not flags & FLAG_ECHO,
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
                    pause = 0.002 if self._pending is not None else max(0.001, self._next_attempt - now)
                    if deadline is not None:
                        pause = min(pause, deadline - now)
                    time.sleep(max(0.0, pause))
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
        if msg.is_fd and not self.fd:
            raise can.CanOperationError("a CAN FD frame on a bus opened without fd=True; open it with fd=True "
                                        "(the CLI's --fd, implied by a DBC with FD frames)")
        record = pack(msg, msg.timestamp or time.time(), echo=self.receive_own_messages)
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


