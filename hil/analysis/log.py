"""A read candump log: :class:`Log` (time series per signal, decoded only when asked for), :func:`load_log`,
:func:`open_writer` (the rules the reader keeps: :mod:`hil.analysis.candump`)."""

from __future__ import annotations

import difflib
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import can
import numpy as np
from cantools.database.can import Database

from hil.analysis.logfile import (
    FLAG_ERROR,
    FLAG_FD,
    FLAG_REMOTE,
    Array,
    Frame,
    LazyFrames,
    Problem,
    RawLog,
    read_raw,
    select_rows,
)
from hil.errors import CodecError, LogError
from hil.wire import e2e
from hil.wire.codec import Codec, load_database

__all__ = ["Log", "load_log", "open_writer"]


class Log:
    """A decoded candump log of one channel. Build it with :func:`load_log`.

    Kept per frame in numpy arrays (file order); ``frames``, ``error_frames``, ``crc_failures``,
    ``undecodable`` and ``fd_frames`` are read-only lists whose :class:`Frame` items are built on access.
    """

    summary: Any  # set by the hil_stack fixture

    def __init__(self, path: Path, codec: Codec, read: RawLog, channel: str | None, channels: dict[str, int],
                 strict: bool) -> None:
        self.path = path
        self.codec = codec
        self.channel = channel
        """The channel read (None for a log without frames)."""
        self.channels = channels
        """Frames per channel in the whole file, including channels not read."""
        self.strict = strict
        n = len(read.ns)
        origin = int(read.ns.min()) if n else 0
        self.time_origin: float = origin / 1e9 if n else 0.0
        """Absolute timestamp (s) of the earliest frame; log times are relative to it."""
        self._t = ((read.ns - origin) / 1e9) if n else np.empty(0)
        self._fid, self._len, self._flags, self._line = read.fid, read.length, read.flags, read.line
        self._rows = np.ascontiguousarray(read.rows)
        self._bytes = self._rows.reshape(-1).data  # a memoryview of the rows' bytes
        self._fd_rows, self._fd_row_of = read.fd_rows, read.fd_row_of
        self._read_problems = list(read.problems)
        self.reordering = _reordering(self._t, read.line, channel or "")
        """None, or when frames go back in time: ``count`` (frames earlier than one before them),
        ``first_line``, ``worst_step_back_s``, ``channel``."""
        self._all: np.ndarray[Any, Any] | None = None
        self._classify()
        self._payload: dict[str, np.ndarray[Any, Any]] = {}
        self._signal: dict[tuple[str, str], Array] = {}
        self._times: dict[str, Array] = {}

    # --- classification: every frame is an error frame, unknown, undecodable or decoded ---------------

    def _classify(self) -> None:
        codec, fid, flags = self.codec, self._fid, self._flags
        is_err = (flags & FLAG_ERROR) != 0
        msg_of = np.full(len(fid), -1, dtype=np.int16)
        names = codec.message_names
        for k, name in enumerate(names):
            msg_of[(fid == codec.frame_id(name)) & ~is_err] = k
        known = msg_of >= 0
        self._error_ix = np.flatnonzero(is_err)
        self.unknown_ids: tuple[int, ...] = tuple(int(i) for i in np.unique(fid[~is_err & ~known]))
        """Sorted IDs of frames the DBC does not define (extended ones with :data:`CAN_EFF_FLAG` set)."""
        self._fd_ix = np.flatnonzero((flags & FLAG_FD) != 0)
        lengths = np.array([codec.database.get_message_by_name(n).length for n in names] or [0])
        fd_msg = np.array([codec.is_fd(n) for n in names] or [False])
        is_fd = (flags & FLAG_FD) != 0
        # a frame decodes when its format is the DBC's (CAN FD for an FD message, classic otherwise) and its
        # length is the message's; remote frames never do
        special = ((flags & FLAG_REMOTE) != 0) | (is_fd != fd_msg[np.maximum(msg_of, 0)])
        bad = known & (special | (self._len != lengths[np.maximum(msg_of, 0)]))
        self._bad_ix = np.flatnonzero(bad)
        bad_fid = fid[self._bad_ix].astype(np.int64)
        keys = (bad_fid << 16) | ((flags[self._bad_ix] & (FLAG_FD | FLAG_REMOTE)).astype(np.int64) << 8) | self._len[
            self._bad_ix]
        unique, codes = np.unique(keys, return_inverse=True)
        self._bad_code = codes.astype(np.int32).reshape(-1)
        self._bad_text = [self._reason(int(k) >> 16, (int(k) >> 8) & 0xFF, int(k) & 0xFF) for k in unique]
        good = known & ~bad
        self._index: dict[str, np.ndarray[Any, Any]] = {}
        crc_bad: list[np.ndarray[Any, Any]] = []
        self._crc_ok: dict[str, np.ndarray[Any, Any]] = {}  # per E2E message with a bad CRC: which frames pass
        for k, name in enumerate(names):
            ix = np.flatnonzero(good & (msg_of == k))
            self._index[name] = ix
            if codec.has_e2e(name) and len(ix):
                ok = _crc_ok(codec.frame_id(name), self._message_rows(name, ix))
                if not ok.all():
                    self._crc_ok[name] = ok
                    crc_bad.append(ix[~ok])
        self._crc_ix = np.sort(np.concatenate(crc_bad)) if crc_bad else np.empty(0, dtype=np.intp)

    def _message_rows(self, name: str, ix: np.ndarray[Any, Any]) -> np.ndarray[Any, Any]:
        """(n, length) payload bytes of the decodable frames ``ix`` of message ``name``."""
        length = self.codec.database.get_message_by_name(name).length
        if self.codec.is_fd(name):
            if self._fd_row_of is None or not len(ix):  # a log without FD frames: none of this message decodes
                return np.zeros((0, length), dtype=np.uint8)
            return self._fd_rows[self._fd_row_of[ix], :length]
        return self._rows[ix, :length]

    def _reason(self, frame_id: int, kind: int, length: int) -> str:
        name = self.codec.name_of(frame_id)
        fd = name is not None and self.codec.is_fd(name)
        if kind & FLAG_FD and not fd:
            return f"CAN FD frame; the DBC defines {name} as a classic CAN frame"
        if fd and not kind & FLAG_FD:
            return f"classic CAN frame; the DBC defines {name} as a CAN FD frame"
        if kind & FLAG_REMOTE:
            return "remote frame"
        try:
            self.codec.decode(frame_id, bytes(length))
        except CodecError as err:
            return str(err)
        return f"{name}: cannot decode {length} bytes"  # pragma: no cover - the lengths differ, decode raises

    # --- frames as objects, built on access --------------------------------------------------------

    def _frames_at(self, ix: np.ndarray[Any, Any]) -> list[Frame]:
        out = []
        data = self._bytes
        fd_of = self._fd_row_of
        for i, t, fid, fl, n, ln in zip(ix.tolist(), self._t[ix].tolist(), self._fid[ix].tolist(),
                                        self._flags[ix].tolist(), self._len[ix].tolist(),
                                        self._line[ix].tolist()):
            if fl & FLAG_REMOTE:
                payload = b""
            elif fl & FLAG_FD and fd_of is not None:
                payload = self._fd_rows[fd_of[i], :n].tobytes()
            else:
                payload = data[8 * i : 8 * i + n].tobytes()
            err = bool(fl & FLAG_ERROR)
            out.append(Frame(t, 0 if err else fid, payload, err, bool(fl & FLAG_REMOTE), bool(fl & FLAG_FD), ln))
        return out

    @property
    def frames(self) -> Sequence[Frame]:
        """Every frame of the channel read, in file order."""
        if self._all is None:
            self._all = np.arange(len(self._t))
        return LazyFrames(self._all, self._frames_at)

    @property
    def error_frames(self) -> Sequence[Frame]:
        """CAN error frames (the SocketCAN error flag in the logged ID, whatever their class)."""
        return LazyFrames(self._error_ix, self._frames_at)

    @property
    def crc_failures(self) -> Sequence[Frame]:
        """Frames whose E2E CRC does not verify; they are still decoded, as a bus analyser would."""
        return LazyFrames(self._crc_ix, self._frames_at)

    @property
    def fd_frames(self) -> Sequence[Frame]:
        """CAN FD frames; decoded where the DBC defines their message as CAN FD (e.g. dbc/brake_hil_fd.dbc),
        else among ``undecodable`` or ``unknown_ids``."""
        return LazyFrames(self._fd_ix, self._frames_at)

    @property
    def undecodable(self) -> Sequence[tuple[Frame, str]]:
        """Frames with a known ID that could not be decoded (wrong length, remote, FD), with the reason."""

        def make(jx: np.ndarray[Any, Any]) -> list[tuple[Frame, str]]:
            frames = self._frames_at(self._bad_ix[jx])
            return [(f, self._bad_text[c]) for f, c in zip(frames, self._bad_code[jx].tolist())]

        return LazyFrames(np.arange(len(self._bad_ix)), make)

    # --- state of the log ---------------------------------------------------------------------------

    def __repr__(self) -> str:
        return f"Log({str(self.path)!r}, {len(self._t)} frames, {self.duration:.3f} s)"

    @property
    def duration(self) -> float:
        """Seconds from the earliest to the latest frame (first to last, for a log in time order)."""
        return float(self._t.max()) if len(self._t) else 0.0

    @property
    def out_of_order(self) -> bool:
        """True when a frame is earlier than one before it (see ``reordering``)."""
        return self.reordering is not None

    @property
    def truncated(self) -> bool:
        """True when the last line was cut short (no newline at the end and unparsable)."""
        return any(p.kind == "truncated" for p in self._read_problems)

    @property
    def problems(self) -> list[Problem]:
        """Everything that keeps this log from being clean, in the order found: malformed and truncated
        lines, several channels, time out of order, FD frames, undecodable frames, CRC failures. Unknown IDs
        and error frames are bus facts, not log problems: see ``unknown_ids`` and ``error_frames``."""
        out = list(self._read_problems)
        r = self.reordering
        if r is not None:
            out.append(Problem("out_of_order", r["first_line"], order_text(self), r["count"]))
        first = self._line
        fd_names = {self.codec.frame_id(n) for n in self.codec.message_names if self.codec.is_fd(n)}
        foreign_fd = self._fd_ix[~np.isin(self._fid[self._fd_ix], list(fd_names))] if fd_names else self._fd_ix
        if len(foreign_fd):
            n = len(foreign_fd)
            out.append(Problem("fd", int(first[foreign_fd[0]]),
                               f"{self.path}:{int(first[foreign_fd[0]])}: {n} CAN FD frame(s) (first here) of "
                               "messages the DBC defines as classic CAN (or not at all), so they are not decoded", n))
        if len(self._bad_ix):
            n, i = len(self._bad_ix), int(self._bad_ix[0])
            out.append(Problem("undecodable", int(first[i]),
                               f"{self.path}:{int(first[i])}: {n} frame(s) with a DBC ID cannot be decoded "
                               f"(first here: {self._bad_text[self._bad_code[0]]})", n))
        if len(self._crc_ix):
            n, i = len(self._crc_ix), int(self._crc_ix[0])
            out.append(Problem("crc", int(first[i]),
                               f"{self.path}:{int(first[i])}: {n} frame(s) fail their E2E CRC (first here)", n))
        return out

    # --- signals ------------------------------------------------------------------------------------

    def _message(self, name: str) -> str:
        if name not in self._index:
            close = difflib.get_close_matches(name, list(self._index), n=1)
            hint = f"did you mean '{close[0]}'?" if close else f"known: {', '.join(self._index)}"
            raise LogError(f"{self.path}: the DBC has no message '{name}'; {hint}")
        return name

    def messages(self, name: str, *, checked: bool = False) -> Array:
        """Timestamps of every decoded frame of message ``name``, file order (empty if the log has none);
        ``checked``: only those whose E2E CRC passes (a receiver discards the others)."""
        name = self._message(name)
        t = self._times.get(name)
        if t is None:
            t = self._times[name] = self._t[self._index[name]]
        ok = self._crc_ok.get(name) if checked else None
        return t if ok is None else t[ok]

    def counts(self) -> dict[str, int]:
        """Number of decoded frames per DBC message, zero for messages absent from the log."""
        return {name: len(ix) for name, ix in self._index.items()}

    def locate(self, signal: str) -> tuple[str, str]:
        """(message, signal) for ``signal``, given bare (``WheelPressure1``) or qualified (``Msg.Signal``)."""
        codec = self.codec
        if "." in signal:
            message, _, bare = signal.partition(".")
            if bare not in codec.signal_names(self._message(message)):
                raise LogError(f"{self.path}: message '{message}' has no signal '{bare}'")
            return message, bare
        owners = [name for name in codec.message_names if signal in codec.signal_names(name)]
        if len(owners) == 1:
            return owners[0], signal
        if owners:
            raise LogError(
                f"{self.path}: signal '{signal}' is in several messages ({', '.join(owners)}); "
                f"qualify it, e.g. '{owners[0]}.{signal}'"
            )
        known = [s for name in codec.message_names for s in codec.signal_names(name)]
        close = difflib.get_close_matches(signal, known, n=1)
        hint = f"; did you mean '{close[0]}'?" if close else ""
        raise LogError(f"{self.path}: no signal '{signal}' in the DBC{hint}")

    def series(self, signal: str, *, checked: bool = False) -> tuple[Array, Array]:
        """(t, v) of ``signal`` in physical units, one sample per decoded frame of its message; ``checked``: only
        the frames whose E2E CRC passes (corrupt frames are decoded too, and their values are garbage)."""
        message, bare = self.locate(signal)
        values = self._signal.get((message, bare))
        if values is None:
            sig = self.codec.database.get_message_by_name(message).get_signal_by_name(bare)
            if self.codec.is_fd(message):
                rows = self._message_rows(message, self._index[message])
                values = self._signal[(message, bare)] = _decode_wide(rows, sig)
            else:
                payload = self._payload.get(message)
                if payload is None:
                    rows = self._rows[self._index[message]]
                    payload = self._payload[message] = np.ascontiguousarray(rows).view("<u8").reshape(-1)
                values = self._signal[(message, bare)] = _decode_signal(payload, sig)
        ok = self._crc_ok.get(message) if checked else None
        return (self.messages(message), values) if ok is None else (self.messages(message)[ok], values[ok])

    def unit(self, signal: str) -> str:
        """The DBC unit of ``signal`` ('' when it has none)."""
        message, bare = self.locate(signal)
        unit = self.codec.database.get_message_by_name(message).get_signal_by_name(bare).unit
        return unit or ""


