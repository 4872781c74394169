"""The assertions on a read log: cycle times, signal bands, tracking, latency, bus hygiene; each one fails
with an account a person can act on."""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from hil.analysis.log import Log, assert_time_order, require_time_order
from hil.analysis.logfile import CAN_EFF_FLAG, FLAG_ERROR, Array, Frame
from hil.errors import LogError


def _limit(what: str, value: float | None, *, zero: bool = False, none: bool = False) -> None:
    """A bound an assertion is given must be a finite number > 0 (>= 0 with ``zero``; None with ``none``):
    against NaN every comparison is false, and an assertion written ``x > bound`` would pass whatever it saw."""
    if value is None and none:
        return
    ok = isinstance(value, (int, float, np.floating, np.integer)) and not isinstance(value, bool) \
        and math.isfinite(value) and (value >= 0 if zero else value > 0)
    if not ok:
        raise ValueError(f"{what}={value!r}: give a finite number {'>= 0' if zero else '> 0'}"
                         + (" (or None)" if none else ""))


def _window(t: Array, t0: float | None, t1: float | None) -> np.ndarray[Any, np.dtype[np.bool_]]:
    mask = np.ones(t.shape, dtype=bool)
    if t0 is not None:
        mask &= t >= t0
    if t1 is not None:
        mask &= t <= t1
    return mask


def _span(t0: float | None, t1: float | None) -> str:
    if t0 is None and t1 is None:
        return "in the whole log"
    lo = "start" if t0 is None else f"t={t0:.4f} s"
    hi = "end" if t1 is None else f"t={t1:.4f} s"
    return f"between {lo} and {hi}"


def _ms(seconds: float) -> str:
    return f"{seconds * 1e3:.3f} ms"


def _with_unit(value: float, unit: str) -> str:
    return f"{value:.6g} {unit}".rstrip()


def cycle_stats(
    log: Log, message: str, window: tuple[float | None, float | None] | None = None
) -> dict[str, float]:
    """Statistics of the gaps between consecutive frames of ``message``.

    Returns ``count`` (frames), ``mean``, ``min``, ``max``, ``std`` (seconds; NaN with fewer than two
    frames), ``rate_hz`` and ``worst_gap_at`` (time of the frame that ends the longest gap). Raises
    :class:`LogError` on a log out of time order (``Log.out_of_order``): its gaps would be wrong.
    """
    require_time_order(log, f"the cycle time of {message}")
    t = log.messages(message)
    if window is not None:
        t = t[_window(t, *window)]
    if len(t) < 2:
        nan = float("nan")
        return {
            "count": len(t),
            "mean": nan,
            "min": nan,
            "max": nan,
            "std": nan,
            "rate_hz": nan,
            "worst_gap_at": nan,
        }
    gaps = np.diff(t)
    worst = int(np.argmax(gaps))
    mean = float(gaps.mean())
    return {
        "count": len(t),
        "mean": mean,
        "min": float(gaps.min()),
        "max": float(gaps.max()),
        "std": float(gaps.std()),
        "rate_hz": 1.0 / mean if mean > 0 else float("inf"),
        "worst_gap_at": float(t[worst + 1]),
    }


