"""Open-loop linear pressure-drop control, eqs (21)/(22): command the current that holds pm - p_ref."""

from __future__ import annotations

from typing import Any

from ecu.base import MODE_CURRENT, MODE_OFF, Command, Controller, Measurement, register
from ecu.calibration import CalibrationTable, nominal


def default_table() -> CalibrationTable:
    """The packaged nominal table (valve 1's sweep), used when no calibration table is handed in."""
    return nominal()


@register
class OpenLoopLPD(Controller):
    """`ol-lpd`: i = table(pm - p_ref) (eq 21 via the calibration table), no feedback."""

    name = "ol-lpd"

    def __init__(self, table: CalibrationTable | None = None, **kw: Any) -> None:
        self.table = table or default_table()
        super().__init__(**kw)

    def reset(self) -> None:
        self.components = {}

    def step(self, meas: Measurement) -> Command:
        dp_des = meas.pm - meas.pw_ref
        if dp_des <= 0.0:
            i = 0.0  # no drop wanted: leave the normally open valve open
        else:
            i = self.clamp_current(self.table.current_for_drop(dp_des))
        self.components = {"dp_des": dp_des, "i_ff": i}
        return Command(MODE_CURRENT if i > 0.0 else MODE_OFF, i)
