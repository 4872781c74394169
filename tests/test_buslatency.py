"""`hil bus --latency`: the receiver stops at the sender's last frame and says how many frames were sent."""

from __future__ import annotations

import time

import can

from hil.analysis.buslatency import END_ID, PROBE_ID, collect, measure_latency
from hil.bus.sim import SimHub


def _probe(stamp_ns: int) -> can.Message:
    return can.Message(arbitration_id=PROBE_ID, data=stamp_ns.to_bytes(8, "little"), is_extended_id=False)


def _end(sent: int, skipped: int) -> can.Message:
    data = sent.to_bytes(4, "little") + skipped.to_bytes(4, "little")
    return can.Message(arbitration_id=END_ID, data=data, is_extended_id=False)


def test_collect_stops_at_the_senders_last_frame_and_takes_its_counts() -> None:
    hub = SimHub()
    tx, rx = hub.bus(), hub.bus()
    now = time.perf_counter_ns()
    for _ in range(3):
        tx.send(_probe(now))
    tx.send(can.Message(arbitration_id=0x7F1, data=bytes(8), is_extended_id=False))  # an ECU's soak frame: not ours
    tx.send(can.Message(arbitration_id=END_ID, data=bytes(3), is_extended_id=False))  # not the sender's last frame
    # the sender's loop skipped two deadlines: it says it sent 5, and frames behind its last are not read
    tx.send(_end(5, 2))
    tx.send(_probe(now))
    lat, end = collect(rx, timeout=0.01)
    assert (len(lat), end) == (3, (5, 2))
    assert all(0 <= ns < 60e9 for ns in lat)
    assert rx.recv(0) is not None  # the frame after the last was left alone


def test_collect_without_the_last_frame_says_so() -> None:
    hub = SimHub()
    tx, rx = hub.bus(), hub.bus()
    tx.send(_probe(time.perf_counter_ns()))
    lat, end = collect(rx, timeout=0.01)
    assert len(lat) == 1 and end is None


def test_measure_latency_receives_every_frame_the_sender_says_it_sent() -> None:
    res = measure_latency(500.0, 0.4, warmup=10)
    count = 200 + 10
    assert res["frames_lost"] == 0, res  # loopback, a broker of its own: nothing may go missing
    assert res["warmup_frames"] == 10 and res["frames"] == res["frames_sent"] - 10
    # every deadline of the run either sent its frame or was skipped by the sender's loop
    assert res["frames_sent"] <= count <= res["frames_sent"] + res["deadlines_skipped"]
    assert 0 < res["p50_us"] <= res["p99_us"] <= res["max_us"]
