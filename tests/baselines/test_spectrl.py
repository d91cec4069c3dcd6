"""The SpectRL baseline: routes, its monitor on hand-made traces, the shaped objective, and runs."""

import re

import numpy as np
import pandas as pd
import pytest

from avi_orch import open_store
from avi_orch.baselines.flat import flat_task
from avi_orch.baselines.specs import REFERENCE_SPECS, parse_routes
from avi_orch.baselines.spectrl import Monitor
from avi_orch.task import load_task, parse_task

from ..conftest import JOBS, derived_task
from ..test_figures import assert_whole_task_map
from ..test_resume import assert_equal_tables, killed_and_resumed, run_cli, run_tables

TINY = JOBS / "four_rooms_spectrl_tiny.toml"
TWO_ROUTES = "9,4 14,9 | 9,14 14,9"


def test_routes_parse_and_bad_ones_say_what_to_write():
    assert parse_routes(TWO_ROUTES) == [[(9.0, 4.0), (14.0, 9.0)], [(9.0, 14.0), (14.0, 9.0)]]
    with pytest.raises(ValueError, match=r"route 2: '9;14' is not a point; write x,y"):
        parse_routes("9,4 | 9;14")
    with pytest.raises(ValueError, match="route 2 is empty"):
        parse_routes("9,4 |  ")


def test_the_reference_specs_with_q14_fixed():
    nine = Monitor.from_routes(parse_routes(REFERENCE_SPECS["nine-rooms"]))
    assert nine.n_states == 1 + 1 + 3 + 4  # (9,4) shared, then 3 + 4 goals per branch (the goal twice)
    assert nine.final.sum() == 2 and nine.depth.max() == 5
    sixteen = parse_routes(REFERENCE_SPECS["sixteen-rooms"])
    assert sixteen[1][-2] == (34.0, 29.0)  # Q14: the reference passed 34.0, 29.0 as goal and err
    assert Monitor.from_routes(sixteen).n_states == 1 + 2 + 4 + 5  # (9,4) and (19,4) shared


def test_monitor_steps_on_a_hand_made_trace():
    m = Monitor.from_routes(parse_routes(TWO_ROUTES))
    assert m.n_states == 5 and m.n_choices == 3
    trace = np.array([[4.0, 9.0], [8.5, 4.2], [12.0, 6.0], [14.2, 9.1]])
    q, reg = np.array([0]), np.array([1.0])
    seen = []
    for s in trace:
        q, reg = m.step(s[None], q, reg, None, 1.0)  # greedy: move on as soon as a goal is reached
        seen.append((int(q[0]), round(float(reg[0]), 6)))
    assert seen == [(0, 1.0), (1, 0.5), (1, 0.5), (2, 0.5)]  # the register: the smallest margin (0.5, 0.8)
    assert m.final[2] and not m.final[1]


def test_the_policy_picks_the_transition_and_the_first_enabled_one_from_there_is_taken():
    m = Monitor.from_routes(parse_routes(TWO_ROUTES))
    near_lower = np.array([[9.2, 4.1]])  # inside reach of (9,4) only
    scores = {"stay": [1.0, 0.0, 0.0], "lower": [0.0, 1.0, 0.0], "upper": [0.0, 0.0, 1.0]}
    got = {k: int(m.step(near_lower, np.array([0]), np.array([1.0]), np.array([v]), 1.0)[0][0])
           for k, v in scores.items()}
    # upper is not enabled; after it, cyclically, comes "stay"
    assert got == {"stay": 0, "lower": 1, "upper": 0}


def test_shaped_objective_values_a_state_by_its_monitor_level_and_nearest_goal():
    m = Monitor.from_routes(parse_routes(TWO_ROUTES))
    v = m.shaped(np.array([[4.0, 9.0], [13.0, 8.5]]), np.array([0, 1]), np.array([1.0, 0.5]), 1.0, 7.0)
    # root: best margin 1 - 5 to either door, 2 levels below a leaf; state 1: min(0.5, 1 - 1) one level below
    np.testing.assert_allclose(v, [-4.0 - 14.0, 0.0 - 7.0])


