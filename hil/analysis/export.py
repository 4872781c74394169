"""A candump log as the measurement files engineers open: ASAM MDF 4 (asammdf), Vector BLF and ASC (python-can's
writers), and CSV (``hil export``, ``hil run --mf4``; the layouts: ``docs/export.md``).

The log is read with the project's strict reader (:mod:`hil.analysis.candump`) and decoded with the project's
codec through :class:`~hil.analysis.log.Log`, so a malformed line is one :class:`~hil.errors.LogError` naming
it, before anything is written. Every output is written to a temporary file beside the target and renamed over
it at the end: an export that fails or is interrupted leaves the old file or none, never half a file.

* **mf4**: one channel group per DBC message with frames in the log, its own time base (log time in seconds
  from the first frame; the header's start time is the log's first timestamp), one channel per signal, named
  exactly as in the DBC, physical values in the DBC's unit; beside them the raw bus traffic as ASAM bus-logging
  records (``CAN_DataFrame``, ``CAN_RemoteFrame``, ``CAN_ErrorFrame``, bus channel 1), so that
  ``MDF.extract_bus_logging`` with the DBC decodes it again; the DBC itself embedded as an attachment.
* **blf**, **asc**: every frame through ``can.BLFWriter``/``can.ASCWriter``, timestamps and FD flags kept.
* **csv**: one row per frame, one column per signal of the DBC (``Message.Signal [unit]``).

Frames the DBC does not know, or cannot decode (wrong length, remote, classic where it says FD), are in every
raw part and counted; frames with a failing CRC are decoded anyway, as a bus analyser shows them.
"""

from __future__ import annotations

import csv
import os
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can
import numpy as np

from hil.analysis.log import Log, codec_of, require_time_order
from hil.analysis.logfile import (
    FLAG_BRS,
    FLAG_ERROR,
    FLAG_ESI,
    FLAG_EXTENDED,
    FLAG_FD,
    FLAG_REMOTE,
    RawLog,
    read_raw,
)
from hil.errors import ConfigError, DbcError, LogError
from hil.files import out_file, read_regular
from hil.wire.dbcfile import PACKAGED, default_dbc_path

__all__ = ["FORMATS", "BUS_CHANNEL", "ExportResult", "export_log", "format_for", "read_for_export"]

FORMATS = {"mf4": ".mf4", "blf": ".blf", "asc": ".asc", "csv": ".csv"}
"""Export formats and the file suffix each is known by."""

BUS_CHANNEL = 1
"""The CAN channel number the log's one channel gets in MF4, BLF and ASC (Vector counts from 1)."""

CHUNK = 8192
"""Frames an export handles at a time (rows of a CSV, messages to BLF and ASC, samples appended to an MF4
channel group): what bounds its memory beyond the log's decoded arrays."""

_ID_MASK = 0x1FFFFFFF
_FD_DLC = np.array([n if n <= 8 else {12: 9, 16: 10, 20: 11, 24: 12, 32: 13, 48: 14}.get(n, 15)
                    for n in range(65)], dtype=np.uint8)  # CAN FD data length -> DLC code (ISO 11898-1)


