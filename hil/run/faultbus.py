"""Fault injection at run time: :class:`FaultBus` wraps a node's bus and applies a schedule's frame, insert
and bus faults on the way out; :class:`SensorFaults` bends the plant's sensor readings (the schedule:
:mod:`hil.run.faults`)."""

from __future__ import annotations

import bisect
import copy
import heapq
import math
import random
from dataclasses import dataclass, field
from typing import Any

import can

from core.units import MPA
from hil.run.faults import BUS_KINDS, FRAME_KINDS, INSERT_KINDS, Fault, InjectionLog
from hil.wire import e2e


@dataclass
class _Active:
    event: int
    fault: Fault
    done: int = 0  # frames affected so far
    started: bool = False
    finished: bool = False
    stale: int | None = None
    extra: dict[str, Any] = field(default_factory=dict)
    rank: int = 0  # position in the list the bus or hook was given: the order faults are tried in

    def window(self, t: float) -> bool:
        """Is this fault active at ``t`` (and, for counted faults, frames still to affect)?"""
        f = self.fault
        if t < f.at - 1e-9:
            return False
        if f.duration > 0:
            return t < f.at + f.duration - 1e-9
        return self.done < f.count

    def over(self, t: float) -> bool:
        """Will this fault never be active again (node time only moves forward)?"""
        f = self.fault
        if f.duration > 0:
            return t >= f.at + f.duration - 1e-9
        return self.done >= f.count


class _Due:
    """Faults handed out when their time comes, so that a node's per-frame (per-sample) work depends on the
    faults active at the moment, not on how many are scheduled: a queue in time order and a cursor."""

    def __init__(self, faults: list[tuple[int, Fault]]) -> None:
        queue = [_Active(i, f, rank=r) for r, (i, f) in enumerate(faults)]
        queue.sort(key=lambda a: (a.fault.at, a.rank))
        self._queue = queue
        self._next = 0
        self.next_at = queue[0].fault.at - 1e-9 if queue else math.inf  # (window's tolerance) nothing due before

    def pop_due(self, t: float) -> list[_Active]:
        """The faults not handed out yet whose start ``at`` is ``t`` or earlier, in time order."""
        q = self._queue
        start = self._next
        end = start
        while end < len(q) and t >= q[end].fault.at - 1e-9:
            end += 1
        self._next = end
        self.next_at = q[end].fault.at - 1e-9 if end < len(q) else math.inf
        return q[start:end]


def _insert(active: list[_Active], a: _Active) -> None:
    bisect.insort(active, a, key=lambda x: x.rank)


def _drop_spent(active: list[_Active], t: float) -> None:
    """Remove the faults at the head of ``active`` that will never be active again."""
    k = 0
    while k < len(active) and active[k].over(t):
        k += 1
    if k:
        del active[:k]


def _emulates_error_frames(bus: can.BusABC) -> bool:
    from hil.bus.local import LocalBus
    from hil.bus.sim import SimBus

    try:
        from can.interfaces.virtual import VirtualBus
    except ImportError:  # pragma: no cover
        VirtualBus = ()  # type: ignore[assignment,misc]
    return isinstance(bus, (LocalBus, SimBus, VirtualBus))


