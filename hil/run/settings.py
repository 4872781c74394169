"""The run's fixed numbers: the controllers of `--controller all`, the periods, the start handshake's timing."""

from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:  # the ECU's code path imports this module; it must not load the scenarios
    pass


ALL_CONTROLLERS = ("pwm", "ol-lpd", "smc", "smc-lpd")


PLANT_PERIOD = 0.001


ECU_PERIOD = 0.01


START_DELAY_S = 0.3  # from "everyone connected" to the common start instant


READY_TIMEOUT_S = 30.0