@dataclass
class ExportResult:
    """What an export wrote: the counts ``hil export`` prints (:meth:`text`; :meth:`as_dict` for scripts)."""

    path: Path
    format: str
    frames: int  #: every frame of the log (channel read)
    messages: int  #: DBC messages whose frames were decoded into signals (MF4 channel groups, CSV)
    signals: int  #: signals of those messages (MF4 channels, CSV columns that hold values); 0 for BLF/ASC
    decoded: int  #: frames decoded with the DBC
    unknown_id: int  #: frames of IDs the DBC does not define
    undecodable: int  #: frames of DBC IDs that cannot be decoded (wrong length, remote, FD/classic mismatch)
    error_frames: int
    fd_frames: int
    crc_failures: int  #: decoded frames whose E2E CRC fails (decoded anyway)
    without_signals: int  #: frames of DBC messages that have no signals (kept raw only)
    size: int = 0  #: bytes written
    dbc_attached: str = ""  #: file name of the DBC embedded in an MF4 file
    notes: list[str] = field(default_factory=list)

    @property
    def not_decoded(self) -> int:
        """Frames the DBC did not decode: unknown IDs and undecodable frames (error frames apart)."""
        return self.unknown_id + self.undecodable

    def as_dict(self) -> dict[str, Any]:
        return {"path": str(self.path), "format": self.format, "bytes": self.size, "frames": self.frames,
                "messages": self.messages, "signals": self.signals, "decoded": self.decoded,
                "not_decoded": self.not_decoded, "unknown_id": self.unknown_id, "undecodable": self.undecodable,
                "error_frames": self.error_frames, "fd_frames": self.fd_frames, "crc_failures": self.crc_failures,
                "without_signals": self.without_signals, "dbc_attached": self.dbc_attached,
                "notes": list(self.notes)}

    def text(self) -> str:
        """One line: what was written."""
        head = f"wrote {self.path} ({self.format.upper()}, {self.size} bytes): {self.frames} frames"
        extra = [f"{self.fd_frames} CAN FD"] if self.fd_frames else []
        if self.error_frames:
            extra.append(f"{self.error_frames} error frames")
        if self.format in ("blf", "asc"):
            return head + (f" ({', '.join(extra)})" if extra else "") + ", every frame of the log"
        parts = [f"{self.messages} messages, {self.signals} signals", f"{self.not_decoded} frames not decoded "
                 f"({self.unknown_id} of IDs the DBC does not know, {self.undecodable} undecodable)"]
        if self.without_signals:
            parts.append(f"{self.without_signals} frames of messages without signals")
        if self.crc_failures:
            parts.append(f"{self.crc_failures} with a failing CRC (decoded anyway)")
        parts += extra
        if self.format == "mf4":
            parts.append(f"all {self.frames} frames raw as ASAM CAN bus-logging records")
            if self.dbc_attached:
                parts.append(f"{self.dbc_attached} attached")
        return f"{head}; " + "; ".join(parts)


def format_for(fmt: str | None, out: str | os.PathLike[str] | None) -> str:
    """The export format: ``fmt`` if given, else the one ``out``'s suffix names; ConfigError when neither says,
    or when ``out``'s suffix names another of the formats (``--format blf --out run.mf4``)."""
    by_suffix = {s: f for f, s in FORMATS.items()}
    named = by_suffix.get(Path(out).suffix.lower()) if out is not None else None
    if fmt is None:
        if named is None:
            raise ConfigError(f"give --format ({'|'.join(FORMATS)}) or an --out file ending in "
                              f"{', '.join(FORMATS.values())}, e.g. --out run.mf4")
        return named
    if fmt not in FORMATS:
        raise ConfigError(f"--format {fmt!r}: choose one of {', '.join(FORMATS)}")
    if named is not None and named != fmt:
        raise ConfigError(f"--out {out} has the suffix of the {named} format but --format is {fmt}; "
                          f"end the file in {FORMATS[fmt]} or drop --format")
    return fmt


def read_for_export(path: str | os.PathLike[str], dbc: Any = None, channel: str | None = None
                    ) -> tuple[Log, RawLog]:
    """The log strictly read (first malformed line: LogError) and its decoded view, one channel, time in order."""
    source = Path(path)
    codec = codec_of(dbc)
    read = read_raw(source, True, channel)
    if channel is not None and channel not in read.channels:
        raise LogError(f"{source}: no frames on channel {channel!r}; the log has: {', '.join(read.channels) or 'none'}")
    if channel is None and len(read.channels) > 1:
        listing = ", ".join(f"{n} ({c} frames)" for n, c in zip(read.channels, read.counts))
        raise LogError(f"{source}: frames on {len(read.channels)} channels: {listing}; an export holds one: pick it "
                       f"with --channel {read.channels[0]}")
    if not len(read.ns):
        raise LogError(f"{source}: holds no frame at all; nothing to export: record a run first, "
                       "e.g. `hil run --out out/run`")
    name = channel if channel is not None else read.channels[0]
    log = Log(source, codec, read, name, dict(zip(read.channels, read.counts)), True)
    require_time_order(log, "a measurement file")
    return log, read


def _dbc_file(dbc: Any) -> tuple[str, bytes] | None:
    """(file name, bytes) of the DBC to embed; None for a DBC given as an object rather than a file."""
    if dbc is not None and not isinstance(dbc, (str, os.PathLike)):
        return None
    if dbc is None:
        path = default_dbc_path()
    elif str(dbc) in PACKAGED:  # --dbc fd, --dbc classic
        path = default_dbc_path(str(dbc))
    else:
        path = Path(dbc)
    return path.name, read_regular(path, "DBC file", 10 * 1024 * 1024, DbcError)


