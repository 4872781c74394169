"""`hil calibrate`: eq (21) measured through CAN, acting as the ECU; writes TABLE.json."""

from __future__ import annotations

import argparse
import os
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from ecu.calibration import CalibrationTable
from hil.errors import ConfigError
from hil.run.calibrate import (
    DEFAULT_CURRENTS_MA,
    CalibrateNode,
    CalibrationAborted,
    check_settings,
    fit_channels,
    write_table,
)
from hil.wire.codec import Codec


def _currents(items: Sequence[str] | None) -> list[float]:
    if not items:
        return list(DEFAULT_CURRENTS_MA)
    out = []
    for item in items:
        for part in str(item).replace(",", " ").split():
            try:
                v = float(part)
            except ValueError:
                raise ConfigError(f"--currents {part!r}: give currents in mA, e.g. --currents 230 190 150 110"
                                  ) from None
            out.append(v)
    return out


def add_subparser(sub: Any) -> None:
    """``hil calibrate``; found by :data:`hil.cli.COMMANDS`."""
    from hil.cli.common import bus_options

    p = sub.add_parser(
        "calibrate",
        help="calibrate eq (21) through CAN against the plant on the bus (acts as the ECU); writes TABLE.json",
        description="Runs the calibration sweep of Figs 7/14 through CAN as the ECU on the bus (no other ECU may "
        "run) against the plant there, e.g. `hil plant --scenario calibration`: the highest current on every "
        "coil until the master pressure holds, then each current highest to lowest, ramped to and held until "
        "the drop MasterPressure - WheelPressureN settles; fits eq (21) per channel and writes the table "
        "`hil ecu --table` reads. Nothing is written if the sweep does not complete.",
    )
    p.add_argument("--channels", type=int, required=True, help="valve channels to calibrate, 1..4")
    p.add_argument("--out", required=True, metavar="TABLE.json", help="table file to write")
    p.add_argument("--currents", nargs="+", metavar="MA",
                   help="coil currents of the sweep in mA, swept highest to lowest (default: "
                   f"{' '.join(f'{c:g}' for c in DEFAULT_CURRENTS_MA)})")
    p.add_argument("--hold", type=float, default=2.5, metavar="S",
                   help="longest hold of one current when the drop does not settle (default: 2.5)")
    p.add_argument("--min-hold", type=float, default=0.4, metavar="S",
                   help="shortest hold of one current, >= 0.3 (default: 0.4)")
    p.add_argument("--ramp", type=float, default=0.2, metavar="S",
                   help="ramp from one current to the next over this long; 0 steps (default: 0.2)")
    p.add_argument("--timeout", type=float, default=10.0, metavar="S",
                   help="give up when no valid PlantPressures arrive within this (default: 10)")
    p.add_argument("--master-timeout", type=float, default=30.0, metavar="S",
                   help="give up when the master pressure has not risen and held within this (default: 30)")
    p.add_argument("--dbc", help="DBC file (default: the packaged dbc/brake_hil.dbc); checked before anything runs")
    p.add_argument("--no-fifo", action="store_true", help="do not ask for SCHED_FIFO (same as HIL_NO_FIFO=1)")
    bus_options(p)
    p.set_defaults(func=cmd_calibrate)


def _check_out(path: str) -> Path:
    out = Path(path)
    parent = out.parent if str(out.parent) else Path(".")
    if out.is_dir():
        raise ConfigError(f"--out {out}: is a directory; give a file name, e.g. --out {out / 'table.json'}")
    if not parent.is_dir():
        raise ConfigError(f"--out {out}: directory {parent} does not exist; create it first")
    if not os.access(parent, os.W_OK):
        raise ConfigError(f"--out {out}: directory {parent} is not writable; choose another")
    return out


def cmd_calibrate(args: argparse.Namespace) -> int:
    from hil.cli.common import bus_spec, dbc_path
    from hil.run.buses import open_bus
    from hil.run.interrupts import sigterm_as_interrupt
    from hil.run.rt import PeriodicLoop
    from hil.wire.codec import load_database

    out = _check_out(args.out)
    _, currents = check_settings(args.channels, _currents(args.currents), args.min_hold, args.hold, args.ramp,
                                 args.timeout, args.master_timeout)
    dbc = dbc_path(args)
    codec = Codec(load_database(dbc))
    spec = bus_spec(args, may_start_broker=False)

    def say(text: str) -> None:
        print(f"calibrate: {text}", file=sys.stderr, flush=True)

    with sigterm_as_interrupt(), open_bus(spec.kwargs, connect_timeout=args.connect_timeout) as bus:
        node = CalibrateNode(bus, codec, args.channels, currents, min_hold_s=args.min_hold,
                             max_hold_s=args.hold, ramp_s=args.ramp, data_timeout_s=args.timeout,
                             master_timeout_s=args.master_timeout, progress=say)
        say(f"{args.channels} channel(s), currents {', '.join(f'{c:g}' for c in node.currents_mA)} mA; on "
            f"{spec.text()}; acting as the ECU (no other ECU may run); Ctrl-C aborts (nothing is written)")
        loop = PeriodicLoop(node.period, name="calibrate")

        def on_start(start_ns: int) -> None:  # the node's time 0 is the loop's first deadline, in wall time
            node.epoch = time.time() - (time.perf_counter_ns() - start_ns) * 1e-9

        try:
            loop.run(lambda k, t: node.step(t), on_start=on_start)
        except KeyboardInterrupt:
            if node.phase not in ("stop", "done") or node.error is not None:
                node.abort(node.t, CalibrationAborted(
                    f"interrupted at {node.where() if node.phase != 'wait_data' else 'the start'}"))
            t = node.t
            try:  # the off commands, so the valves are not left energised until the plant's timeout
                while node.phase != "done":
                    t += node.period
                    node.step(t)
                    time.sleep(node.period)
            except KeyboardInterrupt:
                pass
        if node.error is not None:
            raise type(node.error)(f"calibration aborted, nothing written to {out}: {node.error}")
        try:
            fits = fit_channels(node.points, node.n)
        except ConfigError as err:
            raise ConfigError(f"nothing written to {out}: {err}") from None
        for f in fits:
            table: CalibrationTable = f["table"]
            say(f"channel {f['channel']}: i = {table.slope_mA_per_MPa:.3f} mA/MPa * dp + "
                f"{table.offset * 1e3:.3f} mA ({len(f['used'])} points, {len(f['excluded'])} excluded, "
                f"residual {f['residual_MPa'] * 1e3:.2f} kPa RMS)")
        unsettled = [p.current_mA for p in node.points if not all(p.settled)]
        if unsettled:
            say(f"warning: not settled within --hold {node.max_hold_s:g} s at "
                f"{', '.join(f'{c:g}' for c in unsettled)} mA (fitted all the same; see 'settled' in the table)")
        write_table(out, fits, node, {"channels_calibrated": node.n, "bus": spec.describe()})
    print(f"wrote {out} ({node.n} channel(s), {node.temperature_C} degC, master {node.master_MPa:.3f} MPa)",
          file=sys.stderr)
    return 0
