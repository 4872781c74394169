"""`hil run`: plant, ECU and recorder as separate processes on one CAN bus, or all three in lockstep.

Real-time run (the default), every box an OS process started with multiprocessing's "spawn"::

    runner ──starts──> [broker]  (only for the local bus: 127.0.0.1, port from the OS)
                       [recorder] -> DIR/candump.log
                       [plant]   1 ms loop    [ecu]  10 ms loop

The runner waits until every node is connected, then hands all of them one start instant on
CLOCK_MONOTONIC (``perf_counter_ns``), so the ECU's reference and the plant's master-pressure profile share a
time base. At the end (or on Ctrl-C / SIGTERM) it stops the nodes, lets the recorder drain and flush, stops
the broker, joins every child with a timeout and kills what is left, so no process outlives a run. Children
ignore SIGINT (blocked while they are spawned, ignored once they run): the runner alone decides the shutdown
order.

Lockstep run (``--lockstep``): the same :mod:`hil.nodes` classes in this process on :mod:`hil.simbus`,
in simulated time (the frames carry simulated timestamps from 0), deterministic for a seed.

Either way the summary's figures come from the log (:mod:`hil.report`), not from the nodes' memory.
"""

from __future__ import annotations

import json
import math
import multiprocessing
import os
import queue
import signal
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import can

from hil import localbus  # noqa: F401  (registers the hil-local interface with python-can)
from hil.errors import BusError, ConfigError, HilError

if TYPE_CHECKING:  # the ECU's code path imports this module; it must not load the scenarios
    from hil.scenarios import Scenario

__all__ = [
    "ALL_CONTROLLERS",
    "BusSpec",
    "open_bus",
    "resolve_bus",
    "run",
    "run_lockstep",
    "run_realtime",
]

ALL_CONTROLLERS = ("pwm", "ol-lpd", "smc", "smc-lpd")
VCAN_SYS = Path("/sys/class/net/vcan0")
PLANT_PERIOD = 0.001
ECU_PERIOD = 0.01
START_DELAY_S = 0.3  # from "everyone connected" to the common start instant
READY_TIMEOUT_S = 30.0


@dataclass
class BusSpec:
    """How to open the run's bus: keyword arguments for ``can.Bus`` and whether a broker must be started."""

    kind: str  # "local", "socketcan", "python-can", "virtual"
    kwargs: dict[str, Any] = field(default_factory=dict)
    start_broker: bool = False

    def describe(self) -> dict[str, Any]:
        return {"kind": self.kind, **{k: v for k, v in self.kwargs.items() if k != "preserve_timestamps"}}


def resolve_bus(
    mode: str = "auto",
    interface: str | None = None,
    channel: str | None = None,
    bitrate: int | None = None,
    *,
    may_start_broker: bool = True,
) -> BusSpec:
    """Turn the CLI's bus options into a :class:`BusSpec`; raise ConfigError saying how to fix bad ones.

    ``auto``: an explicit ``-i`` means python-can; a ``HOST:PORT`` channel means the local bus; else
    socketcan on vcan0 if ``/sys/class/net/vcan0`` exists, else the local bus (a broker started for the run).
    """
    if bitrate is not None and bitrate <= 0:
        raise ConfigError(f"bitrate {bitrate} must be positive, e.g. -b 500000")
    if mode not in ("auto", "local", "python-can"):
        raise ConfigError(f"--bus {mode!r}: choose auto, local or python-can")
    looks_local = channel is not None and ":" in channel
    if mode == "auto":
        if interface is not None:
            mode = "python-can"
        elif looks_local:
            mode = "local"
        elif VCAN_SYS.exists():
            return BusSpec("socketcan", _kw("socketcan", channel or "vcan0", bitrate))
        else:
            mode = "local"
    if mode == "local":
        if interface not in (None, localbus.INTERFACE):
            raise ConfigError(
                f"--bus local uses the hil-local interface, not -i {interface}; "
                "drop -i or use --bus python-can"
            )
        if channel is not None:
            localbus.parse_channel(channel)  # raises ConfigError with the fix
            return BusSpec("local", _kw(localbus.INTERFACE, channel, None))
        if not may_start_broker:
            raise ConfigError(
                "no vcan0 here and no local bus given: start one with `hil bus` and pass "
                "--bus local -c 127.0.0.1:PORT (the channel it prints), or -i/-c for a real interface"
            )
        return BusSpec("local", {"interface": localbus.INTERFACE}, start_broker=True)
    if interface == "virtual":
        raise ConfigError(
            "python-can's virtual interface works inside one process only; "
            "use --lockstep for a virtual-bus run"
        )
    return BusSpec("python-can", _kw(interface, channel, bitrate))


def _kw(interface: str | None, channel: str | None, bitrate: int | None) -> dict[str, Any]:
    kw: dict[str, Any] = {}
    if interface is not None:
        kw["interface"] = interface
    if channel is not None:
        kw["channel"] = channel
    if bitrate is not None:
        kw["bitrate"] = bitrate
    return kw


