"""The soak's counting: the sequence checker on made-up traffic, and a short real soak (5 s)."""

from __future__ import annotations

import json
from pathlib import Path

import can
import pytest

from hil.nodes.base import SOAK_IDS
from hil.run.soak import SequenceChecker, run_soak, totals
from hil.wire.codec import Codec, load_database

CODEC = Codec(load_database())


def _seq(role: str, seq: int, tx_before: int) -> can.Message:
    data = seq.to_bytes(4, "little") + tx_before.to_bytes(4, "little")
    return can.Message(arbitration_id=SOAK_IDS[role], data=data, is_extended_id=False)


def _pp(counter: int) -> can.Message:
    return can.Message(arbitration_id=0x100, data=CODEC.encode("PlantPressures", {}, counter), is_extended_id=False)


def _feed(checker: SequenceChecker, msgs: list[can.Message]) -> dict:
    for m in msgs:
        checker.on_message_received(m)
    return checker.result()


def test_clean_traffic_counts_nothing() -> None:
    msgs = []
    for k in range(40):
        msgs += [_pp(k % 15), _seq("plant", k, k)]
    r = _feed(SequenceChecker(CODEC), msgs)
    assert r["plant"]["sequence_frames"] == 40 and totals(r) == {"lost": 0, "duplicated": 0, "reordered": 0}
    assert r["plant"]["dbc_frames_checked"] == 39 and r["alive_counters"]["PlantPressures"]["gaps"] == 0


def test_lost_duplicated_and_reordered_sequence_frames() -> None:
    order = [0, 1, 2, 4, 3, 5, 5, 6, 9, 10]  # 3 late, 5 twice, 7 and 8 lost
    r = _feed(SequenceChecker(CODEC), [_seq("ecu", s, 0) for s in order])
    assert (r["ecu"]["lost"], r["ecu"]["duplicated"], r["ecu"]["reordered"]) == (2, 1, 1)
    assert totals(r) == {"lost": 2, "duplicated": 1, "reordered": 1}


def test_lost_and_extra_dbc_frames_between_sequence_frames() -> None:
    msgs = [_seq("plant", 0, 0), _pp(0), _pp(1), _seq("plant", 1, 3),  # 3 sent, 2 arrived
            _pp(2), _pp(2), _seq("plant", 2, 4)]  # 1 sent, 2 arrived
    r = _feed(SequenceChecker(CODEC), msgs)
    assert r["plant"]["dbc_frames_lost"] == 1 and r["plant"]["dbc_frames_extra"] == 1
    assert r["alive_counters"]["PlantPressures"]["repeats"] == 1


def test_memory_of_the_checker_is_bounded() -> None:
    checker = SequenceChecker(CODEC)
    for k in range(0, 40_000, 2):  # every other frame lost
        checker.on_message_received(_seq("plant", k, 0))
    s = checker.senders["plant"]
    assert len(s.missing) <= 4096 and checker.result()["plant"]["lost"] == 19_999


@pytest.mark.realtime
def test_short_soak_counts_and_reports(tmp_path: Path) -> None:
    report = run_soak(5.0, tmp_path, controller="smc", progress=False)
    saved = json.loads((tmp_path / "soak.json").read_text())
    assert saved["totals"] == report["totals"] == {"lost": 0, "duplicated": 0, "reordered": 0}
    plant = saved["sequence"]["plant"]
    assert plant["sequence_frames"] > 3000 and plant["dbc_frames_checked"] > 3000
    assert saved["sequence"]["ecu"]["sequence_frames"] > 300
    for role in ("runner", "broker", "recorder", "plant", "ecu"):
        assert saved["rss_kB"][role]["start"] > 0 and saved["rss_kB"][role]["end"] > 0
    assert saved["broker"]["frames_dropped"] == 0


def test_a_gap_longer_than_the_window_is_lost_at_once() -> None:
    r = _feed(SequenceChecker(CODEC), [_seq("plant", 0, 0), _seq("plant", 10_001, 0), _seq("plant", 10_002, 0)])
    assert r["plant"]["lost"] == 10_000 and r["plant"]["reordered"] == 0
