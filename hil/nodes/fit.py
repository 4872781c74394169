"""A straight line through the ECU's newest readings, evaluated at the newest one (hil.nodes.ecu)."""

from __future__ import annotations

from collections import deque
from typing import Any

__all__ = ["FIT_MAX_STEP_MPA", "default_fit_frames", "line_at_newest"]

#: the fit averages sensor noise; frames coarser than this carry their own rounding instead [MPa]
FIT_MAX_STEP_MPA = 0.001


def default_fit_frames(codec: Any, window_s: float, pp_period: float) -> int:
    """The law's input window (``window_s``, the controller's) in frames, when the frames carry the sensors'
    resolution; else 1.

    Measured (tracking, lockstep, smc-lpd, seed 0, true pressure): CAN FD (0.25 kPa) 5.77e-3 newest
    reading, 4.90e-3 fitted; classic (10 kPa wheel step) 7.49e-3 newest, 8.20e-3 fitted: a line through
    a staircase of 10-kPa steps only spreads the rounding.
    """
    step = codec.database.get_message_by_name("PlantPressures").get_signal_by_name("WheelPressure1").scale
    if window_s <= 0.0 or step > FIT_MAX_STEP_MPA:
        return 1
    return max(1, int(round(window_s / pp_period)))


def line_at_newest(recent: deque[tuple[float, list[float]]], horizon_s: float) -> list[float] | None:
    """Least-squares line per column of ``recent`` ((bus time, [values...]) oldest first), each evaluated at
    the newest reading's time: the sensor noise averaged down without the lag of a mean. Readings older than
    ``horizon_s`` before the newest are dropped from ``recent`` first (frames that stopped and came back leave
    older ones behind). None when fewer than three readings are left or their times do not spread."""
    if len(recent) < 3:
        return None
    t0 = recent[-1][0]
    while recent and not -horizon_s <= recent[0][0] - t0 <= 0.0:
        recent.popleft()
    if len(recent) < 3:
        return None
    ts = [t - t0 for t, _ in recent]
    m = len(ts)
    tm = sum(ts) / m
    sxx = sum((t - tm) ** 2 for t in ts)
    if not sxx > 0.0:
        return None
    out = []
    for j in range(len(recent[-1][1])):
        ys = [v[j] for _, v in recent]
        ym = sum(ys) / m
        b = sum((t - tm) * (y - ym) for t, y in zip(ts, ys)) / sxx
        out.append(ym + b * (0.0 - tm))
    return out