def open_bus(kwargs: dict[str, Any], connect_timeout: float = 0.0) -> can.BusABC:
    """``can.Bus(**kwargs)``, python-can's errors mapped to :class:`BusError` with a hint how to fix.

    ``connect_timeout`` > 0: keep retrying a bus that cannot be opened yet (``hil bus`` still starting, a
    container coming up) for that many seconds, saying once on stderr that it waits.
    """
    import sys

    if not (math.isfinite(connect_timeout) and connect_timeout >= 0):
        raise ConfigError(f"--connect-timeout {connect_timeout} must be a number of seconds >= 0")
    deadline = time.monotonic() + connect_timeout
    said = False
    while True:
        try:
            return can.Bus(**kwargs)
        except (can.CanError, NotImplementedError, ValueError, OSError) as err:
            shown = ", ".join(f"{k}={v!r}" for k, v in kwargs.items()) or "python-can's configuration"
            retry = isinstance(err, (can.CanInitializationError, OSError)) and time.monotonic() < deadline
            if not retry:
                waited = f" (tried for {connect_timeout:g} s)" if connect_timeout > 0 else ""
                raise BusError(
                    f"cannot open the CAN bus ({shown}){waited}: {err}; "
                    "check -i/-c/-b, that the bus (e.g. `hil bus`) is up, the driver, or python-can's config file"
                ) from err
            if not said:
                print(f"waiting up to {connect_timeout:g} s for the bus ({shown}): {err}", file=sys.stderr,
                      flush=True)
                said = True
            time.sleep(0.2)


# ---------------------------------------------------------------------------------------- lockstep


def _node_report(node: Any) -> dict[str, Any]:
    """What a node knows at the end of its life: stats, E2E counts and transitions, safe-state figures."""
    return {"stats": dict(node.stats), "e2e": node.e2e_summary(), "safety": node.safety(),
            "events": node.event_list()}


def _merge_reports(role: str, reports: list[dict[str, Any]]) -> dict[str, Any]:
    """One role's report over all its instances (a restarted node is a new instance)."""
    if not reports:
        return {"instances": 0}
    last = reports[-1]
    events: list[Any] = []
    for r in reports:
        events.extend(r.get("events", []))
    return {**{k: v for k, v in last.items() if k != "events"}, "instances": len(reports),
            "previous": [{k: v for k, v in r.items() if k != "events"} for r in reports[:-1]],
            "events": events}


def _write_events(out_dir: Path, nodes: dict[str, dict[str, Any]]) -> int:
    """DIR/events.jsonl: every node event (E2E status other than OK, transitions, timeouts ...), time order."""
    rows = []
    for role, rep in nodes.items():
        for t, what, where, detail in rep.get("events", []):
            rows.append({"t": t, "node": role, "what": what, "where": where, "detail": detail})
    rows.sort(key=lambda r: r["t"])
    with open(out_dir / "events.jsonl", "w", encoding="utf-8") as fh:
        for r in rows:
            fh.write(json.dumps(r) + "\n")
    return len(rows)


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
) -> dict[str, Any]:
    """Plant and ECU nodes in this process on a private in-process bus, simulated time; writes the log.

    ``faults`` (a :class:`hil.faults.FaultSchedule`) is applied as in a real-time run: each node's frames
    through its :class:`~hil.faults.FaultBus`, sensor faults through the plant's hook, restarts by building
    a fresh node at the scheduled tick. Injections go to DIR/faults.jsonl.
    """
    from hil.codec import Codec, load_database
    from hil.faults import FaultBus, FaultSchedule, InjectionLog, SensorFaults
    from hil.nodes import EcuNode, PlantNode, RecorderNode
    from hil.simbus import SimHub

    out_dir.mkdir(parents=True, exist_ok=True)
    codec = Codec(load_database(dbc))
    schedule: FaultSchedule = faults if faults is not None else FaultSchedule()
    schedule.validate(codec, channels=sc.channels)
    hub = SimHub()
    duration = sc.duration if duration is None else duration
    ticks = int(round(duration / PLANT_PERIOD))
    every = int(round(ECU_PERIOD / PLANT_PERIOD))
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
        k_kill = int(round(f.at / PLANT_PERIOD))
        k_back = k_kill + max(1, int(round(f.down / PLANT_PERIOD)))
        actions.setdefault(k_kill, []).append(("kill", role, event))
        actions.setdefault(k_back, []).append(("start", role, event))
    reports: dict[str, list[dict[str, Any]]] = {"plant": [], "ecu": []}
    ticks_run = {"plant": 0, "ecu": 0}
    with hub.bus() as rbus:
        plant: Any = new_plant()
        ecu: Any = new_ecu()
        writer = can.CanutilsLogWriter(str(log), channel="vcan0")
        recorder = RecorderNode(rbus, writer)
        try:
            for k in range(ticks):
                t = k * PLANT_PERIOD
                for what, role, event in actions.get(k, ()):
                    kind = f"{role}_restart"
                    if what == "kill":
                        node = plant if role == "plant" else ecu
                        if node is None:
                            continue
                        reports[role].append(_node_report(node))
                        ticks_run[role] += node.ticks if role == "plant" else node.steps
                        node.bus.shutdown()
                        inj.add(t, role, kind, event, action="killed")
                        if role == "plant":
                            plant = None
                        else:
                            ecu = None
                    elif role == "plant" and plant is None:
                        plant = new_plant(start_tick=k)
                        inj.add(t, role, kind, event, action="restarted")
                    elif role == "ecu" and ecu is None:
                        ecu = new_ecu()
                        inj.add(t, role, kind, event, action="restarted")
                if ecu is not None and k % every == 0:  # the ECU sees the previous tick, its command acts now
                    fb = fbuses["ecu"]
                    if fb is not None:
                        fb.advance(t)
                    ecu.step(t)
                if plant is not None:
                    fb = fbuses["plant"]
                    if fb is not None:
                        fb.advance(t)
                    plant.step(t)
                recorder.drain()
        finally:
            writer.stop()
            inj.close()
    for role, node in (("plant", plant), ("ecu", ecu)):
        if node is not None:
            reports[role].append(_node_report(node))
            ticks_run[role] += node.ticks if role == "plant" else node.steps
            node.bus.shutdown()
    wall = time.perf_counter() - wall
    nodes = {role: _merge_reports(role, reps) for role, reps in reports.items()}
    last_p = nodes["plant"].get("stats", {})
    last_e = nodes["ecu"].get("stats", {})
    ecu_safety = nodes["ecu"].get("safety", {})
    return {
        "timing": {
            "mode": "lockstep",
            "wall_s": round(wall, 3),
            "speedup": round(duration / wall, 1) if wall > 0 else None,
            "plant": {"ticks": ticks_run["plant"], **last_p},
            "ecu": {"steps": ticks_run["ecu"], "state": ecu_safety.get("state"),
                    "faults": ecu_safety.get("faults"), **last_e},
        },
        "pids": {"plant": os.getpid(), "ecu": os.getpid(), "recorder": os.getpid()},
        "bus": {"kind": "lockstep in-process bus (hil.simbus)"},
        "recorder": {"frames": recorder.frames},
        "nodes": nodes,
        "injections": inj.records,
    }


