"""`hil soak`: a long real-time run that proves the rig neither loses, duplicates nor reorders frames.

A soak is an ordinary multi-process ``hil run`` (plant at 1 kHz, ECU at 100 Hz, recorder, over the default
bus) with two additions:

* each node sends a test-only *sequence frame* after its frames of every tick (IDs :data:`hil.nodes.base.SOAK_IDS`,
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

import json
from pathlib import Path
from typing import Any

from hil.files import write_text_atomic
from hil.nodes.base import SOAK_IDS
from hil.run.sequence import SequenceChecker

__all__ = ["SequenceChecker", "run_soak"]
from hil.run.outputs import write_events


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
    from hil.files import out_dir
    from hil.nodes.base import TABLE_FREE_CONTROLLERS, make_table
    from hil.run.buses import resolve_bus
    from hil.run.children import RunOptions
    from hil.run.realtime import run_realtime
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
        "recorder_kernel_drops": info.get("recorder", {}).get("kernel_drops"),
        "problems": info.get("problems", []),
        "log": str(out / "candump.log"),
    }

    report["events"] = write_events(out, info.get("nodes", {}))  # DIR/events.jsonl: timeouts, safe states ...
    write_text_atomic(out / "soak.json", json.dumps(report, indent=2) + "\n")
    return report


