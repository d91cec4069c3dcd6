"""The A-AVI stages as jobs (facts §4.2): train, estimate, plan, collect, evaluate.

Each job is a ``JobSpec``: a kind, the key of the artifact it produces, a
JSON config and the refs of its input artifacts. ``execute`` runs in a worker
process: it reads its inputs (checksums verified), computes, writes its one
output payload atomically and returns metadata. It never touches the catalog.
"""

from __future__ import annotations

import json
import os
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import torch

from avi_orch import ant_stages
from avi_orch.envs.layouts import Layout
from avi_orch.envs.rooms import RoomsGeometry
from avi_orch.learners.ars import ARSConfig, ARSProgress, RunningStats, train_ars
from avi_orch.learners.policy import MLPPolicy
from avi_orch.planning import ADP, greedy_policy, plan_path, value_iteration
from avi_orch.ravi import (
    ADPBounds,
    bounds_from_samples,
    conservative_policy,
    gap_by_region,
    guarantee,
    robust_value_iteration,
)
from avi_orch.regions import NONE, RegionSet
from avi_orch.rollouts import OptionRollouts, TaskRollouts, option_rollouts, task_rollouts
from avi_orch.store import ArtifactRef, artifact_key, read_payload, write_payload

ACTION_SCALE = np.array([1.0, np.pi / 2])


@dataclass
class JobSpec:
    kind: str  # train | estimate | plan | collect | evaluate
    key: str
    root: str
    config: dict[str, Any]
    inputs: dict[str, Any] = field(default_factory=dict)  # name -> ArtifactRef | list[ArtifactRef] | None
    edge: str = ""
    round: int = 0
    attempt: int = 1
    checkpoint_every: int = 0  # ARS iterations between within-job checkpoints (0: none); not part of the key
    checkpoint_steps: int = 0  # TD3 env steps between within-job checkpoints (0: none); not part of the key

    @property
    def seed(self) -> np.random.SeedSequence:
        """Every random stream derives from the task seed and the job's identity (fixes Q16)."""
        return np.random.SeedSequence([int(self.config["seed"]), int(self.key[:16], 16)])


@dataclass
class JobResult:
    key: str
    ref: ArtifactRef | None
    meta: dict[str, Any]
    pid: int
    start: float
    end: float
    error: str = ""
    companions: list[ArtifactRef] = field(default_factory=list)  # extra payloads (e.g. a replay buffer)


def companion_key(key: str, kind: str) -> str:
    """The key of a job's companion payload of ``kind``, known before the job runs."""
    return artifact_key(kind, {}, {"of": key})


class Problem:
    """The environment, regions and graph a job works in, rebuilt from its config."""

    def __init__(self, spec: dict[str, Any]) -> None:
        self.layout = Layout.from_dict({k: v for k, v in spec["layout"].items() if k != "name"})
        self.geometry = RoomsGeometry(self.layout)
        self.regions = RegionSet.from_list(spec["regions"], initial=spec["initial"], goal=spec["goal"],
                                           centre_side=spec.get("centre_side", 1.0))
        self.edges: list[list[int]] = spec["edges"]
        self.gamma: float = spec["gamma"]
        self.horizon: int = spec["horizon"]
        self.option_horizon: int = spec["option_horizon"]
        self.options = [(q, j, t) for q, out in enumerate(self.edges) for j, t in enumerate(out)]


    def default_starts(self, region: int, n: int, rng: np.random.Generator, mode: str = "centre") -> np.ndarray:
        return self.regions.sample(region, n, rng, mode)


@lru_cache(maxsize=8)
def _problem(blob: str) -> Problem | ant_stages.AntProblem:
    spec = json.loads(blob)
    return ant_stages.AntProblem(spec) if spec.get("env") == "ant" else Problem(spec)


def problem_of(config: dict[str, Any]) -> Any:
    """The job's ``Problem`` (rooms) or ``AntProblem``, cached per process."""
    return _problem(json.dumps(config["problem"], sort_keys=True))


def is_ant(spec: JobSpec) -> bool:
    return spec.config["problem"].get("env") == "ant"


def option_name(names: list[str], q: int, t: int) -> str:
    return f"{names[q]}->{names[t]}"


