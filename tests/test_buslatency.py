"""`hil bus --latency`: the receiver stops at the sender's last frame and says how many frames were sent."""

from __future__ import annotations

import time

import can

from hil.analysis.buslatency import END_ID, PROBE_ID, collect, measure_latency
from hil.bus.sim import SimHub


def _probe(stamp_ns: int) -> can.Message:
    return can.Message(arbitration_id=PROBE_ID, data=stamp_ns.to_bytes(8, "little"), is_extended_id=False)


def test_collect_stops_at_the_senders_last_frame_and_takes_its_count() -> None:
    hub = SimHub()
    tx, rx = hub.bus(), hub.bus()
    now = time.perf_counter_ns()
    for _ in range(3):
        tx.send(_probe(now))
    # the sender's loop skipped two deadlines: it says it sent 5, and frames behind its last are not read
    tx.send(can.Message(arbitration_id=END_ID, data=(5).to_bytes(8, "little"), is_extended_id=False))
    tx.send(_probe(now))
    lat, sent = collect(rx, timeout=0.01)
    assert (len(lat), sent) == (3, 5)
    assert all(0 <= ns < 60e9 for ns in lat)
    assert rx.recv(0) is not None  # the frame after the last was left alone


def test_collect_without_the_last_frame_says_so() -> None:
    hub = SimHub()
    tx, rx = hub.bus(), hub.bus()
    tx.send(_probe(time.perf_counter_ns()))
    lat, sent = collect(rx, timeout=0.01)
    assert len(lat) == 1 and sent is None


def test_measure_latency_accounts_for_every_frame_sent() -> None:
    res = measure_latency(500.0, 0.4, warmup=10)
    assert res["frames_sent"] is not None
    assert res["warmup_frames"] == 10
    assert res["frames"] + res["warmup_frames"] + res["frames_lost"] == res["frames_sent"]
    assert 0 < res["p50_us"] <= res["p99_us"] <= res["max_us"]
