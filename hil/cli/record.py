"""`hil record`: every frame on a bus into a candump -L log."""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path
from typing import Any

from hil.cli.common import bus_options, bus_spec, positive_duration, term_as_interrupt
from hil.errors import BusError, ConfigError, HilError


def add_subparser(sub: Any) -> None:
    p = sub.add_parser("record", help="write every frame on a bus to a candump -L log until Ctrl-C")
    p.add_argument("--out", default="candump.log", help="log file (default: ./candump.log)")
    p.add_argument("--duration", type=float, help="seconds to record (default: until Ctrl-C)")
    p.add_argument("--lockstep", action="store_true",
                   help="a lockstep run's log: simulated timestamps, sync frames left out, ends with the rig's run")
    p.add_argument("--dbc", help="DBC file of the run (--lockstep takes the plant's tick from it)")
    p.add_argument("--sync-timeout", type=float, default=30.0,
                   help="with --lockstep: seconds without a frame, once the run began, before giving up")
    bus_options(p)
    p.set_defaults(func=cmd_record)


@term_as_interrupt
def cmd_record(args: argparse.Namespace) -> int:
    import can

    from hil.nodes import RecorderNode
    from hil.run.buses import open_bus

    duration = positive_duration(args.duration, None)
    if not str(args.out).strip():
        raise ConfigError("--out '': give a log file, e.g. --out run.log")
    spec = bus_spec(args, may_start_broker=False)
    if spec.kwargs.get("interface") == "socketcan":
        spec.kwargs["fd"] = True  # a recorder hears everything: without it the kernel hides CAN FD frames
    out = Path(args.out)
    if out.parent and not out.parent.exists():
        raise ConfigError(f"--out {out}: directory {out.parent} does not exist; create it first")
    if args.lockstep:
        import math

        if duration is not None:
            raise ConfigError("hil record --lockstep ends with the rig's run; drop --duration")
        if not (math.isfinite(args.sync_timeout) and args.sync_timeout > 0):  # before the log is opened
            raise ConfigError(f"--sync-timeout {args.sync_timeout}: give a positive, finite number of seconds, "
                              "e.g. 30")
        return _record_lockstep(args, spec, out)
    with open_bus(spec.kwargs, connect_timeout=args.connect_timeout) as bus:
        end = None if duration is None else time.monotonic() + duration
        from hil.bus.local import dead_reason

        writer, keep = _open_log(out)
        gaps = _Gaps()
        rec = RecorderNode(bus, writer, extra=(gaps,))
        print(f"recording {spec.text()} -> {out}; "
              + ("Ctrl-C to stop" if duration is None else f"for {duration:g} s (Ctrl-C stops it sooner)"),
              file=sys.stderr, flush=True)
        failure: HilError | None = None
        write_error: OSError | None = None
        try:
            while end is None or time.monotonic() < end:
                rec.drain(0.1)
        except KeyboardInterrupt:
            pass
        except can.CanError as err:
            failure = BusError(f"recording stopped after {rec.frames} frames: {dead_reason(bus) or err}")
        except OSError as err:  # a full disk: the log is cut back to whole lines below
            write_error = err
        finally:
            write_error = _close_log(writer, write_error)
            if write_error is not None:  # the log is cut back whatever else went wrong; the first failure is said
                failure = failure or _write_failure(out, keep, write_error, f" after {rec.frames} frames received")
            if keep >= 0:
                os.close(keep)
        from hil.bus.kernel import socket_drops

        drops = socket_drops(bus)
    if failure is not None:
        raise failure
    print(f"{rec.frames} frames received -> {out}", file=sys.stderr)
    if drops:
        print(f"the socket's receive queue overran: the kernel dropped {drops} frame(s) this recorder never saw; "
              "the log has holes (a faster disk, or a larger net.core.rmem_default, helps)", file=sys.stderr)
        return 1
    link = getattr(bus, "link_stats", None)
    stats = link() if callable(link) else {}
    if stats.get("outages"):
        # the link's own down time can be far shorter than the hole: a broker drops a recorder that stopped
        # reading only after seconds, and the recorder then reconnects at once; the log's longest gap says more
        hole = (f"; the log's longest gap is {gaps.longest:.3f} s, after the frame of {gaps.after:.6f}"
                if gaps.longest > 0 else "")
        print(f"the bus was lost {stats['outages']} time(s), the link down {stats.get('outage_s', 0):.3f} s in "
              f"all{hole}: the log has a hole (frames sent meanwhile were not recorded)", file=sys.stderr)
        return 1
    return 0


class _Gaps:
    """The longest gap between the timestamps of consecutive recorded frames (a listener of the recorder)."""

    def __init__(self) -> None:
        self.last: float | None = None
        self.longest = 0.0
        self.after = 0.0  #: the timestamp of the frame the longest gap follows

    def on_message_received(self, msg: Any) -> None:
        t = msg.timestamp
        if self.last is not None and t - self.last > self.longest:
            self.longest, self.after = t - self.last, self.last
        self.last = t


