"""The job graph end to end through the real process pool on the 2×2 rooms task with small budgets."""

import shutil

import pandas as pd

from avi_orch import Store, open_store
from avi_orch.graph import AAVI
from avi_orch.runs import prepare_run
from avi_orch.scheduler import Scheduler, process_pool
from avi_orch.task import parse_task


def run_tiny(root, text, name="tiny", workers=2):
    task = parse_task(text)
    store = Store(root)
    prepare_run(store, task, name)
    scheduler = Scheduler(store, name, lambda: process_pool(workers))
    try:
        AAVI(task, store, scheduler, echo=lambda s: None).run()
    finally:
        scheduler.close()
    return task


def test_tiny_run_through_the_process_pool(tmp_path, tiny_task_text):
    task = run_tiny(tmp_path, tiny_task_text)
    store = open_store(tmp_path)
    ev = store.table("evaluations")
    assert ev["iteration"].tolist() == [1, 2, 3]
    assert {"run", "iteration", "samples", "success_rate", "discounted_return", "wall_seconds"} <= set(ev)
    assert ev["success_rate"].iloc[-1] >= 0.9

    jobs = store.table("jobs")
    assert set(jobs["kind"]) == {"train", "estimate", "plan", "collect", "evaluate"}
    assert (jobs["status"] == "done").all() and len(jobs) == 3 * (3 + 4)
    assert len(set(jobs.loc[jobs.kind == "train", "worker_pid"])) >= 1
    # the barrier (lag 1): a round trains only once the round before it is collected
    for i in (2, 3):
        collected = jobs.loc[(jobs.kind == "collect") & (jobs["round"] == i - 1), "end"].max()
        assert jobs.loc[(jobs.kind == "train") & (jobs["round"] == i), "start"].min() >= collected
    # sample accounting (facts §7.1): the evaluation's count is training + estimation + collection
    per_round = jobs[jobs.kind.isin(["train", "estimate", "collect"])].groupby("round")["samples"].sum().cumsum()
    assert ev["samples"].tolist() == per_round.tolist()
    assert jobs.loc[jobs.kind.isin(["plan", "evaluate"]), "samples"].eq(0).all()
    ars_cap = task.learner.iterations * 2 * task.learner.directions * (task.option_horizon + 1)
    assert jobs.loc[jobs.kind == "train", "samples"].le(ars_cap).all()

    adp = store.table("adp")
    assert {"source", "option", "target", "successor", "probability", "reward"} <= set(adp)
    plans = store.table("plans")
    assert plans.loc[plans.on_plan & (plans.iteration == 3), "region"].tolist()[0] == "door(0,0)-(0,1)"


def test_rerun_skips_finished_jobs_and_same_seed_gives_same_tables(tmp_path, tiny_task_text, tiny_reference):
    shutil.copytree(tiny_reference, tmp_path / "a")  # this task, run by the CLI through a pool of two
    run_tiny(tmp_path / "a", tiny_task_text, "ref")  # resume of a finished run: nothing runs
    jobs = open_store(tmp_path / "a").table("jobs")
    assert len(jobs) == 3 * 7
    run_tiny(tmp_path / "b", tiny_task_text, "other-name", workers=1)
    a, b = open_store(tmp_path / "a"), open_store(tmp_path / "b")
    cols = ["iteration", "samples", "success_rate", "discounted_return"]
    pd.testing.assert_frame_equal(a.table("evaluations")[cols], b.table("evaluations")[cols])
    pd.testing.assert_frame_equal(a.table("adp").drop(columns="run"), b.table("adp").drop(columns="run"))
    assert set(a.table("catalog")["key"]) == set(b.table("catalog")["key"])


def test_inline_executor_pins_torch_to_one_thread():
    import torch

    from avi_orch.scheduler import InlineExecutor

    torch.set_num_threads(2)
    InlineExecutor()
    assert torch.get_num_threads() == 1  # as in a pool worker: spare threads only contend with busy cores
