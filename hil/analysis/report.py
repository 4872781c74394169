"""What a run's candump log says: frame counts and rates, tracking RMSE per channel, and the report plot.

Everything here is computed from ``candump.log`` alone, read once with :func:`hil.analysis.candump.load_log`
(the strict candump reader, decoded through the project's codec), never from the nodes' memory, so the figures
describe what went over the bus. RMSE pairing rule (:func:`hil.analysis.candump.tracking_rmse`): each WheelPressureN
sample is compared with the newest PressureDemandN (the rig's demand, BrakePressureDemand) at or before its
timestamp, over the scenario window: from the first demand frame with RigState run to the last demand frame
of the scenario (:func:`scenario_window`). Frames whose E2E CRC fails are left out of both, as a receiver discards
them (``samples_failing_crc`` counts the wheel frames left out). A log without demand frames (recorded before they
existed) is judged against the ECU's PressureRefN over the whole log instead, and the summary says which.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

from hil.analysis import candump
from hil.errors import LogError
from hil.wire.codec import Codec

__all__ = ["analyse", "demand_tracking", "plot_report", "scenario_window"]

RIG_RUN, RIG_END = 1, 2


def scenario_window(log: candump.Log) -> tuple[float, float] | None:
    """(t0, t1) of the rig's scenario in log time: the first BrakePressureDemand frame with RigState run, and
    one demand period after the last frame with RigState run (or the end frame). None if the rig never ran."""
    t, state = (log.series("RigState", checked=True) if "BrakePressureDemand" in log.counts()
                else (np.empty(0), np.empty(0)))
    running = np.nonzero((state == RIG_RUN) | (state == RIG_END))[0]
    if running.size == 0:
        return None
    t0 = float(t[running[0]])
    ends = np.nonzero(state == RIG_END)[0]
    if ends.size:
        t1 = float(t[ends[0]])
    else:
        t1 = float(t[running[-1]]) + 0.010
    return t0, t1


def demand_tracking(log: candump.Log, channels: int) -> dict[str, object] | None:
    """WheelPressureN against the newest PressureDemandN over :func:`scenario_window`; None without one."""
    window = scenario_window(log)
    if window is None:
        return None
    t0, t1 = window
    by_ch = [candump.tracking_rmse(log, f"WheelPressure{ch}", f"PressureDemand{ch}", t0=t0, t1=t1)
             for ch in range(1, channels + 1)]
    def in_window(ts: np.ndarray[Any, Any]) -> int:
        return int(np.count_nonzero((ts >= t0) & (ts <= t1)))

    n = in_window(log.messages("PlantPressures", checked=True))
    return {"window_s": [round(t0, 6), round(t1, 6)], "span_s": round(t1 - t0, 6), "channels": channels,
            "samples": n, "samples_failing_crc": in_window(log.messages("PlantPressures")) - n,
            "rmse_MPa_by_channel": by_ch, "rmse_MPa": float(np.mean(by_ch)),
            "reference": "PressureDemandN (BrakePressureDemand), newest at or before each sample"}


def _rate(ts: np.ndarray) -> float:
    return float((ts.size - 1) / (ts[-1] - ts[0])) if ts.size > 1 and ts[-1] > ts[0] else 0.0


def analyse(log: candump.Log | str | os.PathLike[str], channels: int, codec: Codec | None = None
            ) -> dict[str, object]:
    """Summary of one run's log: RMSE (mean and per channel), frame counts, rates and gaps per message."""
    if not isinstance(log, candump.Log):
        log = candump.load_log(log, codec)
    counts = {name: n for name, n in sorted(log.counts().items()) if n}
    tracking = demand_tracking(log, channels)
    by_ref = None
    if "EcuStatusA" in counts:
        by_ref = [candump.tracking_rmse(log, f"WheelPressure{ch}", f"PressureRef{ch}")
                  for ch in range(1, channels + 1)]
    if tracking is not None:
        by_ch = list(tracking["rmse_MPa_by_channel"])  # type: ignore[call-overload]
    elif by_ref is not None:
        by_ch = by_ref
    else:
        raise LogError("the log holds neither BrakePressureDemand nor EcuStatusA frames: nothing to "
                               "judge tracking against; record the whole bus")
    times = {name: log.messages(name) for name in counts}
    return {
        "rmse_MPa": float(np.mean(by_ch)),
        "rmse_MPa_by_channel": by_ch,
        "rmse_reference": "PressureDemand" if tracking is not None else "PressureRef (no demand frames in the log)",
        "tracking": tracking,
        "rmse_vs_ecu_ref_MPa_by_channel": by_ref,
        "frames": counts,
        "rates_hz": {name: round(_rate(ts), 2) for name, ts in times.items()},
        "max_gap_ms": {name: round(float(np.max(np.diff(ts))) * 1e3, 3) for name, ts in times.items() if ts.size > 1},
        "bad_frames": len(log.undecodable) + len(log.crc_failures),
        "unknown_ids": [hex(i) for i in log.unknown_ids],
        "error_frames": len(log.error_frames),
        "log_span_s": round(log.duration, 6),
        "log_problems": [p.message for p in log.problems],
    }


def plot_report(log: candump.Log | str | os.PathLike[str], out_png: str | os.PathLike[str], channels: int,
                title: str = "") -> None:
    """Pressures, references and coil currents from the log, one figure (matplotlib Agg)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if not isinstance(log, candump.Log):
        log = candump.load_log(log)
    fig, (ax_p, ax_i) = plt.subplots(2, 1, sharex=True, figsize=(9, 6.5))
    t, v = log.series("MasterPressure")
    ax_p.plot(t, v, color="0.6", lw=1.0, label="master")
    for ch in range(1, channels + 1):
        t, v = log.series(f"WheelPressure{ch}")
        (line,) = ax_p.plot(t, v, lw=1.0, label=f"wheel {ch}")
        t, v = log.series(f"PressureRef{ch}")
        ax_p.step(t, v, where="post", color=line.get_color(), ls="--", lw=0.8, label=f"ref {ch}")
        t, v = log.series(f"CoilCurrent{ch}")
        (cl,) = ax_i.plot(t, v, lw=1.0, label=f"coil {ch}")
        t, v = log.series(f"CoilCurrentCmd{ch}")
        ax_i.step(t, v, where="post", color=cl.get_color(), ls=":", lw=0.8, label=f"cmd {ch}")
    ax_p.set_ylabel("pressure [MPa]")
    ax_p.legend(ncol=4, fontsize=7, loc="upper left")
    ax_p.grid(alpha=0.3)
    ax_i.set_ylabel("coil current [mA]")
    ax_i.set_xlabel("time since first frame [s]")
    ax_i.legend(ncol=4, fontsize=7, loc="upper left")
    ax_i.grid(alpha=0.3)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(Path(out_png), dpi=110)
    plt.close(fig)
