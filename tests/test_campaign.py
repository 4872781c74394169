"""The tolerance campaign: valves drawn within tolerance, chunks on Dask distributed (embedded or an existing
cluster), results streamed to rmse.npy, the same numbers whatever ran them."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from hil.analysis.campaign import BLOCK, draw_block, draw_valves, run_campaign, run_chunk
from hil.cli import main
from hil.errors import ConfigError
from plant import VALVE1

ROOT = Path(__file__).resolve().parents[1]


def test_draws_are_seeded_and_within_three_sigma() -> None:
    a, ta = draw_valves(200, seed=3)
    b, tb = draw_valves(200, seed=3)
    assert a == b and np.array_equal(ta, tb)
    dv = np.array([v.dv for v in a])
    assert np.all(np.abs(dv - VALVE1.dv) <= 3 * 5e-6 + 1e-12)
    assert dv.std() > 2e-6  # they really vary
    assert ta.min() >= -3.0 and ta.max() <= 24.0
    c, tc = draw_block(3, 1)
    assert len(c) == BLOCK and c != draw_block(3, 0)[0] and c == draw_block(3, 1)[0] and tc.max() <= 24.0


def test_campaign_small(tmp_path: Path) -> None:
    res = run_campaign(6, ["pwm", "smc-lpd"], seed=1, duration=3.0, out=tmp_path, progress=False, jobs=1)
    data = json.loads((tmp_path / "campaign.json").read_text())
    assert (tmp_path / "campaign.png").stat().st_size > 10_000
    rmse = np.load(tmp_path / "rmse.npy")
    assert rmse.shape == (2, 6) and np.all(np.isfinite(rmse)) and data["per_valve"]["rows"] == ["pwm", "smc-lpd"]
    assert "rmse_MPa" not in res  # with a folder the per-valve values are in rmse.npy only
    assert data["controllers"]["smc-lpd"]["rmse_MPa_max"] == pytest.approx(rmse[1].max())
    assert data["engine"] == "in-process" and data["workers"] == 1
    assert res["controllers"]["smc-lpd"]["rmse_MPa_median"] < res["controllers"]["pwm"]["rmse_MPa_median"]


def test_a_valve_does_not_depend_on_chunks_or_count() -> None:
    """Valve k's result depends on the seed and k alone: chunked differently, or drawn among fewer valves,
    it is the same number (the draw blocks of hil.analysis.campaign.BLOCK)."""
    whole = run_chunk(0, 2 * BLOCK, "smc", 4, 0.3)
    assert np.array_equal(run_chunk(BLOCK, BLOCK, "smc", 4, 0.3), whole[BLOCK:])
    assert np.array_equal(run_chunk(0, 5, "smc", 4, 0.3), whole[:5])
    assert not np.array_equal(run_chunk(0, 5, "smc", 5, 0.3), whole[:5])  # another seed, other valves
    with pytest.raises(ConfigError, match="block"):
        run_chunk(7, 5, "smc", 4, 0.3)


def test_vector_and_scalar_laws_give_the_same_campaign(monkeypatch: pytest.MonkeyPatch) -> None:
    """The campaign's vectorised laws (ecu.vector) against the scalar laws stepped per valve: equal RMSE (the
    adaptive law identifies its lines on this scenario, so its vector RLS is compared too)."""
    import hil.analysis.campaign as campaign

    made: list[Any] = []

    def keep(*a: Any, **k: Any) -> Any:
        made.append(campaign_vector_law(*a, **k))
        return made[-1]

    campaign_vector_law = campaign.vector_law
    monkeypatch.setattr(campaign, "vector_law", keep)
    fast = {c: run_chunk(0, 40, c, 2, 1.0) for c in ("pwm", "ol-lpd", "smc", "smc-lpd", "smc-lpd-adaptive")}
    assert made[-1].samples.min() > 10  # the adaptive law did identify its lines, so its RLS is compared
    monkeypatch.setattr(campaign, "vector_law", lambda *a, **k: None)
    for c, r in fast.items():
        assert np.array_equal(run_chunk(0, 40, c, 2, 1.0), r), c


def test_embedded_cluster_equals_in_process(tmp_path: Path) -> None:
    one = run_campaign(300, ["pwm", "smc"], seed=2, duration=0.5, progress=False, jobs=1, chunk=BLOCK)
    two = run_campaign(300, ["pwm", "smc"], seed=2, duration=0.5, progress=False, jobs=2, chunk=BLOCK,
                       out=tmp_path)
    assert two["engine"] == "dask" and two["workers"] == 2 and "127.0.0.1" in two["scheduler"]
    on_disk = np.load(tmp_path / "rmse.npy")
    for j, c in enumerate(("pwm", "smc")):
        assert np.array_equal(one["rmse_MPa"][c], on_disk[j])
    data = json.loads((tmp_path / "campaign.json").read_text())
    assert data["engine"] == "dask" and data["workers"] == 2 and data["chunk_valves"] == BLOCK


def _start(*argv: str, log: Path) -> subprocess.Popen[bytes]:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    return subprocess.Popen(argv, stdout=log.open("wb"), stderr=subprocess.STDOUT, env=env, cwd=ROOT)


@pytest.mark.slow
def test_external_scheduler_gives_the_embedded_results(tmp_path: Path) -> None:
    """A user's own cluster: `dask scheduler` and `dask worker` processes on 127.0.0.1, `hil campaign
    --scheduler tcp://...`: the same RMSE, valve for valve, as the embedded cluster, and campaign.json says where
    it ran."""
    sched_log, worker_log = tmp_path / "scheduler.log", tmp_path / "worker.log"
    dask = [sys.executable, "-m", "distributed.cli"]
    scheduler = _start(*dask[:2], "distributed.cli.dask_scheduler", "--host", "127.0.0.1", "--port", "0",
                       "--no-dashboard", "--dashboard-address", "127.0.0.1:0", log=sched_log)
    worker = None
    try:
        address = None
        deadline = time.monotonic() + 60
        while address is None and time.monotonic() < deadline and scheduler.poll() is None:
            m = re.search(r"Scheduler at:\s+(tcp://127\.0\.0\.1:\d+)", sched_log.read_text(errors="replace"))
            address = m.group(1) if m else None
            time.sleep(0.2)
        assert address, f"no scheduler address:\n{sched_log.read_text()[-2000:]}"
        worker = _start(*dask[:2], "distributed.cli.dask_worker", address, "--nworkers", "2", "--nthreads", "1",
                        "--host", "127.0.0.1", "--no-dashboard", "--dashboard-address", "127.0.0.1:0", log=worker_log)
        argv = ["campaign", "--valves", "600", "--controllers", "pwm,smc-lpd", "--duration", "0.5", "--chunk",
                "256", "--no-progress"]
        assert main([*argv, "--out", str(tmp_path / "embedded")]) == 0
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and worker_log.read_text(errors="replace").count("Registered to") < 2:
            time.sleep(0.2)
        assert main([*argv, "--scheduler", address, "--out", str(tmp_path / "external")]) == 0
    finally:
        for p in (worker, scheduler):
            if p is not None:
                p.terminate()
                try:
                    p.wait(20)
                except subprocess.TimeoutExpired:
                    p.kill()
    ext = json.loads((tmp_path / "external" / "campaign.json").read_text())
    emb = json.loads((tmp_path / "embedded" / "campaign.json").read_text())
    assert ext["engine"] == "dask" and ext["scheduler"] == address and ext["workers"] == 2
    assert emb["scheduler"].startswith("embedded LocalCluster")
    assert np.array_equal(np.load(tmp_path / "external" / "rmse.npy"), np.load(tmp_path / "embedded" / "rmse.npy"))
    assert ext["controllers"] == emb["controllers"]


def test_campaign_rejects_bad_input(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["campaign", "--valves", "0", "--no-progress"]) == 2
    assert "--valves must be at least 1" in capsys.readouterr().err
    assert main(["campaign", "--valves", "2", "--controllers", "smc-lpq", "--no-progress"]) == 2
    assert "unknown controller 'smc-lpq'" in capsys.readouterr().err
    assert main(["campaign", "--valves", "2", "--jobs", "0", "--no-progress"]) == 2
    assert "--jobs must be at least 1" in capsys.readouterr().err
    assert main(["campaign", "--valves", "2", "--chunk", "100", "--no-progress"]) == 2
    assert "--chunk 100 must be a multiple of 256" in capsys.readouterr().err
    assert main(["campaign", "--valves", "2", "--scheduler", "127.0.0.1:8786", "--no-progress"]) == 2
    assert "give the scheduler's address, e.g. --scheduler tcp://" in capsys.readouterr().err
    assert main(["campaign", "--valves", "2", "--duration", "0.2", "--scheduler", "tcp://127.0.0.1:9",
                 "--no-progress"]) == 2
    assert "cannot reach it" in capsys.readouterr().err


def test_embedded_cluster_listens_on_loopback_only() -> None:
    """Every listening socket of the embedded cluster (scheduler, its HTTP server, nannies, workers) is on
    127.0.0.1: nothing the project starts by default listens beyond loopback."""
    import ipaddress

    import psutil

    from hil.run import cluster

    with cluster.client(None, 2) as (client, where):
        assert len(client.scheduler_info()["workers"]) == 2
        me = psutil.Process()
        pids = {me.pid, *(p.pid for p in me.children(recursive=True))}
        listening = [c for c in psutil.net_connections(kind="inet")
                     if c.status == psutil.CONN_LISTEN and c.pid in pids]
    assert len(listening) >= 5, listening  # scheduler, HTTP server, two nannies, two workers
    for c in listening:
        assert ipaddress.ip_address(c.laddr.ip).is_loopback, f"{where}: listens on {c.laddr}"


def test_a_bad_scheduler_leaves_the_previous_results(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    argv = ["campaign", "--valves", "4", "--controllers", "pwm", "--duration", "0.2", "--no-progress", "--out",
            str(tmp_path)]
    assert main([*argv, "--jobs", "1"]) == 0
    before = sorted(p.name for p in tmp_path.iterdir())
    for bad in ("tcp://127.0.0.1", "tcp://127.0.0.1:notaport", "inproc://x", "tcp://[::1]", "tcp://127.0.0.1:9"):
        assert main([*argv, "--scheduler", bad]) == 2, bad
        err = capsys.readouterr().err
        assert err.startswith("error: --scheduler") and "Traceback" not in err, err
        assert sorted(p.name for p in tmp_path.iterdir()) == before, bad  # nothing deleted


def test_task_keys_are_unique_to_each_campaign() -> None:
    """Two campaigns on one scheduler never share a result, whatever their pids and arguments."""
    from hil.run import cluster

    keys: list[str] = []

    class _Future:
        def __init__(self, key: str) -> None:
            self.key = key

        def result(self) -> np.ndarray:
            return np.zeros(1)

        def release(self) -> None:
            pass

    class _Client:
        def submit(self, *a: Any, key: str, pure: bool) -> _Future:
            keys.append(key)
            return _Future(key)

        def cancel(self, futures: Any) -> None:
            pass

    import dask.distributed

    real = dask.distributed.as_completed
    dask.distributed.as_completed = _AllDone  # type: ignore[assignment]
    try:
        for duration in (6.0, 2.0):
            cluster.run_tasks(run_chunk, (_Client(), {"engine": "dask", "workers": 1, "scheduler": "x"}), ["pwm"],
                              [(0, 1)], 0, duration, lambda *a: None, lambda n: None, ticks_per_valve=1)
    finally:
        dask.distributed.as_completed = real
    assert len(keys) == 2 and keys[0] != keys[1]


class _AllDone:
    """dask's as_completed over futures that are all finished: one batch, then empty."""

    def __init__(self, futures: Any) -> None:
        self.left = list(futures)

    def is_empty(self) -> bool:
        return not self.left

    def next_batch(self, block: bool = True) -> list[Any]:
        batch, self.left = self.left, []
        return batch


