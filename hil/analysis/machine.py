"""What else ran on the machine while a measurement did: CPU busy time, other real-time processes; percentiles."""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np


def percentiles(values: np.ndarray, scale: float) -> dict[str, float]:
    if values.size == 0:
        return {"p50": float("nan"), "p99": float("nan"), "max": float("nan")}
    return {
        "p50": float(np.percentile(values, 50)) * scale,
        "p99": float(np.percentile(values, 99)) * scale,
        "max": float(values.max()) * scale,
    }


def _cpu_busy_s() -> tuple[float, float]:
    """(busy, total) CPU seconds of the whole machine since boot, from /proc/stat."""
    fields = Path("/proc/stat").read_text().split("\n", 1)[0].split()[1:]
    ticks = [int(f) for f in fields[:8]]  # user nice system idle iowait irq softirq steal
    hz = os.sysconf("SC_CLK_TCK")
    total = sum(ticks)
    return (total - ticks[3] - ticks[4]) / hz, total / hz


def _own_cpu_s() -> float:
    import resource

    me, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return me.ru_utime + me.ru_stime + kids.ru_utime + kids.ru_stime


def _realtime_processes(exclude: set[int]) -> dict[int, str]:
    """User processes under SCHED_FIFO or SCHED_RR (kernel threads and ``exclude`` left out): pid -> name."""
    found: dict[int, str] = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit() or int(entry.name) in exclude:
            continue
        try:
            text = (entry / "stat").read_text()
        except OSError:
            continue
        comm = text[text.find("(") + 1 : text.rfind(")")]
        rest = text[text.rfind(")") + 2 :].split()
        if len(rest) < 39 or rest[1] in ("0", "2"):  # ppid 2: a kernel thread
            continue
        if rest[38] in ("1", "2"):  # SCHED_FIFO, SCHED_RR
            found[int(entry.name)] = comm
    return found


class MachineWatch:
    """What else the machine did while a measurement ran: other real-time processes and others' CPU.

    The project's machines are shared; a SCHED_FIFO loop of someone else's run at the same priority holds a
    CPU for as long as it spins, which no setting of ours can prevent. ``summary()`` reports
    ``others_cpu_share`` (CPU time used by processes other than this one and its waited-for children,
    as a share of all CPUs over the interval; Linux only) and ``other_realtime_processes`` (seen in a poll
    every ``poll_s``).
    """

    def __init__(self, exclude: Callable[[], set[int]] | None = None, poll_s: float = 1.0) -> None:
        import threading

        self._exclude = exclude or (lambda: set())
        self._poll_s = poll_s
        self._seen: dict[int, str] = {}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="machine-watch", daemon=True)
        self._t0 = time.monotonic()
        self._busy0 = _cpu_busy_s()[0]
        self._own0 = _own_cpu_s()
        self._thread.start()

    def _run(self) -> None:
        while True:
            try:
                self._seen.update(_realtime_processes(self._exclude() | {os.getpid()}))
            except OSError:
                pass
            if self._stop.wait(self._poll_s):
                return

    def summary(self) -> dict[str, Any]:
        """Stop watching (call after the measured children were waited for) and report."""
        self._stop.set()
        self._thread.join(5.0)
        elapsed = time.monotonic() - self._t0
        others = _cpu_busy_s()[0] - self._busy0 - (_own_cpu_s() - self._own0)
        cpus = os.cpu_count() or 1
        return {
            "others_cpu_share": round(max(0.0, others) / (elapsed * cpus), 3) if elapsed > 0 else float("nan"),
            "other_realtime_processes": [f"{pid}:{name}" for pid, name in sorted(self._seen.items())],
        }
