"""Where `hil campaign` runs its chunks: Dask distributed (an embedded LocalCluster or an existing cluster),
or this process; and the file its results stream into.

The embedded cluster binds every socket to 127.0.0.1 and has no dashboard: nothing listens beyond loopback.
An existing cluster is the user's: ``--scheduler tcp://HOST:PORT``; its workers must be able to import this
package (install it in their environment). Tasks carry only numbers (first valve, count, controller, seed,
duration); each draws its own valves (hil.analysis.campaign.run_chunk), so the results are the same on any
cluster, and results come back as they finish and go to disk at once.
"""

from __future__ import annotations

import contextlib
import logging
import os
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np

from hil.errors import ConfigError, HilError

__all__ = ["RmseStore", "client", "rmse_store", "run_tasks"]

OUTPUTS = ("campaign.json", "rmse.npy", "campaign.png")  #: what a campaign writes into its folder


class RmseStore:
    """One row per controller, one column per valve: the tracking RMSE [MPa]."""

    def __init__(self, rows: np.ndarray) -> None:
        self.rows = rows
        self.filled = 0  #: how many values arrived

    def put(self, row: int, first: int, values: np.ndarray) -> None:
        self.rows[row, first:first + len(values)] = values
        self.filled += len(values)

    def flush(self) -> None:
        flush = getattr(self.rows, "flush", None)
        if flush is not None:
            flush()


@contextlib.contextmanager
def rmse_store(dest: Path | None, rows: int, n: int) -> Iterator[RmseStore]:
    """A store backed by ``dest/rmse.npy`` (written as a temporary file and renamed once every value is in),
    or by memory when there is no ``dest``. A previous campaign's files in ``dest`` are removed first, so the
    folder never holds a mix of two runs."""
    if dest is None:
        yield RmseStore(np.full((rows, n), np.nan))
        return
    for name in OUTPUTS:
        (dest / name).unlink(missing_ok=True)
    tmp = dest / ".rmse.npy.tmp"
    try:
        mm = np.lib.format.open_memmap(tmp, mode="w+", dtype=np.float64, shape=(rows, n))
    except OSError as err:
        raise ConfigError(f"--out {dest}: cannot write rmse.npy ({err.strerror or err}); choose another") from err
    mm[:] = np.nan
    store = RmseStore(mm)
    ok = False
    try:
        yield store
        ok = store.filled == rows * n
    finally:
        store.flush()
        del mm
        if ok:
            os.replace(tmp, dest / "rmse.npy")
        else:
            tmp.unlink(missing_ok=True)


Put = Callable[[int, int, np.ndarray], None]


def run_tasks(task: Callable[..., np.ndarray], controllers: list[str], chunks: list[tuple[int, int]], seed: int,
              duration: float, put: Put, progress: Callable[[int], Any], *, jobs: int, scheduler: str | None,
              ticks_per_valve: int) -> dict[str, Any]:
    """Run ``task(first, count, controller, seed, duration[, progress])`` (hil.analysis.campaign.run_chunk) for
    every (controller, chunk), hand each result to ``put(row, first, rmse)`` as it arrives, and say where it
    ran: {"engine": "dask" | "in-process", "workers": N, "scheduler": ...}."""
    run_chunk = task
    if scheduler is None and jobs <= 1:
        for row, c in enumerate(controllers):
            for first, count in chunks:
                put(row, first, run_chunk(first, count, c, seed, duration,
                                          lambda ticks, k=count: progress(ticks * k)))
        return {"engine": "in-process", "workers": 1, "scheduler": None}
    with client(scheduler, jobs) as (dask_client, where):
        workers = len(dask_client.scheduler_info().get("workers", {}))
        if workers < 1:
            raise ConfigError(f"the Dask cluster at {where} has no workers; start some with "
                              f"`dask worker {where}`")
        from dask.distributed import as_completed

        meta: dict[str, tuple[int, int, int]] = {}
        futures = []
        for row, c in enumerate(controllers):
            for first, count in chunks:
                key = f"hil-campaign-{c}-{first}-{count}-{seed}-{os.getpid()}"
                futures.append(dask_client.submit(run_chunk, first, count, c, seed, duration, key=key, pure=False))
                meta[key] = (row, first, count)
        try:
            for fut in as_completed(futures):
                row, first, count = meta[fut.key]
                try:
                    values = fut.result()
                except HilError:
                    raise
                except ModuleNotFoundError as err:
                    raise ConfigError(f"a worker of the Dask cluster at {where} cannot import this package "
                                      f"({err}); install brake-hil in the workers' environment") from err
                except Exception as err:  # noqa: BLE001 - a task's failure on the cluster, said in one line
                    raise ConfigError(f"a campaign task failed on the Dask cluster at {where}: "
                                      f"{type(err).__name__}: {err}") from err
                put(row, first, np.asarray(values, dtype=np.float64))
                progress(count * ticks_per_valve)
                fut.release()
        finally:
            dask_client.cancel(futures)
    return {"engine": "dask", "workers": workers, "scheduler": where}


@contextlib.contextmanager
def client(scheduler: str | None, jobs: int) -> Iterator[tuple[Any, str]]:
    """A Dask client and where it points: the cluster at ``scheduler``, or an embedded LocalCluster of ``jobs``
    worker processes (one thread each) with every socket on 127.0.0.1 and no dashboard."""
    try:
        from dask.distributed import Client, LocalCluster
    except ImportError as err:  # a dependency of the package; only a broken install lacks it
        raise ConfigError(f"dask[distributed] is not installed ({err}); pip install 'dask[distributed]'") from err
    if scheduler is not None:
        if not scheduler.startswith(("tcp://", "tls://", "inproc://", "ucx://")) or ":" not in scheduler[6:]:
            raise ConfigError(f"--scheduler {scheduler!r}: give the scheduler's address, e.g. "
                              "--scheduler tcp://127.0.0.1:8786 (what `dask scheduler` prints)")
        try:
            c = Client(scheduler, timeout="5s")
        except (OSError, TimeoutError) as err:
            raise ConfigError(f"--scheduler {scheduler}: cannot reach it ({err}); is `dask scheduler` running "
                              "there?") from err
        try:
            yield c, scheduler
        finally:
            c.close()
        return
    cluster = LocalCluster(n_workers=jobs, threads_per_worker=1, processes=True, host="127.0.0.1",
                           dashboard_address=None, silence_logs=logging.ERROR)
    try:
        c = Client(cluster)
        try:
            yield c, f"embedded LocalCluster ({cluster.scheduler_address})"
        finally:
            c.close()
    finally:
        cluster.close()