def assert_cycle_time(
    log: Log,
    message: str,
    period_s: float,
    tol_frac: float = 0.02,
    jitter_max_s: float | None = None,
    window: tuple[float | None, float | None] | None = None,
    max_gap_s: float | None = None,
) -> dict[str, float]:
    """Assert the mean period of ``message`` is ``period_s`` within ``tol_frac``; optionally bound the jitter
    (standard deviation of the gaps) and the longest single gap. Returns :func:`cycle_stats`.
    """
    _limit("period_s", period_s)
    _limit("tol_frac", tol_frac, zero=True)
    _limit("jitter_max_s", jitter_max_s, zero=True, none=True)
    _limit("max_gap_s", max_gap_s, none=True)
    assert_time_order(log, f"{message} cycle time")
    stats = cycle_stats(log, message, window)
    where = _span(*(window or (None, None)))
    if stats["count"] < 2:
        raise AssertionError(
            f"{message} cycle time: expected a frame every {_ms(period_s)}, but the log has "
            f"{stats['count']} frame(s) of it {where}; is the sender running?"
        )
    failures = []
    error = (stats["mean"] - period_s) / period_s
    if not abs(error) <= tol_frac:  # written so that a NaN mean fails
        failures.append(
            f"mean period {_ms(stats['mean'])} is {100 * error:+.2f} % off (allowed ±{100 * tol_frac:g} %)"
        )
    if jitter_max_s is not None and not stats["std"] <= jitter_max_s:
        failures.append(f"jitter (std) {_ms(stats['std'])} exceeds {_ms(jitter_max_s)}")
    if max_gap_s is not None and not stats["max"] <= max_gap_s:
        failures.append(f"longest gap {_ms(stats['max'])} exceeds {_ms(max_gap_s)}")
    if failures:
        raise AssertionError(
            f"{message} cycle time: expected {_ms(period_s)}; " + "; ".join(failures) + ".\n"
            f"  seen {where}: {stats['count']} frames, mean {_ms(stats['mean'])} "
            f"({stats['rate_hz']:.2f} Hz), "
            f"min {_ms(stats['min'])}, max {_ms(stats['max'])}, jitter (std) {_ms(stats['std'])}\n"
            f"  worst gap {_ms(stats['max'])} ending at t={stats['worst_gap_at']:.6f} s"
        )
    return stats


def assert_signal_in_band(
    log: Log, signal: str, lo: float, hi: float, t0: float | None = None, t1: float | None = None
) -> None:
    """Assert every sample of ``signal`` between ``t0`` and ``t1`` lies in [lo, hi] (NaN never does)."""
    assert_time_order(log, f"{signal} in [{lo:g}, {hi:g}]")
    t, v = log.series(signal, checked=True)  # a corrupt frame carries no value
    mask = _window(t, t0, t1)
    t, v = t[mask], v[mask]
    unit = log.unit(signal)
    if len(t) == 0:
        raise AssertionError(
            f"{signal}: expected samples in [{lo:g}, {hi:g}] {unit} {_span(t0, t1)}, but there are none; "
            "the message is missing from the log or the window is wrong"
        )
    bad = ~((v >= lo) & (v <= hi))
    if bad.any():
        first = int(np.argmax(bad))
        distance = np.where(bad, np.maximum(lo - v, v - hi), -np.inf)
        distance = np.where(np.isnan(v), np.inf, distance)
        worst = int(np.argmax(distance))
        raise AssertionError(
            f"{signal}: expected within [{lo:g}, {hi:g}] {unit} {_span(t0, t1)}; "
            f"{int(bad.sum())} of {len(v)} samples are outside.\n"
            f"  first at t={t[first]:.6f} s: {_with_unit(v[first], unit)}\n"
            f"  worst at t={t[worst]:.6f} s: {_with_unit(v[worst], unit)}"
        )


def _reference(log: Log, reference: str | tuple[Array, Array]) -> tuple[Array, Array, str]:
    if isinstance(reference, str):
        rt, rv = log.series(reference, checked=True)
        return rt, rv, reference
    rt, rv = (np.asarray(a, dtype=float) for a in reference)
    if rt.shape != rv.shape or rt.ndim != 1:
        raise LogError("reference must be a signal name or a pair of equal-length 1-D arrays (t, v)")
    if len(rt) > 1 and not (np.diff(rt) >= 0).all():
        raise LogError("the reference times are not in ascending order; sort (t, v) by t first")
    return rt, rv, "the given reference"


def _tracking_errors(
    log: Log, signal: str, reference: str | tuple[Array, Array], t0: float | None, t1: float | None
) -> tuple[Array, Array, str]:
    require_time_order(log, f"tracking {signal}")
    t, v = log.series(signal, checked=True)  # a frame that fails its CRC carries no reading
    rt, rv, ref_name = _reference(log, reference)
    mask = _window(t, t0, t1)
    t, v = t[mask], v[mask]
    # Sample and hold: each sample is compared with the newest reference value at or before it.
    index = np.searchsorted(rt, t, side="right") - 1
    held = index >= 0
    if not held.any():
        raise LogError(
            f"{log.path}: no sample of {signal} {_span(t0, t1)} has a reference value ({ref_name}) at or "
            "before it; check the window and that both signals are in the log"
        )
    return t[held], v[held] - rv[index[held]], ref_name


