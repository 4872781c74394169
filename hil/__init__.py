"""Everything that touches the outside world: buses, processes, real-time loops, recording, the CLI.

Start-up cost: python-can imports asammdf (and with it pandas) at ``import can`` for its own MF4 reader and
writer, which this project does not use (``hil export`` and ``hil run --mf4`` use asammdf directly). That is 0.6 s
to over a second per process here, and every ``hil`` command, node and test process pays it. So importing ``hil``
before ``can`` hides asammdf from that import; :func:`restore_asammdf` (called by ``hil.analysis.export``) gives it
back, python-can's MF4 support included. A program that imports ``can`` first keeps python-can as it is.
"""

import sys as _sys

if "can" not in _sys.modules and "asammdf" not in _sys.modules:
    _sys.modules["asammdf"] = None  # type: ignore[assignment]  # `import asammdf` raises ImportError until restored


def restore_asammdf() -> None:
    """Make asammdf importable again and reload python-can's MF4 module so that its reader and writer work."""
    if "asammdf" in _sys.modules and _sys.modules["asammdf"] is None:
        del _sys.modules["asammdf"]
        import asammdf  # noqa: F401

        mf4 = _sys.modules.get("can.io.mf4")
        if mf4 is not None:
            import importlib

            importlib.reload(mf4)
