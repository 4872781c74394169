"""The messages a run's child processes send their runner, typed; errors keep their class across the process.

Every child (broker, recorder, plant, ECU, standby nodes) reports on one multiprocessing queue with
:class:`ChildMessage`: who (``role``, ``pid``), what (:class:`Kind`) and a payload whose meaning the kind
fixes. A child that fails sends :meth:`ChildMessage.failed`: its exception as a :class:`ChildError`, from which
the runner rebuilds an exception of the same class (a ConfigError stays a ConfigError: the user sees the same
one-line fix and exit status as if it had happened in the runner). Only the project's own error classes are
rebuilt; anything else arrives as a :class:`~hil.errors.BusError` naming its type.
"""

from __future__ import annotations

import importlib
import multiprocessing
import queue
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from enum import StrEnum
from typing import Any

from hil.errors import BusError, HilError
from hil.run import interrupts

__all__ = ["ChildError", "ChildMessage", "Kind", "Signals", "wait_for"]


class Kind(StrEnum):
    """What a child says; the payload each kind carries."""

    BROKER = "broker"  #: the local bus is up; payload: its channel string
    BROKER_STATS = "broker-stats"  #: the broker stopped; payload: its stats (dict)
    READY = "ready"  #: connected and initialised; payload: None
    STANDBY = "standby"  #: a replacement node is initialised and waits; payload: None
    RESTARTED = "restarted"  #: a replacement node took over; payload: its first tick (int)
    DONE = "done"  #: finished; payload: the child's results (dict)
    ERROR = "error"  #: failed; payload: a ChildError


@dataclass(frozen=True)
class ChildError:
    """A child's exception in a form that crosses processes: its class (module and name) and message."""

    module: str
    name: str
    message: str

    @classmethod
    def of(cls, err: BaseException) -> ChildError:
        return cls(type(err).__module__, type(err).__qualname__, str(err))

    def rebuild(self, context: str) -> HilError:
        """An exception of the child's class, message prefixed with ``context``, when the class is one of the
        project's (a :class:`HilError` taking a message); otherwise a :class:`BusError` naming the type."""
        text = f"{context}: {self.message}"
        if self.module.split(".")[0] in ("core", "hil"):
            try:
                cls = getattr(importlib.import_module(self.module), self.name)
                if isinstance(cls, type) and issubclass(cls, HilError):
                    return cls(text)
            except (ImportError, AttributeError, TypeError):
                pass
            return BusError(text)
        return BusError(f"{context}: {self.name}: {self.message}")


@dataclass(frozen=True)
class ChildMessage:
    """One report from a child to its runner."""

    kind: Kind
    role: str
    pid: int
    payload: Any = None

    @classmethod
    def failed(cls, role: str, pid: int, err: BaseException) -> ChildMessage:
        return cls(Kind.ERROR, role, pid, ChildError.of(err))


@dataclass
class Signals:
    """What a runner shares with its children (a "spawn" context's): the report queue, the events that start
    and stop them, and the common start instant (``perf_counter_ns``), set once everyone is ready."""

    ctx: Any
    q: Any
    go: Any
    stop: Any
    broker_stop: Any
    start_ns: Any

    @classmethod
    def make(cls) -> Signals:
        ctx = multiprocessing.get_context("spawn")
        return cls(ctx, ctx.Queue(), ctx.Event(), ctx.Event(), ctx.Event(), ctx.Value("q", 0))


def wait_for(q: Any, procs: Sequence[Any], kind: Kind, roles: set[str], timeout: float,
             on_message: Callable[[ChildMessage], None], label: str = "") -> None:
    """Take messages off ``q`` until every one of ``roles`` has sent ``kind`` (the broker's stats count as its
    ``done``), handing each to ``on_message`` first (which may raise, e.g. on an error message).

    :class:`BusError` when ``timeout`` seconds pass first, or when a process still awaited (by ``name``) has
    exited without saying so: a child that died is never waited for to the end of the timeout.
    """
    deadline = time.monotonic() + timeout
    pending = set(roles)
    while pending:
        interrupts.check()  # an interrupt a finaliser swallowed still stops the run here
        left = deadline - time.monotonic()
        if left <= 0:
            raise BusError(f"{label}timed out waiting for {', '.join(sorted(pending))} to be {kind}")
        try:
            msg: ChildMessage = q.get(timeout=min(0.2, left))
        except queue.Empty:
            dead = [p for p in procs if p.exitcode is not None and p.name in pending]
            if not dead:
                continue
            # A child that said its last word and exited between our timeout and this check: what it put on the
            # queue before exiting is in the pipe by now (its feeder thread is joined at exit), so read on briefly.
            try:
                msg = q.get(timeout=0.5)
            except queue.Empty:
                raise BusError(f"{label}{dead[0].name} exited with status {dead[0].exitcode} before being {kind}"
                               ) from None
        on_message(msg)
        if msg.kind == kind or (kind == Kind.DONE and msg.kind == Kind.BROKER_STATS):
            pending.discard("broker" if msg.kind == Kind.BROKER_STATS else msg.role)
