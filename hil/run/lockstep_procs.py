"""`hil run --lockstep` over a real bus: recorder, ECU and plant as separate processes in simulated time.

The processes are started as a user would start them apart (recorder first, then the nodes in any order) and
keep time with the sync frames of :mod:`hil.run.busstep`; the runner only starts them, waits, and collects what
each reports. The result has the shape of the in-process lockstep's (:func:`hil.run.lockstep.run_lockstep`).
"""

from __future__ import annotations

import os
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

from hil.errors import BusError, ConfigError, HilError
from hil.run import interrupts
from hil.run.buses import BusSpec, open_bus
from hil.run.children import RunOptions, child_setup, serve_in_process
from hil.run.interrupts import sigterm_as_interrupt
from hil.run.outputs import merge_reports, node_report
from hil.run.protocol import ChildMessage, Kind, Signals
from hil.run.protocol import wait_for as protocol_wait_for
from hil.run.realtime import reap, sigint_ignored
from hil.run.settings import READY_TIMEOUT_S

if TYPE_CHECKING:
    from hil.scenarios import Scenario

__all__ = ["DEFAULT_TIMEOUT_S", "lockstep_child", "run_lockstep_processes"]

DEFAULT_TIMEOUT_S = 30.0  #: wall seconds a process waits for a peer's sync frame before it gives up


def lockstep_child(role: str, bus_kw: dict[str, Any], sc: Scenario, controller: str, table: Any,
                   duration: float, q: Any, opts: RunOptions, log_path: str, timeout: float) -> None:
    """Child-process target: one node (or the recorder) of a cross-process lockstep run."""
    import can

    from hil.run.busstep import Link, ecu_lockstep, plant_lockstep, record_lockstep
    from hil.sim.kernel import Schedule
    from hil.wire.codec import Codec, load_database

    child_setup()
    pid = os.getpid()
    try:
        codec = Codec(load_database(opts.dbc))
        sched = Schedule.from_codec(codec)
        ticks = sched.ticks(sc.node_time(duration))  # the standstill first
        kw = dict(bus_kw)
        if role == "recorder" and kw.get("interface") == "socketcan":
            kw["fd"] = True  # the recorder hears CAN FD frames whatever the DBC
        with open_bus(kw, connect_timeout=5.0) as raw:
            from hil.wire.dbcfile import dbc_fingerprint

            link = Link(raw, sched.tick, timeout=timeout, every=sched.every, fingerprint=dbc_fingerprint(opts.dbc),
                        role={"plant": "rig"}.get(role, role))
            if role == "recorder":
                from hil.nodes.recorder import CandumpWriter
                writer = CandumpWriter(log_path, channel="vcan0")

                def write(msg: can.Message) -> None:
                    msg.channel = None
                    msg.is_rx = True  # received, as the in-process recorder writes it (socketcan says T)
                    writer.on_message_received(msg)

                q.put(ChildMessage(Kind.READY, role, pid))
                try:
                    try:
                        frames = record_lockstep(link, write, sched.every, start_timeout=READY_TIMEOUT_S + timeout,
                                                 flush=writer.file.flush)
                    finally:
                        writer.stop()  # after a failed write this fails again and still closes the file
                except OSError:  # a full disk: the last write stopped mid-line; a cut line is no frame
                    from hil.files import cut_log_back

                    cut_log_back(log_path)
                    raise
                from hil.bus.kernel import socket_drops

                done: dict[str, Any] = {"frames": frames, "link": link.report()}
                if (drops := socket_drops(raw)) is not None:
                    done["kernel_drops"] = drops
                q.put(ChildMessage(Kind.DONE, role, pid, done))
                return
            node: Any
            if role == "plant":
                from hil.nodes.rig import PlantNode

                node = PlantNode(link.bus(), codec, sc, start_tick=0)
                q.put(ChildMessage(Kind.READY, role, pid))
                try:
                    plant_lockstep(link, lambda k, t: node.step(t), ticks, sched.every, wait_recorder=True,
                                   finish=node.send_end)
                finally:
                    node.bus.shutdown()
                count = {"ticks": node.ticks}
            else:
                from hil.nodes.ecu import EcuNode

                node = EcuNode(link.bus(), codec, sc.channels, controller, table=table, params=opts.params)
                q.put(ChildMessage(Kind.READY, role, pid))
                try:
                    steps = ecu_lockstep(link, lambda j, t: node.step(t), sched.every)
                finally:
                    node.bus.shutdown()
                count = {"steps": steps}
            q.put(ChildMessage(Kind.DONE, role, pid, {"report": node_report(node), **count,
                                                      "link": link.report()}))
    except Exception as err:
        q.put(ChildMessage.failed(role, pid, err))


