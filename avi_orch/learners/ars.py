"""Augmented Random Search, V2-t (Mania et al. 2018), as the reference trains rooms options (facts §3.3).

Each iteration evaluates all 2N perturbed policies θ ± νδ_k together: one batched rollout of 2N
episodes in the family's edge environment (``Problem.option_rollouts``), so there is no Python loop
over rollouts. It runs on any family (the rooms, as the paper; the ant, as SpectRL's setting).

Deliberate choices, each documented in the task file (``[learner]``):

* ``normalization = "per-dimension"`` fixes Q1: the reference added the scalar
  sum of all coordinates to every dimension's accumulators, so both inputs got
  the same mean and scale. Here each dimension has its own running mean and
  standard deviation. As in the reference the statistics restart at each
  A-AVI round (``ars`` call) and are applied from the second iteration on.
  ``"reference"`` is the code's normaliser, bug included, for the Q1 ablation.
* ``reference_step = true`` keeps the reference's extra factor ν in the update
  θ ← θ + α·ν/(b·σ_R) Σ (r⁺ − r⁻) δ (Q2); ``false`` is the ARS paper's α/(b·σ_R).
* ``success_bonus`` scales the sparse term of the reference's ARS objective
  ``cum_reward`` (10 in the code). The task's own reward is 1 (the paper's);
  the bonus only shapes the learner's objective.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from typing import Any

import numpy as np
import pandas as pd

from avi_orch.config import Need, factor, need, setting
from avi_orch.families.base import Actor, OptionRollouts, Problem, Spaces, StartSampler, TanhMLP
from avi_orch.learners.base import Learner, StopRule, TrainJob, TrainOutput, load_checkpoint, save_atomically
from avi_orch.learners.policy import MAX_LAYERS, MAX_WIDTH, MLPPolicy, network_size
from avi_orch.learners.sampling import standard_normal

# Upper bounds of the learners' counts and widths: far above any sane setting, low enough that a typo (1e12)
# is refused by name; what the accepted values allocate together is checked by the task's memory estimate.
MAX_ITERATIONS = 1_000_000
MAX_DIRECTIONS = 100_000


@dataclass(frozen=True)
class ARSConfig:
    iterations: int = setting(200, "Iterations per option per round (the code's 200; the paper says 300).", gt=0,
                              le=MAX_ITERATIONS)
    directions: int = setting(30, "Perturbation directions N per iteration (2N rollouts).", gt=0, le=MAX_DIRECTIONS)
    top: int = setting(15, "Best directions b used in the update (at most `directions`).", gt=0, le=MAX_DIRECTIONS)
    noise: float = setting(0.05, "Perturbation scale ν.", gt=0)
    step_size: float = setting(0.3, "Step size α.", gt=0)
    hidden: tuple[int, ...] = setting((30, 30), "Hidden layer widths of the tanh MLP option policy (at most 16 "
                                                "layers).", gt=0, le=MAX_WIDTH)
    success_bonus: float = setting(10.0, "Sparse term of the ARS objective (the code's 10; the task reward "
                                         "stays 1).", gt=0)
    reference_step: bool = setting(True, "Keep the reference's extra factor ν in the ARS step (Q2).")
    normalization: str = setting("per-dimension", "Observation normaliser: per dimension (fixes Q1), the "
                                                  "reference's (Q1: one shift and scale from all coordinates), "
                                                  "or none.", choices=("per-dimension", "reference", "none"))
    closest_includes_final: bool = setting(False, "Count the final state in the objective's closest "
                                                  "approach (the code does not, Q7).")
    paired_starts: bool = setting(False, "θ+νδ and θ−νδ start from the same state (common random numbers).")
    crash_penalty: float = setting(0.0, "Subtracted from the objective of a rollout that collides "
                                        "(0: the reference).", ge=0)

    def check(self) -> str | None:
        if self.top > self.directions:
            return f"top: must not exceed learner.directions ({self.directions}) (got {self.top})"
        if len(self.hidden) > MAX_LAYERS:
            return f"hidden: at most {MAX_LAYERS} layers (got {len(self.hidden)})"
        return None

    def memory(self, spaces: Spaces) -> list[Need]:
        """The big arrays of one train job (bytes; ``train_ars``, the rollouts and the normaliser)."""
        n, moves = self.directions, spaces.option_horizon + 1
        d = network_size((spaces.obs, *self.hidden, spaces.act))
        dirs = factor(self, "directions", "learner.")
        hidden = ("learner.hidden", list(self.hidden), d / network_size((spaces.obs, 30, 30, spaces.act)))
        horizon = ("env.option_horizon", spaces.option_horizon, moves / 21)
        needs = [
            need(4 * n * d * 8, dirs, hidden),  # delta and scaled (N, D), thetas (2N, D): float64
            need(2 * 2 * n * sum(self.hidden) * 8, dirs, hidden),  # each layer's activations of the 2N rollouts
            need(self.iterations * 2 * n * 22, factor(self, "iterations", "learner."), dirs),  # TRACED: 22 B a rollout
        ]
        if self.normalization != "none":  # the observations of all 2N rollouts, then gathered into one array
            needs.append(need(2 * n * moves * (2 * 8 * spaces.obs + 1), dirs, horizon))
        return needs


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


class ReferenceStats(RunningStats):
    """The reference's normaliser, bug included (Q1, ``normalization = "reference"``): every dimension's
    accumulators get the sum of *all* coordinates, so each input is shifted by mean s0 + mean s1 and
    divided by √(mean s0² + mean s1²), a second moment with no mean subtracted."""

    def push(self, x: np.ndarray) -> None:
        self.n += len(x)
        self.total += x.sum()
        self.total_sq += (x * x).sum()

    def mean_std(self) -> tuple[np.ndarray, np.ndarray]:
        second = self.total_sq / self.n
        return self.total / self.n, np.where(second > 1e-8, np.sqrt(second), 1.0)


NORMALISERS: dict[str, type[RunningStats]] = {"per-dimension": RunningStats, "reference": ReferenceStats}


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
    trace: dict[str, np.ndarray] | None = None  # per iteration and rollout: what ``statistics`` summarises


TRACED = {"objective": np.float64, "success": np.bool_, "crashed": np.bool_, "closest": np.float64,
          "steps": np.int32}  # per rollout: exact, and compact in checkpoints


def statistics(progress: ARSProgress) -> pd.DataFrame:
    """The training statistics of the iterations so far: one row per iteration, summarised in one
    vectorised pass at the end (recording costs the hot loop only array assignments)."""
    n, t = progress.iteration, progress.trace
    assert t is not None
    return pd.DataFrame({
        "iteration": np.arange(1, n + 1),
        "samples": np.cumsum(t["steps"][:n].sum(1)).astype(np.int64),
        "objective_mean": t["objective"][:n].mean(1),
        "objective_max": t["objective"][:n].max(1),
        "success": t["success"][:n].mean(1),
        "crash": t["crashed"][:n].mean(1),
        "distance": -t["closest"][:n].mean(1),
    })


class PerturbedPolicies:
    """Rollout i runs parameters ``thetas[i]`` (or ``thetas[0]`` for all): an ``Actor`` for ARS's batch."""

    def __init__(self, policy: MLPPolicy, thetas: np.ndarray) -> None:
        self.policy, self.thetas = policy, thetas

    @property
    def mlp(self) -> TanhMLP:
        """The same policies as plain arrays, for families that run them in compiled rollouts."""
        p = self.policy
        return TanhMLP(p.sizes, self.thetas, p.obs_mean, p.obs_std, p.action_scale)

    def __call__(self, obs: np.ndarray, rows: np.ndarray | None = None) -> np.ndarray:
        thetas = self.thetas if rows is None or len(self.thetas) == 1 else self.thetas[rows]
        return self.policy.forward(thetas, obs)