def tracking_rmse(
    log: Log,
    signal: str,
    reference: str | tuple[Array, Array],
    t0: float | None = None,
    t1: float | None = None,
) -> float:
    """Root-mean-square of ``signal`` minus ``reference`` (a signal name or (t, v) arrays) on the signal's
    timestamps, the reference held from its newest sample. Samples before the first reference are skipped, and
    so are frames whose E2E CRC fails (as a receiver discards them; they are in ``log.crc_failures``).
    """
    _, err, _ = _tracking_errors(log, signal, reference, t0, t1)
    return float(np.sqrt(np.mean(err**2)))


def assert_tracking_rmse(
    log: Log,
    signal: str,
    reference: str | tuple[Array, Array],
    max_rmse: float,
    t0: float | None = None,
    t1: float | None = None,
) -> float:
    """Assert :func:`tracking_rmse` is at most ``max_rmse``; returns the RMSE."""
    assert_time_order(log, f"{signal} tracking")
    t, err, ref_name = _tracking_errors(log, signal, reference, t0, t1)
    rmse = float(np.sqrt(np.mean(err**2)))
    if not rmse <= max_rmse:
        unit = log.unit(signal)
        worst = int(np.nanargmax(np.abs(err))) if not np.isnan(err).all() else 0
        raise AssertionError(
            f"{signal} tracking {ref_name}: expected RMSE <= {_with_unit(max_rmse, unit)}, "
            f"seen {_with_unit(rmse, unit)} over {len(err)} samples {_span(t0, t1)}.\n"
            f"  largest error {_with_unit(err[worst], unit)} at t={t[worst]:.6f} s; "
            f"mean error (bias) {_with_unit(float(np.mean(err)), unit)}"
        )
    return rmse


@dataclass(frozen=True)
class _Latency:
    command_at: float
    response_at: float
    direction: str


def _latency(
    log: Log,
    command_signal: str,
    response_signal: str,
    threshold: float,
    t0: float | None,
    direction: Literal["rising", "falling"] | None,
) -> _Latency:
    require_time_order(log, f"the latency {command_signal} -> {response_signal}")
    ct, cv = log.series(command_signal, checked=True)
    start = -math.inf if t0 is None else t0
    before = np.nonzero(ct <= start)[0]
    after = np.nonzero(ct > start)[0]
    if len(after) == 0:
        raise LogError(f"{log.path}: no sample of {command_signal} after t={start:.4f} s; check t0")
    baseline_index = before[-1] if len(before) else after[0]
    baseline = cv[baseline_index]
    changed = after[(cv[after] != baseline) & (after > baseline_index)]
    if len(changed) == 0:
        raise LogError(
            f"{log.path}: {command_signal} never changes from {baseline:g} after t={start:.4f} s; "
            "nothing to measure a latency from"
        )
    command_at = float(ct[changed[0]])
    if direction is None:
        direction = "rising" if cv[changed[0]] > baseline else "falling"
    rt, rv = log.series(response_signal, checked=True)
    reached = rv >= threshold if direction == "rising" else rv <= threshold
    held = np.searchsorted(rt, command_at, side="right") - 1
    if held >= 0 and reached[held]:
        raise LogError(
            f"{log.path}: {response_signal} is already {'above' if direction == 'rising' else 'below'} "
            f"{threshold:g} ({rv[held]:g}) when {command_signal} changes at t={command_at:.6f} s; "
            "choose a threshold the response has to cross"
        )
    hits = np.nonzero(reached & (rt >= command_at))[0]
    if len(hits) == 0:
        raise LogError(
            f"{log.path}: {response_signal} never goes {'up to' if direction == 'rising' else 'down to'} "
            f"{threshold:g} after {command_signal} changes at t={command_at:.6f} s"
        )
    return _Latency(command_at, float(rt[hits[0]]), direction)