def run_lockstep_processes(sc: Scenario, controller: str, out_dir: Path, spec: BusSpec, table: Any = None,
                           duration: float | None = None, *, options: RunOptions | None = None,
                           timeout: float = DEFAULT_TIMEOUT_S) -> dict[str, Any]:
    """One controller in cross-process lockstep over ``spec``'s bus; writes DIR/candump.log."""
    opts = options or RunOptions()
    if opts.faults is not None and opts.faults.faults:
        raise ConfigError("--faults with --lockstep over a bus is not supported yet; run the fault schedule in the "
                          "in-process lockstep (drop the bus options) or in real time (drop --lockstep)")
    duration = sc.duration if duration is None else duration
    out_dir.mkdir(parents=True, exist_ok=True)
    log_path = out_dir / "candump.log"
    sig = Signals.make()
    ctx, q = sig.ctx, sig.q
    procs: list[Any] = []
    pids: dict[str, int] = {"runner": os.getpid()}
    results: dict[str, Any] = {}
    bus_kw = dict(spec.kwargs)
    bus_info: dict[str, Any] = {**spec.describe(), "lockstep": "processes, sync frames 0x7F2..0x7F4"}
    problems: list[str] = []

    def handle(msg: ChildMessage) -> None:
        if msg.kind == Kind.ERROR:
            raise msg.payload.rebuild(f"the {msg.role} process failed")
        if msg.kind in (Kind.READY, Kind.BROKER):
            pids[msg.role] = msg.pid
            if msg.kind == Kind.BROKER:
                bus_kw["channel"] = bus_info["channel"] = msg.payload
        elif msg.kind == Kind.DONE:
            results[msg.role] = msg.payload
        elif msg.kind == Kind.BROKER_STATS:
            bus_info["broker"] = msg.payload

    def wait_for(kind: str, roles: set[str], limit: float) -> None:
        protocol_wait_for(q, procs, Kind(kind), roles, limit, handle)

    def spawn(name: str, target: Any, *args: Any) -> None:
        with sigint_ignored():
            p = ctx.Process(target=target, args=args, name=name, daemon=True)
            p.start()
        procs.append(p)

    wall = time.perf_counter()
    interrupted = False
    try:
        with sigterm_as_interrupt():
            if spec.start_broker:
                # the run's own bus, in simulated time: faster than any real bus, so no per-client rate limit
                spawn("broker", serve_in_process, q, sig.broker_stop, 0, 0)
                wait_for("broker", {"broker"}, READY_TIMEOUT_S)
            spawn("recorder", lockstep_child, "recorder", bus_kw, sc, controller, table, duration, q, opts,
                  str(log_path), timeout)
            wait_for("ready", {"recorder"}, READY_TIMEOUT_S)
            for role in ("ecu", "plant"):
                spawn(role, lockstep_child, role, bus_kw, sc, controller, table, duration, q, opts,
                      str(log_path), timeout)
            wall = time.perf_counter()
            # no deadline of its own: each process gives up after `timeout` s without its peer's sync frame
            wait_for("done", {"plant", "ecu", "recorder"}, 1e9)
    except KeyboardInterrupt:
        interrupts.consume()
        interrupted = True
        import signal

        signal.signal(signal.SIGINT, signal.SIG_IGN)  # a second Ctrl-C must not cut the clean-up short
    except HilError as err:
        problems.append(str(err))
    finally:
        wall = time.perf_counter() - wall
        sig.broker_stop.set()
        if spec.start_broker and "broker" in pids:
            try:
                wait_for("done", {"broker"}, 5.0)
            except BusError as err:
                problems.append(f"broker: {err}")
        notes = reap(procs)
        for p in procs:
            if p.exitcode not in (0, None):
                problems.append(f"the {p.name} process (pid {p.pid}) ended with status {p.exitcode}")
        problems.extend(f"had to be stopped by force: {n}" for n in notes)
        q.close()
        q.join_thread()
    if interrupted:
        raise KeyboardInterrupt
    for role in ("plant", "ecu", "recorder"):
        if role not in results and not any(p.startswith(f"the {role} process failed") for p in problems):
            problems.append(f"the {role} process reported no result")
        gaps = results.get(role, {}).get("link", {}).get("sync_gaps", 0)
        if gaps:
            problems.append(f"the {role} missed {gaps} lockstep sync frame(s): frames were lost on the bus")
    nodes = {role: merge_reports(role, [results[role]["report"]] if "report" in results.get(role, {}) else [])
             for role in ("plant", "ecu")}
    ecu_safety = nodes["ecu"].get("safety", {})
    return {
        "timing": {
            "mode": "lockstep",
            "processes": True,
            "wall_s": round(wall, 3),
            "speedup": round(sc.node_time(duration) / wall, 1) if wall > 0 else None,
            "plant": {"ticks": results.get("plant", {}).get("ticks", 0),
                      **nodes["plant"].get("stats", {})},
            "ecu": {"steps": results.get("ecu", {}).get("steps", 0), "state": ecu_safety.get("state"),
                    "faults": ecu_safety.get("faults"), **nodes["ecu"].get("stats", {})},
        },
        "pids": pids,
        "bus": bus_info,
        "recorder": dict(results.get("recorder", {"frames": 0})),
        "cleanup": notes,
        "problems": problems,
        "nodes": nodes,
        "injections": [],
    }
