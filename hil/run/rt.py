"""A periodic loop on absolute deadlines, for the real-time plant (1 ms) and ECU (10 ms) processes.

Deadline ``k`` is ``start + k * period`` on ``perf_counter_ns()`` (CLOCK_MONOTONIC on Linux, shared by every
process, so two processes given the same ``start_ns`` tick in phase). Each period the loop sleeps until about
``spin_margin`` before the deadline and spins on the clock for the rest: ``time.sleep`` alone wakes
140-560 us late at p99 on the project's VMs, the bounded spin brings that to a few tens of us (docs/performance.md).

When a tick's work ends after the next deadline, that deadline is missed: the loop counts it as an overrun and
waits for the first deadline still ahead. It never runs ticks back to back to catch up, so the work function
sees every deadline index it runs at (``k`` can jump) and can tell how much time really passed.

SCHED_FIFO is requested when permitted, unless ``fifo=False`` or the environment sets ``HIL_NO_FIFO=1``;
whether it was obtained is part of the stats. Since the loop sleeps part of every period, a FIFO process
cannot starve the rest of the machine.
"""

from __future__ import annotations

import gc
import os
import time
from array import array
from collections.abc import Callable

__all__ = ["PeriodicLoop", "fifo_disabled"]

IDLE_SLACK_NS = 1_100_000  # an idle call ends this much before the spin: poll(2) rounds its timeout up to a ms
MAX_SAMPLES = 2_000_000  # timing samples kept (about 33 min at 1 kHz); later ticks are counted, not kept


def fifo_disabled() -> bool:
    """True when the environment forbids SCHED_FIFO (``HIL_NO_FIFO=1``)."""
    return os.environ.get("HIL_NO_FIFO", "").strip() not in ("", "0")


def _percentiles_us(samples: array, scale: float = 1e-3) -> dict[str, float]:
    if not samples:
        return {"p50": 0.0, "p99": 0.0, "max": 0.0}
    ordered = sorted(samples)
    n = len(ordered)

    def pick(q: float) -> float:
        return ordered[min(n - 1, int(q * (n - 1) + 0.5))] * scale

    return {"p50": round(pick(0.50), 1), "p99": round(pick(0.99), 1), "max": round(ordered[-1] * scale, 1)}