# -------------------------------------------------------------------------------------- processes


@dataclass(frozen=True)
class RunOptions:
    """What a run adds to plant + ECU + recorder; picklable, handed to every child process."""

    faults: Any = None  #: a hil.faults.FaultSchedule, or None
    dbc: str | None = None  #: DBC path (None: the packaged dbc/brake_hil.dbc)
    soak: bool = False  #: nodes send sequence frames, the recorder checks them, RSS is sampled
    max_timing_samples: int | None = None  #: cap the loops' timing samples (bounded memory for soaks)
    rss_warmup_s: float = 5.0  #: when the "start" RSS is read, after the common start instant
    params: dict[str, float] | None = None  #: controller gains (--param / --params)


def _child_setup() -> int:
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})  # blocked by the runner while spawning us
    return os.getppid()


def _orphaned(parent: int) -> bool:
    return os.getppid() != parent


def _node_main(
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
    parent = _child_setup()
    opts = opts or RunOptions()
    try:
        from hil import rt
        from hil.codec import Codec, load_database
        from hil.faults import FaultBus, FaultSchedule, InjectionLog, SensorFaults
        from hil.nodes import EcuNode, PlantNode
        from hil.rt import PeriodicLoop

        if opts.max_timing_samples is not None:
            rt.MAX_SAMPLES = opts.max_timing_samples
        codec = Codec(load_database(opts.dbc))
        schedule: FaultSchedule = opts.faults if opts.faults is not None else FaultSchedule()
        period = PLANT_PERIOD if role == "plant" else ECU_PERIOD
        k0 = 0
        if activate is not None:
            q.put(("standby", role, os.getpid(), None))
            while not activate.wait(0.05):
                if stop.is_set() or _orphaned(parent):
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
            node.soak = opts.soak
            if activate is None:
                q.put(("ready", role, os.getpid(), None))
                while not go.wait(0.2):
                    if stop.is_set() or _orphaned(parent):
                        return
            else:
                q.put(("restarted", role, os.getpid(), k0))
            start = int(start_ns.value)
            node.epoch = time.time() - (time.perf_counter_ns() - start) * 1e-9
            inj.epoch = node.epoch
            ticks = int(round(duration / period)) - k0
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
                    should_stop=lambda: stop.is_set() or _orphaned(parent),
                )
            finally:
                inj.close()
                if fbus is not None:
                    fbus.shutdown()  # and the wrapped bus with it
            node_stats: dict[str, Any] = dict(node.stats)
            if role == "ecu":
                node_stats.update(state=node.state, faults=node.faults)
            stats["node"] = node_stats
            stats["report"] = _node_report(node)
            if fbus is not None:
                stats["injected"] = dict(fbus.stats)
            q.put(("done", role, os.getpid(), stats))
    except HilError as err:
        q.put(("error", role, os.getpid(), str(err)))
    except Exception as err:  # report, do not hang the runner
        q.put(("error", role, os.getpid(), f"{type(err).__name__}: {err}"))


FLUSH_EVERY_S = 0.2  #: the recorder pushes its log to the file at least this often


