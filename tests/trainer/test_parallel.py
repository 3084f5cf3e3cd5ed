"""Parallel fits: joblib processes and a real local Dask cluster give the serial result."""

from __future__ import annotations

import os

import numpy as np
import pytest

from motiond.errors import ConfigError
from motiond.trainer.parallel import run_parallel


def _work(seed: int) -> tuple[int, float]:
    """A deterministic piece of numerical work that also says where it ran."""
    rng = np.random.default_rng(seed)
    a = rng.normal(size=(30, 30))
    return os.getpid(), float(np.linalg.slogdet(a @ a.T + np.eye(30))[1])


def test_joblib_processes_match_serial() -> None:
    serial = run_parallel(_work, range(6), n_jobs=1)
    parallel = run_parallel(_work, range(6), n_jobs=2)
    assert [v for _, v in parallel] == [v for _, v in serial]
    assert {pid for pid, _ in serial} == {os.getpid()}
    assert os.getpid() not in {pid for pid, _ in parallel}


def test_dask_cluster_of_two_worker_processes() -> None:
    from distributed import LocalCluster

    with LocalCluster(
        n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None
    ) as cluster:
        results = run_parallel(_work, range(6), scheduler=cluster.scheduler_address)
        workers = cluster.scheduler_info["workers"]
        assert len(workers) == 2
    assert [v for _, v in results] == [v for _, v in run_parallel(_work, range(6))]
    assert os.getpid() not in {pid for pid, _ in results}


def test_unreachable_scheduler_is_a_config_error() -> None:
    with pytest.raises(ConfigError, match="Dask scheduler"):
        run_parallel(_work, range(2), scheduler="tcp://127.0.0.1:9", connect_timeout=2.0)


def test_zero_jobs_is_a_config_error() -> None:
    with pytest.raises(ConfigError, match="n_jobs must not be 0"):
        run_parallel(_work, range(2), n_jobs=0)
