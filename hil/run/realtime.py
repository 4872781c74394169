"""A real-time run: the children started, supervised and stopped in order; nothing outlives the run.

Restarts (``ecu_restart``, ``plant_restart``) in real time, the standby rule: **one standby process at a time.**
The restarts are carried out one after the other, in the order of their ``at``. Only the standby of the first
restart is spawned before the run (and the run starts once it is initialised); the standby of the next one is
spawned once the current restart's replacement is running (it has opened its bus and built its node). A kill
happens at its ``at``, unless the node is still down from an earlier restart: then it happens as soon as that
replacement runs. The replacement starts ``down`` after the kill, or, when its standby is not initialised yet
(about a second after it was spawned here), as soon as it is. Every kill and every start is written to
faults.jsonl with the time it happened (``t``), the time it was scheduled for (``scheduled_t``) and, when it
came more than :data:`LATE_S` after that, ``late_s`` and why; a restart the run ended before is written as not
carried out. A schedule kept late degrades the run's verdict (it says which restarts and by how much).
"""

from __future__ import annotations

import math
import os
import queue
import signal
import socket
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


LATE_S = 0.005
"""A kill or a restart carried out more than this after its scheduled time is recorded as late."""


class Restarts:
    """The run's ECU and plant restarts, one standby process at a time (the rule in the module docstring)."""

    def __init__(self, schedule: Any, end_s: float, spawn_standby: Any, active: dict[str, Any], log: Any,
                 periods: dict[str, float], start_ns: Any) -> None:
        self.queue: list[dict[str, Any]] = [  # not replaced yet, in kill order; none the run cannot reach
            {"event": e, "role": "ecu" if f.kind == "ecu_restart" else "plant", "kind": f.kind, "at": f.at,
             "down": f.down, "kill_t": None} for e, f in schedule.restarts() if f.at < end_s]
        self.end_s = end_s
        self.scheduled = len(self.queue)  #: restarts within the run
        self.spawn_standby, self.active, self.log = spawn_standby, active, log
        self.periods, self.start_ns = periods, start_ns
        self.standby: tuple[Any, Any, Any] | None = None  #: (process, activate, tick) of queue[0]'s standby
        self.ready: set[int] = set()  #: pids of standbys that reported initialised
        self.starting: dict[str, Any] | None = None  #: the restart whose replacement was ordered, not running
        self.replacements = 0  #: replacement processes started (each is one more client on the bus)
        self.late: list[str] = []  #: what was not carried out as scheduled (the verdict degrades the run)
        self.plant_down_s = 0.0  #: seconds no plant ran: each kill to its replacement running
        self.plant_catch_up_ticks = 0  #: ticks the last plant replacement's loop began behind its first tick
        self.kept: list[dict[str, Any]] = []

    def spawn_next(self) -> None:
        """The standby of the next restart, if none is alive and no replacement is still starting."""
        if self.standby is None and self.starting is None and self.queue:
            self.standby = self.spawn_standby(self.queue[0]["role"], self.queue[0]["event"])

    def standby_ready(self) -> bool:
        return self.standby is not None and self.standby[0].pid in self.ready

    def on_message(self, kind: Any, pid: int, elapsed: float) -> None:
        if kind == "standby":
            self.ready.add(pid)
        elif kind == "restarted" and self.starting is not None and self.starting["pid"] == pid:
            rec, self.starting = self.starting, None
            rec["running_t"] = elapsed
            if rec["role"] == "plant":
                self.plant_down_s += max(0.0, elapsed - rec["kill_t"])
                period = self.periods["plant"]
                self.plant_catch_up_ticks = max(0, int(math.ceil((elapsed - rec["first_tick"] * period) / period)))
            self.spawn_next()

    def _note_late(self, rec: dict[str, Any], what: str, t: float, scheduled: float, why: str) -> dict[str, Any]:
        late = t - scheduled
        if late <= LATE_S:
            return {"scheduled_t": round(scheduled, 6)}
        self.late.append(f"{rec['kind']} event {rec['event']}: the {what} came {late:.3f} s late "
                         f"(at {t:.3f} s, scheduled {scheduled:.3f} s): {why}")
        return {"scheduled_t": round(scheduled, 6), "late_s": round(late, 6), "late": why}

    def supervise(self, elapsed: float) -> float | None:
        """Carry out what is due; return when (run time) something is due next."""
        due: list[float] = []
        for rec in self.queue:
            if rec["kill_t"] is not None:
                continue
            if elapsed < rec["at"]:
                due.append(rec["at"])
                break  # the queue is in kill order
            role = rec["role"]
            p = self.active.get(role)
            if p is None or (self.starting is not None and self.starting["role"] == role):
                rec["deferred"] = True  # still down from an earlier restart, or its replacement not running yet
                continue
            self.active.pop(role)
            if p.is_alive():  # one that died by itself keeps its name: its exit status is a problem of the run
                p.kill()
                p.join(5.0)
                p.name = f"{role}-killed"
            rec["kill_t"] = elapsed
            extra = self._note_late(rec, "kill", elapsed, rec["at"], f"the {role} was still down from an earlier "
                                    "restart" if rec.get("deferred") else "the runner woke late")
            self.log.add(elapsed, role, rec["kind"], rec["event"], action="killed", pid=p.pid, **extra)
        if self.queue and self.queue[0]["kill_t"] is not None:
            rec = self.queue[0]
            start_at = rec["kill_t"] + rec["down"]
            if elapsed < start_at:
                due.append(start_at)
            elif elapsed >= self.end_s:
                pass  # the run is over: finish() says it was not restarted
            elif not self.standby_ready():
                rec["waited"] = True
                self.spawn_next()
                due.append(elapsed + 0.005)  # poll for the standby: start it as soon as it is ready
            else:
                assert self.standby is not None
                proc, activate, tick = self.standby
                role = rec["role"]
                period = self.periods[role]
                now = (time.perf_counter_ns() - int(self.start_ns.value)) * 1e-9
                tick.value = int(math.ceil(now / period)) + 1
                activate.set()
                proc.name = role
                self.active[role] = proc
                self.queue.pop(0)
                self.standby = None
                self.replacements += 1
                rec.update(pid=proc.pid, first_tick=int(tick.value))
                self.starting = rec
                why = ("its standby was not initialised yet (one standby at a time)" if rec.get("waited")
                       else "its kill was late" if rec["kill_t"] - rec["at"] > LATE_S else "the runner woke late")
                extra = self._note_late(rec, "restart", elapsed, rec["at"] + rec["down"], why)
                self.log.add(elapsed, role, rec["kind"], rec["event"], action="restart ordered",
                             first_tick=int(tick.value), pid=proc.pid, **extra)
                self.kept.append(rec)
                return elapsed  # look again at once: a kill may wait for this one
        return min(due) if due else None

    def finish(self, elapsed: float) -> None:
        """The run is over: say what of the schedule it did not reach."""
        if self.starting is not None and self.starting["role"] == "plant":
            self.plant_down_s += max(0.0, elapsed - self.starting["kill_t"])
        for rec in self.queue:
            if rec["kill_t"] is not None:
                if rec["role"] == "plant":
                    self.plant_down_s += max(0.0, elapsed - rec["kill_t"])
                if rec["kill_t"] + rec["down"] < elapsed - LATE_S:
                    why = "the run ended before its standby was initialised"
                    self.late.append(f"{rec['kind']} event {rec['event']}: not restarted: {why}")
                    self.log.add(elapsed, rec["role"], rec["kind"], rec["event"], action="restart not carried out",
                                 scheduled_t=round(rec["at"] + rec["down"], 6), why=why)
            elif rec["at"] < elapsed - LATE_S:
                why = f"the {rec['role']} was still down from an earlier restart when the run ended"
                self.late.append(f"{rec['kind']} event {rec['event']}: not carried out: {why}")
                self.log.add(elapsed, rec["role"], rec["kind"], rec["event"], action="kill not carried out",
                             scheduled_t=round(rec["at"], 6), why=why)


