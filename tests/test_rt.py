"""The real-time loop (hil.run.rt): what it counts as missed deadlines."""

from __future__ import annotations

import gc
import time

import pytest

from hil.run.rt import PeriodicLoop


def test_the_loop_counts_its_deadlines_from_after_its_own_set_up(monkeypatch: pytest.MonkeyPatch) -> None:
    # The loop collects and freezes the garbage before it starts; in a node process that took 10-15 ms, and
    # counted from before it the plant began every run 10-15 deadlines behind. A collection made slow on
    # purpose (30 ms, three periods) must cost no deadline.
    collect = gc.collect

    def slow_collect(*args: int) -> int:
        time.sleep(0.030)
        return collect(*args)

    monkeypatch.setattr(gc, "collect", slow_collect)
    loop = PeriodicLoop(0.010, fifo=False, name="test")
    stats = loop.run(lambda k, t: None, ticks=5)
    assert stats["ticks"] == 5
    assert stats["overruns"] == 0, stats
    assert loop.lateness[0] < 5_000_000, loop.lateness[0]  # the first deadline was met (ns)


def test_a_slow_tick_is_counted_as_missed_deadlines() -> None:
    # the count the first test relies on is live: a tick three periods long misses the deadlines it spans
    loop = PeriodicLoop(0.010, fifo=False, name="test")
    stats = loop.run(lambda k, t: time.sleep(0.035) if k == 1 else None, ticks=5)
    assert stats["overruns"] >= 3, stats
