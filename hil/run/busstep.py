"""Lockstep across processes: plant, ECU and recorder apart, over any python-can bus, in simulated time.

The in-process lockstep (:mod:`hil.run.lockstep`) runs the kernel's order (:mod:`hil.sim.kernel`) in one loop.
Here each node has its own process (or machine), and the order is kept by the sync frames of
:mod:`hil.wire.sync` on the bus itself; no process reads a clock to decide anything:

* the rig, at the first tick of each ECU period, waits for the ECU's ``LockstepStep`` of that period, then runs
  the tick, then sends ``LockstepTick(k)``; between periods it does not wait at all;
* the ECU, before step ``j`` (tick ``k = j * every``), waits for ``LockstepTick(k - 1)``: it then holds exactly
  what the plant published up to the end of the tick before, as in the kernel; it steps, then sends
  ``LockstepStep(j)``;
* the recorder writes every other frame, stamped with simulated time, and stops at the rig's END; with
  ``wait_recorder`` the rig also waits, at the first tick of each period, for the recorder's
  ``LockstepRecorded`` of that period (its flow control: ``hil run`` always asks for it);

Every received frame is stamped with the simulated time of the tick it belongs to (what came after
``LockstepTick(k - 1)`` belongs to tick ``k``), so the nodes and the log see the timestamps of the in-process
lockstep and, for one seed, the same frames byte for byte. The sync frames never reach a node or the log.

Start: the rig sends ``HELLO`` every 0.1 s until the ECU's step 0 (and the recorder's first
``LockstepRecorded``) arrive; the ECU and the recorder wait for a HELLO. The recorder must be on the bus before
the rig starts (``hil run`` starts it first and waits for it). A missing peer,
a lost sync frame or a malformed one stops the waiting side with a clear error after ``timeout`` wall seconds:
the only use of a clock here is to not wait forever.
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Callable
from typing import Any

import can

from hil.errors import BusError, ConfigError
from hil.wire import sync

__all__ = ["Link", "LinkBus", "ecu_lockstep", "plant_lockstep", "record_lockstep"]

HELLO_EVERY_S = 0.1


class Link:
    """One process's end of the lockstep protocol on a python-can bus.

    Frames read from the bus go through :meth:`take`: sync frames update what the peers have done, every other
    frame is stamped with :attr:`stamp` (simulated seconds) and queued for the node (:meth:`bus`).
    """

    def __init__(self, raw: can.BusABC, tick: float, *, timeout: float = 30.0, follow_ticks: bool = True,
                 every: int = 10, fingerprint: int | None = None, role: str = "node") -> None:
        self.raw = raw
        self.tick = tick
        self.every = every
        self.fingerprint = fingerprint  # the DBC's (hil.wire.sync.fingerprint); a rig's HELLO must carry it
        self.role = role  # "rig", "ecu", "recorder": what this end may plausibly receive
        self.timeout = timeout
        self.follow_ticks = follow_ticks  # stamp = the time of the tick after the newest LockstepTick
        self.queue: deque[can.Message] = deque()
        self.stamp = 0.0
        self.tick_done = -1
        self.step_done = -1
        self.recorded = -1
        self.hello = False
        self.recorder_hello = False  # a recorder said it is on the bus
        self.end_tick: int | None = None
        self.sync_frames = 0
        self.sync_gaps = 0  # sync indices that never arrived (a lost frame)
        self.sent_sync = 0
        self.sent_tick = -1  # newest tick index this end sent (the rig)
        self.sent_step = -1  # newest step index this end sent (the ECU)

    def take(self, msg: can.Message) -> None:
        fid = msg.arbitration_id
        if fid in sync.SYNC_IDS and not msg.is_extended_id and not msg.is_error_frame:
            s = sync.decode(fid, bytes(msg.data))
            self.sync_frames += 1
            if s.hello:
                if fid == sync.RECORDED_ID:  # a recorder on the bus: only a rig that waits for it cares
                    if self.role == "rig":
                        if self.fingerprint is not None and s.fingerprint != self.fingerprint:
                            raise BusError(f"lockstep: the recorder's DBC is not the rig's (fingerprint "
                                           f"{s.fingerprint:06x}, ours {self.fingerprint:06x}); give both the "
                                           "same --dbc")
                        self.recorder_hello = True
                    return
                if self.fingerprint is not None and s.fingerprint != self.fingerprint:
                    raise BusError(f"lockstep: the rig's DBC is not this {self.role}'s (fingerprint "
                                   f"{s.fingerprint:06x}, ours {self.fingerprint:06x}); give both the same --dbc")
                self.hello = True
                return
            every = self.every
            if fid == sync.RECORDED_ID:
                if self.role == "rig" and s.index * every - 1 > self.sent_tick:
                    raise self._implausible("LockstepRecorded", s.index, f"the rig has sent ticks up to "
                                            f"{self.sent_tick} only")
                self.recorded = max(self.recorded, s.index)  # two recorders may acknowledge the same step
                return
            if fid == sync.TICK_ID:
                if s.index <= self.tick_done:
                    raise BusError(f"lockstep: LockstepTick {s.index} arrived after tick {self.tick_done}: a "
                                   "second rig on this bus? Run one `hil plant --lockstep` per bus")
                if self.role == "ecu" and s.index > (self.sent_step + 1) * every - 1:
                    raise self._implausible("LockstepTick", s.index, f"the ECU has done steps up to "
                                            f"{self.sent_step} only")
                if s.index > self.tick_done + 1:
                    self.sync_gaps += s.index - self.tick_done - 1
                self.tick_done = s.index
                if s.end:
                    self.end_tick = s.index
                if self.follow_ticks:
                    self.stamp = (self.tick_done + 1) * self.tick
            else:
                if s.index <= self.step_done:
                    raise BusError(f"lockstep: LockstepStep {s.index} arrived after step {self.step_done}: a "
                                   "second ECU on this bus? Run one `hil ecu --lockstep` per bus")
                if self.role == "rig" and s.index * every - 1 > self.sent_tick:
                    raise self._implausible("LockstepStep", s.index, f"the rig has sent ticks up to "
                                            f"{self.sent_tick} only")
                if s.index > self.step_done + 1:
                    self.sync_gaps += s.index - self.step_done - 1
                self.step_done = s.index
            return
        msg.timestamp = self.stamp
        self.queue.append(msg)

    @staticmethod
    def _implausible(name: str, index: int, why: str) -> BusError:
        return BusError(f"lockstep: {name} {index} cannot have been sent yet ({why}): a forged or foreign sync "
                        "frame on this bus; stop whatever else sends IDs 0x7F2..0x7F4")

    def pump(self, done: Callable[[], bool], what: str, timeout: float | None = None, *,
             soft: bool = False) -> bool:
        """Read the bus until ``done()``; after ``timeout`` wall seconds raise BusError (``soft``: return False)."""
        limit = self.timeout if timeout is None else timeout
        deadline = time.monotonic() + limit
        recv = self.raw.recv
        while not done():
            left = deadline - time.monotonic()
            if left <= 0:
                if soft:
                    return False
                raise BusError(f"lockstep: {what} did not come within {limit:g} s; is the other side running, "
                               "on this bus, with the same DBC? (a lost sync frame stops the run here too)")
            msg = recv(min(left, 0.5))
            if msg is not None:
                self.take(msg)
        return True

    def send_sync(self, frame_id: int, index: int, flags: int = 0) -> None:
        msg = can.Message(arbitration_id=frame_id, data=sync.encode(index, flags, self.fingerprint or 0),
                          is_extended_id=False, timestamp=self.stamp)
        try:
            self.raw.send(msg)
        except can.CanError as err:
            raise BusError(f"lockstep: the bus refused a sync frame ({err})") from err
        self.sent_sync += 1
        if frame_id == sync.TICK_ID and not flags & sync.HELLO:
            self.sent_tick = index
        elif frame_id == sync.STEP_ID:
            self.sent_step = index

    def bus(self) -> LinkBus:
        return LinkBus(self)

    def report(self) -> dict[str, Any]:
        return {"sync_frames_received": self.sync_frames, "sync_frames_sent": self.sent_sync,
                "sync_gaps": self.sync_gaps, "tick_done": self.tick_done, "step_done": self.step_done,
                "recorded": self.recorded}


class LinkBus(can.BusABC):
    """The node's bus in a cross-process lockstep run: it sends to the real bus and receives what the link
    queued (never waits: the driver has read everything the schedule says must be there)."""

    def __init__(self, link: Link, **kwargs: Any) -> None:
        self._link = link
        self.channel_info = f"lockstep over {getattr(link.raw, 'channel_info', 'a bus')}"
        super().__init__(channel="lockstep", **kwargs)

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self._link.raw.send(msg, timeout)

    def recv(self, timeout: float | None = None) -> can.Message | None:
        q = self._link.queue
        return q.popleft() if q else None

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        q = self._link.queue
        return (q.popleft() if q else None), False

    def shutdown(self) -> None:
        super().shutdown()  # the raw bus belongs to whoever opened it


def plant_lockstep(link: Link, step: Callable[[int, float], None], ticks: int, every: int, *,
                   hello_timeout: float | None = None, wait_recorder: bool = False,
                   finish: Callable[[float], None] | None = None) -> None:
    """The rig's side: ``step(k, t)`` runs plant tick ``k``; waits for the ECU (and with ``wait_recorder`` the
    recorder) where the kernel says it must. ``finish(t)`` runs after the last tick's step, before its END sync
    (the rig's end frames, stamped with that tick, as :func:`hil.run.lockstep.run_lockstep` sends them)."""
    if ticks < 1:
        raise ConfigError(f"a lockstep run of {ticks} plant ticks: give a duration of at least one tick "
                          f"({link.tick * 1e3:g} ms)")
    link.follow_ticks = False
    limit = link.timeout if hello_timeout is None else hello_timeout
    deadline = time.monotonic() + limit

    def joined() -> bool:
        return link.step_done >= 0 and (not wait_recorder or link.recorded >= 0)

    if wait_recorder:  # no HELLO before a recorder listens: the ECU starts on the HELLO
        link.pump(lambda: link.recorder_hello, "a recorder's HELLO (`hil record --lockstep`, started first)",
                  limit)
    while not joined():  # HELLO until the ECU's step 0 (and the recorder) are in
        if time.monotonic() > deadline:
            who = "no ECU" if link.step_done < 0 else "no recorder"
            raise BusError(f"lockstep: {who} answered the rig's hello within {limit:g} s; start `hil ecu "
                           "--lockstep` (and `hil record --lockstep`, before the rig) on the same bus")
        link.send_sync(sync.TICK_ID, 0, sync.HELLO)
        link.pump(joined, "", HELLO_EVERY_S, soft=True)
    tick = link.tick
    for k in range(ticks):
        t = k * tick
        link.stamp = t
        if k % every == 0 and k > 0:
            j = k // every
            link.pump(lambda j=j: link.step_done >= j, f"the ECU's step {j} (LockstepStep)")  # type: ignore[misc]
            if wait_recorder:
                link.pump(lambda j=j: link.recorded >= j,  # type: ignore[misc]
                          f"the recorder's acknowledgement of step {j} (LockstepRecorded)")
        step(k, t)
        if k == ticks - 1 and finish is not None:
            finish(t)
        link.send_sync(sync.TICK_ID, k, sync.END if k == ticks - 1 else 0)


def ecu_lockstep(link: Link, step: Callable[[int, float], None], every: int, *,
                 hello_timeout: float | None = None) -> int:
    """The ECU's side: ``step(j, t)`` runs control step ``j``; returns the steps run (until the rig's END)."""
    link.pump(lambda: link.hello, "the rig's HELLO",
              link.timeout if hello_timeout is None else hello_timeout)
    tick = link.tick
    j = 0
    while True:
        k = j * every
        if k > 0:
            link.pump(lambda k=k: link.tick_done >= k - 1 or link.end_tick is not None,  # type: ignore[misc]
                      f"the rig's tick {k - 1} (LockstepTick)")
            if link.end_tick is not None and k > link.end_tick:
                return j
        link.stamp = k * tick
        step(j, k * tick)
        link.send_sync(sync.STEP_ID, j)
        j += 1


NO_SYNC_S = 5.0
"""How long a lockstep recorder takes frames without any sync frame before it calls the bus a real-time one."""
NO_SYNC_FRAMES = 100
"""... and how many it must have taken by then (a real-time rig sends over a thousand a second)."""


def record_lockstep(link: Link, write: Callable[[can.Message], None], every: int, *,
                    start_timeout: float | None = None, acknowledge: bool = True,
                    flush: Callable[[], None] | None = None) -> int:
    """The recorder's side: every non-sync frame to ``write``, stamped; returns when the rig's END is in.

    ``acknowledge``: send ``LockstepRecorded(j)`` once everything before step ``j`` is written (the rig started
    with ``wait_recorder`` waits for it; one started without ignores it). ``flush`` is called before each."""
    q = link.queue
    written = 0
    acked = -1

    def drain() -> bool:
        nonlocal written, acked
        while q:
            write(q.popleft())
            written += 1
        if acknowledge and link.hello:
            # everything of ticks <= tick_done is in; step j starts at tick j * every
            j = (link.tick_done + 1) // every
            if j > acked:
                if flush is not None:
                    flush()
                link.send_sync(sync.RECORDED_ID, j)
                acked = j
        return link.end_tick is not None

    # the first frame may be a while: the other processes are being started. Meanwhile say we are here (a rig
    # that waits for a recorder sends its HELLO only after this one)
    limit = link.timeout if start_timeout is None else start_timeout
    deadline = time.monotonic() + limit

    def begun() -> bool:
        return bool(q) or link.hello or link.tick_done >= 0 or link.step_done >= 0

    while not begun():
        if time.monotonic() > deadline:
            raise BusError(f"lockstep: the first frame of the run did not come within {limit:g} s; start the rig "
                           "and the ECU on this bus")
        if acknowledge:
            link.send_sync(sync.RECORDED_ID, 0, sync.HELLO)
        link.pump(begun, "", HELLO_EVERY_S, soft=True)
    unsynced_since = time.monotonic()
    while True:
        if drain():
            return written
        if not (link.hello or link.tick_done >= 0 or link.step_done >= 0):
            # frames keep coming, but nobody steps the run (a stray frame or two before the rig starts is none)
            if written >= NO_SYNC_FRAMES and time.monotonic() - unsynced_since > NO_SYNC_S:
                raise BusError(f"lockstep: {written} frames came in {NO_SYNC_S:g} s but no lockstep sync frame: this "
                               "bus runs in real time (a rig or ECU without --lockstep?); record it without "
                               "--lockstep (the log so far has every frame at time 0)")
        msg = link.raw.recv(0.0)
        if msg is not None:
            link.take(msg)
            continue
        link.pump(lambda: bool(q) or link.end_tick is not None or (link.tick_done + 1) // every > acked,
                  "the next frame (the rig's END never came)")
