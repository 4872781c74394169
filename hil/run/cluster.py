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
import re
import signal
import uuid
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np

from hil.errors import ConfigError, HilError

__all__ = ["RmseStore", "client", "engine", "rmse_store", "run_tasks"]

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
    from hil.files import check_removable

    check_removable([dest / name for name in OUTPUTS])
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


NO_WORKERS_S = 10.0
"""A cluster that has had no worker for this long while tasks wait is given up on (it would wait for ever)."""


def _as_completed_while_workers(dask_client: Any, done: Any, where: str) -> Iterator[Any]:
    """The futures of ``done`` (a dask ``as_completed``) as they finish; ConfigError when the cluster has had no
    worker for :data:`NO_WORKERS_S` (every worker died or was stopped) or the scheduler cannot be reached."""
    import time

    last_worker = checked = time.monotonic()
    while not done.is_empty():
        batch = done.next_batch(block=False)
        if batch:
            yield from batch
            continue
        time.sleep(0.05)
        now = time.monotonic()
        if now - checked < 1.0:
            continue
        checked = now
        try:
            workers = len(dask_client.scheduler_info().get("workers", {}))
        except (OSError, TimeoutError) as err:
            raise ConfigError(f"lost the Dask scheduler at {where} ({err}); the campaign's results so far "
                              "are not written") from err
        if workers:
            last_worker = now
        elif now - last_worker > NO_WORKERS_S:
            fix = ("its worker processes died (out of memory?)" if where.startswith("embedded")
                   else f"start `dask worker {where}` again")
            raise ConfigError(f"the Dask cluster at {where} has had no worker for {NO_WORKERS_S:g} s while "
                              f"tasks wait; {fix} (the campaign's results so far are not written)")


@contextlib.contextmanager
def engine(scheduler: str | None, jobs: int) -> Iterator[tuple[Any, dict[str, Any]]]:
    """Where the tasks will run, connected before anything is computed or any file is touched: (a Dask client or
    None for this process, {"engine", "workers", "scheduler"}). A bad or unreachable ``--scheduler`` is a
    ConfigError here, so a previous campaign's results in the output folder are left as they are."""
    if scheduler is None and jobs <= 1:
        yield None, {"engine": "in-process", "workers": 1, "scheduler": None}
        return
    with client(scheduler, jobs) as (dask_client, where):
        workers = len(dask_client.scheduler_info().get("workers", {}))
        if workers < 1:
            raise ConfigError(f"the Dask cluster at {where} has no workers; start some with "
                              f"`dask worker {where}`")
        yield dask_client, {"engine": "dask", "workers": workers, "scheduler": where}


def run_tasks(task: Callable[..., np.ndarray], where: tuple[Any, dict[str, Any]], controllers: list[str],
              chunks: list[tuple[int, int]], seed: int, duration: float, put: Put, progress: Callable[[int], Any],
              *, ticks_per_valve: int) -> dict[str, Any]:
    """Run ``task(first, count, controller, seed, duration[, progress])`` (hil.analysis.campaign.run_chunk) for
    every (controller, chunk) on ``where`` (from :func:`engine`), hand each result to ``put(row, first, rmse)`` as
    it arrives; returns where it ran."""
    dask_client, info = where
    if dask_client is None:
        for row, c in enumerate(controllers):
            for first, count in chunks:
                put(row, first, task(first, count, c, seed, duration, lambda ticks, k=count: progress(ticks * k)))
        return info
    from dask.distributed import as_completed

    run = uuid.uuid4().hex  # keys unique to this campaign: two on one scheduler never share a result
    meta: dict[str, tuple[int, int, int]] = {}
    futures = []
    for row, c in enumerate(controllers):
        for first, count in chunks:
            key = f"hil-campaign-{run}-{c}-{first}-{count}"
            futures.append(dask_client.submit(task, first, count, c, seed, duration, key=key, pure=False))
            meta[key] = (row, first, count)
    where_s = info["scheduler"]
    try:
        for fut in _as_completed_while_workers(dask_client, as_completed(futures), where_s):
            row, first, count = meta[fut.key]
            try:
                values = fut.result()
            except HilError:
                raise
            except ModuleNotFoundError as err:
                raise ConfigError(f"a worker of the Dask cluster at {where_s} cannot import this package "
                                  f"({err}); install brake-hil in the workers' environment") from err
            except Exception as err:  # noqa: BLE001 - a task's failure on the cluster, said in one line
                if "scheduler-connection-lost" in str(err):
                    raise ConfigError(f"lost the Dask scheduler at {where_s} (the connection closed); the "
                                      "campaign's results so far are not written") from err
                hint = ("; the scheduler, too, must be able to import brake-hil: install it where `dask scheduler` "
                        "runs" if "deserializ" in str(err).lower() else "")
                raise ConfigError(f"a campaign task failed on the Dask cluster at {where_s}: "
                                  f"{type(err).__name__}: {err}{hint}") from err
            put(row, first, np.asarray(values, dtype=np.float64))
            progress(count * ticks_per_valve)
            fut.release()
    finally:
        dask_client.cancel(futures)
    return info


