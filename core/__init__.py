"""The lowest layer: what every other package shares and nothing of the project's own below it.

* :mod:`core.errors`: the exception tree (root :class:`~core.errors.HilError`);
* :mod:`core.command`: the valve command, the one type the control laws return and the plant's driver takes;
* :mod:`core.units`: the factors between SI (inside) and the units at the edges (MPa, mA, kPa, ms).

It imports only the standard library, so ``plant/`` and ``ecu/`` may use it without pulling in ``hil/``.
"""

from core.command import SAFE_COMMAND, ValveCommand, ValveMode
from core.errors import BusError, CodecError, ConfigError, DbcError, HilError, LogError

__all__ = [
    "SAFE_COMMAND", "BusError", "CodecError", "ConfigError", "DbcError", "HilError", "LogError", "ValveCommand",
    "ValveMode",
]
