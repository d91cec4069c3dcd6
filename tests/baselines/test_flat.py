"""The flat baseline: its task, its one option's MDP (the final task), and runs through the pool."""


import numpy as np
import pandas as pd
import pytest

from avi_orch import open_store
from avi_orch.baselines.flat import flat_task
from avi_orch.families import FAMILIES
from avi_orch.task import load_task, parse_task

from ..conftest import JOBS
from ..test_figures import assert_whole_task_map
from ..test_resume import killed_and_resumed, run_cli

FLAT_COLS = ["iteration", "samples", "success_rate", "discounted_return", "plan"]


@pytest.fixture(scope="module")
def flat_file(tmp_path_factory):
    text = (JOBS / "four_rooms_tiny.toml").read_text().replace('algorithm = "a-avi"', 'algorithm = "flat"')
    path = tmp_path_factory.mktemp("flat") / "flat.toml"
    path.write_text(text.replace('name = "four-rooms-tiny"', 'name = "four-rooms-flat"'))
    return path


@pytest.fixture(scope="module")
def flat_reference(flat_file, tmp_path_factory):
    store = tmp_path_factory.mktemp("flat-ref")
    out = run_cli("run", flat_file, "--store", store, "--name", "ref")
    assert out.returncode == 0, out.stderr
    return store


def test_flat_task_keeps_initial_and_goal_with_the_task_horizon():
    task = load_task(JOBS / "nine_rooms.toml")
    flat = flat_task(task)
    assert flat.regions.names == [task.regions.names[task.initial], task.regions.names[task.goal]]
    assert (flat.initial, flat.goal, flat.edges) == (0, 1, [[1], []])
    assert flat.option_horizon == task.horizon == 250
    np.testing.assert_array_equal(flat.regions.low[1], task.regions.low[task.goal])


def test_the_flat_option_trains_in_the_final_task():
    """From the same starts, the one option's training episodes are the final task's episodes."""
    task = flat_task(load_task(JOBS / "four_rooms_tiny.toml"))
    problem = FAMILIES.get("rooms").problem(task.problem())
    starts = problem.initial_starts(0, 400, np.random.default_rng(0))

    def actor(obs, rows=None):  # waypoints through the lower rooms, wobbling: some arrive, some crash
        x, y = obs[:, 0], obs[:, 1]
        down = (x < 8.5) & (y > 4.6)
        tx, ty = np.where(down, 4.0, 14.0), np.where(down | (x < 13.6), 4.0, 9.0)
        theta = np.arctan2(ty - y, tx - x) + 0.6 * np.sin(7 * x + 5 * y)
        return np.stack([np.full(len(obs), 0.7), theta], axis=1)

    opt = problem.option_rollouts(0, 1, actor, starts, np.random.default_rng(2))
    ro = problem.task_rollouts([actor], np.array([0, -1]), starts, np.random.default_rng(2))
    assert 0 < ro.reached.mean() < 1 and ro.crashed.any() and (ro.steps == task.horizon + 1).any()
    np.testing.assert_array_equal(opt.final_region == 1, ro.reached)
    np.testing.assert_array_equal(opt.steps, ro.steps)
    np.testing.assert_array_equal(opt.crashed, ro.crashed)


def test_algorithm_flat_is_a_task_choice_and_others_are_refused():
    text = (JOBS / "four_rooms_tiny.toml").read_text()
    assert parse_task(text.replace('algorithm = "a-avi"', 'algorithm = "flat"')).algorithm == "flat"
    unknown = "algorithm: unknown algorithm 'flatt'; choose one of a-avi, r-avi, flat, spectrl, hiro"
    with pytest.raises(ValueError, match=unknown):
        parse_task(text.replace('algorithm = "a-avi"', 'algorithm = "flatt"'))