class StartStates:
    """Sampling start states from D_q (facts §4.1): uniform over stored states, else the region's sampler."""

    def __init__(self, problem: Any, distribution: pd.DataFrame | None, mode: str) -> None:
        self.problem, self.mode = problem, mode
        self.states: dict[int, np.ndarray] = {}
        if distribution is not None and len(distribution):
            index = {n: i for i, n in enumerate(problem.regions.names)}
            columns = state_columns(distribution)
            for name, group in distribution.groupby("region", sort=False):
                self.states[index[name]] = group[columns].to_numpy()

    def sampler(self, region: int):
        stored = self.states.get(region)

        def sample(n: int, rng: np.random.Generator) -> np.ndarray:
            if stored is not None and len(stored):
                return stored[rng.integers(len(stored), size=n)]
            if isinstance(self.problem, Problem):
                return self.problem.regions.sample(region, n, rng, self.mode)
            return self.problem.default_starts(region, n, rng)

        return sample


def state_columns(distribution: pd.DataFrame) -> list[str]:
    """The state columns s0, s1, ... of a distribution table (2 for the rooms, an observation for the ant)."""
    return [c for c in distribution.columns if c[0] == "s" and c[1:].isdigit()]


def distribution_frame(old: pd.DataFrame | None, new: dict[int, np.ndarray], names: list[str], round_: int,
                       dim: int) -> pd.DataFrame:
    """D_{i+1} = D_i ∪ new_i as a table: region, s0..s{dim-1}, added (the round a state came in)."""
    columns = [f"s{k}" for k in range(dim)]
    rows = [pd.DataFrame({"region": names[q], **dict(zip(columns, s.T, strict=True)), "added": round_})
            for q, s in new.items() if len(s)]
    parts = ([old] if old is not None else []) + rows
    if parts:
        return pd.concat(parts, ignore_index=True)
    return pd.DataFrame({"region": pd.Series(dtype=str), **{c: pd.Series(dtype=float) for c in columns},
                         "added": pd.Series(dtype=np.int64)})


def checkpoint_path(spec: JobSpec) -> Path:
    return Path(spec.root) / "checkpoints" / f"{spec.key}.pt"


def checkpoint_files(spec: JobSpec) -> list[Path]:
    """Everything a job leaves behind while it runs (removed once its output is written)."""
    pt = checkpoint_path(spec)
    return [pt, pt.with_suffix(".replay.npz"), ant_stages.progress_path(spec)]


def save_checkpoint(spec: JobSpec, policy: MLPPolicy, progress: ARSProgress, rng: np.random.Generator) -> None:
    """Atomically save an ARS job's full state: parameters, normaliser, counters and RNG state."""
    state: dict[str, Any] = {f"policy.{k}": v for k, v in policy.state_dict().items()}
    state |= {"iteration": progress.iteration, "samples": progress.samples,
              "rng": json.dumps(rng.bit_generator.state)}
    if progress.stats is not None:
        state |= {"stats.n": progress.stats.n, "stats.total": torch.from_numpy(progress.stats.total.copy()),
                  "stats.total_sq": torch.from_numpy(progress.stats.total_sq.copy())}
    path = checkpoint_path(spec)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(f".{os.getpid()}.tmp")
    torch.save(state, tmp)
    os.replace(tmp, path)


def load_checkpoint(spec: JobSpec, rng: np.random.Generator) -> tuple[MLPPolicy, ARSProgress] | None:
    path = checkpoint_path(spec)
    if not path.exists():
        return None
    try:
        state = torch.load(path, weights_only=True)
    except Exception:  # a damaged checkpoint only costs the work since the job started
        path.unlink(missing_ok=True)
        return None
    policy = MLPPolicy.from_state_dict({k[7:]: v for k, v in state.items() if k.startswith("policy.")})
    stats = None
    if "stats.n" in state:
        stats = RunningStats(policy.sizes[0])
        stats.n, stats.total, stats.total_sq = state["stats.n"], state["stats.total"].numpy().copy(), \
            state["stats.total_sq"].numpy().copy()
    rng.bit_generator.state = json.loads(state["rng"])
    return policy, ARSProgress(state["iteration"], state["samples"], stats)


def _load(root: str, ref: ArtifactRef | None) -> Any:
    return None if ref is None else read_payload(root, ref)


def _policies(spec: JobSpec) -> list[MLPPolicy]:
    return [MLPPolicy.from_state_dict(_load(spec.root, ref)) for ref in spec.inputs["policies"]]


