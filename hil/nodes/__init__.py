"""The bus nodes: the plumbing they share (:mod:`~hil.nodes.base`), the ECU (:mod:`~hil.nodes.ecu`), the rig
(:mod:`~hil.nodes.rig`: the plant emulator and the scenario sequencer) and the recorder.

The rig is loaded only when asked for: the ECU's process must run without the plant model.
"""

from __future__ import annotations

from typing import Any

__all__ = ["EcuNode", "PlantNode", "RecorderNode"]


def __getattr__(name: str) -> Any:
    if name == "PlantNode":
        from hil.nodes.rig import PlantNode

        return PlantNode
    if name == "EcuNode":
        from hil.nodes.ecu import EcuNode

        return EcuNode
    if name == "RecorderNode":
        from hil.nodes.recorder import RecorderNode

        return RecorderNode
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
