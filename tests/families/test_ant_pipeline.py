"""The ant pipeline: TD3 options through the real process pool, the replay buffer across rounds, resume."""

import json
import os
import signal
import subprocess
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch

from avi_orch import Store, open_store
from avi_orch.families import FAMILIES
from avi_orch.graph import AAVI
from avi_orch.learners import LEARNERS
from avi_orch.learners.td3 import TD3Learner
from avi_orch.runs import prepare_run, prunable_kinds
from avi_orch.scheduler import Scheduler, process_pool
from avi_orch.stages import STAGES, JobSpec, execute
from avi_orch.store import read_payload
from avi_orch.task import TaskError, load_task, parse_task

from ..conftest import JOBS
from ..test_resume import cli, run_cli, wait_for

SMOKE = JOBS / "ant_maze_smoke.toml"


@pytest.fixture(scope="module")
def smoke_run(tmp_path_factory):
    root = tmp_path_factory.mktemp("ant")
    task = load_task(SMOKE)
    store = Store(root)
    prepare_run(store, task, "smoke")
    events = []
    scheduler = Scheduler(store, "smoke", lambda: process_pool(2), on_event=lambda *e: events.append(e))
    try:
        AAVI(task, store, scheduler, echo=lambda s: None).run()
    finally:
        scheduler.close()
    return root, task, events


def test_ant_maze_smoke_end_to_end_through_the_process_pool(smoke_run):
    root, task, _ = smoke_run
    store = open_store(root)
    ev = store.table("evaluations")
    assert ev["iteration"].tolist() == [1, 2] and ev["plan"].iloc[-1] == "start -> r1 -> r2 -> goal"
    jobs = store.table("jobs")
    assert (jobs["status"] == "done").all() and len(jobs) == 2 * (3 + 4)
    assert jobs.loc[jobs.kind == "train", "worker_pid"].nunique() == 2  # both pool workers trained options
    # sample accounting (facts §7.1): TD3 steps + estimation + collection; warm-up and evaluation not counted
    per_round = jobs[jobs.kind.isin(["train", "estimate", "collect"])].groupby("round")["samples"].sum().cumsum()
    assert ev["samples"].tolist() == per_round.tolist()
    train = jobs[jobs.kind == "train"]
    assert train["samples"].between(task.learner.steps, task.learner.steps + task.option_horizon).all()


def test_the_replay_buffer_is_stored_and_reloaded_across_rounds(smoke_run):
    root, task, _ = smoke_run
    store = open_store(root)
    refs = store.run_refs("smoke")
    assert (refs.stage == "replay").sum() == 6
    assert store.table("catalog").query("kind == 'replay'").format.eq("npz").all()
    train = refs[refs.stage == "train"]
    for edge, group in train.groupby("edge"):
        k1, k2 = group.sort_values("round").key.tolist()
        m1, m2 = store.meta(k1), store.meta(k2)
        replay1, replay2 = store.read(m1["companions"]["replay"]), store.read(m2["companions"]["replay"])
        n1 = len(replay1["rew"])
        assert replay1["obs"].shape[1] == 30 and n1 == task.learner.warmup + m1["samples"], edge
        # round 2 continued round 1's buffer: its first n1 transitions are round 1's, then its own
        np.testing.assert_array_equal(replay2["obs"][:n1], replay1["obs"])
        assert len(replay2["rew"]) == n1 + m2["samples"]
        # and its learner: the optimiser and update counters carried over
        l1, l2 = store.read(k1), store.read(k2)
        assert l2["train_steps"] == l1["train_steps"] + m2["samples"]
        assert int(l2["critic_opt"]["state"][0]["step"]) == l2["train_steps"]
        parents = json.loads(store.table("catalog").set_index("key").loc[k2, "parents"])
        assert {k1, m1["companions"]["replay"]} <= set(parents)  # round 2's inputs: round 1's learner and buffer


