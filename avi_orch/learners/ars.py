"""Augmented Random Search, V2-t (Mania et al. 2018), as the reference trains rooms options (facts §3.3).

Each iteration evaluates all 2N perturbed policies θ ± νδ_k together: one
batched rollout of 2N episodes (see ``avi_orch.rollouts``), so there is no
Python loop over rollouts.

Deliberate choices, each documented in the task file (``[learner]``):

* ``normalization = "per-dimension"`` fixes Q1: the reference added the scalar
  sum of all coordinates to every dimension's accumulators, so both inputs got
  the same mean and scale. Here each dimension has its own running mean and
  standard deviation. As in the reference the statistics restart at each
  A-AVI round (``ars`` call) and are applied from the second iteration on.
* ``reference_step = true`` keeps the reference's extra factor ν in the update
  θ ← θ + α·ν/(b·σ_R) Σ (r⁺ − r⁻) δ (Q2); ``false`` is the ARS paper's α/(b·σ_R).
* ``success_bonus`` scales the sparse term of the reference's ARS objective
  ``cum_reward`` (10 in the code). The task's own reward is 1 (the paper's);
  the bonus only shapes the learner's objective.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from avi_orch.envs.rooms import RoomsGeometry
from avi_orch.learners.policy import MLPPolicy
from avi_orch.regions import RegionSet
from avi_orch.rollouts import OptionRollouts, option_rollouts


@dataclass(frozen=True)
class ARSConfig:
    iterations: int = 200  # per option per A-AVI round (code; the paper says 300)
    directions: int = 30
    top: int = 15
    noise: float = 0.05
    step_size: float = 0.3
    hidden: tuple[int, ...] = (30, 30)
    success_bonus: float = 10.0
    reference_step: bool = True
    normalization: str = "per-dimension"  # or "none"
    closest_includes_final: bool = False  # True: the objective's closest approach counts the final state
    paired_starts: bool = False  # True: θ+νδ and θ-νδ start from the same state (common random numbers)
    crash_penalty: float = 0.0  # subtracted from the objective of a rollout that ends in a collision


class RunningStats:
    """Per-dimension running mean and variance (the Q1 fix)."""

    def __init__(self, dim: int) -> None:
        self.n = 0
        self.total = np.zeros(dim)
        self.total_sq = np.zeros(dim)

    def push(self, x: np.ndarray) -> None:
        self.n += len(x)
        self.total += x.sum(0)
        self.total_sq += (x * x).sum(0)

    def mean_std(self) -> tuple[np.ndarray, np.ndarray]:
        mean = self.total / self.n
        var = np.maximum(self.total_sq / self.n - mean**2, 0.0)
        return mean, np.where(var > 1e-8, np.sqrt(var), 1.0)


StartSampler = Callable[[int, np.random.Generator], np.ndarray]


def edge_objective(rollouts: OptionRollouts, target: int, config: ARSConfig, gamma: float) -> np.ndarray:
    """The reference's ``cum_reward``: closest approach plus the discounted sparse bonus (facts §1.9).

    ``crash_penalty`` (0 in the reference) is subtracted for rollouts that collide.
    """
    success = rollouts.final_region == target
    bonus = np.where(success, config.success_bonus * gamma ** (rollouts.steps - 1), 0.0)
    return rollouts.closest + bonus - config.crash_penalty * rollouts.crashed


@dataclass
class ARSProgress:
    """Everything needed to continue an interrupted ``train_ars`` call bit-identically."""

    iteration: int = 0
    samples: int = 0
    stats: RunningStats | None = None


Checkpoint = Callable[[MLPPolicy, ARSProgress], None]


def train_ars(
    policy: MLPPolicy,
    config: ARSConfig,
    geometry: RoomsGeometry,
    regions: RegionSet,
    source: int,
    target: int,
    sample_starts: StartSampler,
    rng: np.random.Generator,
    max_steps: int,
    gamma: float,
    progress: ARSProgress | None = None,
    checkpoint: Checkpoint | None = None,
    checkpoint_every: int = 0,
) -> tuple[MLPPolicy, int]:
    """Continue training ``policy`` on edge source → target; returns (policy, env steps used).

    With ``progress`` (restored from a checkpoint together with ``rng``'s
    state) training resumes at that iteration. ``checkpoint`` is called every
    ``checkpoint_every`` iterations.
    """
    n, b = config.directions, config.top
    centre = regions.regions[target].centre
    if progress is None:
        progress = ARSProgress(stats=RunningStats(policy.sizes[0]) if config.normalization == "per-dimension"
                               else None)
    stats = progress.stats
    while progress.iteration < config.iterations:
        delta = rng.standard_normal((n, policy.dim))
        thetas = np.concatenate([policy.theta + config.noise * delta, policy.theta - config.noise * delta])
        starts = sample_starts(n, rng) if config.paired_starts else sample_starts(2 * n, rng)
        if config.paired_starts:
            starts = np.concatenate([starts, starts])
        ro = option_rollouts(geometry, regions, source, centre, policy, thetas, starts,
                             max_steps, keep_visited=stats is not None,
                             include_final=config.closest_includes_final)
        progress.samples += ro.total_steps
        r = edge_objective(ro, target, config, gamma)
        r_plus, r_minus = r[:n], r[n:]
        keep = np.argsort(-np.maximum(r_plus, r_minus), kind="stable")[:b]
        sigma = np.concatenate([r_plus[keep], r_minus[keep]]).std()
        scale = config.step_size * (config.noise if config.reference_step else 1.0) / (b * sigma + 1e-8)
        policy.theta = policy.theta + scale * ((r_plus[keep] - r_minus[keep]) @ delta[keep])
        if stats is not None:
            stats.push(ro.visited)
            policy.obs_mean, policy.obs_std = stats.mean_std()
        progress.iteration += 1
        if checkpoint is not None and checkpoint_every > 0 and progress.iteration % checkpoint_every == 0 \
                and progress.iteration < config.iterations:
            checkpoint(policy, progress)
    return policy, progress.samples