def _decode_signal(payload: np.ndarray[Any, Any], sig: Any) -> Array:
    """One signal of every frame of a message, as :meth:`Codec.decode` computes it: ``raw * scale + offset``
    on the raw field (Intel byte order, which the codec requires), sign-extended for a signed one."""
    raw = (payload >> np.uint64(sig.start)) & np.uint64((1 << sig.length) - 1)
    if sig.is_signed:
        s = 1 << (sig.length - 1)
        raw = (raw.astype(np.int64) ^ s) - s
    return raw.astype(np.float64) * sig.scale + sig.offset


def _decode_wide(rows: np.ndarray[Any, Any], sig: Any) -> Array:
    """:func:`_decode_signal` for frames longer than 8 bytes: the 64-bit little-endian word that starts at the
    signal's first byte holds the whole field (fields are at most 57 bits wide in a byte-aligned word)."""
    first = sig.start // 8
    if sig.start % 8 + sig.length > 64:
        raise LogError(f"signal {sig.name} ({sig.length} bits at bit {sig.start}) is too wide to decode here")
    padded = np.zeros((len(rows), first + 8), dtype=np.uint8)
    width = min(rows.shape[1], first + 8)
    padded[:, :width] = rows[:, :width]
    word = np.ascontiguousarray(padded[:, first:first + 8]).view("<u8").reshape(-1)
    raw = (word >> np.uint64(sig.start % 8)) & np.uint64((1 << sig.length) - 1)
    if sig.is_signed:
        s = 1 << (sig.length - 1)
        raw = (raw.astype(np.int64) ^ s) - s
    return raw.astype(np.float64) * sig.scale + sig.offset


