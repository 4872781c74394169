"""A straight line through the ECU's newest readings, evaluated at the newest one (hil.nodes.ecu)."""

from __future__ import annotations

from collections import deque

__all__ = ["line_at_newest"]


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
