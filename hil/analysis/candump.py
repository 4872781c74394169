"""Assertions on candump logs: what a HIL test checks after (or instead of) a run.

A log in ``candump -L`` format (what ``candump -L can0``, python-can's ``CanutilsLogWriter`` and
:func:`open_writer` produce) is read by this module's own strict line parser and decoded through the
project's one codec (:mod:`hil.wire.codec`). The result, a :class:`Log`, gives time series per signal; the
``assert_*`` functions raise ``AssertionError`` with an account a person can act on: what was expected,
what was seen, where and when.

Why not python-can's ``CanutilsLogReader``: it cuts the first and last character off the timestamp field
whether or not they are parentheses (``1797425954.0`` is read as 797425954.0), accepts any line shape that
happens to split, has no bound on a line's length, merges channels, and builds one ``can.Message`` per frame
(about 800 bytes each: a 1e6-line log took 14 s and 820 MB). The format is small and fixed, so this module
parses it exactly, one line at a time, into compact numpy arrays (a few dozen bytes per frame), and decodes a
message's signals only when they are asked for, vectorised, bit-exact with :meth:`hil.wire.codec.Codec.decode`.

The line format (can-utils ``lib.c``; python-can's writer adds `` R``/`` T``, the direction)::

    (1700000000.123456) vcan0 123#DEADBEEF        classic frame, 11-bit ID (3 hex digits), 0..8 bytes
    (1700000000.123456) vcan0 1234ABCD#00         29-bit ID (8 hex digits)
    (1700000000.123456) vcan0 123#R               remote frame (``R`` and an optional DLC digit)
    (1700000000.123456) vcan0 20000004#0004...    error frame: CAN_ERR_FLAG (0x20000000) in the ID
    (1700000000.123456) vcan0 123##1DEADBEEF      CAN FD frame: ``##``, one flags digit, 0..64 bytes

What the reader guarantees, so a run never lies:

* every line either becomes a frame or a :class:`Problem` naming its line; with ``strict=True`` (the
  default) the first malformed line raises :class:`LogError`, with ``strict=False`` (``hil check-log``)
  each is recorded and reading goes on. A last line cut short (no newline at the end of the file, as when
  the disk filled up or the recorder was killed) is a ``truncated`` problem in either mode, and the frames
  before it are kept;
* time runs forward per channel: frames earlier than one before them are counted (``Log.reordering``:
  count, first line, worst step back); the log keeps file order, ``Log.out_of_order`` is set, and every
  time-based measurement and assertion refuses such a log naming the problem;
* one channel: a log with frames on several raises :class:`LogError` naming them unless ``channel=``
  picks one;
* CAN FD frames are recognised (``Frame.is_fd``, ``Log.fd_frames``) and never decoded against the classic
  DBC;
* bounded input: only regular files are read (a FIFO or ``/dev/zero`` is refused before the first byte), a
  line longer than :data:`MAX_LINE` characters is malformed, and one that runs on for 64 KiB without a
  newline ends the read with one :class:`LogError`.

Times are seconds relative to the earliest frame of the log (the first one, for a log in time order);
``Log.time_origin`` keeps that absolute timestamp. Timestamps are parsed as integers (nanoseconds), so
relative times are exact to float64 rounding; ``time_origin`` itself is a float64 epoch (about 0.24 us).
"""

from __future__ import annotations

import binascii
import difflib
import math
import os
import re
import stat
from array import array
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, NamedTuple, overload

import can
import numpy as np
from cantools.database.can import Database

from hil.errors import CodecError, LogError
from hil.wire import e2e
from hil.wire.codec import Codec, load_database

__all__ = [
    "CAN_EFF_FLAG",
    "MAX_LINE",
    "Assertions",
    "Frame",
    "Log",
    "Problem",
    "assert_cycle_time",
    "assert_latency",
    "assert_no_error_frames",
    "assert_no_unknown_ids",
    "assert_signal_in_band",
    "assert_tracking_rmse",
    "command_to_response_latency",
    "cycle_stats",
    "load_log",
    "open_writer",
    "tracking_rmse",
]

CAN_EFF_FLAG = 0x80000000
"""Set on ``Frame.id`` of an extended (29-bit) frame, as SocketCAN does, so it never aliases an 11-bit ID."""
_CAN_ERR_FLAG = 0x20000000

MAX_LINE = 256
"""Longest ``candump -L`` line accepted, in characters without the newline. The longest real line, an FD
frame of 64 bytes with a 29-bit ID and a 64-character channel name, is about 230."""
_RUNAWAY = 64 * 1024  # a line this long without a newline: not a candump log at all; stop reading
_CHUNK = 1 << 20
_MAX_LISTED = 100  # malformed lines listed one by one; the rest are counted
_GIVE_UP = 100  # this many malformed lines before the first good one: not a candump log

_ERROR, _REMOTE, _FD, _EXTENDED, _BRS, _ESI = 1, 2, 4, 8, 16, 32
_FD_LENGTHS = frozenset((*range(9), 12, 16, 20, 24, 32, 48, 64))
_FRAC_SCALE = tuple(10 ** (9 - k) for k in range(10))  # nanoseconds per unit of a k-digit fraction
_PAD = tuple(bytes(8 - k) for k in range(9))
_ZERO8 = bytes(8)