class PeriodicLoop:
    """Calls ``work(k, t_s)`` at deadline ``k`` (``t_s = k * period``) until it returns False or a limit hits.

    ``spin_margin_s`` defaults to 30 % of the period, at most 1 ms: 300 us at 1 kHz, 1 ms at 100 Hz.
    """

    def __init__(
        self,
        period_s: float,
        *,
        spin_margin_s: float | None = None,
        fifo: bool | None = None,
        priority: int = 10,
        name: str = "loop",
    ) -> None:
        if not period_s > 0:
            raise ValueError("period_s must be positive")
        self.period_ns = int(round(period_s * 1e9))
        margin = min(0.3 * period_s, 0.001) if spin_margin_s is None else spin_margin_s
        self.margin_ns = int(round(max(0.0, min(margin, period_s)) * 1e9))
        self.want_fifo = (not fifo_disabled()) if fifo is None else (fifo and not fifo_disabled())
        self.priority = priority
        self.name = name
        self.fifo_used = False
        self.fifo_note = ""
        self.lateness = array("q")
        self.exec_ns = array("q")
        self.ticks_run = 0
        self.overruns = 0  # deadlines missed (skipped)
        self.overrun_events = 0  # ticks whose work ran past the next deadline
        self.start_ns = 0
        self.end_ns = 0

    def _enter_fifo(self) -> None:
        if not self.want_fifo:
            self.fifo_note = "disabled (HIL_NO_FIFO=1 or fifo=False)"
            return
        if not hasattr(os, "sched_setscheduler"):
            self.fifo_note = "not available on this OS"
            return
        try:
            self._old_policy = os.sched_getscheduler(0)
            self._old_param = os.sched_getparam(0)
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(self.priority))
        except (PermissionError, OSError) as err:
            self.fifo_note = f"not permitted ({err.strerror or err})"
            return
        self.fifo_used = True
        self.fifo_note = f"SCHED_FIFO priority {self.priority}"

    def _leave_fifo(self) -> None:
        if self.fifo_used:
            try:
                os.sched_setscheduler(0, self._old_policy, self._old_param)
            except OSError:
                pass

    def run(
        self,
        work: Callable[[int, float], bool | None],
        *,
        start_ns: int | None = None,
        ticks: int | None = None,
        should_stop: Callable[[], bool] | None = None,
        stop_every: int = 10,
        idle: Callable[[float, float], bool] | None = None,
        on_start: Callable[[int], None] | None = None,
    ) -> dict[str, object]:
        """Run the loop; returns :meth:`stats`. ``should_stop`` is polled every ``stop_every`` ticks.

        ``idle(t_s, wait_s)``, when given, is called instead of sleeping while the loop waits for deadline ``k``
        (``t_s = k * period``): it may block up to ``wait_s`` seconds (a node waits on its bus and takes the
        frames as they come, see :meth:`hil.nodes.EcuNode.prefetch`), and it returns False when it has nothing
        to do, after which the loop sleeps as without it until the next deadline. During the spin it is called
        with ``wait_s = 0``; a frame it takes there may end the spin past the deadline, and that shows in the
        period error. Its time is not part of ``exec_us``.

        ``on_start(start_ns)`` is called once the loop has taken its start instant (``perf_counter_ns``, after
        the FIFO and collector set-up), before the first deadline: a node sets its epoch from it, so that its
        time ``t`` is the wall time ``epoch + t`` of its deadlines.
        """
        clock = time.perf_counter_ns
        sleep = time.sleep
        period = self.period_ns
        margin = self.margin_ns
        lateness, exec_ns = self.lateness, self.exec_ns
        take = idle
        t_next = 0.0
        self._enter_fifo()
        gc.collect()
        gc.freeze()  # the objects made so far never need scanning again: shorter collector pauses
        # the first deadline is now, after that set-up: the collection takes 10-15 ms in a node process, and
        # counted from before it the loop began 10-15 deadlines behind (measured: `hil plant` started after
        # the ECU missed 32-54 deadlines at its start)
        start = clock() if start_ns is None else start_ns
        self.start_ns = start
        k = 0
        try:
            if on_start is not None:  # in the try: the FIFO policy and the collector are restored if it raises
                on_start(start)
            while ticks is None or k < ticks:
                deadline = start + k * period
                busy = take is not None
                if take is not None:
                    t_next = k * period * 1e-9
                    wake = deadline - margin - IDLE_SLACK_NS  # the bus's poll rounds its timeout up to 1 ms
                    left = wake - clock()
                    while busy and left > 0:
                        busy = take(t_next, left * 1e-9) is not False
                        left = wake - clock()
                wait = deadline - margin - clock()
                if wait > 0:
                    sleep(wait * 1e-9)
                now = clock()
                while now < deadline:  # bounded: at most the margin plus the sleep's early wake, if any
                    if busy and take is not None:
                        busy = take(t_next, 0.0) is not False
                    now = clock()
                if len(lateness) < MAX_SAMPLES:
                    lateness.append(now - deadline)
                result = work(k, k * period * 1e-9)
                end = clock()
                if len(exec_ns) < MAX_SAMPLES:
                    exec_ns.append(end - now)
                self.ticks_run += 1
                if result is False:
                    break
                if should_stop is not None and self.ticks_run % stop_every == 0 and should_stop():
                    break
                nxt = k + 1
                first_ahead = (end - start) // period + 1
                if first_ahead > nxt:
                    self.overrun_events += 1
                    self.overruns += first_ahead - nxt
                    nxt = first_ahead
                k = nxt
        finally:
            self.end_ns = clock()
            gc.unfreeze()
            self._leave_fifo()
        return self.stats()

    def stats(self) -> dict[str, object]:
        """Timing of the run: period error (wake lateness) and execution time percentiles in us, overruns."""
        return {
            "name": self.name,
            "period_us": self.period_ns / 1000.0,
            "spin_margin_us": self.margin_ns / 1000.0,
            "ticks": self.ticks_run,
            "overruns": self.overruns,
            "overrun_events": self.overrun_events,
            "period_error_us": _percentiles_us(self.lateness),
            "exec_us": _percentiles_us(self.exec_ns),
            "fifo": self.fifo_used,
            "fifo_note": self.fifo_note,
            "elapsed_s": round((self.end_ns - self.start_ns) * 1e-9, 3),
            "pid": os.getpid(),
        }
