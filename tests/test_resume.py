"""Faults with real processes: SIGKILL and resume, dead workers, corruption, locks, Ctrl-C, checkpoints."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from avi_orch import open_store
from avi_orch.stages import STAGES, JobSpec
from avi_orch.store import read_payload
from avi_orch.store.health import lock_held

from .conftest import JOBS, ROOT, TINY, cli, run_cli

pytestmark = pytest.mark.fault  # the whole module (see pyproject's markers)

COLS = {"evaluations": ["iteration", "samples", "success_rate", "discounted_return", "plan"],
        "adp": ["iteration", "source", "option", "target", "successor", "probability", "reward"],
        "plans": ["iteration", "region", "value", "option", "target"]}


def tables(store_path, run):
    store = open_store(store_path)
    return {name: store.table(name, run=run)[cols].reset_index(drop=True) for name, cols in COLS.items()}


@pytest.fixture(scope="module")
def reference(tiny_reference):
    """The tables of the session's uninterrupted tiny run."""
    return tables(tiny_reference, "ref")


def assert_same_tables(store_path, run, reference):
    got = tables(store_path, run)
    for name in COLS:
        pd.testing.assert_frame_equal(got[name], reference[name], check_dtype=False)


def wait_for(predicate, proc, timeout=120):
    t0 = time.time()
    while not predicate():
        assert proc.poll() is None, "the run ended before the moment to interrupt it"
        assert time.time() - t0 < timeout
        time.sleep(0.02)


def stop(proc: subprocess.Popen) -> str:
    """Stop a run as on Ctrl-C (SIGTERM; exit status 130); its stderr."""
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    return err


def job_files(store, run, kind=""):
    return list((Path(store) / "runs" / run / "jobs").glob(f"*-{kind}*.parquet")) if kind else \
        list((Path(store) / "runs" / run / "jobs").glob("*.parquet"))


def children(pid):
    """Every descendant of ``pid``: the pool's fork server, the resource tracker and the workers."""
    out = subprocess.run(["pgrep", "-P", str(pid)], capture_output=True, text=True)
    direct = [int(p) for p in out.stdout.split()]
    return direct + [grandchild for child in direct for grandchild in children(child)]


def alive(pid):
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:  # a zombie is dead for our purposes
        return Path(f"/proc/{pid}/stat").read_text().split()[2] != "Z"
    except FileNotFoundError:
        return False


def sigkill_coordinator(proc):
    """SIGKILL a running ``avi-orch run`` and give its workers 10 s to go; returns those still alive."""
    workers = children(proc.pid)
    proc.kill()
    proc.wait()
    deadline = time.time() + 10
    while any(alive(w) for w in workers) and time.time() < deadline:
        time.sleep(0.1)
    return [w for w in workers if alive(w)]