class FaultBus(can.BusABC):
    """Wraps a node's bus and applies that node's share of a :class:`FaultSchedule` to what it sends.

    The driver calls :meth:`advance` with the node's time before each step (it releases delayed frames);
    ``send`` uses the same time, which only moves forward. ``recv`` and everything else pass straight through.

    Cost: a scheduled fault is looked at only from its ``at`` on and until it is over (its frames had, its
    window past), so a send costs the same with ten scheduled faults as with :data:`MAX_EVENTS`.
    """

    def __init__(self, inner: can.BusABC, faults: list[tuple[int, Fault]], codec: Any, log: InjectionLog,
                 role: str, **kwargs: Any) -> None:
        self.inner = inner
        self.codec = codec
        self.log = log
        self.role = role
        self.now = 0.0
        # scheduled faults wait in _due until their time; only the started, unfinished ones are looked at
        # per frame (the frame faults by frame ID), so the cost of a send does not grow with the schedule
        self._due = _Due(faults)
        self._frame_ids = {f.message: codec.frame_id(f.message) for _, f in faults if f.kind in FRAME_KINDS}
        self._by_id: dict[int, list[_Active]] = {}
        self._inserts: list[_Active] = []
        self._bus_off: list[_Active] = []
        self._held: list[tuple[float, int, can.Message]] = []
        self._seq = 0
        self._last_counter: dict[int, int] = {}
        self._errors_ok = _emulates_error_frames(inner)
        self.stats = {"dropped": 0, "delayed": 0, "duplicated": 0, "mutated": 0, "inserted": 0,
                      "suppressed": 0, "skipped": 0}
        self.channel_info = f"fault injection on {getattr(inner, 'channel_info', 'a bus')}"
        super().__init__(channel=getattr(inner, "channel", None) or "faults", **kwargs)

    # -- time

    def advance(self, t: float) -> None:
        """The node's time is now ``t``: send the delayed frames that are due."""
        self.now = t
        held = self._held
        while held and held[0][0] <= t + 1e-9:
            release, _, msg = heapq.heappop(held)
            try:
                self.inner.send(msg)
            except can.CanError:
                pass

    # -- the wrapper

    def _record(self, a: _Active, what: str, msg: can.Message | None = None, **detail: Any) -> None:
        f = a.fault
        rec: dict[str, Any] = {"action": what}
        if msg is not None:
            rec["id"] = msg.arbitration_id
            name = self.codec.name_of(msg.arbitration_id)
            if name is not None:
                rec["message"] = name
            data = bytes(msg.data)
            if len(data) in e2e.E2E_LENGTHS and name is not None:
                rec["counter"] = e2e.counter_of(data)
        rec.update(detail)
        self.log.add(self.now, self.role, f.kind, a.event, **rec)

    def _send_error_frame(self, a: _Active, why: str) -> None:
        if not self._errors_ok:
            self.stats["skipped"] += 1
            self._record(a, "skipped", reason=f"{type(self.inner).__name__} cannot carry emulated error frames")
            return
        err = can.Message(timestamp=self._stamp(), is_error_frame=True, arbitration_id=0, dlc=8,
                          data=bytes(8), is_extended_id=False, check=False)
        self.inner.send(err)
        self.stats["inserted"] += 1
        self._record(a, why)

    def _stamp(self, msg: can.Message | None = None) -> float:
        return self.log.epoch + self.now

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        now = self.now
        if self._held:
            self.advance(now)
        if now >= self._due.next_at:
            self._start_due(now)
        if self._bus_off:
            off = self._bus_off
            for a in off:
                if a.window(now):
                    _drop_spent(off, now)  # the ones before this one are over (their end recorded above)
                    if not a.started:
                        a.started = True
                        self._send_error_frame(a, "bus-off entered (emulated)")
                    self.stats["suppressed"] += 1
                    a.done += 1
                    self._record(a, "suppressed", msg)
                    raise can.CanOperationError("bus-off (emulated by hil.run.faults): frame not sent")
                if a.started and not a.finished:
                    a.finished = True
                    self._record(a, "bus-off left (emulated)", frames=a.done)
            _drop_spent(off, now)
        if self._inserts:
            for a in self._inserts:
                if a.window(now):
                    a.done += 1
                    if a.fault.kind == "error_frame":
                        self._send_error_frame(a, "inserted")
                    else:
                        extra = can.Message(timestamp=self._stamp(), arbitration_id=a.fault.frame_id,
                                            data=bytes([0xA5] * 8), is_extended_id=False, check=False)
                        self.inner.send(extra)
                        self.stats["inserted"] += 1
                        self._record(a, "inserted", extra)
            if any(a.over(now) for a in self._inserts):
                self._inserts = [a for a in self._inserts if not a.over(now)]
        fid = msg.arbitration_id
        data = bytes(msg.data)
        own_counter = e2e.counter_of(data) if len(data) in e2e.E2E_LENGTHS else None
        actives = self._by_id.get(fid)
        try:
            if actives:
                for a in actives:
                    if a.window(now):
                        a.done += 1
                        self._apply(a, msg, data)
                        return
            self.inner.send(msg, timeout)
        finally:
            if own_counter is not None:
                self._last_counter[fid] = own_counter
            if actives:
                # the faults skipped above are over (time moves forward) and so is the one applied, once it
                # has had its frames: they lead the list and go, so each is looked at O(1) times in all
                _drop_spent(actives, now)
                if not actives:
                    del self._by_id[fid]

    def _start_due(self, now: float) -> None:
        """Move the faults whose time has come to the lists :meth:`send` looks at (in schedule order)."""
        for a in self._due.pop_due(now):
            kind = a.fault.kind
            if kind in FRAME_KINDS:
                _insert(self._by_id.setdefault(self._frame_ids[a.fault.message], []), a)
            elif kind in INSERT_KINDS:
                _insert(self._inserts, a)
            elif kind in BUS_KINDS:
                _insert(self._bus_off, a)

    def _apply(self, a: _Active, msg: can.Message, data: bytes) -> None:
        kind = a.fault.kind
        f = a.fault
        if kind == "drop":
            self.stats["dropped"] += 1
            self._record(a, "dropped", msg)
            return
        if kind == "delay":
            release = self.now + f.delay_ms / 1000.0
            late = copy.copy(msg)
            late.timestamp = self.log.epoch + release
            self._seq += 1
            heapq.heappush(self._held, (release, self._seq, late))
            self.stats["delayed"] += 1
            self._record(a, "delayed", msg, until=round(release, 6))
            return
        if kind == "duplicate":
            self.inner.send(msg)
            self.inner.send(copy.copy(msg))
            self.stats["duplicated"] += 1
            self._record(a, "duplicated", msg)
            return
        buf = bytearray(data)
        detail: dict[str, Any] = {}
        if kind == "stale_counter":
            if a.stale is None:
                a.stale = self._last_counter.get(msg.arbitration_id, 0)
            if len(buf) in e2e.E2E_LENGTHS:
                e2e.protect(msg.arbitration_id, buf, a.stale)
            detail["stale_counter"] = a.stale
        elif kind == "corrupt_crc":
            if len(buf) in e2e.E2E_LENGTHS:
                buf[-1] ^= 0xFF
        elif kind == "corrupt_payload":
            if f.bit // 8 < len(buf):
                buf[f.bit // 8] ^= 1 << (f.bit % 8)
            if f.fix_crc and len(buf) in e2e.E2E_LENGTHS:
                buf[-1] = e2e.profile11_crc(msg.arbitration_id, bytes(buf[:-1]))
            detail.update(bit=f.bit, fix_crc=f.fix_crc)
        elif kind == "wrong_dlc":
            buf = buf[: f.dlc] if f.dlc < len(buf) else buf + bytes(f.dlc - len(buf))
            detail["dlc"] = f.dlc
        out = can.Message(timestamp=msg.timestamp, arbitration_id=msg.arbitration_id, data=bytes(buf),
                          dlc=len(buf), is_extended_id=msg.is_extended_id, check=False)
        self.inner.send(out)
        self.stats["mutated"] += 1
        self._record(a, "mutated", msg, **detail)

    def recv(self, timeout: float | None = None) -> can.Message | None:
        return self.inner.recv(timeout)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        return self.inner.recv(timeout), False

    def shutdown(self) -> None:
        if self._is_shutdown:
            return
        super().shutdown()
        self.inner.shutdown()


class SensorFaults:
    """The plant's sensor hook (``PlantNode.sensor_hook``): stuck, bias, noise, drift on one reading.

    Readings are ``[master, wheel1, ...]`` in Pa (SI, as the plant reads them); channel 0 is the master sensor.
    The schedule states values in MPa (``value``, ``sigma``, ``rate`` per second), converted here. Each
    fault acts during ``[at, at + duration)`` (``duration`` 0: to the end of the run). Noise is seeded from
    the schedule's seed.
    """

    def __init__(self, faults: list[tuple[int, Fault]], log: InjectionLog, seed: int = 0) -> None:
        # as in FaultBus: faults wait in _due until their time, and only the started ones cost per sample
        self._due = _Due(faults)
        self._active: list[_Active] = []
        self.log = log
        self._rng = random.Random(seed)

    def __call__(self, t: float, readings: list[float]) -> list[float]:
        if t >= self._due.next_at:
            for a in self._due.pop_due(t):
                _insert(self._active, a)
        if not self._active:
            return readings
        spent = False
        for a in self._active:
            f = a.fault
            on = t >= f.at - 1e-9 and (f.duration <= 0 or t < f.at + f.duration - 1e-9)
            if not on:
                if a.started and not a.finished:
                    a.finished = True
                    self.log.add(t, "plant", f.kind, a.event, action="ended", channel=f.channel,
                                 samples=a.done)
                spent = spent or (f.duration > 0 and t >= f.at + f.duration - 1e-9)
                continue
            if f.channel >= len(readings):
                continue
            v = readings[f.channel]
            if not a.started:
                a.started = True
                a.extra["hold"] = v
                self.log.add(t, "plant", f.kind, a.event, action="started", channel=f.channel,
                             reading=round(v / MPA, 6), value=f.value, sigma=f.sigma, rate=f.rate)
            if f.kind == "sensor_stuck":
                v = a.extra["hold"]
            elif f.kind == "sensor_bias":
                v += f.value * MPA
            elif f.kind == "sensor_noise":
                v += self._rng.gauss(0.0, f.sigma) * MPA
            elif f.kind == "sensor_drift":
                v += f.rate * MPA * (t - f.at)
            readings[f.channel] = v
            a.done += 1
        if spent:
            self._active = [a for a in self._active
                            if a.fault.duration <= 0 or t < a.fault.at + a.fault.duration - 1e-9]
        return readings