class _Frames:
    """The log's frames as arrays (file order): what every writer needs, payloads padded to ``width``."""

    def __init__(self, log: Log, read: RawLog) -> None:
        self.n = n = len(read.ns)
        self.ns = read.ns
        self.t = (read.ns - int(read.ns.min())) / 1e9  # the Log's own times, computed the same way
        self.ids = (read.fid & _ID_MASK).astype(np.uint32)
        self.length = read.length
        fl = read.flags
        self.error = (fl & FLAG_ERROR) != 0
        self.remote = (fl & FLAG_REMOTE) != 0
        self.fd = (fl & FLAG_FD) != 0
        self.brs = (fl & FLAG_BRS) != 0
        self.esi = (fl & FLAG_ESI) != 0
        self.extended = (fl & FLAG_EXTENDED) != 0  # (an error frame's 8-digit ID is its class, not a 29-bit ID)
        self.width = 64 if self.fd.any() else 8
        rows = np.zeros((n, self.width), dtype=np.uint8)
        rows[:, :8] = read.rows
        if read.fd_row_of is not None:
            rows[self.fd] = read.fd_rows[read.fd_row_of[self.fd], : self.width]
        rows[self.remote] = 0
        self.rows = rows
        codec = log.codec
        # which frames the Log decoded, per message: its classification, taken from its public view (the frames of a
        # DBC ID that are not among the undecodable ones), and checked against its counts
        bad_lines = np.array([f.line for f, _ in log.undecodable], dtype=np.int64)
        good = ~self.error & ~np.isin(read.line, bad_lines)
        self.decoded: dict[str, np.ndarray[Any, Any]] = {}
        known = np.zeros(n, dtype=bool)
        for name in codec.message_names:
            of_id = (read.fid == codec.frame_id(name)) & ~self.error
            known |= of_id
            ix = np.flatnonzero(of_id & good)
            if len(ix) != log.counts()[name]:  # pragma: no cover - the reader's rules changed under this module
                raise LogError(f"{log.path}: {name}: {len(ix)} frames found, the log decoded {log.counts()[name]}")
            self.decoded[name] = ix
        self.unknown = int(np.count_nonzero(~known & ~self.error))

    def payload(self, i: int) -> bytes:
        return b"" if self.remote[i] else self.rows[i, : self.length[i]].tobytes()

    def messages(self) -> Iterator[can.Message]:
        """Every frame as a python-can message (absolute timestamps, channel left to the writer: 1), made
        :data:`CHUNK` frames at a time so that memory does not grow with the log."""
        for a in range(0, self.n, CHUNK):
            b = min(a + CHUNK, self.n)
            for i, (ns, ident, n, err, rtr, fd, brs, esi, ext) in enumerate(zip(
                    self.ns[a:b].tolist(), self.ids[a:b].tolist(), self.length[a:b].tolist(),
                    self.error[a:b].tolist(), self.remote[a:b].tolist(), self.fd[a:b].tolist(),
                    self.brs[a:b].tolist(), self.esi[a:b].tolist(), self.extended[a:b].tolist()), a):
                yield can.Message(timestamp=ns / 1e9, arbitration_id=ident, is_extended_id=ext, is_error_frame=err,
                                  is_remote_frame=rtr, is_fd=fd, bitrate_switch=brs, error_state_indicator=esi,
                                  dlc=n, data=self.payload(i), is_rx=True, check=False)


def _signals(log: Log, name: str, notes: list[str]) -> list[tuple[str, str, np.ndarray[Any, Any], Any]]:
    """(signal, unit, physical values, cantools signal) of every signal of message ``name``, DBC order; a signal
    the vectorised decoder cannot take (a field spanning more than 64 bits) is left out, with a note."""
    msg = log.codec.database.get_message_by_name(name)
    out = []
    for sig in msg.signals:
        try:
            _, values = log.series(f"{name}.{sig.name}")
        except LogError as err:
            notes.append(f"{name}.{sig.name} left out ({err}); its frames are in the raw part")
            continue
        out.append((sig.name, sig.unit or "", values, sig))
    return out


def _decimals(sig: Any) -> int:
    """Decimal places that show every value of ``sig`` exactly to its resolution (``raw * scale + offset``)."""
    for d in range(13):
        if round(sig.scale, d) == sig.scale and round(sig.offset, d) == sig.offset:
            return d
    return 12