def test_task_checks_for_spectrl():
    text = TINY.read_text()
    assert load_task(TINY).learner.spec == TWO_ROUTES
    nine = parse_task('name = "n"\nalgorithm = "spectrl"\n[regions]\ninitial = "door(0,0)-(0,1)"\n'
                      'goal = "door(2,2)-(1,2)"\n')
    assert nine.learner.spec == REFERENCE_SPECS["nine-rooms"]  # the default, made explicit
    no_spec = re.escape("learner.spec: no reference spec for 'four-rooms'; give the routes")
    with pytest.raises(ValueError, match=no_spec):
        parse_task(text.replace('spec = "9,4 14,9 | 9,14 14,9"', ""))
    pairing = re.escape('learner.kind: "spectrl" goes with algorithm = "spectrl" only (this task\'s is \'a-avi\')')
    with pytest.raises(ValueError, match=pairing):
        parse_task(text.replace('algorithm = "spectrl"', 'algorithm = "a-avi"').replace("[learner]",
                                                                                       '[learner]\nkind = "spectrl"'))
    own = re.escape('learner.kind: algorithm = "spectrl" trains with its own learner, not \'ars\'; remove learner.kind')
    with pytest.raises(ValueError, match=own):  # the message names the value the file holds
        parse_task(text.replace("[learner]", '[learner]\nkind = "ars"'))
    with pytest.raises(ValueError, match=r"learner.spec: route 1: '9,x' is not a point"):
        parse_task(text.replace('spec = "9,4 14,9 | 9,14 14,9"', 'spec = "9,x"'))
    ant = parse_task((JOBS / "ant_maze_spectrl.toml").read_text().replace('spec = "14,2 14,14 0,16"', 'spec = ""')
                     .replace('maze = "AntMaze"', 'maze = "AntPush"'))
    assert ant.learner.spec == REFERENCE_SPECS["AntPush"] == "-9.5,9.5 -2,9.5 0,19"  # the maze's, made explicit


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    store = tmp_path_factory.mktemp("spectrl-ref")
    out = run_cli("run", TINY, "--store", store, "--name", "ref")
    assert out.returncode == 0, out.stderr
    return store


def test_spectrl_run_learns_through_the_pool_and_fills_the_tables(reference):
    store = open_store(reference)
    ev = store.table("evaluations", run="ref")
    training = store.table("training", run="ref")
    assert list(ev.iteration) == [1, 2, 3] and ev.estimated_value.isna().all()
    np.testing.assert_array_equal(ev.samples, training.groupby("round").samples.max().cumsum())
    # the objective climbs the monitor's levels: the last round's best beats the first iteration's
    assert training.objective_max.iloc[-20:].max() > training.objective_max.iloc[0]
    assert set(training.step_size) <= {0.2, 0.1, 0.05}


@pytest.mark.fault
def test_spectrl_run_resumes_after_a_kill_mid_training_with_identical_tables(reference, tmp_path):
    killed_and_resumed(TINY, tmp_path / "s", "r", "--checkpoint-every", "3")
    assert_equal_tables(tmp_path / "s", "r", reference, "ref", ["evaluations", "training"])


def test_spectrl_checkpoint_resume_is_bit_identical(tmp_path, monkeypatch):
    from avi_orch import stages
    from avi_orch.baselines.spectrl import SpectRL
    from avi_orch.stages import JobSpec
    from avi_orch.store import read_payload

    task = flat_task(load_task(TINY))  # what the spectrl graph's train jobs see
    config = {"problem": task.problem(), "seed": 0, "source": 0, "target": 1, "round": 1, "start_sampling": "centre",
              "learner": task.learner_config() | {"iterations": 12}}
    spec = JobSpec("train", "cd" * 16, "cd" * 16, str(tmp_path), config, {"policy": None, "distribution": None},
                   "rooms", "spectrl", checkpoint_every=4)
    (tmp_path / "checkpoints").mkdir()
    first = stages.execute(spec)
    assert not first.error, first.error
    uninterrupted, stats_a = read_payload(tmp_path, first.ref), read_payload(tmp_path, first.companions[0])

    real_save, calls = SpectRL._maybe_save, []

    def save_then_die(self, job, state, rng):
        saved = real_save(self, job, state, rng)
        calls.append(saved)
        if sum(calls) == 2:
            raise KeyboardInterrupt  # dies right after its checkpoint at iteration 8
        return saved

    monkeypatch.setattr(SpectRL, "_maybe_save", save_then_die)
    with pytest.raises(KeyboardInterrupt):
        stages.STAGES["train"].run(spec)
    monkeypatch.setattr(SpectRL, "_maybe_save", real_save)
    second = stages.execute(spec)
    assert second.meta["resumed_from_iteration"] == 8
    assert second.meta["samples"] == first.meta["samples"]
    pd.testing.assert_frame_equal(stats_a, read_payload(tmp_path, second.companions[0]))
    resumed = read_payload(tmp_path, second.ref)
    assert uninterrupted.keys() == resumed.keys()
    for k, v in uninterrupted.items():
        assert np.array_equal(np.asarray(v, float), np.asarray(resumed[k], float), equal_nan=True), k


