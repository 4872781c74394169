"""Scripted fault injection: a schedule of faults, the bus wrapper that applies them, plant-side sensor faults.

A :class:`FaultSchedule` is a list of :class:`Fault` entries, from Python or a TOML (or, with pyyaml
installed, YAML) file (``hil run --faults FILE``; format in docs/reliability.md). Three mechanisms apply it:

* :class:`FaultBus`, a ``can.BusABC`` wrapped around a node's own bus: on ``send`` it drops, delays,
  duplicates or mutates that node's frames (stale counter, corrupt CRC, corrupt payload, wrong DLC), inserts
  frames with an unknown ID or error frames, and refuses to send during an emulated bus-off. Because it only
  wraps ``send``, it works on every python-can interface; what it cannot do on a given interface (error
  frames on SocketCAN or real hardware) it skips and records as skipped.
* :class:`SensorFaults`, the plant's sensor hook: stuck, bias, noise and drift on one pressure reading.
* process faults (ECU kill and restart, plant restart), carried out by the runner (:mod:`hil.run.runner`).

What is real and what is emulated: drops, delays, duplicates and every payload mutation produce exactly the
frames a faulty sender would produce, on any bus. Error frames are ``can.Message(is_error_frame=True)``
objects relayed by the local bus and the lockstep bus: no bit-level error signalling happens, receivers just
see an error frame as a SocketCAN node would. Bus-off is the sender's bus raising ``CanOperationError`` for
the duration, as a controller in bus-off refuses to transmit; there is no error counter behind it.

Every injection is written as one JSON line to the run's ``faults.jsonl``: ``t`` (seconds on the run's time
base, as the nodes' ``t_s``), ``timestamp`` (``t`` on the frames' timestamp base: ``epoch + t``), ``node``,
``kind``, ``event`` (the fault's index in the expanded schedule) and what was done (``message``, ``id``,
``counter`` ...), so a candump assertion can find the frame: its log time is ``timestamp - log.time_origin``.
"""

from __future__ import annotations

import bisect
import copy
import dataclasses
import difflib
import heapq
import json
import math
import os
import random
import tomllib
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO

import can

from hil.errors import ConfigError
from hil.files import read_regular as _read_regular
from hil.wire import e2e

__all__ = [
    "FRAME_KINDS",
    "KINDS",
    "Fault",
    "FaultBus",
    "FaultError",
    "FaultSchedule",
    "InjectionLog",
    "MAX_EVENTS",
    "MAX_FILE_BYTES",
    "SensorFaults",
    "load_injections",
]

FRAME_KINDS = ("drop", "delay", "duplicate", "stale_counter", "corrupt_crc", "corrupt_payload", "wrong_dlc")
"""Faults on the frames of one message, applied by the sender's :class:`FaultBus`."""
INSERT_KINDS = ("unknown_id", "error_frame")
"""Extra frames a node's :class:`FaultBus` puts on the bus."""
BUS_KINDS = ("bus_off",)
SENSOR_KINDS = ("sensor_stuck", "sensor_bias", "sensor_noise", "sensor_drift")
PROCESS_KINDS = ("ecu_restart", "plant_restart")
KINDS = FRAME_KINDS + INSERT_KINDS + BUS_KINDS + SENSOR_KINDS + PROCESS_KINDS
ROLES = ("plant", "ecu")

MAX_EVENTS = 100_000
"""Most fault events one schedule may expand to (every repetition counts); a bigger one is refused when built."""
MAX_FILE_BYTES = 10 * 1024 * 1024
"""Largest faults file :meth:`FaultSchedule.load` reads (10 MiB); schedules are a few kB."""


class FaultError(ConfigError):
    """A fault schedule is malformed: unknown kind or key, missing or out-of-range value."""


