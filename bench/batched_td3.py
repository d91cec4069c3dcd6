"""Issue 29, item 3: would one batched update for K TD3 learners (a round's options, stacked weights,
one bmm per layer) cost less per learner than K plain updates? And what share of an ant option's
training step is the MuJoCo step?

Both updates are the same TD3 step at the ant's sizes: twin critics and an actor, 300-300 ReLU MLPs,
batch 100, Huber critic loss on clipped-noise targets, the actor through critic 1, Adam, soft target
updates; the plain one with K sets of ``nn.Linear`` and optimisers, the batched one with (K, in, out)
parameters (``torch.baddbmm``) and one Adam over the stacks, which is K independent Adams because Adam
is elementwise. One thread, the two interleaved, the median of ``--repeats``.

    python bench/batched_td3.py [--k 3] [--steps 200] [--repeats 5]
"""

from __future__ import annotations

import argparse
import itertools
import statistics
import time

import numpy as np
import torch
from torch import nn

OBS, ACT, HIDDEN, BATCH, GAMMA, TAU = 30, 8, (300, 300), 100, 0.99, 0.005


def plain_learner() -> dict:
    def mlp(i: int, o: int, tanh: bool = False) -> nn.Sequential:
        layers: list[nn.Module] = []
        for a, b in zip((i, *HIDDEN[:-1]), HIDDEN, strict=True):
            layers += [nn.Linear(a, b), nn.ReLU()]
        layers.append(nn.Linear(HIDDEN[-1], o))
        if tanh:
            layers.append(nn.Tanh())
        return nn.Sequential(*layers)

    actor, q1, q2 = mlp(OBS, ACT, True), mlp(OBS + ACT, 1), mlp(OBS + ACT, 1)
    targets = [mlp(OBS, ACT, True), mlp(OBS + ACT, 1), mlp(OBS + ACT, 1)]
    for t, m in zip(targets, (actor, q1, q2), strict=True):
        t.load_state_dict(m.state_dict())
    return {"nets": (actor, q1, q2), "targets": targets,
            "opt_a": torch.optim.Adam(actor.parameters(), 1e-3),
            "opt_c": torch.optim.Adam([*q1.parameters(), *q2.parameters()], 1e-3)}


def plain_step(lrn: dict, batch: tuple[torch.Tensor, ...], update_actor: bool) -> None:
    s, a, r, s2, d = batch
    actor, q1, q2 = lrn["nets"]
    ta, tq1, tq2 = lrn["targets"]
    with torch.no_grad():
        a2 = (ta(s2) + (0.2 * torch.randn_like(a)).clamp(-0.5, 0.5)).clamp(-1, 1)
        sa2 = torch.cat([s2, a2], 1)
        y = r + GAMMA * (1 - d) * torch.min(tq1(sa2), tq2(sa2))
    sa = torch.cat([s, a], 1)
    loss = nn.functional.huber_loss(q1(sa), y) + nn.functional.huber_loss(q2(sa), y)
    lrn["opt_c"].zero_grad()
    loss.backward()
    lrn["opt_c"].step()
    if update_actor:
        actor_loss = -q1(torch.cat([s, actor(s)], 1)).mean()
        lrn["opt_a"].zero_grad()
        actor_loss.backward()
        lrn["opt_a"].step()
        with torch.no_grad():
            for t, m in zip(lrn["targets"], lrn["nets"], strict=True):
                for pt, pm in zip(t.parameters(), m.parameters(), strict=True):
                    pt.lerp_(pm, TAU)


class Stacked:
    """K MLPs as (K, in, out) weights and (K, 1, out) biases."""

    def __init__(self, k: int, i: int, o: int, tanh: bool = False) -> None:
        sizes = (i, *HIDDEN, o)
        self.w = [nn.Parameter(torch.empty(k, a, b).uniform_(-a ** -0.5, a ** -0.5))
                  for a, b in itertools.pairwise(sizes)]
        self.b = [nn.Parameter(torch.zeros(k, 1, b)) for b in sizes[1:]]
        self.tanh = tanh

    def params(self) -> list[nn.Parameter]:
        return [*self.w, *self.b]

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        for n, (w, b) in enumerate(zip(self.w, self.b, strict=True)):
            x = torch.baddbmm(b, x, w)
            if n < len(self.w) - 1:
                x = torch.relu(x)
        return torch.tanh(x) if self.tanh else x


