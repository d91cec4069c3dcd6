"""TD3 (Fujimoto et al. 2018) in torch, with the reference's ant settings (facts §3.4).

Written to be read top to bottom, CleanRL style. ``TD3.state()`` returns every
piece of learner state (actor, critics, targets, optimiser states, the replay
buffer and counters) as tensors, so it can be saved with ``torch.save`` and
loaded with ``weights_only=True``; that is how the state carries across A-AVI
rounds and checkpoints.

Where the paper and the code differ we follow the code, as marked: one
gradient step per env step, the actor updated every step (no delayed policy
update), target networks updated every 2 train steps.

Status: the learner only (issue #5 is open); it is not wired into the ant pipeline yet.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import nn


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
        self.actor_opt = torch.optim.Adam(self.actor.parameters(), lr=config.actor_lr)
        self.critic_opt = torch.optim.Adam(self.critics.parameters(), lr=config.critic_lr)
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
            actor_loss = -self.critics[0](obs, self.actor(obs)).mean()
            self.actor_opt.zero_grad()
            actor_loss.backward()
            self.actor_opt.step()
            out["actor_loss"] = float(actor_loss.detach())
        if self.train_steps % cfg.target_every == 0:
            with torch.no_grad():
                for net, tgt in ((self.actor, self.actor_target), (self.critics, self.critics_target)):
                    for p, tp in zip(net.parameters(), tgt.parameters(), strict=True):
                        tp.lerp_(p, cfg.tau)
        return out

    # ------------------------------------------------------------------ persistence
    def state(self) -> dict[str, object]:
        """All learner state as tensors and plain values (loadable with ``weights_only=True``)."""
        b = self.buffer
        return {
            "actor": self.actor.state_dict(), "critics": self.critics.state_dict(),
            "actor_target": self.actor_target.state_dict(), "critics_target": self.critics_target.state_dict(),
            "actor_opt": self.actor_opt.state_dict(), "critic_opt": self.critic_opt.state_dict(),
            "buffer": {k: torch.from_numpy(getattr(b, k)[:len(b)].copy())
                       for k in ("obs", "act", "rew", "next_obs", "done")},
            "buffer_ptr": b.ptr, "buffer_full": b.full, "train_steps": self.train_steps,
            "rng": str(self.rng.bit_generator.state), "torch_rng": torch.get_rng_state(),
        }

    def load_state(self, state: dict[str, object]) -> None:
        import ast

        self.actor.load_state_dict(state["actor"])
        self.critics.load_state_dict(state["critics"])
        self.actor_target.load_state_dict(state["actor_target"])
        self.critics_target.load_state_dict(state["critics_target"])
        self.actor_opt.load_state_dict(state["actor_opt"])
        self.critic_opt.load_state_dict(state["critic_opt"])
        b = self.buffer
        for k, v in state["buffer"].items():
            getattr(b, k)[: len(v)] = v.numpy()
        b.ptr, b.full = int(state["buffer_ptr"]), bool(state["buffer_full"])
        self.train_steps = int(state["train_steps"])
        self.rng.bit_generator.state = ast.literal_eval(state["rng"])
        torch.set_rng_state(state["torch_rng"])