# The happy path, exactly: anything this does not match is diagnosed by _diagnose (slow, rare).
_LINE = re.compile(
    rb"[ \t]*\(([0-9]{1,12})(?:\.([0-9]{1,9}))?\)[ \t]+([!-~]{1,64})[ \t]+"
    rb"([0-9A-Fa-f]{3}|[0-9A-Fa-f]{8})#"
    rb"(?:((?:[0-9A-Fa-f]{2}){0,8})|#([0-9A-Fa-f])((?:[0-9A-Fa-f]{2}){0,64})|([Rr][0-8]?))"
    rb"(?:[ \t]+[RTrt])?[ \t]*\r?"
)
_EXPECTED = "expected '(<seconds>) <channel> <hex id>#<hex data>'"

Array = np.ndarray[Any, np.dtype[np.float64]]


class Frame(NamedTuple):
    """One logged frame; ``t`` in seconds from the earliest frame of the log; ``line`` its line in the file.

    ``id`` is the arbitration ID (:data:`CAN_EFF_FLAG` set for a 29-bit one; 0 for an error frame).
    """

    t: float
    id: int
    data: bytes
    is_error: bool
    is_remote: bool = False
    is_fd: bool = False
    line: int = 0


@dataclass(frozen=True)
class Problem:
    """Something wrong with a log: ``kind`` is one of ``malformed``, ``truncated``, ``out_of_order``,
    ``channels``, ``fd``, ``undecodable``, ``crc``; ``line`` the (first) line concerned; ``count`` how many
    lines or frames it stands for."""

    kind: str
    line: int | None
    message: str
    count: int = 1

    def as_dict(self) -> dict[str, object]:
        return {"kind": self.kind, "line": self.line, "count": self.count, "message": self.message}


class _Lazy(Sequence[Any]):
    """A read-only list whose items are built on access from index arrays, never all kept at once."""

    def __init__(self, index: np.ndarray[Any, Any], make: Callable[[np.ndarray[Any, Any]], list[Any]]) -> None:
        self._index = index
        self._make = make

    def __len__(self) -> int:
        return len(self._index)

    @overload
    def __getitem__(self, i: int) -> Any: ...
    @overload
    def __getitem__(self, i: slice) -> list[Any]: ...
    def __getitem__(self, i: int | slice) -> Any:
        if isinstance(i, slice):
            return self._make(self._index[i])
        n = len(self._index)
        if not -n <= i < n:
            raise IndexError("index out of range")
        return self._make(self._index[i : i + 1 if i != -1 else None])[0]

    def __iter__(self) -> Iterator[Any]:
        for a in range(0, len(self._index), 8192):
            yield from self._make(self._index[a : a + 8192])

    def __eq__(self, other: object) -> bool:
        if isinstance(other, (list, tuple, _Lazy)):
            return len(self) == len(other) and list(self) == list(other)
        return NotImplemented

    __hash__ = None  # type: ignore[assignment]

    def __repr__(self) -> str:
        head = ", ".join(repr(x) for x in self[:3])
        return f"[{head}{', ...' if len(self) > 3 else ''}] ({len(self)} items)"


class _Read(NamedTuple):
    ns: np.ndarray[Any, Any]  # int64 absolute timestamps, nanoseconds
    fid: np.ndarray[Any, Any]  # uint32: ID | CAN_EFF_FLAG for 29-bit; the logged ID (ERR flag set) for errors
    length: np.ndarray[Any, Any]  # uint8: data bytes (the DLC of a remote frame)
    flags: np.ndarray[Any, Any]  # uint8: _ERROR | _REMOTE | _FD | _EXTENDED | _BRS | _ESI
    chan: np.ndarray[Any, Any]  # uint16: index into channels
    line: np.ndarray[Any, Any]  # uint32: line number in the file
    rows: np.ndarray[Any, Any]  # (n, 8) uint8: classic payload, zero-padded (zeros for FD and remote)
    fd_rows: np.ndarray[Any, Any]  # (m, 64) uint8: FD payloads, zero-padded
    fd_row_of: np.ndarray[Any, Any] | None  # int32 per frame: its row in fd_rows, -1; None without FD frames
    channels: list[str]  # every channel seen, in order of appearance
    counts: list[int]  # frames per channel, including those of channels not kept
    problems: list[Problem]


