"""`hil campaign`: Monte Carlo tolerance campaign on the vectorised plant.

Valves are drawn from manufacturing tolerances around valve 1 (Table 1) and ambient temperatures from the
paper's range; every valve runs the tracking scenario on its own channel under each controller, and the
distribution of the tracking RMSE is written as JSON and drawn as histograms.

Tolerances (normal, sigma as given, clipped at 3 sigma), chosen as typical of a ground-ball seat valve:
sphere diameter sigma 5 um (ball grade G10 allows 0.25 um of sphericity, the larger part is the seat
diameter that the ball meets), spring stiffness sigma 3 %, Ki sigma 3 % (coil turns and magnetic gap),
cone half angle sigma 0.3 deg; ambient temperature uniform in -3..+24 degC (Figs 12 and 16).
"""

from __future__ import annotations

import functools
import json
import math
import os
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from ecu import ECU_PERIOD, Measurement, make_controller
from ecu.vector import vector_law
from hil.errors import ConfigError
from hil.scenarios import scenario
from hil.sim.experiments import calibrate
from hil.sim.kernel import Schedule, simulate
from plant.params import VALVE1, PlantConfig, SensorParams, ValveParams
from plant.sensors import PressureSensor
from plant.vector import VectorChannels, VectorPlant

MPA = 1.0e6
TICK = PlantConfig.tick  #: the vectorised plant's tick [s] (VectorChannels' default)
ECU_EVERY = round(ECU_PERIOD / TICK)  #: plant ticks per ECU period
MIN_SAMPLES = 10
"""Fewest tracking samples (one per ECU period after the first) an RMSE is computed from; fewer is refused."""
MIN_DURATION = (MIN_SAMPLES * ECU_EVERY + 1) * TICK  #: the shortest --duration that gives MIN_SAMPLES [s]
CHUNK = 4096  #: valves per task (a multiple of BLOCK); the results do not depend on it
MAX_VALVES = 10_000_000
"""Most valves of one campaign: the per-valve results are 8 bytes x controllers each (rmse.npy, and in memory for
a Python caller), about 2 hours per controller here at 5e6 valve-steps/s; more is several campaigns."""
MAX_CAMPAIGN_DURATION_S = 600.0  #: longest simulated time per valve


