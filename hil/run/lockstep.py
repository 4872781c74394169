"""`hil run --lockstep`: plant, ECU and recorder nodes in this process on an in-process bus, simulated time."""

from __future__ import annotations

import os
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

import can

if TYPE_CHECKING:  # the ECU's code path imports this module; it must not load the scenarios
    from hil.scenarios import Scenario
from hil.run.outputs import merge_reports, node_report
from hil.sim.kernel import Schedule, Step, simulate


def run_lockstep(
    sc: Scenario,
    controller: str,
    out_dir: Path,
    table: Any = None,
    duration: float | None = None,
    *,
    faults: Any = None,
    dbc: str | os.PathLike[str] | None = None,
    params: dict[str, float] | None = None,
    write_errors: str = "raise",
) -> dict[str, Any]:
    """Plant and ECU nodes in this process on a private in-process bus, simulated time; writes the log.

    A write that fails (a full disk) stops the run there and cuts the log back to whole lines. With
    ``write_errors="raise"`` (the default) the OSError is then raised; with ``"report"`` (`hil run`, whose
    verdict says failed) the run returns what it did, the failure in ``problems``.

    ``faults`` (a :class:`hil.run.faults.FaultSchedule`) is applied as in a real-time run: each node's frames
    through its :class:`~hil.run.faults.FaultBus`, sensor faults through the plant's hook, restarts by building
    a fresh node at the scheduled tick. Injections go to DIR/faults.jsonl.
    """
    from hil.bus.sim import SimHub
    from hil.nodes import EcuNode, PlantNode, RecorderNode
    from hil.run.faultbus import FaultBus, SensorFaults
    from hil.run.faults import FaultSchedule, InjectionLog
    from hil.wire.codec import Codec, load_database

    out_dir.mkdir(parents=True, exist_ok=True)
    codec = Codec(load_database(dbc))
    schedule: FaultSchedule = faults if faults is not None else FaultSchedule()
    duration = sc.duration if duration is None else duration
    schedule.validate(codec, channels=sc.channels, run_s=sc.node_time(duration))
    hub = SimHub()
    sched = Schedule.from_codec(codec)  # the periods of the DBC: PlantPressures' tick, ValveCommandA's period
    ticks = sched.ticks(sc.node_time(duration))  # the rig's standstill, then the scenario
    wall = time.perf_counter()
    log = out_dir / "candump.log"
    fpath = out_dir / "faults.jsonl"
    fpath.unlink(missing_ok=True)
    inj = InjectionLog(fpath if schedule.faults else None, epoch=0.0)
    bus_faults = {role: schedule.for_bus(role, codec) for role in ("plant", "ecu")}
    sensor_faults = schedule.sensor()
    fbuses: dict[str, Any] = {}

    def bus_for(role: str) -> can.BusABC:
        b: can.BusABC = hub.bus()
        if bus_faults[role]:
            b = FaultBus(b, bus_faults[role], codec, inj, role)
        fbuses[role] = b if isinstance(b, FaultBus) else None
        return b

    def new_plant(start_tick: int = 0) -> Any:
        node = PlantNode(bus_for("plant"), codec, sc, start_tick=start_tick)
        if sensor_faults:
            node.sensor_hook = SensorFaults(sensor_faults, inj, schedule.seed)
        return node

    def new_ecu() -> Any:
        return EcuNode(bus_for("ecu"), codec, sc.channels, controller, table=table, params=params)

    # process faults: tick -> actions
    actions: dict[int, list[tuple[str, str, int]]] = {}
    for event, f in schedule.restarts():
        role = "ecu" if f.kind == "ecu_restart" else "plant"
        k_kill = sched.ticks(f.at)
        k_back = k_kill + max(1, sched.ticks(f.down))
        actions.setdefault(k_kill, []).append(("kill", role, event))
        actions.setdefault(k_back, []).append(("start", role, event))
    reports: dict[str, list[dict[str, Any]]] = {"plant": [], "ecu": []}
    ticks_run = {"plant": 0, "ecu": 0}
    with hub.bus() as rbus:
        nodes: dict[str, Any] = {"plant": new_plant(), "ecu": new_ecu()}
        from hil.nodes.recorder import CandumpWriter
        writer = CandumpWriter(str(log), channel="vcan0")
        recorder = RecorderNode(rbus, writer)

        def events(k: int, t: float) -> None:  # scheduled process restarts: kill a node, or start a fresh one
            for what, role, event in actions.get(k, ()):
                kind = f"{role}_restart"
                node = nodes[role]
                if what == "kill":
                    if node is None:
                        continue
                    reports[role].append(node_report(node))
                    ticks_run[role] += node.ticks if role == "plant" else node.steps
                    node.bus.shutdown()
                    inj.add(t, role, kind, event, action="killed")
                    nodes[role] = None
                elif node is None:
                    nodes[role] = new_plant(start_tick=k) if role == "plant" else new_ecu()
                    inj.add(t, role, kind, event, action="restarted")

        def stepper(role: str) -> Step:
            def step(_: int, t: float) -> None:
                node = nodes[role]
                if node is not None:
                    fb = fbuses[role]
                    if fb is not None:
                        fb.advance(t)
                    node.step(t)
            return step

        write_error: OSError | None = None
        try:
            simulate(sched, ticks, before=events, ecu=stepper("ecu"), plant=stepper("plant"),
                     after=lambda k, t: recorder.drain())
            if nodes["plant"] is not None:  # the scenario's end frames, with the last tick (a real-time rig sends
                # them at the tick after): the log shows the run complete. Across processes the same (busstep)
                nodes["plant"].send_end((ticks - 1) * sched.tick)
                recorder.drain()
        except OSError as err:  # the log or faults.jsonl could not be written (a full disk): the run stops here
            write_error = err
        except BaseException:  # an interrupt: the nodes' buses are closed as at a normal end
            for node in nodes.values():
                if node is not None:
                    node.bus.shutdown()
            raise
        finally:
            for close in (writer.stop, inj.close):  # after a failed write, stop fails again and still closes
                try:
                    close()
                except OSError as err:
                    write_error = write_error or err
    problems: list[str] = []
    if write_error is not None:
        from hil.files import cut_log_back

        kept = cut_log_back(log)
        if write_errors != "report":
            for node in nodes.values():
                if node is not None:
                    node.bus.shutdown()
            raise write_error
        problems.append(f"writing the run's files failed ({write_error.strerror or write_error}) with "
                        f"{recorder.frames} frames received: the run stopped there; "
                        + (f"{log.name} keeps {kept} whole lines" if kept is not None
                           else f"{log.name}'s last line could not be cut back and may be incomplete"))
    for role, node in nodes.items():
        if node is not None:
            reports[role].append(node_report(node))
            ticks_run[role] += node.ticks if role == "plant" else node.steps
            node.bus.shutdown()
    wall = time.perf_counter() - wall
    nodes = {role: merge_reports(role, reps) for role, reps in reports.items()}
    last_p = nodes["plant"].get("stats", {})
    last_e = nodes["ecu"].get("stats", {})
    ecu_safety = nodes["ecu"].get("safety", {})
    return {
        "timing": {
            "mode": "lockstep",
            "wall_s": round(wall, 3),
            # None for a run a failed write stopped short: it did not simulate what it was asked to
            "speedup": round(sc.node_time(duration) / wall, 1) if wall > 0 and write_error is None else None,
            "plant": {"ticks": ticks_run["plant"], **last_p},
            "ecu": {"steps": ticks_run["ecu"], "state": ecu_safety.get("state"),
                    "faults": ecu_safety.get("faults"), **last_e},
        },
        "pids": {"plant": os.getpid(), "ecu": os.getpid(), "recorder": os.getpid()},
        "bus": {"kind": "lockstep in-process bus (hil.bus.sim)"},
        "recorder": {"frames": recorder.frames},
        "nodes": nodes,
        "injections": inj.records,
        "problems": problems,
    }