# --- writers ------------------------------------------------------------------------------------------------


def _write_mf4(tmp: Path, log: Log, frames: _Frames, dbc: tuple[str, bytes] | None, result: ExportResult) -> None:
    import logging
    from datetime import UTC, datetime

    from hil import restore_asammdf

    restore_asammdf()  # hil hides it from python-can's import (hil/__init__.py)
    from asammdf import MDF, Signal, Source
    from asammdf.blocks.v4_blocks import SourceInformation
    from asammdf.blocks.v4_constants import BUS_TYPE_CAN, SOURCE_BUS

    logging.getLogger("asammdf").setLevel(logging.ERROR)  # its notes on empty or odd groups are not the user's
    mdf = MDF(version="4.10")
    try:
        mdf.header.start_time = datetime.fromtimestamp(int(frames.ns.min()) / 1e9, tz=UTC)
        dbc_name = dbc[0] if dbc is not None else "the DBC"
        mdf.header.comment = (f"hil export of {log.path.name} (channel {log.channel}), decoded with {dbc_name}; "
                              f"times in s from the log's first frame")
        bus = f"CAN{BUS_CHANNEL}"
        for name in log.codec.message_names:
            ix = frames.decoded[name]
            if not len(ix):
                continue
            sigs = _signals(log, name, result.notes)
            if not sigs:
                result.without_signals += len(ix)
                continue
            t = log.messages(name)
            channels = [Signal(values[:CHUNK], t[:CHUNK], name=s, unit=unit, comment=sig.comment or "",
                               display_names={f"{name}.{s}": "message_name", f"{bus}.{name}.{s}": "bus_name"})
                        for s, unit, values, sig in sigs]
            fid = log.codec.frame_id(name)
            mdf.append(channels, acq_name=name, common_timebase=True,
                       acq_source=Source(bus, f"{bus}.{name}", f"{name} (0x{fid:X})", Source.SOURCE_BUS,
                                         Source.BUS_TYPE_CAN),
                       comment=f"{name} (0x{fid:X}), {len(ix)} frames decoded with {dbc_name}")
            group = len(mdf.groups) - 1
            for a in range(CHUNK, len(t), CHUNK):  # a chunk at a time: asammdf holds about 3 copies of an append
                mdf.extend(group, [(t[a:a + CHUNK], None)] + [(v[a:a + CHUNK], None) for _, _, v, _ in sigs])
            result.messages += 1
            result.signals += len(channels)
        source = SourceInformation(source_type=SOURCE_BUS, bus_type=BUS_TYPE_CAN)
        for kind, mask in (("CAN_DataFrame", ~frames.error & ~frames.remote), ("CAN_ErrorFrame", frames.error),
                           ("CAN_RemoteFrame", frames.remote)):
            if mask.any():
                ix = np.flatnonzero(mask)
                for a in range(0, len(ix), CHUNK):
                    part = ix[a:a + CHUNK]
                    records = _bus_records(kind, frames, part)
                    if a == 0:
                        mdf.append(Signal(records, frames.t[part], name=kind, source=source), acq_name=bus,
                                   acq_source=Source(bus, bus, "the log's raw frames", Source.SOURCE_BUS,
                                                     Source.BUS_TYPE_CAN),
                                   comment=f"{kind}: {len(ix)} raw frames of {log.path.name}")
                        group = len(mdf.groups) - 1
                    else:
                        mdf.extend(group, [(frames.t[part], None), (records, None)])
        if dbc is not None:
            # embedded, not linked to CAN_DataFrame: asammdf decodes linked bus logging when it opens a file, and
            # every signal would then be there twice
            mdf.attach(dbc[1], file_name=dbc[0], comment="the DBC the signals were decoded with",
                       mime="application/x-dbc")
            result.dbc_attached = dbc[0]
        with open(tmp, "wb+") as fh:
            mdf.save(fh, overwrite=True, compression=2)
    finally:
        mdf.close()


