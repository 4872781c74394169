"""The child processes of a real-time run: a node (plant or ECU) and the recorder, and their start-up."""

from __future__ import annotations

import contextlib
import os
import signal
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from hil.bus.broker import Broker
from hil.errors import HilError
from hil.run.buses import open_bus
from hil.run.outputs import node_report
from hil.run.protocol import ChildMessage, Kind
from hil.run.settings import FRESH_WAIT_S
from hil.sim.kernel import Schedule

if TYPE_CHECKING:  # the ECU's code path imports this module; it must not load the scenarios
    from hil.scenarios import Scenario


@dataclass(frozen=True)
class RunOptions:
    """What a run adds to plant + ECU + recorder; picklable, handed to every child process."""

    faults: Any = None  #: a hil.run.faults.FaultSchedule, or None
    dbc: str | None = None  #: DBC path (None: the packaged dbc/brake_hil.dbc)
    soak: bool = False  #: nodes send sequence frames, the recorder checks them, RSS is sampled
    max_timing_samples: int | None = None  #: cap the loops' timing samples (bounded memory for soaks)
    rss_warmup_s: float = 5.0  #: when the "start" RSS is read, after the common start instant
    params: dict[str, float] | None = None  #: controller gains (--param / --params)


def child_setup() -> int:
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})  # blocked by the runner while spawning us
    return os.getppid()


def orphaned(parent: int) -> bool:
    return os.getppid() != parent


def node_main(
    role: str,
    bus_kw: dict[str, Any],
    sc: Scenario,
    controller: str,
    table: Any,
    duration: float,
    q: Any,
    go: Any,
    stop: Any,
    start_ns: Any,
    opts: RunOptions | None = None,
    fault_log: str | None = None,
    activate: Any = None,
    restart_tick: Any = None,
) -> None:
    """Target of the plant and ECU processes (and of a standby that replaces a killed one: ``activate``)."""
    parent = child_setup()
    opts = opts or RunOptions()
    try:
        from hil.nodes import EcuNode, PlantNode
        from hil.run import rt
        from hil.run.faultbus import FaultBus, SensorFaults
        from hil.run.faults import FaultSchedule, InjectionLog
        from hil.run.rt import PeriodicLoop
        from hil.wire.codec import Codec, load_database

        if opts.max_timing_samples is not None:
            rt.MAX_SAMPLES = opts.max_timing_samples
        codec = Codec(load_database(opts.dbc))
        schedule: FaultSchedule = opts.faults if opts.faults is not None else FaultSchedule()
        sched = Schedule.from_codec(codec)  # the DBC's periods: PlantPressures' and ValveCommandA's
        period = sched.tick if role == "plant" else sched.ecu_period
        k0 = 0
        if activate is not None:
            q.put(ChildMessage(Kind.STANDBY, role, os.getpid(), None))
            while not activate.wait(0.05):
                if stop.is_set() or orphaned(parent):
                    return
            k0 = int(restart_tick.value)
        bus_faults = schedule.for_bus(role, codec)
        inj = InjectionLog(fault_log if (bus_faults or (role == "plant" and schedule.sensor())) else None)
        with open_bus(bus_kw) as raw_bus:
            bus: Any = FaultBus(raw_bus, bus_faults, codec, inj, role) if bus_faults else raw_bus
            node: Any
            if role == "plant":
                node = PlantNode(bus, codec, sc, start_tick=k0)
                if schedule.sensor():
                    node.sensor_hook = SensorFaults(schedule.sensor(), inj, schedule.seed)
            else:
                node = EcuNode(bus, codec, sc.channels, controller, table=table, params=opts.params)
                node.fresh_wait_s = FRESH_WAIT_S
            node.soak = opts.soak
            node.hand_over = node.peer_waits_for()  # real time: the relay passes those frames on at once
            if activate is None:
                q.put(ChildMessage(Kind.READY, role, os.getpid(), None))
                while not go.wait(0.2):
                    if stop.is_set() or orphaned(parent):
                        return
            else:
                q.put(ChildMessage(Kind.RESTARTED, role, os.getpid(), k0))
            start = int(start_ns.value)
            node.epoch = time.time() - (time.perf_counter_ns() - start) * 1e-9
            inj.epoch = node.epoch
            ticks = int(round(sc.node_time(duration) / period)) - k0  # the standstill first
            loop = PeriodicLoop(period, name=role)
            fbus = bus if isinstance(bus, FaultBus) else None
            offset = k0 * period

            def work(k: int, t: float) -> None:
                tt = t + offset
                if fbus is not None:
                    fbus.advance(tt)
                node.step(tt)

            try:
                stats = loop.run(
                    work,
                    start_ns=start + int(round(offset * 1e9)),
                    ticks=max(0, ticks),
                    should_stop=lambda: stop.is_set() or orphaned(parent),
                    # the ECU takes its frames as they come between steps (EcuNode.prefetch)
                    idle=(lambda t, wait: node.prefetch(t + offset, wait)) if role == "ecu" else None,
                )
                if role == "plant" and ticks > 0 and not stop.is_set():  # the scenario ran out: its end frames,
                    node.send_end(offset + (ticks - 1) * period)  # so that the log shows the run complete
            finally:
                inj.close()
                if fbus is not None:
                    fbus.shutdown()  # and the wrapped bus with it
            node_stats: dict[str, Any] = dict(node.stats)
            if role == "ecu":
                node_stats.update(state=node.state, faults=node.faults)
            stats["node"] = node_stats
            stats["report"] = node_report(node)
            if fbus is not None:
                stats["injected"] = dict(fbus.stats)
            q.put(ChildMessage(Kind.DONE, role, os.getpid(), stats))
    except HilError as err:
        q.put(ChildMessage.failed(role, os.getpid(), err))  # its class crosses with it (hil.run.protocol)
    except Exception as err:  # report, do not hang the runner
        q.put(ChildMessage.failed(role, os.getpid(), err))


