"""False alarms of the ECU's model-based sensor monitors (:mod:`ecu.monitor`) on healthy rigs.

A monitor that fires on a healthy valve de-energises a healthy brake. :func:`sweep` runs scenarios through the
CAN nodes in lockstep (:func:`hil.run.lockstep.can_tracking`: in memory, the plant and the ECU node as in every
run) over seeds, DBC variants and control laws, and :func:`tolerance_sweep` runs the tracking scenario on
valves and ambient temperatures drawn as `hil campaign` draws them (:func:`hil.analysis.campaign.draw_valves`),
three valves per run. Each returns every run with the SENSOR_FAULT events its ECU raised: the goal is none.
"""

from __future__ import annotations

import os
from concurrent.futures import ProcessPoolExecutor
from typing import Any

__all__ = ["sweep", "tolerance_sweep"]


def _one(job: tuple[Any, ...]) -> dict[str, Any]:
    from hil.run.lockstep import can_tracking
    from hil.scenarios import scenario

    name, seed, dbc, law, valves, temperature = job
    sc = scenario(name).with_(seed=seed)
    if temperature is not None:
        sc = sc.with_(temperature_C=float(temperature))
    r = can_tracking(sc, law, dbc=dbc, valves=valves)
    return {"scenario": name, "seed": seed, "dbc": dbc or "default", "controller": law,
            "temperature_C": sc.temperature_C, "sensor_faults": r["sensor_faults"],
            "rmse_MPa_can": round(r["rmse_MPa_can"], 6)}


def _run(jobs: list[tuple[Any, ...]], workers: int | None) -> list[dict[str, Any]]:
    workers = max(1, min(workers or (os.cpu_count() or 1), len(jobs), 8))
    if workers == 1:
        return [_one(j) for j in jobs]
    with ProcessPoolExecutor(workers) as pool:
        return list(pool.map(_one, jobs))


def sweep(scenarios: list[str], seeds: list[int], dbcs: list[str | None], controllers: list[str],
          workers: int | None = None) -> list[dict[str, Any]]:
    """Every combination, one lockstep run each."""
    jobs = [(s, seed, d, c, None, None) for s in scenarios for seed in seeds for d in dbcs for c in controllers]
    return _run(jobs, workers)


def tolerance_sweep(valves: int, seed: int = 0, dbc: str | None = None, controller: str = "smc-lpd",
                    workers: int | None = None) -> list[dict[str, Any]]:
    """The tracking scenario (three channels) on ``valves`` drawn valves, three per run, each run at the
    ambient temperature drawn for its first valve; the sensor seed is the run's index."""
    from hil.analysis.campaign import draw_valves

    drawn, temps = draw_valves(valves, seed)
    jobs: list[tuple[Any, ...]] = []
    for k in range(0, valves - valves % 3, 3):
        jobs.append(("tracking", k // 3, dbc, controller, tuple(drawn[k:k + 3]), float(temps[k])))
    return _run(jobs, workers)