def test_an_option_is_the_actor_and_loads_with_weights_only(smoke_run):
    root, _, _ = smoke_run
    store = open_store(root)
    key = store.run_refs("smoke").query("stage == 'train'").key.iloc[0]
    ref = store.ref(key)
    state = torch.load(root / ref.path, weights_only=True)
    problem = FAMILIES.get("ant").problem(load_task(SMOKE).problem())
    act = LEARNERS.get("td3").actor(state, problem)
    a = act(np.zeros((5, 30)))
    assert a.shape == (5, 8) and np.all(np.abs(a) <= 30)


@pytest.mark.parametrize("normalization", ["none", "running"])
def test_td3_job_killed_after_a_checkpoint_resumes_bit_identically(tmp_path, monkeypatch, normalization):
    task = load_task(SMOKE)
    config = {"problem": task.problem(), "seed": 0, "source": 0, "target": 1, "round": 1, "start_sampling": "centre",
              "learner": {**task.learner.__dict__, "hidden": list(task.learner.hidden), "steps": 400,
                          "observation_normalization": normalization}}
    spec = JobSpec("train", "cd" * 16, "cd" * 16, str(tmp_path), config,
                   {"policy": None, "replay": None, "distribution": None}, "ant", "td3", checkpoint_steps=100)
    first = execute(spec)
    assert first.ref is not None, first.error
    assert not any((tmp_path / "checkpoints").iterdir())  # removed once the output exists
    companions = {ref.kind: ref for ref in first.companions}
    uninterrupted, replay_a = read_payload(tmp_path, first.ref), read_payload(tmp_path, companions["replay"])
    stats_a = read_payload(tmp_path, companions["training"])
    assert stats_a["steps"].iloc[-1] == first.meta["samples"] and stats_a["episode"].tolist() == \
        list(range(1, first.meta["episodes"] + 1))  # one statistics row per training episode

    real_save, calls = TD3Learner._save, []

    def save_then_die(*args):
        real_save(*args)
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt  # the job dies right after its second checkpoint (≥ 200 steps)

    monkeypatch.setattr(TD3Learner, "_save", staticmethod(save_then_die))
    with pytest.raises(KeyboardInterrupt):
        STAGES["train"].run(spec)
    assert spec.checkpoint.with_suffix(".pt").exists() and spec.checkpoint.with_suffix(".replay.npz").exists()
    progress = json.loads(spec.progress_file.read_text())
    assert progress["total"] == 400 and 0 < progress["done"] < 400  # what the coordinator shows per job
    assert progress["distance"] > 0  # so that a stuck edge shows in `avi-orch status`
    from avi_orch.progress import describe

    assert "distance to target" in describe(progress) and "recent success" in describe(progress)
    monkeypatch.setattr(TD3Learner, "_save", staticmethod(real_save))
    second = execute(spec)
    assert 200 <= second.meta["resumed_from_step"] < 400
    assert second.meta["samples"] == first.meta["samples"]
    companions = {ref.kind: ref for ref in second.companions}
    resumed, replay_b = read_payload(tmp_path, second.ref), read_payload(tmp_path, companions["replay"])
    pd.testing.assert_frame_equal(stats_a, read_payload(tmp_path, companions["training"]))
    parts = ("actor", "critics", "actor_target", "critics_target") + (("normalizer",) if normalization == "running"
                                                                      else ())
    assert ("normalizer" in uninterrupted) == (normalization == "running")
    for part in parts:
        for k, v in uninterrupted[part].items():
            assert torch.equal(v, resumed[part][k]), (part, k)
    for k in replay_a:
        np.testing.assert_array_equal(replay_a[k], replay_b[k])


