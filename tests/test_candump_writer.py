"""The recorder's candump writer (hil.nodes.recorder.CandumpWriter) writes what python-can's writer writes."""

from __future__ import annotations

import io
import random

import can

from hil.nodes.recorder import CandumpWriter


def _messages(seed: int, n: int) -> list[can.Message]:
    rng = random.Random(seed)
    out = []
    t = 1_700_000_000.0
    for _ in range(n):
        t += rng.choice([0.0, 1e-6, 0.000999, 0.01, -0.002])  # equal, tiny and backward steps too
        kind = rng.choice(["classic"] * 6 + ["extended", "remote", "error", "fd", "channel", "none_ts", "tx"])
        fd = kind == "fd"
        length = rng.choice([0, 1, 8, 12, 64]) if fd else rng.randint(0, 8)
        msg = can.Message(
            timestamp=None if kind == "none_ts" else t,
            arbitration_id=rng.randrange(1 << 29) if kind == "extended" else rng.randrange(1 << 11),
            is_extended_id=kind == "extended",
            is_remote_frame=kind == "remote",
            is_error_frame=kind == "error",
            is_fd=fd,
            bitrate_switch=fd and rng.random() < 0.5,
            error_state_indicator=fd and rng.random() < 0.3,
            data=bytes(rng.randrange(256) for _ in range(length)) if kind not in ("remote", "error") else b"",
            channel=rng.choice(["vcan1", 0, "2"]) if kind == "channel" else None,
            is_rx=kind != "tx",
            check=False,
        )
        out.append(msg)
    return out


def _write(cls: type[can.CanutilsLogWriter], msgs: list[can.Message], channel: str) -> str:
    buf = io.StringIO()
    writer = cls(buf, channel=channel)
    for m in msgs:
        writer.on_message_received(m)
    return buf.getvalue()


def test_fast_writer_matches_python_can_line_for_line() -> None:
    for seed in range(5):
        msgs = _messages(seed, 3000)
        for channel in ("vcan0", "0"):
            ours = _write(CandumpWriter, msgs, channel)
            theirs = _write(can.CanutilsLogWriter, msgs, channel)
            assert ours.splitlines() == theirs.splitlines()
    assert " R\n" in ours and " T\n" in ours and "##" in ours  # the sample has both directions and FD lines
