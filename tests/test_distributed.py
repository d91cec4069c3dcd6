"""The distributed path on a real Dask cluster: a scheduler and two worker processes started from the
``dask scheduler`` and ``dask worker`` commands on loopback, as on several machines. The same tables
as the local pool; a worker killed mid-job; a coordinator killed mid-run; timeouts; --dask local."""

import json
import operator
import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import pandas as pd
import pytest

from avi_orch import open_store

from .conftest import free_port
from .test_hostile_input import one_line_error
from .test_resume import COLS, TINY, assert_same_tables, cli, job_files, reference, run_cli, tables, wait_for

pytestmark = pytest.mark.fault  # the whole module (see pyproject's markers)

distributed = pytest.importorskip("distributed")
DASK = Path(sys.executable).with_name("dask")
__all__ = ["reference"]  # the module fixture of test_resume: the tiny task's tables on the local pool


@dataclass
class Cluster:
    scheduler_file: Path
    address: str

    def client(self):
        return distributed.Client(self.address, timeout=30)

    def worker_pids(self) -> dict[str, int]:
        with self.client() as client:
            return client.run(os.getpid)

    def wait_for_workers(self, n: int = 2, timeout: float = 60) -> None:
        with self.client() as client:
            client.wait_for_workers(n, timeout=timeout)


@pytest.fixture(scope="module")
def cluster(tmp_path_factory, s3_env):
    """``dask scheduler`` and ``dask worker --nworkers 2 --nthreads 1``, separate processes on 127.0.0.1
    (the workers reach the S3 server of ``s3_env`` too)."""
    root = tmp_path_factory.mktemp("dask")
    env = {**os.environ, **s3_env}
    sfile = root / "scheduler.json"
    log = open(root / "cluster.log", "w")
    procs = [subprocess.Popen([DASK, "scheduler", "--host", "127.0.0.1", "--port", "0", "--scheduler-file", sfile,
                               "--no-dashboard"], stdout=log, stderr=log, start_new_session=True)]
    try:
        t0 = time.time()
        while not sfile.exists():
            assert time.time() - t0 < 60 and procs[0].poll() is None, (root / "cluster.log").read_text()
            time.sleep(0.1)
        procs.append(subprocess.Popen([DASK, "worker", "--scheduler-file", sfile, "--nthreads", "1", "--nworkers",
                                       "2", "--no-dashboard", "--local-directory", root / "workers"],
                                      stdout=log, stderr=log, start_new_session=True, cwd=root, env=env))
        time.sleep(0.5)
        c = Cluster(sfile, json.loads(sfile.read_text())["address"])
        c.wait_for_workers(2)
        yield c
    finally:
        for proc in reversed(procs):
            os.killpg(proc.pid, signal.SIGTERM)
        for proc in procs:
            try:
                proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
        log.close()


def task_file(tmp_path: Path, iterations: int, rounds: int) -> Path:
    path = tmp_path / f"tiny-{iterations}-{rounds}.toml"
    path.write_text(TINY.read_text().replace("iterations = 60", f"iterations = {iterations}")
                    .replace("rounds = 3", f"rounds = {rounds}"))
    return path


def test_a_tiny_run_on_dask_worker_processes_gives_the_local_pool_tables(cluster, tmp_path, reference):
    store = tmp_path / "s"
    out = run_cli("run", TINY, "--store", store, "--name", "r", "--dask", cluster.address)
    assert out.returncode == 0, out.stderr
    assert_same_tables(store, "r", reference)
    pids = set(cluster.worker_pids().values())
    jobs = open_store(store).table("jobs")
    assert (jobs.status == "done").all() and set(jobs.worker_pid) <= pids and len(set(jobs.worker_pid)) == 2
    assert os.getpid() not in pids and all(p != 0 for p in pids)


def test_a_tiny_run_on_dask_with_the_store_on_s3_gives_the_local_pool_tables(cluster, tmp_path, bucket, reference):
    """The workers fetch their inputs from the bucket and upload their payloads there; only keys and
    metadata come back; the coordinator verifies each object and commits it in its local catalog."""
    import s3fs

    url = f"s3://{bucket}/store"
    out = run_cli("run", TINY, "--store", url, "--catalog", tmp_path / "catalog", "--name", "r", "--dask",
                  cluster.address)
    assert out.returncode == 0, out.stderr
    store = open_store(url, catalog=tmp_path / "catalog")
    for name, cols in COLS.items():
        pd.testing.assert_frame_equal(store.table(name, run="r")[cols].reset_index(drop=True), reference[name],
                                      check_dtype=False)
    jobs = store.table("jobs", run="r")
    assert (jobs.status == "done").all() and set(jobs.worker_pid) <= set(cluster.worker_pids().values())
    keys = set(store.table("catalog", run="r").key)
    objects = s3fs.S3FileSystem(skip_instance_cache=True).find(f"{bucket}/store/objects")
    assert {Path(p).name.split(".")[0] for p in objects} == keys  # every payload and manifest, nothing else
    assert not (tmp_path / "catalog" / "objects").exists()