def test_flat_run_fills_the_evaluations_table_and_counts_only_training(flat_reference):
    store = open_store(flat_reference)
    ev = store.table("evaluations", run="ref")
    training = store.table("training", run="ref")
    assert list(ev.iteration) == [1, 2, 3]
    assert ev.plan.unique().tolist() == ["door(0,0)-(0,1) -> door(1,0)-(1,1)"]
    assert ev.estimated_value.isna().all()  # nothing is estimated
    assert {"estimate", "collect"}.isdisjoint(set(store.table("jobs", run="ref").kind))
    per_round = training.groupby("round").samples.max().cumsum().to_numpy()  # "so far" within a round
    np.testing.assert_array_equal(ev.samples.to_numpy(), per_round)  # samples = training steps only
    plans = store.table("plans", run="ref")
    assert plans[plans.region == "door(0,0)-(0,1)"].option.unique().tolist() == [0]


@pytest.mark.fault
def test_flat_run_resumes_after_a_kill_with_identical_tables(flat_file, flat_reference, tmp_path):
    store = tmp_path / "s"
    killed_and_resumed(flat_file, store, "r", "--checkpoint-every", "10")
    got = open_store(store).table("evaluations", run="r")[FLAT_COLS]
    want = open_store(flat_reference).table("evaluations", run="ref")[FLAT_COLS]
    pd.testing.assert_frame_equal(got.reset_index(drop=True), want.reset_index(drop=True))
    done = open_store(store).table("jobs", run="r").query("status == 'done'")
    assert done["key"].is_unique


def test_the_flat_ant_option_trains_in_the_final_task():
    """The ant too: from the same starts, the option's rollouts are the final task's, step for step."""
    task = flat_task(load_task(JOBS / "ant_maze_smoke.toml"))
    assert task.regions.names == ["start", "goal"] and task.option_horizon == task.horizon == 60
    problem = FAMILIES.get("ant").problem(task.problem())
    starts = problem.initial_starts(0, 6, np.random.default_rng(0))

    def actor(obs, rows=None):  # a fixed, state-dependent gait: the two must see the same observations
        return 30 * np.tanh(np.sin(3 * obs[:, 2:10] + obs[:, :1]))

    opt = problem.option_rollouts(0, 1, actor, starts, np.random.default_rng(2))
    ro = problem.task_rollouts([actor], np.array([0, -1]), starts, np.random.default_rng(2), record=True)
    np.testing.assert_array_equal(opt.steps, ro.steps)
    np.testing.assert_array_equal(opt.final_region == 1, ro.reached)
    final_xy = ro.trajectories[ro.steps, np.arange(len(starts))]
    np.testing.assert_array_equal(opt.final_states[:, :2], final_xy)
    assert (np.linalg.norm(final_xy - starts[:, :2], axis=1) > 0.05).all()  # every ant moved


def test_flat_runs_on_the_ant_through_the_pool(tmp_path):
    text = (JOBS / "ant_maze_smoke.toml").read_text().replace('algorithm = "a-avi"', 'algorithm = "flat"')
    path = tmp_path / "flat.toml"
    path.write_text(text)
    out = run_cli("run", path, "--store", tmp_path / "s", "--name", "r", "--workers", "1")
    assert out.returncode == 0, out.stderr
    store = open_store(tmp_path / "s")
    ev, training = store.table("evaluations", run="r"), store.table("training", run="r")
    assert list(ev.iteration) == [1, 2] and ev.plan.unique().tolist() == ["start -> goal"]
    assert training.edge.unique().tolist() == ["start->goal"]
    per_round = training.groupby("round").steps.max().cumsum().to_numpy()  # counted steps, warm-up not
    np.testing.assert_array_equal(ev.samples.to_numpy(), per_round)  # samples = TD3's counted steps only
    assert (per_round[0] >= 300) and (np.diff(per_round) >= 300).all()  # whole episodes: at least the budget
    assert set(store.table("jobs", run="r").kind) == {"train", "plan", "evaluate"}


def test_show_draws_the_flat_policy_on_the_task_it_ran(flat_reference, tmp_path):
    assert_whole_task_map(flat_reference, "ref", tmp_path / "map.png")