def can_tracking(sc: Scenario, controller: str, table: Any = None, params: dict[str, float] | None = None,
                 dbc: str | os.PathLike[str] | None = None, ecu_options: dict[str, Any] | None = None,
                 valves: tuple[Any, ...] | None = None) -> dict[str, Any]:
    """The scenario through the CAN nodes in lockstep (in memory, no log), judged with the 100 Hz metric of
    :meth:`hil.sim.lockstep.RunResult.rmse`: at every ECU step of the running scenario after its first (the
    rig's standstill before it is left out), the wheel pressure the ECU measured (decoded from PlantPressures,
    less the sensor zero it learnt at the standstill) against the reference of that step (``rmse_MPa_can``),
    the decoded frame alone (``rmse_MPa_frames``), and the plant's true wheel pressure of the tick before
    against the same reference (``rmse_true_MPa_can``); means over channels. ``ecu_options`` go to the
    :class:`~hil.nodes.ecu.EcuNode` (e.g. ``zero_window_s``, ``fit_frames``).
    """
    import math

    from hil.bus.sim import SimHub
    from hil.nodes import EcuNode, PlantNode
    from hil.nodes.rig import RIG_RUN
    from hil.wire.codec import Codec, load_database

    codec = Codec(load_database(dbc))
    sched = Schedule.from_codec(codec)
    hub = SimHub()
    plant = PlantNode(hub.bus(), codec, sc, valves=valves)
    ecu = EcuNode(hub.bus(), codec, sc.channels, controller, table=table, params=params, **(ecu_options or {}))
    n = sc.channels
    sq_can = [0.0] * n
    sq_frame = [0.0] * n
    sq_true = [0.0] * n
    count = [0]
    running = [0]

    def ecu_step(j: int, t: float) -> None:
        true_pw = list(plant.outputs.pw)  # the plant's tick before this step (the kernel's order)
        ecu.step(t)
        if ecu.rig_state != RIG_RUN:
            return
        running[0] += 1
        if running[0] == 1:
            return
        for ch in range(n):
            ref = ecu.refs[ch]
            sq_can[ch] += (ecu.pw[ch] - ref) ** 2
            sq_frame[ch] += (ecu.pw_frame[ch] - ref) ** 2
            sq_true[ch] += (true_pw[ch] - ref) ** 2
        count[0] += 1

    try:
        simulate(sched, sched.ticks(sc.node_time()), ecu=ecu_step, plant=lambda k, t: plant.step(t))
    finally:
        plant.bus.shutdown()
        ecu.bus.shutdown()
    m = max(1, count[0])
    can_by = [math.sqrt(v / m) / 1e6 for v in sq_can]
    frame_by = [math.sqrt(v / m) / 1e6 for v in sq_frame]
    true_by = [math.sqrt(v / m) / 1e6 for v in sq_true]
    return {"rmse_MPa_can": sum(can_by) / n, "rmse_MPa_can_by_channel": can_by,
            "rmse_MPa_frames": sum(frame_by) / n,
            "rmse_true_MPa_can": sum(true_by) / n, "rmse_true_MPa_can_by_channel": true_by, "steps": count[0],
            "safe_entries": ecu.stats["safe_entries"], "sensor_zero": ecu.zero.report(),
            "components": _components(ecu), "monitor": ecu.safety()["monitor"],
            "sensor_faults": [list(e) for e in ecu.events if e[1] == "SENSOR_FAULT"]}


def _components(ecu: Any) -> list[dict[str, float]]:
    """Each channel's law components after the last step (the identification's state of an adaptive law)."""
    return [dict(c.components) for c in ecu.ctrls]
