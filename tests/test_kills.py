"""A part killed during a real-time run: the verdict says so (README, "Every run ends with a verdict": a process
that died or reported nothing is ``failed``, exit status 3) and names the dead part.

The run's children are found as tests/test_verdict.py finds its recorder: by the test's marker in their
environment (tests/support.py), then told apart by what the kernel shows of them: the broker is the one that
listens on a TCP socket, the recorder the one holding candump.log, the resource tracker says so on its command
line, and of the two nodes the plant is spawned first. The summary's ``pids`` block confirms the choice after
the run. Marked realtime and slow (a 4 s run each).
"""

from __future__ import annotations

import json
import os
import signal
import time
import uuid
from pathlib import Path

import pytest
from support import marked_pids, marker_env, reap, start_run

from hil.run.verdict import EXIT_CODES

ROOT = Path(__file__).resolve().parents[1]
LISTEN = "0A"  # TCP state of a listening socket in /proc/net/tcp*


run_env = marker_env  # the name tests/test_flood.py imports


def _socket_inodes(pid: int) -> set[str]:
    inodes = set()
    try:
        for fd in os.listdir(f"/proc/{pid}/fd"):
            try:
                target = os.readlink(f"/proc/{pid}/fd/{fd}")
            except OSError:
                continue
            if target.startswith("socket:["):
                inodes.add(target[len("socket:["):-1])
    except OSError:
        pass
    return inodes


def listening_port(pid: int) -> int | None:
    """The TCP port process ``pid`` listens on (the broker's), or None."""
    inodes = _socket_inodes(pid)
    for proto in ("tcp", "tcp6"):
        try:
            rows = Path(f"/proc/net/{proto}").read_text().splitlines()[1:]
        except OSError:
            continue
        for row in rows:
            cols = row.split()
            if len(cols) > 9 and cols[3] == LISTEN and cols[9] in inodes:
                return int(cols[1].rsplit(":", 1)[1], 16)
    return None


def _holds(pid: int, path: Path) -> bool:
    try:
        return any(os.readlink(f"/proc/{pid}/fd/{fd}") == str(path) for fd in os.listdir(f"/proc/{pid}/fd"))
    except OSError:
        return False


def _start_time(pid: int) -> int:
    stat = Path(f"/proc/{pid}/stat").read_text()
    return int(stat.rsplit(")", 1)[1].split()[19])  # field 22, starttime (clock ticks since boot)


def find_parts(marker: str, runner: int, log: Path, timeout: float = 30.0) -> dict[str, int]:
    """{"broker", "recorder", "plant", "ecu"}: the pids of a real-time run's children, once all are up."""
    deadline = time.monotonic() + timeout
    parts: dict[str, int] = {}
    while time.monotonic() < deadline:
        time.sleep(0.1)
        parts = {}
        nodes = []
        for pid in marked_pids(marker):
            try:
                cmdline = Path(f"/proc/{pid}/cmdline").read_bytes()
            except OSError:
                continue
            if pid == runner or b"resource_tracker" in cmdline or b"spawn_main" not in cmdline:
                continue
            if listening_port(pid) is not None:
                parts["broker"] = pid
            elif log.exists() and _holds(pid, log.resolve()):
                parts["recorder"] = pid
            else:
                nodes.append(pid)
        if "broker" in parts and "recorder" in parts and len(nodes) == 2:
            try:
                plant, ecu = sorted(nodes, key=lambda p: (_start_time(p), p))
            except OSError:
                continue
            return {**parts, "plant": plant, "ecu": ecu}
    raise AssertionError(f"not every part of the run was found (seen: {parts})")


def kill_marked(marker: str) -> None:
    for pid in marked_pids(marker):
        try:
            os.kill(pid, signal.SIGKILL)
        except ProcessLookupError:
            pass


@pytest.mark.realtime
@pytest.mark.slow
@pytest.mark.parametrize("part", ["plant", "ecu", "broker"])
def test_a_part_killed_mid_run_fails_the_run_and_is_named(tmp_path: Path, part: str) -> None:
    marker = uuid.uuid4().hex
    out = tmp_path / "run"
    p = start_run(marker, out, "--bus", "auto", "--duration", "4")
    try:
        pids = find_parts(marker, p.pid, out / "candump.log")
        time.sleep(2.0)  # well into the run (0.3 s standstill, then the scenario)
        assert p.poll() is None, "the run ended before the kill"
        os.kill(pids[part], signal.SIGKILL)
        # the runner's bounds: the nodes' deadline, 10 s for the recorder, 5 s for the broker, the reaping
        _, err = p.communicate(timeout=150)
    finally:
        reap(p)
        kill_marked(marker)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["pids"][part] == pids[part], (summary["pids"], pids)  # the test killed the part it meant to
    assert summary["status"] == "failed", summary["problems"]
    assert p.returncode == EXIT_CODES["failed"] == 3, err
    assert any(f"the {part} process (pid {pids[part]})" in x for x in summary["problems"]), summary["problems"]
    assert "run failed" in err and "Traceback" not in err
