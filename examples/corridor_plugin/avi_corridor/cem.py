"""``learner.kind = "cem"``: options trained by the cross-entropy method, read top to bottom.

Each iteration samples ``population`` parameter vectors from a diagonal Gaussian, runs one episode
of each in the edge's MDP (the family's batched ``option_rollouts``), and refits the Gaussian to the
``elite`` best (score: reaching the target, then the closest approach to its centre). The state is
the mean policy and the per-parameter std, as tensors, so the store can read it back safely.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import pandas as pd
import torch

from avi_orch.config import setting
from avi_orch.families.base import Actor, Problem
from avi_orch.learners.ars import PerturbedPolicies
from avi_orch.learners.base import Learner, TrainJob, TrainOutput
from avi_orch.learners.policy import MLPPolicy


@dataclass(frozen=True)
class CEMConfig:
    iterations: int = setting(40, "CEM iterations per round.", gt=0, le=1_000_000)
    population: int = setting(40, "Parameter vectors sampled per iteration (one episode each).", gt=1, le=100_000)
    elite: int = setting(8, "Best vectors the Gaussian is refitted to.", gt=0, le=100_000)
    std: float = setting(0.1, "Initial std of every parameter.", gt=0)
    min_std: float = setting(0.01, "Floor of the refitted std (keeps exploring).", ge=0)
    hidden: tuple[int, ...] = setting((16, 16), "Hidden layer widths of the tanh MLP.")

    def check(self) -> None:
        if self.elite > self.population:
            from avi_orch.config import ConfigError

            raise ConfigError(f"learner.elite: must be <= learner.population ({self.population}); got {self.elite}")


class CEM(Learner):
    name = "cem"
    budget = "iterations"
    config = CEMConfig

    def train(self, job: TrainJob) -> TrainOutput:
        cfg: CEMConfig = job.config
        problem, rng = job.problem, np.random.default_rng(job.seed)
        if job.previous is None:
            policy = MLPPolicy.initial((problem.obs_dim, *cfg.hidden, problem.act_dim), problem.action_scale, rng)
            std = np.full(policy.dim, cfg.std)
        else:  # the previous round's Gaussian carries over
            policy = MLPPolicy.from_state_dict({k: v for k, v in job.previous.items() if k != "std"})
            std = job.previous["std"].numpy().astype(float)
        rows, samples = [], 0
        for it in range(1, cfg.iterations + 1):
            thetas = policy.theta + std * rng.standard_normal((cfg.population, policy.dim))
            ro = problem.option_rollouts(job.source, job.target, PerturbedPolicies(policy, thetas),
                                         job.starts(cfg.population, rng), rng)
            samples += ro.total_steps
            reached = ro.final_region == job.target
            score = reached * 1e3 + ro.closest  # reaching first, then getting close
            elite = thetas[np.argsort(-score, kind="stable")[:cfg.elite]]
            policy.theta, std = elite.mean(0), np.maximum(elite.std(0), cfg.min_std)
            rows.append({"iteration": it, "samples": samples, "success": float(reached.mean()),
                         "distance": float(-ro.closest.mean()), "crash": float(ro.crashed.mean())})
            job.report(lambda r=rows[-1]: {"unit": "iterations", "done": r["iteration"], "total": cfg.iterations,
                                           "success": r["success"], "distance": r["distance"]})
        state: dict[str, Any] = {**policy.state_dict(), "std": torch.from_numpy(std.copy())}
        return TrainOutput(state, {"samples": samples}, pd.DataFrame(rows))

    def actor(self, state: dict[str, Any], problem: Problem) -> Actor:
        policy = MLPPolicy.from_state_dict({k: v for k, v in state.items() if k != "std"})
        return PerturbedPolicies(policy, policy.theta[None])
