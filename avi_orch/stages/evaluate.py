"""Stage ``evaluate``: the hierarchical policy on the final task, with its own seeded episodes from
the initial region's sampler (not counted as samples, facts §7.1)."""

from __future__ import annotations

import numpy as np

from avi_orch.stages.common import JobSpec, StageOutput, actors, evaluation_frame, load, option_choice, problem_of


def run(spec: JobSpec) -> StageOutput:
    problem = problem_of(spec)
    rng = np.random.default_rng(spec.seed)
    options = actors(spec, problem)
    plan_df = load(spec.root, spec.inputs["plan"])
    starts = problem.initial_starts(problem.regions.initial, spec.config["episodes"], rng)
    ro = problem.task_rollouts(options, option_choice(problem, plan_df), starts, rng)
    return StageOutput(evaluation_frame(spec, problem, plan_df, ro), {"samples": 0})
