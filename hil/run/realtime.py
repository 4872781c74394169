"""A real-time run: the children started, supervised and stopped in order; nothing outlives the run."""

from __future__ import annotations

import math
import os
import queue
import signal
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Any

from hil.errors import BusError, HilError
from hil.run import interrupts
from hil.run.buses import BusSpec
from hil.run.children import RunOptions, node_main, recorder_main, serve_in_process
from hil.run.interrupts import sigterm_as_interrupt
from hil.run.outputs import merge_fault_logs, merge_reports, read_fault_log
from hil.run.protocol import ChildMessage, Kind, Signals
from hil.run.protocol import wait_for as protocol_wait_for
from hil.run.settings import READY_TIMEOUT_S, START_DELAY_S
from hil.sim.kernel import Schedule
from hil.wire.codec import Codec, load_database

if TYPE_CHECKING:  # the ECU's code path imports this module; it must not load the scenarios
    from hil.scenarios import Scenario


@contextmanager
def sigint_ignored() -> Iterator[None]:
    """Children spawned inside start with SIGINT blocked (the mask is kept across exec) until they ignore it,
    so Ctrl-C reaches only us. SIGINT is blocked here too rather than ignored: one that arrives while a child
    is being spawned stays pending and interrupts the runner right after, instead of being lost."""
    old = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, old)


def reap(procs: list[Any], timeout: float = 5.0) -> list[str]:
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
    from hil.run.faults import FaultSchedule, InjectionLog

    opts = options or RunOptions()
    sched = Schedule.from_codec(Codec(load_database(opts.dbc)))  # the nodes' periods, as the children take them
    schedule: FaultSchedule = opts.faults if opts.faults is not None else FaultSchedule()
    out_dir.mkdir(parents=True, exist_ok=True)
    for old in out_dir.glob("faults*.jsonl"):
        old.unlink()
    duration = sc.duration if duration is None else duration
    sig = Signals.make()  # the queue, the start/stop events and the start instant shared with the children
    ctx, q, go, stop, broker_stop, start_ns = sig.ctx, sig.q, sig.go, sig.stop, sig.broker_stop, sig.start_ns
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
        protocol_wait_for(q, procs, Kind(kind), roles, timeout, handle)

    standby_count = [0]

    def handle(msg: ChildMessage) -> None:
        role, payload = msg.role, msg.payload
        if msg.kind == Kind.STANDBY:
            standby_count[0] += 1
        if msg.kind == Kind.ERROR:
            errors.append(f"{role}: {payload.message}")
            raise payload.rebuild(f"the {role} process failed")  # the child's error class, e.g. ConfigError
        if msg.kind in (Kind.READY, Kind.BROKER, Kind.RESTARTED):
            pids[role] = msg.pid
            if msg.kind == Kind.BROKER:
                bus_kw["channel"] = payload
                bus_info["channel"] = payload
        elif msg.kind == Kind.DONE:
            results[role] = payload
        elif msg.kind == Kind.BROKER_STATS:
            bus_info["broker"] = payload

    def spawn(name: str, target: Any, *args: Any) -> Any:
        with sigint_ignored():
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
                spawn("broker", serve_in_process, q, broker_stop)
                wait_for("broker", {"broker"}, READY_TIMEOUT_S)
            spawn("recorder", recorder_main, bus_kw, str(log_path), q, stop, opts)
            wait_for("ready", {"recorder"}, READY_TIMEOUT_S)
            n_inst = {"plant": 0, "ecu": 0}

            def fault_log(role: str) -> str:
                n_inst[role] += 1
                return str(out_dir / f"faults.{role}.{n_inst[role]}.jsonl")

            for role in ("plant", "ecu"):
                active[role] = spawn(role, node_main, role, bus_kw, sc, controller, table, duration, q, go,
                                     stop, start_ns, opts, fault_log(role))
            standbys = []
            for event, f in schedule.restarts():
                role = "ecu" if f.kind == "ecu_restart" else "plant"
                activate, tick = ctx.Event(), ctx.Value("q", 0)
                p = spawn(f"{role}-standby-{event}", node_main, role, bus_kw, sc, controller, table, duration,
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
                    handle(q.get(timeout=0.2))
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
                        period = sched.tick if role == "plant" else sched.ecu_period
                        now = (time.perf_counter_ns() - int(start_ns.value)) * 1e-9
                        tick.value = int(math.ceil(now / period)) + 1
                        activate.set()
                        proc.name = role
                        active[role] = proc
                        runner_log.add(elapsed, role, kind, event, action="restart ordered",
                                       first_tick=int(tick.value), pid=proc.pid)
                return plan[0][0] if plan else None

            progress_bar(wait_for, lambda: {r for r in ("plant", "ecu") if r in active} - results.keys(),
                      sc.node_time(duration), controller, progress, start_ns, supervise,
                      sample_rss if opts.soak else None, opts.rss_warmup_s)
    except KeyboardInterrupt:
        interrupts.consume()  # taken: the shutdown below waits without raising it again
        interrupted = True
    except HilError as err:
        problems.append(str(err))
    finally:
        stop.set()
        go.set()
        for role, wanted, timeout in (("recorder", "recorder" in pids, 10.0),
                                      ("broker", spec.start_broker and "broker" in pids, 5.0)):
            if role == "broker":
                broker_stop.set()  # after the recorder has drained: it must not lose the last frames
            try:
                if wanted:
                    wait_for("done", {role}, timeout)
            except BusError as err:
                problems.append(f"{role}: {err}")
            except KeyboardInterrupt:
                interrupts.consume()
                interrupted = True
        notes = reap(procs)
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
        merge_fault_logs(out_dir)
    if interrupted:
        raise KeyboardInterrupt
    reports = {role: merge_reports(role, [results[role].pop("report")] if "report" in results.get(role, {})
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
        "injections": read_fault_log(out_dir),
    }
    if rss:
        out["rss_kB"] = rss
    return out


def progress_bar(wait_for: Any, remaining: Any, duration: float, label: str, show: bool, start_ns: Any = None,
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
