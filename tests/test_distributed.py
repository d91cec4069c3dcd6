"""The distributed path: the same jobs on a real Dask cluster (LocalCluster on loopback)."""

import os

import pandas as pd
import pytest

from avi_orch import open_store

from .conftest import JOBS

distributed = pytest.importorskip("distributed")


def test_tiny_run_on_a_dask_cluster_matches_the_process_pool(tmp_path):
    from click.testing import CliRunner

    from avi_orch.cli import main

    tiny = str(JOBS / "four_rooms_tiny.toml")
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                                  dashboard_address=None) as cluster:
        res = CliRunner().invoke(main, ["run", tiny, "--store", str(tmp_path / "dask"),
                                        "--dask", cluster.scheduler_address])
        assert res.exit_code == 0, res.output
        with distributed.Client(cluster.scheduler_address) as client:
            dask_pids = set(client.run(os.getpid).values())
    res = CliRunner().invoke(main, ["run", tiny, "--store", str(tmp_path / "pool"), "--workers", "2"])
    assert res.exit_code == 0, res.output
    on_dask, on_pool = open_store(tmp_path / "dask"), open_store(tmp_path / "pool")
    jobs = on_dask.table("jobs")
    assert (jobs.status == "done").all() and set(jobs.worker_pid) <= dask_pids and len(set(jobs.worker_pid)) == 2
    cols = ["iteration", "samples", "success_rate", "discounted_return", "plan"]
    pd.testing.assert_frame_equal(on_dask.table("evaluations")[cols], on_pool.table("evaluations")[cols])
    assert set(on_dask.table("catalog").key) == set(on_pool.table("catalog").key)
