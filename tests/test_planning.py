import numpy as np
import pytest

from avi_orch.planning import ADP, greedy_policy, plan_path, value_iteration


def chain_adp():
    """0 -> {1 (safe, slow), 2 (risky, fast)}; 1 -> 3 (goal); 2 -> 3 (goal). Known closed form."""
    edges = [[1, 2], [3], [3], []]
    adp = ADP.empty(edges)
    # rows: (0,0)->1, (0,1)->2, (1,0)->3, (2,0)->3 ; column 4 is "none"
    adp.P[0, 1] = 0.9
    adp.P[1, 2] = 0.5
    adp.P[1, 4] = 0.45
    adp.R[2] = 0.8
    adp.R[3] = 0.95
    return edges, adp


def test_value_iteration_known_answer():
    edges, adp = chain_adp()
    values, _ = value_iteration(adp, sweeps=500)
    # V(1) = 0.8, V(2) = 0.95, V(0) = max(0.9 * 0.8, 0.5 * 0.95) = 0.72
    np.testing.assert_allclose(values, [0.72, 0.8, 0.95, 0.0, 0.0])
    policy = greedy_policy(adp, values)
    assert policy.tolist() == [0, 0, 0, -1, -1]
    assert plan_path(policy, edges, 0) == [0, 1, 3]


def test_ties_pick_the_lowest_option_and_v_min_floors_values():
    edges = [[1, 2], [], []]
    adp = ADP.empty(edges)
    adp.R[:] = 0.3
    values, _ = value_iteration(adp, sweeps=10, v_min=-1)
    assert greedy_policy(adp, values)[0] == 0
    adp.R[:] = -5.0
    values, _ = value_iteration(adp, sweeps=10, v_min=-1)
    assert values[0] == -1.0


def test_tolerance_stops_early_with_the_same_values():
    _, adp = chain_adp()
    full, n_full = value_iteration(adp, sweeps=500)
    early, n_early = value_iteration(adp, sweeps=500, tolerance=1e-12)
    assert n_full == 500 and n_early < 10
    np.testing.assert_allclose(full, early)


def test_adp_frame_round_trip():
    edges, adp = chain_adp()
    names = ["a", "b", "c", "g"]
    back = ADP.from_frame(adp.to_frame(names), names, edges)
    np.testing.assert_array_equal(back.P, adp.P)
    np.testing.assert_array_equal(back.R, adp.R)


@pytest.mark.parametrize("seed", range(5))
def test_self_loops_converge(seed):
    rng = np.random.default_rng(seed)
    edges = [[0, 1], [2], []]
    adp = ADP.empty(edges)
    adp.P[:, :3] = rng.uniform(0, 0.3, size=(3, 3))
    adp.R[:] = rng.uniform(0, 1, size=3)
    values, _ = value_iteration(adp, sweeps=2000)
    q = adp.R + adp.P @ values
    assert values[0] == pytest.approx(max(q[0], q[1]))


@pytest.mark.parametrize("seed", range(5))
def test_segment_max_gives_the_values_of_the_per_option_scatter(seed):
    """value_iteration's reduceat over each region's options is region_max (np.maximum.at), bit for bit."""
    from avi_orch.planning import q_values, region_max

    rng = np.random.default_rng(seed)
    k = 12
    edges = [sorted(rng.choice([t for t in range(k) if t != q], size=rng.integers(0, 4), replace=False).tolist())
             for q in range(k)]
    adp = ADP.empty(edges)
    adp.P[:] = rng.uniform(0, 1, adp.P.shape) * (rng.uniform(size=adp.P.shape) < 0.3) / 3
    adp.R[:] = rng.uniform(-0.5, 1, adp.R.shape)
    values = np.zeros(adp.n_states)
    for _ in range(200):
        values = region_max(adp.source, q_values(adp, values), adp.n_states, -1.0)
    got, sweeps = value_iteration(adp, sweeps=200, v_min=-1.0)
    assert sweeps == 200 and np.array_equal(got, values)
