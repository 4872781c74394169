"""The project's exception tree, as seen from ``hil``: defined in :mod:`core.errors` (the lowest layer, so
that ``plant/`` and ``ecu/`` share it without importing ``hil``), re-exported here."""

from core.errors import BusError, CodecError, ConfigError, DbcError, HilError, LogError

__all__ = ["BusError", "CodecError", "ConfigError", "DbcError", "HilError", "LogError"]
