"""A plain single-file TD3 loop (CleanRL style) at the ant's sizes: the baseline of bench/ant_bench.py.

One gymnasium env stepped per transition, two separate critics, PyTorch's
default Adam, a per-step ``.item()``-style loss read-out, a per-parameter
Python loop for the soft target update. Same networks (300-300), batch 100,
actor every step, targets every 2 steps, as avi-orch's TD3 at the reference's
settings. Run directly: ``python bench/plain_td3.py STEPS``.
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


def main(total: int = 2000, warmup: int = 500, seed: int = 0) -> dict[str, float]:
    torch.set_num_threads(1)
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    env = AntMazeEnv("AntMaze", horizon=100)
    obs_dim, act_dim = 30, 8
    actor, actor_t = Actor(obs_dim, act_dim), Actor(obs_dim, act_dim)
    qf1, qf2, qf1_t, qf2_t = (QNetwork(obs_dim, act_dim) for _ in range(4))
    actor_t.load_state_dict(actor.state_dict())
    qf1_t.load_state_dict(qf1.state_dict())
    qf2_t.load_state_dict(qf2.state_dict())
    q_opt = torch.optim.Adam(list(qf1.parameters()) + list(qf2.parameters()), lr=1e-3)
    a_opt = torch.optim.Adam(actor.parameters(), lr=1e-4)
    size = 200_000
    buf_o, buf_a = np.zeros((size, obs_dim), np.float32), np.zeros((size, act_dim), np.float32)
    buf_r, buf_n, buf_d = np.zeros(size, np.float32), np.zeros((size, obs_dim), np.float32), np.zeros(size, np.float32)
    obs, _ = env.reset(seed=seed)
    n, t_env, t_update, t0 = 0, 0.0, 0.0, 0.0
    for step in range(warmup + total):
        if step == warmup:
            t0 = time.perf_counter()
        s = time.perf_counter()
        with torch.no_grad():
            a = actor(torch.Tensor(obs).unsqueeze(0))[0].numpy()
        a = np.clip(a + rng.normal(0, 3.0, act_dim), -30, 30)
        next_obs, _, term, trunc, _ = env.step(a)
        reward = -float(np.linalg.norm(next_obs[:2] - np.array([14.0, 2.0])))
        buf_o[n], buf_a[n], buf_r[n], buf_n[n], buf_d[n] = obs, a, reward, next_obs, term
        n += 1
        obs = next_obs if not (term or trunc) else env.reset()[0]
        t_env += time.perf_counter() - s
        if step < warmup:
            continue
        s = time.perf_counter()
        idx = rng.integers(n, size=100)
        o, ac, r, no, d = (torch.from_numpy(x[idx]) for x in (buf_o, buf_a, buf_r, buf_n, buf_d))
        with torch.no_grad():
            noise = (torch.randn_like(ac) * 0.2).clamp(-0.5, 0.5)
            na = (actor_t(no) + noise).clamp(-30, 30)
            target = r + 0.95 * (1 - d) * torch.min(qf1_t(no, na), qf2_t(no, na)).view(-1)
        q_loss = nn.functional.huber_loss(qf1(o, ac).view(-1), target) + \
            nn.functional.huber_loss(qf2(o, ac).view(-1), target)
        q_opt.zero_grad()
        q_loss.backward()
        q_opt.step()
        a_loss = -qf1(o, actor(o)).mean()
        a_opt.zero_grad()
        a_loss.backward()
        a_opt.step()
        _ = q_loss.item(), a_loss.item()
        if step % 2 == 0:
            for net, tgt in ((actor, actor_t), (qf1, qf1_t), (qf2, qf2_t)):
                for p, tp in zip(net.parameters(), tgt.parameters(), strict=True):
                    tp.data.copy_(0.005 * p.data + 0.995 * tp.data)
        t_update += time.perf_counter() - s
    wall = time.perf_counter() - t0
    return {"steps_per_s": total / wall, "update_ms": 1000 * t_update / total,
            "env_ms": 1000 * t_env / (warmup + total)}


if __name__ == "__main__":
    print(main(int(sys.argv[1]) if len(sys.argv) > 1 else 2000))
