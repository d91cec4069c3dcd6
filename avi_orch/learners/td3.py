"""TD3 (Fujimoto et al. 2018) in torch, with the reference's ant settings (facts §3.4).

Written to be read top to bottom, CleanRL style. ``TD3.state()`` returns every
piece of learner state (actor, critics, targets, optimiser states, the replay
buffer and counters) as tensors, so it can be saved with ``torch.save`` and
loaded with ``weights_only=True``; that is how the state carries across A-AVI
rounds and checkpoints.

Where the paper and the code differ we follow the code, as marked: one
gradient step per env step, the actor updated every step (no delayed policy
update), target networks updated every 2 train steps.

``train_td3`` trains one edge's option for a round (facts §3.2, §3.4) in the
edge MDP: start states from D_source, the episode ends on entering any other
region or after ``max_steps + 1`` steps, reward −‖xy − centre(target)‖ each
step. Deliberate change (Q17): a timeout is *not* a terminal for the TD
target (``timeout_terminal = false``); the reference's behaviour is
``timeout_terminal = true``.

Speed (measured in bench/ant_bench.py against bench/plain_td3.py): fused Adam,
the critic's parameters frozen while the actor's loss backpropagates through
it, and one foreach lerp for the target networks. The env step (one mujoco
rollout call) is ~4% of a training step; the update is the cost.
"""

from __future__ import annotations

import json
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import cached_property
from typing import TYPE_CHECKING

import numpy as np
import torch
from torch import nn

if TYPE_CHECKING:
    from avi_orch.envs.ant import AntBatch
    from avi_orch.regions import RegionSet


@dataclass(frozen=True)
class TD3Config:
    hidden: tuple[int, int] = (300, 300)
    actor_lr: float = 1e-4
    critic_lr: float = 1e-3
    gamma: float = 0.95  # the TD discount (the ADP's stays 0.99)
    tau: float = 0.005
    target_every: int = 2  # [code] soft target update every 2 train steps
    actor_every: int = 1  # [code] no delayed policy update (the paper's TD3 uses 2)
    target_noise: float = 0.2  # raw action units, as the code
    target_noise_clip: float = 0.5
    exploration_std: float = 3.0  # = 0.1 x the action bound 30
    batch_size: int = 100
    buffer_size: int = 200_000
    train_every: int = 1  # [code] one train step per env step; the paper: every 2 env steps
    steps: int = 100_000  # counted env steps per option per A-AVI round (whole episodes, as the code)
    warmup: int = 500  # first round only: steps of the noisy initial policy, no updates, not counted
    timeout_terminal: bool = False  # True: the reference's Q17 (a timeout ends the TD target)
    push_penalty: float = 10.0  # AntPush: subtracted while the block's y displacement exceeds 0.01


class Actor(nn.Module):
    def __init__(self, obs_dim: int, act_dim: int, hidden: tuple[int, int], bound: float) -> None:
        super().__init__()
        self.net = nn.Sequential(nn.Linear(obs_dim, hidden[0]), nn.ReLU(), nn.Linear(hidden[0], hidden[1]),
                                 nn.ReLU(), nn.Linear(hidden[1], act_dim), nn.Tanh())
        self.bound = bound

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.net(obs) * self.bound


