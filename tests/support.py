"""Helpers shared by test modules (importable because pytest puts this folder on sys.path)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable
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


def interrupt_when(proc: subprocess.Popen[str], ready: Callable[[], bool], sig: int = signal.SIGINT,
                   settle_s: float = 0.0, wait_s: float = 40.0) -> str:
    """Wait (at most ``wait_s``) until ``ready()``, then ``settle_s`` more, send ``sig`` and return the process's
    stderr once it has exited; the process is killed and reaped whatever happens."""
    try:
        deadline = time.monotonic() + wait_s
        while time.monotonic() < deadline and not ready():
            time.sleep(0.05)
        time.sleep(settle_s)
        proc.send_signal(sig)
        _, err = proc.communicate(timeout=60)
        return err
    finally:
        reap(proc)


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


def ended_well_but_for_timing(returncode: int | None, stderr: str) -> bool:
    """A standalone node's exit: 0, or 1 with only missed deadlines among its `problem:` lines. A node exits 1 for
    those (`hil run`'s limit); on this shared VM they are the machine's, and a test that judges the node's
    behaviour, not its timing, takes them as a clean end (timing has benchmarks of its own)."""
    if returncode == 0:
        return True
    problems = [ln for ln in stderr.splitlines() if ln.startswith("problem: ")]
    return returncode == 1 and bool(problems) and all(" deadlines, ran " in ln for ln in problems)