@dataclass(frozen=True)
class Fault:
    """One scheduled fault. Times in seconds since the run's start; pressures in MPa.

    ``count`` frames of ``message`` from ``at`` on are affected (a burst when > 1); with ``duration`` > 0 the
    frame kinds affect every frame in ``[at, at + duration)`` instead. ``repeat``/``every`` repeat the fault.
    """

    kind: str
    at: float
    message: str = ""
    count: int = 1
    duration: float = 0.0
    delay_ms: float = 0.0
    dlc: int = 7
    frame_id: int = 0x7E5
    node: str = ""
    channel: int = 1
    value: float = 0.0
    sigma: float = 0.0
    rate: float = 0.0
    bit: int = 0
    fix_crc: bool = False
    down: float = 0.0
    repeat: int = 1
    every: float = 0.0

    def label(self) -> str:
        where = self.message or self.node or (f"channel {self.channel}" if self.kind in SENSOR_KINDS else "")
        return f"{self.kind}({where})" if where else self.kind


_KEYS = {f.name for f in dataclasses.fields(Fault)}
_ALIASES = {"id": "frame_id"}


def _message_sender(codec: Any, message: str) -> str:
    senders = codec.database.get_message_by_name(message).senders
    return "plant" if "PLANT" in senders else "ecu"


def _check(f: Fault, where: str, codec: Any, channels: int | None = None) -> Fault:
    def bad(text: str) -> FaultError:
        return FaultError(f"{where} ({f.kind}): {text}; see docs/reliability.md for the format")

    if f.kind not in KINDS:
        close = difflib.get_close_matches(f.kind, KINDS, n=1)
        hint = f" (did you mean '{close[0]}'?)" if close else ""
        raise FaultError(f"{where}: unknown fault kind {f.kind!r}{hint}; known: {', '.join(KINDS)}")
    for name in ("at", "duration", "delay_ms", "value", "sigma", "rate", "down", "every"):
        v = getattr(f, name)
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise bad(f"'{name}' must be a finite number, got {v!r}")
    for name in ("count", "dlc", "frame_id", "channel", "bit", "repeat"):
        v = getattr(f, name)
        if isinstance(v, bool) or not isinstance(v, int):
            raise bad(f"'{name}' must be an integer, got {v!r}")
    if f.at < 0:
        raise bad(f"'at' = {f.at} s is before the run starts; give seconds from the start, >= 0")
    if f.duration < 0 or f.delay_ms < 0 or f.down < 0 or f.every < 0 or f.sigma < 0:
        raise bad("durations, delays and sigma cannot be negative")
    if f.count < 1 or f.repeat < 1:
        raise bad("'count' and 'repeat' must be at least 1")
    if f.repeat > 1 and f.every <= 0:
        raise bad("'repeat' > 1 needs 'every' > 0 seconds between repetitions")
    if not isinstance(f.fix_crc, bool):
        raise bad(f"'fix_crc' must be true or false, got {f.fix_crc!r}")
    if f.kind in FRAME_KINDS:
        if not f.message:
            raise bad("needs 'message', e.g. message = \"PlantPressures\"")
        if codec is not None:
            names = codec.message_names
            if f.message not in names:
                close = difflib.get_close_matches(f.message, names, n=1)
                hint = f" (did you mean '{close[0]}'?)" if close else ""
                raise bad(f"message {f.message!r} is not in the DBC{hint}")
        if f.kind == "delay" and f.delay_ms <= 0:
            raise bad("needs 'delay_ms' > 0")
        if f.kind == "wrong_dlc" and not 0 <= f.dlc <= 8:
            raise bad(f"'dlc' {f.dlc} outside 0..8 (classic CAN)")
        if f.kind == "wrong_dlc" and f.dlc == 8:
            raise bad("'dlc' 8 is the right length; give 0..7")
        if f.kind == "corrupt_payload" and not 0 <= f.bit <= 55:
            raise bad(f"'bit' {f.bit} outside 0..55 (bytes 0..6; byte 7 is the CRC, use corrupt_crc)")
    if f.kind in INSERT_KINDS + BUS_KINDS:
        if f.node not in ROLES:
            raise bad(f"needs node = \"plant\" or \"ecu\" (the sender), got {f.node!r}")
        if f.kind == "unknown_id" and not 0 <= f.frame_id <= 0x7FF:
            raise bad(f"'id' {f.frame_id:#x} is not an 11-bit identifier")
        if f.kind == "bus_off" and f.duration <= 0:
            raise bad("needs 'duration' > 0 seconds")
    if f.kind in SENSOR_KINDS:
        if not 0 <= f.channel <= 4:
            raise bad(f"'channel' {f.channel} outside 0 (master) .. 4")
        if channels is not None and f.channel > channels:
            raise bad(f"'channel' {f.channel} is not in the scenario, which has {channels} wheel channel(s); "
                      f"give 0 (master) .. {channels}, or a scenario with more channels")
        if f.kind == "sensor_noise" and f.sigma <= 0:
            raise bad("needs 'sigma' > 0 MPa")
    if f.kind in PROCESS_KINDS and f.down <= 0:
        raise bad("needs 'down' > 0: seconds between the kill and the restart")
    return f