def whole_checkpoint(store: Path) -> bool:
    """Whether some TD3 job has a checkpoint that resumes: its buffer and, written after it, its learner."""
    for npz in (store / "checkpoints").glob("*.replay.npz"):
        pt = npz.with_name(npz.name.removesuffix(".replay.npz") + ".pt")
        try:
            if pt.stat().st_mtime_ns >= npz.stat().st_mtime_ns:
                return True
        except FileNotFoundError:  # not written yet, or its job just finished
            pass
    return False


@pytest.mark.fault
def test_sigkilled_ant_run_resumes_to_the_same_tables(tmp_path, smoke_run):
    """SIGKILLed while a TD3 job has a whole checkpoint, resumed: the smoke run's tables, uninterrupted.

    The run is frozen (SIGSTOP) before it is looked at and killed, so the checkpoint seen is the one the
    kill leaves. A fixed sleep after the buffer's file appeared could catch a learner's half not yet
    written, or a job already finished."""
    root, _, _ = smoke_run
    store_b = tmp_path / "b"
    proc = subprocess.Popen(cli("run", SMOKE, "--store", store_b, "--name", "r", "--checkpoint-steps", "100"),
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    while True:
        wait_for(lambda: whole_checkpoint(store_b), proc)
        os.killpg(proc.pid, signal.SIGSTOP)
        if whole_checkpoint(store_b):
            break
        os.killpg(proc.pid, signal.SIGCONT)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    out = run_cli("resume", "r", "--store", store_b)
    assert out.returncode == 0, out.stderr
    cols = ["iteration", "samples", "success_rate", "discounted_return", "plan"]
    a, b = open_store(root), open_store(store_b)
    pd.testing.assert_frame_equal(a.table("evaluations", run="smoke")[cols], b.table("evaluations", run="r")[cols])
    pd.testing.assert_frame_equal(a.table("adp", run="smoke").drop(columns="run"),
                                  b.table("adp", run="r").drop(columns="run"))
    trained = b.table("jobs", run="r").query("kind == 'train' and status == 'done'")
    assert len(trained) == 6 and trained.key.nunique() == 6  # no finished job ran twice
    assert any("resumed_from_step" in b.meta(k) for k in trained.key)  # the killed job went on from its checkpoint


def test_ant_task_errors_name_the_field():
    base = SMOKE.read_text()
    cases = {
        ('maze = "AntMaze"', 'maze = "AntHill"'): "env.maze",
        ('kind = "td3"', 'kind = "sac"'): "learner.kind",
        ('kind = "td3"', 'kind = "ars"'): "learner.batch_size",  # ARS runs on the ant, but has no batch size
        ("steps = 300", "steps = 0"): "learner.steps",
        ('algorithm = "a-avi"', 'algorithm = "r-avi"'): "algorithm",
        ("hidden = [32, 32]", "hidden = [32]"): "learner.hidden",
    }
    for (old, new), field in cases.items():
        with pytest.raises(TaskError, match=f"^{field}"):
            parse_task(base.replace(old, new))


def test_gc_replays_keeps_the_newest_buffer_per_edge_and_the_run_stays_done(smoke_run, tmp_path):
    import shutil

    from avi_orch.scheduler import InlineExecutor

    root, task, _ = smoke_run
    copy = tmp_path / "store"
    shutil.copytree(root, copy)
    store = Store(copy)
    refs = store.run_refs("smoke")
    replays = refs[refs.stage == "replay"]
    stale = store.superseded(prunable_kinds())
    assert set(stale.key) == set(replays[replays["round"] == 1].key)  # round 2's buffers are the newest
    store.prune(stale.key)
    assert all(store.pruned(k) and not (copy / store.ref(k).path).exists() for k in stale.key)
    jobs_before = len(store.table("jobs", run="smoke"))
    scheduler = Scheduler(store, "smoke", InlineExecutor)
    AAVI(task, store, scheduler, echo=lambda s: None).run()  # resuming a finished run: nothing re-runs
    assert len(store.table("jobs", run="smoke")) == jobs_before
    for key in replays[replays["round"] == 2].key:
        assert store.verified(key) is not None
