"""`hil bench`: the project's performance figures, measured here, printed and optionally written as JSON.

What each key means and how it is measured is in docs/performance.md; in short:

* ``plant_tick_us``: one 1 ms tick of a one-channel plant (``PlantConfig`` defaults: 8 substeps), valve
  regulating a drop, each tick timed on its own, median; ``ecu_step_us``: one smc-lpd control step, median;
  ``ecu_node_step_us``: one whole EcuNode period (drain of a period's frames through the E2E checks,
  three controllers, four frames sent) on the in-process bus, median;
* ``codec_encode_us``, ``codec_decode_us``: PlantPressures through the compiled codec (hil.wire.codec.benchmark);
* ``lockstep_x_realtime_1ch`` / ``_4ch``: simulated seconds per wall second of ``hil.run.lockstep.run_lockstep``
  (plant and ECU nodes, codec, E2E, the in-process bus and the candump log), from its own timing;
* ``rt_*``: hil.run.rt's loop at 1 kHz with a small work item, in a child process, with SCHED_FIFO where
  permitted and again with ``HIL_NO_FIFO=1`` (``rt_nofifo_*``), see hil.analysis.latency;
* ``e2e_latency_*``: sensor sample leaving the plant -> ECU command -> applied by the plant, the real nodes
  as processes on the local bus, see hil.analysis.latency, with ``e2e_plant_missed_deadlines`` and
  ``e2e_commands_lost`` of that run beside them (a VM that takes the plant's CPU away shows there, and every
  command it delays by a tick shows in the p99); ``bus_oneway_*``: one frame through the local broker;
* ``export_read_bytes_per_frame``, ``export_{csv,blf,mf4}_bytes_per_frame``: how much an export's peak memory
  grows per frame of the log, in its read phase and in each format's write phase (tracemalloc, two lockstep
  logs; ``details.export_memory`` has the peaks);
* ``bus_load_500k``: worst-case load of the DBC's frames with 4 channels at 500 kbit/s (hil.wire.busload);
* ``vector_valve_steps_per_s``: plant.vector stepping N toleranced valves at once, best N over a sweep
  (``vector_best_n``); ``vector_matches_scalar``: a short check against the scalar plant;
* ``*_others_cpu_share``, ``*_other_realtime_processes``: what else ran on the (shared) machine meanwhile
  (hil.analysis.machine.MachineWatch): read the figures beside them.

Modes: full (the figures of docs/performance.md, about four minutes), ``--quick`` (about a minute),
``--smoke`` (seconds; for tests: every key present, the figures meaningless). Reads the wall clock: the
figures are reports, never assertions. The machine is noisy; compare runs, not single numbers.
"""

from __future__ import annotations

import os
import platform
import statistics
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ecu import Measurement, make_controller
from hil.sim.experiments import ramp_to
from hil.sim.kernel import Schedule, simulate
from plant import VALVE1, Plant, PlantConfig, ValveCommand

MPA = 1.0e6


@dataclass(frozen=True)
class Mode:
    """How long each measurement runs."""

    name: str
    ticks: int  #: plant ticks timed for plant_tick_us (and ECU steps for ecu_step_us)
    codec_n: int
    lockstep_s: float | None  #: simulated seconds per lockstep run (None: the scenario's 6 s)
    lockstep_runs: int
    rt_s: float
    e2e_s: float
    bus_s: float | None  #: None: skip the one-way bus latency
    vector_sizes: tuple[int, ...]
    vector_valve_steps: float  #: valve steps timed per size


MODES = {
    "full": Mode("full", 20000, 20000, None, 3, 60.0, 30.0, 10.0,
                 (1024, 2048, 4096, 8192, 16384, 32768, 65536), 6e6),
    "quick": Mode("quick", 5000, 5000, None, 3, 10.0, 5.0, 3.0, (4096, 8192, 32768), 3e6),  # median of 3 lockstep runs
    "smoke": Mode("smoke", 200, 300, 0.2, 1, 0.3, 0.6, None, (256,), 2e4),
}


