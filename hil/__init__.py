"""Everything that touches the outside world: buses, processes, real-time loops, recording, the CLI.

Start-up cost: python-can imports asammdf (and with it pandas) at ``import can`` for its own MF4 reader and
writer, which this project does not use (``hil export`` and ``hil run --mf4`` use asammdf directly). That is 0.6 s
to over a second per process here, and every ``hil`` command, node and test process pays it. So ``import hil``
imports python-can with asammdf hidden from that one import, then unhides it: ``import asammdf`` works as usual
afterwards, for this project and any other code in the process. python-can's MF4 reader and writer get it back
on their first use (their ``__init__`` calls :func:`restore_asammdf`, which reloads ``can.io.mf4`` with asammdf).
A program that imports ``can`` before ``hil`` keeps python-can as it is.
"""

import sys as _sys
from typing import Any as _Any


def restore_asammdf() -> None:
    """Give python-can its MF4 support back: import asammdf and reload ``can.io.mf4`` if it was loaded without."""
    mf4 = _sys.modules.get("can.io.mf4")
    if mf4 is None or getattr(mf4, "asammdf", True) is not None:
        return
    import importlib

    import asammdf  # noqa: F401

    importlib.reload(mf4)  # the classes already handed out see the reloaded module's names: the same globals


def _import_can_without_asammdf() -> None:
    _sys.modules["asammdf"] = None  # type: ignore[assignment]  # `import asammdf` raises ImportError meanwhile
    try:
        import can  # noqa: F401
    finally:
        if _sys.modules.get("asammdf", 0) is None:
            del _sys.modules["asammdf"]
    mf4 = _sys.modules.get("can.io.mf4")
    if mf4 is None or getattr(mf4, "asammdf", True) is not None:
        return
    for name in ("MF4Reader", "MF4Writer"):
        cls = getattr(mf4, name, None)
        if cls is None:
            continue
        original = cls.__init__

        def __init__(self: _Any, *args: _Any, __original: _Any = original, **kwargs: _Any) -> None:
            restore_asammdf()
            __original(self, *args, **kwargs)

        cls.__init__ = __init__


def _is_cli() -> bool:
    """This process runs the `hil` command: the console script, or ``python -m hil.cli``.

    Judged on the interpreter's own command line (``sys.orig_argv``): a multiprocessing child of the console
    script starts with the parent's ``sys.argv`` copied in, and must keep Python's signal defaults (its parent
    stops it with SIGTERM)."""
    import os

    argv = list(getattr(_sys, "orig_argv", None) or [])
    if "--multiprocessing-fork" in argv:
        return False
    if "-m" in argv[:-1]:
        return argv[argv.index("-m") + 1] == "hil.cli"
    return len(argv) > 1 and os.path.basename(argv[1]) == "hil"


def _interrupted_at_start_up(signum: int, frame: object) -> None:
    """SIGINT/SIGTERM before the command's own handlers are in place (``hil.cli.main`` installs them): the
    command has started nothing yet, so it ends at once, as an interrupt (status 130), not with a traceback
    out of whatever module was being imported."""
    import os

    _sys.stderr.write("interrupted\n")
    _sys.stderr.flush()
    os._exit(130)


def _guard_start_up() -> None:
    import signal
    import threading

    if threading.current_thread() is not threading.main_thread():
        return
    for sig in (signal.SIGINT, signal.SIGTERM):
        if signal.getsignal(sig) in (signal.default_int_handler, signal.SIG_DFL):
            signal.signal(sig, _interrupted_at_start_up)


if _is_cli():
    _guard_start_up()
if "can" not in _sys.modules and "asammdf" not in _sys.modules:
    _import_can_without_asammdf()
