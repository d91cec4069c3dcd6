"""The HIRO baseline: goal relabelling on a known batch, HIRO's rooms variant, and runs."""

import re

import numpy as np
import pytest
import torch

from avi_orch import open_store
from avi_orch.baselines.flat import flat_task
from avi_orch.baselines.hiro import Agent, sim_step
from avi_orch.families import FAMILIES
from avi_orch.task import load_task, parse_task

from ..conftest import JOBS, derived_task
from ..test_figures import assert_whole_task_map
from ..test_resume import assert_equal_tables, killed_and_resumed, run_cli, run_tables

TINY = JOBS / "four_rooms_hiro_tiny.toml"
# HIRO's ant settings at tiny budgets (the smoke of jobs/ant_maze_hiro.toml)
ANT_TINY = ["env.horizon=40", "learner.steps=150", "learner.hidden=[32, 32]", "learner.batch_size=32",
            "learner.buffer_size=2000", "avi.rounds=2", "evaluation.episodes=4"]


def ant_tiny_text() -> str:
    return derived_task("ant_maze_hiro.toml", ANT_TINY)


@pytest.fixture(scope="module", params=["rooms", "ant"])
def agent(request):
    task = flat_task(load_task(TINY) if request.param == "rooms" else parse_task(ant_tiny_text()))
    return Agent(FAMILIES.get(request.param).problem(task.problem()), task.learner, 0)


def test_relabelling_finds_the_subgoal_the_low_level_was_following(agent):
    """Actions made by the current low level under the subgoal s_c - s_0 (followed along the segment):
    whatever subgoal was stored, relabelling returns that one; segments cut short are masked. On the
    rooms the subgoal is the whole observation (2), on the ant its first 15 coordinates (of 30)."""
    rng = np.random.default_rng(0)
    b, c, bound = 16, agent.cfg.subgoal_every, agent.subgoal_bound
    d = len(bound)
    states = rng.uniform(2, 8, size=(b, c + 1, agent.problem.obs_dim)).astype(np.float32)
    states[..., :d] = rng.uniform(0, 0.75 * bound, size=(b, c + 1, d))  # displacements within the bounds
    lengths = np.full(b, c)
    lengths[:4] = 3  # the episode ended 3 steps into the segment
    achieved = states[np.arange(b), lengths, :d] - states[:, 0, :d]
    goals_along = achieved[:, None] + states[:, :1, :d] - states[:, :c, :d]  # g_i = g_0 + s_0 - s_i
    obs = agent.lo_input(states[:, :c], goals_along)  # x, y zeroed (zero_position)
    with torch.no_grad():
        actions = agent.lo.actor(torch.from_numpy(obs.reshape(b * c, -1))).numpy().reshape(b, c, -1)
    actions[:4, 3:] = 99.0  # after the end: never compared
    stored = rng.uniform(-bound, bound, size=(b, d))
    got = agent.relabel(states, actions, lengths, stored, np.random.default_rng(1))
    np.testing.assert_allclose(got, achieved, atol=1e-6)
    # with the stored subgoal the one followed, relabelling keeps it
    kept = agent.relabel(states, actions, lengths, achieved.astype(float), np.random.default_rng(2))
    np.testing.assert_allclose(kept, achieved, atol=1e-6)


def test_the_ant_subgoal_is_qpos_15_within_hiros_ranges(agent):
    if agent.problem.obs_dim == 2:  # the rooms
        assert (agent.lo.actor.net[0].in_features, agent.hi.actor.net[-2].out_features) == (4, 2)
        return
    np.testing.assert_array_equal(agent.subgoal_bound[:4], [10, 10, 0.5, 1])
    assert len(agent.subgoal_bound) == 15 and agent.subgoal_bound[-1] == 0.3
    assert (agent.lo.actor.net[0].in_features, agent.hi.actor.net[-2].out_features) == (30 + 15, 15)


def test_hiro_variant_rejects_a_blocked_move_and_goes_on():
    problem = FAMILIES.get("rooms").problem(flat_task(load_task(TINY)).problem())
    s = np.array([[0.5, 0.5], [2.0, 2.0]])
    left, right = [1.0, np.pi], [1.0, 0.0]  # one unit left of (0.5, 0.5) leaves the grid: blocked
    moved, crashed = sim_step(problem, s, np.array([left, right]), reject=True)
    np.testing.assert_allclose(moved, [[0.5, 0.5], [3.0, 2.0]], atol=1e-12)  # the blocked state stays
    assert not crashed.any()
    _, crashed = problem.sim_step(s, np.array([left, right]))
    np.testing.assert_array_equal(crashed, [True, False])


def test_task_checks_for_hiro():
    text = TINY.read_text()
    assert load_task(TINY).learner_kind == "hiro"
    pairing = re.escape('learner.kind: "hiro" goes with algorithm = "hiro" only (this task\'s is \'flat\')')
    with pytest.raises(ValueError, match=pairing):
        parse_task(text.replace('algorithm = "hiro"', 'algorithm = "flat"').replace("[learner]",
                                                                                   '[learner]\nkind = "hiro"'))
    with pytest.raises(ValueError, match=re.escape('learner.env_variant: unknown value \'x\'; choose one of "avi"')):
        parse_task(text.replace("[learner]", '[learner]\nenv_variant = "x"'))
    with pytest.raises(ValueError, match=re.escape('learner.env_variant: ant tasks have no blocked moves')):
        parse_task(ant_tiny_text().replace("[learner]", '[learner]\nenv_variant = "hiro"'))


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    store = tmp_path_factory.mktemp("hiro-ref")
    out = run_cli("run", TINY, "--store", store, "--name", "ref")
    assert out.returncode == 0, out.stderr
    return store


def test_hiro_run_through_the_pool_fills_the_tables(reference):
    store = open_store(reference)
    ev = store.table("evaluations", run="ref")
    training = store.table("training", run="ref")
    assert list(ev.iteration) == [1, 2, 3]
    np.testing.assert_array_equal(ev.samples, training.groupby("round").steps.max().cumsum())
    assert (training.groupby("round").steps.max() >= 600).all()  # whole episodes past the budget
    assert np.isfinite(training.critic_loss.iloc[-5:]).all()  # both levels train


@pytest.mark.fault
def test_hiro_run_resumes_after_a_kill_with_identical_tables(reference, tmp_path):
    killed_and_resumed(TINY, tmp_path / "s", "r", "--checkpoint-steps", "200")
    assert_equal_tables(tmp_path / "s", "r", reference, "ref", ["evaluations", "training"])


@pytest.mark.fault
def test_hiro_runs_on_the_ant_through_the_pool_and_resumes(tmp_path):
    path = tmp_path / "ant_hiro.toml"
    path.write_text(ant_tiny_text())
    ev, training = run_tables(path, tmp_path / "ref")
    assert list(ev.iteration) == [1, 2] and ev.plan.unique().tolist() == ["start -> goal"]
    np.testing.assert_array_equal(ev.samples, training.groupby("round").steps.max().cumsum())
    assert (training.groupby("round").steps.max() >= 150).all() and (training.length <= 41).all()
    assert np.isfinite(training.critic_loss.iloc[-2:]).all() and (training.distance > 0).all()
    killed_and_resumed(path, tmp_path / "s", "r", "--checkpoint-steps", "50", train_jobs=1)
    assert_equal_tables(tmp_path / "s", "r", tmp_path / "ref", "ref", ["evaluations", "training"])


def test_show_draws_the_hiro_policy_on_the_task_it_ran(reference, tmp_path):
    assert_whole_task_map(reference, "ref", tmp_path / "map.png")
