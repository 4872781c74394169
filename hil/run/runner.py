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

Lockstep run (``--lockstep``): the same :mod:`hil.nodes.base` classes in this process on :mod:`hil.bus.sim`,
in simulated time (the frames carry simulated timestamps from 0), deterministic for a seed. ``--controller
all`` runs the controllers in a pool of forked worker processes, one per core; the workers ignore SIGINT and
SIGTERM (forked with both blocked, ignored before they are unblocked): on Ctrl-C or SIGTERM the runner alone
stops them (SIGKILL), waits for the pool, and removes what the unfinished controllers had begun to write, so
every controller sub-folder left is one summary.json lists, finished.

Either way the summary's figures come from the log (:mod:`hil.analysis.report`), not from the nodes' memory.
"""

from __future__ import annotations

import math
import os
import signal
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Any

from hil.errors import ConfigError
from hil.run.buses import BusSpec, resolve_bus
from hil.run.children import RunOptions
from hil.run.lockstep import run_lockstep
from hil.run.outputs import RUN_OUTPUTS, clear_outputs, write_events, write_mf4, write_summary
from hil.run.realtime import run_realtime

if TYPE_CHECKING:  # the ECU's code path imports this module; it must not load the scenarios
    from hil.scenarios import Scenario

__all__ = ["run"]


# ---------------------------------------------------------------------------------------- lockstep


# -------------------------------------------------------------------------------------- processes


def _plant_channels(sc: Scenario) -> int:
    return len(sc.valves)


def _analyse_job(sc: Scenario, name: str, run_dir: Path, info: dict[str, Any], mode: str,
                 dbc: str | None = None) -> tuple[str, dict[str, Any], dict[str, Any]]:
    """Read a run's log back: RMSE and frame counts from the log, and its report picture."""
    from hil.analysis.candump import load_log
    from hil.analysis.report import analyse, plot_report

    path = run_dir / "candump.log"
    log = load_log(path, dbc)
    entry = analyse(log, _plant_channels(sc))
    entry["log"] = str(path)
    entry["timing"] = info["timing"]
    entry["pids"] = info["pids"]
    nodes = info.get("nodes", {})
    entry["events"] = write_events(run_dir, nodes)
    entry["nodes"] = {role: {k: v for k, v in rep.items() if k != "events"} for role, rep in nodes.items()}
    true = nodes.get("plant", {}).get("true_tracking")
    if true is not None and nodes["plant"].get("instances", 1) == 1:
        # the plant's truth, not the sensors' frames: what no bus or sensor error hides (one plant instance
        # only: a restarted rig starts its tally again)
        entry["rmse_true_MPa"] = true["rmse_MPa"]
        entry["rmse_true_MPa_by_channel"] = true["rmse_MPa_by_channel"]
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


def _lockstep_sim(job: tuple[Scenario, str, Path, Any, float, str, RunOptions], spec: BusSpec | None = None
                  ) -> dict[str, Any]:
    sc, name, run_dir, table, duration, _, opts = job
    if spec is not None:  # over a real bus: recorder, ECU and plant in their own processes
        from hil.run.lockstep_procs import run_lockstep_processes

        return run_lockstep_processes(sc, name, run_dir, spec, table, duration, options=opts)
    return run_lockstep(sc, name, run_dir, table, duration, faults=opts.faults, dbc=opts.dbc, params=opts.params,
                        write_errors="report")  # the verdict says failed, the summary goes into its reserve


def _lockstep_job(job: tuple[Scenario, str, Path, Any, float, str, RunOptions], dbc: str | None
                  ) -> tuple[dict[str, Any], dict[str, Any] | None, list[str]]:
    """One lockstep controller run and its analysis, in a worker process."""
    info = _lockstep_sim(job)
    entry, extra = _safe_analyse(job[0], job[1], job[2], info, job[5], dbc)
    return info, entry, extra


def _noop(_: int) -> None:
    return None


_STOP_SIGNALS = {signal.SIGINT, signal.SIGTERM}


def _pool_worker_setup() -> None:
    """A lockstep pool worker ignores Ctrl-C and SIGTERM: the runner decides (it was forked with them blocked)."""
    for sig in _STOP_SIGNALS:
        signal.signal(sig, signal.SIG_IGN)
    signal.pthread_sigmask(signal.SIG_UNBLOCK, _STOP_SIGNALS)


@contextmanager
def _stop_signals_blocked() -> Iterator[None]:
    """SIGINT and SIGTERM held pending (not lost) in the block: children forked in it start with them blocked,
    and a shutdown in it is not cut short; a pending one is raised right after."""
    old = signal.pthread_sigmask(signal.SIG_BLOCK, _STOP_SIGNALS)
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, old)


def _stop_pool(pool: Any) -> None:
    """End a process pool now: kill its workers (they ignore SIGTERM by design), then wait for the pool."""
    with _stop_signals_blocked():
        workers = list((getattr(pool, "_processes", None) or {}).values())
        for w in workers:
            if w.is_alive():
                w.kill()
        pool.shutdown(wait=True, cancel_futures=True)
        for w in workers:
            w.join(5.0)