def _recorder_main(bus_kw: dict[str, Any], log_path: str, q: Any, stop: Any,
                   opts: RunOptions | None = None) -> None:
    """Target of the recorder process: every frame to a candump -L log until told to stop."""
    parent = _child_setup()
    opts = opts or RunOptions()
    try:
        from hil.nodes import RecorderNode

        checker = None
        if opts.soak:
            from hil.codec import Codec, load_database
            from hil.soak import SequenceChecker

            checker = SequenceChecker(Codec(load_database(opts.dbc)))
        with open_bus(bus_kw) as bus:
            writer = can.CanutilsLogWriter(log_path, channel="vcan0")
            rec = RecorderNode(bus, writer, (checker,) if checker is not None else ())
            try:
                q.put(("ready", "recorder", os.getpid(), None))
                flushed = time.monotonic()
                while not stop.is_set() and not _orphaned(parent):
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
                writer.stop()  # flushes and closes the log
        result: dict[str, Any] = {"frames": rec.frames}
        if checker is not None:
            result["sequence"] = checker.result()
        q.put(("done", "recorder", os.getpid(), result))
    except HilError as err:
        q.put(("error", "recorder", os.getpid(), str(err)))
    except Exception as err:
        q.put(("error", "recorder", os.getpid(), f"{type(err).__name__}: {err}"))


@contextmanager
def _sigint_ignored() -> Iterator[None]:
    """Children spawned inside start with SIGINT blocked (the mask is kept across exec) until they ignore it,
    so Ctrl-C reaches only us. SIGINT is blocked here too rather than ignored: one that arrives while a child
    is being spawned stays pending and interrupts the runner right after, instead of being lost."""
    old = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, old)


@contextmanager
def sigterm_as_interrupt() -> Iterator[None]:
    def handler(signum: int, frame: object) -> None:
        raise KeyboardInterrupt

    try:
        old = signal.signal(signal.SIGTERM, handler)
    except ValueError:  # not the main thread
        yield
        return
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, old)


def _reap(procs: list[Any], timeout: float = 5.0) -> list[str]:
    """Join every process; terminate, then kill, whatever is left. Returns notes on what had to be forced."""
    notes = []
    deadline = time.monotonic() + timeout
    for p in procs:
        p.join(max(0.0, deadline - time.monotonic()))
    for p in procs:
        if p.is_alive():
            notes.append(f"{p.name} (pid {p.pid}) terminated")
            p.terminate()
            p.join(2.0)
        if p.is_alive():
            notes.append(f"{p.name} (pid {p.pid}) killed")
            p.kill()
            p.join(2.0)
    return notes


