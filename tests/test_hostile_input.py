"""Careless and hostile input (issue 11), with real processes: one line, the right exit code,
nothing written outside the store, and no race between gc and a running run."""

import os
import shutil
import signal
import sqlite3
import subprocess
import time
from pathlib import Path

import pandas as pd
import pytest
import torch

from avi_orch import open_store

from .conftest import JOBS
from .test_resume import TINY, cli, job_files, run_cli, wait_for


def one_line_error(out: subprocess.CompletedProcess, code: int = 2) -> str:
    assert out.returncode == code, (out.returncode, out.stderr)
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("avi-orch: error: "), out.stderr
    return lines[0]


def slow_task(tmp_path: Path, iterations: int = 2000) -> Path:
    path = tmp_path / "slow.toml"
    path.write_text(TINY.read_text().replace("iterations = 60", f"iterations = {iterations}"))
    return path


@pytest.mark.parametrize("name", ["../../x", "..", "a/b", "/abs", "x" * 300, "-dash", "sp ace"])
def test_run_names_that_could_leave_the_store_are_refused(tmp_path, name):
    store = tmp_path / "deep" / "store"
    line = one_line_error(run_cli("run", TINY, "--store", store, "--name", name, cwd=tmp_path))
    assert line.startswith("avi-orch: error: --name: ")
    assert not (tmp_path / "deep").exists() and not (tmp_path / "x").exists()  # nothing written anywhere


