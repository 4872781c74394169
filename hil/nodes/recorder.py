"""The recorder node: every frame on its bus into a candump log writer (and any extra listeners)."""

from __future__ import annotations

from typing import Any

import can

__all__ = ["CandumpWriter", "RecorderNode"]


class CandumpWriter(can.CanutilsLogWriter):
    """python-can's candump -L writer with a fast path for the frames of this rig: a classic data frame with an
    11-bit ID, in time order, on the writer's default channel. Such a line is formatted here in one f-string,
    character for character as the parent writes it (a test compares the two on every kind of frame); every
    other frame (error, remote, extended, CAN FD, a time step back, a channel of its own) goes to the parent."""

    def __init__(self, file: Any, channel: str = "vcan0", append: bool = False) -> None:
        super().__init__(file, channel=channel, append=append)
        chan: Any = channel
        if isinstance(chan, int) or (isinstance(chan, str) and chan.isdigit()):
            chan = f"can{chan}"  # as the parent names a numbered channel
        self._prefix = f") {chan} "

    def on_message_received(self, msg: can.Message) -> None:
        ts = msg.timestamp
        last = self.last_timestamp
        if (last is None or ts is None or ts < last or msg.channel is not None or msg.is_error_frame
                or msg.is_extended_id or msg.is_remote_frame or msg.is_fd):
            super().on_message_received(msg)
            return
        self.file.write(f"({ts:f}{self._prefix}{msg.arbitration_id:03X}#{msg.data.hex().upper()}"
                        f"{' R' if msg.is_rx else ' T'}\n")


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