class Log:
    """A decoded candump log of one channel. Build it with :func:`load_log`.

    Kept per frame in numpy arrays (file order); ``frames``, ``error_frames``, ``crc_failures``,
    ``undecodable`` and ``fd_frames`` are read-only lists whose :class:`Frame` items are built on access.
    """

    summary: Any  # set by the hil_stack fixture

    def __init__(self, path: Path, codec: Codec, read: _Read, channel: str | None, channels: dict[str, int],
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
        self._bytes = memoryview(self._rows.reshape(-1))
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
        is_err = (flags & _ERROR) != 0
        msg_of = np.full(len(fid), -1, dtype=np.int16)
        names = codec.message_names
        for k, name in enumerate(names):
            msg_of[(fid == codec.frame_id(name)) & ~is_err] = k
        known = msg_of >= 0
        self._error_ix = np.flatnonzero(is_err)
        self.unknown_ids: tuple[int, ...] = tuple(int(i) for i in np.unique(fid[~is_err & ~known]))
        """Sorted IDs of frames the DBC does not define (extended ones with :data:`CAN_EFF_FLAG` set)."""
        self._fd_ix = np.flatnonzero((flags & _FD) != 0)
        lengths = np.array([codec.database.get_message_by_name(n).length for n in names] or [0])
        special = (flags & (_FD | _REMOTE)) != 0
        bad = known & (special | (self._len != lengths[np.maximum(msg_of, 0)]))
        self._bad_ix = np.flatnonzero(bad)
        bad_fid = fid[self._bad_ix].astype(np.int64)
        keys = (bad_fid << 16) | ((flags[self._bad_ix] & (_FD | _REMOTE)).astype(np.int64) << 8) | self._len[
            self._bad_ix]
        unique, codes = np.unique(keys, return_inverse=True)
        self._bad_code = codes.astype(np.int32).reshape(-1)
        self._bad_text = [self._reason(int(k) >> 16, (int(k) >> 8) & 0xFF, int(k) & 0xFF) for k in unique]
        good = known & ~bad
        self._index: dict[str, np.ndarray[Any, Any]] = {}
        crc_bad: list[np.ndarray[Any, Any]] = []
        for k, name in enumerate(names):
            ix = np.flatnonzero(good & (msg_of == k))
            self._index[name] = ix
            if codec.has_e2e(name) and len(ix):
                crc_bad.append(ix[~_crc_ok(codec.frame_id(name), self._rows[ix])])
        self._crc_ix = np.sort(np.concatenate(crc_bad)) if crc_bad else np.empty(0, dtype=np.intp)

    def _reason(self, frame_id: int, kind: int, length: int) -> str:
        name = self.codec.name_of(frame_id)
        if kind & _FD:
            return f"CAN FD frame; the DBC defines {name} as a classic CAN frame"
        if kind & _REMOTE:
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
            if fl & _REMOTE:
                payload = b""
            elif fl & _FD and fd_of is not None:
                payload = self._fd_rows[fd_of[i], :n].tobytes()
            else:
                payload = data[8 * i : 8 * i + n].tobytes()
            err = bool(fl & _ERROR)
            out.append(Frame(t, 0 if err else fid, payload, err, bool(fl & _REMOTE), bool(fl & _FD), ln))
        return out

    @property
    def frames(self) -> Sequence[Frame]:
        """Every frame of the channel read, in file order."""
        if self._all is None:
            self._all = np.arange(len(self._t))
        return _Lazy(self._all, self._frames_at)

    @property
    def error_frames(self) -> Sequence[Frame]:
        """CAN error frames (the SocketCAN error flag in the logged ID, whatever their class)."""
        return _Lazy(self._error_ix, self._frames_at)

    @property
    def crc_failures(self) -> Sequence[Frame]:
        """Frames whose E2E CRC does not verify; they are still decoded, as a bus analyser would."""
        return _Lazy(self._crc_ix, self._frames_at)

    @property
    def fd_frames(self) -> Sequence[Frame]:
        """CAN FD frames; never decoded (the DBC is classic CAN): among ``undecodable`` or ``unknown_ids``."""
        return _Lazy(self._fd_ix, self._frames_at)

    @property
    def undecodable(self) -> Sequence[tuple[Frame, str]]:
        """Frames with a known ID that could not be decoded (wrong length, remote, FD), with the reason."""

        def make(jx: np.ndarray[Any, Any]) -> list[tuple[Frame, str]]:
            frames = self._frames_at(self._bad_ix[jx])
            return [(f, self._bad_text[c]) for f, c in zip(frames, self._bad_code[jx].tolist())]

        return _Lazy(np.arange(len(self._bad_ix)), make)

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
            out.append(Problem("out_of_order", r["first_line"], _order_text(self), r["count"]))
        first = self._line
        if len(self._fd_ix):
            n = len(self._fd_ix)
            out.append(Problem("fd", int(first[self._fd_ix[0]]),
                               f"{self.path}:{int(first[self._fd_ix[0]])}: {n} CAN FD frame(s) (first here); "
                               "the DBC is classic CAN, so they are not decoded", n))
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

    def messages(self, name: str) -> Array:
        """Timestamps of every decoded frame of message ``name``, file order (empty if the log has none)."""
        name = self._message(name)
        t = self._times.get(name)
        if t is None:
            t = self._times[name] = self._t[self._index[name]]
        return t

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

    def series(self, signal: str) -> tuple[Array, Array]:
        """(t, v) of ``signal`` in physical units, one sample per decoded frame of its message."""
        message, bare = self.locate(signal)
        values = self._signal.get((message, bare))
        if values is None:
            payload = self._payload.get(message)
            if payload is None:
                rows = self._rows[self._index[message]]
                payload = self._payload[message] = np.ascontiguousarray(rows).view("<u8").reshape(-1)
            sig = self.codec.database.get_message_by_name(message).get_signal_by_name(bare)
            values = self._signal[(message, bare)] = _decode_signal(payload, sig)
        return self.messages(message), values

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


def _crc_table() -> np.ndarray[Any, Any]:
    # One step of the CRC register for each register ^ byte value, from hil.wire.e2e (the one source of the CRC).
    return np.array([e2e.crc_continue(i, b"\x00") for i in range(256)], dtype=np.uint8)


_TABLE: np.ndarray[Any, Any] | None = None


def _crc_ok(frame_id: int, rows: np.ndarray[Any, Any]) -> np.ndarray[Any, Any]:
    """:func:`hil.wire.e2e.crc_ok` for every 8-byte row at once."""
    global _TABLE
    if _TABLE is None:
        _TABLE = _crc_table()
    reg = np.full(len(rows), e2e.data_id_register(frame_id), dtype=np.uint8)
    for k in range(e2e.CRC_BYTE):
        reg = _TABLE[reg ^ rows[:, k]]
    ok: np.ndarray[Any, Any] = reg == rows[:, e2e.CRC_BYTE]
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


def _order_text(log: Log) -> str:
    r = log.reordering
    assert r is not None
    return (
        f"{log.path}:{r['first_line']}: out of time order: {r['count']} frame(s) on {r['channel']} are earlier "
        f"than a frame before them (first on this line, worst step back {r['worst_step_back_s'] * 1e3:.3f} ms)"
    )


def _require_time_order(log: Log, what: str) -> None:
    """Refuse a time-based measurement on a log out of time order: its gaps, holds and crossings would lie."""
    if log.reordering is not None:
        raise LogError(
            f"{_order_text(log)}; {what} needs frames in time order. Find out why (a merged or edited log, a "
            "recorder fed from two sources?) and record it again, or sort it knowingly: "
            "sort -s -n -k1.2 FILE > sorted.log"
        )


def _assert_time_order(log: Log, what: str) -> None:
    try:
        _require_time_order(log, what)
    except LogError as err:
        raise AssertionError(f"{what}: cannot judge: {err}") from err


# --- reading -------------------------------------------------------------------------------------------


def _diagnose(text: bytes) -> tuple[str, str]:
    """(kind, reason) for a line the fast pattern refused: why it is not a ``candump -L`` line."""
    if not text.isascii():
        return "ascii", "not ASCII text; is this a candump -L log?"
    line = text.decode("ascii").strip()
    if any(c < " " and c not in "\t\r" for c in line):
        return "generic", "control characters in the line; is this a candump -L log?"
    if len(text) > MAX_LINE:
        return "generic", f"{len(text)} characters long; a candump -L line has at most {MAX_LINE}"
    parts = line.split()
    if len(parts) not in (3, 4):
        return "generic", f"{len(parts)} field(s) where a frame line has 3 (and an optional R or T)"
    stamp, channel, frame = parts[:3]
    if not (stamp.startswith("(") and stamp.endswith(")")):
        return "generic", f"the timestamp {stamp[:24]!r} is not in parentheses"
    if not re.fullmatch(r"[0-9]{1,12}(\.[0-9]{1,9})?", stamp[1:-1]):
        return "generic", f"timestamp {stamp[:24]!r} is not <seconds>.<up to 9 digits>"
    if len(channel) > 64 or not re.fullmatch(r"[!-~]+", channel):
        return "generic", "the channel name is not 1..64 printable characters"
    if len(parts) == 4 and parts[3] not in ("R", "T", "r", "t"):
        return "generic", f"unexpected 4th field {parts[3][:12]!r}; only R or T (direction) may follow"
    ident, sep, data = frame.partition("#")
    if not sep:
        return "generic", "no '#' between the ID and the data"
    if len(ident) not in (3, 8) or not re.fullmatch(r"[0-9A-Fa-f]+", ident):
        return "generic", f"ID {ident[:12]!r} is neither 3 hex digits (11-bit) nor 8 (29-bit)"
    if len(ident) == 3 and int(ident, 16) > 0x7FF:
        return "generic", f"11-bit ID {ident} is above 7FF"
    value = int(ident, 16)
    if len(ident) == 8 and value > 0x1FFFFFFF and not value & _CAN_ERR_FLAG:
        return "generic", f"29-bit ID {ident} is above 1FFFFFFF"
    if data.startswith("#"):
        body = data[2:]
        if len(data) < 2 or not re.fullmatch(r"[0-9A-Fa-f]", data[1]):
            return "generic", "CAN FD frame without its flags digit after '##'"
        kind = "CAN FD frame"
        limit = 64
    elif data[:1] in ("R", "r"):
        return "generic", f"remote frame {data[:8]!r}: 'R' may be followed by one DLC digit 0..8 only"
    else:
        body, kind, limit = data, "classic CAN frame", 8
    if not re.fullmatch(r"[0-9A-Fa-f]*", body):
        return "generic", f"data {body[:20]!r} is not hex digits"
    if len(body) % 2:
        return "odd", "data field has an odd number of hex digits; each byte needs two"
    if len(body) // 2 > limit or (limit == 64 and len(body) // 2 not in _FD_LENGTHS):
        allowed = "at most 8 are possible" if limit == 8 else "FD lengths are 0..8, 12, 16, 20, 24, 32, 48, 64"
        return "length", f"{kind} with {len(body) // 2} data bytes; {allowed}"
    return "generic", "not a candump -L frame"  # pragma: no cover - the fast pattern takes every other line


def _malformed(source: Path, number: int, text: bytes) -> str:
    kind, reason = _diagnose(text)
    where = f"{source}:{number}"
    if kind in ("odd", "length", "ascii"):
        return f"{where}: {reason}"
    shown = text.decode("ascii", "replace").strip()[:60]
    return f"{where}: malformed candump -L line {shown!r} ({reason}); {_EXPECTED}"


def _open_regular(source: Path) -> int:
    """A read-only descriptor of ``source``, refused unless it is a regular file (checked before reading:
    O_NONBLOCK keeps a FIFO from blocking the open)."""
    try:
        fd = os.open(source, os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0))
    except OSError as err:
        raise LogError(f"{source}: cannot open the log ({err.strerror or err}); check the path") from err
    mode = os.fstat(fd).st_mode
    if not stat.S_ISREG(mode):
        os.close(fd)
        if stat.S_ISDIR(mode):
            raise LogError(f"{source}: cannot open the log (it is a directory); check the path")
        what = ("a FIFO" if stat.S_ISFIFO(mode) else "a character device" if stat.S_ISCHR(mode)
                else "a socket" if stat.S_ISSOCK(mode) else "a block device" if stat.S_ISBLK(mode) else "special")
        raise LogError(
            f"{source}: cannot read the log: it is {what}, not a regular file, so it may never end; "
            "record to a file (candump -L can0 > run.log) and check that"
        )
    os.set_blocking(fd, True)
    return fd