def _record_lockstep(args: argparse.Namespace, spec: Any, out: Path) -> int:
    import can

    from hil.cli.common import dbc_path
    from hil.run.buses import open_bus
    from hil.run.busstep import Link, record_lockstep
    from hil.sim.kernel import Schedule
    from hil.wire.codec import Codec, load_database

    sched = Schedule.from_codec(Codec(load_database(dbc_path(args))))
    with open_bus(spec.kwargs, connect_timeout=args.connect_timeout) as bus:
        writer, keep = _open_log(out)

        def write(msg: can.Message) -> None:
            msg.channel = None
            msg.is_rx = True
            writer.on_message_received(msg)

        from hil.wire.dbcfile import dbc_fingerprint

        link = Link(bus, sched.tick, timeout=args.sync_timeout, every=sched.every,
                    fingerprint=dbc_fingerprint(args.dbc), role="recorder")
        print(f"recording a lockstep run on {spec.text()} -> {out}; start the rig and the ECU now",
              file=sys.stderr, flush=True)
        write_error: OSError | None = None
        try:
            frames = record_lockstep(link, write, sched.every, start_timeout=float("inf"), flush=writer.file.flush)
        except can.CanError as err:
            raise BusError(f"recording stopped: the bus failed ({err}); the log keeps what came before") from err
        except OSError as err:  # a full disk: the log is cut back to whole lines below
            write_error = err
        finally:
            write_error = _close_log(writer, write_error)
            failure = None if write_error is None else _write_failure(out, keep, write_error, "")
            if keep >= 0:
                os.close(keep)
        if failure is not None:
            raise failure from write_error
        from hil.bus.kernel import socket_drops

        drops = socket_drops(bus)
    print(f"{frames} frames -> {out} (simulated time, {link.tick_done + 1} plant ticks)", file=sys.stderr)
    if drops:
        print(f"error: the kernel dropped {drops} frame(s) at this recorder's socket: the log has holes",
              file=sys.stderr)
        return 1
    if link.sync_gaps:
        print(f"error: {link.sync_gaps} lockstep sync frame(s) were lost (or the recorder joined late): the log "
              "has holes", file=sys.stderr)
        return 1
    return 0


def _open_log(out: Path) -> tuple[Any, int]:
    """The candump writer on ``out`` and a second descriptor of the same file, opened for reading and writing, kept
    to repair the log after the writer failed (the writer's own is write-only, and closed by then); -1 where the
    file cannot be opened so."""
    import fcntl
    import stat

    from hil.nodes.recorder import CandumpWriter

    try:
        regular = stat.S_ISREG(os.stat(out).st_mode)
    except FileNotFoundError:
        regular = True  # a new file
    except OSError:
        regular = False  # the writer's open below says what is wrong
    keep = -1
    if regular:  # (a FIFO or a device is written only: opened read-write it would not wait for its reader)
        try:  # the writer's descriptor is write-only: this one can read the tail back, and holds the file's lock
            keep = os.open(out, os.O_RDWR | os.O_CREAT | getattr(os, "O_CLOEXEC", 0), 0o666)
        except OSError:  # a write-only file: it cannot be repaired (nor locked), only written
            keep = -1
    if keep >= 0:
        try:  # before the writer empties the file: a second recorder on it must not cut the first's log
            fcntl.flock(keep, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(keep)
            raise ConfigError(f"--out {out}: another recorder is writing this log now; give this one another "
                              "file") from None
        except OSError:  # no locks on this file system (ENOLCK): recorded unlocked
            pass
    try:
        writer = CandumpWriter(str(out), channel="vcan0")
    except OSError as err:
        if keep >= 0:
            os.close(keep)
        raise ConfigError(f"--out {out}: cannot write the log ({err.strerror or err}); choose another") from err
    return writer, keep


def _close_log(writer: Any, error: OSError | None) -> OSError | None:
    """Flush and close the writer; returns the first write error (the one given, or the close's own)."""
    try:
        writer.stop()  # after a failed write this flushes the rest again, fails again and still closes the file
    except OSError as err:
        return error or err
    return error


def _write_failure(out: Path, keep: int, err: OSError, when: str) -> ConfigError:
    """The one-line error of a log that could not be written (a full disk), after cutting the file back to its
    last whole line: a write that fills the disk stops in the middle of a line, and a cut line is no frame."""
    from hil.files import cut_to_whole_lines

    why = err.strerror or str(err)
    try:
        if keep < 0:
            raise OSError(9, "not open for reading")
        lines = cut_to_whole_lines(keep)
    except OSError as cut:
        return ConfigError(f"--out {out}: writing the log failed{when} ({why}), and its last line could not be cut "
                           f"back ({cut.strerror or cut}): the last line may be incomplete; free space or choose "
                           "another --out")
    return ConfigError(f"--out {out}: writing the log failed{when} ({why}); the file keeps the first {lines} "
                       "frames, whole lines (what came after is lost); free space or choose another --out")
