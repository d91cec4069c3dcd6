"""Any learner on any family, from a task file, through the real process pool: TD3 options in
9-Rooms (HIRO's learner) and ARS options in AntMaze (SpectRL's), with their training statistics."""

import numpy as np
import pytest

from avi_orch import Store, open_store
from avi_orch.families import FAMILIES
from avi_orch.graph import AAVI
from avi_orch.learners import LEARNERS
from avi_orch.runs import prepare_run
from avi_orch.scheduler import Scheduler, process_pool
from avi_orch.task import load_task

from ..conftest import JOBS


def run_task(root, name):
    task = load_task(JOBS / name)
    store = Store(root)
    prepare_run(store, task, "r")
    scheduler = Scheduler(store, "r", lambda: process_pool(2))
    try:
        AAVI(task, store, scheduler, echo=lambda s: None).run()
    finally:
        scheduler.close()
    return task, open_store(root)


@pytest.fixture(scope="module")
def td3_rooms(tmp_path_factory):
    return run_task(tmp_path_factory.mktemp("td3-rooms"), "nine_rooms_td3_smoke.toml")


@pytest.fixture(scope="module")
def ars_ant(tmp_path_factory):
    return run_task(tmp_path_factory.mktemp("ars-ant"), "ant_maze_ars_smoke.toml")


def test_td3_options_on_nine_rooms(td3_rooms):
    task, store = td3_rooms
    assert (task.family, task.learner_kind) == ("rooms", "td3")
    jobs = store.table("jobs")
    assert (jobs.status == "done").all() and (jobs.kind == "train").sum() == 18
    ev = store.table("evaluations", run="r")
    assert len(ev) == 1 and 0 <= ev.success_rate.iloc[0] <= 1
    train = jobs[jobs.kind == "train"]
    assert train["samples"].between(task.learner.steps, task.learner.steps + task.option_horizon).all()
    refs = store.run_refs("r")
    assert (refs.stage == "replay").sum() == 18  # TD3's buffer travels as its companion on the rooms too
    # the option is a TD3 actor over the 2-D position with the rooms' per-dimension action bounds
    problem = FAMILIES.get("rooms").problem(task.problem())
    key = refs[refs.stage == "train"].key.iloc[0]
    state = store.read(key)
    assert state["actor"]["net.0.weight"].shape == (32, 2)
    actions = LEARNERS.get("td3").actor(state, problem)(np.random.default_rng(0).uniform(0, 30, (50, 2)))
    assert actions.shape == (50, 2) and np.all(np.abs(actions) <= problem.action_scale)
    training = store.table("training", run="r")
    assert set(training.edge) == set(train.edge) and {"episode", "return", "success", "critic_loss"} <= set(training)
    last = training.groupby("edge").steps.max()
    counted = train.set_index("edge").samples  # in the order the jobs ended
    assert counted.index.is_unique and last.to_dict() == counted.to_dict()  # the table accounts for every counted step


def test_ars_options_on_antmaze(ars_ant):
    task, store = ars_ant
    assert (task.family, task.learner_kind) == ("ant", "ars")
    jobs = store.table("jobs")
    assert (jobs.status == "done").all() and (jobs.kind == "train").sum() == 3 * 2
    ev = store.table("evaluations", run="r")
    assert ev.iteration.tolist() == [1, 2]
    per_round = jobs[jobs.kind.isin(["train", "estimate", "collect"])].groupby("round")["samples"].sum().cumsum()
    assert ev["samples"].tolist() == per_round.tolist()  # sample accounting as for every learner
    refs = store.run_refs("r")
    state = store.read(refs[refs.stage == "train"].key.iloc[0])
    assert state["0.weight"].shape == (16, 30) and state["2.weight"].shape == (8, 16)  # obs 30 → 16 → 8 joints
    problem = FAMILIES.get("ant").problem(task.problem())
    actions = LEARNERS.get("ars").actor(state, problem)(np.zeros((4, 30)))
    assert actions.shape == (4, 8) and np.all(np.abs(actions) <= 30)
    training = store.table("training", run="r")
    assert len(training) == 3 * 2 * task.learner.iterations  # one row per ARS iteration, edge and round
    assert training.groupby(["edge", "round"]).iteration.max().eq(task.learner.iterations).all()
    assert np.isfinite(training.distance).all() and training.success.between(0, 1).all()