def _read(source: Path, strict: bool, want: str | None) -> _Read:
    """Stream ``source`` line by line into compact arrays; see the module docstring for the rules."""
    fd = _open_regular(source)
    ns, fid, length, flags = array("q"), array("I"), array("B"), array("B")
    chan, lines = array("H"), array("I")
    rows, fd_rows, fd_at = bytearray(), bytearray(), array("q")
    channels: dict[bytes, int] = {}
    per_channel: list[int] = []
    want_b = want.encode("ascii", "replace") if want is not None else None
    problems: list[Problem] = []
    malformed = 0
    number = 0

    def bad(text: bytes, at: int) -> None:
        nonlocal malformed
        message = _malformed(source, at, text)
        if strict:
            raise LogError(message)
        malformed += 1
        if malformed <= _MAX_LISTED:
            problems.append(Problem("malformed", at, message))
        if malformed >= _GIVE_UP and not ns:
            raise LogError(f"{problems[0].message}; the first {malformed} lines are all malformed: "
                           "is this a candump -L log?")

    def consume(parts: list[bytes], at: int) -> list[tuple[bytes, int]]:
        """Parse lines into the arrays (the hot loop, kept in one frame); returns the lines that are not
        frames, with their numbers, for the caller to report."""
        match, unhex, frac_scale, pad, zero8 = _LINE.fullmatch, binascii.a2b_hex, _FRAC_SCALE, _PAD, _ZERO8
        ns_add, fid_add, len_add, flag_add, chan_add, line_add = (
            ns.append, fid.append, length.append, flags.append, chan.append, lines.append)
        rows_add = rows.extend
        refused = []
        for text in parts:
            at += 1
            m = match(text) if len(text) <= MAX_LINE else None
            if m is None:
                if text.strip():
                    refused.append((text, at))
                continue
            sec, frac, name, ident, data, fd_flags, fd_data, remote = m.groups()
            raw_id = int(ident, 16)
            fl = 0
            if len(ident) == 8:
                if raw_id & _CAN_ERR_FLAG:
                    fl = _ERROR
                elif raw_id > 0x1FFFFFFF:
                    refused.append((text, at))
                    continue
                else:
                    fl = _EXTENDED
                    raw_id |= CAN_EFF_FLAG
            elif raw_id > 0x7FF:
                refused.append((text, at))
                continue
            if fd_data is not None and len(fd_data) // 2 not in _FD_LENGTHS:
                refused.append((text, at))
                continue
            ci = channels.get(name)
            if ci is None:
                ci = channels[name] = len(channels)
                per_channel.append(0)
            per_channel[ci] += 1
            if want_b is not None and name != want_b:
                continue
            if data is not None:
                payload = unhex(data)
                n = len(payload)
                rows_add(payload)
                rows_add(pad[n])
            elif remote is not None:
                fl |= _REMOTE
                n = int(remote[1:]) if len(remote) > 1 else 0
                rows_add(zero8)
            else:
                payload = unhex(fd_data)
                n = len(payload)
                bits = int(fd_flags, 16)
                fl |= _FD | (_BRS if bits & 1 else 0) | (_ESI if bits & 2 else 0)
                rows_add(zero8)
                fd_at.append(len(ns))
                fd_rows.extend(payload)
                fd_rows.extend(bytes(64 - n))
            ns_add(int(sec) * 1_000_000_000 + (int(frac) * frac_scale[len(frac)] if frac else 0))
            fid_add(raw_id)
            len_add(n)
            flag_add(fl)
            chan_add(ci)
            line_add(at)
        return refused

    tail = b""
    try:
        while True:
            try:
                chunk = os.read(fd, _CHUNK)
            except OSError as err:
                raise LogError(f"{source}: cannot read the log ({err.strerror or err})") from err
            if not chunk:
                break
            parts = (tail + chunk).split(b"\n")
            tail = parts.pop()
            for text, at in consume(parts, number):
                bad(text, at)
            number += len(parts)
            if len(tail) > _RUNAWAY:
                raise LogError(
                    f"{source}:{number + 1}: a line runs on for more than {_RUNAWAY} bytes without a newline; "
                    f"a candump -L line has at most {MAX_LINE} characters: is this a candump -L log?"
                )
    finally:
        os.close(fd)
    if tail.strip():
        number += 1
        if consume([tail], number - 1):
            shown = tail.decode("ascii", "replace").strip()[:60]
            problems.append(Problem(
                "truncated", number,
                f"{source}:{number}: the last line is cut short ({shown!r}, no newline at the end of the file): "
                "the recorder stopped mid-write (disk full? killed?); the lines before it are read",
            ))
    if malformed > _MAX_LISTED:
        problems.append(Problem("malformed", None, f"{source}: {malformed - _MAX_LISTED} more malformed "
                                "line(s) not listed", malformed - _MAX_LISTED))
    if not ns and problems and problems[0].kind == "malformed":
        raise LogError(f"{problems[0].message}; no line of the file is a frame")
    fd_row_of = None
    if fd_at:
        fd_row_of = np.full(len(ns), -1, dtype=np.int32)
        fd_row_of[np.frombuffer(fd_at, dtype=np.int64)] = np.arange(len(fd_at), dtype=np.int32)
    return _Read(
        ns=np.frombuffer(ns, dtype=np.int64), fid=np.frombuffer(fid, dtype=np.uint32),
        length=np.frombuffer(length, dtype=np.uint8), flags=np.frombuffer(flags, dtype=np.uint8),
        chan=np.frombuffer(chan, dtype=np.uint16), line=np.frombuffer(lines, dtype=np.uint32),
        rows=np.frombuffer(rows, dtype=np.uint8).reshape(-1, 8),
        fd_rows=np.frombuffer(fd_rows, dtype=np.uint8).reshape(-1, 64), fd_row_of=fd_row_of,
        channels=[c.decode("ascii") for c in channels], counts=per_channel, problems=problems,
    )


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
    codec = _codec(dbc)
    read = _read(source, strict, channel)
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
        read = _select(read, keep)
        read.problems.append(Problem("channels", None, f"{text}; only {first} was read", len(channels)))
        return Log(source, codec, read, first, channels, strict)
    return Log(source, codec, read, next(iter(channels), None), channels, strict)


