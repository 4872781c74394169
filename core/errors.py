"""The project's exception tree.

Every error raised on purpose by brake-hil derives from :class:`HilError`, so a caller (the CLI above all)
can catch one class, print ``error: <message>`` and exit with status 2 instead of showing a traceback.
Foreign errors (cantools, python-can, the OS) are wrapped with ``raise ... from err`` so the cause stays
visible under ``--debug``.

A message states what is wrong *and* how to fix it, in one line where possible, e.g.
``dbc/x.dbc: message 'PlantPressures' lacks signal 'WheelPressure3'; add it or use the packaged
dbc/brake_hil.dbc``.
"""

from __future__ import annotations

__all__ = ["BusError", "CodecError", "ConfigError", "DbcError", "HilError", "LogError"]


class HilError(Exception):
    """Root of every error brake-hil raises deliberately."""


class DbcError(HilError):
    """The DBC file cannot be read, or it does not describe the frames this project needs."""


class CodecError(HilError):
    """A frame cannot be encoded or decoded: unknown message or signal, bad length, value out of range."""


class LogError(HilError):
    """A candump log cannot be read, or it lacks what an analysis asked for."""


class ConfigError(HilError):
    """A configuration value (CLI option, preset, environment variable) is missing or invalid."""


class BusError(HilError):
    """The CAN bus cannot be opened, or sending/receiving on it failed."""
