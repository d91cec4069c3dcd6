"""Stage ``evaluate``: the hierarchical policy on the final task, with its own seeded episodes from
the initial region's sampler (not counted as samples, facts §7.1)."""

from __future__ import annotations

import numpy as np
import pandas as pd

from avi_orch.families.base import Problem, TaskRollouts
from avi_orch.planning import plan_path
from avi_orch.stages.common import (
    JobSpec,
    StageOutput,
    actors,
    learner_of,
    load,
    option_choice,
    option_state,
    problem_of,
)


def run(spec: JobSpec) -> StageOutput:
    problem = problem_of(spec)
    rng = np.random.default_rng(spec.seed)
    plan_df = load(spec.root, spec.inputs["plan"])
    starts = problem.initial_starts(problem.regions.initial, spec.config["episodes"], rng)
    states = [option_state(spec.root, ref) for ref in spec.inputs["policies"]]
    ro = learner_of(spec).task_rollouts(states, problem, starts, rng)  # a policy with its own memory (SpectRL)
    if ro is None:
        ro = problem.task_rollouts(actors(spec, problem), option_choice(problem, plan_df), starts, rng,
                                   option_clock=spec.config["clock"] == "option")
    return StageOutput(evaluation_frame(spec, problem, plan_df, ro), {"samples": 0})


def evaluation_frame(spec: JobSpec, problem: Problem, plan_df: pd.DataFrame, ro: TaskRollouts) -> pd.DataFrame:
    """The evaluations row of a round from the final-task episodes ``ro``."""
    path = plan_path(plan_df["option"].to_numpy(), problem.edges, problem.regions.initial)
    return pd.DataFrame([{
        "iteration": spec.round,
        "samples": int(spec.config["samples"]),
        "success_rate": float(ro.reached.mean()),
        "discounted_return": float(ro.discounted_return(problem.gamma).mean()),
        "crash_rate": float(ro.crashed.mean()),
        "episodes": int(spec.config["episodes"]),
        "plan": " -> ".join(problem.regions.names[q] for q in path),
        "estimated_value": float(plan_df["value"].iloc[problem.regions.initial]),
    }])