def rss_kb(pid: int) -> int | None:
    """Resident set size of process ``pid`` in kB (VmRSS of /proc/PID/status), None if unreadable."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    except (OSError, ValueError, IndexError):
        return None
    return None


def run_realtime(
    sc: Scenario,
    controller: str,
    out_dir: Path,
    spec: BusSpec,
    table: Any = None,
    duration: float | None = None,
    progress: bool = True,
    *,
    options: RunOptions | None = None,
) -> dict[str, Any]:
    """One real-time run: (broker,) recorder, plant and ECU processes; returns timing, PIDs and bus info.

    With ``options.faults``: each node process wraps its bus in a FaultBus, the plant applies sensor faults,
    and ECU/plant restarts are carried out here: the node's process is killed (SIGKILL) at the fault's time and
    a standby process, spawned and initialised before the start, takes over ``down`` seconds later.
    """
    from hil.faults import FaultSchedule, InjectionLog

    opts = options or RunOptions()
    schedule: FaultSchedule = opts.faults if opts.faults is not None else FaultSchedule()
    out_dir.mkdir(parents=True, exist_ok=True)
    for old in out_dir.glob("faults*.jsonl"):
        old.unlink()
    duration = sc.duration if duration is None else duration
    ctx = multiprocessing.get_context("spawn")
    q: Any = ctx.Queue()
    go, stop, broker_stop = ctx.Event(), ctx.Event(), ctx.Event()
    start_ns: Any = ctx.Value("q", 0)
    procs: list[Any] = []
    results: dict[str, Any] = {}
    pids: dict[str, int] = {"runner": os.getpid()}
    bus_kw = dict(spec.kwargs)
    bus_info = spec.describe()
    log_path = out_dir / "candump.log"
    errors: list[str] = []
    active: dict[str, Any] = {}
    killed_reports: dict[str, int] = {"plant": 0, "ecu": 0}
    runner_log = InjectionLog(out_dir / "faults.runner.jsonl" if schedule.restarts() else None)
    rss: dict[str, dict[str, int | None]] = {}
    problems: list[str] = []  #: what went wrong with the run's processes (the verdict reads it)

    def wait_for(kind: str, roles: set[str], timeout: float) -> None:
        deadline = time.monotonic() + timeout
        pending = set(roles)
        while pending:
            left = deadline - time.monotonic()
            if left <= 0:
                raise BusError(f"timed out waiting for {', '.join(sorted(pending))} to be {kind}")
            try:
                what, role, pid, payload = q.get(timeout=min(0.2, left))
            except queue.Empty:
                dead = [p for p in procs if p.exitcode is not None and p.name in pending]
                if dead:
                    raise BusError(  # noqa: B904 - the empty queue is not the cause
                        f"{dead[0].name} exited with status {dead[0].exitcode} before being {kind}"
                    )
                continue
            handle(what, role, pid, payload)
            if what == kind or (kind == "done" and what == "broker-stats"):
                pending.discard(role if what != "broker-stats" else "broker")

    standby_count = [0]

    def handle(what: str, role: str, pid: int, payload: Any) -> None:
        if what == "standby":
            standby_count[0] += 1
        if what == "error":
            errors.append(f"{role}: {payload}")
            raise BusError(f"the {role} process failed: {payload}")
        if what in ("ready", "broker", "restarted"):
            pids[role] = pid
            if what == "broker":
                bus_kw["channel"] = payload
                bus_info["channel"] = payload
        elif what == "done":
            results[role] = payload
        elif what == "broker-stats":
            bus_info["broker"] = payload

    def spawn(name: str, target: Any, *args: Any) -> Any:
        with _sigint_ignored():
            p = ctx.Process(target=target, args=args, name=name, daemon=True)
            p.start()
        procs.append(p)
        return p

    # restarts: (time, action, role, event, standby handles)
    plan: list[tuple[float, str, str, int, Any]] = []
    interrupted = False
    notes: list[str] = []
    try:
        with sigterm_as_interrupt():
            if spec.start_broker:
                spawn("broker", localbus.serve_in_process, q, broker_stop)
                wait_for("broker", {"broker"}, READY_TIMEOUT_S)
            spawn("recorder", _recorder_main, bus_kw, str(log_path), q, stop, opts)
            wait_for("ready", {"recorder"}, READY_TIMEOUT_S)
            n_inst = {"plant": 0, "ecu": 0}

            def fault_log(role: str) -> str:
                n_inst[role] += 1
                return str(out_dir / f"faults.{role}.{n_inst[role]}.jsonl")

            for role in ("plant", "ecu"):
                active[role] = spawn(role, _node_main, role, bus_kw, sc, controller, table, duration, q, go,
                                     stop, start_ns, opts, fault_log(role))
            standbys = []
            for event, f in schedule.restarts():
                role = "ecu" if f.kind == "ecu_restart" else "plant"
                activate, tick = ctx.Event(), ctx.Value("q", 0)
                p = spawn(f"{role}-standby-{event}", _node_main, role, bus_kw, sc, controller, table, duration,
                          q, go, stop, start_ns, opts, fault_log(role), activate, tick)
                standbys.append(p.name)
                plan.append((f.at, "kill", role, event, None))
                plan.append((f.at + f.down, "start", role, event, (p, activate, tick)))
            plan.sort(key=lambda x: x[0])
            wait_for("ready", {"plant", "ecu"}, READY_TIMEOUT_S)
            deadline = time.monotonic() + READY_TIMEOUT_S
            while standby_count[0] < len(standbys):  # every replacement initialised before the start
                if time.monotonic() > deadline:
                    raise BusError("timed out waiting for the standby node processes")
                try:
                    handle(*q.get(timeout=0.2))
                except queue.Empty:
                    continue
            time.sleep(0.05)  # let the broker register the last connection before frames flow
            start_ns.value = time.perf_counter_ns() + int(START_DELAY_S * 1e9)
            # the nodes' time base: t = 0 at start_ns, timestamps epoch + t (as each node computes its epoch)
            runner_log.epoch = time.time() - (time.perf_counter_ns() - int(start_ns.value)) * 1e-9
            go.set()

            def sample_rss(which: str) -> None:
                for role, pid in pids.items():
                    rss.setdefault(role, {})[which] = rss_kb(pid)

            def supervise(elapsed: float) -> float | None:
                """Carry out the process faults that are due; return when the next one is."""
                while plan and elapsed >= plan[0][0]:
                    at, action, role, event, handles = plan.pop(0)
                    kind = f"{role}_restart"
                    if action == "kill":
                        p = active.pop(role, None)
                        if p is not None and p.is_alive():
                            p.kill()
                            p.join(5.0)
                            p.name = f"{role}-killed"
                            killed_reports[role] += 1
                        runner_log.add(elapsed, role, kind, event, action="killed", pid=p.pid if p else None)
                    else:
                        proc, activate, tick = handles
                        period = PLANT_PERIOD if role == "plant" else ECU_PERIOD
                        now = (time.perf_counter_ns() - int(start_ns.value)) * 1e-9
                        tick.value = int(math.ceil(now / period)) + 1
                        activate.set()
                        proc.name = role
                        active[role] = proc
                        runner_log.add(elapsed, role, kind, event, action="restart ordered",
                                       first_tick=int(tick.value), pid=proc.pid)
                return plan[0][0] if plan else None

            _progress(wait_for, lambda: {r for r in ("plant", "ecu") if r in active} - results.keys(),
                      duration, controller, progress, start_ns, supervise,
                      sample_rss if opts.soak else None, opts.rss_warmup_s)
    except KeyboardInterrupt:
        interrupted = True
    except HilError as err:
        problems.append(str(err))
    finally:
        stop.set()
        go.set()
        try:
            if "recorder" in pids:
                wait_for("done", {"recorder"}, 10.0)
        except BusError as err:
            problems.append(f"recorder: {err}")
        except KeyboardInterrupt:
            interrupted = True
        broker_stop.set()
        try:
            if spec.start_broker and "broker" in pids:
                wait_for("done", {"broker"}, 5.0)
        except BusError as err:
            problems.append(f"broker: {err}")
        except KeyboardInterrupt:
            interrupted = True
        notes = _reap(procs)
        for p in procs:
            # a node killed on purpose by a restart fault is renamed "<role>-killed"; every other child must
            # have ended by itself with status 0
            if p.name.endswith("-killed"):
                continue
            if p.exitcode not in (0, None):
                problems.append(f"the {p.name} process (pid {p.pid}) ended with status {p.exitcode}")
        problems.extend(f"had to be stopped by force: {n}" for n in notes)
        for role in ("plant", "ecu"):
            if role in active and role not in results and not interrupted:
                problems.append(f"the {role} process reported no result")
        q.close()
        q.join_thread()
        runner_log.close()
        _merge_fault_logs(out_dir)
    if interrupted:
        raise KeyboardInterrupt
    reports = {role: _merge_reports(role, [results[role].pop("report")] if "report" in results.get(role, {})
                                    else []) for role in ("plant", "ecu")}
    for role in ("plant", "ecu"):
        if killed_reports[role]:
            reports[role]["killed_instances_not_reported"] = killed_reports[role]
    out = {
        "timing": {"mode": "realtime", "plant": results.get("plant", {}), "ecu": results.get("ecu", {})},
        "pids": pids,
        "bus": bus_info,
        "recorder": results.get("recorder", {}),
        "cleanup": notes,
        "problems": problems,
        "nodes": reports,
        "injections": _read_fault_log(out_dir),
    }
    if rss:
        out["rss_kB"] = rss
    return out


def _merge_fault_logs(out_dir: Path) -> None:
    """faults.<who>.jsonl of every process -> one DIR/faults.jsonl in time order (the parts are removed)."""
    parts = sorted(out_dir.glob("faults.*.jsonl"))
    if not parts:
        return
    rows = []
    for part in parts:
        for line in part.read_text(encoding="utf-8").splitlines():
            if line.strip():
                try:
                    rows.append(json.loads(line))
                except json.JSONDecodeError:
                    continue  # a process killed mid-line: the line is incomplete
        part.unlink()
    rows.sort(key=lambda r: (r.get("t", 0.0), r.get("event", 0)))
    with open(out_dir / "faults.jsonl", "w", encoding="utf-8") as fh:
        for r in rows:
            fh.write(json.dumps(r) + "\n")


def _read_fault_log(out_dir: Path) -> list[dict[str, Any]]:
    path = out_dir / "faults.jsonl"
    if not path.exists():
        return []
    from hil.faults import load_injections

    return load_injections(path)


def _progress(wait_for: Any, remaining: Any, duration: float, label: str, show: bool, start_ns: Any = None,
              supervise: Any = None, sample_rss: Any = None, rss_warmup_s: float = 5.0) -> None:
    """Wait for the plant and the ECU to finish, with a tqdm bar; carry out restarts; sample RSS."""
    from tqdm import tqdm

    deadline = time.monotonic() + START_DELAY_S + duration + 30.0
    sampled_start = sampled_end = False
    with tqdm(
        total=round(duration, 1),
        unit="s",
        desc=label,
        disable=not show,
        leave=False,
        bar_format="{desc}: {percentage:3.0f}%|{bar}| {n:.1f}/{total:.1f} s",
    ) as bar:
        t0 = time.monotonic() + START_DELAY_S
        start = None if start_ns is None else int(start_ns.value)
        wait = 0.1
        while remaining():
            if time.monotonic() > deadline:
                raise BusError(f"the run did not finish within {duration + 30:.0f} s; the nodes are stuck")
            try:
                wait_for("done", remaining(), wait)
            except BusError as err:
                if "timed out" not in str(err):
                    raise
            # run time as the nodes count it (t = 0 at the common start instant)
            elapsed = (time.perf_counter_ns() - start) * 1e-9 if start else time.monotonic() - t0
            wait = 0.1
            if supervise is not None and elapsed >= 0:
                due = supervise(elapsed)
                if due is not None:  # wake in time for the next kill or restart
                    wait = min(0.1, max(0.001, due - (time.perf_counter_ns() - (start or 0)) * 1e-9))
            if sample_rss is not None:
                if not sampled_start and elapsed >= min(rss_warmup_s, duration / 4):
                    sample_rss("start")
                    sampled_start = True
                if not sampled_end and elapsed >= duration - min(2.0, duration / 4):
                    sample_rss("end")
                    sampled_end = True
            bar.n = round(min(duration, max(0.0, elapsed)), 1)
            bar.refresh()

def _plant_channels(sc: Scenario) -> int:
    return len(sc.valves)


def _analyse_job(sc: Scenario, name: str, run_dir: Path, info: dict[str, Any], mode: str,
                 dbc: str | None = None) -> tuple[str, dict[str, Any], dict[str, Any]]:
    """Read a run's log back: RMSE and frame counts from the log, and its report picture."""
    from hil.candump import load_log
    from hil.report import analyse, plot_report

    path = run_dir / "candump.log"
    log = load_log(path, dbc)
    entry = analyse(log, _plant_channels(sc))
    entry["log"] = str(path)
    entry["timing"] = info["timing"]
    entry["pids"] = info["pids"]
    nodes = info.get("nodes", {})
    entry["events"] = _write_events(run_dir, nodes)
    entry["nodes"] = {role: {k: v for k, v in rep.items() if k != "events"} for role, rep in nodes.items()}
    injections = info.get("injections", [])
    entry["injections"] = {"records": len(injections),
                           "events": len({r.get("event") for r in injections if r.get("action") != "skipped"})}
    if info.get("rss_kB"):
        entry["rss_kB"] = info["rss_kB"]
    try:
        plot_report(log, run_dir / "report.png", _plant_channels(sc), f"{sc.name} / {name} ({mode})")
    except OSError as err:  # e.g. the disk filled up: the figures above stand, the picture is missing
        (run_dir / "report.png").unlink(missing_ok=True)
        entry["report_problem"] = f"{run_dir / 'report.png'}: not written ({err.strerror or err})"
    return name, entry, info