# ------------------------------------------------------------------------------------------ the pieces


def plant_tick_us(ticks: int = 5000) -> float:
    """Median cost of one 1 ms tick of a one-channel plant with the valve regulating a drop [us]."""
    plant = Plant(PlantConfig(valves=(VALVE1,)), ramp_to(3.0e6))
    plant.apply([ValveCommand.current_mode(0.15)])
    clock = time.perf_counter_ns
    step = plant.step
    for _ in range(200):  # past the start transient, code warm
        step()
    samples = []
    for _ in range(ticks):
        t0 = clock()
        step()
        samples.append(clock() - t0)
    return statistics.median(samples) / 1e3


def ecu_step_us(steps: int = 5000, controller: str = "smc-lpd") -> float:
    """Median cost of one control step of ``controller`` (the law alone, no frames) [us]."""
    c = make_controller(controller)
    meas = [Measurement(4.0e6, 1.0e6 + 1e3 * (k % 7), 1.0e6) for k in range(steps)]
    clock = time.perf_counter_ns
    samples = []
    for m in meas:
        t0 = clock()
        c.step(m)
        samples.append(clock() - t0)
    return statistics.median(samples) / 1e3


def ecu_node_step_us(table: Any, periods: int = 300) -> float:
    """Median cost of one EcuNode period (3 channels, tracking) fed by a PlantNode on the in-process bus [us]."""
    from hil.bus.sim import SimHub
    from hil.nodes import EcuNode, PlantNode
    from hil.scenarios import scenario
    from hil.wire.codec import Codec, load_database

    sc = scenario("tracking")
    codec = Codec(load_database())
    hub = SimHub()
    samples = []
    with hub.bus() as pbus, hub.bus() as ebus:
        plant = PlantNode(pbus, codec, sc)
        ecu = EcuNode(ebus, codec, sc.channels, "smc-lpd", table=table)
        clock = time.perf_counter_ns
        sched = Schedule.from_codec(codec)

        def ecu_step(j: int, t: float) -> None:
            t0 = clock()
            ecu.step(t)
            if j >= 20:  # the first periods start the E2E receivers up
                samples.append(clock() - t0)

        simulate(sched, (periods + 20) * sched.every, ecu=ecu_step, plant=lambda k, t: plant.step(t))
    return statistics.median(samples) / 1e3


def lockstep_x_realtime(scenario_name: str, table: Any, duration: float | None = None, runs: int = 1
                        ) -> dict[str, float]:
    """``hil.run.lockstep.run_lockstep`` with smc-lpd: simulated s per wall s from its own timing, median of runs."""
    from hil.run.lockstep import run_lockstep
    from hil.scenarios import scenario

    sc = scenario(scenario_name)
    sim = sc.duration if duration is None else duration
    walls = []
    frames = 0
    for _ in range(runs):
        with tempfile.TemporaryDirectory(prefix="hil-bench-") as d:
            res = run_lockstep(sc, "smc-lpd", Path(d), table=table, duration=sim)
            walls.append(float(res["timing"]["wall_s"]))
            frames = int(res["recorder"]["frames"])
    wall = statistics.median(walls)
    sim = sc.node_time(sim)  # the run simulates the rig's standstill too
    return {"x_realtime": sim / wall if wall > 0 else float("nan"), "simulated_s": sim, "wall_s": wall,
            "frames_logged": frames}


