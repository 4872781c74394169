"""`hil export`: a candump -L log as an MF4, BLF, ASC or CSV measurement file (layouts: docs/export.md)."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any

from hil.cli.common import dbc_path
from hil.files import out_file

FORMAT_NAMES = ("mf4", "blf", "asc", "csv")  #: hil.analysis.export.FORMATS, without importing it for --help


def add_subparser(sub: Any) -> None:
    p = sub.add_parser("export", help="a candump -L log as a measurement file: MF4 (decoded signals, units, the raw "
                       "frames and the DBC), BLF, ASC or CSV")
    p.add_argument("log", help="candump -L log file, e.g. out/run/candump.log")
    p.add_argument("--format", choices=FORMAT_NAMES,
                   help="mf4 | blf | asc | csv (default: the one --out's suffix names)")
    p.add_argument("--out", metavar="FILE",
                   help="file to write, atomically (default: LOG with the format's suffix, e.g. candump.mf4)")
    p.add_argument("--dbc", help="DBC to decode with: a file, or `fd` for the packaged CAN FD variant "
                   "(default: the packaged dbc/brake_hil.dbc)")
    p.add_argument("--channel", help="the channel to export from a log with several (default: the log's only one)")
    p.set_defaults(func=cmd_export)


def cmd_export(args: argparse.Namespace) -> int:
    """Export the log; print one line of what was written (and notes on stderr). Exit 0, or 2 with `error: ...`."""
    from hil.analysis.export import FORMATS, export_log, format_for

    fmt = format_for(args.format, args.out)
    out = args.out if args.out is not None else str(Path(args.log).with_suffix(FORMATS[fmt]))
    out_file(out, "--out", f"run{FORMATS[fmt]}")  # before any work: an unwritable --out is one line
    dbc = dbc_path(args)
    t0 = time.perf_counter()
    result = export_log(args.log, out, fmt, dbc, channel=args.channel)
    print(f"{result.text()}; in {time.perf_counter() - t0:.2f} s")
    for note in result.notes:
        print(f"note: {note}", file=sys.stderr)
    return 0
