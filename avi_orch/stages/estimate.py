"""Stage ``estimate``: the ADP from rollouts of every option started in D.

A-AVI (facts §4.3): 2n rollouts per option, the first n estimate R, the next n the discounted
successor probabilities P; with ``shared_rollouts`` one set of n rollouts estimates both. R-AVI
(facts §5.1, ``method = "bounds"``): per option, the min and max
over ``bound_states`` start states of R and P, each from ``bound_rollouts`` rollouts.
"""

from __future__ import annotations

import numpy as np

from avi_orch.families.base import OptionRollouts, Problem
from avi_orch.planning import ADP, long_format
from avi_orch.ravi import ADPBounds, bounds_from_samples
from avi_orch.regions import NONE
from avi_orch.stages.common import JobSpec, StageOutput, actors, problem_of, start_states


def run(spec: JobSpec) -> StageOutput:
    cfg = spec.config
    problem = problem_of(spec)
    rng = np.random.default_rng(spec.seed)
    options = actors(spec, problem)
    starts = start_states(spec, problem)
    bounds = cfg.get("method") == "bounds"
    adp = ADPBounds.empty(problem.edges) if bounds else ADP.empty(problem.edges)
    success = np.zeros(len(problem.options))  # A-AVI: each option's success rate in its P rollouts
    samples = 0
    for o, (q, _, t) in enumerate(problem.options):
        if bounds:
            m, n = cfg["bound_states"], cfg["bound_rollouts"]
            s0 = np.repeat(starts.sampler(q)(m, rng), n, axis=0)
            ro = problem.option_rollouts(q, t, options[o], np.concatenate([s0, s0]), rng)
            record_bounds(adp, o, ro, m, n, problem)
        else:
            n = cfg["estimate_rollouts"]
            shared = cfg.get("shared_rollouts", False)
            ro = problem.option_rollouts(q, t, options[o], starts.sampler(q)(n if shared else 2 * n, rng), rng)
            record_estimate(adp, o, ro, n, problem, shared)
            success[o] = np.mean(ro.final_region[:n] == t) if shared else np.mean(ro.final_region[n:] == t)
        samples += ro.total_steps
    names = problem.regions.names
    df = adp.to_frame(names) if bounds else long_format(adp, names, adp.P, {"probability": adp.P, "reward": adp.R,
                                                                             "success": success})
    df.insert(0, "iteration", spec.round)
    return StageOutput(df, {"samples": samples})


def _successors(ro: OptionRollouts, problem: Problem) -> np.ndarray:
    """Each rollout's successor in the ADP: the region it ended in, or the "none" sink (index K)."""
    return np.where(ro.final_region == NONE, len(problem.regions), ro.final_region)


def _rewards(ro: OptionRollouts, problem: Problem) -> np.ndarray:
    """Reward 1 on entering the global goal, discounted by the steps it took."""
    return np.where(ro.final_region == problem.regions.goal, problem.gamma ** (ro.steps - 1), 0.0)


def record_estimate(adp: ADP, o: int, ro: OptionRollouts, n: int, problem: Problem, shared: bool = False) -> None:
    """Option o's row of the ADP from 2n rollouts: the first n estimate R, the next n P (facts §4.3);
    ``shared``: the same n rollouts estimate both."""
    p_part = slice(0, n) if shared else slice(n, 2 * n)
    adp.R[o] = _rewards(ro, problem)[:n].mean()
    np.add.at(adp.P[o], _successors(ro, problem)[p_part], problem.gamma ** ro.steps[p_part] / n)


def record_bounds(bounds: ADPBounds, o: int, ro: OptionRollouts, m: int, n: int, problem: Problem) -> None:
    """Option o's bounds from m start states × n rollouts for R, then as many again for P (facts §5.1)."""
    half = m * n
    per_state_r = _rewards(ro, problem)[:half].reshape(m, n).mean(1)
    per_state_p = np.zeros((m, len(problem.regions) + 1))
    np.add.at(per_state_p, (np.repeat(np.arange(m), n), _successors(ro, problem)[half:]),
              problem.gamma ** ro.steps[half:] / n)
    bounds.P_low[o], bounds.P_up[o], bounds.R_low[o], bounds.R_up[o] = bounds_from_samples(per_state_p, per_state_r)
