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

from hil.analysis.assertions import (
    Assertions,
    assert_cycle_time,
    assert_latency,
    assert_no_error_frames,
    assert_no_unknown_ids,
    assert_signal_in_band,
    assert_tracking_rmse,
    command_to_response_latency,
    cycle_stats,
    tracking_rmse,
)
from hil.analysis.log import Log, load_log, open_writer
from hil.analysis.logfile import CAN_EFF_FLAG, MAX_LINE, Frame, Problem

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