def lockstep_breakdown(table: Any, scenario_name: str = "tracking-1ch", duration: float = 6.0) -> dict[str, Any]:
    """Where a lockstep run's time goes: run_lockstep itself, with timers around the main calls.

    Figures are inclusive microseconds per simulated millisecond (one plant tick), averaged over the run;
    the timers add about 0.3 us per wrapped call, which the instrumented wall time includes.
    """

    from hil.nodes import EcuNode, PlantNode, RecorderNode
    from hil.nodes.recorder import CandumpWriter
    from hil.run.lockstep import run_lockstep
    from hil.scenarios import scenario
    from hil.wire.codec import Codec, load_database
    from hil.wire.e2e_receiver import E2EReceiver

    targets: dict[str, tuple[Any, str]] = {
        "plant node step (all of it)": (PlantNode, "step"),
        "  plant physics (Plant.step)": (Plant, "step"),
        "ecu node step (all of it)": (EcuNode, "step"),
        "recorder drain (all of it)": (RecorderNode, "drain"),
        "  log writing (CandumpWriter)": (CandumpWriter, "on_message_received"),
        "codec encode, SI (both nodes)": (Codec, "encode_si"),
        "codec decode, SI (both nodes)": (Codec, "decode_si"),
        "E2E receive checks (both nodes)": (E2EReceiver, "check"),
    }
    spent = dict.fromkeys(targets, 0)
    calls = dict.fromkeys(targets, 0)
    originals = {label: getattr(cls, attr) for label, (cls, attr) in targets.items()}
    clock = time.perf_counter_ns

    def timed(label: str, fn: Callable[..., Any]) -> Callable[..., Any]:
        def wrapper(*args: Any, **kwargs: Any) -> Any:
            t0 = clock()
            try:
                return fn(*args, **kwargs)
            finally:
                spent[label] += clock() - t0
                calls[label] += 1

        return wrapper

    sc = scenario(scenario_name)
    try:
        for label, (cls, attr) in targets.items():
            setattr(cls, attr, timed(label, originals[label]))
        with tempfile.TemporaryDirectory(prefix="hil-bench-") as d:
            res = run_lockstep(sc, "smc-lpd", Path(d), table=table, duration=duration)
    finally:
        for label, (cls, attr) in targets.items():
            setattr(cls, attr, originals[label])
    ticks = Schedule.from_codec(Codec(load_database())).ticks(duration)
    wall_us = float(res["timing"]["wall_s"]) * 1e6
    msg_us = _message_us()
    frames = int(res["recorder"]["frames"])
    out: dict[str, Any] = {"scenario": scenario_name, "simulated_s": duration,
                           "instrumented_wall_us_per_tick": wall_us / ticks}
    out["us_per_tick"] = {label: spent[label] / 1e3 / ticks for label in targets}
    out["calls_per_tick"] = {label: calls[label] / ticks for label in targets}
    out["us_per_tick"]["can.Message construction (estimated)"] = msg_us * frames / ticks
    return out