def ars_update(delta: np.ndarray, r_plus: np.ndarray, r_minus: np.ndarray, top: int, step: float) -> np.ndarray:
    """ARS V2-t's change of θ (Mania et al. 2018, Algorithm 2): the ``top`` directions with the best
    max(r+, r−), each weighted by r+ − r−, times ``step`` / (b σ_R), σ_R the std of the 2b kept returns.
    Shared by the option learner and SpectRL's product-MDP learner."""
    keep = np.argsort(-np.maximum(r_plus, r_minus), kind="stable")[:top]
    sigma = np.concatenate([r_plus[keep], r_minus[keep]]).std()
    return step / (top * sigma + 1e-8) * ((r_plus[keep] - r_minus[keep]) @ delta[keep])


def train_ars(
    policy: MLPPolicy,
    config: ARSConfig,
    problem: Problem,
    source: int,
    target: int,
    sample_starts: StartSampler,
    rng: np.random.Generator,
    progress: ARSProgress | None = None,
    on_iteration: Any = None,
    stop: StopRule | None = None,
) -> tuple[MLPPolicy, ARSProgress]:
    """Continue training ``policy`` on edge source → target for ``config.iterations`` iterations, or
    until ``stop`` is reached (checked after each iteration over the last iterations' rollouts).

    With ``progress`` (restored from a checkpoint together with ``rng``'s state) training resumes at
    that iteration. ``on_iteration(policy, progress)`` runs after every iteration (checkpoints, reports).
    """
    n, b = config.directions, config.top
    if progress is None:
        normaliser = NORMALISERS.get(config.normalization)
        progress = ARSProgress(stats=normaliser(policy.sizes[0]) if normaliser else None)
    if progress.trace is None:
        progress.trace = {k: np.zeros((config.iterations, 2 * n), dtype) for k, dtype in TRACED.items()}
    stats = progress.stats
    # buffers reused by every iteration (fresh ones of this size cost page faults); same values as
    # ``theta ± noise * rng.standard_normal((n, D))``
    delta, scaled, thetas = np.empty((n, policy.dim)), np.empty((n, policy.dim)), np.empty((2 * n, policy.dim))
    while progress.iteration < config.iterations and not _stopped(stop, progress):
        standard_normal(rng, delta)
        np.multiply(config.noise, delta, out=scaled)
        np.add(policy.theta, scaled, out=thetas[:n])
        np.subtract(policy.theta, scaled, out=thetas[n:])
        starts = sample_starts(n, rng) if config.paired_starts else sample_starts(2 * n, rng)
        if config.paired_starts:
            starts = np.concatenate([starts, starts])
        ro = problem.option_rollouts(source, target, PerturbedPolicies(policy, thetas), starts, rng,
                                     keep_visited=stats is not None, include_final=config.closest_includes_final)
        progress.samples += ro.total_steps
        r = edge_objective(ro, target, config, problem.gamma)
        step = config.step_size * (config.noise if config.reference_step else 1.0)
        policy.theta = policy.theta + ars_update(delta, r[:n], r[n:], b, step)
        if stats is not None:
            stats.push(ro.visited)
            policy.obs_mean, policy.obs_std = stats.mean_std()
        progress.iteration += 1
        for key, value in zip(TRACED, (r, ro.final_region == target, ro.crashed, ro.closest, ro.steps), strict=True):
            progress.trace[key][progress.iteration - 1] = value
        if on_iteration is not None:
            on_iteration(policy, progress)
    return policy, progress


