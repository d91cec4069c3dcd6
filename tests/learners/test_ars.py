import numpy as np

from avi_orch.families.rooms import RoomsProblem
from avi_orch.learners.ars import ARSConfig, PerturbedPolicies, RunningStats, statistics, train_ars
from avi_orch.learners.policy import MLPPolicy
from avi_orch.task import parse_task

SCALE = np.array([1.0, np.pi / 2])


def rooms_problem(layout: str) -> RoomsProblem:
    return RoomsProblem(parse_task(f'name = "t"\n[env]\nlayout = "{layout}"\n').problem())


def success_rate(policy, problem, source, target, rng):
    starts = problem.regions.sample_centre(source, 200, rng)
    ro = problem.option_rollouts(source, target, PerturbedPolicies(policy, policy.theta[None]), starts, rng)
    return (ro.final_region == target).mean()


def test_ars_improves_a_simple_edge():
    problem = rooms_problem("nine-rooms")
    rng = np.random.default_rng(4)
    policy = MLPPolicy.initial((2, 30, 30, 2), SCALE, rng)
    before = success_rate(policy, problem, 1, 3, np.random.default_rng(0))
    cfg = ARSConfig(iterations=40)
    policy, progress = train_ars(policy, cfg, problem, 1, 3, lambda n, r: problem.regions.sample_centre(1, n, r),
                                 rng)
    after = success_rate(policy, problem, 1, 3, np.random.default_rng(0))
    assert before < 0.2 and after > 0.8
    assert 40 * 60 <= progress.samples <= 40 * 60 * 21
    stats = statistics(progress)
    assert stats.iteration.tolist() == list(range(1, 41))  # one statistics row per iteration
    assert stats.samples.iloc[-1] == progress.samples and stats.success.iloc[-1] > stats.success.iloc[0]


def test_ars_counts_every_perturbation_step(monkeypatch):
    problem = rooms_problem("four-rooms")
    seen = []
    real = problem.option_rollouts

    def counting(*args, **kwargs):
        ro = real(*args, **kwargs)
        assert len(ro.steps) == 2 * 7  # all 2N perturbed policies in one batched rollout
        seen.append(int(ro.steps.sum()))
        return ro

    monkeypatch.setattr(problem, "option_rollouts", counting)
    rng = np.random.default_rng(0)
    policy = MLPPolicy.initial((2, 8, 2), SCALE, rng)
    _, progress = train_ars(policy, ARSConfig(iterations=5, directions=7, top=3), problem, 0, 1,
                            lambda n, r: problem.regions.sample_centre(0, n, r), rng)
    assert len(seen) == 5 and progress.samples == sum(seen)


def test_normaliser_is_per_dimension():
    stats = RunningStats(2)
    x = np.array([[0.0, 10.0], [2.0, 30.0]])
    stats.push(x)
    mean, std = stats.mean_std()
    np.testing.assert_allclose(mean, [1.0, 20.0])  # the reference (Q1) gave 21 to both dimensions
    np.testing.assert_allclose(std, [1.0, 10.0])


def test_policy_state_dict_round_trip():
    rng = np.random.default_rng(0)
    policy = MLPPolicy.initial((2, 30, 30, 2), SCALE, rng)
    policy.obs_mean = np.array([1.0, 2.0])
    back = MLPPolicy.from_state_dict(policy.state_dict())
    states = rng.uniform(0, 30, size=(5, 2))
    np.testing.assert_array_equal(back.act(states), policy.act(states))
    assert policy.state_dict()["0.weight"].shape == (30, 2)  # nn.Linear layout


def test_reference_normaliser_shares_one_shift_and_scale():
    """Q1 as the code has it: every dimension gets mean s0 + mean s1 and sqrt(mean s0² + mean s1²)."""
    from avi_orch.learners.ars import ReferenceStats

    stats = ReferenceStats(2)
    x = np.array([[1.0, 10.0], [3.0, 20.0]])
    stats.push(x[:1])
    stats.push(x[1:])
    mean, std = stats.mean_std()
    np.testing.assert_allclose(mean, [17.0, 17.0])  # (1 + 3)/2 + (10 + 20)/2
    np.testing.assert_allclose(std, np.sqrt([(1 + 9) / 2 + (100 + 400) / 2] * 2))
    problem = rooms_problem("four-rooms")
    rng = np.random.default_rng(0)
    policy = MLPPolicy.initial((2, 8, 2), SCALE, rng)
    policy, progress = train_ars(policy, ARSConfig(iterations=3, directions=4, top=2, normalization="reference"),
                                 problem, 0, 1, lambda n, r: problem.regions.sample_centre(0, n, r), rng)
    assert isinstance(progress.stats, ReferenceStats)
    assert policy.obs_mean[0] == policy.obs_mean[1] and policy.obs_std[0] == policy.obs_std[1]
