"""Control laws of the ECU, pure (no I/O, no clock), found by name in a registry."""

from ecu import adaptive, lpd, pwm, smc  # noqa: F401  (registers the controllers)
from ecu.base import (
    ECU_PERIOD,
    I_MAX,
    MODE_CURRENT,
    MODE_OFF,
    MODE_PWM,
    SAFE_COMMAND,
    Command,
    Controller,
    Measurement,
    controller_defaults,
    controller_input_window,
    controller_names,
    make_controller,
)
from ecu.calibration import CalibrationTable

__all__ = [
    "ECU_PERIOD", "I_MAX", "MODE_CURRENT", "MODE_OFF", "MODE_PWM", "SAFE_COMMAND", "CalibrationTable",
    "Command", "Controller", "Measurement", "controller_defaults", "controller_input_window", "controller_names",
    "make_controller",
]
