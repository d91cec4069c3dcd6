"""Baseline ``hiro``: two-level TD3 with relative subgoals and off-policy goal relabelling (Nachum et
al. 2018), with the settings of the authors' ``efficient-hrl`` rooms configs (the reference facts;
docs/FIDELITY.md A10) and, on the ant, HIRO's standard ones (``jobs/ant_maze_hiro.toml``).

Every ``subgoal_every`` steps the high level picks a subgoal g, a displacement of the goal
coordinates of the observation (``Problem.goal_space``: the rooms' position; the ant's qpos[:15], its
torso position, orientation and joint angles, as HIRO's ant) within ``±subgoal_range`` on the position
(the ant's other 13 coordinates within HIRO's own ranges); in between the subgoal follows the agent,
``g ← s + g − s'``, so it keeps pointing at the same place. The low level acts on (s, g), with the
x, y of s zeroed (``zero_position``, the reference's ``ZERO_OBS``), and is rewarded ``−‖s + g − s'‖``.
The high level acts on s, and on the episode's goal point when goals are sampled; it is rewarded
with the sum over its steps of ``−‖xy' − goal‖`` (times ``reward_scale``). The goal point is, as in
the reference, drawn uniformly over the layout's free box (the maze's interior cells on the ant)
for each training episode (``goal_sampling = "uniform"``) and the centre of the task's goal region
at evaluation; ``"fixed"`` trains on that centre alone (the high level then sees s only).

Both levels are TD3 (``learners.td3.TD3``: twin critics, a state layer then a joint layer with the
action, target smoothing of 0.2 clipped at 0.5 in raw units, delayed actor updates, output layers
drawn in ±0.003), trained as the agent goes after ``initial_episodes`` episodes without updates: the
low level every step, the high level every ``subgoal_every`` steps.

Off-policy correction: a high-level transition sampled from replay is relabelled with the
candidate subgoal (the stored one, the achieved displacement ``s_{t+c} − s_t``, and ``candidates``
draws around it) under which the current low level was most likely to take the stored actions
(the smallest squared error of its actions, in units of the action bounds).

The environment is the final task. ``env_variant = "avi"``: avi-orch's rooms (a collision ends the
episode as a failure; ``crash_penalty = "remaining"`` charges it the worst reward of every step
left, so that crashing never beats going on); ``"hiro"``: the reference's env (a blocked move is
rejected, the state stays, the episode goes on); the ant has no collisions. Success is the task's:
the goal region entered without a collision within ``horizon + 1`` steps. Every env step counts as
a sample.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
import pandas as pd
import torch

from avi_orch.config import Need, factor, need, setting
from avi_orch.families.base import Actor, Problem, Spaces, TaskRollouts
from avi_orch.families.rollouts import Episodes
from avi_orch.learners.base import Learner, TrainJob, TrainOutput, load_arrays, load_checkpoint, save_atomically
from avi_orch.learners.policy import MAX_WIDTH
from avi_orch.learners.td3 import (
    MAX_BATCH,
    MAX_BUFFER,
    MAX_EVERY,
    MAX_STEPS,
    TD3,
    ReplayBuffer,
    TD3Config,
    replay_check,
    td3_memory,
)
from avi_orch.learners.td3 import Actor as TD3Actor

MAX_SUBGOAL_EVERY = 1000
MAX_CANDIDATES = 1000


@dataclass(frozen=True)
class HIROConfig:
    steps: int = setting(50_000, "Counted env steps per round (whole episodes).", gt=0, le=MAX_STEPS)
    # le: the high level's replay stores each segment's states and actions (subgoal_every of each)
    subgoal_every: int = setting(10, "Env steps between the high level's subgoals (the reference's 10).", gt=0,
                                 le=MAX_SUBGOAL_EVERY)
    subgoal_range: float = setting(8.0, "Subgoals move the position by at most ±range per coordinate (the "
                                        "reference's rooms: 8; HIRO's ant: 10).", gt=0)
    hidden: tuple[int, int] = setting((30, 30), "Both levels' actor and critic widths (the reference's 30-30).",
                                      gt=0, le=MAX_WIDTH, length=2)
    actor_lr: float = setting(1e-4, "Actors' Adam learning rate.", gt=0)
    critic_lr: float = setting(1e-3, "Critics' Adam learning rate.", gt=0)
    gamma: float = setting(0.99, "TD discount of both levels.", gt=0, lt=1)
    tau: float = setting(0.005, "Soft target update rate.", gt=0, le=1)
    batch_size: int = setting(100, "Minibatch size of both levels (at most `buffer_size`).", gt=0, le=MAX_BATCH)
    buffer_size: int = setting(200_000, "Replay capacity of each level (transitions; high level: subgoal steps).",
                               gt=0, le=MAX_BUFFER)
    action_noise: float = setting(0.1, "Low-level Gaussian exploration, raw action units (the reference's 0.1).",
                                  gt=0)
    subgoal_noise: float = setting(1.0, "High-level Gaussian exploration, in subgoal units.", gt=0)
    target_noise: float = setting(0.2, "Target smoothing noise of both levels (raw units: the reference's 0.2).",
                                  ge=0)
    target_noise_clip: float = setting(0.5, "Clip of the smoothing noise (raw units: the reference's 0.5).", ge=0)
    target_noise_scale: str = setting("absolute", "absolute: `target_noise` and its clip in raw units on both "
                                                  "levels (the reference); bound: times each level's smallest "
                                                  "bound.", choices=("absolute", "bound"))
    actor_every: int = setting(2, "Train steps between actor updates (TD3's delay).", gt=0, le=MAX_EVERY)
    reward_scale: float = setting(0.1, "Scale of the high level's summed rewards.", gt=0)
    relabel: bool = setting(True, "Off-policy correction of sampled high-level transitions.")
    candidates: int = setting(8, "Relabelling: subgoals drawn around the achieved displacement (plus the "
                                 "stored one and the displacement).", ge=0, le=MAX_CANDIDATES)
    env_variant: str = setting("avi", "Rooms: a collision ends the episode (avi-orch's rooms), or a blocked move "
                                      "is rejected and the episode goes on (HIRO's rooms).", choices=("avi", "hiro"))
    crash_penalty: str = setting("remaining", "env_variant \"avi\": remaining: a collision at step t also costs both "
                                              "levels (horizon − t) × their worst step reward; none: no cost.",
                                 choices=("remaining", "none"))
    zero_position: bool = setting(True, "The low level's actor and critic see the observation with x, y zeroed "
                                        "(the reference's ZERO_OBS).")
    goal_sampling: str = setting("uniform", "Training goal point: uniform over the layout's free box (the ant: "
                                            "the maze's interior cells), the high level seeing it (the "
                                            "reference); fixed: the goal region's centre.",
                                 choices=("uniform", "fixed"))
    initial_episodes: int = setting(5, "First round only: counted episodes of the initial policy before any "
                                       "update (the reference's 5).", ge=0, le=MAX_STEPS)
    engine: str = setting("torch", "Both levels' TD3 update: torch, or compiled (numba; several times faster at "
                                   "the rooms' 30-30; learner.engine of td3).", choices=("torch", "compiled"))
    output_init: float = setting(0.003, "Actor and critic output layers start uniform in ±this (the reference's "
                                        "0.003); 0: PyTorch's default.", ge=0)

    def check(self) -> str | None:
        return replay_check(self.batch_size, self.buffer_size)  # both levels train once a batch is stored

    def memory(self, spaces: Spaces) -> list[Need]:
        """The big arrays of one train job (bytes): both levels' TD3 (the high level's replay also holds
        each segment's states and actions) and a relabelled minibatch's candidate subgoals."""
        c, obs, goal, act = self.subgoal_every, spaces.obs, spaces.goal, spaces.act
        segment = ((c + 1) * obs + c * act + 2) * 4  # seg_states, seg_actions (float32), seg_len (int64)
        lo = td3_memory(self, self.hidden, obs + goal, act, (30, 30))
        seen = obs + (2 if self.goal_sampling == "uniform" else 0)  # the high level's input
        hi = td3_memory(self, self.hidden, seen, goal, (30, 30), (2 * seen + goal + 2) * 4 + segment)
        k = self.candidates + 2
        relabel = need(3 * self.batch_size * k * c * (obs + goal) * 8, factor(self, "batch_size", "learner."),
                       factor(self, "candidates", "learner."), factor(self, "subgoal_every", "learner."))
        return [*lo, *hi, relabel]


def low_input(s: np.ndarray, g: np.ndarray, zero_position: bool) -> np.ndarray:
    """(s, g) along the last axis, with the x, y of s zeroed when ``zero_position`` (ZERO_OBS)."""
    x = np.concatenate([s, g], axis=-1)
    if zero_position:
        x[..., :2] = 0.0
    return x


def goal_box(problem: Any) -> tuple[np.ndarray, np.ndarray]:
    """Where training goal points are drawn: the rooms' free box, from (0, 0) to the layout's extent
    less the outer wall (9-Rooms: (28, 28), the reference's); the ant's interior maze cells (AntMaze:
    (−4, −4) to (20, 20), the reference's)."""
    layout = getattr(problem, "layout", None)
    if layout is not None:
        return np.zeros(2), np.asarray(layout.extent, float) - layout.wall
    from avi_orch.envs.ant import MAZES, SCALING, cell_centres  # mujoco: only for the ant

    maze = MAZES[problem.maze]
    rows, cols = len(maze.structure), len(maze.structure[0])
    inner = np.array([xy for (i, j), xy in cell_centres(maze).items() if 0 < i < rows - 1 and 0 < j < cols - 1])
    return inner.min(0) - SCALING / 2, inner.max(0) + SCALING / 2


def init_output_layers(agent: TD3, scale: float) -> None:
    """The actor's and both critics' output weights and biases uniform in ±``scale`` (the reference's
    ``ddpg_networks``), copied to the targets."""
    with torch.no_grad():
        for p in (agent.actor.net[4].weight, agent.actor.net[4].bias, agent.critics.w3, agent.critics.b3):
            p.uniform_(-scale, scale)  # in place: the hand-written backprop holds these tensors
    agent.actor_target.load_state_dict(agent.actor.state_dict())
    agent.critics_target.load_state_dict(agent.critics.state_dict())


class SubgoalBuffer(ReplayBuffer):
    """High-level replay: (its input at t, g_t, scaled reward sum, its input at t + c, done) plus the
    segment's low-level states and actions, for relabelling. ``sample`` hands TD3 the relabelled batch."""

    SEGMENT = ("seg_states", "seg_actions", "seg_len")
    FIELDS = ReplayBuffer.FIELDS + SEGMENT

    def __init__(self, c: int, size: int, relabel: Any, input_dim: int, goal_dim: int, obs_dim: int,
                 act_dim: int) -> None:
        super().__init__(input_dim, goal_dim, size)
        self.seg_states = np.zeros((size, c + 1, obs_dim), np.float32)
        self.seg_actions = np.zeros((size, c, act_dim), np.float32)
        self.seg_len = np.zeros(size, np.int64)
        self.relabel = relabel

    def add_segment(self, obs: np.ndarray, goal: np.ndarray, rew: float, next_obs: np.ndarray, done: bool,
                    states: np.ndarray, actions: np.ndarray) -> None:
        i, n = self.ptr, len(actions)
        self.seg_states[i], self.seg_actions[i] = 0.0, 0.0
        self.seg_states[i, :n + 1], self.seg_actions[i, :n], self.seg_len[i] = states, actions, n
        self.add(obs, goal, rew, next_obs, done)

    def sample(self, n: int, rng: np.random.Generator) -> tuple[torch.Tensor, ...]:
        idx = rng.integers(len(self), size=n)
        act = self.act[idx]
        if self.relabel is not None:
            act = self.relabel(self.seg_states[idx], self.seg_actions[idx], self.seg_len[idx], act, rng)
        return tuple(torch.from_numpy(np.ascontiguousarray(a, dtype=np.float32))
                     for a in (self.obs[idx], act, self.rew[idx], self.next_obs[idx], self.done[idx]))


class Agent:
    """Both levels and their replay; ``state``/``load_state`` for rounds and checkpoints."""

    def __init__(self, problem: Any, cfg: HIROConfig, seed: int) -> None:
        self.cfg, self.problem, self.reject = cfg, problem, cfg.env_variant == "hiro"
        self.sampled = cfg.goal_sampling == "uniform"
        self.action_bound = np.asarray(problem.action_scale, float)
        self.subgoal_bound = problem.goal_space(cfg.subgoal_range)
        self.goal_low, self.goal_high = goal_box(problem)
        self.task_goal = np.asarray(problem.regions.centres[problem.regions.goal], float)
        obs_dim, goal_dim, act_dim = problem.obs_dim, len(self.subgoal_bound), len(self.action_bound)
        hi_dim = obs_dim + (2 if self.sampled else 0)
        # the worst step rewards, for crash_penalty: the farthest two points of the box apart, and a
        # low-level subgoal of at most the bound plus that distance (g_t = g_0 + s_0 − s_t)
        self.hi_worst = -float(np.linalg.norm(self.goal_high - self.goal_low))
        self.lo_worst = self.hi_worst - float(np.linalg.norm(self.subgoal_bound))
        base = TD3Config(hidden=cfg.hidden, actor_lr=cfg.actor_lr, critic_lr=cfg.critic_lr, gamma=cfg.gamma,
                         tau=cfg.tau, target_every=2, actor_every=cfg.actor_every, batch_size=cfg.batch_size,
                         buffer_size=cfg.buffer_size, timeout_terminal=False, engine=cfg.engine)
        lo_scale = float(self.action_bound.min()) if cfg.target_noise_scale == "bound" else 1.0
        hi_scale = float(self.subgoal_bound.min()) if cfg.target_noise_scale == "bound" else 1.0  # ant: bounds differ
        lo_cfg = replace(base, exploration_std=cfg.action_noise, target_noise=cfg.target_noise * lo_scale,
                         target_noise_clip=cfg.target_noise_clip * lo_scale)
        hi_cfg = replace(base, exploration_std=cfg.subgoal_noise, target_noise=cfg.target_noise * hi_scale,
                         target_noise_clip=cfg.target_noise_clip * hi_scale)
        self.lo = TD3(obs_dim + goal_dim, act_dim, self.action_bound, lo_cfg, seed)
        self.hi = TD3(hi_dim, goal_dim, self.subgoal_bound, hi_cfg, seed + 1)
        if cfg.output_init > 0:
            init_output_layers(self.lo, cfg.output_init)
            init_output_layers(self.hi, cfg.output_init)
            self.lo.reload()
            self.hi.reload()
        self.hi.buffer = SubgoalBuffer(cfg.subgoal_every, cfg.buffer_size, self.relabel if cfg.relabel else None,
                                       hi_dim, goal_dim, obs_dim, act_dim)

    def lo_input(self, s: np.ndarray, g: np.ndarray) -> np.ndarray:
        """The low level's input (s, g) for states (..., obs) and subgoals (..., d)."""
        return low_input(s, g, self.cfg.zero_position)

    def hi_input(self, s: np.ndarray, goal: np.ndarray) -> np.ndarray:
        """The high level's input: s, and the goal point when goals are sampled."""
        return np.concatenate([s, goal]) if self.sampled else s

    def sample_goal(self, rng: np.random.Generator) -> np.ndarray:
        """A training episode's goal point."""
        return rng.uniform(self.goal_low, self.goal_high) if self.sampled else self.task_goal

    def relabel(self, states: np.ndarray, actions: np.ndarray, lengths: np.ndarray, goals: np.ndarray,
                rng: np.random.Generator) -> np.ndarray:
        """The candidate subgoal under which the current low level best reproduces the stored actions."""
        b, c = actions.shape[:2]
        d, bound = len(self.subgoal_bound), self.subgoal_bound
        achieved = states[np.arange(b), lengths, :d] - states[:, 0, :d]
        drawn = rng.normal(achieved[:, None], 0.5 * bound, size=(b, self.cfg.candidates, d))
        cands = np.clip(np.concatenate([goals[:, None], achieved[:, None], drawn], axis=1), -bound, bound)  # (b, k, d)
        k = cands.shape[1]
        # the subgoal each candidate implies along the segment: g_{i+1} = s_i + g_i - s_{i+1}
        g = cands[:, :, None, :] + (states[:, None, :1, :d] - states[:, None, :c, :d])  # (b, k, c, d)
        seen = np.broadcast_to(states[:, None, :c], (b, k, c, states.shape[-1]))
        obs = self.lo_input(seen, g).reshape(-1, states.shape[-1] + d)
        pred = self.lo.policy(obs).reshape(b, k, c, -1)
        err = (((pred - actions[:, None]) / self.action_bound) ** 2).sum(-1)  # (b, k, c)
        mask = np.arange(c)[None, None, :] < lengths[:, None, None]
        best = np.argmax(-(err * mask).sum(-1), axis=1)
        return cands[np.arange(b), best]

    def state(self) -> dict[str, Any]:
        return {"lo": self.lo.state(), "hi": self.hi.state()}

    def replay(self) -> dict[str, np.ndarray]:
        return {f"lo_{k}": v for k, v in self.lo.buffer.state().items()} | {
            f"hi_{k}": v for k, v in self.hi.buffer.state().items()}

    def load_state(self, state: dict[str, Any], replay: dict[str, np.ndarray] | None, rngs: bool) -> None:
        self.hi.load_state(state["hi"], None, rngs)
        self.lo.load_state(state["lo"], None, rngs)  # last: the torch RNG state both saved is the same
        if replay is not None:
            self.lo.buffer.load({k[3:]: v for k, v in replay.items() if k.startswith("lo_")})
            self.hi.buffer.load({k[3:]: v for k, v in replay.items() if k.startswith("hi_")})


def sim_step(problem: Problem, state: np.ndarray, actions: np.ndarray,
             reject: bool) -> tuple[np.ndarray, np.ndarray]:
    """The family's step; ``reject`` (HIRO's rooms): a blocked move leaves the state where it was and
    is no collision."""
    moved, blocked = problem.sim_step(state, actions)
    if reject:
        return np.where(blocked[:, None], state, moved), np.zeros(len(state), dtype=bool)
    return moved, blocked


def episode(agent: Agent, start: np.ndarray, rng: np.random.Generator, counter: list[int],
            learn: bool) -> dict[str, float]:
    """One exploring final-task episode, every transition stored and counted (both levels updated
    when ``learn``); its statistics. Under a sampled goal the episode goes on through the goal region."""
    cfg, problem = agent.cfg, agent.problem
    regions, target = problem.regions, agent.sample_goal(rng)
    d, c = len(agent.subgoal_bound), cfg.subgoal_every
    penalise = cfg.crash_penalty == "remaining"
    state = problem.sim_reset(start[None], rng)
    s = problem.sim_observe(state, 0)[0]
    region = int(regions.locate(problem.sim_position(state))[0])
    losses: list[dict[str, float]] = []
    reached = crashed = False
    ret, t = 0.0, 0
    for t in range(problem.horizon + 1):
        if t % c == 0:
            seg_start = agent.hi_input(s, target)
            goal = agent.hi.act(seg_start, explore=True)
            seg_goal, seg_states, seg_actions, seg_reward = goal.copy(), [s.copy()], [], 0.0
        a = agent.lo.act(agent.lo_input(s, goal), explore=True)
        state, blocked = sim_step(problem, state, a[None], agent.reject)
        s2, crashed, xy = problem.sim_observe(state, t + 1)[0], bool(blocked[0]), problem.sim_position(state)[0]
        new_region = int(regions.locate(xy[None])[0])
        entered = not crashed and new_region == regions.goal and region != regions.goal
        reached, region = reached or entered, new_region
        reward = -float(np.linalg.norm(xy - target))
        ret += reward
        stop = crashed or (entered and not agent.sampled)
        next_goal = s[:d] + goal - s2[:d]
        lo_reward = -float(np.linalg.norm(next_goal))
        if crashed and penalise:  # every step left at the worst reward: crashing never beats going on
            left = problem.horizon - t
            reward, lo_reward = reward + left * agent.hi_worst, lo_reward + left * agent.lo_worst
        counter[0] += 1
        agent.lo.buffer.add(agent.lo_input(s, goal), a, lo_reward, agent.lo_input(s2, next_goal), stop)
        if learn and len(agent.lo.buffer) >= cfg.batch_size:
            losses.append(agent.lo.update())
        seg_states.append(s2.copy())
        seg_actions.append(a)
        seg_reward += reward
        if (t + 1) % c == 0 or stop or t == problem.horizon:
            agent.hi.buffer.add_segment(seg_start, seg_goal, cfg.reward_scale * seg_reward,
                                        agent.hi_input(s2, target), stop, np.array(seg_states),
                                        np.array(seg_actions))
            if learn and len(agent.hi.buffer) >= cfg.batch_size:
                agent.hi.update()
        s, goal = s2, next_goal
        if stop:
            break
    crit = [x["critic_loss"] for x in losses]
    return {"length": t + 1, "return": ret, "success": float(reached), "crash": float(crashed),
            "distance": float(np.linalg.norm(problem.sim_position(state)[0] - target)),
            "critic_loss": float(np.mean(crit)) if crit else np.nan}


class HIRO(Learner):
    """``learner.kind = "hiro"`` (with ``algorithm = "hiro"``): both levels, their optimisers and their
    replay (one npz companion, ``replay``) carry over from round to round; a checkpoint (state and
    replay, tagged with the step) is written between episodes every ``checkpoint_steps`` steps."""

    name = "hiro"
    budget = "steps"
    config = HIROConfig
    carried = ("replay",)
    prunable = ("replay",)

    def train(self, job: TrainJob) -> TrainOutput:
        cfg: HIROConfig = job.config
        problem = job.problem
        agent = Agent(problem, cfg, int(job.seed.generate_state(1)[0]))
        restored = self._restore(job, agent)
        resumed_from = None if restored is None else restored[0]
        counter, history = [0], []
        if restored is not None:
            counter[0], history = restored
        elif job.previous is not None:  # the agent carries over; this job's RNG streams are its own
            agent.load_state(job.previous, job.carried["replay"], rngs=False)
        last = counter[0]
        warmup = cfg.initial_episodes if job.previous is None else 0  # the first round's, as the reference
        while counter[0] < cfg.steps:
            stats = episode(agent, job.starts(1, agent.lo.rng)[0], agent.lo.rng, counter, len(history) >= warmup)
            history.append({"episode": len(history) + 1, "steps": counter[0], **stats})
            saved = job.checkpoint_steps > 0 and counter[0] - last >= job.checkpoint_steps and counter[0] < cfg.steps
            if saved:
                self._save(job, agent, counter[0], history)
                last = counter[0]
            recent = history[-20:]
            record = {"unit": "steps", "done": counter[0], "total": cfg.steps, "episodes": len(history),
                      "success": float(np.mean([h["success"] for h in recent])),
                      "distance": float(np.mean([h["distance"] for h in recent]))}
            job.report(lambda r=record: r, saved)
        meta: dict[str, Any] = {"samples": counter[0], "used": counter[0], "stopped_early": False,
                                "episodes": len(history)}
        if resumed_from is not None:
            meta["resumed_from_step"] = resumed_from
        saved = {k: getattr(cfg, k) for k in ("subgoal_every", "subgoal_range", "env_variant", "zero_position",
                                               "goal_sampling")}
        state = agent.state() | {"config": json.dumps(saved)}
        return TrainOutput(state, meta, pd.DataFrame(history), {"replay": agent.replay()})

    def actor(self, state: dict[str, Any], problem: Problem) -> Actor:
        raise TypeError("a HIRO policy keeps its subgoal between steps: it runs through task_rollouts, "
                        "not as an option")

    def task_rollouts(self, states: list[dict[str, Any]], problem: Problem, starts: np.ndarray,
                      rng: np.random.Generator) -> TaskRollouts:
        """The deterministic two-level policy in the final task, all episodes advancing together; a high
        level trained on sampled goals is given the goal region's centre."""
        state, = states
        saved = json.loads(state["config"])
        c = int(saved["subgoal_every"])
        reject, bound = saved["env_variant"] == "hiro", problem.goal_space(float(saved["subgoal_range"]))
        zero, sampled = bool(saved.get("zero_position", False)), saved.get("goal_sampling", "fixed") == "uniform"
        centre = np.asarray(problem.regions.centres[problem.regions.goal], float)
        d = len(bound)
        lo = self._actor(state["lo"]["actor"], problem.action_scale)
        hi = self._actor(state["hi"]["actor"], bound)
        sim = problem.sim_reset(starts, rng)
        episodes = Episodes(problem, problem.sim_position(sim))
        goal = np.zeros((len(starts), d))
        for t in range(problem.horizon + 1):
            live = episodes.live()
            s = problem.sim_observe(sim[live], t)
            if t % c == 0:
                goal[live] = hi(np.concatenate([s, np.broadcast_to(centre, (len(s), 2))], axis=1) if sampled else s)
            a = np.clip(lo(low_input(s, goal[live], zero)), -problem.action_scale, problem.action_scale)
            sim[live], blocked = sim_step(problem, sim[live], a, reject)
            goal[live] = s[:, :d] + goal[live] - problem.sim_observe(sim[live], t + 1)[:, :d]
            if not episodes.move(live, problem.sim_position(sim[live]), blocked):
                break
        return episodes.rollouts()

    @staticmethod
    def _actor(sd: dict[str, torch.Tensor], bound: np.ndarray) -> Any:
        """A level's deterministic actor as a batched numpy function."""
        hidden = (sd["net.0.weight"].shape[0], sd["net.2.weight"].shape[0])
        net = TD3Actor(sd["net.0.weight"].shape[1], sd["net.4.weight"].shape[0], hidden,
                       torch.as_tensor(bound, dtype=torch.float32))
        net.load_state_dict(sd)
        net.eval()

        def act(x: np.ndarray) -> np.ndarray:
            with torch.no_grad():
                return net(torch.as_tensor(x, dtype=torch.float32)).numpy().astype(float)

        return act

    # ------------------------------------------------------------------ checkpoints
    @staticmethod
    def _save(job: TrainJob, agent: Agent, steps: int, history: list[dict[str, float]]) -> None:
        pt, npz = job.checkpoint_files(".pt", ".replay.npz")
        save_atomically(npz, lambda f: np.savez(f, **agent.replay(), steps=np.array(steps)))
        tag = json.dumps({"steps": steps, "history": history})
        save_atomically(pt, lambda f: torch.save(agent.state() | {"progress": tag}, f))

    @staticmethod
    def _restore(job: TrainJob, agent: Agent) -> tuple[int, list[dict[str, float]]] | None:
        if job.checkpoint is None:
            return None
        pt, npz = job.checkpoint_files(".pt", ".replay.npz")
        state = load_checkpoint(pt) if npz.exists() else None
        if state is None:
            return None
        try:
            tag = json.loads(state.pop("progress"))
            replay = load_arrays(npz)
            if replay is None:  # failed its checksum (and is gone): the pair is of no use
                pt.unlink(missing_ok=True)
                return None
            if int(replay.pop("steps")) != tag["steps"]:
                return None
            agent.load_state(state, replay, rngs=True)
        except Exception:
            pt.unlink(missing_ok=True)
            npz.unlink(missing_ok=True)
            return None
        return tag["steps"], tag["history"]
