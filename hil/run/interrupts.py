"""Ctrl-C and SIGTERM as one interrupt that is never lost and never mistaken for a crash.

Python turns SIGINT into a KeyboardInterrupt raised wherever the main thread happens to be. Two corners of
that lose or misreport a stop, both measured on a run interrupted during its start-up (tests/test_verdict.py):

* raised inside a finaliser (``__del__``, a weakref callback, the garbage collector), the exception is printed
  as "ignored" and dropped: the run carries on as if nothing had been asked;
* raised inside code that ``exec`` runs from a string (``dataclasses`` builds methods that way, e.g. while
  cantools is imported), CPython 3.11 marks the process to end by SIGINT at exit even when the exception is
  caught: a clean "interrupted", exit status 130, then the process kills itself (status -2).

So the handler here also records the interrupt: :func:`check` raises it again at the runner's waiting points
while nobody has taken it (:func:`consume`), and :func:`forget_caught` clears CPython's mark once the CLI has
handled it.
"""

from __future__ import annotations

import ctypes
import signal
from collections.abc import Iterator
from contextlib import contextmanager

__all__ = ["check", "consume", "forget_caught", "handler", "install", "sigterm_as_interrupt"]

_pending = False


def handler(signum: int, frame: object) -> None:
    """SIGINT/SIGTERM: record the interrupt and raise KeyboardInterrupt."""
    global _pending
    _pending = True
    raise KeyboardInterrupt


def install() -> None:
    """SIGINT and SIGTERM (docker stop, kill, timeout) both end a command as Ctrl-C does (main thread only)."""
    for sig in (signal.SIGINT, signal.SIGTERM):
        try:
            signal.signal(sig, handler)
        except ValueError:  # not the main thread: leave Python's defaults
            return


def check() -> None:
    """Raise KeyboardInterrupt again if an interrupt arrived and nobody has taken it (it was swallowed)."""
    if _pending:
        raise KeyboardInterrupt


def consume() -> None:
    """The interrupt has been taken (the runner is shutting down because of it): :func:`check` stays quiet."""
    global _pending
    _pending = False


def forget_caught() -> None:
    """Clear CPython's "end by SIGINT" mark after a KeyboardInterrupt that was caught and handled."""
    consume()
    try:
        ctypes.c_int.in_dll(ctypes.pythonapi, "_Py_UnhandledKeyboardInterrupt").value = 0
    except (ValueError, AttributeError):  # another interpreter, or a CPython that does not have the mark
        pass


@contextmanager
def sigterm_as_interrupt() -> Iterator[None]:
    """Within the block, SIGTERM raises KeyboardInterrupt (as :func:`install` sets it up for the CLI)."""
    try:
        old = signal.signal(signal.SIGTERM, handler)
    except ValueError:  # not the main thread
        yield
        return
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, old)
