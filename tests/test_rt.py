"""The real-time loop (hil.run.rt): what it counts as missed deadlines."""

from __future__ import annotations

import gc
import time

import pytest

from hil.run.rt import PeriodicLoop


@pytest.fixture
def slow_set_up(monkeypatch: pytest.MonkeyPatch) -> None:
    """The loop's set-up (its collection of the garbage) made slow on purpose: 30 ms, three 10 ms periods."""
    collect = gc.collect

    def slow_collect(*args: int) -> int:
        time.sleep(0.030)
        return collect(*args)

    monkeypatch.setattr(gc, "collect", slow_collect)


@pytest.mark.usefixtures("slow_set_up")
def test_the_loop_counts_its_deadlines_from_after_its_own_set_up() -> None:
    # The loop collects and freezes the garbage before it starts; in a node process that took 10-15 ms, and
    # counted from before it the plant began every run 10-15 deadlines behind. The slow set-up must cost no
    # deadline.
    loop = PeriodicLoop(0.010, fifo=False, name="test")
    stats = loop.run(lambda k, t: None, ticks=5)
    assert stats["ticks"] == 5
    assert stats["overruns"] == 0, stats
    assert loop.lateness[0] < 5_000_000, loop.lateness[0]  # the first deadline was met (ns)


@pytest.mark.usefixtures("slow_set_up")
def test_on_start_gives_the_start_instant_after_the_set_up() -> None:
    # A node sets its epoch from on_start: `hil ecu` took it before the loop's set-up (17 ms early, measured),
    # and every demand frame then looked 10 ms older than it was. With the 30 ms set-up, the instant given is
    # after it, the first deadline's own, and comes once, before the first tick.
    calls: list[tuple[str, int]] = []
    before = time.perf_counter_ns()
    loop = PeriodicLoop(0.010, fifo=False, name="test")
    loop.run(lambda k, t: calls.append(("tick", k)), ticks=3, on_start=lambda ns: calls.append(("start", ns)))
    assert [c[0] for c in calls] == ["start", "tick", "tick", "tick"]
    assert calls[0][1] == loop.start_ns
    assert calls[0][1] - before >= 25_000_000  # after the 30 ms collection, not before it


def test_a_slow_tick_is_counted_as_missed_deadlines() -> None:
    # the count the first test relies on is live: a tick three periods long misses the deadlines it spans
    loop = PeriodicLoop(0.010, fifo=False, name="test")
    stats = loop.run(lambda k, t: time.sleep(0.035) if k == 1 else None, ticks=5)
    assert stats["overruns"] >= 3, stats