# ----------------------------------------------------------------------------- stages

def train(spec: JobSpec) -> tuple[Any, dict[str, Any]]:
    """Continue ARS training of one edge's option from D_source (facts §4.2 step 2); TD3 for the ant."""
    if is_ant(spec):
        return ant_stages.train(spec)
    cfg = spec.config
    problem = problem_of(cfg)
    rng = np.random.default_rng(spec.seed)
    learner = ARSConfig(**{**cfg["learner"], "hidden": tuple(cfg["learner"]["hidden"])})
    resumed = load_checkpoint(spec, rng)
    progress = None
    if resumed is not None:
        policy, progress = resumed
        resumed_from = progress.iteration
    elif (previous := _load(spec.root, spec.inputs.get("policy"))) is not None:
        policy = MLPPolicy.from_state_dict(previous)  # parameters carry over across rounds
    else:
        policy = MLPPolicy.initial((2, *learner.hidden, 2), ACTION_SCALE, rng)
    starts = StartStates(problem, _load(spec.root, spec.inputs.get("distribution")), cfg["start_sampling"])
    q, t = cfg["source"], cfg["target"]
    policy, samples = train_ars(policy, learner, problem.geometry, problem.regions, q, t, starts.sampler(q),
                                rng, problem.option_horizon, problem.gamma, progress,
                                lambda p, prog: save_checkpoint(spec, p, prog, rng), spec.checkpoint_every)
    meta = {"samples": samples}
    if resumed is not None:
        meta["resumed_from_iteration"] = resumed_from
    return policy.state_dict(), meta


def estimate(spec: JobSpec) -> tuple[Any, dict[str, Any]]:
    """Estimate P and R of every option from rollouts started in D (facts §4.3)."""
    cfg = spec.config
    if cfg.get("method") == "bounds":
        return estimate_bounds(spec)
    if is_ant(spec):
        return ant_stages.estimate(spec)
    problem = problem_of(cfg)
    rng = np.random.default_rng(spec.seed)
    policies = _policies(spec)
    starts = StartStates(problem, _load(spec.root, spec.inputs.get("distribution")), cfg["start_sampling"])
    adp = ADP.empty(problem.edges)
    n, samples = cfg["estimate_rollouts"], 0
    for o, (q, _, t) in enumerate(problem.options):
        pol = policies[o]
        ro = option_rollouts(problem.geometry, problem.regions, q, problem.regions.regions[t].centre, pol,
                             pol.theta[None], starts.sampler(q)(2 * n, rng), problem.option_horizon)
        samples += ro.total_steps
        record_estimate(adp, o, ro, n, problem)
    df = adp.to_frame(problem.regions.names)
    df.insert(0, "iteration", spec.round)
    return df, {"samples": samples}


def record_estimate(adp: ADP, o: int, ro: OptionRollouts, n: int, problem: Any) -> None:
    """Option o's row of the ADP from 2n rollouts: the first n estimate R (reward 1 on entering the
    global goal), the next n the discounted successor probabilities P (facts §4.3)."""
    gamma, goal = problem.gamma, problem.regions.goal
    adp.R[o] = np.where(ro.final_region[:n] == goal, gamma ** (ro.steps[:n] - 1), 0.0).mean()
    succ = np.where(ro.final_region[n:] == NONE, len(problem.regions), ro.final_region[n:])
    np.add.at(adp.P[o], succ, gamma ** ro.steps[n:] / n)


