"""The soak's sequence check: from the test-only sequence frames (:data:`hil.nodes.base.SOAK_IDS`) and the
alive counters, every lost, duplicated or reordered frame of a sender counted (frame layout: :mod:`hil.run.soak`)."""

from __future__ import annotations

from collections import Counter, deque
from typing import Any

import can

from hil.nodes.base import SOAK_IDS
from hil.wire import e2e

__all__ = ["SequenceChecker"]


_WINDOW = 4096  # sequence numbers this far behind the newest are final: a missing one is lost


class _Sender:
    __slots__ = ("seq_max", "missing", "order", "frames", "lost", "duplicated", "reordered", "tx_last", "between",
                 "dbc_frames", "dbc_lost", "dbc_extra", "first_seq")

    def __init__(self) -> None:
        self.seq_max: int | None = None
        self.first_seq: int | None = None
        self.missing: set[int] = set()
        self.order: deque[int] = deque()  # the missing numbers in increasing order (late arrivals left in)
        self.frames = self.lost = self.duplicated = self.reordered = 0
        self.tx_last: int | None = None
        self.between = 0  # DBC frames of this sender since its last sequence frame
        self.dbc_frames = self.dbc_lost = self.dbc_extra = 0


class SequenceChecker(can.Listener):
    """Counts lost, duplicated and reordered frames from the soak sequence frames and the alive counters.

    Memory is bounded: only the sequence numbers still missing within :data:`_WINDOW` of the newest are
    kept. Call :meth:`result` at the end.
    """

    def __init__(self, codec: Any) -> None:
        self.codec = codec
        self._by_id = {fid: role for role, fid in SOAK_IDS.items()}
        self._sender_of: dict[int, str] = {}
        for name in codec.message_names:
            self._sender_of[codec.frame_id(name)] = codec.sender_role(name)
        self.senders = {role: _Sender() for role in SOAK_IDS}
        self._counter: dict[int, int] = {}
        self.counter_frames: Counter[int] = Counter()
        self.counter_repeats: Counter[int] = Counter()
        self.counter_gaps: Counter[int] = Counter()
        self.error_frames = 0
        self.unknown = 0

    def on_message_received(self, msg: can.Message) -> None:
        if msg.is_error_frame:
            self.error_frames += 1
            return
        fid = msg.arbitration_id
        role = self._by_id.get(fid)
        if role is not None and len(msg.data) == 8:
            self._sequence(self.senders[role], bytes(msg.data))
            return
        sender = self._sender_of.get(fid)
        if sender is None:
            self.unknown += 1
            return
        self.senders[sender].between += 1
        data = bytes(msg.data)
        if len(data) not in e2e.E2E_LENGTHS:
            return
        c = e2e.counter_of(data)
        self.counter_frames[fid] += 1
        last = self._counter.get(fid)
        self._counter[fid] = c
        if last is not None:
            delta = (c - last) % (e2e.COUNTER_MAX + 1)
            if delta == 0:
                self.counter_repeats[fid] += 1
            elif delta != 1:
                self.counter_gaps[fid] += 1

    def _sequence(self, s: _Sender, data: bytes) -> None:
        seq = int.from_bytes(data[:4], "little")
        tx_before = int.from_bytes(data[4:], "little")
        s.frames += 1
        if s.seq_max is None:
            s.seq_max = s.first_seq = seq
        elif seq > s.seq_max:
            for missing in range(max(s.seq_max + 1, seq - _WINDOW), seq):
                s.missing.add(missing)
                s.order.append(missing)
            s.lost += max(0, seq - _WINDOW - s.seq_max - 1)  # a gap longer than the window: final at once
            s.seq_max = seq
            floor = seq - _WINDOW
            order = s.order
            while order and order[0] < floor:
                m = order.popleft()
                if m in s.missing:  # still missing once out of the window: lost
                    s.missing.discard(m)
                    s.lost += 1
        elif seq in s.missing:
            s.missing.discard(seq)
            s.reordered += 1
        else:
            s.duplicated += 1
            return
        if s.tx_last is not None and seq == s.seq_max:
            sent = tx_before - s.tx_last
            got = s.between
            s.dbc_frames += got
            if sent > got:
                s.dbc_lost += sent - got
            elif got > sent:
                s.dbc_extra += got - sent
        if seq == s.seq_max:
            s.tx_last = tx_before
            s.between = 0

    def result(self) -> dict[str, Any]:
        out: dict[str, Any] = {}
        for role, s in self.senders.items():
            out[role] = {
                "sequence_frames": s.frames,
                "first_seq": s.first_seq,
                "last_seq": s.seq_max,
                "lost": s.lost + len(s.missing),
                "duplicated": s.duplicated,
                "reordered": s.reordered,
                "dbc_frames_checked": s.dbc_frames,
                "dbc_frames_lost": s.dbc_lost,
                "dbc_frames_extra": s.dbc_extra,
            }
        names = {self.codec.frame_id(n): n for n in self.codec.message_names}
        out["alive_counters"] = {
            names.get(fid, hex(fid)): {"frames": n, "repeats": self.counter_repeats[fid],
                                       "gaps": self.counter_gaps[fid]}
            for fid, n in sorted(self.counter_frames.items())
        }
        out["error_frames"] = self.error_frames
        out["unknown_frames"] = self.unknown
        return out