def _remove_unlisted(out: Path, names: list[str], listed: dict[str, Any]) -> list[str]:
    """Remove what the controllers not in the summary began to write in their sub-folders (only the files a run
    writes; a folder only when empty afterwards); returns what was removed."""
    removed = []
    for name in names:
        d = out / name
        if name in listed or not d.is_dir():
            continue
        for f in [*(d / n for n in RUN_OUTPUTS), *d.glob("faults*.jsonl"), *d.glob(".summary.json.tmp")]:
            if f.exists() or f.is_symlink():
                f.unlink()
                removed.append(str(f))
        if not any(d.iterdir()):
            d.rmdir()
    return removed


def _plant_down_lockstep(faults: Any, end_s: float) -> float:
    """Seconds the plant is down for its restarts in simulated time: each restart's ``down``, within the run."""
    return sum(max(0.0, min(f.at + f.down, end_s) - f.at) for _, f in faults.restarts()
               if f.kind == "plant_restart" and f.at < end_s)


def _safe_analyse(sc: Scenario, name: str, run_dir: Path, info: dict[str, Any], mode: str,
                  dbc: str | None) -> tuple[dict[str, Any] | None, list[str]]:
    """_analyse_job, but a log that cannot be read or a plot that cannot be written is a problem, not a crash."""
    from hil.errors import LogError

    try:
        _, entry, _ = _analyse_job(sc, name, run_dir, info, mode, dbc)
        return entry, []
    except LogError as err:
        path = str(run_dir / "candump.log")
        return None, [str(err) if str(err).startswith(path) else f"{path}: {err}"]  # the path said once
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
    mf4: bool = False,
) -> dict[str, Any]:
    """Run each controller in turn; write DIR[/<controller>]/candump.log, report.png, events.jsonl,
    faults.jsonl (with ``faults``), candump.mf4 (with ``mf4``) and DIR/summary.json.

    ``faults`` is a :class:`hil.run.faults.FaultSchedule` (``FaultSchedule.load(path)`` or built in Python).
    """
    from hil.nodes.base import TABLE_FREE_CONTROLLERS, make_table
    from hil.wire.codec import Codec, load_database

    duration = sc.duration if duration is None else duration
    if not (math.isfinite(duration) and duration > 0):
        raise ConfigError(f"--duration {duration} must be a positive number of seconds")
    dbc_path = None if dbc is None else str(dbc)
    codec = Codec(load_database(dbc_path))  # a bad DBC fails here, before any process starts
    if faults is not None:
        faults.validate(codec, channels=sc.channels, run_s=sc.node_time(duration))
    if spec is None and not lockstep:
        spec = resolve_bus()
    opts = RunOptions(faults=faults, dbc=dbc_path, params=params or None)
    if table is None and any(c not in TABLE_FREE_CONTROLLERS for c in controllers):
        table = make_table()
        table_source = "nominal (packaged valve-1 table)"
    from hil.run import verdict

    out.mkdir(parents=True, exist_ok=True)
    cleared = clear_outputs(out, controllers)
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
        if mf4 and entry is not None:  # from the log the entry was read from; a failure degrades the run
            write_mf4(entry, dbc_path)
        if faults is not None and "restarts" not in info and (info.get("timing") or {}).get("mode") != "realtime":
            down = _plant_down_lockstep(faults, sc.node_time(duration))  # simulated time: exactly as scheduled
            if down:
                info = {**info, "restarts": {"plant_down_s": down}}
        status, problems, skipped = verdict.judge(entry, {**info, "problems": [*info.get("problems", []), *extra]},
                                                  duration, faults is not None and bool(faults.faults),
                                                  rates=verdict.rates_of(codec), standstill=sc.standstill())
        if faults is not None and entry is not None and status not in ("failed", "interrupted"):
            # a scheduled fault that found nothing to act on (after the last frame it applies to, a repetition
            # past the end) was not tested: the run must not read as if it had been
            injected, scheduled = entry.get("injections", {}).get("events", 0), faults.n_events
            if injected < scheduled:
                status = verdict.worst([status, "degraded"])
                problems.append(f"{scheduled - injected} of {scheduled} scheduled fault event(s) were not injected "
                                "(each needs a frame of its message, or a tick, after its `at` and before the end "
                                "of the run): the run does not show them; see faults.jsonl for those that were")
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
        if lockstep and spec is None and len(jobs) > 1 and (os.cpu_count() or 1) > 1:
            # independent simulated-time runs: one per core (fork: nothing to re-import, no threads to copy)
            import concurrent.futures
            import multiprocessing

            ctx = multiprocessing.get_context("fork")
            pool = concurrent.futures.ProcessPoolExecutor(min(len(jobs), os.cpu_count() or 1), mp_context=ctx,
                                                          initializer=_pool_worker_setup)
            try:
                with _stop_signals_blocked():  # the workers are forked here (all of them, with "fork")
                    pool.submit(_noop, 0)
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
            except BaseException:
                _stop_pool(pool)  # nothing of the pool runs on after the summary is written
                removed = _remove_unlisted(out, [j[1] for j in jobs], summary["controllers"])
                if removed:
                    summary["unfinished_outputs_removed"] = removed
                raise
            pool.shutdown(wait=True)
            # the summary lists controllers in the order asked for, whatever order they finished in
            summary["controllers"] = {j[1]: summary["controllers"][j[1]] for j in jobs}
        elif lockstep:
            for j in jobs:
                current[0] = j[2]  # an interrupt says what this controller's log kept, as in real time
                sim0 = time.perf_counter()
                info = _lockstep_sim(j, spec)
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
        simulated = sc.node_time(duration) * len(controllers)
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