@dataclass(frozen=True)
class FaultSchedule:
    """An ordered set of faults for one run; pass it to :func:`hil.run.runner.run` / ``run_lockstep``."""

    faults: tuple[Fault, ...] = ()
    source: str = "<code>"
    seed: int = 0

    def __post_init__(self) -> None:
        for i, f in enumerate(self.faults):
            _check(f, f"{self.source}: fault {i + 1}", None)
        n = self.n_events
        if n > MAX_EVENTS:
            i, big = max(enumerate(self.faults), key=lambda e: e[1].repeat)
            raise FaultError(
                f"{self.source}: the schedule expands to {n} fault events (every repetition counts; fault "
                f"{i + 1} has repeat = {big.repeat}), more than the limit of {MAX_EVENTS}; lower 'repeat', or "
                "cover a long stretch with one fault and 'duration'")

    @property
    def n_events(self) -> int:
        """How many events :meth:`events` yields (the sum of ``repeat``), without expanding anything."""
        return sum(f.repeat for f in self.faults)

    @classmethod
    def of(cls, *faults: Fault, seed: int = 0) -> FaultSchedule:
        return cls(tuple(faults), seed=seed)

    @classmethod
    def from_dicts(cls, entries: Iterable[Mapping[str, Any]], source: str = "<dicts>", seed: int = 0,
                   codec: Any = None) -> FaultSchedule:
        faults = []
        for i, entry in enumerate(entries):
            if i >= MAX_EVENTS:
                raise FaultError(f"{source}: more than {MAX_EVENTS} faults, the most one schedule may hold; "
                                 "use 'repeat'/'every' or 'duration' instead of one entry per event")
            where = f"{source}: fault {i + 1}"
            if not isinstance(entry, Mapping):
                raise FaultError(f"{where}: expected a table of keys (kind, at, ...), got {type(entry).__name__}")
            kw: dict[str, Any] = {}
            for key, value in entry.items():
                name = _ALIASES.get(str(key), str(key))
                if name not in _KEYS:
                    close = difflib.get_close_matches(str(key), sorted(_KEYS | set(_ALIASES)), n=1)
                    hint = f" (did you mean '{close[0]}'?)" if close else ""
                    raise FaultError(f"{where}: unknown key {key!r}{hint}")
                kw[name] = value
            for need in ("kind", "at"):
                if need not in kw:
                    raise FaultError(f"{where}: missing '{need}'; every fault needs kind and at (seconds)")
            if not isinstance(kw["kind"], str):
                raise FaultError(f"{where}: 'kind' must be a string, got {kw['kind']!r}")
            fault = Fault(**kw)
            faults.append(_check(fault, where, codec))
        return cls(tuple(faults), source, seed)

    @classmethod
    def load(cls, path: str | os.PathLike[str], codec: Any = None) -> FaultSchedule:
        """Read a TOML file (``[[fault]]`` tables) or, with pyyaml, a YAML file (a ``fault:`` list).

        Only a regular file of at most :data:`MAX_FILE_BYTES` is read (``/dev/zero``, a FIFO or a huge file
        is refused without reading it), and the schedule may expand to at most :data:`MAX_EVENTS` events.
        """
        p = Path(path)
        raw = _read_regular(p, "faults file", MAX_FILE_BYTES, FaultError)
        if p.suffix.lower() in (".yaml", ".yml"):
            try:
                import yaml  # type: ignore[import-untyped]
            except ImportError:
                raise FaultError(f"{p}: YAML needs pyyaml (pip install pyyaml); or write the schedule as TOML"
                                 ) from None
            try:
                doc = yaml.safe_load(raw.decode("utf-8"))
            except (yaml.YAMLError, UnicodeDecodeError) as err:
                raise FaultError(f"{p}: not valid YAML ({' '.join(str(err).split())})") from err
        else:
            try:
                doc = tomllib.loads(raw.decode("utf-8"))
            except (tomllib.TOMLDecodeError, UnicodeDecodeError) as err:
                raise FaultError(
                    f"{p}: not valid TOML ({err}); see docs/reliability.md for the format"
                ) from err
        if isinstance(doc, list):
            doc = {"fault": doc}
        if not isinstance(doc, dict):
            raise FaultError(f"{p}: expected [[fault]] tables at the top level")
        unknown = set(doc) - {"fault", "seed"}
        if unknown:
            raise FaultError(f"{p}: unknown top-level key(s) {', '.join(sorted(map(str, unknown)))}; "
                             "use [[fault]] tables and an optional seed")
        entries = doc.get("fault", [])
        if not isinstance(entries, list) or not entries:
            raise FaultError(f"{p}: no faults; add at least one [[fault]] table with kind and at")
        seed = doc.get("seed", 0)
        if isinstance(seed, bool) or not isinstance(seed, int):
            raise FaultError(f"{p}: 'seed' must be an integer")
        return cls.from_dicts(entries, str(p), seed, codec)

    def validate(self, codec: Any, channels: int | None = None) -> None:
        """Check message names against the DBC (``load`` does it when given the codec) and, with ``channels``
        (the scenario's wheel channels), that every sensor fault is on a channel the scenario has."""
        for i, f in enumerate(self.faults):
            _check(f, f"{self.source}: fault {i + 1}", codec, channels)

    def events(self) -> Iterator[Fault]:
        """Every repetition as a fault of its own, in time order, generated lazily (one repetition at a time).

        The position in this sequence is the ``event`` in the injection log; equal times keep the order of
        the faults in the schedule.
        """

        def reps(f: Fault) -> Iterator[Fault]:
            for r in range(f.repeat):
                yield dataclasses.replace(f, at=round(f.at + r * f.every, 9), repeat=1, every=0.0)

        return heapq.merge(*(reps(f) for f in self.faults), key=lambda f: f.at)

    def expanded(self) -> list[Fault]:
        """:meth:`events` as a list (at most :data:`MAX_EVENTS` long); the index is the ``event`` in the log."""
        return list(self.events())

    def for_bus(self, role: str, codec: Any) -> list[tuple[int, Fault]]:
        """(event, fault) of the faults a ``role`` node's :class:`FaultBus` applies."""
        senders: dict[str, str] = {}
        out = []
        for i, f in enumerate(self.events()):
            if f.kind in FRAME_KINDS:
                sender = senders.get(f.message)
                if sender is None:
                    sender = senders[f.message] = _message_sender(codec, f.message)
                if sender == role:
                    out.append((i, f))
            elif f.kind in INSERT_KINDS + BUS_KINDS and f.node == role:
                out.append((i, f))
        return out

    def sensor(self) -> list[tuple[int, Fault]]:
        if not any(f.kind in SENSOR_KINDS for f in self.faults):
            return []
        return [(i, f) for i, f in enumerate(self.events()) if f.kind in SENSOR_KINDS]

    def restarts(self) -> list[tuple[int, Fault]]:
        if not any(f.kind in PROCESS_KINDS for f in self.faults):
            return []
        return [(i, f) for i, f in enumerate(self.events()) if f.kind in PROCESS_KINDS]

    def to_json(self) -> list[dict[str, Any]]:
        return [{k: v for k, v in dataclasses.asdict(f).items() if v != getattr(_DEFAULT, k) or k in ("kind", "at")}
                for f in self.faults]