def _lockstep_sim(job: tuple[Scenario, str, Path, Any, float, str, RunOptions]) -> dict[str, Any]:
    sc, name, run_dir, table, duration, _, opts = job
    return run_lockstep(sc, name, run_dir, table, duration, faults=opts.faults, dbc=opts.dbc, params=opts.params)


def _lockstep_job(job: tuple[Scenario, str, Path, Any, float, str, RunOptions], dbc: str | None
                  ) -> tuple[dict[str, Any], dict[str, Any] | None, list[str]]:
    """One lockstep controller run and its analysis, in a worker process."""
    info = _lockstep_sim(job)
    entry, extra = _safe_analyse(job[0], job[1], job[2], info, job[5], dbc)
    return info, entry, extra


def _noop(_: int) -> None:
    return None


#: what a run writes into its output folder; a new run removes these first, so a folder never mixes two runs
RUN_OUTPUTS = ("summary.json", "candump.log", "report.png", "events.jsonl", "faults.jsonl")


def _clear_outputs(out: Path, controllers: list[str]) -> list[str]:
    """Remove what an earlier run left in ``out`` (its files and its per-controller folders); returns them."""
    removed = []
    for d in [out, *[out / c for c in sorted({*ALL_CONTROLLERS, *controllers})]]:
        if not d.is_dir():
            continue
        for name in RUN_OUTPUTS:
            f = d / name
            if f.exists() or f.is_symlink():
                f.unlink()
                removed.append(str(f))
        for f in d.glob("faults.*.jsonl"):
            f.unlink()
            removed.append(str(f))
        if d != out and not any(d.iterdir()):
            d.rmdir()  # only when empty: a user's own files are never deleted
    return removed


