"""The HIRO baseline: goal relabelling on a known batch, HIRO's rooms variant, and runs."""

import re

import numpy as np
import pytest
import torch

from avi_orch import open_store
from avi_orch.baselines.flat import flat_task
from avi_orch.baselines.hiro import Agent, _env_step
from avi_orch.families import FAMILIES
from avi_orch.task import load_task, parse_task

from ..conftest import JOBS
from ..test_resume import assert_equal_tables, killed_and_resumed, run_cli

TINY = JOBS / "four_rooms_hiro_tiny.toml"


@pytest.fixture(scope="module")
def agent():
    task = flat_task(load_task(TINY))
    return Agent(FAMILIES.get("rooms").problem(task.problem()), task.learner, 0)


def test_relabelling_finds_the_subgoal_the_low_level_was_following(agent):
    """Actions made by the current low level under the subgoal s_c - s_0 (followed along the segment):
    whatever subgoal was stored, relabelling returns that one; segments cut short are masked."""
    rng = np.random.default_rng(0)
    b, c = 16, agent.cfg.subgoal_every
    states = rng.uniform(2, 8, size=(b, c + 1, 2)).astype(np.float32)
    lengths = np.full(b, c)
    lengths[:4] = 3  # the episode ended 3 steps into the segment
    achieved = states[np.arange(b), lengths] - states[:, 0]
    goals_along = achieved[:, None] + states[:, :1] - states[:, :c]  # g_i = g_0 + s_0 - s_i
    obs = np.concatenate([states[:, :c], goals_along], axis=-1)
    with torch.no_grad():
        actions = agent.lo.actor(torch.from_numpy(obs.reshape(-1, 4))).numpy().reshape(b, c, 2)
    actions[:4, 3:] = 99.0  # after the end: never compared
    stored = rng.uniform(-8, 8, size=(b, 2))
    got = agent.relabel(states, actions, lengths, stored, np.random.default_rng(1))
    np.testing.assert_allclose(got, np.clip(achieved, -8, 8), atol=1e-6)
    # with the stored subgoal the one followed, relabelling keeps it
    kept = agent.relabel(states, actions, lengths, achieved.astype(float), np.random.default_rng(2))
    np.testing.assert_allclose(kept, achieved, atol=1e-6)


def test_hiro_variant_rejects_a_blocked_move_and_goes_on():
    problem = FAMILIES.get("rooms").problem(flat_task(load_task(TINY)).problem())
    s = np.array([[0.5, 0.5], [2.0, 2.0]])
    left, right = [1.0, np.pi], [1.0, 0.0]  # one unit left of (0.5, 0.5) leaves the grid: blocked
    moved, crashed = _env_step(problem, s, np.array([left, right]), "hiro")
    np.testing.assert_allclose(moved, [[0.5, 0.5], [3.0, 2.0]], atol=1e-12)  # the blocked state stays
    assert not crashed.any()
    _, crashed = _env_step(problem, s, np.array([left, right]), "avi")
    np.testing.assert_array_equal(crashed, [True, False])


def test_task_checks_for_hiro():
    text = TINY.read_text()
    assert load_task(TINY).learner_kind == "hiro"
    pairing = re.escape('learner.kind: "hiro" goes with algorithm = "hiro" and only with it')
    with pytest.raises(ValueError, match=pairing):
        parse_task(text.replace('algorithm = "hiro"', 'algorithm = "flat"').replace("[learner]",
                                                                                   '[learner]\nkind = "hiro"'))
    with pytest.raises(ValueError, match=re.escape('learner.env_variant: unknown value \'x\'; choose one of "avi"')):
        parse_task(text.replace("[learner]", '[learner]\nenv_variant = "x"'))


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


def test_hiro_run_resumes_after_a_kill_with_identical_tables(reference, tmp_path):
    killed_and_resumed(TINY, tmp_path / "s", "r", "--checkpoint-steps", "200")
    assert_equal_tables(tmp_path / "s", "r", reference, "ref", ["evaluations", "training"])