def estimate_bounds(spec: JobSpec) -> tuple[Any, dict[str, Any]]:
    """R-AVI's bounds (facts §5.1): per option, min and max over sampled start states of R and P.

    Each of ``bound_states`` start states from D gets ``bound_rollouts``
    rollouts for R and as many again for P, all in one batched rollout.
    """
    cfg = spec.config
    problem = problem_of(cfg)
    rng = np.random.default_rng(spec.seed)
    policies = _policies(spec)
    starts = StartStates(problem, _load(spec.root, spec.inputs.get("distribution")), cfg["start_sampling"])
    m, n = cfg["bound_states"], cfg["bound_rollouts"]
    bounds = ADPBounds.empty(problem.edges)
    k_none, goal, samples = len(problem.regions), problem.regions.goal, 0
    state_of = np.repeat(np.arange(m), n)
    for o, (q, _, t) in enumerate(problem.options):
        pol = policies[o]
        s0 = np.repeat(starts.sampler(q)(m, rng), n, axis=0)
        ro = option_rollouts(problem.geometry, problem.regions, q, problem.regions.regions[t].centre, pol,
                             pol.theta[None], np.concatenate([s0, s0]), problem.option_horizon)
        samples += ro.total_steps
        half = m * n
        r = np.where(ro.final_region[:half] == goal, problem.gamma ** (ro.steps[:half] - 1), 0.0)
        per_state_r = r.reshape(m, n).mean(1)
        succ = np.where(ro.final_region[half:] == NONE, k_none, ro.final_region[half:])
        per_state_p = np.zeros((m, k_none + 1))
        np.add.at(per_state_p, (state_of, succ), problem.gamma ** ro.steps[half:] / n)
        bounds.P_low[o], bounds.P_up[o], bounds.R_low[o], bounds.R_up[o] = bounds_from_samples(per_state_p,
                                                                                               per_state_r)
    df = bounds.to_frame(problem.regions.names)
    df.insert(0, "iteration", spec.round)
    return df, {"samples": samples}


def plan_robust(spec: JobSpec) -> tuple[Any, dict[str, Any]]:
    """R-AVI planning (facts §5.2-5.3) with Theorem 3.1's guarantee and each region's share of the gap."""
    cfg = spec.config
    problem = problem_of(cfg)
    names = problem.regions.names
    bounds = ADPBounds.from_frame(_load(spec.root, spec.inputs["adp"]), names, problem.edges)
    v_low, v_up, sweeps = robust_value_iteration(bounds, cfg["vi_sweeps"], cfg["v_min"], cfg["vi_tolerance"])
    policy = conservative_policy(bounds, v_low)
    path = plan_path(policy, problem.edges, problem.regions.initial)
    gaps = gap_by_region(bounds, v_low, v_up, names, set(path)).set_index("region")
    g = guarantee(bounds, problem.gamma)
    df = pd.DataFrame({
        "iteration": spec.round,
        "region": names,
        "value": v_low[:-1],
        "value_up": v_up[:-1],
        "option": policy[:-1],
        "target": [names[problem.edges[q][policy[q]]] if policy[q] >= 0 else "" for q in range(len(names))],
        "on_plan": [q in set(path) for q in range(len(names))],
        "sweeps": sweeps,
        "region_eps_T": gaps.loc[names, "eps_T"].to_numpy(),
        "region_eps_R": gaps.loc[names, "eps_R"].to_numpy(),
        "eps_T": g.eps_T,
        "eps_R": g.eps_R,
        "regions_times_eps_T": g.s_eps_T,
        "one_minus_gamma": 1 - problem.gamma,
        "assumption_holds": g.assumption_holds,
        "theorem_bound": np.nan if g.bound is None else g.bound,
    })
    return df, {"samples": 0}


def plan(spec: JobSpec) -> tuple[Any, dict[str, Any]]:
    """Value iteration on the estimated ADP and the greedy high-level policy (facts §4.4)."""
    cfg = spec.config
    if cfg.get("method") == "robust":
        return plan_robust(spec)
    problem = problem_of(cfg)
    adp = ADP.from_frame(_load(spec.root, spec.inputs["adp"]), problem.regions.names, problem.edges)
    values, sweeps = value_iteration(adp, cfg["vi_sweeps"], cfg["v_min"], cfg["vi_tolerance"])
    policy = greedy_policy(adp, values)
    path = set(plan_path(policy, problem.edges, problem.regions.initial))
    names = problem.regions.names
    df = pd.DataFrame({
        "iteration": spec.round,
        "region": names,
        "value": values[:-1],
        "option": policy[:-1],
        "target": [names[problem.edges[q][policy[q]]] if policy[q] >= 0 else "" for q in range(len(names))],
        "on_plan": [q in path for q in range(len(names))],
        "sweeps": sweeps,
    })
    return df, {"samples": 0}


def collect(spec: JobSpec) -> tuple[Any, dict[str, Any]]:
    """Walk the plan and add the states where options arrive to D (facts §4.6, steps 4-5)."""
    if is_ant(spec):
        return ant_stages.collect(spec)
    cfg = spec.config
    problem = problem_of(cfg)
    rng = np.random.default_rng(spec.seed)
    policies = _policies(spec)

    def run_option(o: int, source: int, target: int, starts: np.ndarray) -> OptionRollouts:
        pol = policies[o]
        return option_rollouts(problem.geometry, problem.regions, source, problem.regions.regions[target].centre,
                               pol, pol.theta[None], starts, problem.option_horizon)

    return walk_plan(spec, problem, rng, run_option, problem.regions.sample_centre, 2)