def _select(read: _Read, keep: np.ndarray[Any, Any]) -> _Read:
    return read._replace(
        ns=read.ns[keep], fid=read.fid[keep], length=read.length[keep], flags=read.flags[keep],
        chan=read.chan[keep], line=read.line[keep], rows=read.rows[keep],
        fd_row_of=None if read.fd_row_of is None else read.fd_row_of[keep],
    )


def _codec(dbc: str | os.PathLike[str] | Database | Codec | None) -> Codec:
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


def _window(t: Array, t0: float | None, t1: float | None) -> np.ndarray[Any, np.dtype[np.bool_]]:
    mask = np.ones(t.shape, dtype=bool)
    if t0 is not None:
        mask &= t >= t0
    if t1 is not None:
        mask &= t <= t1
    return mask


def _span(t0: float | None, t1: float | None) -> str:
    if t0 is None and t1 is None:
        return "in the whole log"
    lo = "start" if t0 is None else f"t={t0:.4f} s"
    hi = "end" if t1 is None else f"t={t1:.4f} s"
    return f"between {lo} and {hi}"


def _ms(seconds: float) -> str:
    return f"{seconds * 1e3:.3f} ms"


def _with_unit(value: float, unit: str) -> str:
    return f"{value:.6g} {unit}".rstrip()