def batched_learners(k: int) -> dict:
    nets = (Stacked(k, OBS, ACT, True), Stacked(k, OBS + ACT, 1), Stacked(k, OBS + ACT, 1))
    targets = [Stacked(k, OBS, ACT, True), Stacked(k, OBS + ACT, 1), Stacked(k, OBS + ACT, 1)]
    with torch.no_grad():
        for t, m in zip(targets, nets, strict=True):
            for pt, pm in zip(t.params(), m.params(), strict=True):
                pt.copy_(pm)
    return {"nets": nets, "targets": targets, "opt_a": torch.optim.Adam(nets[0].params(), 1e-3),
            "opt_c": torch.optim.Adam([*nets[1].params(), *nets[2].params()], 1e-3)}


def batched_step(lrn: dict, batch: tuple[torch.Tensor, ...], update_actor: bool) -> None:
    s, a, r, s2, d = batch  # (K, B, ·): each learner's own minibatch
    actor, q1, q2 = lrn["nets"]
    ta, tq1, tq2 = lrn["targets"]
    with torch.no_grad():
        a2 = (ta(s2) + (0.2 * torch.randn_like(a)).clamp(-0.5, 0.5)).clamp(-1, 1)
        sa2 = torch.cat([s2, a2], 2)
        y = r + GAMMA * (1 - d) * torch.min(tq1(sa2), tq2(sa2))
    sa = torch.cat([s, a], 2)
    k = s.shape[0]  # sum over learners of each one's mean loss: each gets its own gradient
    loss = k * (nn.functional.huber_loss(q1(sa), y) + nn.functional.huber_loss(q2(sa), y))
    lrn["opt_c"].zero_grad()
    loss.backward()
    lrn["opt_c"].step()
    if update_actor:
        actor_loss = -k * q1(torch.cat([s, actor(s)], 2)).mean()
        lrn["opt_a"].zero_grad()
        actor_loss.backward()
        lrn["opt_a"].step()
        with torch.no_grad():
            for t, m in zip(lrn["targets"], lrn["nets"], strict=True):
                for pt, pm in zip(t.params(), m.params(), strict=True):
                    pt.lerp_(pm, TAU)


def minibatch(*lead: int) -> tuple[torch.Tensor, ...]:
    return (torch.randn(*lead, BATCH, OBS), torch.rand(*lead, BATCH, ACT) * 2 - 1, torch.randn(*lead, BATCH, 1),
            torch.randn(*lead, BATCH, OBS), torch.zeros(*lead, BATCH, 1))


def mujoco_step_seconds(steps: int) -> float:
    """One ant option's env step as TD3 takes it: AntBatch.step on one state."""
    from avi_orch.envs.ant import AntBatch

    batch = AntBatch("AntMaze")
    rng = np.random.default_rng(0)
    state = batch.reset(np.zeros((1, 2)), rng)
    actions = rng.uniform(-30, 30, size=(steps, 1, 8))
    t0 = time.perf_counter()
    for a in actions:
        state = batch.step(state, a)
    return (time.perf_counter() - t0) / steps


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--k", type=int, default=3, help="learners (a round's options)")
    ap.add_argument("--steps", type=int, default=200, help="updates per timing")
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    if args.k < 1 or args.steps < 1 or args.repeats < 1:
        raise SystemExit("batched_td3: --k, --steps and --repeats must be positive")
    torch.set_num_threads(1)
    torch.manual_seed(0)
    plain = [plain_learner() for _ in range(args.k)]
    batched = batched_learners(args.k)
    plain_batches = [minibatch() for _ in range(args.k)]
    stacked_batch = minibatch(args.k)
    times: dict[str, list[float]] = {"plain": [], "batched": []}
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        for step in range(args.steps):
            for lrn, b in zip(plain, plain_batches, strict=True):
                plain_step(lrn, b, step % 2 == 1)
        times["plain"].append((time.perf_counter() - t0) / (args.steps * args.k))
        t0 = time.perf_counter()
        for step in range(args.steps):
            batched_step(batched, stacked_batch, step % 2 == 1)
        times["batched"].append((time.perf_counter() - t0) / (args.steps * args.k))
    plain_s, batched_s = statistics.median(times["plain"]), statistics.median(times["batched"])
    env_s = mujoco_step_seconds(2000)
    print(f"K = {args.k} learners, {OBS}-{HIDDEN[0]}-{HIDDEN[1]} twin critics + actor, batch {BATCH}, one thread, "
          f"median of {args.repeats} x {args.steps} updates")
    print(f"  per learner per update: plain loop {plain_s * 1e3:.3f} ms, batched {batched_s * 1e3:.3f} ms, "
          f"ratio {batched_s / plain_s:.2f} (adopt below 0.50)")
    print(f"  MuJoCo: one ant env step (AntBatch, 1 state) {env_s * 1e3:.3f} ms; share of a training step "
          f"(one env step + one plain update) {env_s / (env_s + plain_s):.1%}")


if __name__ == "__main__":
    main()