def _bus_records(kind: str, frames: _Frames, mask: np.ndarray[Any, Any]) -> np.ndarray[Any, Any]:
    """ASAM MDF bus-logging records of the frames ``mask`` (a boolean mask or frame numbers; python-can's
    MF4Writer layout)."""
    fields = [("BusChannel", "<u1"), ("ID", "<u4"), ("IDE", "<u1"), ("DLC", "<u1"), ("DataLength", "<u1")]
    if kind != "CAN_RemoteFrame":
        fields.append(("DataBytes", f"({frames.width},)u1"))
    fields.append(("Dir", "<u1"))
    if kind != "CAN_RemoteFrame":
        fields += [("EDL", "<u1"), ("BRS", "<u1"), ("ESI", "<u1")]
    rec = np.zeros(len(frames.ids[mask]), dtype=[(f"{kind}.{f}", d) for f, d in fields])
    length = frames.length[mask]
    fd = frames.fd[mask]
    rec[f"{kind}.BusChannel"] = BUS_CHANNEL
    rec[f"{kind}.ID"] = frames.ids[mask]
    rec[f"{kind}.IDE"] = frames.extended[mask]
    rec[f"{kind}.DLC"] = np.where(fd, _FD_DLC[np.minimum(length, 64)], length)
    rec[f"{kind}.DataLength"] = np.where(frames.remote[mask], 0, length)
    rec[f"{kind}.Dir"] = 0  # Rx: a candump log is what a receiver saw
    if kind != "CAN_RemoteFrame":
        rec[f"{kind}.DataBytes"] = frames.rows[mask]
        rec[f"{kind}.EDL"] = fd
        rec[f"{kind}.BRS"] = frames.brs[mask]
        rec[f"{kind}.ESI"] = frames.esi[mask]
    return rec


def _write_vector(tmp: Path, fmt: str, frames: _Frames) -> None:
    writer: can.BLFWriter | can.ASCWriter = can.BLFWriter(tmp) if fmt == "blf" else can.ASCWriter(tmp)
    try:
        for msg in frames.messages():
            writer.on_message_received(msg)
    finally:
        writer.stop()


def _write_csv(tmp: Path, log: Log, frames: _Frames, result: ExportResult) -> None:
    """One row per frame, written :data:`CHUNK` rows at a time: the texts of a chunk are made, written and
    dropped, so that memory does not grow with the log beyond its decoded arrays."""
    codec = log.codec
    header = ["time [s]", "id", "message", "flags", "data"]
    # per message with signals: the frames it decoded (file order) and, per signal, its column, values and format
    tables: list[tuple[np.ndarray[Any, Any], list[tuple[int, np.ndarray[Any, Any], str]]]] = []
    names = [""]
    message_of = np.zeros(frames.n, dtype=np.int32)  # index into names: 0 for a frame no message decoded
    for name in codec.message_names:
        ix = frames.decoded[name]
        names.append(name)
        message_of[ix] = len(names) - 1
        sigs = _signals(log, name, result.notes)
        if not sigs and len(ix):
            result.without_signals += len(ix)
        if len(ix) and sigs:
            result.messages += 1
            result.signals += len(sigs)
        cols = []
        for s, unit, values, sig in sigs:
            header.append(f"{name}.{s} [{unit}]" if unit else f"{name}.{s}")
            cols.append((len(header) - 1, values, f"%.{_decimals(sig)}f"))
        if cols and len(ix):
            tables.append((ix, cols))
    decimals = 6 if not (frames.ns % 1000).any() else 9  # candump's microseconds, or the log's nanoseconds
    blank = [""] * (len(header) - 5)
    flag_names = ("ERR", "EXT", "RTR", "FD", "BRS", "ESI")
    flag_bits = (frames.error.astype(np.uint8) | frames.extended.astype(np.uint8) << 1
                 | frames.remote.astype(np.uint8) << 2 | frames.fd.astype(np.uint8) << 3
                 | frames.brs.astype(np.uint8) << 4 | frames.esi.astype(np.uint8) << 5)
    flag_text = [" ".join(f for k, f in enumerate(flag_names) if bits >> k & 1) for bits in range(64)]
    with open(tmp, "w", encoding="utf-8", newline="") as fh:
        w = csv.writer(fh, lineterminator="\n")
        w.writerow(header)
        for a in range(0, frames.n, CHUNK):
            b = min(a + CHUNK, frames.n)
            body = [[f"{t:.{decimals}f}", f"{ident:08X}" if ext else f"{ident:03X}", names[m], flag_text[bits],
                     frames.payload(i).hex().upper(), *blank]
                    for i, (t, ident, ext, m, bits) in enumerate(zip(
                        frames.t[a:b].tolist(), frames.ids[a:b].tolist(), frames.extended[a:b].tolist(),
                        message_of[a:b].tolist(), flag_bits[a:b].tolist()), a)]
            for ix, cols in tables:
                lo, hi = np.searchsorted(ix, (a, b))  # this message's frames in the chunk (ix is in file order)
                if lo == hi:
                    continue
                rows = (ix[lo:hi] - a).tolist()
                for col, values, fmt in cols:
                    for r, text in zip(rows, np.char.mod(fmt, values[lo:hi]).tolist()):
                        body[r][col] = text
            w.writerows(body)