def test_a_worker_killed_mid_job_has_its_job_retried_and_the_run_completes(cluster, tmp_path):
    task, store = task_file(tmp_path, 400, 1), tmp_path / "dask"
    cluster.wait_for_workers(2)
    proc = subprocess.Popen(cli("run", task, "--store", store, "--name", "r", "--dask", cluster.scheduler_file),
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, start_new_session=True)
    with cluster.client() as client:
        pids = client.run(os.getpid)
        busy: dict = {}

        def training() -> bool:  # a train task on a worker (one task per thread: it is running there)
            busy.update({w: k for w, keys in client.processing().items() for k in keys if k.startswith("train-")})
            return bool(busy)

        wait_for(training, proc)
        victim, key = sorted(busy.items())[0]
        pid = pids[victim]
    os.kill(pid, signal.SIGKILL)  # the worker process, mid-job; its nanny starts a new one
    _, err = proc.communicate(timeout=240)
    assert proc.returncode == 0, err
    jobs = open_store(store).table("jobs", run="r")
    store_key = key.split("-")[1]
    mine = jobs[jobs.key == store_key].sort_values("attempt")
    assert mine.status.tolist() == ["failed", "done"] and mine.attempt.tolist() == [1, 2]
    assert "KilledWorker" in mine.error.iloc[0] and mine.worker_pid.iloc[1] != pid
    assert (jobs.status == "failed").sum() >= 1 and set(jobs[jobs.status == "done"].key) >= set(jobs.key)
    pool = tmp_path / "pool"
    out = run_cli("run", task, "--store", pool, "--name", "r", "--workers", "2")
    assert out.returncode == 0, out.stderr
    assert_same_tables(store, "r", tables(pool, "r"))  # the retried job gave the same numbers


def test_a_run_killed_under_dask_resumes_on_the_local_pool_with_identical_tables(cluster, tmp_path, reference):
    store = tmp_path / "s"
    cluster.wait_for_workers(2)
    proc = subprocess.Popen(cli("run", TINY, "--store", store, "--name", "r", "--dask", cluster.address),
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    wait_for(lambda: len(job_files(store, "r", "evaluate")) >= 1, proc)  # round 1 done, round 2 under way
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait(timeout=30)
    assert "status interrupted" in run_cli("status", "r", "--store", store).stdout
    out = run_cli("resume", "r", "--store", store, "--workers", "2")
    assert out.returncode == 0, out.stderr
    assert_same_tables(store, "r", reference)
    done = open_store(store).table("jobs", run="r").query("status == 'done'")
    assert done.key.is_unique  # nothing that finished on Dask ran again on the pool


def test_job_timeouts_apply_on_dask_and_restart_the_stuck_workers(cluster, tmp_path):
    task, store = task_file(tmp_path, 100_000, 1), tmp_path / "s"  # never done in 3 s
    cluster.wait_for_workers(2)
    before = set(cluster.worker_pids().values())
    t0 = time.time()
    out = run_cli("run", task, "--store", store, "--name", "r", "--dask", cluster.address, "--job-timeout", "3",
                  "--max-attempts", "2")
    assert out.returncode == 1 and "failed after 2 attempts" in out.stderr and "timed out after 3 s" in out.stderr
    assert time.time() - t0 < 120
    jobs = open_store(store).table("jobs", run="r")
    timed_out = jobs[jobs.error.str.contains("timed out after 3 s")]
    assert len(timed_out) >= 2 and 2 in set(timed_out.attempt) and (timed_out.seconds >= 3).all()
    assert not (jobs.status == "done").any()
    cluster.wait_for_workers(2)
    assert set(cluster.worker_pids().values()).isdisjoint(before)  # the stuck jobs' workers were restarted


def test_dask_local_starts_and_stops_a_local_cluster_with_its_dashboard(tmp_path, reference):
    store = tmp_path / "s"
    out = run_cli("run", TINY, "--store", store, "--name", "r", "--dask", "local:2")
    assert out.returncode == 0, out.stderr
    assert "dask local:2 workers" in out.stdout and "Dask dashboard: http://127.0.0.1:" in out.stdout
    assert_same_tables(store, "r", reference)
    assert len(set(open_store(store).table("jobs", run="r").worker_pid)) == 2


def test_bad_dask_options_are_one_line_and_start_no_run(tmp_path):
    for value, words in (("local:abc", "whole number from 1 to 1024"), ("local:0", "whole number from 1 to 1024"),
                         ("ftp://host:1", "not a Dask scheduler address"), ("nowhere.json", "no scheduler file")):
        line = one_line_error(run_cli("run", TINY, "--store", tmp_path / "s", "--dask", value))
        assert line.startswith(f"avi-orch: error: --dask {value}: ") and words in line, line
        assert not (tmp_path / "s").exists()
    env = {**os.environ, "DASK_DISTRIBUTED__COMM__TIMEOUTS__CONNECT": "2s"}
    address = f"tcp://127.0.0.1:{free_port()}"
    out = subprocess.run(cli("run", TINY, "--store", tmp_path / "s", "--dask", address), capture_output=True,
                         text=True, timeout=120, env=env)
    line = one_line_error(out)
    assert f"--dask {address}: no Dask scheduler answers there" in line and "dask scheduler" in line
    assert not (tmp_path / "s").exists()  # the store it made for the run is undone (issue 27, case 20)


def test_dask_task_keys_are_the_store_keys_and_attempts(cluster, tmp_path):
    """Each attempt is its own task, named by the job's store key (pure=False: never merged with another)."""
    from avi_orch.scheduler import DaskExecutor
    from avi_orch.stages import JobSpec

    executor = DaskExecutor(cluster.address)
    try:
        spec = JobSpec("plan", "ab" * 16, "cd" * 16, str(tmp_path), {"seed": 0}, attempt=2)
        fut = executor.submit(operator.attrgetter("kind"), spec)  # any function: the key comes from the spec
        assert fut.result(timeout=60) == "plan"
        events = [e[1] for e in executor.client.get_events("avi-orch-started")]
        started = [e for e in events if e["key"] == f"plan-{'ab' * 16}-a2"]
        assert len(started) == 1 and started[0]["pid"] in set(cluster.worker_pids().values())
    finally:
        executor.shutdown()