@pytest.mark.parametrize("greedy", [False, True])
def test_compiled_product_rollouts_match_the_numpy_ones(greedy):
    """The kernel (env.engine = "compiled", the default) against the numpy version, with goals near the
    start so that random policies take transitions of every kind."""
    from avi_orch.baselines.spectrl import MonitorPolicies, network_size, product_rollouts
    from avi_orch.families import FAMILIES
    from avi_orch.learners.policy import MLPPolicy

    monitor = Monitor.from_routes(parse_routes("4,8.4 4.6,9.2 3.7,8.9 | 3.4,9.5 4,10 | 4.5,8.2 5,9"))
    sizes = (3, 30, 30, 2 + monitor.n_choices)
    b = 70
    thetas = np.random.default_rng(0).normal(size=(b, monitor.n_states * network_size(sizes))) * 0.5
    mlp = MLPPolicy(sizes, np.array([1.0, np.pi / 2] + [1.0] * monitor.n_choices), np.zeros(0),
                    np.array([10.0, 10.0, 0.5]), np.array([5.0, 5.0, 0.3]))
    starts = np.random.default_rng(1).uniform([3.5, 8.5], [4.5, 9.5], size=(b, 2))
    spec = flat_task(parse_task('name = "n"\nalgorithm = "spectrl"\n[regions]\ninitial = "door(0,0)-(0,1)"\n'
                                'goal = "door(2,2)-(1,2)"\n')).problem()
    got = {}
    for engine in ("numpy", "compiled"):
        problem = FAMILIES.get("rooms").problem(spec | {"engine": engine})
        got[engine] = product_rollouts(problem, monitor, MonitorPolicies(mlp, monitor.n_states, thetas), starts,
                                       1.0, greedy, 7.0, keep_visited=True, visit_rows=60)
    a, c = got["numpy"], got["compiled"]
    assert 0.1 < a.satisfied.mean() < 0.9 and a.crashed.any()
    for field in ("satisfied", "reached", "crashed", "steps"):
        np.testing.assert_array_equal(getattr(a, field), getattr(c, field), err_msg=field)
    np.testing.assert_allclose(a.objective, c.objective, rtol=0, atol=1e-9)
    np.testing.assert_allclose(a.visited, c.visited, rtol=0, atol=1e-9)  # the policy's sums differ in order only


@pytest.mark.fault
def test_spectrl_runs_on_the_ant_through_the_pool_and_resumes(tmp_path):
    """The reference's ant settings at tiny budgets: the policy sees the ant's 30 observations and the
    register, the monitor the torso's position; a kill mid-training resumes to identical tables."""
    path = tmp_path / "ant_spectrl.toml"
    path.write_text(derived_task("ant_maze_spectrl.toml", [
        "env.horizon=30", "learner.iterations=3", "learner.directions=4", "learner.top=2", "learner.hidden=[16, 16]",
        "learner.test_rollouts=2", "avi.rounds=2", "evaluation.episodes=4", "learner.spec='0.5,0.5 14,2'"]))
    ev, training = run_tables(path, tmp_path / "ref")
    assert list(ev.iteration) == [1, 2] and ev.plan.unique().tolist() == ["start -> goal"]
    np.testing.assert_array_equal(ev.samples, training.groupby("round").samples.max().cumsum())
    # no collisions on the ant and the goal out of reach: each iteration's 2N = 8 rollouts run 31 steps
    assert training.groupby("round").samples.max().tolist() == [3 * 8 * 31] * 2
    assert np.isfinite(training[["objective_mean", "objective_max"]].to_numpy()).all()
    killed_and_resumed(path, tmp_path / "s", "r", "--checkpoint-every", "1", train_jobs=1)
    assert_equal_tables(tmp_path / "s", "r", tmp_path / "ref", "ref", ["evaluations", "training"])


def test_show_draws_the_spectrl_policy_on_the_task_it_ran(reference, tmp_path):
    assert_whole_task_map(reference, "ref", tmp_path / "map.png")
