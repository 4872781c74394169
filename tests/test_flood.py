"""A foreign client flooding the run's local bus: the run is ``degraded``, not ``ok``, and the flood is named.

A real-time `hil run --bus local` (its own broker); while it runs, a python-can client of this test joins the
same broker (found as the run's child that listens on a TCP port) and sends an ID the DBC does not have as fast
as it can, far beyond the broker's 10 000 frames/s per sender. The broker reads it no faster and lists it in its
``floods``; the verdict must degrade the run and say so (README, the verdict table: "frames or clients from
outside the run"). Marked realtime and slow (a 4 s run).
"""

from __future__ import annotations

import json
import threading
import time
import uuid
from pathlib import Path

import can
import pytest
from support import reap, start_run
from test_kills import find_parts, kill_marked, listening_port

import hil.bus.local  # noqa: F401  (registers the hil-local interface with python-can)
from hil.bus.broker import MAX_RATE_FPS
from hil.run.verdict import EXIT_CODES

ROOT = Path(__file__).resolve().parents[1]
FLOOD_ID = 0x5A5  # in neither DBC
FLOOD_S = 2.5


def _flood(channel: str, sent: list[int], stop: threading.Event) -> None:
    """Send FLOOD_ID back to back for FLOOD_S seconds (or until ``stop``); counts what the bus took."""
    msg = can.Message(arbitration_id=FLOOD_ID, data=bytes(8), is_extended_id=False)
    with can.Bus(interface="hil-local", channel=channel) as bus:
        end = time.monotonic() + FLOOD_S
        while time.monotonic() < end and not stop.is_set():
            try:
                bus.send(msg, timeout=0.01)
                sent[0] += 1
            except can.CanError:  # the sender's queue is full: the broker reads it no faster than its limit
                time.sleep(0.0002)


@pytest.mark.realtime
@pytest.mark.slow
def test_a_foreign_client_flooding_the_local_bus_degrades_the_run(tmp_path: Path) -> None:
    marker = uuid.uuid4().hex
    out = tmp_path / "run"
    p = start_run(marker, out, "--bus", "local", "--duration", "4")
    sent = [0]
    stop = threading.Event()
    flooder = None
    try:
        parts = find_parts(marker, p.pid, out / "candump.log")
        port = listening_port(parts["broker"])
        assert port is not None
        time.sleep(0.8)  # the run has started (the runner hands out the start instant once all are ready)
        flooder = threading.Thread(target=_flood, args=(f"127.0.0.1:{port}", sent, stop), daemon=True)
        t0 = time.monotonic()
        flooder.start()
        flooder.join(FLOOD_S + 5)
        took = time.monotonic() - t0
        _, err = p.communicate(timeout=120)
    finally:
        stop.set()
        if flooder is not None:
            flooder.join(5)
        reap(p)
        kill_marked(marker)
    summary = json.loads((out / "summary.json").read_text())
    assert sent[0] > MAX_RATE_FPS * took, f"the test's client sent only {sent[0]} frames in {took:.1f} s"
    floods = summary["bus"]["broker"]["floods"]
    assert floods and max(f["frames_per_s"] for f in floods) > MAX_RATE_FPS / 2, floods
    assert summary["status"] == "degraded", summary["problems"]
    assert p.returncode == EXIT_CODES["degraded"] == 1, err
    assert any("flooded the local bus" in x for x in summary["problems"]), summary["problems"]
    assert any(hex(FLOOD_ID) in x and "not in the DBC" in x for x in summary["problems"]), summary["problems"]
