"""`hil check-log`: a candump -L log read strictly and judged."""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any

from hil.cli.common import MAX_CHANNELS, dbc_path
from hil.errors import ConfigError


def add_subparser(sub: Any) -> None:
    p = sub.add_parser("check-log", help="read a candump -L log: frames, E2E failures, lost frames, unknown IDs")
    p.add_argument("log", help="candump -L log file")
    p.add_argument("--dbc", help="DBC file (default: the packaged dbc/brake_hil.dbc)")
    p.add_argument("--channels", type=int,
                   help="channels to judge tracking on (default: those the rig sent a non-zero demand for)")
    p.add_argument("--max-rmse", type=float, metavar="MPA",
                   help="also judge tracking: a channel whose RMSE against the demand is above MPA is a problem "
                        "(exit 1), as is a log without a scenario's demand to judge it on")
    p.set_defaults(func=cmd_check_log)


def cmd_check_log(args: argparse.Namespace) -> int:
    """Summarise a candump log: frames per message, CRC failures, lost frames, unknown IDs, error frames.

    Exit 0 only for a clean log; 1 when it has problems (malformed or cut-short lines, time out of order,
    several channels, FD frames, undecodable frames, CRC failures, frames missing by the alive counters, gaps
    longer than the counter can count (14 cycles), frames of IDs the DBC does not define (the project's own
    soak and lockstep sync frames excepted), error frames; with ``--max-rmse``, a channel tracking worse than it
    or no demand to judge: listed under ``problems``, verdict ``problems``);
    2 (a HilError) when it cannot be read at all.
    """
    import math

    from hil.analysis.candump import load_log
    from hil.run.faultmatrix import frame_accounting

    max_rmse = args.max_rmse
    if max_rmse is not None and not (math.isfinite(max_rmse) and max_rmse > 0):
        raise ConfigError(f"--max-rmse {max_rmse:g}: give the largest tracking RMSE to accept, in MPa, above 0 "
                          "(e.g. --max-rmse 0.02)")
    dbc = dbc_path(args)
    log = load_log(args.log, dbc, strict=False)  # every malformed line a problem, not the end of the read
    if not len(log.frames) and not log.problems:
        from hil.errors import LogError

        raise LogError(f"{args.log}: holds no frame at all (an empty file); nothing to check: record a run first, "
                       "e.g. `hil record --out run.log`")
    acc = frame_accounting(log, clock=False)  # any log: a sender's overrun is a gap, not a loss
    import numpy as np

    from hil.wire import e2e
    from hil.wire.codec import Codec, load_database

    codec = Codec(load_database(dbc))
    codec_cycle = {n: codec.cycle_time_s(n) for n in codec.message_names}
    out = {
        "log": str(args.log),
        "channel": log.channel,
        "frames": len(log.frames),
        "duration_s": round(log.duration, 6),
        "by_message": acc["by_message"],
        "lost_by_counter": acc["lost"],
        "gaps_over_7_cycles": acc["long_gaps"],
        "duplicated": acc["duplicated"],
        "reordered": acc["reordered"],
        "crc_failures": len(log.crc_failures),
        "undecodable": len(log.undecodable),
        "unknown_ids": [hex(i) for i in log.unknown_ids],
        "error_frames": len(log.error_frames),
    }
    if not log.out_of_order:  # rates are meaningless on a log whose time runs backwards (a problem below)
        times = {n: log.messages(n) for n, count in log.counts().items() if count > 1}
        out["rates_hz"] = {n: round((t.size - 1) / (t[-1] - t[0]), 2) for n, t in times.items() if t[-1] > t[0]}
    from hil.analysis.report import demand_tracking

    channels = args.channels
    if channels is None:
        channels = 1
        if log.counts().get("BrakePressureDemand"):
            for ch in range(1, MAX_CHANNELS + 1):
                if (log.series(f"PressureDemand{ch}")[1] > 0).any():
                    channels = ch
    if not 1 <= channels <= MAX_CHANNELS:
        raise ConfigError(f"--channels {channels}: give 1..{MAX_CHANNELS}")
    # None: the log has no running scenario's demand, or (a problem below) its time runs backwards
    from hil.analysis.candump import Problem
    from hil.errors import LogError

    problems = list(log.problems)
    try:
        out["tracking"] = None if log.out_of_order else demand_tracking(log, channels)
    except LogError as err:
        if not problems:
            raise
        # e.g. a CAN FD log read with the classic DBC: its problems (listed) say why nothing decodes
        out["tracking"] = None
        problems.append(Problem("tracking", None, f"tracking not judged: {err}", 0))
    if not log.out_of_order:  # what the log shows of the run: the scenario, its senders, the ECU, the timing
        from hil.analysis.runlog import run_problems

        problems += run_problems(log, codec, channels)
    if max_rmse is not None:  # the user's threshold: tracking judged against it, channel by channel
        out["max_rmse_MPa"] = max_rmse
        tracking = out["tracking"]
        if tracking is None:
            problems.append(Problem("tracking_rmse", None, f"--max-rmse {max_rmse:g} MPa: tracking not judged (no "
                                    "scenario's demand in the log, or its time runs backwards)", 1))
        else:
            for ch, rmse in enumerate(tracking["rmse_MPa_by_channel"], 1):
                if not rmse <= max_rmse:  # (NaN, no samples in the window, is above too)
                    problems.append(Problem("tracking_rmse", None, f"channel {ch}: tracking RMSE {rmse:.4f} MPa "
                                            f"is above --max-rmse {max_rmse:g} MPa", 1))
    # bus facts, not faults of the log file (Log.problems), but not a clean bus either: `hil run` calls a run
    # with them degraded, and so does this verdict
    from hil.nodes.base import SOAK_IDS
    from hil.wire.sync import SYNC_IDS

    # the project's own test frames are no foreign sender: `hil soak`'s sequence frames, the lockstep sync frames
    own = {*SOAK_IDS.values(), *SYNC_IDS}
    foreign = [i for i in log.unknown_ids if i not in own]
    if foreign:
        problems.append(Problem("unknown_ids", None, f"frames of {len(foreign)} ID(s) the DBC does not "
                                f"define: {', '.join(hex(i) for i in foreign[:10])}"
                                + (" ..." if len(foreign) > 10 else "") + " (another sender on the bus?)",
                                len(foreign)))
    if len(log.error_frames):
        first = log.error_frames[0]
        problems.append(Problem("error_frames", None, f"{len(log.error_frames)} error frame(s) on the bus, the "
                                f"first at t={first.t:.6f} s", len(log.error_frames)))
    for what in ("duplicated", "reordered"):
        if acc[what]:  # frames the alive counters show twice or out of order: a second sender, or a bad log
            problems.append(Problem(what, None, f"{acc[what]} frame(s) {what} by the alive counters (a second "
                                    "sender of the same messages, or a log spliced together)", int(acc[what])))

    for name, block in ([] if log.out_of_order else acc["by_message"].items()):
        # (not judged on a log out of time order: that is its problem, and the counters' sequence means nothing)
        # frames the alive counters prove missing, and gaps too long for a 4-bit counter to tell: either a
        # sender that stopped or frames lost; the log alone cannot say which, so it is not a clean log
        cycle = codec_cycle.get(name)
        if block.get("lost"):
            problems.append(Problem("lost", None, f"{name}: {block['lost']} frame(s) missing by the alive counter",
                                    int(block["lost"])))
        ts = log.messages(name)
        if cycle and ts.size > 1:
            # the 4-bit alive counter (0..14) counts up to 14 missing frames; past that it cannot tell a sender
            # that paused from frames that were lost, so such a gap is a problem of the log
            gaps = np.diff(ts)
            blind = int(np.count_nonzero(gaps > (e2e.COUNTER_MAX + 0.5) * cycle))
            if blind:
                worst = int(np.argmax(gaps))
                problems.append(Problem(
                    "gap", None, f"{name}: {blind} gap(s) longer than {e2e.COUNTER_MAX} cycles of {cycle * 1e3:g} ms, "
                    f"the longest {gaps[worst] * 1e3:.1f} ms at t={ts[worst]:.6f} s (frames lost, or the sender "
                    "stopped: the alive counter cannot tell)", blind))
    out["problems"] = [p.as_dict() for p in problems]
    out["verdict"] = "problems" if problems else "ok"
    print(json.dumps(out, indent=2))
    for p in problems[:20]:
        print(f"problem: {p.message}", file=sys.stderr)
    if len(problems) > 20:
        print(f"problem: ... {len(problems) - 20} more in the JSON", file=sys.stderr)
    return 1 if problems else 0
