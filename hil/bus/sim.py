"""An in-process CAN bus for lockstep runs: python-can's bus interface over plain deques, no threads.

python-can's `virtual` interface deep-copies every frame for every receiver and goes through thread-safe
queues; in a lockstep run everything happens in one thread in simulated time, so that cost buys nothing.
Frames are shared, not copied: a node must not mutate a `can.Message` after sending it (none does).
"""

from __future__ import annotations

from collections import deque
from typing import Any

import can


class SimHub:
    """The wire: every frame sent by one member is queued for every other member."""

    def __init__(self) -> None:
        self.members: list[SimBus] = []

    def bus(self) -> SimBus:
        b = SimBus(self)
        self.members.append(b)
        return b


class SimBus(can.BusABC):
    """One node's connection to a `SimHub`."""

    def __init__(self, hub: SimHub, **kwargs: Any) -> None:
        self._hub = hub
        self._queue: deque[can.Message] = deque()
        self.channel_info = "lockstep simulation bus"
        super().__init__(channel="sim", **kwargs)

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        for member in self._hub.members:
            if member is not self:
                member._queue.append(msg)

    def recv(self, timeout: float | None = None) -> can.Message | None:
        """The newest-first queue without python-can's filter and clock handling (no filters here)."""
        q = self._queue
        return q.popleft() if q else None

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        # simulated time: a frame is either already there or not; waiting would never make one arrive
        q = self._queue
        return (q.popleft() if q else None), False

    def shutdown(self) -> None:
        if self in self._hub.members:
            self._hub.members.remove(self)
        super().shutdown()