def samples(duration: float, tick: float = TICK) -> int:
    """How many tracking samples :func:`simulate_valves` takes in ``duration`` seconds."""
    return max(0, (int(round(duration / tick)) - 1) // ECU_EVERY)


def effective_jobs(jobs: int | None, controllers: list[str] | None = None) -> tuple[int, str | None]:
    """(worker processes of the embedded cluster, a note when ``jobs`` was capped): at most one per CPU.

    ``jobs`` below 1 is a :class:`ConfigError`; more than the CPUs is capped at ``os.cpu_count()`` with a
    note (starting thousands of workers only thrashes the machine). ``controllers`` is not used any more
    (the work is cut by valves too, so every worker has work).
    """
    cpus = os.cpu_count() or 1
    note = None
    if jobs is None:
        jobs = cpus
    elif isinstance(jobs, bool) or not isinstance(jobs, int) or jobs < 1:
        raise ConfigError(f"--jobs must be at least 1, got {jobs}")
    elif jobs > cpus:
        note = f"--jobs {jobs} is more than the {cpus} CPU(s) here; using {cpus}"
        jobs = cpus
    return max(1, jobs), note


@dataclass(frozen=True)
class Tolerances:
    sphere_sigma_m: float = 5.0e-6
    spring_sigma_frac: float = 0.03
    ki_sigma_frac: float = 0.03
    half_angle_sigma_deg: float = 0.3
    temp_range_C: tuple[float, float] = (-3.0, 24.0)


def draw_valves(n: int, seed: int, tol: Tolerances = Tolerances()) -> tuple[list[ValveParams], np.ndarray]:
    """``n`` valves and ambient temperatures from one stream of ``seed`` (used by ``hil faults --false-alarms``
    and the benchmarks; the campaign draws by blocks, :func:`draw_block`)."""
    return _draw(np.random.default_rng(seed), n, tol)


def _draw(rng: np.random.Generator, n: int, tol: Tolerances) -> tuple[list[ValveParams], np.ndarray]:
    def z() -> np.ndarray:
        return np.clip(rng.standard_normal(n), -3.0, 3.0)

    dv = VALVE1.dv + tol.sphere_sigma_m * z()
    ks = VALVE1.Ks * (1.0 + tol.spring_sigma_frac * z())
    ki = VALVE1.Ki * (1.0 + tol.ki_sigma_frac * z())
    ang = VALVE1.half_angle_deg + tol.half_angle_sigma_deg * z()
    temps = rng.uniform(*tol.temp_range_C, n)
    valves = [replace(VALVE1, dv=float(a), Ks=float(b), Ki=float(c), half_angle_deg=float(d))
              for a, b, c, d in zip(dv, ks, ki, ang)]
    return valves, temps


BLOCK = 256
"""Valves per draw block. Valve k of a campaign is valve k % BLOCK of block k // BLOCK, drawn from its own
stream of (seed, block), with its sensor offsets and noise from two more streams of (seed, block): a valve's
parameters and results depend on the seed and k alone, not on how many valves are drawn, how they are cut
into chunks or which worker runs them."""


def _streams(seed: int, block: int) -> tuple[np.random.Generator, np.random.Generator, np.random.Generator]:
    """The block's three streams: valve parameters, sensor offsets, sensor noise."""
    return tuple(np.random.default_rng([seed, block, k]) for k in range(3))  # type: ignore[return-value]


def draw_block(seed: int, block: int, tol: Tolerances = Tolerances()) -> tuple[list[ValveParams], np.ndarray]:
    """The BLOCK valves and ambient temperatures of draw block ``block``."""
    return _draw(_streams(seed, block)[0], BLOCK, tol)


def simulate_valves(valves: list[ValveParams], temps: np.ndarray, controller: str, duration: float,
                    offsets: np.ndarray, noise: Callable[[], np.ndarray], progress: Any = None) -> np.ndarray:
    """Tracking RMSE [Pa] of each valve under one controller (at the ECU rate, as in Table 2).

    Timing as in a lockstep run: the ECU steps every 10th tick on the measurements taken at the end of the
    tick before, and its command drives the coils from that tick on (PWM mode at tick resolution). The
    sensors (fixed ``offsets`` (2, n) of master and wheel sensor, white ``noise()`` (2, n) per reading,
    quantisation, as in plant.model) are read only at the ticks the ECU uses. The law runs over arrays
    (:mod:`ecu.vector`) where it has a vector form, else per valve. ``progress`` is called with the number of
    ticks done since the last call.
    """
    sc = scenario("tracking")
    n = len(valves)
    ch = VectorChannels(valves, temperature_C=temps)
    sp = SensorParams()
    kw: dict[str, Any] = {}
    if controller not in ("smc", "pwm"):
        kw["table"] = campaign_table()
    vec = vector_law(controller, n, **kw)
    ctrls = [] if vec is not None else [make_controller(controller, **kw) for _ in range(n)]
    sched = Schedule.of(ch.tick, ECU_PERIOD)
    every = sched.every
    plant = VectorPlant(ch, sc.master)  # driven as the scalar Plant is: commands latched, the plant's driver
    sensor = PressureSensor.of(sp)
    st: dict[str, Any] = {"pm_meas": np.zeros(n), "pw_meas": np.zeros(n), "err2": np.zeros(n), "count": 0}
    temps_f = [float(t) for t in temps]
    mode = np.zeros(n, dtype=int)
    cur = np.zeros(n)
    duty = np.zeros(n)

    def ecu_step(j: int, t: float) -> None:  # the direct link: every law on the readings of the tick before
        nonlocal mode, cur, duty
        ref = sc.reference.value(t)
        ref_rate = sc.reference.rate(t)
        if j > 0:
            st["err2"] += (st["pw_meas"] - ref) ** 2
            st["count"] += 1
        if vec is not None:
            mode, cur, duty = vec.step(st["pm_meas"], st["pw_meas"], ref, ref_rate)
        else:
            pm_list, pw_list = st["pm_meas"].tolist(), st["pw_meas"].tolist()
            for c_j, c in enumerate(ctrls):
                cmd = c.step(Measurement(pm_list[c_j], pw_list[c_j], ref, temps_f[c_j], ref_rate))
                mode[c_j], cur[c_j], duty[c_j] = cmd.mode, cmd.current, cmd.duty
        plant.apply(mode, cur, duty)
        if progress is not None:
            progress(every)

    def plant_step(k: int, t: float) -> None:
        plant.step()
        if k % every == every - 1:  # what the ECU reads at the next tick: the plant's sensors (plant.sensors)
            q = sensor.read_array(np.stack([np.full(n, plant.pm), ch.pw]), offsets, noise())
            st["pm_meas"], st["pw_meas"] = q[0], q[1]

    simulate(sched, sched.ticks(duration), ecu=ecu_step, plant=plant_step)
    err2, count = st["err2"], st["count"]
    if count < MIN_SAMPLES:  # an RMSE of nothing would read as a perfect 0.0
        raise ConfigError(f"--duration {duration} s gives {count} tracking sample(s) (one per 10 ms ECU period); "
                          f"an RMSE needs at least {MIN_SAMPLES}: give --duration {MIN_DURATION:g} or more")
    return np.sqrt(err2 / count)


@functools.lru_cache(maxsize=1)
def campaign_table() -> Any:
    """The table the table-based laws get: valve 1's calibration sweep (as the paper's rig), once per process."""
    return calibrate(VALVE1, [0.10 + 0.02 * k for k in range(11)])


def run_chunk(first: int, count: int, controller: str, seed: int, duration: float,
              progress: Any = None) -> np.ndarray:
    """Tracking RMSE [Pa] of campaign valves ``first`` .. ``first + count - 1`` under ``controller``.

    ``first`` is a multiple of :data:`BLOCK`. One task of the campaign: it draws its own valves from the seed,
    so that nothing but these numbers travels to a worker, and its result is the same on any worker.
    """
    if first % BLOCK or count < 1:
        raise ConfigError(f"a campaign chunk starts on a block of {BLOCK} valves and has some; got {first}+{count}")
    blocks = range(first // BLOCK, (first + count - 1) // BLOCK + 1)
    valves: list[ValveParams] = []
    temps: list[np.ndarray] = []
    offsets: list[np.ndarray] = []
    noise_rngs: list[np.random.Generator] = []
    sp = SensorParams()
    for b in blocks:
        v_rng, o_rng, n_rng = _streams(seed, b)
        vb, tb = _draw(v_rng, BLOCK, Tolerances())
        valves += vb
        temps.append(tb)
        offsets.append(o_rng.uniform(-sp.offset_max, sp.offset_max, (2, BLOCK)))
        noise_rngs.append(n_rng)
    keep = count

    def noise() -> np.ndarray:  # every block draws its whole width each reading, used or not (see BLOCK)
        return np.concatenate([r.standard_normal((2, BLOCK)) for r in noise_rngs], axis=1)[:, :keep]

    return simulate_valves(valves[:keep], np.concatenate(temps)[:keep], controller, duration,
                           np.concatenate(offsets, axis=1)[:, :keep], noise, progress)


def chunks(n: int, chunk: int) -> list[tuple[int, int]]:
    """(first, count) of each chunk of ``chunk`` valves (a multiple of BLOCK) covering valves 0 .. n-1."""
    return [(first, min(chunk, n - first)) for first in range(0, n, chunk)]


def run_campaign(n: int, controllers: list[str], seed: int = 0, duration: float = 6.0,
                 out: Path | str | None = None, progress: bool = True, jobs: int | None = None,
                 scheduler: str | None = None, chunk: int = CHUNK) -> dict[str, Any]:
    """Draw ``n`` valves, run every controller on all of them, write campaign.json, rmse.npy and campaign.png.

    The work is cut into chunks of ``chunk`` valves per controller and run on Dask distributed
    (:mod:`hil.run.cluster`): an embedded local cluster of ``jobs`` worker processes (default: one per CPU,
    never more than the CPUs), or the existing cluster whose scheduler is at ``scheduler`` (``tcp://HOST:PORT``).
    ``jobs=1`` without a scheduler runs in this process. The results do not depend on any of this. Each
    chunk's RMSE goes into ``rmse.npy`` (one row per controller, in MPa) as it arrives, so memory does not grow
    with ``n``. Every argument and ``out`` are checked before anything is computed: a problem is a one-line
    :class:`ConfigError`.
    """
    from tqdm import tqdm

    from hil.run import cluster

    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
        raise ConfigError(f"--valves must be at least 1, got {n}")
    if n > MAX_VALVES:
        raise ConfigError(f"--valves {n} is beyond the largest campaign this tool runs ({MAX_VALVES}); run several "
                          "with different --seed values")
    if not controllers:
        raise ConfigError("--controllers is empty; give at least one, e.g. --controllers smc-lpd")
    twice = sorted({c for c in controllers if list(controllers).count(c) > 1})
    if twice:  # one row per controller: a second one would share its tasks' keys and leave a row empty
        raise ConfigError(f"--controllers {','.join(controllers)}: {', '.join(twice)} given more than once; name "
                          "each controller once")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or not 0 <= seed < 2**63:
        raise ConfigError(f"--seed {seed} must be a non-negative integer below 2**63")
    if not (math.isfinite(duration) and duration > 0):
        raise ConfigError(f"--duration {duration} must be a positive, finite number of seconds, e.g. --duration 6")
    if duration > MAX_CAMPAIGN_DURATION_S:
        raise ConfigError(f"--duration {duration:g} s per valve is beyond {MAX_CAMPAIGN_DURATION_S:g} s (the "
                          "tracking scenario is 6 s long); give --duration 6")
    if samples(duration) < MIN_SAMPLES:
        raise ConfigError(f"--duration {duration} s gives {samples(duration)} tracking sample(s) (one per 10 ms "
                          f"ECU period); an RMSE needs at least {MIN_SAMPLES}: give --duration {MIN_DURATION:g} "
                          "or more")
    if isinstance(chunk, bool) or not isinstance(chunk, int) or chunk < BLOCK or chunk % BLOCK:
        raise ConfigError(f"--chunk {chunk} must be a multiple of {BLOCK} valves (the draw block), e.g. --chunk 2048")
    workers = 0  # the cluster at --scheduler has its own
    if scheduler is None:
        workers, _ = effective_jobs(jobs, controllers)
    dest: Path | None = None
    if out is not None:
        from hil.files import out_dir

        dest = out_dir(out)
    ticks_per_valve = int(round(duration / TICK))
    results: dict[str, Any] = {"valves": n, "seed": seed, "duration_s": duration, "tolerances": {
        k: v for k, v in Tolerances().__dict__.items()}, "controllers": {}, "chunk_valves": chunk,
        "draw_block_valves": BLOCK}
    with cluster.engine(scheduler, workers) as where, cluster.rmse_store(dest, len(controllers), n) as store:
        t0 = time.perf_counter()
        total = ticks_per_valve * n * len(controllers)
        with tqdm(total=total, desc=f"campaign {n} valves", unit="valve-tick", unit_scale=True,
                  disable=not progress) as bar:
            engine = cluster.run_tasks(run_chunk, where, controllers, chunks(n, chunk), seed, duration,
                                       lambda row, first, pa: store.put(row, first, pa / MPA), bar.update,
                                       ticks_per_valve=ticks_per_valve)
        results["elapsed_s"] = time.perf_counter() - t0
        rows = store.rows  # MPa; one row at a time is read into memory for its statistics
        for j, c in enumerate(controllers):
            r = np.array(rows[j])
            results["controllers"][c] = {
                "rmse_MPa_mean": float(r.mean()), "rmse_MPa_median": float(np.median(r)),
                "rmse_MPa_p95": float(np.percentile(r, 95)), "rmse_MPa_max": float(r.max()),
            }
            del r
        results.update(engine)
        results["jobs"] = engine["workers"]
        results["valve_steps_per_s"] = total / results["elapsed_s"] if results["elapsed_s"] > 0 else None
        results["per_valve"] = {"file": "rmse.npy", "rows": list(controllers), "unit": "MPa"}
        if dest is not None:
            try:
                store.flush()
                tmp = dest / ".campaign.json.tmp"
                tmp.write_text(json.dumps(results, indent=1) + "\n")
                os.replace(tmp, dest / "campaign.json")
                _plot({c: rows[j] for j, c in enumerate(controllers)}, dest / "campaign.png", n)
            except OSError as err:
                raise ConfigError(f"--out {dest}: cannot write the results ({err.strerror or err})") from err
        if dest is None:  # a Python caller without a folder gets the per-valve values (in memory anyway)
            results["rmse_MPa"] = {c: np.asarray(rows[j]) for j, c in enumerate(controllers)}
    return results


def _plot(rmse: dict[str, np.ndarray], path: Path, n: int) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.5))
    lo = min(float(np.min(r)) for r in rmse.values()) * 1e3  # row by row: no copy of every row at once
    hi = max(float(np.max(r)) for r in rmse.values()) * 1e3
    bins = np.logspace(np.log10(max(lo, 1e-1)), np.log10(hi * 1.05), 40)
    for c, r in rmse.items():
        ax.hist(r * 1e3, bins=list(bins), histtype="step", lw=1.5, label=f"{c} (median {np.median(r) * 1e3:.1f} kPa)")
    ax.set_xscale("log")
    ax.set_xlabel("tracking RMSE [kPa]")
    ax.set_ylabel("valves")
    ax.set_title(f"Tolerance campaign: {n} valves, tracking scenario")
    ax.legend(fontsize=8)
    ax.grid(True, alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


