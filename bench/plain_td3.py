"""A plain single-file TD3 loop (CleanRL style) at the ant's sizes: the baseline of bench/ant_bench.py.

One gymnasium env stepped per transition, two separate critics, PyTorch's
default Adam, a per-step ``.item()``-style loss read-out, a per-parameter
Python loop for the soft target update (``PlainTD3.update`` is its train step).
Same networks (300-300), batch 100, actor every step, targets every 2 steps, as
avi-orch's TD3 at the reference's settings. Run directly:
``python bench/plain_td3.py STEPS``.
"""

from __future__ import annotations

import sys
import time

import numpy as np
import torch
from torch import nn

from avi_orch.envs.ant import AntMazeEnv


class QNetwork(nn.Module):
    def __init__(self, obs_dim: int, act_dim: int) -> None:
        super().__init__()
        self.fc1 = nn.Linear(obs_dim, 300)
        self.fc2 = nn.Linear(300 + act_dim, 300)
        self.fc3 = nn.Linear(300, 1)

    def forward(self, x: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        x = torch.relu(self.fc1(x))
        return self.fc3(torch.relu(self.fc2(torch.cat([x, a], 1))))


class Actor(nn.Module):
    def __init__(self, obs_dim: int, act_dim: int) -> None:
        super().__init__()
        self.fc1, self.fc2, self.fc_mu = nn.Linear(obs_dim, 300), nn.Linear(300, 300), nn.Linear(300, act_dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.tanh(self.fc_mu(torch.relu(self.fc2(torch.relu(self.fc1(x)))))) * 30.0


class PlainTD3:
    """The loop's state and its train step, so that bench/ant_bench.py can time the update alone."""

    def __init__(self, obs_dim: int = 30, act_dim: int = 8, seed: int = 0, size: int = 200_000) -> None:
        torch.manual_seed(seed)
        self.rng = np.random.default_rng(seed)
        self.actor, self.actor_t = Actor(obs_dim, act_dim), Actor(obs_dim, act_dim)
        self.qf1, self.qf2, self.qf1_t, self.qf2_t = (QNetwork(obs_dim, act_dim) for _ in range(4))
        self.actor_t.load_state_dict(self.actor.state_dict())
        self.qf1_t.load_state_dict(self.qf1.state_dict())
        self.qf2_t.load_state_dict(self.qf2.state_dict())
        self.q_opt = torch.optim.Adam(list(self.qf1.parameters()) + list(self.qf2.parameters()), lr=1e-3)
        self.a_opt = torch.optim.Adam(self.actor.parameters(), lr=1e-4)
        self.buf_o, self.buf_a = np.zeros((size, obs_dim), np.float32), np.zeros((size, act_dim), np.float32)
        self.buf_r, self.buf_n = np.zeros(size, np.float32), np.zeros((size, obs_dim), np.float32)
        self.buf_d = np.zeros(size, np.float32)
        self.n, self.step = 0, 0

    def act(self, obs: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            a = self.actor(torch.Tensor(obs).unsqueeze(0))[0].numpy()
        return np.clip(a + self.rng.normal(0, 3.0, len(a)), -30, 30)

    def add(self, obs: np.ndarray, a: np.ndarray, reward: float, next_obs: np.ndarray, term: bool) -> None:
        n = self.n
        self.buf_o[n], self.buf_a[n], self.buf_r[n], self.buf_n[n], self.buf_d[n] = obs, a, reward, next_obs, term
        self.n += 1

    def update(self) -> None:
        idx = self.rng.integers(self.n, size=100)
        o, ac, r, no, d = (torch.from_numpy(x[idx]) for x in (self.buf_o, self.buf_a, self.buf_r, self.buf_n,
                                                                self.buf_d))
        with torch.no_grad():
            noise = (torch.randn_like(ac) * 0.2).clamp(-0.5, 0.5)
            na = (self.actor_t(no) + noise).clamp(-30, 30)
            target = r + 0.95 * (1 - d) * torch.min(self.qf1_t(no, na), self.qf2_t(no, na)).view(-1)
        q_loss = nn.functional.huber_loss(self.qf1(o, ac).view(-1), target) + \
            nn.functional.huber_loss(self.qf2(o, ac).view(-1), target)
        self.q_opt.zero_grad()
        q_loss.backward()
        self.q_opt.step()
        a_loss = -self.qf1(o, self.actor(o)).mean()
        self.a_opt.zero_grad()
        a_loss.backward()
        self.a_opt.step()
        _ = q_loss.item(), a_loss.item()
        if self.step % 2 == 0:
            for net, tgt in ((self.actor, self.actor_t), (self.qf1, self.qf1_t), (self.qf2, self.qf2_t)):
                for p, tp in zip(net.parameters(), tgt.parameters(), strict=True):
                    tp.data.copy_(0.005 * p.data + 0.995 * tp.data)
        self.step += 1


def main(total: int = 2000, warmup: int = 500, seed: int = 0) -> dict[str, float]:
    torch.set_num_threads(1)
    env = AntMazeEnv("AntMaze", horizon=100)
    td3 = PlainTD3(seed=seed)
    obs, _ = env.reset(seed=seed)
    t_env, t_update, t0 = 0.0, 0.0, 0.0
    for step in range(warmup + total):
        if step == warmup:
            t0 = time.perf_counter()
        s = time.perf_counter()
        a = td3.act(obs)
        next_obs, _, term, trunc, _ = env.step(a)
        td3.add(obs, a, -float(np.linalg.norm(next_obs[:2] - np.array([14.0, 2.0]))), next_obs, term)
        obs = next_obs if not (term or trunc) else env.reset()[0]
        t_env += time.perf_counter() - s
        if step < warmup:
            continue
        s = time.perf_counter()
        td3.update()
        t_update += time.perf_counter() - s
    wall = time.perf_counter() - t0
    return {"steps_per_s": total / wall, "update_ms": 1000 * t_update / total,
            "env_ms": 1000 * t_env / (warmup + total)}


if __name__ == "__main__":
    print(main(int(sys.argv[1]) if len(sys.argv) > 1 else 2000))
