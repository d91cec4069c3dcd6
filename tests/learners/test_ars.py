import numpy as np

from avi_orch.envs import RoomsGeometry, builtin_layout
from avi_orch.learners import ars as ars_module
from avi_orch.learners.ars import ARSConfig, RunningStats, train_ars
from avi_orch.learners.policy import MLPPolicy
from avi_orch.regions import doorway_regions
from avi_orch.rollouts import option_rollouts

SCALE = np.array([1.0, np.pi / 2])


def success_rate(policy, geometry, regions, source, target, rng):
    starts = regions.sample_centre(source, 200, rng)
    ro = option_rollouts(geometry, regions, source, regions.regions[target].centre, policy, policy.theta[None],
                         starts, 20)
    return (ro.final_region == target).mean()


def test_ars_improves_a_simple_edge():
    layout = builtin_layout("nine-rooms")
    geometry, regions = RoomsGeometry(layout), doorway_regions(layout)
    rng = np.random.default_rng(4)
    policy = MLPPolicy.initial((2, 30, 30, 2), SCALE, rng)
    before = success_rate(policy, geometry, regions, 1, 3, np.random.default_rng(0))
    cfg = ARSConfig(iterations=40)
    policy, samples = train_ars(policy, cfg, geometry, regions, 1, 3, lambda n, r: regions.sample_centre(1, n, r),
                                rng, 20, 0.99)
    after = success_rate(policy, geometry, regions, 1, 3, np.random.default_rng(0))
    assert before < 0.2 and after > 0.8
    assert 40 * 60 <= samples <= 40 * 60 * 21


def test_ars_counts_every_perturbation_step(monkeypatch):
    layout = builtin_layout("four-rooms")
    geometry, regions = RoomsGeometry(layout), doorway_regions(layout)
    seen = []

    def counting(*args, **kwargs):
        ro = option_rollouts(*args, **kwargs)
        assert len(ro.steps) == 2 * 7  # all 2N perturbed policies in one batched rollout
        seen.append(int(ro.steps.sum()))
        return ro

    monkeypatch.setattr(ars_module, "option_rollouts", counting)
    rng = np.random.default_rng(0)
    policy = MLPPolicy.initial((2, 8, 2), SCALE, rng)
    _, samples = train_ars(policy, ARSConfig(iterations=5, directions=7, top=3), geometry, regions, 0, 1,
                           lambda n, r: regions.sample_centre(0, n, r), rng, 20, 0.99)
    assert len(seen) == 5 and samples == sum(seen)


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