class _NoneDone(_AllDone):
    def next_batch(self, block: bool = True) -> list[Any]:
        return []  # tasks that wait for ever: no worker takes them


@pytest.mark.parametrize("lost", ["workers", "scheduler"])
def test_a_cluster_that_lost_its_workers_or_scheduler_is_given_up_on(monkeypatch: pytest.MonkeyPatch,
                                                                      lost: str) -> None:
    """Every worker died (the campaign waited for ever, silent), or the scheduler cannot be asked: one ConfigError.
    (A real client reports a lost scheduler by cancelling the futures, "scheduler-connection-lost": run_tasks says
    that in one line too, checked by hand by killing the scheduler of a running campaign.)"""
    from hil.run import cluster

    class _Client:
        def scheduler_info(self) -> dict[str, Any]:
            if lost == "scheduler":
                raise OSError("Timed out trying to connect to tcp://127.0.0.1:1")
            return {"workers": {}}

    monkeypatch.setattr(cluster, "NO_WORKERS_S", 0.5)
    t0 = time.monotonic()
    with pytest.raises(ConfigError, match="no worker for 0.5 s" if lost == "workers" else "lost the Dask scheduler"):
        list(cluster._as_completed_while_workers(_Client(), _NoneDone([object()]), "tcp://127.0.0.1:1"))
    assert time.monotonic() - t0 < 5.0