def command_to_response_latency(
    log: Log,
    command_signal: str,
    response_signal: str,
    threshold: float,
    t0: float | None = None,
    direction: Literal["rising", "falling"] | None = None,
) -> float:
    """Seconds from the first change of ``command_signal`` after ``t0`` to ``response_signal`` crossing
    ``threshold``.

    The change is the first sample that differs from the command's value at ``t0``; the crossing is
    upward when the command rose (``direction="rising"``), downward when it fell, unless ``direction``
    says otherwise. Raises :class:`LogError` when there is no change or no crossing to measure.
    """
    lat = _latency(log, command_signal, response_signal, threshold, t0, direction)
    return lat.response_at - lat.command_at


def assert_latency(
    log: Log,
    command_signal: str,
    response_signal: str,
    threshold: float,
    max_latency_s: float,
    t0: float | None = None,
    direction: Literal["rising", "falling"] | None = None,
) -> float:
    """Assert :func:`command_to_response_latency` is at most ``max_latency_s``; returns the latency."""
    _limit("max_latency_s", max_latency_s)
    if direction not in (None, "rising", "falling"):
        raise ValueError(f"direction={direction!r}: give 'rising', 'falling' or None (either)")
    try:
        lat = _latency(log, command_signal, response_signal, threshold, t0, direction)
    except LogError as err:
        raise AssertionError(f"latency {command_signal} -> {response_signal}: cannot measure: {err}") from err
    latency = lat.response_at - lat.command_at
    if not latency <= max_latency_s:
        raise AssertionError(
            f"latency {command_signal} -> {response_signal}: expected <= {_ms(max_latency_s)}, "
            f"seen {_ms(latency)}.\n"
            f"  command changed at t={lat.command_at:.6f} s; {response_signal} crossed {threshold:g} "
            f"{log.unit(response_signal)} ({lat.direction}) at t={lat.response_at:.6f} s"
        )
    return latency


def _first_times(frames: Sequence[Frame], limit: int = 5) -> str:
    shown = ", ".join(f"t={f.t:.6f} s" for f in frames[:limit])
    return shown + (f" and {len(frames) - limit} more" if len(frames) > limit else "")


def _id_text(frame_id: int) -> str:
    if frame_id & CAN_EFF_FLAG:
        return f"{frame_id & 0x1FFFFFFF:08X} (extended)"
    return f"{frame_id:03X}"


def assert_no_unknown_ids(log: Log, allow: Iterable[int] = ()) -> None:
    """Assert every frame's ID is defined in the DBC, or is one of ``allow`` (e.g. the lockstep sync frames
    :data:`hil.wire.sync.SYNC_IDS` in a log that can-utils' candump took of a lockstep run)."""
    allowed = set(allow)
    unknown = [i for i in log.unknown_ids if i not in allowed]
    if not unknown:
        return
    lines = []
    not_error = (log._flags & FLAG_ERROR) == 0
    for frame_id in unknown:
        hits = np.flatnonzero((log._fid == frame_id) & not_error)
        lines.append(f"  ID {_id_text(frame_id)}: {len(hits)} frame(s), first at t={log._t[hits[0]]:.6f} s")
    raise AssertionError(
        f"{log.path}: expected only IDs from the DBC, seen {len(unknown)} unknown ID(s):\n"
        + "\n".join(lines)
    )


def assert_no_error_frames(log: Log) -> None:
    """Assert the log holds no CAN error frames."""
    if log.error_frames:
        raise AssertionError(
            f"{log.path}: expected no error frames, seen {len(log.error_frames)} at "
            f"{_first_times(log.error_frames)}"
        )


class Assertions:
    """This module's assertions and measurements as methods: what the ``hil_assert`` pytest fixture gives."""

    assert_cycle_time = staticmethod(assert_cycle_time)
    assert_signal_in_band = staticmethod(assert_signal_in_band)
    assert_tracking_rmse = staticmethod(assert_tracking_rmse)
    assert_latency = staticmethod(assert_latency)
    assert_no_unknown_ids = staticmethod(assert_no_unknown_ids)
    assert_no_error_frames = staticmethod(assert_no_error_frames)
    cycle_stats = staticmethod(cycle_stats)
    tracking_rmse = staticmethod(tracking_rmse)
    command_to_response_latency = staticmethod(command_to_response_latency)
