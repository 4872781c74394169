"""`hil bus --latency`: the local bus's one-way latency at a steady frame rate, broker and clients in
processes of their own."""

from __future__ import annotations

import multiprocessing
import time
from typing import Any

import can
import can.interfaces
import can.util

from hil.bus.record import INTERFACE
from hil.errors import BusError
from hil.run.children import serve_in_process

# IDs no node, soak or lockstep sync frame uses (those are 0x7F0..0x7F4): the harness runs on its own broker
PROBE_ID = 0x7F8  #: the timed frames
END_ID = 0x7F9  #: the sender's last frame: how many timed frames it sent, and how many deadlines it skipped


def _latency_sender(channel: str, rate_hz: float, count: int, ready: Any) -> None:
    from hil.run.rt import PeriodicLoop

    sent = 0
    with can.Bus(interface=INTERFACE, channel=channel) as bus:
        ready.wait(10.0)

        def tick(k: int, _t: float) -> bool:
            nonlocal sent
            if k >= count:  # the loop skipped past the last deadline
                return False
            stamp = time.perf_counter_ns()
            bus.send(
                can.Message(arbitration_id=PROBE_ID, data=stamp.to_bytes(8, "little"), is_extended_id=False)
            )
            sent += 1
            return k + 1 < count  # k counts deadlines: the loop skips those it overran, and their frames

        loop = PeriodicLoop(1.0 / rate_hz, spin_margin_s=0.0003)
        loop.run(tick)
        end = sent.to_bytes(4, "little") + int(loop.overruns).to_bytes(4, "little")
        bus.send(can.Message(arbitration_id=END_ID, data=end, is_extended_id=False))


def collect(bus: can.BusABC, timeout: float = 10.0) -> tuple[list[int], tuple[int, int] | None]:
    """The timed frames' latencies [ns] until the sender's last frame, and what that frame says: frames sent and
    deadlines skipped (None when nothing came for ``timeout`` s before it). Other IDs are not read as either."""
    lat: list[int] = []
    while True:
        msg = bus.recv(timeout=timeout)
        if msg is None:
            return lat, None
        now = time.perf_counter_ns()
        if msg.arbitration_id == END_ID and len(msg.data) == 8:
            data = bytes(msg.data)
            return lat, (int.from_bytes(data[:4], "little"), int.from_bytes(data[4:], "little"))
        if msg.arbitration_id == PROBE_ID and len(msg.data) == 8:
            lat.append(now - int.from_bytes(msg.data, "little"))


def measure_latency(rate_hz: float = 1000.0, seconds: float = 3.0, warmup: int = 200) -> dict[str, Any]:
    """One-way latency through a broker, sender and receiver in separate processes [us].

    The sender (a spawned process, paced by :class:`hil.run.rt.PeriodicLoop`) puts ``perf_counter_ns()`` into each
    frame; the receiver (this process) subtracts it from its own ``perf_counter_ns()`` on receipt. Both are
    CLOCK_MONOTONIC on Linux, one clock for every process. The broker runs in a third process. The sender's
    last frame says how many it sent and how many deadlines its loop skipped (it sends no frame for those), so
    the receiver stops there and reports ``frames_sent``, ``frames_lost`` and ``deadlines_skipped`` beside the
    figures. Reads the wall
    clock: for reports, not for assertions.
    """
    import numpy as np

    ctx = multiprocessing.get_context("spawn")
    info: Any = ctx.Queue()
    stop = ctx.Event()
    ready = ctx.Event()
    broker = ctx.Process(target=serve_in_process, args=(info, stop), daemon=True)
    broker.start()
    sender = None
    try:
        channel = info.get(timeout=20.0).payload  # a ChildMessage of kind broker
        count = int(rate_hz * seconds) + warmup
        with can.Bus(interface=INTERFACE, channel=channel) as bus:
            sender = ctx.Process(target=_latency_sender, args=(channel, rate_hz, count, ready), daemon=True)
            sender.start()
            ready.set()
            lat, end = collect(bus)
        sender.join(10.0)
    finally:
        stop.set()
        for proc in (sender, broker):
            if proc is not None:
                proc.join(5.0)
                if proc.is_alive():
                    proc.kill()
                    proc.join(2.0)
    arr = np.array(lat[warmup:], dtype=float) / 1000.0
    if not arr.size:
        raise BusError("no frames came back through the local bus; is loopback TCP available?")
    return {
        "rate_hz": rate_hz,
        "frames": int(arr.size),  # the figures' frames: those after the first ``warmup_frames``
        "warmup_frames": min(warmup, len(lat)),
        # None: the sender stopped without its last frame (the figures cover what came)
        "frames_sent": None if end is None else end[0],
        "frames_lost": None if end is None else end[0] - len(lat),
        "deadlines_skipped": None if end is None else end[1],  # by the sender's loop: no frame for those
        "p50_us": float(np.percentile(arr, 50)),
        "p99_us": float(np.percentile(arr, 99)),
        "max_us": float(arr.max()),
    }
