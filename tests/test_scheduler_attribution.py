"""A pool worker killed with jobs in flight: ``BrokenProcessPool`` fails every one of them, but only the
job that ran in the dead worker (known by the pid it reported, in running.json too) is charged an
attempt; the others are interrupted and requeued without using one. A worker that dies running no job
charges none. A real run through a real process pool of 2 workers, killed with SIGKILL."""

import json
import os
import signal
import subprocess
from pathlib import Path

import pytest

from avi_orch import open_store

from .test_hostile_input import slow_task
from .test_resume import cli, job_files, stop, wait_for

ITERATIONS = 1500  # a train job lasts seconds: long enough to catch two in flight, or one alone


def running(store: Path, run: str = "r") -> list[dict]:
    try:
        return json.loads((store / "runs" / run / "running.json").read_text())
    except (OSError, ValueError):
        return []


def begun(store: Path) -> list[dict]:
    """Jobs running in a pool worker that said so (pid known), whose worker is alive."""
    return [job for job in running(store) if isinstance(job.get("pid"), int) and _alive(job["pid"])]


def _alive(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().split()[2] != "Z"
    except (FileNotFoundError, IndexError):
        return False


def pool_workers(coordinator: int) -> list[int]:
    """The coordinator's pool workers: the children of its fork server (not the resource tracker)."""
    found = []
    for server in map(int, pgrep("-P", coordinator)):
        try:
            if b"multiprocessing.forkserver" not in Path(f"/proc/{server}/cmdline").read_bytes():
                continue
        except FileNotFoundError:
            continue
        found += [pid for pid in map(int, pgrep("-P", server)) if _alive(pid)]
    return found


def pgrep(*args: object) -> list[str]:
    return subprocess.run(["pgrep", *map(str, args)], capture_output=True, text=True).stdout.split()


def logged(store: Path, status: str) -> int:
    """Rows of the run's job log with ``status``."""
    if not job_files(store, "r"):
        return 0
    return int((open_store(store).table("jobs", run="r").status == status).sum())


@pytest.fixture
def coordinator(tmp_path):
    """A run of a slow tiny task on 2 workers (its store, its process); stopped like Ctrl-C at the end."""
    store = tmp_path / "s"
    proc = subprocess.Popen(cli("run", slow_task(tmp_path, ITERATIONS), "--store", store, "--name", "r", "--workers",
                                "2"), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)
    try:
        yield store, proc
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)  # the CLI stops as on Ctrl-C: its workers go too
            proc.communicate(timeout=60)


@pytest.mark.fault
def test_only_the_job_whose_worker_was_killed_is_charged_an_attempt(coordinator):
    store, proc = coordinator
    wait_for(lambda: len(begun(store)) >= 2, proc, timeout=60)
    other, victim = begun(store)[:2]  # the later submitted: the pool fails the earlier job's future first
    assert victim["pid"] != other["pid"] and {victim["pid"], other["pid"]} <= set(pool_workers(proc.pid))
    os.kill(victim["pid"], signal.SIGKILL)
    # the pool is rebuilt and the jobs resubmitted, the killed one as its second attempt
    wait_for(lambda: logged(store, "failed") >= 1 and any(j["key"] == victim["key"] and j["attempt"] == 2
                                                          for j in running(store)), proc, timeout=60)
    err = stop(proc)
    assert "rebuilding the process pool" in err and f"worker process {victim['pid']} killed by SIGKILL" in err
    jobs = open_store(store).table("jobs", run="r")
    failed = jobs[jobs.status == "failed"]
    assert len(failed) == 1, failed
    row = failed.iloc[0]
    assert (row.key, row.worker_pid, row.attempt) == (victim["key"], victim["pid"], 1)
    assert "killed by SIGKILL" in row.error and "BrokenProcessPool" in row.error
    theirs = jobs[jobs.key == other["key"]]
    assert set(theirs.status) <= {"interrupted", "done"} and (theirs.attempt == 1).all()  # not charged
    cut = theirs[theirs.error.str.contains("requeued without using an attempt")]
    assert len(cut) == 1 and cut.iloc[0].worker_pid == other["pid"]
    assert (jobs[jobs.key == victim["key"]].attempt == 2).any()  # retried as its second attempt


@pytest.mark.fault
def test_a_worker_killed_between_jobs_charges_none(coordinator):
    store, proc = coordinator

    def one_job_and_an_idle_worker() -> bool:
        jobs, workers = begun(store), pool_workers(proc.pid)
        return len(jobs) == 1 and len(running(store)) == 1 and len(workers) == 2 and jobs[0]["pid"] in workers

    wait_for(one_job_and_an_idle_worker, proc, timeout=90)
    job = begun(store)[0]
    idle = next(pid for pid in pool_workers(proc.pid) if pid != job["pid"])
    os.kill(idle, signal.SIGKILL)
    wait_for(lambda: logged(store, "interrupted") >= 1, proc, timeout=60)  # the pool is rebuilt, the job resubmitted
    err = stop(proc)
    assert f"worker process {idle} killed by SIGKILL" in err and "running no job known by name" in err
    jobs = open_store(store).table("jobs", run="r")
    assert not (jobs.status == "failed").any(), jobs[jobs.status == "failed"]
    theirs = jobs[jobs.key == job["key"]]
    assert (theirs.attempt == 1).all()
    cut = theirs[theirs.error.str.contains("which job it ran is not known")]
    assert len(cut) == 1 and cut.iloc[0].status == "interrupted" and cut.iloc[0].worker_pid == job["pid"]