FLUSH_EVERY_S = 0.2  #: the recorder pushes its log to the file at least this often


def recorder_main(bus_kw: dict[str, Any], log_path: str, q: Any, stop: Any,
                   opts: RunOptions | None = None) -> None:
    """Target of the recorder process: every frame to a candump -L log until told to stop."""
    parent = child_setup()
    opts = opts or RunOptions()
    try:
        from hil.nodes import RecorderNode

        checker = None
        if opts.soak:
            from hil.run.sequence import SequenceChecker
            from hil.wire.codec import Codec, load_database

            checker = SequenceChecker(Codec(load_database(opts.dbc)))
        kw = dict(bus_kw)
        if kw.get("interface") == "socketcan":
            kw["fd"] = True  # a recorder hears everything: without it the kernel hides CAN FD frames from it
        with open_bus(kw) as bus:
            from hil.nodes.recorder import CandumpWriter
            writer = CandumpWriter(log_path, channel="vcan0")
            rec = RecorderNode(bus, writer, (checker,) if checker is not None else ())
            try:
                try:
                    q.put(ChildMessage(Kind.READY, "recorder", os.getpid(), None))
                    flushed = time.monotonic()
                    while not stop.is_set() and not orphaned(parent):
                        rec.drain(0.05)
                        if time.monotonic() - flushed >= FLUSH_EVERY_S:
                            rec.flush()  # a recorder killed outright loses at most this interval
                            flushed = time.monotonic()
                    idle_since = end_by = time.monotonic()
                    end_by += 2.0  # bounded: a client that floods the bus must not keep the recorder draining
                    while time.monotonic() - idle_since < 0.3 and time.monotonic() < end_by:  # still in flight
                        if rec.drain(0.05):
                            idle_since = time.monotonic()
                finally:
                    if not writer.file.closed:
                        writer.stop()  # flushes and closes the log
            except OSError:  # a full disk: the last write stopped mid-line; cut the log back to whole lines
                from hil.files import cut_to_whole_lines

                with contextlib.suppress(OSError):
                    writer.file.close()
                fd = os.open(log_path, os.O_RDWR)
                try:
                    cut_to_whole_lines(fd)
                finally:
                    os.close(fd)
                raise
            from hil.bus.kernel import socket_drops

            drops = socket_drops(bus)
        result: dict[str, Any] = {"frames": rec.frames}
        if drops is not None:
            result["kernel_drops"] = drops
        if checker is not None:
            result["sequence"] = checker.result()
        q.put(ChildMessage(Kind.DONE, "recorder", os.getpid(), result))
    except HilError as err:
        q.put(ChildMessage.failed("recorder", os.getpid(), err))
    except Exception as err:
        q.put(ChildMessage.failed("recorder", os.getpid(), err))


def serve_in_process(channel_out: Any, stop: Any, port: int = 0, max_rate: float | None = None) -> None:
    """Child-process target: serve a broker; put its channel on ``channel_out``, and its stats at the end.

    Stops when the ``stop`` event is set or the parent process goes away (no orphan brokers).
    """
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent decides when the bus goes down
    parent = os.getppid()
    broker = Broker(port=port) if max_rate is None else Broker(port=port, max_rate=max_rate)
    channel_out.put(ChildMessage(Kind.BROKER, "broker", os.getpid(), broker.channel))
    broker.serve_forever(lambda: stop.is_set() or os.getppid() != parent)
    channel_out.put(ChildMessage(Kind.BROKER_STATS, "broker", os.getpid(), dict(broker.stats)))