def export_memory(table: Any, durations: tuple[float, float] = (2.0, 6.0),
                  formats: tuple[str, ...] = ("csv", "blf", "mf4")) -> dict[str, Any]:
    """How an export's memory grows with the log, its reading and its writing apart.

    ``hil.analysis.export.export_log`` of two lockstep logs (tracking-1ch, smc-lpd) of ``durations`` simulated
    seconds, under tracemalloc (Python objects and numpy arrays). The read phase (the strict reader and the
    frame arrays) and the write phase (decoding the signals and writing the file) are measured apart: the peak
    of each above what was held when it began. ``read_bytes_per_frame`` and, per format, ``bytes_per_frame``
    are the slopes between the two logs: what every further frame of a log costs at that phase's peak;
    ``held_bytes_per_frame`` what the read phase leaves held for the writing (the log's arrays). The reader's
    fixed buffers (1 MiB blocks; about 10 MB at its peak) stay out of the write phase's figure. Allocation
    counts, not the clock: the same on a busy machine."""
    import tracemalloc

    import hil.analysis.export as export
    from hil.run.lockstep import run_lockstep
    from hil.scenarios import scenario

    sc = scenario("tracking-1ch")
    out: dict[str, Any] = {"durations_s": list(durations)}
    phases: dict[str, int] = {}

    def mark(name: str) -> None:  # the read phase ends: its peak, then the write phase from what is held now
        if not tracemalloc.is_tracing():
            return
        held, peak = tracemalloc.get_traced_memory()
        phases[name] = peak - phases["start"]
        phases["held"] = held
        tracemalloc.reset_peak()

    original = export._phase
    export._phase = mark  # type: ignore[assignment]
    try:
        with tempfile.TemporaryDirectory(prefix="hil-bench-export-") as d:
            logs = []
            for k, dur in enumerate(durations):
                run = Path(d) / f"run{k}"
                res = run_lockstep(sc, "smc-lpd", run, table=table, duration=dur)
                logs.append((run / "candump.log", int(res["recorder"]["frames"])))
            out["frames"] = n = [f for _, f in logs]
            reads: list[int] = []
            held: list[int] = []  # what the read phase leaves for the writing: the log's arrays
            for fmt in formats:
                export.export_log(logs[0][0], Path(d) / f"out.{fmt}", fmt)  # imports (asammdf), caches: not counted
                writes = []
                for log, _ in logs:
                    tracemalloc.start()
                    try:
                        phases["start"] = tracemalloc.get_traced_memory()[0]
                        export.export_log(log, Path(d) / f"out.{fmt}", fmt)
                        writes.append(tracemalloc.get_traced_memory()[1] - phases["held"])
                        if len(reads) < len(logs):
                            reads.append(phases["read"])
                            held.append(phases["held"] - phases["start"])
                    finally:
                        tracemalloc.stop()
                out[fmt] = {"write_peak_bytes": writes, "bytes_per_frame": (writes[1] - writes[0]) / (n[1] - n[0])}
            out["read_peak_bytes"] = reads
            out["read_bytes_per_frame"] = (reads[1] - reads[0]) / (n[1] - n[0])
            out["held_after_read_bytes"] = held
            out["held_bytes_per_frame"] = (held[1] - held[0]) / (n[1] - n[0])
    finally:
        export._phase = original  # type: ignore[assignment]
    return out


def _message_us(n: int = 20000) -> float:
    import timeit

    import can

    data = bytes(8)
    best = min(timeit.repeat(lambda: can.Message(timestamp=0.0, arbitration_id=0x100, data=data,
                                                 is_extended_id=False, check=False), number=n, repeat=3))
    return best / n * 1e6


def vector_throughput(sizes: tuple[int, ...], valve_steps: float, seed: int = 0) -> dict[str, Any]:
    """Valve steps per second of plant.vector for each N (toleranced valves and temperatures, as in the
    campaign; one valve step = one valve advanced one 1 ms tick with the plant's default substeps)."""
    from hil.analysis.campaign import draw_valves
    from hil.scenarios import tracking_master
    from plant.vector import VectorChannels

    master = tracking_master()
    by_n: dict[int, float] = {}
    for n in sizes:
        valves, temps = draw_valves(n, seed)
        ch = VectorChannels(valves, temperature_C=temps)
        volt = ch.driver_voltage(np.full(n, 0.16))
        ticks = max(20, int(valve_steps / n))
        pm = [master.value(k * 1e-3) for k in range(ticks + 1)]
        for k in range(10):  # warm
            ch.step(pm[k], pm[k + 1], volt)
        best = 0.0
        for _ in range(3):
            t0 = time.perf_counter()
            for k in range(ticks):
                ch.step(pm[k], pm[k + 1], volt)
            best = max(best, n * ticks / (time.perf_counter() - t0))
        by_n[n] = best
    n_best = max(by_n, key=lambda k: by_n[k])
    return {"best": by_n[n_best], "best_n": n_best, "by_n": by_n, "substeps": PlantConfig().substeps}


