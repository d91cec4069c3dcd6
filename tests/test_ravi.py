"""R-AVI: bounds, robust value iteration, Theorem 3.1, and transfer from stored options."""

import numpy as np
import pytest
from click.testing import CliRunner
from hypothesis import given, settings
from hypothesis import strategies as st

from avi_orch import Store, open_store
from avi_orch.cli import main
from avi_orch.learners.policy import MLPPolicy
from avi_orch.planning import ADP, value_iteration
from avi_orch.ravi import ADPBounds, Guarantee, conservative_policy, guarantee, robust_value_iteration
from avi_orch.runs import RunError, fit_options
from avi_orch.stages import STAGES, JobSpec
from avi_orch.store import write_payload
from avi_orch.task import load_task, parse_task

from .conftest import JOBS

GAMMA = 0.99


def constant_policy(v: float, theta: float) -> MLPPolicy:
    """A policy whose action is (v, θ) everywhere: zero weights, output bias = atanh(action / scale)."""
    scale = np.array([1.0, np.pi / 2])
    policy = MLPPolicy.initial((2, 4, 2), scale, np.random.default_rng(0))
    policy.theta[:] = 0.0
    policy.theta[-2:] = np.arctanh(np.clip(np.array([v, theta]) / scale, -0.999999, 0.999999))
    return policy


def test_bound_estimation_known_answer(tmp_path):
    """Leaving the start door of 2×2 rooms straight down (-s1) crashes into the outer wall below s1 = 0.

    From s1 uniform in [8.5, 9.5] that takes 9 moves when s1 < 9 and 10 otherwise, so the "none"
    weight lies in [γ^10, γ^9]; the other options are never reached and no reward is earned.
    """
    task = load_task(JOBS / "four_rooms_tiny.toml")
    Store(tmp_path)
    down = constant_policy(0.999999, -np.pi / 2)
    refs = [write_payload(tmp_path, "policy", f"{i:032x}", down.state_dict()) for i in range(3)]
    config = {"problem": task.problem(), "seed": 0, "method": "bounds", "bound_states": 40, "bound_rollouts": 3,
              "round": 1, "start_sampling": "centre"}
    out = STAGES["estimate"].run(JobSpec("estimate", "e" * 32, "e" * 32, str(tmp_path), config,
                                         {"policies": refs, "distribution": None}, "rooms", "ars"))
    df, meta = out.payload, out.meta
    start = df[df.source == "door(0,0)-(0,1)"]
    assert start.successor.tolist() == ["none"]
    assert start.p_low.iloc[0] == pytest.approx(GAMMA**10, rel=1e-6)
    assert start.p_up.iloc[0] == pytest.approx(GAMMA**9, rel=1e-6)
    assert (df.r_low == 0).all() and (df.r_up == 0).all()
    assert meta["samples"] <= 3 * 2 * 40 * 3 * 21


@st.composite
def bounded_adps(draw):
    rng = np.random.default_rng(draw(st.integers(0, 10_000)))
    n = draw(st.integers(2, 6))
    edges = [[t for t in range(n) if t != q and rng.random() < 0.6] for q in range(n - 1)] + [[]]
    if not any(edges):
        edges[0] = [n - 1]
    adp = ADP.empty(edges)
    o = len(adp.source)
    scale = GAMMA / (n + 1)
    p_low = rng.uniform(0, scale, size=(o, n + 1))
    p_up = p_low + rng.uniform(0, scale, size=(o, n + 1))
    r_low = rng.uniform(0, 1, size=o)
    r_up = r_low + rng.uniform(0, 0.5, size=o)
    mix = rng.uniform(0, 1)
    adp.P = p_low + mix * (p_up - p_low)
    adp.R = r_low + mix * (r_up - r_low)
    bounds = ADPBounds(adp.source, adp.j, adp.target, p_low, p_up, r_low, r_up)
    return adp, bounds


@settings(max_examples=60, deadline=None)
@given(bounded_adps())
def test_robust_values_bracket_every_adp_inside_the_bounds(case):
    adp, bounds = case
    v_low, v_up, _ = robust_value_iteration(bounds, sweeps=3000, tolerance=1e-12)
    v, _ = value_iteration(adp, sweeps=3000)
    assert np.all(v_low <= v + 1e-9) and np.all(v <= v_up + 1e-9)
    policy = conservative_policy(bounds, v_low)
    assert all(policy[q] >= 0 for q in set(bounds.source.tolist()))


