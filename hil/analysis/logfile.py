"""The candump -L reader: every line a frame or a named problem, into compact arrays (its rules:
:mod:`hil.analysis.candump`)."""

from __future__ import annotations

import binascii
import os
import re
import stat
from array import array
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple, overload

import numpy as np

from hil.errors import LogError

CAN_EFF_FLAG = 0x80000000
"""Set on ``Frame.id`` of an extended (29-bit) frame, as SocketCAN does, so it never aliases an 11-bit ID."""
CAN_ERR_FLAG = 0x20000000
MAX_SECONDS = 9_000_000_000
"""Largest timestamp accepted, in seconds since the epoch (the year 2255): the times are kept as int64
nanoseconds, which end at 9.22e9 s. A line beyond it is malformed."""
MAX_LINE = 256
"""Longest ``candump -L`` line accepted, in characters without the newline. The longest real line, an FD
frame of 64 bytes with a 29-bit ID and a 64-character channel name, is about 230."""
_RUNAWAY = 64 * 1024  # a line this long without a newline: not a candump log at all; stop reading
_CHUNK = 1 << 20

_MAX_LISTED = 100  # malformed lines listed one by one; the rest are counted

_GIVE_UP = 100  # this many malformed lines before the first good one: not a candump log

_FD_LENGTHS = frozenset((*range(9), 12, 16, 20, 24, 32, 48, 64))

_FRAC_SCALE = tuple(10 ** (9 - k) for k in range(10))  # nanoseconds per unit of a k-digit fraction
_PAD = tuple(bytes(8 - k) for k in range(9))

# The happy path, exactly: anything this does not match is diagnosed by _diagnose (slow, rare).
_LINE = re.compile(
    rb"[ \t]*\(([0-9]{1,12})(?:\.([0-9]{1,9}))?\)[ \t]+([!-~]{1,64})[ \t]+"
    rb"([0-9A-Fa-f]{3}|[0-9A-Fa-f]{8})#"
    rb"(?:((?:[0-9A-Fa-f]{2}){0,8})|#([0-9A-Fa-f])((?:[0-9A-Fa-f]{2}){0,64})|([Rr][0-8]?))"
    rb"(?:[ \t]+[RTrt])?[ \t]*\r?"
)
_EXPECTED = "expected '(<seconds>) <channel> <hex id>#<hex data>'"

#: the flags of a frame row (``RawLog.flags``)
FLAG_ERROR, FLAG_REMOTE, FLAG_FD, FLAG_EXTENDED, FLAG_BRS, FLAG_ESI = 1, 2, 4, 8, 16, 32
_ZERO8 = bytes(8)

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
    ``channels``, ``fd``, ``undecodable``, ``crc`` (and in `hil check-log`'s verdict also ``unknown_ids``,
    ``error_frames``, ``lost``, ``gap``, ``duplicated``, ``reordered``, ``tracking``); ``line`` the (first) line
    concerned; ``count`` how many lines or frames it stands for."""

    kind: str
    line: int | None
    message: str
    count: int = 1

    def as_dict(self) -> dict[str, object]:
        return {"kind": self.kind, "line": self.line, "count": self.count, "message": self.message}


class LazyFrames(Sequence[Any]):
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
        if isinstance(other, (list, tuple, LazyFrames)):
            return len(self) == len(other) and list(self) == list(other)
        return NotImplemented

    __hash__ = None  # type: ignore[assignment]

    def __repr__(self) -> str:
        head = ", ".join(repr(x) for x in self[:3])
        return f"[{head}{', ...' if len(self) > 3 else ''}] ({len(self)} items)"


class RawLog(NamedTuple):
    ns: np.ndarray[Any, Any]  # int64 absolute timestamps, nanoseconds
    fid: np.ndarray[Any, Any]  # uint32: ID | CAN_EFF_FLAG for 29-bit; the logged ID (ERR flag set) for errors
    length: np.ndarray[Any, Any]  # uint8: data bytes (the DLC of a remote frame)
    flags: np.ndarray[Any, Any]  # uint8: FLAG_ERROR | FLAG_REMOTE | FLAG_FD | FLAG_EXTENDED | FLAG_BRS | FLAG_ESI
    chan: np.ndarray[Any, Any]  # uint16: index into channels
    line: np.ndarray[Any, Any]  # uint32: line number in the file
    rows: np.ndarray[Any, Any]  # (n, 8) uint8: classic payload, zero-padded (zeros for FD and remote)
    fd_rows: np.ndarray[Any, Any]  # (m, 64) uint8: FD payloads, zero-padded
    fd_row_of: np.ndarray[Any, Any] | None  # int32 per frame: its row in fd_rows, -1; None without FD frames
    channels: list[str]  # every channel seen, in order of appearance
    counts: list[int]  # frames per channel, including those of channels not kept
    problems: list[Problem]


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
    if int(stamp[1:-1].partition(".")[0]) > MAX_SECONDS:
        return "generic", f"timestamp {stamp[:24]!r} is beyond {MAX_SECONDS} s (the year 2255)"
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
    if len(ident) == 8 and value > 0x1FFFFFFF and not value & CAN_ERR_FLAG:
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


def read_raw(source: Path, strict: bool, want: str | None) -> RawLog:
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
            if len(sec) > 10 or int(sec) > MAX_SECONDS:  # beyond the int64 nanoseconds the times are kept in
                refused.append((text, at))
                continue
            raw_id = int(ident, 16)
            fl = 0
            if len(ident) == 8:
                if raw_id & CAN_ERR_FLAG:
                    fl = FLAG_ERROR
                elif raw_id > 0x1FFFFFFF:
                    refused.append((text, at))
                    continue
                else:
                    fl = FLAG_EXTENDED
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
                fl |= FLAG_REMOTE
                n = int(remote[1:]) if len(remote) > 1 else 0
                rows_add(zero8)
            else:
                payload = unhex(fd_data)
                n = len(payload)
                bits = int(fd_flags, 16)
                fl |= FLAG_FD | (FLAG_BRS if bits & 1 else 0) | (FLAG_ESI if bits & 2 else 0)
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
    return RawLog(
        ns=np.frombuffer(ns, dtype=np.int64), fid=np.frombuffer(fid, dtype=np.uint32),
        length=np.frombuffer(length, dtype=np.uint8), flags=np.frombuffer(flags, dtype=np.uint8),
        chan=np.frombuffer(chan, dtype=np.uint16), line=np.frombuffer(lines, dtype=np.uint32),
        rows=np.frombuffer(rows, dtype=np.uint8).reshape(-1, 8),
        fd_rows=np.frombuffer(fd_rows, dtype=np.uint8).reshape(-1, 64), fd_row_of=fd_row_of,
        channels=[c.decode("ascii") for c in channels], counts=per_channel, problems=problems,
    )


def select_rows(read: RawLog, keep: np.ndarray[Any, Any]) -> RawLog:
    return read._replace(
        ns=read.ns[keep], fid=read.fid[keep], length=read.length[keep], flags=read.flags[keep],
        chan=read.chan[keep], line=read.line[keep], rows=read.rows[keep],
        fd_row_of=None if read.fd_row_of is None else read.fd_row_of[keep],
    )
