"""The e2e latency join (hil.analysis.latency.join_e2e) on synthetic stamps with known answers, and StampingBus."""

from __future__ import annotations

import can
import numpy as np
from support import FakeBus

from hil.analysis.latency import COUNTERS, StampingBus, alive_counter, join_e2e

MS = 1_000_000  # ns


def _synthetic(ecu_steps: int = 40, lose: frozenset[int] = frozenset()) -> tuple[dict, list[int]]:
    """Plant sends sample k at k ms + 50 us; the ECU steps every 10 ms, reads the newest sample 200 us into
    its step (the one of that very tick, or of the tick before on odd steps), sends its command 500 us into
    the step; the plant reads it at its next tick. Returns the stamps and the expected latencies."""
    ticks = ecu_steps * 10 + 20
    ptx_t = np.array([k * MS + 50_000 for k in range(ticks)])
    ptx_c = np.arange(ticks) % COUNTERS
    etx_t, etx_c, ans_t, ans_c, steps, expected = [], [], [], [], [], []
    prx_t, prx_c = [], []
    for j in range(ecu_steps):
        step = j * 10 * MS
        sample = j * 10 - (j % 2)  # odd steps: the sample of the tick before
        if sample < 0:
            sample = 0
        read = step + 200_000
        issued = step + 500_000
        steps.append(step)
        ans_t.append(read)
        ans_c.append(int(ptx_c[sample]))
        etx_t.append(issued)
        etx_c.append(j % COUNTERS)
        if j in lose:
            continue
        applied = (j * 10 + 1) * MS + 3_000  # the plant's next tick, 3 us into its drain
        prx_t.append(applied)
        prx_c.append(j % COUNTERS)
        expected.append(applied - int(ptx_t[sample]))
    stamps = {
        "plant_tx": (ptx_t, ptx_c),
        "ecu_tx": (np.array(etx_t), np.array(etx_c)),
        "ecu_answer": (np.array(ans_t), np.array(ans_c)),
        "plant_rx": (np.array(prx_t), np.array(prx_c)),
        "ecu_step": np.array(steps),
    }
    return stamps, expected


def test_join_recovers_known_latencies_across_counter_wraps() -> None:
    stamps, expected = _synthetic()
    parts = join_e2e(**stamps)
    assert parts["total"].tolist() == expected  # 40 commands, counters wrapped several times
    assert set(parts["total"].tolist()) == {1 * MS - 50_000 + 3_000, 2 * MS - 50_000 + 3_000}
    np.testing.assert_array_equal(parts["uplink"] + parts["ecu"] + parts["downlink"], parts["total"])
    np.testing.assert_array_equal(parts["age_at_step"] + parts["step_to_command"] + parts["downlink"],
                                  parts["total"])
    assert np.all(parts["ecu"] == 300_000) and int(parts["lost"]) == 0


def test_join_counts_lost_commands_and_skips_unanswered_ones() -> None:
    stamps, expected = _synthetic(lose=frozenset({5, 6, 20}))
    ans_t, ans_c = stamps["ecu_answer"]
    ans_c = ans_c.copy()
    ans_c[0] = -1  # the first command went out before any sample had arrived
    stamps["ecu_answer"] = (ans_t, ans_c)
    parts = join_e2e(**stamps)
    assert int(parts["lost"]) == 3
    assert parts["total"].tolist() == expected[1:]


_Fake = FakeBus


def test_stamping_bus_records_counters_and_the_answered_sample() -> None:
    raw = _Fake()
    bus = StampingBus(raw, send_ids={0x200}, recv_ids={0x100}, answer_of=0x100)
    frame = bytes([0, 0, 0, 0, 0, 0, 7 << 4, 0x55])
    assert alive_counter(frame) == 7
    bus.send(can.Message(arbitration_id=0x200, data=frame, is_extended_id=False))  # before any sample
    raw.incoming.append(can.Message(arbitration_id=0x100, data=bytes([0] * 6 + [3 << 4, 0]), is_extended_id=False))
    raw.incoming.append(can.Message(arbitration_id=0x111, data=bytes(8), is_extended_id=False))  # not watched
    assert bus.recv(0.0).arbitration_id == 0x100
    assert bus.recv(0.0).arbitration_id == 0x111
    bus.send(can.Message(arbitration_id=0x200, data=frame, is_extended_id=False))
    bus.send(can.Message(arbitration_id=0x210, data=frame, is_extended_id=False))  # not watched
    out = bus.export()
    assert out["sent"][0x200][1] == [7, 7]
    assert out["received"][0x100][1] == [3]
    assert out["answers"][0x200][1] == [-1, 3]
    assert out["answers"][0x200][0][1] == out["received"][0x100][0][0]
    assert [m.data for m in raw.sent] == [frame] * 3  # every frame went through unchanged
    bus.shutdown()


def test_machine_watch_reports_others_share_and_realtime_processes() -> None:
    from hil.analysis.machine import MachineWatch

    watch = MachineWatch(poll_s=0.05)
    sum(i * i for i in range(200_000))  # our own CPU does not count as others'
    out = watch.summary()
    assert 0.0 <= out["others_cpu_share"] <= 1.0
    assert isinstance(out["other_realtime_processes"], list)
    assert all(":" in p for p in out["other_realtime_processes"])