def test_theorem_bound_when_the_assumption_holds_and_when_it_fails():
    g = Guarantee(eps_T=0.001, eps_R=0.1, n_regions=5, gamma=0.99)
    assert g.assumption_holds
    assert g.bound == pytest.approx((0.01 * 0.1 + 0.005) / (0.01 * (1 - 0.995)))  # = 120
    assert g.bound == pytest.approx(120.0)
    bad = Guarantee(eps_T=0.01, eps_R=0.0, n_regions=5, gamma=0.99)  # 5 × 0.01 = 0.05 ≥ 0.01
    assert not bad.assumption_holds and bad.bound is None


def test_guarantee_ignores_the_none_column():
    bounds = ADPBounds.empty([[1], []])
    bounds.P_low[0] = [0, 0.5, 0.1]
    bounds.P_up[0] = [0, 0.6, 0.9]  # the "none" column's spread does not count
    bounds.R_up[0] = 0.2
    g = guarantee(bounds, 0.99)
    assert g.eps_T == pytest.approx(0.1) and g.eps_R == pytest.approx(0.2) and g.n_regions == 2


def test_transfer_refuses_options_whose_regions_do_not_match():
    source = load_task(JOBS / "nine_rooms.toml")
    other = load_task(JOBS / "nine_rooms_room_centers.toml")
    with pytest.raises(RunError, match="is not a region of"):
        fit_options(other, source, {}, "src", print)
    moved = parse_task("""
name = "moved"
[regions]
kind = "explicit"
initial = "door(0,0)-(0,1)"
goal = "door(2,2)-(1,2)"
[[regions.list]]
name = "door(0,0)-(0,1)"
low = [3, 8]
high = [5, 10]
[[regions.list]]
name = "door(2,2)-(1,2)"
low = [18, 22]
high = [20, 25]
[edges]
kind = "explicit"
list = [["door(0,0)-(0,1)", "door(2,2)-(1,2)"]]
""")
    with pytest.raises(RunError, match="differs between the tasks"):
        fit_options(moved, source, {}, "src", print)


def test_transfer_runs_no_training_and_shares_the_policies(tmp_path):
    store = str(tmp_path / "s")
    runner = CliRunner()
    tiny = JOBS / "four_rooms_tiny.toml"
    assert runner.invoke(main, ["run", str(tiny), "--store", store, "--workers", "0"]).exit_code == 0
    obstacle = tmp_path / "tiny_obstacle.toml"
    obstacle.write_text(tiny.read_text().replace('name = "four-rooms-tiny"', 'name = "tiny-obstacle"').replace(
        'algorithm = "a-avi"', 'algorithm = "r-avi"'))
    res = runner.invoke(main, ["plan", str(obstacle), "--options-from", "four-rooms-tiny", "--store", store,
                               "--workers", "0"])
    assert res.exit_code == 0, res.output
    assert "Theorem 3.1" in res.output and "V_low" in res.output
    s = open_store(store)
    jobs = s.table("jobs", run="tiny-obstacle-from-four-rooms-tiny")
    assert "train" not in set(jobs.kind) and set(jobs.kind) == {"estimate", "plan", "evaluate"}
    task = load_task(obstacle)
    cap = sum(map(len, task.edges)) * 2 * task.ravi.bound_states * task.ravi.bound_rollouts * (task.option_horizon + 1)
    assert 0 < jobs.samples.sum() <= cap
    catalog = s.table("catalog")
    src = catalog[(catalog.run == "four-rooms-tiny") & (catalog.kind == "policy") & (catalog["round"] == 3)]
    new = catalog[(catalog.run == "tiny-obstacle-from-four-rooms-tiny") & (catalog.kind == "policy")]
    assert set(new.key) == set(src.key) and len(new) == 3  # the same artifacts, not copies
    ev = s.table("evaluations", run="tiny-obstacle-from-four-rooms-tiny")
    assert ev.samples.iloc[0] == jobs.samples.sum()
    bad = runner.invoke(main, ["plan", str(JOBS / "nine_rooms_room_centers.toml"), "--options-from",
                               "four-rooms-tiny", "--store", store])
    assert bad.exit_code == 2 and "is not a region of" in bad.output
