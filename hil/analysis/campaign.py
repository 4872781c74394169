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

import json
import math
import os
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from ecu import ECU_PERIOD, Measurement, make_controller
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


def samples(duration: float, tick: float = TICK) -> int:
    """How many tracking samples :func:`run_controller` takes in ``duration`` seconds."""
    return max(0, (int(round(duration / tick)) - 1) // ECU_EVERY)


def effective_jobs(jobs: int | None, controllers: list[str]) -> tuple[int, str | None]:
    """(processes to use, a note when ``jobs`` was capped): at most one per CPU and one per controller.

    ``jobs`` below 1 is a :class:`ConfigError`; more than the CPUs is capped at ``os.cpu_count()`` with a
    note (forking thousands of workers only thrashes the machine), more than the controllers silently.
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
    return max(1, min(jobs, len(controllers))), note


@dataclass(frozen=True)
class Tolerances:
    sphere_sigma_m: float = 5.0e-6
    spring_sigma_frac: float = 0.03
    ki_sigma_frac: float = 0.03
    half_angle_sigma_deg: float = 0.3
    temp_range_C: tuple[float, float] = (-3.0, 24.0)


def draw_valves(n: int, seed: int, tol: Tolerances = Tolerances()) -> tuple[list[ValveParams], np.ndarray]:
    rng = np.random.default_rng(seed)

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


def run_controller(valves: list[ValveParams], temps: np.ndarray, controller: str, seed: int,
                   duration: float, progress: Any = None) -> np.ndarray:
    """Tracking RMSE [Pa] of each valve under one controller (at the ECU rate, as in Table 2).

    Timing as in a lockstep run: the ECU steps every 10th tick on the measurements taken at the end of the
    tick before, and its command drives the coils from that tick on (PWM mode at tick resolution). The
    sensors (fixed offset, white noise, quantisation, as in plant.model) are read only at the ticks the ECU
    uses. ``progress`` is called with the number of ticks done since the last call.
    """
    sc = scenario("tracking")
    n = len(valves)
    ch = VectorChannels(valves, temperature_C=temps)
    sp = SensorParams()
    rng = np.random.default_rng(seed + 1)
    offsets = rng.uniform(-sp.offset_max, sp.offset_max, (2, n))
    kw: dict[str, Any] = {}
    if controller not in ("smc", "pwm"):
        kw["table"] = calibrate(VALVE1, [0.10 + 0.02 * k for k in range(11)])
    ctrls = [make_controller(controller, **kw) for _ in range(n)]
    sched = Schedule.of(ch.tick, ECU_PERIOD)
    every = sched.every
    plant = VectorPlant(ch, sc.master)  # driven as the scalar Plant is: commands latched, the plant's driver
    sensor = PressureSensor.of(sp)
    st: dict[str, Any] = {"pm_meas": [0.0] * n, "pw_meas": np.zeros(n), "err2": np.zeros(n), "count": 0}
    temps_f = [float(t) for t in temps]
    mode = np.zeros(n, dtype=int)
    cur = np.zeros(n)
    duty = np.zeros(n)

    def ecu_step(j: int, t: float) -> None:  # the direct link: every law on the readings of the tick before
        ref = sc.reference.value(t)
        ref_rate = sc.reference.rate(t)
        if j > 0:
            st["err2"] += (st["pw_meas"] - ref) ** 2
            st["count"] += 1
        pm_meas, pw_list = st["pm_meas"], st["pw_meas"].tolist()
        for c_j, c in enumerate(ctrls):
            cmd = c.step(Measurement(pm_meas[c_j], pw_list[c_j], ref, temps_f[c_j], ref_rate))
            mode[c_j], cur[c_j], duty[c_j] = cmd.mode, cmd.current, cmd.duty
        plant.apply(mode, cur, duty)
        if progress is not None:
            progress(every)

    def plant_step(k: int, t: float) -> None:
        plant.step()
        if k % every == every - 1:  # what the ECU reads at the next tick: the plant's sensors (plant.sensors)
            noise = rng.standard_normal((2, n))
            q = sensor.read_array(np.stack([np.full(n, plant.pm), ch.pw]), offsets, noise)
            st["pm_meas"], st["pw_meas"] = q[0].tolist(), q[1]

    simulate(sched, sched.ticks(duration), ecu=ecu_step, plant=plant_step)
    err2, count = st["err2"], st["count"]
    if count < MIN_SAMPLES:  # an RMSE of nothing would read as a perfect 0.0
        raise ConfigError(f"--duration {duration} s gives {count} tracking sample(s) (one per 10 ms ECU period); "
                          f"an RMSE needs at least {MIN_SAMPLES}: give --duration {MIN_DURATION:g} or more")
    return np.sqrt(err2 / count)


_shared_progress: Any = None


def _init_worker(counter: Any) -> None:
    global _shared_progress
    _shared_progress = counter


def _bump(ticks: int) -> None:
    with _shared_progress.get_lock():
        _shared_progress.value += ticks


def _controller_job(job: tuple[list[ValveParams], np.ndarray, str, int, float]) -> np.ndarray:
    valves, temps, controller, seed, duration = job
    return run_controller(valves, temps, controller, seed, duration, _bump)


def _run_all(valves: list[ValveParams], temps: np.ndarray, controllers: list[str], seed: int,
             duration: float, jobs: int, bar: Any) -> dict[str, np.ndarray]:
    """Every controller's RMSE array; the controllers run in ``jobs`` processes (fork) when ``jobs`` > 1."""
    if jobs <= 1 or len(controllers) <= 1:
        out = {}
        for c in controllers:
            bar.set_postfix_str(c)
            out[c] = run_controller(valves, temps, c, seed, duration, bar.update)
        return out
    import concurrent.futures
    import multiprocessing

    ctx = multiprocessing.get_context("fork")  # the valves and the imports are inherited, not pickled
    counter = ctx.Value("q", 0)
    with concurrent.futures.ProcessPoolExecutor(jobs, mp_context=ctx, initializer=_init_worker,
                                                initargs=(counter,)) as pool:
        futures = {c: pool.submit(_controller_job, (valves, temps, c, seed, duration)) for c in controllers}
        pending = set(futures.values())
        while pending:
            _, pending = concurrent.futures.wait(pending, timeout=0.2)
            bar.n = counter.value
            bar.refresh()
        return {c: f.result() for c, f in futures.items()}


def run_campaign(n: int, controllers: list[str], seed: int = 0, duration: float = 6.0,
                 out: Path | str | None = None, progress: bool = True, jobs: int | None = None) -> dict[str, Any]:
    """Draw ``n`` valves, run every controller on all of them, write campaign.json and campaign.png to ``out``.

    ``jobs``: processes for the controllers (default: one per CPU, at most one per controller, never more
    than the CPUs); the results do not depend on it. Every argument and ``out`` (created and proven
    writable) are checked before anything is computed: a problem is a one-line :class:`ConfigError`.
    """
    from tqdm import tqdm

    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
        raise ConfigError(f"--valves must be at least 1, got {n}")
    if not controllers:
        raise ConfigError("--controllers is empty; give at least one, e.g. --controllers smc-lpd")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or not 0 <= seed < 2**63:
        raise ConfigError(f"--seed {seed} must be a non-negative integer below 2**63")
    if not (math.isfinite(duration) and duration > 0):
        raise ConfigError(f"--duration {duration} must be a positive, finite number of seconds, e.g. --duration 6")
    if samples(duration) < MIN_SAMPLES:
        raise ConfigError(f"--duration {duration} s gives {samples(duration)} tracking sample(s) (one per 10 ms "
                          f"ECU period); an RMSE needs at least {MIN_SAMPLES}: give --duration {MIN_DURATION:g} "
                          "or more")
    jobs, _ = effective_jobs(jobs, controllers)
    dest: Path | None = None
    if out is not None:
        from hil.files import out_dir

        dest = out_dir(out)
    valves, temps = draw_valves(n, seed)
    results: dict[str, Any] = {"valves": n, "seed": seed, "duration_s": duration, "tolerances": {
        k: v for k, v in Tolerances().__dict__.items()}, "controllers": {}}
    ticks = int(round(duration / TICK)) * len(controllers)
    t0 = time.perf_counter()
    with tqdm(total=ticks, desc=f"campaign {n} valves", unit="tick", disable=not progress) as bar:
        rmse = {c: r / MPA for c, r in _run_all(valves, temps, controllers, seed, duration, jobs, bar).items()}
    for c, r in rmse.items():
        results["controllers"][c] = {
            "rmse_MPa_mean": float(r.mean()), "rmse_MPa_median": float(np.median(r)),
            "rmse_MPa_p95": float(np.percentile(r, 95)), "rmse_MPa_max": float(r.max()),
            "rmse_MPa": [float(v) for v in r],
        }
    results["elapsed_s"] = time.perf_counter() - t0
    results["jobs"] = jobs
    if dest is not None:
        try:
            (dest / "campaign.json").write_text(json.dumps(results, indent=1) + "\n")
            _plot(rmse, dest / "campaign.png", n)
        except OSError as err:
            raise ConfigError(f"--out {dest}: cannot write the results ({err.strerror or err})") from err
    return results


def _plot(rmse: dict[str, np.ndarray], path: Path, n: int) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.5))
    allv = np.concatenate(list(rmse.values())) * 1e3
    bins = np.logspace(np.log10(max(allv.min(), 1e-1)), np.log10(allv.max() * 1.05), 40)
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


