"""The A-AVI stages for the ant mazes (facts §6): TD3 options, MuJoCo rollouts.

Same jobs, inputs and outputs as the rooms stages in ``avi_orch.stages``,
which dispatch here when a task's problem has ``env = "ant"``. Differences:

* a train job continues the edge's TD3 learner. Its output is the learner
  (actor, critics, targets, optimiser states: a torch file) plus a companion
  ``replay`` artifact, the replay buffer as npz; the next round's job reads
  both (facts §3.4: everything is retained across rounds);
* within a job, a checkpoint (learner + buffer + counters + RNG states) is
  written between episodes every ``checkpoint_steps`` counted steps, and a
  progress file (steps done, recent success) for the coordinator to show;
* a distribution D stores full observations, and a start state taken from D
  overwrites the ant's qpos and qvel (facts §6.1).
"""

from __future__ import annotations

import json
import os
import time
from collections import deque
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from avi_orch import stages  # a cycle: stages dispatches here; names are looked up at call time
from avi_orch.envs.ant import MAZES, AntBatch, sample_start
from avi_orch.learners.td3 import TD3, Actor, EdgeMDP, TD3Config, TD3Progress, train_td3
from avi_orch.planning import ADP
from avi_orch.regions import RegionSet
from avi_orch.rollouts import OptionRollouts, ant_option_rollouts, ant_task_rollouts
from avi_orch.store import Arrays

if TYPE_CHECKING:
    from avi_orch.stages import JobSpec

ACTION_BOUND = 30.0
ACT_DIM = 8


class AntProblem:
    """A maze, its regions over the torso xy and its graph, rebuilt from a job's config."""

    kind = "ant"

    def __init__(self, spec: dict[str, Any]) -> None:
        self.maze: str = spec["maze"]
        self.batch = AntBatch(self.maze)
        self.regions = RegionSet.from_list(spec["regions"], initial=spec["initial"], goal=spec["goal"])
        self.edges: list[list[int]] = spec["edges"]
        self.gamma: float = spec["gamma"]
        self.horizon: int = spec["horizon"]
        self.option_horizon: int = spec["option_horizon"]
        self.options = [(q, j, t) for q, out in enumerate(self.edges) for j, t in enumerate(out)]
        self.obs_dim = self.batch.obs_dim

    def default_starts(self, region: int, n: int, rng: np.random.Generator) -> np.ndarray:
        """The region's own sampler (facts §6.2-6.4, Q18 fixed)."""
        return np.stack([sample_start(self.maze, region, rng) for _ in range(n)])


def td3_config(learner: dict[str, Any]) -> TD3Config:
    return TD3Config(**{**learner, "hidden": tuple(learner["hidden"])})


def new_agent(problem: AntProblem, config: TD3Config, seed: np.random.SeedSequence) -> TD3:
    return TD3(problem.obs_dim, ACT_DIM, ACTION_BOUND, config, int(seed.generate_state(1)[0]))