def walk_plan(spec: JobSpec, problem: Any, rng: np.random.Generator,
              run_option: Callable[[int, int, int, np.ndarray], OptionRollouts],
              initial_starts: Callable[[int, int, np.random.Generator], np.ndarray],
              dim: int) -> tuple[pd.DataFrame, dict[str, Any]]:
    """The plan walk (facts §4.6): from the initial region, run each planned option from the states
    the previous one arrived at, and add the arrivals to D; ``run_option(o, source, target, starts)``."""
    n = spec.config["collect_rollouts"]
    choice = _load(spec.root, spec.inputs["plan"])["option"].to_numpy()
    names = problem.regions.names
    option_index = {(q, j): o for o, (q, j, _) in enumerate(problem.options)}
    visited = {q for q in range(len(names)) if not problem.edges[q]}
    new: dict[int, np.ndarray] = {}
    cur, samples = problem.regions.initial, 0
    while cur not in visited:
        j = int(choice[cur])
        target = problem.edges[cur][j]
        if cur in new and len(new[cur]):
            starts = new[cur][rng.integers(len(new[cur]), size=n)]
        else:
            starts = initial_starts(cur, n, rng)
        ro = run_option(option_index[(cur, j)], cur, target, starts)
        samples += ro.total_steps
        arrived = ro.final_states[ro.final_region == target]
        new[target] = np.concatenate([new.get(target, np.empty((0, dim))), arrived])
        visited.add(cur)
        cur = target
    df = distribution_frame(_load(spec.root, spec.inputs.get("distribution")), new, names, spec.round, dim)
    return df, {"samples": samples, "added": int(sum(len(s) for s in new.values()))}


def evaluate(spec: JobSpec) -> tuple[Any, dict[str, Any]]:
    """Run the hierarchical policy on the real task with its own seeded episodes (not counted)."""
    if is_ant(spec):
        return ant_stages.evaluate(spec)
    cfg = spec.config
    problem = problem_of(cfg)
    rng = np.random.default_rng(spec.seed)
    policies = _policies(spec)
    plan_df = _load(spec.root, spec.inputs["plan"])
    starts = problem.regions.sample_centre(problem.regions.initial, cfg["episodes"], rng)
    ro = task_rollouts(problem.geometry, problem.regions, policies, option_choice(problem, plan_df), starts,
                       problem.horizon)
    return evaluation_frame(spec, problem, plan_df, ro), {"samples": 0}


def option_choice(problem: Any, plan_df: pd.DataFrame) -> np.ndarray:
    """Index into the option list of the option the plan chooses in each region (-1: none)."""
    option_index = {(q, j): o for o, (q, j, _) in enumerate(problem.options)}
    return np.array([option_index.get((q, int(j)), -1) for q, j in enumerate(plan_df["option"])])


def evaluation_frame(spec: JobSpec, problem: Any, plan_df: pd.DataFrame, ro: TaskRollouts) -> pd.DataFrame:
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


STAGES = {"train": train, "estimate": estimate, "plan": plan, "collect": collect, "evaluate": evaluate}
OUTPUT_KIND = {"train": "policy", "estimate": "adp", "plan": "plan", "collect": "distribution",
               "evaluate": "evaluation"}


def execute(spec: JobSpec) -> JobResult:
    """Worker entry point: run one job and write its payload; errors come back as text."""
    start = time.time()
    try:
        payload, meta, *extra = STAGES[spec.kind](spec)
        companions = [write_payload(spec.root, kind, companion_key(spec.key, kind), part)
                      for kind, part in (extra[0] if extra else {}).items()]
        if companions:
            meta["companions"] = {ref.kind: ref.key for ref in companions}
        ref = write_payload(spec.root, OUTPUT_KIND[spec.kind], spec.key, payload)
        for path in checkpoint_files(spec):
            path.unlink(missing_ok=True)
        return JobResult(spec.key, ref, meta, os.getpid(), start, time.time(), companions=companions)
    except Exception:
        return JobResult(spec.key, None, {}, os.getpid(), start, time.time(), traceback.format_exc())