def _stopped(stop: StopRule | None, progress: ARSProgress) -> bool:
    if stop is None or progress.trace is None:
        return False
    recent = progress.trace["success"][:progress.iteration]
    return stop.reached(recent.reshape(-1))


class ARS(Learner):
    """ARS options (facts §3.3): a tanh MLP per edge, its parameters carried from round to round.

    The observation normaliser restarts every round, as in the reference, and is applied from the
    second iteration on. A checkpoint (parameters, normaliser, counters, RNG state, statistics) is
    written every ``checkpoint_iterations`` iterations.
    """

    name = "ars"
    budget = "iterations"
    config = ARSConfig

    def train(self, job: TrainJob) -> TrainOutput:
        cfg: ARSConfig = job.config
        problem = job.problem
        rng = np.random.default_rng(job.seed)
        resumed = self._restore(job, rng)
        if resumed is not None:
            policy, progress = resumed
        elif job.previous is not None:
            policy, progress = MLPPolicy.from_state_dict(job.previous), None  # parameters carry over
        else:
            policy = MLPPolicy.initial((problem.obs_dim, *cfg.hidden, problem.act_dim), problem.action_scale, rng)
            progress = None
        resumed_from = None if progress is None else progress.iteration

        def on_iteration(p: MLPPolicy, prog: ARSProgress) -> None:
            every = job.checkpoint_iterations
            saved = every > 0 and prog.iteration % every == 0 and prog.iteration < cfg.iterations
            if saved:
                self._save(job, p, prog, rng)
            job.report(lambda: {"unit": "iterations", "done": prog.iteration, "total": cfg.iterations,
                                "success": float(prog.trace["success"][prog.iteration - 1].mean()),
                                "distance": float(-prog.trace["closest"][prog.iteration - 1].mean())}, saved)

        policy, progress = train_ars(policy, cfg, problem, job.source, job.target, job.starts, rng, progress,
                                     on_iteration, job.stop)
        meta: dict[str, Any] = {"samples": progress.samples, "used": progress.iteration,
                                "stopped_early": progress.iteration < cfg.iterations}
        if resumed_from is not None:
            meta["resumed_from_iteration"] = resumed_from
        return TrainOutput(policy.state_dict(), meta, statistics(progress))

    def actor(self, state: dict[str, Any], problem: Problem) -> Actor:
        policy = MLPPolicy.from_state_dict(state)
        return PerturbedPolicies(policy, policy.theta[None])

    # ------------------------------------------------------------------ checkpoints
    @staticmethod
    def _save(job: TrainJob, policy: MLPPolicy, progress: ARSProgress, rng: np.random.Generator) -> None:
        import torch

        state: dict[str, Any] = {f"policy.{k}": v for k, v in policy.state_dict().items()}
        state |= {"iteration": progress.iteration, "samples": progress.samples,
                  "rng": json.dumps(rng.bit_generator.state)}
        state |= {f"trace.{k}": torch.from_numpy(v[:progress.iteration].copy()) for k, v in progress.trace.items()}
        if progress.stats is not None:
            state |= {"stats.n": progress.stats.n, "stats.total": torch.from_numpy(progress.stats.total.copy()),
                      "stats.total_sq": torch.from_numpy(progress.stats.total_sq.copy())}
        path, = job.checkpoint_files(".pt")
        save_atomically(path, lambda f: torch.save(state, f))

    @staticmethod
    def _restore(job: TrainJob, rng: np.random.Generator) -> tuple[MLPPolicy, ARSProgress] | None:
        if job.checkpoint is None:
            return None
        state = load_checkpoint(job.checkpoint_files(".pt")[0])
        if state is None:
            return None
        policy = MLPPolicy.from_state_dict({k[7:]: v for k, v in state.items() if k.startswith("policy.")})
        stats = None
        if "stats.n" in state:
            stats = NORMALISERS[job.config.normalization](policy.sizes[0])
            stats.n = state["stats.n"]
            stats.total, stats.total_sq = state["stats.total"].numpy().copy(), state["stats.total_sq"].numpy().copy()
        rng.bit_generator.state = json.loads(state["rng"])
        cfg: ARSConfig = job.config
        trace = {k: np.zeros((cfg.iterations, 2 * cfg.directions), dtype) for k, dtype in TRACED.items()}
        for k in TRACED:
            done = state[f"trace.{k}"].numpy()
            trace[k][:len(done)] = done
        return policy, ARSProgress(state["iteration"], state["samples"], stats, trace)
