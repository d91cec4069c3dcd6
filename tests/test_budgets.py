"""Adaptive budgets (avi.stop_success): the stop rule, the reallocation, and resume with them on."""

import subprocess
from types import SimpleNamespace

import numpy as np
import pandas as pd
import pytest

from avi_orch import open_store
from avi_orch.budgets import Budgets
from avi_orch.learners.ars import ARSConfig, train_ars
from avi_orch.learners.base import StopRule
from avi_orch.learners.policy import MLPPolicy

from .conftest import JOBS
from .learners.test_ars import SCALE, rooms_problem
from .test_resume import cli, job_files, run_cli, sigkill_coordinator, wait_for

ADAPTIVE = (JOBS / "four_rooms_tiny.toml").read_text().replace(
    "rounds = 3\n", "rounds = 4\nstop_success = 0.8\nstop_window = 60\n", 1)


def test_stop_rule_needs_a_full_window_and_a_good_prior():
    rule = StopRule(0.8, 4)
    assert not rule.reached(np.array([1.0, 1.0, 1.0]))  # the window is not full yet
    assert rule.reached(np.array([0.0, 1.0, 1.0, 1.0, 1.0]))  # only the last 4 count
    assert not rule.reached(np.array([1.0, 0.0, 1.0, 1.0]))
    assert not StopRule(0.8, 4, prior=0.5).reached(np.ones(10))  # last round's estimate was poor
    assert StopRule(0.8, 4, prior=0.9).reached(np.ones(10))


def test_ars_ends_its_round_once_the_rule_holds():
    problem = rooms_problem("nine-rooms")
    rng = np.random.default_rng(4)
    policy = MLPPolicy.initial((2, 30, 30, 2), SCALE, rng)
    cfg = ARSConfig(iterations=200)
    _, progress = train_ars(policy, cfg, problem, 1, 3, lambda n, r: problem.regions.sample_centre(1, n, r), rng,
                            stop=StopRule(0.9, 120))
    assert 2 <= progress.iteration < 200
    last = progress.trace["success"][progress.iteration - 2:progress.iteration]
    assert last.mean() >= 0.9  # the last two iterations' 120 rollouts met the rule
    before = progress.trace["success"][max(0, progress.iteration - 3):progress.iteration - 1]
    assert progress.iteration == 2 or before.mean() < 0.9  # and it stopped at the first such iteration


def test_unused_budget_goes_to_learning_options_on_the_plan_first():
    avi = SimpleNamespace(stop_success=0.9, stop_window=10, reallocate=True, reallocate_order="plan",
                          stop_scope="option")
    budgets = Budgets(avi, {"iterations": 100, "top": 5}, "iterations", 5)
    assert budgets.learner(0) == {"iterations": 100, "top": 5}
    # options 0 and 1 stopped after 20 and 50 iterations: 130 left over; 2, 3, 4 kept learning
    metas = [{"used": 20, "stopped_early": True}, {"used": 50, "stopped_early": True},
             {"used": 100, "stopped_early": False}, {"used": 100, "stopped_early": False}, {}]
    budgets.next_round(metas, plan=[0, 3, 2], success=[0.95, 0.9, 0.2, np.nan, None])
    assert budgets.extra == [0, 0, 30, 100, 0]  # plan order: option 3 first (capped at one budget), then 2
    assert budgets.pool == 0
    assert budgets.learner(3) == {"iterations": 200, "top": 5}
    assert budgets.stop(0) == {"stop": {"success": 0.9, "window": 10, "prior": 0.95}}
    assert budgets.stop(3)["stop"]["prior"] is None  # no estimate of it: the rule alone decides
    off = Budgets(SimpleNamespace(stop_success=0.0, stop_window=10, reallocate=True, reallocate_order="plan",
                                  stop_scope="option"),
                  {"iterations": 100},
                  "iterations", 2)
    assert not off.on and off.stop(0) == {}  # the paper's setting: no stop rule in any job's identity


