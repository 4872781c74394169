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

import dataclasses
import difflib
import heapq
import json
import math
import os
import tomllib
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TextIO

from hil.errors import ConfigError
from hil.files import read_regular as _read_regular

__all__ = [
    "FRAME_KINDS",
    "KINDS",
    "Fault",
    "FaultError",
    "FaultSchedule",
    "InjectionLog",
    "MAX_EVENTS",
    "MAX_FILE_BYTES",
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
    return str(codec.sender_role(message))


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
        # the message's own length: 8 for classic CAN, more for a CAN FD message (--dbc fd)
        length = 8
        fd = False
        if codec is not None:
            length = codec.database.get_message_by_name(f.message).length
            fd = codec.is_fd(f.message)
        top = 64 if fd else 8
        if f.kind == "wrong_dlc" and not 0 <= f.dlc <= top:
            raise bad(f"'dlc' {f.dlc} outside 0..{top} ({'CAN FD' if fd else 'classic CAN'})")
        if f.kind == "wrong_dlc" and fd and f.dlc not in (*range(9), 12, 16, 20, 24, 32, 48, 64):
            raise bad(f"'dlc' {f.dlc} is no CAN FD length; give 0..8, 12, 16, 20, 24, 32, 48 or 64")
        if f.kind == "wrong_dlc" and f.dlc == length:
            raise bad(f"'dlc' {length} is the right length of {f.message}; give another")
        last = 8 * (length - 1) - 1
        if f.kind == "corrupt_payload" and not 0 <= f.bit <= last:
            raise bad(f"'bit' {f.bit} outside 0..{last} (bytes 0..{length - 2}; byte {length - 1} is the CRC, use "
                      "corrupt_crc)")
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
                import yaml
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

    def validate(self, codec: Any, channels: int | None = None, run_s: float | None = None) -> None:
        """Check message names against the DBC (``load`` does it when given the codec) and, with ``channels``
        (the scenario's wheel channels), that every sensor fault is on a channel the scenario has; with ``run_s``
        (the run's length in node time, standstill included), that every fault begins before the run ends."""
        for i, f in enumerate(self.faults):
            _check(f, f"{self.source}: fault {i + 1}", codec, channels)
            if run_s is not None and f.at >= run_s:
                raise FaultError(f"{self.source}: fault {i + 1} ({f.kind}): at = {f.at:g} s is not before the run's "
                                 f"end ({run_s:g} s from its start, the standstill included): it would never be "
                                 "injected; give an earlier `at` or a longer --duration")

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


