"""`hil soak`: a long real-time run that proves the rig neither loses, duplicates nor reorders frames.

A soak is an ordinary multi-process ``hil run`` (plant at 1 kHz, ECU at 100 Hz, recorder, over the default
bus) with two additions:

* each node sends a test-only *sequence frame* after its frames of every tick (IDs :data:`hil.nodes.SOAK_IDS`,
  0x7F0 plant and 0x7F1 ECU, not in the DBC; nodes ignore them as unknown IDs). Payload, little-endian:
  ``uint32 seq`` (0, 1, 2, ... per sender) and ``uint32 tx_before`` (how many DBC frames that node had sent
  without a bus error before this frame). Why a frame of its own: the 4-bit alive counters cannot tell 15
  lost frames from none, and no DBC message has a free field wide enough for a monotonic number (only
  EcuStatusA and ValveCommandA have 13 and 6 spare bits, and neither runs at 1 kHz);
* the recorder feeds every frame to a :class:`SequenceChecker` as it writes the log: a gap in ``seq`` is a
  lost sequence frame, a repeat a duplicate, an old number after a newer one a reordering; between two
  sequence frames of a sender, the number of its DBC frames received must equal the difference of the
  ``tx_before`` fields, so a lost or duplicated *DBC* frame is counted too, whatever its counter says.

The runner reads the RSS (``VmRSS`` of /proc/PID/status) of every process shortly after the start and just
before the end. Frames the plant never sent because its loop overran are not "lost": the sequence number
counts frames sent, not deadlines.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections import Counter, deque
from pathlib import Path
from typing import Any

import can

from hil import e2e
from hil.nodes import SOAK_IDS

__all__ = ["SequenceChecker", "add_subparser", "run_soak"]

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
            senders = codec.database.get_message_by_name(name).senders
            self._sender_of[codec.frame_id(name)] = "plant" if "PLANT" in senders else "ecu"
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
        if len(data) != e2e.FRAME_LENGTH:
            return
        c = data[e2e.COUNTER_BYTE] >> 4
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


def totals(result: dict[str, Any]) -> dict[str, int]:
    """Lost, duplicated and reordered over both senders, DBC frames included."""
    lost = dup = reo = 0
    for role in SOAK_IDS:
        r = result.get(role, {})
        lost += int(r.get("lost", 0)) + int(r.get("dbc_frames_lost", 0))
        dup += int(r.get("duplicated", 0)) + int(r.get("dbc_frames_extra", 0))
        reo += int(r.get("reordered", 0))
    return {"lost": lost, "duplicated": dup, "reordered": reo}


def run_soak(duration: float, out: Path, controller: str = "smc-lpd", scenario_name: str = "tracking",
             spec: Any = None, progress: bool = True) -> dict[str, Any]:
    """A real multi-process run of ``duration`` seconds with sequence frames and RSS sampling."""
    from hil.faultmatrix import out_dir
    from hil.nodes import TABLE_FREE_CONTROLLERS, make_table
    from hil.runner import RunOptions, resolve_bus, run_realtime
    from hil.scenarios import scenario

    sc = scenario(scenario_name).with_(duration=duration)
    out = out_dir(out)
    spec = spec if spec is not None else resolve_bus()
    table = None if controller in TABLE_FREE_CONTROLLERS else make_table()
    info = run_realtime(sc, controller, out, spec, table, duration, progress,
                        options=RunOptions(soak=True, max_timing_samples=60_000))
    seq = info.get("recorder", {}).get("sequence", {})
    rss = info.get("rss_kB", {})
    growth = {role: (v["end"] - v["start"]) if v.get("start") and v.get("end") else None
              for role, v in rss.items()}
    report = {
        "duration_s": duration,
        "controller": controller,
        "scenario": scenario_name,
        "bus": info.get("bus"),
        "totals": totals(seq) if seq else None,
        "sequence": seq,
        "rss_kB": rss,
        "rss_growth_kB": growth,
        "timing": {role: {k: info["timing"].get(role, {}).get(k) for k in ("ticks", "overruns", "fifo")}
                   for role in ("plant", "ecu")},
        "broker": info.get("bus", {}).get("broker"),
        "e2e": {role: rep.get("e2e") for role, rep in info.get("nodes", {}).items()},
        "safety": {role: rep.get("safety") for role, rep in info.get("nodes", {}).items()},
        "recorder_frames": info.get("recorder", {}).get("frames"),
        "log": str(out / "candump.log"),
    }
    from hil.runner import _write_events

    report["events"] = _write_events(out, info.get("nodes", {}))  # DIR/events.jsonl: timeouts, safe states ...
    (out / "soak.json").write_text(json.dumps(report, indent=2) + "\n")
    return report


def add_subparser(sub: Any) -> None:
    """``hil soak``; registered by :func:`hil.runcli.add_subparsers`."""
    p = sub.add_parser("soak", help="long real-time run counting lost/duplicated/reordered frames and RSS")
    p.add_argument("--duration", type=float, default=600.0, help="seconds (default: 600)")
    p.add_argument("--out", default="hil-soak", help="output directory (default: ./hil-soak)")
    p.add_argument("--controller", default="smc-lpd", help="controller (default: smc-lpd)")
    p.add_argument("--scenario", default="tracking", help="scenario (default: tracking; held after its end)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_soak)


def cmd_soak(args: argparse.Namespace) -> int:
    from hil.runcli import _controller, _duration
    from hil.scenarios import scenario

    duration = _duration(args.duration, 600.0)
    assert duration is not None
    from hil.faultmatrix import out_dir

    controller = _controller(args.controller, allow_all=False)[0]
    scenario(args.scenario)
    out = out_dir(args.out)
    report = run_soak(duration, out, controller, args.scenario,
                      progress=not args.no_progress and sys.stderr.isatty())
    t = report["totals"] or {}
    print(f"soak {duration:.0f} s: lost {t.get('lost')}, duplicated {t.get('duplicated')}, "
          f"reordered {t.get('reordered')}")
    ecu = (report.get("safety") or {}).get("ecu") or {}
    plant = (report.get("safety") or {}).get("plant") or {}
    print(f"  ECU safe entries {ecu.get('safe_entries')}, plant channel timeouts {plant.get('timeouts')} "
          "(CPU stalls longer than the timeouts show here, not as lost frames)")
    for role, v in report["rss_kB"].items():
        g = report["rss_growth_kB"].get(role)
        print(f"  {role:9s} RSS {v.get('start')} kB -> {v.get('end')} kB"
              + (f" ({g:+d} kB)" if g is not None else ""))
    print(f"wrote {Path(args.out) / 'soak.json'}")
    return 0