def actor_of(learner_state: dict[str, Any]) -> Callable[[np.ndarray], np.ndarray]:
    """The option's policy: the deterministic actor (clipped), batched over observations."""
    sd = learner_state["actor"]
    hidden = (sd["net.0.weight"].shape[0], sd["net.2.weight"].shape[0])
    actor = Actor(sd["net.0.weight"].shape[1], sd["net.4.weight"].shape[0], hidden, ACTION_BOUND)
    actor.load_state_dict(sd)
    actor.eval()

    def act(obs: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            a = actor(torch.as_tensor(obs, dtype=torch.float32)).numpy()
        return np.clip(a, -ACTION_BOUND, ACTION_BOUND).astype(float)

    return act


# ----------------------------------------------------------------------------- checkpoints and progress

def _paths(spec: JobSpec) -> tuple[Path, Path]:
    pt = stages.checkpoint_path(spec)
    return pt, pt.with_suffix(".replay.npz")


def save_checkpoint(spec: JobSpec, agent: TD3, progress: TD3Progress) -> None:
    """Learner (torch) and buffer (npz), each atomically; the buffer first, both tagged with the step."""
    pt, npz = _paths(spec)
    pt.parent.mkdir(parents=True, exist_ok=True)
    tag = {"steps": progress.steps, "warmup_done": progress.warmup_done, "episodes": progress.episodes,
           "successes": [bool(x) for x in progress.successes]}
    tmp = npz.with_suffix(f".{os.getpid()}.tmp")
    with open(tmp, "wb") as f:
        np.savez(f, **agent.replay(), steps=np.array(progress.steps), episodes=np.array(progress.episodes))
    os.replace(tmp, npz)
    tmp = pt.with_suffix(f".{os.getpid()}.tmp")
    torch.save(agent.state() | {"progress": json.dumps(tag)}, tmp)
    os.replace(tmp, pt)


def load_checkpoint(spec: JobSpec, agent: TD3) -> TD3Progress | None:
    """Resume from the job's checkpoint when both halves exist and belong together; else None."""
    pt, npz = _paths(spec)
    if not (pt.exists() and npz.exists()):
        return None
    try:
        state = torch.load(pt, weights_only=True)
        tag = json.loads(state.pop("progress"))
        with np.load(npz, allow_pickle=False) as arrays:
            replay = dict(arrays)
        if int(replay.pop("steps")) != tag["steps"] or int(replay.pop("episodes")) != tag["episodes"]:
            return None  # killed between writing the two halves: the pair does not match
        agent.load_state(state, replay)
    except Exception:  # a damaged checkpoint only costs the work since the job started
        pt.unlink(missing_ok=True)
        npz.unlink(missing_ok=True)
        return None
    return TD3Progress(tag["steps"], tag["warmup_done"], tag["episodes"], deque(tag["successes"], maxlen=20))


def progress_path(spec: JobSpec) -> Path:
    return Path(spec.root) / "progress" / f"{spec.key}.json"


def report_progress(spec: JobSpec, record: dict[str, Any]) -> None:
    path = progress_path(spec)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(f".{os.getpid()}.tmp")
    tmp.write_text(json.dumps(record))
    os.replace(tmp, path)


# ----------------------------------------------------------------------------- stages

def train(spec: JobSpec) -> tuple[Any, dict[str, Any], dict[str, Any]]:
    """Continue TD3 training of one edge's option from D_source for one round (facts §3.4, §4.2)."""
    cfg = spec.config
    problem: AntProblem = stages.problem_of(cfg)
    config = td3_config(cfg["learner"])
    agent = new_agent(problem, config, spec.seed)
    first_round = spec.inputs.get("policy") is None
    progress = load_checkpoint(spec, agent)
    resumed_from = None if progress is None else progress.steps
    if progress is None:
        progress = TD3Progress()
        if not first_round:  # the learner and its buffer carry over; this job's RNG streams are its own
            agent.load_state(stages._load(spec.root, spec.inputs["policy"]),
                             stages._load(spec.root, spec.inputs["replay"]), rngs=False)
    q, t = cfg["source"], cfg["target"]
    starts = stages.StartStates(problem, stages._load(spec.root, spec.inputs.get("distribution")),
                                cfg["start_sampling"])
    mdp = EdgeMDP(problem.batch, problem.regions, q, t, problem.option_horizon,
                  config.push_penalty if MAZES[problem.maze].block == "push" else 0.0)
    warmup = config.warmup if first_round else 0
    last = {"checkpoint": progress.steps, "report": 0.0}

    def on_episode(p: TD3Progress) -> None:
        saved = spec.checkpoint_steps > 0 and p.steps - last["checkpoint"] >= spec.checkpoint_steps \
            and p.steps < config.steps
        if saved:
            save_checkpoint(spec, agent, p)
            last["checkpoint"] = p.steps
        now = time.monotonic()
        if saved or now - last["report"] >= 1.0:  # at most once a second, and with every checkpoint
            report_progress(spec, {"steps": p.steps, "total": config.steps, "episodes": p.episodes,
                                   "recent_success": p.recent_success})
            last["report"] = now

    train_td3(agent, mdp, starts.sampler(q), progress, warmup, config.steps, on_episode)
    meta: dict[str, Any] = {"samples": progress.steps, "episodes": progress.episodes,
                            "recent_success": progress.recent_success, "warmup": progress.warmup_done,
                            "buffer": len(agent.buffer), "train_steps": agent.train_steps}
    if resumed_from is not None:
        meta["resumed_from_step"] = resumed_from
    return agent.state(), meta, {"replay": Arrays(agent.replay())}


def _actors(spec: JobSpec) -> list[Callable[[np.ndarray], np.ndarray]]:
    return [actor_of(stages._load(spec.root, ref)) for ref in spec.inputs["policies"]]


def estimate(spec: JobSpec) -> tuple[Any, dict[str, Any]]:
    """P and R of every option from 2n rollouts started in D (facts §4.3): the first n for R, the rest for P."""
    cfg = spec.config
    problem: AntProblem = stages.problem_of(cfg)
    rng = np.random.default_rng(spec.seed)
    actors = _actors(spec)
    starts = stages.StartStates(problem, stages._load(spec.root, spec.inputs.get("distribution")),
                                cfg["start_sampling"])
    adp = ADP.empty(problem.edges)
    n, samples = cfg["estimate_rollouts"], 0
    for o, (q, _, _) in enumerate(problem.options):
        ro = ant_option_rollouts(problem.batch, problem.regions, q, actors[o], starts.sampler(q)(2 * n, rng),
                                 problem.option_horizon, rng)
        samples += ro.total_steps
        stages.record_estimate(adp, o, ro, n, problem)
    df = adp.to_frame(problem.regions.names)
    df.insert(0, "iteration", spec.round)
    return df, {"samples": samples}


def collect(spec: JobSpec) -> tuple[Any, dict[str, Any]]:
    """Walk the plan and add the observations where options arrive to D (facts §4.6)."""
    problem: AntProblem = stages.problem_of(spec.config)
    rng = np.random.default_rng(spec.seed)
    actors = _actors(spec)

    def run_option(o: int, source: int, target: int, starts: np.ndarray) -> OptionRollouts:
        return ant_option_rollouts(problem.batch, problem.regions, source, actors[o], starts,
                                   problem.option_horizon, rng)

    return stages.walk_plan(spec, problem, rng, run_option, problem.default_starts, problem.obs_dim)


def evaluate(spec: JobSpec) -> tuple[Any, dict[str, Any]]:
    """The hierarchical policy on the final task (≤ horizon + 1 steps, start = region 0's sampler)."""
    cfg = spec.config
    problem: AntProblem = stages.problem_of(cfg)
    rng = np.random.default_rng(spec.seed)
    actors = _actors(spec)
    plan_df = stages._load(spec.root, spec.inputs["plan"])
    starts = problem.default_starts(problem.regions.initial, cfg["episodes"], rng)
    ro = ant_task_rollouts(problem.batch, problem.regions, actors, stages.option_choice(problem, plan_df), starts,
                           problem.horizon, rng)
    return stages.evaluation_frame(spec, problem, plan_df, ro), {"samples": 0}