def killed_and_resumed(task, store, run, *options, train_jobs=2):
    """Run ``task`` as ``run`` in ``store``, SIGKILL its coordinator once ``train_jobs`` train jobs
    are in, check no worker outlives it, and resume the run to its end."""
    proc = subprocess.Popen(cli("run", task, "--store", store, "--name", run, *options),
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    wait_for(lambda: len(job_files(store, run, "train")) >= train_jobs, proc)
    assert not sigkill_coordinator(proc)
    out = run_cli("resume", run, "--store", store)
    assert out.returncode == 0, out.stderr


def run_tables(task, store, run="ref"):
    """Run ``task`` through the pool (one worker) into ``store``; its evaluations and training tables."""
    out = run_cli("run", task, "--store", store, "--name", run, "--workers", "1")
    assert out.returncode == 0, out.stderr
    s = open_store(store)
    return s.table("evaluations", run=run), s.table("training", run=run)


def assert_equal_tables(got_store, got_run, want_store, want_run, names):
    """The results tables ``names`` of two runs are equal, but for the run's name and wall times."""
    for name in names:
        got = open_store(got_store).table(name, run=got_run).drop(columns=["run", "wall_seconds"], errors="ignore")
        want = open_store(want_store).table(name, run=want_run).drop(columns=["run", "wall_seconds"],
                                                                      errors="ignore")
        pd.testing.assert_frame_equal(got.reset_index(drop=True), want.reset_index(drop=True), obj=name)

@pytest.mark.parametrize("moment", ["train", "estimate", "between-rounds"])
def test_sigkill_then_resume_gives_identical_tables(tmp_path, reference, moment):
    store = tmp_path / "s"
    proc = subprocess.Popen(cli("run", TINY, "--store", store, "--name", "r", "--checkpoint-every", "10"),
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    if moment == "train":
        wait_for(lambda: len(job_files(store, "r", "train")) >= 2, proc)
    elif moment == "estimate":
        wait_for(lambda: len(job_files(store, "r", "estimate")) >= 1, proc)
    else:
        wait_for(lambda: len(job_files(store, "r", "evaluate")) >= 1, proc)
    assert not sigkill_coordinator(proc), "workers outlived a SIGKILLed coordinator"
    done_before = set(open_store(store).table("jobs", run="r").query("status == 'done'")["key"])
    out = run_cli("resume", "r", "--store", store)
    assert out.returncode == 0, out.stderr
    assert_same_tables(store, "r", reference)
    jobs = open_store(store).table("jobs", run="r")
    done = jobs[jobs.status == "done"]
    assert done["key"].is_unique  # no committed job ran again
    assert done_before <= set(done["key"])


def test_killed_worker_is_retried(tmp_path, reference):
    store = tmp_path / "s"
    proc = subprocess.Popen(cli("run", TINY, "--store", store, "--name", "r", "--workers", "1"),
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    wait_for(lambda: len(job_files(store, "r", "train")) >= 1 and children(proc.pid), proc)
    for pid in children(proc.pid):
        os.kill(pid, signal.SIGKILL)
    _, err = proc.communicate(timeout=300)
    assert proc.returncode == 0, err
    assert "rebuilding the process pool" in err
    jobs = open_store(store).table("jobs", run="r")
    failed = jobs[jobs.status == "failed"]
    assert len(failed) >= 1 and failed["error"].str.contains("BrokenProcessPool").all()
    retried = jobs[jobs.key.isin(failed.key) & (jobs.status == "done")]
    assert (retried["attempt"] >= 2).all() and len(retried) == failed["key"].nunique()
    assert_same_tables(store, "r", reference)


def test_corrupted_artifacts_are_quarantined_and_rebuilt(tmp_path, reference):
    store = tmp_path / "s"
    assert run_cli("run", TINY, "--store", store, "--name", "r").returncode == 0
    catalog = open_store(store).table("catalog", run="r")
    policy = catalog[(catalog.kind == "policy") & (catalog["round"] == 2)].iloc[0]
    adp = catalog[(catalog.kind == "adp") & (catalog["round"] == 3)].iloc[0]
    (store / policy.path).write_bytes((store / policy.path).read_bytes()[:-40])  # truncated torch file
    data = bytearray((store / adp.path).read_bytes())
    data[len(data) // 2] ^= 0xFF  # flipped bit in a Parquet file
    (store / adp.path).write_bytes(bytes(data))
    out = run_cli("run", TINY, "--store", store, "--name", "r")
    assert out.returncode == 0, out.stderr
    assert len(list((store / "quarantine").iterdir())) == 2
    jobs = open_store(store).table("jobs", run="r")
    assert (jobs.key == policy.key).sum() == 2 and (jobs.key == adp.key).sum() == 2
    assert_same_tables(store, "r", reference)


def test_second_run_on_the_same_run_is_refused(tmp_path):
    store = tmp_path / "s"
    slow = tmp_path / "slow.toml"  # far longer than the test: it is stopped once the others are done
    slow.write_text(TINY.read_text().replace("iterations = 60", "iterations = 5000"))
    proc = subprocess.Popen(cli("run", slow, "--store", store, "--name", "r"), stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        wait_for(lambda: lock_held(store / "runs" / "r" / "lock"), proc)
        second = run_cli("run", slow, "--store", store, "--name", "r")
        assert second.returncode == 2 and "already running" in second.stderr
        other = run_cli("run", TINY, "--store", store, "--name", "other-run", "--set", "avi.rounds=1")
        assert other.returncode == 0, other.stderr  # another run in the same store is not held up
        assert proc.poll() is None and lock_held(store / "runs" / "r" / "lock")  # the first runs on, locked
        stop(proc)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert not lock_held(store / "runs" / "r" / "lock")


def test_ctrl_c_stops_gracefully_and_leaves_no_children(tmp_path):
    store = tmp_path / "s"
    # As a terminal starts it: SIGINT at its default. A shell that runs pytest in the background (`make
    # test &` in a script) ignores SIGINT, and children inherit that, so the run would rightly not stop.
    proc = subprocess.Popen(cli("run", TINY, "--store", store, "--name", "r"), stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    wait_for(lambda: len(job_files(store, "r", "train")) >= 1 and children(proc.pid), proc)
    workers = children(proc.pid)
    os.killpg(proc.pid, signal.SIGINT)  # what a terminal's Ctrl-C does: the whole process group
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130
    assert "avi-orch resume r" in err
    deadline = time.time() + 10  # multiprocessing's resource tracker exits once it sees the parent gone
    while (any(alive(w) for w in workers) or subprocess.run(["pgrep", "-s", str(proc.pid)],
                                                            capture_output=True).stdout) and time.time() < deadline:
        time.sleep(0.1)
    left = subprocess.run(["pgrep", "-a", "-s", str(proc.pid)], capture_output=True, text=True).stdout
    assert left == "", left
    assert open_store(store).run_info("r")["status"] == "interrupted"
    assert "status interrupted" in run_cli("status", "r", "--store", store).stdout


def test_a_job_that_keeps_failing_ends_the_run_with_its_name(tmp_path):
    slow = tmp_path / "slow.toml"
    slow.write_text(TINY.read_text().replace("iterations = 60", "iterations = 5000"))
    out = run_cli("run", slow, "--store", tmp_path / "s", "--name", "r", "--job-timeout", "1",
                  "--max-attempts", "2")
    assert out.returncode == 1  # a failed run (bad input is 2)
    assert "failed after 2 attempts: timed out after 1 s" in out.stderr and "job train door(" in out.stderr
    jobs = open_store(tmp_path / "s").table("jobs", run="r")
    assert (jobs.status == "failed").sum() >= 2
    assert "status failed" in run_cli("status", "r", "--store", tmp_path / "s").stdout


def ars_train_spec(root: Path, iterations: int = 30) -> JobSpec:
    """A real ARS train job of the tiny task's first edge, checkpointed every 10 iterations, in ``root``."""
    from avi_orch.task import load_task

    task = load_task(TINY)
    config = {"problem": task.problem(), "seed": 0, "source": 0, "target": 1, "round": 1,
              "start_sampling": "centre",
              "learner": {**task.learner.__dict__, "hidden": list(task.learner.hidden), "iterations": iterations}}
    (root / "checkpoints").mkdir(exist_ok=True)
    return JobSpec("train", "ab" * 16, "ab" * 16, str(root), config, {"policy": None, "distribution": None},
                   "rooms", "ars", checkpoint_every=10)


def test_ars_checkpoint_resume_is_bit_identical(tmp_path, monkeypatch):
    from avi_orch import stages
    from avi_orch.learners.ars import ARS

    spec = ars_train_spec(tmp_path)
    first = stages.execute(spec)
    uninterrupted, meta_a = read_payload(tmp_path, first.ref), first.meta
    stats_a = read_payload(tmp_path, first.companions[0])
    assert not any((tmp_path / "checkpoints").iterdir())  # removed once the job's output exists

    real_save = ARS._save
    calls = []

    def save_then_die(*args):
        real_save(*args)
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt  # the job dies right after its checkpoint at iteration 20

    monkeypatch.setattr(ARS, "_save", staticmethod(save_then_die))
    with pytest.raises(KeyboardInterrupt):
        STAGES["train"].run(spec)
    assert spec.checkpoint.with_suffix(".pt").exists()
    assert json.loads(spec.progress_file.read_text())["done"] == 10  # reported with the last whole checkpoint
    monkeypatch.setattr(ARS, "_save", staticmethod(real_save))
    second = stages.execute(spec)
    resumed, meta_b = read_payload(tmp_path, second.ref), second.meta
    assert meta_b["resumed_from_iteration"] == 20
    assert meta_a["samples"] == meta_b["samples"]
    pd.testing.assert_frame_equal(stats_a, read_payload(tmp_path, second.companions[0]))  # statistics too
    for k in uninterrupted:
        assert np.array_equal(uninterrupted[k].numpy(), resumed[k].numpy()), k


def test_ant_bench_stops_on_ctrl_c_in_one_line_and_resumes(tmp_path):
    """bench/ant_bench.py, the ant runs' driver: Ctrl-C between rounds says how to go on, exit 130, and the
    same command carries on from the finished round."""
    command = [sys.executable, str(ROOT / "bench" / "ant_bench.py"), "--no-throughput", "--task",
               str(JOBS / "ant_maze_smoke.toml"), "--rounds", "2", "--store", str(tmp_path / "s"), "--name", "smoke"]
    proc = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True, preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    assert proc.stdout is not None
    for line in proc.stdout:  # round 1 is evaluated: interrupt round 2
        if line.startswith("round  1/"):
            break
    os.killpg(proc.pid, signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    assert err.strip() == "ant_bench: interrupted; the same command resumes from the store"
    again = subprocess.run(command, capture_output=True, text=True, timeout=300)
    assert again.returncode == 0, again.stderr
    assert open_store(tmp_path / "s").table("evaluations", run="smoke").iteration.tolist() == [1, 2]