class Critic(nn.Module):
    """observation → 300 → concat action → 300 → 1, as the reference's critic."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: tuple[int, int]) -> None:
        super().__init__()
        self.obs_layer = nn.Sequential(nn.Linear(obs_dim, hidden[0]), nn.ReLU())
        self.joint = nn.Sequential(nn.Linear(hidden[0] + act_dim, hidden[1]), nn.ReLU(), nn.Linear(hidden[1], 1))

    def forward(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        return self.joint(torch.cat([self.obs_layer(obs), act], dim=-1)).squeeze(-1)


class ReplayBuffer:
    """Uniform replay in preallocated numpy arrays (no pickles: its state is plain arrays)."""

    def __init__(self, obs_dim: int, act_dim: int, size: int) -> None:
        self.obs = np.zeros((size, obs_dim), np.float32)
        self.act = np.zeros((size, act_dim), np.float32)
        self.rew = np.zeros(size, np.float32)
        self.next_obs = np.zeros((size, obs_dim), np.float32)
        self.done = np.zeros(size, np.float32)
        self.size, self.ptr, self.full = size, 0, False

    def __len__(self) -> int:
        return self.size if self.full else self.ptr

    def add(self, obs: np.ndarray, act: np.ndarray, rew: float, next_obs: np.ndarray, done: bool) -> None:
        i = self.ptr
        self.obs[i], self.act[i], self.rew[i], self.next_obs[i], self.done[i] = obs, act, rew, next_obs, done
        self.ptr = (i + 1) % self.size
        self.full |= self.ptr == 0

    FIELDS = ("obs", "act", "rew", "next_obs", "done")

    def state(self) -> dict[str, np.ndarray]:
        """The filled part of the ring as plain arrays plus the write position (for npz)."""
        n = len(self)
        return {k: getattr(self, k)[:n].copy() for k in self.FIELDS} | {"ptr": np.array(self.ptr)}

    def load(self, arrays: dict[str, np.ndarray]) -> None:
        """Restore ``state()``: exactly when the capacity matches, else the newest transitions in order."""
        n, ptr = len(arrays["rew"]), int(arrays["ptr"])
        full = ptr < n  # a full ring's write position lies inside it
        order = np.r_[ptr:n, 0:ptr] if full else np.arange(n)
        if n == self.size or not full:  # the same layout fits as it is
            keep = np.arange(min(n, self.size))
            self.ptr, self.full = (ptr if full else n) % self.size, n == self.size
        else:
            keep = order[-self.size:]
            self.ptr, self.full = len(keep) % self.size, len(keep) == self.size
        for k in self.FIELDS:
            getattr(self, k)[:len(keep)] = arrays[k][keep]

    def sample(self, n: int, rng: np.random.Generator) -> tuple[torch.Tensor, ...]:
        idx = rng.integers(len(self), size=n)
        return tuple(torch.from_numpy(a[idx]) for a in (self.obs, self.act, self.rew, self.next_obs, self.done))


class TD3:
    def __init__(self, obs_dim: int, act_dim: int, bound: float, config: TD3Config, seed: int) -> None:
        self.config, self.bound = config, bound
        torch.manual_seed(seed)
        self.rng = np.random.default_rng(seed)
        self.actor = Actor(obs_dim, act_dim, config.hidden, bound)
        self.critics = nn.ModuleList([Critic(obs_dim, act_dim, config.hidden) for _ in range(2)])
        self.actor_target = Actor(obs_dim, act_dim, config.hidden, bound)
        self.critics_target = nn.ModuleList([Critic(obs_dim, act_dim, config.hidden) for _ in range(2)])
        self.actor_target.load_state_dict(self.actor.state_dict())
        self.critics_target.load_state_dict(self.critics.state_dict())
        self.actor_opt = torch.optim.Adam(self.actor.parameters(), lr=config.actor_lr, fused=True)
        self.critic_opt = torch.optim.Adam(self.critics.parameters(), lr=config.critic_lr, fused=True)
        self.buffer = ReplayBuffer(obs_dim, act_dim, config.buffer_size)
        self.train_steps = 0

    def act(self, obs: np.ndarray, explore: bool) -> np.ndarray:
        with torch.no_grad():
            a = self.actor(torch.as_tensor(obs, dtype=torch.float32)).numpy()
        if explore:
            a = a + self.rng.normal(0.0, self.config.exploration_std, size=a.shape)
        return np.clip(a, -self.bound, self.bound)

    def update(self) -> dict[str, float]:
        cfg = self.config
        obs, act, rew, next_obs, done = self.buffer.sample(cfg.batch_size, self.rng)
        with torch.no_grad():
            noise = (torch.randn_like(act) * cfg.target_noise).clamp(-cfg.target_noise_clip, cfg.target_noise_clip)
            next_act = (self.actor_target(next_obs) + noise).clamp(-self.bound, self.bound)
            target_q = torch.min(*(c(next_obs, next_act) for c in self.critics_target))
            target = rew + cfg.gamma * (1.0 - done) * target_q  # timeouts count as terminal, as the code (Q17)
        critic_loss = sum(nn.functional.huber_loss(c(obs, act), target) for c in self.critics)
        self.critic_opt.zero_grad()
        critic_loss.backward()
        self.critic_opt.step()
        out = {"critic_loss": float(critic_loss.detach())}
        self.train_steps += 1
        if self.train_steps % cfg.actor_every == 0:
            critic = self.critics[0]
            critic.requires_grad_(False)  # the actor's loss needs no critic weight gradients
            actor_loss = -critic(obs, self.actor(obs)).mean()
            self.actor_opt.zero_grad()
            actor_loss.backward()
            self.actor_opt.step()
            critic.requires_grad_(True)
            out["actor_loss"] = float(actor_loss.detach())
        if self.train_steps % cfg.target_every == 0:
            with torch.no_grad():
                torch._foreach_lerp_(self._target_params, self._online_params, cfg.tau)
        return out

    @property
    def _online_params(self) -> list[torch.Tensor]:
        return [*self.actor.parameters(), *self.critics.parameters()]

    @property
    def _target_params(self) -> list[torch.Tensor]:
        return [*self.actor_target.parameters(), *self.critics_target.parameters()]

    # ------------------------------------------------------------------ persistence
    def state(self) -> dict[str, object]:
        """Networks, targets, optimisers, counters and RNGs as tensors (``torch.load(weights_only=True)``).

        The replay buffer is separate (``replay``): plain arrays, stored as npz.
        """
        return {
            "actor": self.actor.state_dict(), "critics": self.critics.state_dict(),
            "actor_target": self.actor_target.state_dict(), "critics_target": self.critics_target.state_dict(),
            "actor_opt": self.actor_opt.state_dict(), "critic_opt": self.critic_opt.state_dict(),
            "train_steps": self.train_steps, "rng": json.dumps(self.rng.bit_generator.state),
            "torch_rng": torch.get_rng_state(),
        }

    def replay(self) -> dict[str, np.ndarray]:
        return self.buffer.state()

    def load_state(self, state: dict[str, object], replay: dict[str, np.ndarray] | None = None,
                   rngs: bool = True) -> None:
        """Restore ``state()`` (and a ``replay()``); ``rngs=False`` keeps this learner's own RNG streams."""
        self.actor.load_state_dict(state["actor"])
        self.critics.load_state_dict(state["critics"])
        self.actor_target.load_state_dict(state["actor_target"])
        self.critics_target.load_state_dict(state["critics_target"])
        self.actor_opt.load_state_dict(state["actor_opt"])
        self.critic_opt.load_state_dict(state["critic_opt"])
        self.train_steps = int(state["train_steps"])
        if rngs:
            self.rng.bit_generator.state = json.loads(state["rng"])
            torch.set_rng_state(state["torch_rng"])
        if replay is not None:
            self.buffer.load(replay)