def _crc_table() -> np.ndarray[Any, Any]:
    # One step of the CRC register for each register ^ byte value, from hil.wire.e2e (the one source of the CRC).
    return np.array([e2e.crc_continue(i, b"\x00") for i in range(256)], dtype=np.uint8)


_TABLE: np.ndarray[Any, Any] | None = None


def _crc_ok(frame_id: int, rows: np.ndarray[Any, Any]) -> np.ndarray[Any, Any]:
    """:func:`hil.wire.e2e.crc_ok` for every row (one frame's payload, 8 or a CAN FD length) at once."""
    global _TABLE
    if _TABLE is None:
        _TABLE = _crc_table()
    reg = np.full(len(rows), e2e.data_id_register(frame_id), dtype=np.uint8)
    last = rows.shape[1] - 1
    for k in range(last):
        reg = _TABLE[reg ^ rows[:, k]]
    ok: np.ndarray[Any, Any] = reg == rows[:, last]
    return ok


def _reordering(t: Array, line: np.ndarray[Any, Any], channel: str) -> dict[str, Any] | None:
    if len(t) < 2:
        return None
    latest = np.maximum.accumulate(t)
    back = latest[:-1] - t[1:]  # > 0: this frame is earlier than a frame before it
    behind = back > 0
    if not behind.any():
        return None
    first = int(np.argmax(behind)) + 1
    return {"count": int(behind.sum()), "first_line": int(line[first]),
            "worst_step_back_s": float(back.max()), "channel": channel}


