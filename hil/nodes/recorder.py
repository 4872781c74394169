"""The recorder node: every frame on its bus into a candump log writer (and any extra listeners)."""

from __future__ import annotations

from typing import Any

import can

__all__ = ["RecorderNode"]


class RecorderNode:
    """Drains a bus into a listener (a ``can.CanutilsLogWriter``), writing every frame as channel vcan0.

    ``extra`` listeners (e.g. :class:`hil.run.soak.SequenceChecker`) see every frame too.
    """

    def __init__(self, bus: can.BusABC, writer: can.Listener, extra: tuple[Any, ...] = ()) -> None:
        self.bus = bus
        self.writer = writer
        self.extra = extra
        self.frames = 0

    def drain(self, timeout: float = 0.0) -> int:
        """Write every waiting frame; wait up to ``timeout`` for the first. Returns how many were written."""
        n = 0
        msg = self.bus.recv(timeout)
        while msg is not None:
            msg.channel = None  # the writer's default channel name (vcan0) for every frame
            msg.is_rx = True  # received by the recorder (socketcan marks frames of this host as sent: T)
            self.writer.on_message_received(msg)
            for listener in self.extra:
                listener.on_message_received(msg)
            n += 1
            msg = self.bus.recv(0.0)
        self.frames += n
        return n

    def flush(self) -> None:
        """Push what the writer buffered to the file (so a killed recorder loses at most one interval)."""
        file = getattr(self.writer, "file", None)
        if file is not None and not file.closed:
            file.flush()