_DEFAULT = Fault(kind="drop", at=0.0)


class InjectionLog:
    """Time-stamped record of every injection: in memory, and line by line (flushed) to a JSONL file."""

    def __init__(self, path: str | os.PathLike[str] | None = None, epoch: float = 0.0) -> None:
        self.records: list[dict[str, Any]] = []
        self.epoch = epoch
        self._file: TextIO | None = None
        if path is not None:
            self._file = open(path, "a", encoding="utf-8", buffering=1)  # noqa: SIM115 - closed in close()

    def add(self, t: float, node: str, kind: str, event: int, **detail: Any) -> None:
        rec = {"t": round(t, 6), "timestamp": round(self.epoch + t, 6), "node": node, "kind": kind,
               "event": event, **detail}
        self.records.append(rec)
        if self._file is not None:
            self._file.write(json.dumps(rec) + "\n")

    def close(self) -> None:
        if self._file is not None:
            self._file.close()
            self._file = None


def load_injections(path: str | os.PathLike[str]) -> list[dict[str, Any]]:
    """The records of a ``faults.jsonl``, in time order."""
    from hil.errors import LogError

    p = Path(path)
    try:
        lines = p.read_text(encoding="utf-8").splitlines()
    except OSError as err:
        raise LogError(f"{p}: cannot read the injection log ({err.strerror or err})") from err
    out = []
    for n, line in enumerate(lines, 1):
        if not line.strip():
            continue
        try:
            rec = json.loads(line)
        except json.JSONDecodeError as err:
            raise LogError(f"{p}:{n}: not a JSON line ({err.msg})") from err
        out.append(rec)
    out.sort(key=lambda r: (r.get("t", 0.0), r.get("event", 0)))
    return out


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
            if len(data) == e2e.FRAME_LENGTH and name is not None:
                rec["counter"] = data[e2e.COUNTER_BYTE] >> 4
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
        own_counter = data[e2e.COUNTER_BYTE] >> 4 if len(data) == e2e.FRAME_LENGTH else None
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
            if len(buf) == e2e.FRAME_LENGTH:
                e2e.protect(msg.arbitration_id, buf, a.stale)
            detail["stale_counter"] = a.stale
        elif kind == "corrupt_crc":
            if len(buf) == e2e.FRAME_LENGTH:
                buf[e2e.CRC_BYTE] ^= 0xFF
        elif kind == "corrupt_payload":
            if f.bit // 8 < len(buf):
                buf[f.bit // 8] ^= 1 << (f.bit % 8)
            if f.fix_crc and len(buf) == e2e.FRAME_LENGTH:
                buf[e2e.CRC_BYTE] = e2e.profile11_crc(msg.arbitration_id, bytes(buf[: e2e.CRC_BYTE]))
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

    Readings are ``[master, wheel1, ...]`` in MPa; channel 0 is the master sensor. Each fault acts during
    ``[at, at + duration)`` (``duration`` 0: to the end of the run). Noise is seeded from the schedule's seed.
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
                             reading=round(v, 6), value=f.value, sigma=f.sigma, rate=f.rate)
            if f.kind == "sensor_stuck":
                v = a.extra["hold"]
            elif f.kind == "sensor_bias":
                v += f.value
            elif f.kind == "sensor_noise":
                v += self._rng.gauss(0.0, f.sigma)
            elif f.kind == "sensor_drift":
                v += f.rate * (t - f.at)
            readings[f.channel] = v
            a.done += 1
        if spent:
            self._active = [a for a in self._active
                            if a.fault.duration <= 0 or t < a.fault.at + a.fault.duration - 1e-9]
        return readings