# --- cycle time --------------------------------------------------------------------------------------


def cycle_stats(
    log: Log, message: str, window: tuple[float | None, float | None] | None = None
) -> dict[str, float]:
    """Statistics of the gaps between consecutive frames of ``message``.

    Returns ``count`` (frames), ``mean``, ``min``, ``max``, ``std`` (seconds; NaN with fewer than two
    frames), ``rate_hz`` and ``worst_gap_at`` (time of the frame that ends the longest gap). Raises
    :class:`LogError` on a log out of time order (``Log.out_of_order``): its gaps would be wrong.
    """
    _require_time_order(log, f"the cycle time of {message}")
    t = log.messages(message)
    if window is not None:
        t = t[_window(t, *window)]
    if len(t) < 2:
        nan = float("nan")
        return {
            "count": len(t),
            "mean": nan,
            "min": nan,
            "max": nan,
            "std": nan,
            "rate_hz": nan,
            "worst_gap_at": nan,
        }
    gaps = np.diff(t)
    worst = int(np.argmax(gaps))
    mean = float(gaps.mean())
    return {
        "count": len(t),
        "mean": mean,
        "min": float(gaps.min()),
        "max": float(gaps.max()),
        "std": float(gaps.std()),
        "rate_hz": 1.0 / mean if mean > 0 else float("inf"),
        "worst_gap_at": float(t[worst + 1]),
    }


def assert_cycle_time(
    log: Log,
    message: str,
    period_s: float,
    tol_frac: float = 0.02,
    jitter_max_s: float | None = None,
    window: tuple[float | None, float | None] | None = None,
    max_gap_s: float | None = None,
) -> dict[str, float]:
    """Assert the mean period of ``message`` is ``period_s`` within ``tol_frac``; optionally bound the jitter
    (standard deviation of the gaps) and the longest single gap. Returns :func:`cycle_stats`.
    """
    _assert_time_order(log, f"{message} cycle time")
    stats = cycle_stats(log, message, window)
    where = _span(*(window or (None, None)))
    if stats["count"] < 2:
        raise AssertionError(
            f"{message} cycle time: expected a frame every {_ms(period_s)}, but the log has "
            f"{stats['count']} frame(s) of it {where}; is the sender running?"
        )
    failures = []
    error = (stats["mean"] - period_s) / period_s
    if abs(error) > tol_frac:
        failures.append(
            f"mean period {_ms(stats['mean'])} is {100 * error:+.2f} % off (allowed ±{100 * tol_frac:g} %)"
        )
    if jitter_max_s is not None and stats["std"] > jitter_max_s:
        failures.append(f"jitter (std) {_ms(stats['std'])} exceeds {_ms(jitter_max_s)}")
    if max_gap_s is not None and stats["max"] > max_gap_s:
        failures.append(f"longest gap {_ms(stats['max'])} exceeds {_ms(max_gap_s)}")
    if failures:
        raise AssertionError(
            f"{message} cycle time: expected {_ms(period_s)}; " + "; ".join(failures) + ".\n"
            f"  seen {where}: {stats['count']} frames, mean {_ms(stats['mean'])} "
            f"({stats['rate_hz']:.2f} Hz), "
            f"min {_ms(stats['min'])}, max {_ms(stats['max'])}, jitter (std) {_ms(stats['std'])}\n"
            f"  worst gap {_ms(stats['max'])} ending at t={stats['worst_gap_at']:.6f} s"
        )
    return stats