@contextlib.contextmanager
def client(scheduler: str | None, jobs: int) -> Iterator[tuple[Any, str]]:
    """A Dask client and where it points: the cluster at ``scheduler``, or an embedded LocalCluster of ``jobs``
    worker processes (one thread each) with every socket on 127.0.0.1 and no dashboard."""
    try:
        from dask.distributed import Client, LocalCluster
    except ImportError as err:  # a dependency of the package; only a broken install lacks it
        raise ConfigError(f"dask[distributed] is not installed ({err}); pip install 'dask[distributed]'") from err
    if scheduler is not None:
        m = re.fullmatch(r"(tcp|tls)://(\[[0-9A-Fa-f:.]+\]|[A-Za-z0-9_.-]+):([0-9]{1,5})", scheduler)
        if m is None or not 0 < int(m.group(3)) < 65536:
            raise ConfigError(f"--scheduler {scheduler!r}: give the scheduler's address, e.g. "
                              "--scheduler tcp://127.0.0.1:8786 (what `dask scheduler` prints)")
        try:
            c = Client(scheduler, timeout="5s")
        except (OSError, TimeoutError, ValueError) as err:
            raise ConfigError(f"--scheduler {scheduler}: cannot reach it ({err}); is `dask scheduler` running "
                              "there?") from err
        except TypeError as err:  # tls:// without dask's TLS settings (no ssl context to connect with)
            if not scheduler.startswith("tls://"):
                raise
            raise ConfigError(f"--scheduler {scheduler}: a TLS scheduler needs dask's TLS settings "
                              f"(distributed.comm.tls.* in the dask config: ca-file, client cert and key) ({err}); "
                              "set them, or use the scheduler's tcp:// address") from err
        # the client logs a lost scheduler as tracebacks; the campaign says it in one line (run_tasks)
        log = logging.getLogger("distributed.client")
        level = log.level
        log.setLevel(logging.CRITICAL)
        try:
            yield c, scheduler
        finally:
            try:
                c.close()
            finally:
                log.setLevel(level)
        return
    # Its processes start with SIGINT ignored (they keep that across exec): a Ctrl-C in the terminal reaches the
    # whole process group, and the driver alone must take it, then close the cluster.
    old_handler = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        cluster = LocalCluster(n_workers=jobs, threads_per_worker=1, processes=True, host="127.0.0.1",
                               dashboard_address=None, silence_logs=logging.ERROR)
    finally:
        signal.signal(signal.SIGINT, old_handler)
    try:
        c = Client(cluster)
        try:
            yield c, f"embedded LocalCluster ({cluster.scheduler_address})"
        finally:
            c.close()
    finally:
        cluster.close()