def write_summary(out: Path, summary: dict[str, Any]) -> None:
    """summary.json, atomically (temp file + rename): a reader sees the old file or the whole new one."""
    from hil.errors import ConfigError as _CE

    tmp = out / ".summary.json.tmp"
    try:
        tmp.write_text(json.dumps(summary, indent=2) + "\n")
        os.replace(tmp, out / "summary.json")
    except OSError as err:
        tmp.unlink(missing_ok=True)
        raise _CE(f"{out / 'summary.json'}: cannot write the summary ({err.strerror or err}); "
                  "free space or choose another --out") from err


def _safe_analyse(sc: Scenario, name: str, run_dir: Path, info: dict[str, Any], mode: str,
                  dbc: str | None) -> tuple[dict[str, Any] | None, list[str]]:
    """_analyse_job, but a log that cannot be read or a plot that cannot be written is a problem, not a crash."""
    from hil.errors import LogError

    try:
        _, entry, _ = _analyse_job(sc, name, run_dir, info, mode, dbc)
        return entry, []
    except LogError as err:
        return None, [f"{run_dir / 'candump.log'}: {err}"]
    except OSError as err:
        return None, [f"{run_dir}: cannot write the run's outputs ({err.strerror or err})"]


def run(
    sc: Scenario,
    controllers: list[str],
    out: Path,
    *,
    lockstep: bool = False,
    spec: BusSpec | None = None,
    duration: float | None = None,
    progress: bool = True,
    faults: Any = None,
    dbc: str | os.PathLike[str] | None = None,
    table: Any = None,
    table_source: str | None = None,
    params: dict[str, float] | None = None,
) -> dict[str, Any]:
    """Run each controller in turn; write DIR[/<controller>]/candump.log, report.png, events.jsonl,
    faults.jsonl (with ``faults``) and DIR/summary.json.

    ``faults`` is a :class:`hil.faults.FaultSchedule` (``FaultSchedule.load(path)`` or built in Python).
    """
    from hil.codec import Codec, load_database
    from hil.nodes import TABLE_FREE_CONTROLLERS, make_table

    duration = sc.duration if duration is None else duration
    if not (math.isfinite(duration) and duration > 0):
        raise ConfigError(f"--duration {duration} must be a positive number of seconds")
    dbc_path = None if dbc is None else str(dbc)
    codec = Codec(load_database(dbc_path))  # a bad DBC fails here, before any process starts
    if faults is not None:
        faults.validate(codec, channels=sc.channels)
    if spec is None and not lockstep:
        spec = resolve_bus()
    opts = RunOptions(faults=faults, dbc=dbc_path, params=params or None)
    if table is None and any(c not in TABLE_FREE_CONTROLLERS for c in controllers):
        table = make_table()
        table_source = "nominal (packaged valve-1 table)"
    from hil import verdict

    out.mkdir(parents=True, exist_ok=True)
    cleared = _clear_outputs(out, controllers)
    summary: dict[str, Any] = {
        "status": "running",
        "problems": [],
        "duration_s": duration,
        "scenario": sc.name,
        "seed": sc.seed,
        "mode": "lockstep" if lockstep else "realtime",
        "scenario_source": sc.source,
        "table": table_source,
        "params": params or {},
        "controllers": {},
    }
    if cleared:
        summary["cleared_from_earlier_run"] = len(cleared)
    if dbc_path is not None:
        summary["dbc"] = dbc_path
    if faults is not None:
        summary["faults"] = {"source": faults.source, "schedule": faults.to_json()}
    write_summary(out, summary)  # a run that dies from here on leaves a summary that says "running"
    wall0 = time.perf_counter()
    jobs = [(sc, name, out / name if len(controllers) > 1 else out, table, duration, summary["mode"], opts)
            for name in controllers]
    statuses: list[str] = []
    sim_wall = 0.0
    current: list[Path | None] = [None]  # the run folder of the controller running now

    def record(name: str, entry: dict[str, Any] | None, info: dict[str, Any], extra: list[str]) -> None:
        status, problems, skipped = verdict.judge(entry, {**info, "problems": [*info.get("problems", []), *extra]},
                                                  duration, faults is not None and bool(faults.faults))
        block = dict(entry) if entry is not None else {}
        block.update(status=status, problems=problems)
        if skipped:
            block["checks_left_out"] = skipped
        summary["controllers"][name] = block
        summary["problems"].extend(f"{name}: {p}" for p in problems)
        statuses.append(status)
        summary["timing"] = info.get("timing")
        summary["pids"] = info.get("pids")
        summary["bus"] = info.get("bus")
        if entry is not None:
            summary["nodes"] = entry["nodes"]
        if info.get("cleanup"):
            summary.setdefault("cleanup", []).extend(info["cleanup"])

    try:
        if lockstep and len(jobs) > 1 and (os.cpu_count() or 1) > 1:
            # independent simulated-time runs: one per core (fork: nothing to re-import, no threads to copy)
            import concurrent.futures
            import multiprocessing

            ctx = multiprocessing.get_context("fork")
            with concurrent.futures.ProcessPoolExecutor(min(len(jobs), os.cpu_count() or 1),
                                                        mp_context=ctx) as pool:
                list(pool.map(_noop, range(len(jobs))))  # start the workers before the clock
                sim0 = time.perf_counter()
                futures = {pool.submit(_lockstep_job, j, dbc_path): j for j in jobs}
                done: dict[str, tuple[Any, Any, Any]] = {}
                try:
                    # each controller is recorded as it finishes, so an interrupt keeps the finished ones
                    for fut in concurrent.futures.as_completed(futures):
                        info, entry, extra = fut.result()
                        done[futures[fut][1]] = (info, entry, extra)
                        record(futures[fut][1], entry, info, extra)
                finally:
                    sim_wall = time.perf_counter() - sim0
                    for fut in futures:
                        fut.cancel()
            # the summary lists controllers in the order asked for, whatever order they finished in
            summary["controllers"] = {j[1]: summary["controllers"][j[1]] for j in jobs}
        elif lockstep:
            for j in jobs:
                sim0 = time.perf_counter()
                info = _lockstep_sim(j)
                sim_wall += time.perf_counter() - sim0
                entry, extra = _safe_analyse(j[0], j[1], j[2], info, j[5], dbc_path)
                record(j[1], entry, info, extra)
        else:
            assert spec is not None
            for sc_, name, run_dir, table_, dur, mode, opts_ in jobs:
                current[0] = run_dir
                info = run_realtime(sc_, name, run_dir, spec, table_, dur, progress, options=opts_)
                entry, extra = _safe_analyse(sc_, name, run_dir, info, mode, dbc_path)
                record(name, entry, info, extra)
                if statuses[-1] == "failed":
                    left = [j[1] for j in jobs[len(statuses):]]
                    if left:
                        summary["problems"].append(f"not run after {name} failed: {', '.join(left)}")
                    break
    except KeyboardInterrupt:
        summary["status"] = "interrupted"
        summary["problems"].append(f"interrupted after {len(statuses)} of {len(jobs)} controller run(s); "
                                   "the finished ones are kept above")
        summary["interrupted"] = True
        if current[0] is not None and (current[0] / "candump.log").exists():
            # no analysis (be quick): what the interrupted controller's log kept
            with open(current[0] / "candump.log", "rb") as fh:
                summary["frames_in_log"] = sum(1 for _ in fh)
            summary["log"] = str(current[0] / "candump.log")
        write_summary(out, summary)
        raise
    summary["status"] = verdict.worst(statuses)
    final = summary["status"]
    if lockstep and sim_wall > 0:
        wall = time.perf_counter() - wall0
        simulated = duration * len(controllers)
        summary["lockstep"] = {
            "simulated_s": simulated,
            "simulation_wall_s": round(sim_wall, 3),
            "x_realtime": round(simulated / sim_wall, 1),  # plant, ECU, bus, codec and log writing
            "wall_s_with_analysis": round(wall, 3),  # + reading the logs back and drawing the reports
        }
    try:
        write_summary(out, summary)
    except ConfigError as err:  # e.g. the log filled the disk: say what the run itself came to as well
        first = summary["problems"][0] if summary["problems"] else "no problem seen before"
        raise ConfigError(f"{err}; the run itself: {final} ({first})") from err
    return summary