def vector_matches_scalar(n: int = 8, ticks: int = 400, seed: int = 3) -> dict[str, Any]:
    """plant.vector against n scalar plants on the same toleranced valves, temperatures and commands."""
    from hil.analysis.campaign import draw_valves
    from hil.scenarios import tracking_master
    from plant.vector import VectorChannels

    valves, temps = draw_valves(n, seed)
    master = tracking_master()
    rng = np.random.default_rng(seed)
    vec = VectorChannels(valves, temperature_C=temps)
    plants = [Plant(PlantConfig(valves=(v,), temperature_C=float(t)), master) for v, t in zip(valves, temps)]
    cur = np.zeros(n)
    worst_pw = worst_x = 0.0
    for k in range(ticks):
        if k % 10 == 0:
            cur = rng.uniform(0.0, 0.3, n)
            for p, c in zip(plants, cur):
                p.apply([ValveCommand.current_mode(float(c))])
        vec.step(master.value(k * 1e-3), master.value((k + 1) * 1e-3), vec.driver_voltage(cur))
        for p in plants:
            p.step()
        pw = np.array([p.states[0].pw for p in plants])
        x = np.array([p.states[0].x for p in plants])
        worst_pw = max(worst_pw, float(np.max(np.abs(vec.pw - pw))))
        worst_x = max(worst_x, float(np.max(np.abs(vec.x - x))))
    # the tolerances of tests/test_vector.py
    return {"matches": worst_pw < 1e-3 and worst_x < 1e-10, "max_abs_pw_Pa": worst_pw, "max_abs_x_m": worst_x,
            "valves": n, "ticks": ticks}


def machine() -> dict[str, Any]:
    cpu = ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    osname = platform.platform()
    try:
        info = dict(
            line.split("=", 1) for line in Path("/etc/os-release").read_text().splitlines() if "=" in line
        )
        osname = info.get("PRETTY_NAME", osname).strip('"')
    except OSError:
        pass
    import can

    return {"cpu": cpu, "cpus": os.cpu_count(), "os": osname, "kernel": platform.release(),
            "load_average_1_5_15": [round(x, 2) for x in os.getloadavg()],
            "python": platform.python_version(), "numpy": np.__version__, "python_can": can.__version__,
            "euid_root": hasattr(os, "geteuid") and os.geteuid() == 0}


# ------------------------------------------------------------------------------------------- measure


