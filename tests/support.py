"""Helpers shared by test modules (importable because pytest puts this folder on sys.path)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import can

ROOT = Path(__file__).resolve().parents[1]


def marker_env(marker: str) -> dict[str, str]:
    """The environment of a test's `hil` process: marked (see :func:`marked_pids`), the source tree importable."""
    return {**os.environ, "HIL_TEST_MARKER": marker, "PYTHONPATH": str(ROOT)}


def start_run(marker: str, out: Path, *options: str) -> subprocess.Popen[str]:
    """`hil run --out OUT --no-progress OPTIONS...` as its own process, marked, stdout and stderr captured."""
    cmd = [sys.executable, "-m", "hil.cli", "run", *options, "--out", str(out), "--no-progress"]
    return subprocess.Popen(cmd, cwd=ROOT, env=marker_env(marker), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)


def reap(proc: subprocess.Popen[str]) -> None:
    """Kill a process a test started if it still runs, and wait for it (in a ``finally``)."""
    if proc.poll() is None:
        proc.kill()
        proc.wait()


def marked_pids(marker: str) -> list[int]:
    """PIDs of live processes whose environment carries HIL_TEST_MARKER=marker (children inherit it)."""
    tag = f"HIL_TEST_MARKER={marker}".encode()
    found = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            env = (entry / "environ").read_bytes()
        except OSError:
            continue
        if tag in env.split(b"\0"):
            found.append(int(entry.name))
    return found


class FakeBus(can.BusABC):
    """A python-can bus for unit tests: keeps what is sent (``sent``), hands out what the test queued
    (``incoming``, oldest first), never waits."""

    def __init__(self, incoming: list[can.Message] | None = None) -> None:
        self.sent: list[can.Message] = []
        self.incoming: list[can.Message] = incoming if incoming is not None else []
        super().__init__(channel="fake")

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self.sent.append(msg)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        return (self.incoming.pop(0) if self.incoming else None), False
