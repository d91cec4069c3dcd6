"""The compiled rooms engine against the numpy engine: the same rollouts, to the last bits of the policy."""

import copy

import numpy as np
import pytest

from avi_orch.config import ConfigError
from avi_orch.families.rooms import RoomsProblem
from avi_orch.families.rooms_kernels import _blocked, _locate
from avi_orch.learners.ars import PerturbedPolicies
from avi_orch.learners.policy import MLPPolicy
from avi_orch.task import parse_task

SCALE = np.array([1.0, np.pi / 2])


def problem_pair(layout: str) -> tuple[RoomsProblem, RoomsProblem]:
    compiled = RoomsProblem(parse_task(f'name = "t"\n[env]\nlayout = "{layout}"\n').problem())
    numpy_engine = copy.copy(compiled)
    numpy_engine.engine = "numpy"
    assert compiled.engine == "compiled"
    return compiled, numpy_engine


@pytest.mark.parametrize("layout", ["nine-rooms", "nine-rooms-obstacle", "sixteen-rooms"])
def test_move_test_and_region_lookup_are_the_numpy_ones(layout):
    """Same arithmetic, so exactly the same answers, on moves that cross doors, walls and obstacles."""
    problem, _ = problem_pair(layout)
    g, regions = problem.geometry, problem.regions
    rng = np.random.default_rng(1)
    h, w = g.layout.extent
    s1 = rng.uniform([-1, -1], [h + 1, w + 1], size=(20_000, 2))
    s1[:5000] = rng.choice(np.concatenate(regions.centres).reshape(-1, 2), 5000) + rng.normal(0, 1.5, (5000, 2))
    s2 = s1 + rng.uniform(-1, 1, size=s1.shape)
    want = g.blocked(s1, s2)
    obstacles = g.obstacles if len(g.obstacles) else np.zeros((0, 2, 2))
    got = np.array([_blocked(a[0], a[1], b[0], b[1], 1.0 / g.partition, float(g.partition), float(g.room),
                             float(g.door_lo), float(g.door_hi), g.door_down, g.door_right, obstacles)
                    for a, b in zip(s1, s2, strict=True)])
    assert 0.05 < want.mean() < 0.95 and np.array_equal(got, want)
    located = np.array([_locate(p[0], p[1], regions._low_p, regions._high_p, regions.priority) for p in s2])
    assert (located >= 0).any() and np.array_equal(located, regions.locate(s2))


@pytest.mark.parametrize("layout", ["nine-rooms", "nine-rooms-obstacle"])
@pytest.mark.parametrize("keep_visited, include_final", [(True, False), (False, True)])
def test_compiled_rollouts_match_the_numpy_engine(layout, keep_visited, include_final):
    compiled, numpy_engine = problem_pair(layout)
    rng = np.random.default_rng(7)
    policy = MLPPolicy.initial((2, 30, 30, 2), SCALE, rng)
    policy.obs_mean, policy.obs_std = np.array([9.0, 8.0]), np.array([4.0, 5.0])
    for spread in (0.05, 1.0):  # near one policy (ARS) and far apart (long, door-crossing and crashing rollouts)
        for thetas in (policy.theta + spread * rng.standard_normal((60, policy.dim)), policy.theta[None]):
            actor = PerturbedPolicies(policy, thetas)
            starts = compiled.regions.sample_centre(1, 60, rng)
            a = compiled.option_rollouts(1, 3, actor, starts, rng, keep_visited, include_final)
            b = numpy_engine.option_rollouts(1, 3, actor, starts, rng, keep_visited, include_final)
            for field in ("steps", "final_region", "crashed"):
                assert np.array_equal(getattr(a, field), getattr(b, field)), field
            for field in ("final_states", "closest", "visited"):
                assert getattr(a, field).shape == getattr(b, field).shape
                np.testing.assert_allclose(getattr(a, field), getattr(b, field), rtol=0, atol=1e-9)
            assert a.visited.shape[0] == (a.steps.sum() if keep_visited else 0)
    assert a.steps.max() > 1


def test_actors_without_an_mlp_use_the_numpy_loop():
    compiled, numpy_engine = problem_pair("nine-rooms")
    rng = np.random.default_rng(0)
    starts = compiled.regions.sample_centre(1, 30, rng)

    def east(obs, rows=None):
        return np.tile([1.0, np.pi / 2], (len(obs), 1))

    a = compiled.option_rollouts(1, 3, east, starts, rng)
    b = numpy_engine.option_rollouts(1, 3, east, starts, rng)
    assert np.array_equal(a.final_states, b.final_states) and np.array_equal(a.steps, b.steps)


def test_engine_is_an_env_setting():
    spec = parse_task('name = "t"\n').problem()
    assert spec["engine"] == "compiled"
    # the numpy engine computes what every earlier key computed: it keeps their identities
    assert "engine" not in parse_task('name = "t"\n[env]\nengine = "numpy"\n').problem()
    with pytest.raises(ConfigError, match=r"env\.engine"):
        parse_task('name = "t"\n[env]\nengine = "fast"\n')