def broker_refusal(channel: str, clients: int, wait: float = 0.3) -> str | None:
    """The notice a local-bus broker at ``channel`` sends when it cannot take ``clients`` more clients, or None.

    The run's own clients (recorder, plant, ECU) are refused when the broker is full: they would run with no
    bus at all. ``clients`` connections are made at once and dropped again, before any of the run's exist.
    """
    from hil.bus.record import NOTICE_FLAG, NOTICE_ID, RECORD

    host, _, port = channel.rpartition(":")
    socks: list[socket.socket] = []
    try:
        try:
            for _ in range(clients):
                socks.append(socket.create_connection((host or "127.0.0.1", int(port)), timeout=1.0))
        except (OSError, ValueError):
            return None  # not there: opening the bus says so, with its own hint
        deadline = time.monotonic() + wait
        for s in socks:
            buf = b""
            while time.monotonic() < deadline:
                s.settimeout(max(0.001, deadline - time.monotonic()))
                try:
                    chunk = s.recv(4096)
                except TimeoutError:
                    break
                except OSError:
                    break
                if not chunk:
                    break
                buf += chunk
                if len(buf) >= RECORD.size:
                    break
            if len(buf) >= RECORD.size:
                _, arb, flags, _, length, _ = RECORD.unpack_from(buf)
                if arb == NOTICE_ID and flags == NOTICE_FLAG:
                    end = RECORD.size + length
                    while len(buf) < end and time.monotonic() < deadline + 0.5:
                        try:
                            chunk = s.recv(4096)
                        except OSError:
                            break
                        if not chunk:
                            break
                        buf += chunk
                    return bytes(buf[RECORD.size:end]).decode("utf-8", "replace")
        return None
    finally:
        for s in socks:
            s.close()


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
    a standby process takes over ``down`` seconds later, one standby at a time (:class:`Restarts`, the rule in
    the module docstring).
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

    restarts: list[Restarts] = []  # set once the nodes are spawned

    def now_s() -> float:
        return (time.perf_counter_ns() - int(start_ns.value)) * 1e-9 if start_ns.value else 0.0

    def handle(msg: ChildMessage) -> None:
        role, payload = msg.role, msg.payload
        if msg.kind in (Kind.STANDBY, Kind.RESTARTED) and restarts:
            restarts[0].on_message("standby" if msg.kind == Kind.STANDBY else "restarted", msg.pid, now_s())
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

    interrupted = False
    notes: list[str] = []
    try:
        with sigterm_as_interrupt():
            if spec.start_broker:
                spawn("broker", serve_in_process, q, broker_stop)
                wait_for("broker", {"broker"}, READY_TIMEOUT_S)
            elif bus_kw.get("interface") == "hil-local" and bus_kw.get("channel"):
                refused = broker_refusal(str(bus_kw["channel"]), 3)  # the recorder, the plant and the ECU
                if refused is not None:
                    raise BusError(f"the local bus at {bus_kw['channel']} refused the run's clients (recorder, "
                                   f"plant, ECU): {refused}")
            spawn("recorder", recorder_main, bus_kw, str(log_path), q, stop, opts)
            wait_for("ready", {"recorder"}, READY_TIMEOUT_S)
            n_inst = {"plant": 0, "ecu": 0}

            def fault_log(role: str) -> str:
                n_inst[role] += 1
                return str(out_dir / f"faults.{role}.{n_inst[role]}.jsonl")

            for role in ("plant", "ecu"):
                active[role] = spawn(role, node_main, role, bus_kw, sc, controller, table, duration, q, go,
                                     stop, start_ns, opts, fault_log(role))

            def spawn_standby(role: str, event: int) -> tuple[Any, Any, Any]:
                activate, tick = ctx.Event(), ctx.Value("q", 0)
                p = spawn(f"{role}-standby-{event}", node_main, role, bus_kw, sc, controller, table, duration,
                          q, go, stop, start_ns, opts, fault_log(role), activate, tick)
                return p, activate, tick

            plan = Restarts(schedule, sc.node_time(duration), spawn_standby, active, runner_log,
                            {"plant": sched.tick, "ecu": sched.ecu_period}, start_ns)
            restarts.append(plan)
            plan.spawn_next()  # the first restart's standby, initialised before the start
            wait_for("ready", {"plant", "ecu"}, READY_TIMEOUT_S)
            deadline = time.monotonic() + READY_TIMEOUT_S
            while plan.standby is not None and not plan.standby_ready():
                if time.monotonic() > deadline:
                    raise BusError("timed out waiting for the standby node process")
                if plan.standby[0].exitcode is not None:
                    raise BusError(f"the standby {plan.standby[0].name} exited with status "
                                   f"{plan.standby[0].exitcode} before being initialised")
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

            def remaining() -> set[str]:
                # a node down for a restart is awaited while the run lasts: its replacement may still come
                down: set[str] = set()
                if now_s() < plan.end_s:
                    down = {r["role"] for r in plan.queue if r["kill_t"] is not None}
                return ({r for r in ("plant", "ecu") if r in active} | down) - results.keys()

            progress_bar(wait_for, remaining, sc.node_time(duration), controller, progress, start_ns,
                         plan.supervise, sample_rss if opts.soak else None, opts.rss_warmup_s)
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
        if restarts:
            restarts[0].finish(now_s())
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
    for p in procs:
        if p.name.endswith("-killed"):
            killed_reports[p.name.removesuffix("-killed")] += 1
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
    if restarts and restarts[0].scheduled:
        plan = restarts[0]
        out["restarts"] = {"replacements": plan.replacements, "schedule_not_kept": plan.late,
                           "plant_down_s": round(plan.plant_down_s, 6),
                           "plant_catch_up_ticks": plan.plant_catch_up_ticks}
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
