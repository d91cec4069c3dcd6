"""Stage ``train``: continue one edge's option for a round from D_source (facts §4.2 step 2).

The learner (``learner.kind``) carries its state over from the previous round (its ``policy``
input, plus the companions it declares, such as TD3's replay buffer), checkpoints within the job,
and returns its training statistics, stored beside the option as the ``training`` companion.
"""

from __future__ import annotations

from avi_orch.learners.base import StopRule, TrainJob
from avi_orch.stages.common import (
    JobSpec,
    StageOutput,
    learner_of,
    load,
    problem_of,
    progress_reporter,
    remember_option,
    start_states,
)


def run(spec: JobSpec) -> StageOutput:
    cfg = spec.config
    problem = problem_of(spec)
    learner = learner_of(spec)
    q, t = cfg["source"], cfg["target"]
    carried = {kind: load(spec.root, spec.inputs[kind]) for kind in learner.carried if spec.inputs.get(kind)}
    stop = StopRule(**cfg["stop"]) if cfg.get("stop") else None  # adaptive budgets (avi.stop_success)
    job = TrainJob(problem, q, t, learner.config_from(cfg["learner"]), start_states(spec, problem).sampler(q),
                   spec.seed, load(spec.root, spec.inputs.get("policy")), carried, spec.checkpoint,
                   spec.checkpoint_every, spec.checkpoint_steps, progress_reporter(spec), stop)
    out = learner.train(job)
    remember_option(spec.key, out.state)  # this round's estimate or collect may run in this process
    chunk = {"chunk": cfg["chunk"][0]} if "chunk" in cfg else {}  # avi.train_chunks: the job's label has it too
    stats = out.stats.assign(edge=spec.edge.partition(" [")[0], round=spec.round, **chunk)
    return StageOutput(out.state, out.meta, {**out.carried, "training": stats})