def test_weakest_first_gives_the_pool_to_the_plan_option_of_lowest_estimated_success():
    avi = SimpleNamespace(stop_success=0.9, stop_window=10, reallocate=True, reallocate_order="weakest",
                          stop_scope="option")
    budgets = Budgets(avi, {"steps": 100}, "steps", 5)
    # 0 and 1 stopped (150 left over); the plan 0 → 3 → 2 → 4 has 3, 2, 4 still learning
    metas = [{"used": 20, "stopped_early": True}, {"used": 30, "stopped_early": True},
             {"used": 100, "stopped_early": False}, {"used": 100, "stopped_early": False},
             {"used": 100, "stopped_early": False}]
    budgets.next_round(metas, plan=[0, 3, 2, 4], success=[0.95, 0.9, 0.1, 0.6, 0.1])
    assert budgets.extra == [0, 0, 100, 0, 50]  # 2 and 4 tie at 0.1: plan order between them; 3 gets nothing
    plan_order = Budgets(SimpleNamespace(**vars(avi) | {"reallocate_order": "plan"}), {"steps": 100}, "steps", 5)
    plan_order.next_round(metas, plan=[0, 3, 2, 4], success=[0.95, 0.9, 0.1, 0.6, 0.1])
    assert plan_order.extra == [0, 0, 50, 100, 0]  # the documented default: plan order
    unknown = Budgets(avi, {"steps": 100}, "steps", 3)
    unknown.next_round([{"used": 10, "stopped_early": True}, {"used": 100}, {"used": 100}], plan=[0, 1, 2],
                       success=[0.95, 0.5, np.nan])
    assert unknown.extra == [0, 0, 90]  # no estimate counts as 0: the option never measured goes first


def test_a_task_scope_stop_rule_asks_each_plan_option_for_its_share_of_the_target():
    avi = SimpleNamespace(stop_success=0.81, stop_window=10, reallocate=True, reallocate_order="weakest",
                          stop_scope="task")
    budgets = Budgets(avi, {"iterations": 100}, "iterations", 4)
    assert budgets.stop(0)["stop"]["success"] == 0.81  # round 1: no plan yet
    budgets.next_round([{"used": 100}] * 4, plan=[0, 2], success=[0.95, 0.5, 0.85, None])
    assert budgets.stop(0) == {"stop": {"success": 0.9, "window": 10, "prior": 0.95}}  # 0.9 * 0.9 = 0.81
    assert budgets.stop(2)["stop"]["success"] == 0.9 and budgets.stop(1)["stop"]["success"] == 0.81
    assert budgets.copy().stop(2) == budgets.stop(2)


@pytest.mark.fault
def test_adaptive_run_spends_fewer_samples_and_resumes_identically(tmp_path, tiny_reference):
    task = tmp_path / "adaptive.toml"
    task.write_text(ADAPTIVE)
    ref = run_cli("run", task, "--store", tmp_path / "ref", "--name", "a")
    assert ref.returncode == 0, ref.stderr
    store = open_store(tmp_path / "ref")
    # the faithful rule: the session's tiny run, the same task without stop_success, 3 rounds
    adaptive_ev, faithful_ev = store.table("evaluations", run="a"), open_store(tiny_reference).table("evaluations")
    assert len(faithful_ev) == 3 and adaptive_ev.samples.iloc[2] < faithful_ev.samples.iloc[2]
    trained = store.table("jobs", run="a").query("kind == 'train'")
    assert len(trained) == 3 * 4

    # killed during round 2's training, resumed: the same jobs and tables as the uninterrupted run
    store_path = tmp_path / "killed"
    proc = subprocess.Popen(cli("run", task, "--store", store_path, "--name", "a", "--checkpoint-every", "5"),
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    wait_for(lambda: len(job_files(store_path, "a", "train")) >= 4, proc)
    sigkill_coordinator(proc)
    out = run_cli("resume", "a", "--store", store_path)
    assert out.returncode == 0, out.stderr
    resumed = open_store(store_path)
    for name in ("evaluations", "adp", "plans"):
        want = store.table(name, run="a").drop(columns=["wall_seconds", "run"], errors="ignore")
        got = resumed.table(name, run="a").drop(columns=["wall_seconds", "run"], errors="ignore")
        pd.testing.assert_frame_equal(got.reset_index(drop=True), want.reset_index(drop=True))
    assert set(resumed.table("catalog", run="a").key) == set(store.table("catalog", run="a").key)