def measure(mode: str = "full", progress: Callable[[str], None] | None = None,
            breakdown: bool = False) -> dict[str, Any]:
    """Every figure of ``hil bench``; flat keys first, details under ``details``."""
    from hil.analysis.buslatency import measure_latency
    from hil.analysis.machine import MachineWatch
    from hil.analysis.rtloop import RtChild
    from hil.nodes.base import make_table
    from hil.wire.busload import bus_load
    from hil.wire.codec import benchmark as codec_benchmark
    from hil.wire.codec import load_database

    m = MODES[mode]
    say = progress or (lambda _s: None)
    t_start = time.perf_counter()
    res: dict[str, Any] = {"mode": mode}
    details: dict[str, Any] = {"machine": machine()}
    watch = MachineWatch()

    say("plant, ECU, codec")
    import plant.kernel

    res["plant_kernel_compiled"] = plant.kernel.COMPILED  # the figures below depend on it (setup.py)
    res["plant_tick_us"] = plant_tick_us(m.ticks)
    res["ecu_step_us"] = ecu_step_us(m.ticks)
    table = make_table()
    res["ecu_node_step_us"] = ecu_node_step_us(table, 30 if mode == "smoke" else 300)
    cb = codec_benchmark(n=m.codec_n, repeat=3 if mode == "smoke" else 5)
    res["codec_encode_us"] = cb["encode_us"]
    res["codec_decode_us"] = cb["decode_us"]
    details["codec"] = cb

    say("lockstep")
    for ch in ("1ch", "4ch"):
        ls = lockstep_x_realtime(f"tracking-{ch}", table, m.lockstep_s, m.lockstep_runs)
        res[f"lockstep_x_realtime_{ch}"] = ls["x_realtime"]
        details[f"lockstep_{ch}"] = ls
    if breakdown:
        say("lockstep breakdown")
        details["lockstep_breakdown_1ch"] = lockstep_breakdown(table, duration=m.lockstep_s or 6.0)

    say("vectorised plant")
    vt = vector_throughput(m.vector_sizes, m.vector_valve_steps)
    res["vector_valve_steps_per_s"] = vt["best"]
    res["vector_best_n"] = vt["best_n"]
    details["vector"] = vt
    vm = vector_matches_scalar(ticks=50 if mode == "smoke" else 400)
    res["vector_matches_scalar"] = vm["matches"]
    details["vector_vs_scalar"] = vm

    res["bus_load_500k"] = bus_load(load_database(), 500_000, 4)["total"]

    say("export memory")
    spans = {"smoke": (0.1, 0.3), "quick": (10.0, 40.0)}.get(mode, (20.0, 120.0))  # simulated s of the two logs
    em = export_memory(table, spans)
    res["export_read_bytes_per_frame"] = em["read_bytes_per_frame"]
    for fmt in ("csv", "blf", "mf4"):
        res[f"export_{fmt}_bytes_per_frame"] = em[fmt]["bytes_per_frame"]
    details["export_memory"] = em

    # one after the other, each alone on the machine as far as this program goes
    say(f"real-time loop, {m.rt_s:g} s with SCHED_FIFO where permitted")
    rt = RtChild(m.rt_s).result()
    say(f"real-time loop, {m.rt_s:g} s without (HIL_NO_FIFO=1)")
    rt_nf = RtChild(m.rt_s, no_fifo=True).result()
    e2e = _e2e(m, table, say)
    for prefix, r in (("rt", rt), ("rt_nofifo", rt_nf)):
        res[f"{prefix}_p99_lateness_us"] = r["p99_lateness_us"]
        res[f"{prefix}_max_lateness_us"] = r["max_lateness_us"]
        res[f"{prefix}_miss_ratio"] = r["miss_ratio"]
        res[f"{prefix}_sched_fifo"] = r["sched_fifo"]
        res[f"{prefix}_others_cpu_share"] = r["machine"]["others_cpu_share"]
        res[f"{prefix}_other_realtime_processes"] = len(r["machine"]["other_realtime_processes"])
    res["rt_duration_s"] = m.rt_s
    details["rt"] = rt
    details["rt_nofifo"] = rt_nf

    if m.bus_s is None:
        res["bus_oneway_p50_us"] = res["bus_oneway_p99_us"] = None
    else:
        say(f"local bus one-way latency, {m.bus_s:g} s")
        bl = measure_latency(1000.0, m.bus_s)
        res["bus_oneway_p50_us"] = bl["p50_us"]
        res["bus_oneway_p99_us"] = bl["p99_us"]
        details["bus_oneway"] = bl

    res["e2e_latency_p50_ms"] = e2e["total_ms"]["p50"]
    res["e2e_latency_p99_ms"] = e2e["total_ms"]["p99"]
    res["e2e_latency_max_ms"] = e2e["total_ms"]["max"]
    res["e2e_commands"] = e2e["commands"]
    # what spoilt the run, if anything: a plant that missed ticks moves commands a tick later, whatever the code
    res["e2e_commands_lost"] = e2e["commands_lost"]
    res["e2e_plant_missed_deadlines"] = e2e["plant_overruns"]
    res["e2e_sched_fifo"] = e2e["sched_fifo"]
    res["e2e_duration_s"] = m.e2e_s
    res["e2e_others_cpu_share"] = e2e["machine"]["others_cpu_share"]
    res["e2e_other_realtime_processes"] = len(e2e["machine"]["other_realtime_processes"])
    details["e2e"] = e2e

    res["bench_wall_s"] = time.perf_counter() - t_start
    overall = watch.summary()
    res["bench_others_cpu_share"] = overall["others_cpu_share"]
    details["others_during_bench"] = overall
    res["details"] = details
    return res


def _e2e(m: Mode, table: Any, say: Callable[[str], None]) -> dict[str, Any]:
    from hil.analysis.latency import e2e_latency

    say(f"end-to-end latency, {m.e2e_s:g} s over the local bus")
    return e2e_latency(m.e2e_s, table=table)


# ------------------------------------------------------------------------------------------------- CLI