def order_text(log: Log) -> str:
    r = log.reordering
    assert r is not None
    return (
        f"{log.path}:{r['first_line']}: out of time order: {r['count']} frame(s) on {r['channel']} are earlier "
        f"than a frame before them (first on this line, worst step back {r['worst_step_back_s'] * 1e3:.3f} ms)"
    )


def require_time_order(log: Log, what: str) -> None:
    """Refuse a time-based measurement on a log out of time order: its gaps, holds and crossings would lie."""
    if log.reordering is not None:
        raise LogError(
            f"{order_text(log)}; {what} needs frames in time order. Find out why (a merged or edited log, a "
            "recorder fed from two sources?) and record it again, or sort it knowingly: "
            "sort -s -n -k1.2 FILE > sorted.log"
        )


def assert_time_order(log: Log, what: str) -> None:
    try:
        require_time_order(log, what)
    except LogError as err:
        raise AssertionError(f"{what}: cannot judge: {err}") from err


# --- reading -------------------------------------------------------------------------------------------


def load_log(
    path: str | os.PathLike[str],
    dbc: str | os.PathLike[str] | Database | Codec | None = None,
    *,
    channel: str | None = None,
    strict: bool = True,
) -> Log:
    """Read and decode a ``candump -L`` log.

    ``dbc`` is a DBC path, a cantools Database, a :class:`~hil.wire.codec.Codec`, or None for the packaged DBC.
    ``channel`` picks the channel to read; None (the default) requires the log to hold exactly one.
    ``strict=True`` raises :class:`LogError` naming the file and line at the first malformed line;
    ``strict=False`` records each in ``Log.problems`` and reads on, and with several channels and no
    ``channel`` reads the first one's frames and records a ``channels`` problem (what ``hil check-log`` does).
    Either way an unreadable file (absent, not a regular file, not text, no line a frame, a runaway line)
    raises :class:`LogError`, and a cut-short last line is a ``truncated`` problem, not an error.
    """
    source = Path(path)
    codec = codec_of(dbc)
    read = read_raw(source, strict, channel)
    channels = dict(zip(read.channels, read.counts))
    if channel is not None:
        if channel not in read.channels:
            seen = ", ".join(read.channels) or "none"
            raise LogError(f"{source}: no frames on channel {channel!r}; the log has: {seen}")
        return Log(source, codec, read, channel, channels, strict)
    if len(channels) > 1:
        listing = ", ".join(f"{name} ({n} frames)" for name, n in channels.items())
        first = read.channels[int(read.chan[0])]
        text = (f"{source}: frames on {len(channels)} channels: {listing}; a log is judged one channel at a "
                f"time: pick one with load_log(..., channel={first!r})")
        if strict:
            raise LogError(text)
        keep = read.chan == read.chan[0]
        read = select_rows(read, keep)
        read.problems.append(Problem("channels", None, f"{text}; only {first} was read", len(channels)))
        return Log(source, codec, read, first, channels, strict)
    return Log(source, codec, read, next(iter(channels), None), channels, strict)


def codec_of(dbc: str | os.PathLike[str] | Database | Codec | None) -> Codec:
    if isinstance(dbc, Codec):
        return dbc
    if isinstance(dbc, Database):
        return Codec(dbc)
    return Codec(load_database(dbc))


def open_writer(
    path: str | os.PathLike[str], channel: str = "vcan0", append: bool = False
) -> can.CanutilsLogWriter:
    """python-can's ``candump -L`` writer on ``path``; use it as a context manager or call ``stop()``.

    Feed it ``can.Message`` objects (``writer.on_message_received(msg)``) or hand it to a ``can.Notifier``.
    """
    try:
        return can.CanutilsLogWriter(Path(path), channel=channel, append=append)
    except OSError as err:
        raise LogError(f"{path}: cannot write the log ({err.strerror or err}); check the directory") from err


# --- helpers for the assertions ---------------------------------------------------------------------


# --- cycle time --------------------------------------------------------------------------------------


# --- signal values -----------------------------------------------------------------------------------


# --- latency -----------------------------------------------------------------------------------------


# --- bus hygiene -------------------------------------------------------------------------------------