@dataclass
class TD3Progress:
    """Counters of one ``train_td3`` call; with the learner's state, enough to resume it bit-identically."""

    steps: int = 0  # counted env steps
    warmup_done: int = 0
    episodes: int = 0
    successes: deque[bool] = field(default_factory=lambda: deque(maxlen=20))  # recent training episodes

    @property
    def recent_success(self) -> float:
        return float(np.mean(self.successes)) if self.successes else 0.0


@dataclass(frozen=True)
class EdgeMDP:
    """The per-edge training MDP of facts §3.2 in a batched simulator (see ``avi_orch.envs.ant.AntBatch``)."""

    batch: AntBatch
    regions: RegionSet  # over the torso xy
    source: int
    target: int
    max_steps: int
    push_penalty: float = 0.0  # AntPush only

    @cached_property
    def target_centre(self) -> np.ndarray:
        return self.regions.regions[self.target].centre

    def reward(self, obs: np.ndarray) -> float:
        r = -float(np.linalg.norm(obs[:2] - self.target_centre))
        if self.push_penalty and obs[16] > 0.01:  # the block pushed north jams the exit
            r -= self.push_penalty
        return r


def train_td3(agent: TD3, mdp: EdgeMDP, sample_starts: Callable[[int, np.random.Generator], np.ndarray],
              progress: TD3Progress, warmup: int, total: int,
              on_episode: Callable[[TD3Progress], None] | None = None) -> TD3Progress:
    """Run whole episodes of the edge MDP until ``total`` counted steps, one update per counted step.

    The first ``warmup`` steps (first round only) fill the buffer with the noisy initial policy and
    are neither trained on nor counted; every ``train_every`` counted steps get one update (1: the
    code). ``on_episode`` is called after every episode (checkpoints, progress reports); the loop
    only stops between episodes, so a checkpoint there resumes exactly.
    """
    cfg, rng = agent.config, agent.rng
    batch, regions = mdp.batch, mdp.regions
    while progress.warmup_done < warmup or progress.steps < total:
        state = batch.reset(sample_starts(1, rng), rng)
        obs = batch.obs(state, 0)[0]
        success = False
        for t in range(1, mdp.max_steps + 2):  # at most max_steps + 1 steps (facts §6.1)
            act = agent.act(obs, explore=True)
            state = batch.step(state, act[None])
            next_obs = batch.obs(state, t)[0]
            region = int(regions.locate(next_obs[None, :2])[0])
            terminated = region >= 0 and region != mdp.source
            timeout = not terminated and t > mdp.max_steps
            done = terminated or (timeout and cfg.timeout_terminal)
            agent.buffer.add(obs, act, mdp.reward(next_obs), next_obs, done)
            if progress.warmup_done < warmup:
                progress.warmup_done += 1
            else:
                progress.steps += 1
                if len(agent.buffer) >= cfg.batch_size and progress.steps % cfg.train_every == 0:
                    agent.update()
            obs = next_obs
            if terminated or timeout:
                success = region == mdp.target
                break
        progress.episodes += 1
        progress.successes.append(success)
        if on_episode is not None:
            on_episode(progress)
    return progress
