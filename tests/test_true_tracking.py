"""The plant's own tracking figure (true wheel pressure against the demand it sent) uses exactly the samples of
the log's metric: with sensors that read the truth and a bus that re-rounds almost nothing (the CAN FD variant,
0.25 kPa), the two agree to the bus's rounding; with the real sensors they part by what the sensors get wrong."""

from __future__ import annotations

from pathlib import Path

import can
import pytest

from hil.analysis.candump import load_log
from hil.analysis.report import demand_tracking
from hil.bus.sim import SimHub
from hil.nodes import EcuNode, PlantNode, RecorderNode
from hil.nodes.base import make_table
from hil.scenarios import scenario
from hil.sim.kernel import Schedule, simulate
from hil.wire.codec import Codec, load_database


def _run(tmp_path: Path, dbc: str, truthful: bool) -> tuple[dict, dict]:
    codec = Codec(load_database(dbc))
    sc = scenario("tracking").with_(duration=3.0)
    hub = SimHub()
    plant = PlantNode(hub.bus(), codec, sc)
    if truthful:
        plant.sensor_hook = lambda t, readings: [plant.outputs.pm, *plant.outputs.pw]
    ecu = EcuNode(hub.bus(), codec, sc.channels, "smc-lpd", table=make_table())
    log = tmp_path / f"{dbc}-{truthful}.log"
    with hub.bus() as rbus:
        writer = can.CanutilsLogWriter(str(log), channel="vcan0")
        rec = RecorderNode(rbus, writer)
        sched = Schedule.from_codec(codec)
        simulate(sched, sched.ticks(sc.node_time()), ecu=lambda j, t: ecu.step(t), plant=lambda k, t: plant.step(t),
                 after=lambda k, t: rec.drain())
        writer.stop()
    plant.bus.shutdown()
    ecu.bus.shutdown()
    on_can = demand_tracking(load_log(log, dbc), sc.channels)
    true = plant.true_tracking()
    assert on_can is not None and true is not None
    return on_can, true


def test_truthful_sensors_on_a_fine_bus_give_the_log_metric_to_the_rounding(tmp_path: Path) -> None:
    on_can, true = _run(tmp_path, "fd", truthful=True)
    assert true["samples"] == on_can["samples"] == 3000
    for a, b in zip(true["rmse_MPa_by_channel"], on_can["rmse_MPa_by_channel"]):
        assert a == pytest.approx(b, abs=1.25e-4)  # half of the FD frame's 0.25 kPa step


def test_real_sensors_part_the_two_figures(tmp_path: Path) -> None:
    on_can, true = _run(tmp_path, "fd", truthful=False)
    assert true["samples"] == on_can["samples"]
    # the law tracks what its sensors say; their fixed offsets (up to +-5 kPa) stay in the true error
    assert abs(true["rmse_MPa"] - on_can["rmse_MPa"]) > 2e-4
