"""Stage ``collect``: walk the plan and add the states where the options arrive to D (facts §4.6).

From the initial region, each planned option runs from the states the previous one arrived at
(the region's own sampler where there are none yet); the arrivals in each target join D.
"""

from __future__ import annotations

import numpy as np

from avi_orch.stages.common import (
    JobSpec,
    StageOutput,
    actors,
    distribution_frame,
    load,
    option_index,
    problem_of,
)


def run(spec: JobSpec) -> StageOutput:
    problem = problem_of(spec)
    rng = np.random.default_rng(spec.seed)
    options = actors(spec, problem)
    n = spec.config["collect_rollouts"]
    choice = load(spec.root, spec.inputs["plan"])["option"].to_numpy()
    names = problem.regions.names
    index = option_index(problem)
    visited = {q for q in range(len(names)) if not problem.edges[q]}
    new: dict[int, np.ndarray] = {}
    cur, samples = problem.regions.initial, 0
    while cur not in visited:
        j = int(choice[cur])
        target = problem.edges[cur][j]
        if cur in new and len(new[cur]):
            starts = new[cur][rng.integers(len(new[cur]), size=n)]
        else:
            starts = problem.initial_starts(cur, n, rng)
        ro = problem.option_rollouts(cur, target, options[index[(cur, j)]], starts, rng)
        samples += ro.total_steps
        arrived = ro.final_states[ro.final_region == target]
        new[target] = np.concatenate([new.get(target, np.empty((0, problem.state_dim))), arrived])
        visited.add(cur)
        cur = target
    df = distribution_frame(load(spec.root, spec.inputs.get("distribution")), new, names, spec.round,
                            problem.state_dim)
    return StageOutput(df, {"samples": samples, "added": int(sum(len(s) for s in new.values()))})