# --- signal values -----------------------------------------------------------------------------------


def assert_signal_in_band(
    log: Log, signal: str, lo: float, hi: float, t0: float | None = None, t1: float | None = None
) -> None:
    """Assert every sample of ``signal`` between ``t0`` and ``t1`` lies in [lo, hi] (NaN never does)."""
    _assert_time_order(log, f"{signal} in [{lo:g}, {hi:g}]")
    t, v = log.series(signal)
    mask = _window(t, t0, t1)
    t, v = t[mask], v[mask]
    unit = log.unit(signal)
    if len(t) == 0:
        raise AssertionError(
            f"{signal}: expected samples in [{lo:g}, {hi:g}] {unit} {_span(t0, t1)}, but there are none; "
            "the message is missing from the log or the window is wrong"
        )
    bad = ~((v >= lo) & (v <= hi))
    if bad.any():
        first = int(np.argmax(bad))
        distance = np.where(bad, np.maximum(lo - v, v - hi), -np.inf)
        distance = np.where(np.isnan(v), np.inf, distance)
        worst = int(np.argmax(distance))
        raise AssertionError(
            f"{signal}: expected within [{lo:g}, {hi:g}] {unit} {_span(t0, t1)}; "
            f"{int(bad.sum())} of {len(v)} samples are outside.\n"
            f"  first at t={t[first]:.6f} s: {_with_unit(v[first], unit)}\n"
            f"  worst at t={t[worst]:.6f} s: {_with_unit(v[worst], unit)}"
        )


def _reference(log: Log, reference: str | tuple[Array, Array]) -> tuple[Array, Array, str]:
    if isinstance(reference, str):
        rt, rv = log.series(reference)
        return rt, rv, reference
    rt, rv = (np.asarray(a, dtype=float) for a in reference)
    if rt.shape != rv.shape or rt.ndim != 1:
        raise LogError("reference must be a signal name or a pair of equal-length 1-D arrays (t, v)")
    if len(rt) > 1 and not (np.diff(rt) >= 0).all():
        raise LogError("the reference times are not in ascending order; sort (t, v) by t first")
    return rt, rv, "the given reference"


def _tracking_errors(
    log: Log, signal: str, reference: str | tuple[Array, Array], t0: float | None, t1: float | None
) -> tuple[Array, Array, str]:
    _require_time_order(log, f"tracking {signal}")
    t, v = log.series(signal)
    rt, rv, ref_name = _reference(log, reference)
    mask = _window(t, t0, t1)
    t, v = t[mask], v[mask]
    # Sample and hold: each sample is compared with the newest reference value at or before it.
    index = np.searchsorted(rt, t, side="right") - 1
    held = index >= 0
    if not held.any():
        raise LogError(
            f"{log.path}: no sample of {signal} {_span(t0, t1)} has a reference value ({ref_name}) at or "
            "before it; check the window and that both signals are in the log"
        )
    return t[held], v[held] - rv[index[held]], ref_name


def tracking_rmse(
    log: Log,
    signal: str,
    reference: str | tuple[Array, Array],
    t0: float | None = None,
    t1: float | None = None,
) -> float:
    """Root-mean-square of ``signal`` minus ``reference`` (a signal name or (t, v) arrays) on the signal's
    timestamps, the reference held from its newest sample. Samples before the first reference are skipped.
    """
    _, err, _ = _tracking_errors(log, signal, reference, t0, t1)
    return float(np.sqrt(np.mean(err**2)))


def assert_tracking_rmse(
    log: Log,
    signal: str,
    reference: str | tuple[Array, Array],
    max_rmse: float,
    t0: float | None = None,
    t1: float | None = None,
) -> float:
    """Assert :func:`tracking_rmse` is at most ``max_rmse``; returns the RMSE."""
    _assert_time_order(log, f"{signal} tracking")
    t, err, ref_name = _tracking_errors(log, signal, reference, t0, t1)
    rmse = float(np.sqrt(np.mean(err**2)))
    if not rmse <= max_rmse:
        unit = log.unit(signal)
        worst = int(np.nanargmax(np.abs(err))) if not np.isnan(err).all() else 0
        raise AssertionError(
            f"{signal} tracking {ref_name}: expected RMSE <= {_with_unit(max_rmse, unit)}, "
            f"seen {_with_unit(rmse, unit)} over {len(err)} samples {_span(t0, t1)}.\n"
            f"  largest error {_with_unit(err[worst], unit)} at t={t[worst]:.6f} s; "
            f"mean error (bias) {_with_unit(float(np.mean(err)), unit)}"
        )
    return rmse


# --- latency -----------------------------------------------------------------------------------------


@dataclass(frozen=True)
class _Latency:
    command_at: float
    response_at: float
    direction: str


