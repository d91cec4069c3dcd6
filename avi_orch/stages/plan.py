"""Stage ``plan``: value iteration on the estimated ADP and the greedy high-level policy (facts §4.4);
with ``method = "robust"``, R-AVI's robust value iteration on the bounds, the conservative policy and
Theorem 3.1's guarantee (facts §5.2-5.3); with ``method = "flat"`` (the flat baseline's one option
from the initial region to the goal), the plan that takes it, without an ADP."""

from __future__ import annotations

from typing import Any

import numpy as np
import pandas as pd

from avi_orch.families.base import Problem
from avi_orch.planning import ADP, greedy_policy, plan_path, value_iteration
from avi_orch.ravi import ADPBounds, conservative_policy, gap_by_region, guarantee, robust_value_iteration
from avi_orch.stages.common import JobSpec, StageOutput, load, problem_of


def run(spec: JobSpec) -> StageOutput:
    cfg = spec.config
    problem = problem_of(spec)
    names = problem.regions.names
    if cfg.get("method") == "flat":  # nothing was estimated: no value
        policy = np.array([0 if out else -1 for out in problem.edges] + [-1])  # the last: the "none" sink
        path = plan_path(policy, problem.edges, problem.regions.initial)
        return StageOutput(plan_frame(spec, problem, np.full(len(names) + 1, np.nan), policy, path, 0),
                           {"samples": 0})
    frame = load(spec.root, spec.inputs["adp"])
    if cfg.get("method") == "robust":
        bounds = ADPBounds.from_frame(frame, names, problem.edges)
        v_low, v_up, sweeps = robust_value_iteration(bounds, cfg["vi_sweeps"], cfg["v_min"], cfg["vi_tolerance"])
        policy = conservative_policy(bounds, v_low)
        path = plan_path(policy, problem.edges, problem.regions.initial)
        gaps = gap_by_region(bounds, v_low, v_up, names, set(path)).set_index("region")
        g = guarantee(bounds, problem.gamma)
        extra = {
            "region_eps_T": gaps.loc[names, "eps_T"].to_numpy(),
            "region_eps_R": gaps.loc[names, "eps_R"].to_numpy(),
            "eps_T": g.eps_T,
            "eps_R": g.eps_R,
            "regions_times_eps_T": g.s_eps_T,
            "one_minus_gamma": 1 - problem.gamma,
            "assumption_holds": g.assumption_holds,
            "theorem_bound": np.nan if g.bound is None else g.bound,
        }
        df = plan_frame(spec, problem, v_low, policy, path, sweeps, {"value_up": v_up[:-1]}, extra)
    else:
        adp = ADP.from_frame(frame, names, problem.edges)
        values, sweeps = value_iteration(adp, cfg["vi_sweeps"], cfg["v_min"], cfg["vi_tolerance"])
        policy = greedy_policy(adp, values)
        df = plan_frame(spec, problem, values, policy, plan_path(policy, problem.edges, problem.regions.initial),
                        sweeps)
    return StageOutput(df, {"samples": 0})


def plan_frame(spec: JobSpec, problem: Problem, values: np.ndarray, policy: np.ndarray, path: list[int],
               sweeps: int, after_value: dict[str, Any] | None = None,
               extra: dict[str, Any] | None = None) -> pd.DataFrame:
    """The plans table of a round: per region its value, chosen option and target, and whether the
    plan from the initial region passes through it."""
    names, on_plan = problem.regions.names, set(path)
    return pd.DataFrame({
        "iteration": spec.round,
        "region": names,
        "value": values[:-1],
        **(after_value or {}),
        "option": policy[:-1],
        "target": [names[problem.edges[q][policy[q]]] if policy[q] >= 0 else "" for q in range(len(names))],
        "on_plan": [q in on_plan for q in range(len(names))],
        "sweeps": sweeps,
        **(extra or {}),
    })
