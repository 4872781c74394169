"""The valve command: what a control law returns, what crosses the bus in ValveCommandA/B, what the driver takes.

One type for both sides (the ECU's laws and the plant's coil driver), so a command needs no conversion on
its way; the mode's values are those of the DBC's ``ValveMode`` signal (0 Off, 1 Current, 2 Pwm).
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum


class ValveMode(IntEnum):
    """How the driver energises a channel's coil (values of the DBC's ValveMode signal)."""

    OFF = 0
    CURRENT = 1
    PWM = 2


@dataclass(frozen=True)
class ValveCommand:
    """One channel's command: mode, coil current [A] (the on-current in PWM mode), PWM duty 0..1."""

    mode: ValveMode = ValveMode.OFF
    current: float = 0.0
    duty: float = 0.0

    @staticmethod
    def current_mode(current: float) -> ValveCommand:
        return ValveCommand(ValveMode.CURRENT, current, 0.0)


SAFE_COMMAND = ValveCommand()  #: de-energised: the normally open inlet valve passes the master pressure