def _latency(
    log: Log,
    command_signal: str,
    response_signal: str,
    threshold: float,
    t0: float | None,
    direction: Literal["rising", "falling"] | None,
) -> _Latency:
    _require_time_order(log, f"the latency {command_signal} -> {response_signal}")
    ct, cv = log.series(command_signal)
    start = -math.inf if t0 is None else t0
    before = np.nonzero(ct <= start)[0]
    after = np.nonzero(ct > start)[0]
    if len(after) == 0:
        raise LogError(f"{log.path}: no sample of {command_signal} after t={start:.4f} s; check t0")
    baseline_index = before[-1] if len(before) else after[0]
    baseline = cv[baseline_index]
    changed = after[(cv[after] != baseline) & (after > baseline_index)]
    if len(changed) == 0:
        raise LogError(
            f"{log.path}: {command_signal} never changes from {baseline:g} after t={start:.4f} s; "
            "nothing to measure a latency from"
        )
    command_at = float(ct[changed[0]])
    if direction is None:
        direction = "rising" if cv[changed[0]] > baseline else "falling"
    rt, rv = log.series(response_signal)
    reached = rv >= threshold if direction == "rising" else rv <= threshold
    held = np.searchsorted(rt, command_at, side="right") - 1
    if held >= 0 and reached[held]:
        raise LogError(
            f"{log.path}: {response_signal} is already {'above' if direction == 'rising' else 'below'} "
            f"{threshold:g} ({rv[held]:g}) when {command_signal} changes at t={command_at:.6f} s; "
            "choose a threshold the response has to cross"
        )
    hits = np.nonzero(reached & (rt >= command_at))[0]
    if len(hits) == 0:
        raise LogError(
            f"{log.path}: {response_signal} never goes {'up to' if direction == 'rising' else 'down to'} "
            f"{threshold:g} after {command_signal} changes at t={command_at:.6f} s"
        )
    return _Latency(command_at, float(rt[hits[0]]), direction)


def command_to_response_latency(
    log: Log,
    command_signal: str,
    response_signal: str,
    threshold: float,
    t0: float | None = None,
    direction: Literal["rising", "falling"] | None = None,
) -> float:
    """Seconds from the first change of ``command_signal`` after ``t0`` to ``response_signal`` crossing
    ``threshold``.

    The change is the first sample that differs from the command's value at ``t0``; the crossing is
    upward when the command rose (``direction="rising"``), downward when it fell, unless ``direction``
    says otherwise. Raises :class:`LogError` when there is no change or no crossing to measure.
    """
    lat = _latency(log, command_signal, response_signal, threshold, t0, direction)
    return lat.response_at - lat.command_at


def assert_latency(
    log: Log,
    command_signal: str,
    response_signal: str,
    threshold: float,
    max_latency_s: float,
    t0: float | None = None,
    direction: Literal["rising", "falling"] | None = None,
) -> float:
    """Assert :func:`command_to_response_latency` is at most ``max_latency_s``; returns the latency."""
    try:
        lat = _latency(log, command_signal, response_signal, threshold, t0, direction)
    except LogError as err:
        raise AssertionError(f"latency {command_signal} -> {response_signal}: cannot measure: {err}") from err
    latency = lat.response_at - lat.command_at
    if latency > max_latency_s:
        raise AssertionError(
            f"latency {command_signal} -> {response_signal}: expected <= {_ms(max_latency_s)}, "
            f"seen {_ms(latency)}.\n"
            f"  command changed at t={lat.command_at:.6f} s; {response_signal} crossed {threshold:g} "
            f"{log.unit(response_signal)} ({lat.direction}) at t={lat.response_at:.6f} s"
        )
    return latency


# --- bus hygiene -------------------------------------------------------------------------------------


def _first_times(frames: Sequence[Frame], limit: int = 5) -> str:
    shown = ", ".join(f"t={f.t:.6f} s" for f in frames[:limit])
    return shown + (f" and {len(frames) - limit} more" if len(frames) > limit else "")


def _id_text(frame_id: int) -> str:
    if frame_id & CAN_EFF_FLAG:
        return f"{frame_id & 0x1FFFFFFF:08X} (extended)"
    return f"{frame_id:03X}"


def assert_no_unknown_ids(log: Log) -> None:
    """Assert every frame's ID is defined in the DBC."""
    if not log.unknown_ids:
        return
    lines = []
    not_error = (log._flags & _ERROR) == 0
    for frame_id in log.unknown_ids:
        hits = np.flatnonzero((log._fid == frame_id) & not_error)
        lines.append(f"  ID {_id_text(frame_id)}: {len(hits)} frame(s), first at t={log._t[hits[0]]:.6f} s")
    raise AssertionError(
        f"{log.path}: expected only IDs from the DBC, seen {len(log.unknown_ids)} unknown ID(s):\n"
        + "\n".join(lines)
    )


def assert_no_error_frames(log: Log) -> None:
    """Assert the log holds no CAN error frames."""
    if log.error_frames:
        raise AssertionError(
            f"{log.path}: expected no error frames, seen {len(log.error_frames)} at "
            f"{_first_times(log.error_frames)}"
        )


class Assertions:
    """This module's assertions and measurements as methods: what the ``hil_assert`` pytest fixture gives."""

    assert_cycle_time = staticmethod(assert_cycle_time)
    assert_signal_in_band = staticmethod(assert_signal_in_band)
    assert_tracking_rmse = staticmethod(assert_tracking_rmse)
    assert_latency = staticmethod(assert_latency)
    assert_no_unknown_ids = staticmethod(assert_no_unknown_ids)
    assert_no_error_frames = staticmethod(assert_no_error_frames)
    cycle_stats = staticmethod(cycle_stats)
    tracking_rmse = staticmethod(tracking_rmse)
    command_to_response_latency = staticmethod(command_to_response_latency)