# --- the export -----------------------------------------------------------------------------------------------


@contextmanager
def _atomic(target: Path) -> Iterator[Path]:
    """A temporary file beside ``target``, renamed over it when the block ends well and removed otherwise."""
    try:
        fd, name = tempfile.mkstemp(dir=target.parent, prefix=f".{target.name}.", suffix=".part")
    except OSError as err:
        raise ConfigError(f"--out {target}: cannot write in {target.parent} ({err.strerror or err}); "
                          "choose another") from err
    os.close(fd)
    tmp = Path(name)
    try:
        yield tmp
        mask = os.umask(0)
        os.umask(mask)
        os.chmod(tmp, 0o666 & ~mask)  # as an ordinary new file, not mkstemp's 0600
        os.replace(tmp, target)
    except OSError as err:
        tmp.unlink(missing_ok=True)
        raise ConfigError(f"--out {target}: cannot write the file ({err.strerror or err}); free space or choose "
                          "another") from err
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def _phase(name: str) -> None:
    """Where an export's reading ends and its writing begins: a no-op, there for the memory benchmark
    (``hil.analysis.bench.export_memory`` replaces it to measure the two phases apart)."""


def export_log(log_path: str | os.PathLike[str], out: str | os.PathLike[str], fmt: str, dbc: Any = None,
               channel: str | None = None) -> ExportResult:
    """Write the candump log ``log_path`` as ``fmt`` (:data:`FORMATS`) to ``out``, atomically.

    ``dbc`` is what ``--dbc`` takes (None: the packaged DBC; ``fd``; a path) or a cantools Database/Codec;
    ``channel`` picks the channel of a log that has several. The output path is checked before the log is read
    (ConfigError); a log that cannot be read strictly is a LogError naming the line; ``out`` is then untouched.
    """
    if fmt not in FORMATS:
        raise ConfigError(f"--format {fmt!r}: choose one of {', '.join(FORMATS)}")
    target = out_file(out, "--out")
    source = Path(log_path)
    try:
        same = target.exists() and source.exists() and os.path.samefile(target, source)
    except OSError:
        same = False
    if same:
        raise ConfigError(f"--out {out} is the log itself; write the {fmt.upper()} file beside it, "
                          f"e.g. --out {source.with_suffix(FORMATS[fmt])}")
    log, read = read_for_export(source, dbc, channel)
    frames = _Frames(log, read)
    _phase("read")
    result = ExportResult(
        path=target, format=fmt, frames=frames.n, messages=0, signals=0,
        decoded=sum(log.counts().values()), unknown_id=frames.unknown, undecodable=len(log.undecodable),
        error_frames=int(frames.error.sum()), fd_frames=int(frames.fd.sum()), crc_failures=len(log.crc_failures),
        without_signals=0)
    for problem in log.problems:  # why frames were not decoded, or decoded with a failing CRC
        if problem.kind in ("fd", "undecodable", "crc"):
            hint = ("; a log of `hil run --dbc fd` is exported with --dbc fd"
                    if problem.kind == "fd" and not log.codec.has_fd else "")
            result.notes.append(problem.message + hint)
    if log.truncated:
        result.notes.append(f"{source}: the last line is cut short (a recorder stopped mid-line); the "
                            f"{frames.n} frames before it are exported")
    with _atomic(target) as tmp:
        if fmt == "mf4":
            _write_mf4(tmp, log, frames, _dbc_file(dbc), result)
        elif fmt == "csv":
            _write_csv(tmp, log, frames, result)
        else:
            _write_vector(tmp, fmt, frames)
            result.without_signals = sum(len(ix) for name, ix in frames.decoded.items()
                                         if not log.codec.signal_names(name))
        result.size = tmp.stat().st_size
    return result