def test_a_task_name_is_a_safe_name_too(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text(TINY.read_text().replace('name = "four-rooms-tiny"', 'name = "../escape"'))
    assert one_line_error(run_cli("run", bad, "--store", tmp_path / "s")).startswith("avi-orch: error: name: ")
    bad.write_text(TINY.read_text().replace('name = "four-rooms-tiny"', 'name = "a\\u0000b"'))
    assert one_line_error(run_cli("run", bad, "--store", tmp_path / "s")).startswith("avi-orch: error: name: ")
    assert not (tmp_path / "s").exists()


@pytest.mark.parametrize(("option", "value"), [("--seed", "-1"), ("--seed", str(2**64)), ("--workers", "-2"),
                                               ("--job-timeout", "nan"), ("--max-attempts", "0")])
def test_bad_options_are_refused_before_anything_is_written(tmp_path, option, value):
    line = one_line_error(run_cli("run", TINY, "--store", tmp_path / "s", option, value))
    assert option in line and not (tmp_path / "s").exists()


@pytest.fixture(scope="module")
def finished(tmp_path_factory, tiny_finished):
    """A copy of the session's finished two-round tiny run (run ``r``) under ROOT/s, and its task file."""
    root = tmp_path_factory.mktemp("finished")
    shutil.copytree(tiny_finished[0], root / "s", symlinks=True)
    return root, tiny_finished[1]


def test_rerunning_a_finished_run_changes_no_table(finished):
    root, task = finished
    before = {t: open_store(root / "s").table(t, run="r") for t in ("evaluations", "adp", "plans")}
    again = run_cli("run", task, "--store", root / "s", "--name", "r")
    assert again.returncode == 0, again.stderr
    for name, df in before.items():
        pd.testing.assert_frame_equal(df, open_store(root / "s").table(name, run="r"))  # wall_seconds included


def test_catalog_paths_are_confined_to_the_store(finished, tmp_path):
    root, _ = finished
    store = tmp_path / "s"
    shutil.copytree(root / "s", store)
    victim = tmp_path / "victim.txt"
    victim.write_text("not the store's")
    db = sqlite3.connect(store / "catalog.sqlite")
    key = db.execute("SELECT key FROM artifacts WHERE kind='plan' LIMIT 1").fetchone()[0]
    # an orphan (no run's refs or files name it, so gc would delete it) whose row points outside the store
    db.execute("INSERT INTO artifacts SELECT ?, kind, format, '../victim.txt', sha256, bytes, created, parents, "
               "config, meta FROM artifacts WHERE key=?", ("f" * 32, key))
    db.commit()
    db.close()
    out = run_cli("gc", "--store", store, "--yes")
    assert victim.read_text() == "not the store's"  # neither deleted nor moved into quarantine
    assert "damaged" in one_line_error(out)
    db = sqlite3.connect(store / "catalog.sqlite")  # and a row a run looks up, pointing outside the store
    db.execute("UPDATE artifacts SET path='../victim.txt' WHERE key=?", (key,))
    db.commit()
    db.close()
    resumed = run_cli("run", TINY, "--store", store, "--name", "other")
    assert victim.exists() and "damaged" in one_line_error(resumed, 2)


def test_gc_is_refused_while_a_run_is_running(tmp_path):
    store = tmp_path / "s"
    # a first job that cannot end while the test runs, however slowly the machine starts the gc command
    proc = subprocess.Popen(cli("run", slow_task(tmp_path, 10**6), "--store", store, "--name", "r"),
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        wait_for(lambda: (store / "runs" / "r" / "lock").exists() and (store / "runs" / "r" / "jobs").exists(), proc)
        line = one_line_error(run_cli("gc", "--store", store, "--yes"))
        assert "a run is running" in line
    finally:
        os.killpg(proc.pid, signal.SIGTERM)
        proc.wait(timeout=60)
    assert run_cli("gc", "--store", store, "--yes").returncode == 0  # once no run holds the store


def test_sigterm_stops_an_inline_run_at_once_and_keeps_finished_jobs(tmp_path):
    store = tmp_path / "s"
    proc = subprocess.Popen(cli("run", slow_task(tmp_path, 600), "--store", store, "--name", "r", "--workers", "0"),
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, start_new_session=True)
    wait_for(lambda: len(job_files(store, "r", "train")) >= 1, proc)
    signalled = time.time()
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130 and "resume with: avi-orch resume r" in err, err
    done = open_store(store).table("jobs", run="r").query("status == 'done'")
    # the job that was running did not run on: nothing finished after the signal (on the job log's own
    # clock, not the test's wall time, which a loaded machine stretches)
    assert (done.end <= signalled + 0.5).all(), "an inline job must not run on after SIGTERM"
    assert len(done) >= 1 and open_store(store).run_info("r")["status"] == "interrupted"
    for key in done.key:  # what finished before the signal is in the store, whole
        assert open_store(store).verified(key) is not None


def test_an_interrupted_jobs_time_counts_in_the_resumed_runs_wall_clock(tmp_path):
    store = tmp_path / "s"
    proc = subprocess.Popen(cli("run", slow_task(tmp_path, 3000), "--store", store, "--name", "r", "--workers", "0"),
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, start_new_session=True)
    wait_for(lambda: len(job_files(store, "r", "train")) >= 1, proc)
    time.sleep(3.0)  # into the next jobs, which the signal interrupts
    signalled = time.time()
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    s = open_store(store)
    last_output = float(s.run_refs("r").wall_seconds.max())
    created = float(s.run_info("r")["created"])
    # a resume's clock goes on from the signal, not from the run's last output (as it did before clock.json)
    assert signalled - created - 1.5 <= s.elapsed("r") <= time.time() - created
    assert s.elapsed("r") > last_output
    (store / "runs" / "r" / "clock.json").write_text("{damaged")
    assert open_store(store).elapsed("r") == pytest.approx(last_output)  # ignored, never an error


def test_a_planted_pickle_is_one_line_and_quarantined(finished, tmp_path):
    import hashlib
    import shutil

    root, _ = finished
    store = tmp_path / "s"
    shutil.copytree(root / "s", store)
    ref = open_store(store).table("catalog", run="r").query("stage == 'train' and round == 2").iloc[0]
    planted = store / ref.path
    torch.save({"x": pd.Timestamp(0)}, planted)  # a pickled object: weights_only refuses it
    data = planted.read_bytes()
    db = sqlite3.connect(store / "catalog.sqlite")
    db.execute("UPDATE artifacts SET sha256=?, bytes=? WHERE key=?", (hashlib.sha256(data).hexdigest(), len(data),
                                                                      ref.key))
    db.commit()
    db.close()
    line = one_line_error(run_cli("show", "r", "--store", store, "-o", tmp_path / "map.png"))
    assert "cannot be loaded safely" in line and ref.key in line
    assert any((store / "quarantine").iterdir()) and open_store(store).ref(ref.key) is None
    status = run_cli("status", "r", "--store", store)
    assert status.returncode == 0 and "resume" in status.stdout  # the missing output is reported, with the fix
    out = run_cli("resume", "r", "--store", store)
    assert out.returncode == 0, out.stderr  # and rebuilt


def test_jobs_folder_is_untouched_by_hostile_run_arguments(tmp_path):
    out = run_cli("status", "../../etc", "--store", JOBS.parent / "nonexistent-store")
    one_line_error(out)
    assert not (JOBS.parent / "nonexistent-store").exists()
