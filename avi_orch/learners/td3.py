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
edge MDP of any family (``Problem.edge_env``): start states from D_source, the
episode ends on entering any other region, on a collision, or after
``max_steps + 1`` steps, reward −‖xy − centre(target)‖ each step. Deliberate
change (Q17): a timeout is *not* a terminal for the TD
target (``timeout_terminal = false``); the reference's behaviour is
``timeout_terminal = true``.

Speed (measured in bench/ant_bench.py against bench/plain_td3.py): both critics
as one module with stacked weights (one batched matmul per layer, one optimiser
step), gradients written by hand into preallocated buffers (``_Backprop``; the
actor's loss reaches the action through critic 1 without critic weight
gradients), one call of the fused Adam kernel per optimiser (``adam_step``) and
one foreach lerp for the target networks; output layers with one column as a
multiply and a sum (``last_layer``), activations in place. One update at the
ant's sizes is then 0.62 of the plain loop's and 0.85 of the same step by
autograd (``update_autograd``; interleaved bursts, ``update_bursts``). Three
quarters of it are the matmuls themselves: about 129M multiply-adds, which this
machine's cores (AVX2 and FMA, no AVX-512 or AMX; bf16 matmuls run at about 3
GFLOP/s, so there is no bf16 option) do at 70-89 GFLOP/s: 2.9-3.2 ms at best
(docs/RESULTS.md, "TD3's train step"). The env step (one mujoco call) is about a
tenth of a training step.
"""

from __future__ import annotations

import json
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pandas as pd
import torch
from torch import nn

from avi_orch.config import Need, factor, need, setting
from avi_orch.families.base import Actor as PolicyActor
from avi_orch.families.base import EdgeMDP, Problem, Spaces, StartSampler
from avi_orch.learners.base import (
    Learner,
    StopRule,
    TrainJob,
    TrainOutput,
    load_arrays,
    load_checkpoint,
    save_atomically,
)
from avi_orch.learners.policy import MAX_WIDTH, network_size
from avi_orch.learners.td3_kernels import CompiledTD3

# Upper bounds (far above any sane setting; the memory estimate checks what the accepted values allocate).
MAX_BUFFER = 100_000_000
MAX_BATCH = 1_000_000
MAX_STEPS = 100_000_000
MAX_EVERY = 1_000_000


@dataclass(frozen=True)
class TD3Config:
    hidden: tuple[int, int] = setting((300, 300), "Actor: obs → h0 → h1 → actions (tanh × bound); critics (two): "
                                                  "obs → h0, concat action → h1 → 1.", gt=0, le=MAX_WIDTH, length=2)
    actor_lr: float = setting(1e-4, "Actor Adam learning rate.", gt=0)
    critic_lr: float = setting(1e-3, "Critics' Adam learning rate.", gt=0)
    gamma: float = setting(0.95, "TD discount (the ADP's stays `env.gamma`).", gt=0, lt=1)
    tau: float = setting(0.005, "Soft target update rate.", gt=0, le=1)
    target_every: int = setting(2, "[code] Train steps between target updates.", gt=0, le=MAX_EVERY)
    actor_every: int = setting(1, "[code] Train steps between actor updates (the TD3 paper's delay is 2).", gt=0,
                               le=MAX_EVERY)
    target_noise: float = setting(0.2, "Target policy smoothing noise, raw action units (the code).", ge=0)
    target_noise_clip: float = setting(0.5, "Clip of the smoothing noise, raw action units.", ge=0)
    exploration_std: float = setting(3.0, "Gaussian exploration in raw action units (0.1 × the ant's bound 30).",
                                     gt=0)
    batch_size: int = setting(100, "Minibatch size (at most `buffer_size`).", gt=0, le=MAX_BATCH)
    buffer_size: int = setting(200_000, "Replay capacity; the buffer carries over across rounds (npz).", gt=0,
                               le=MAX_BUFFER)
    train_every: int = setting(1, "[code] Counted env steps per train step (the paper: 2; at most `steps`).", gt=0,
                               le=MAX_EVERY)
    steps: int = setting(100_000, "Counted env steps per option per round (whole episodes, as the code).", gt=0,
                         le=MAX_STEPS)
    warmup: int = setting(500, "First round only: uncounted steps of the noisy initial policy, no updates.", ge=0,
                          le=MAX_STEPS)
    timeout_terminal: bool = setting(False, "true: a timeout ends the TD target, the reference's Q17.")
    observation_normalization: str = setting(
        "none", "none: the raw observation (the reference); running: each dimension standardised by the "
                "running mean and variance of the observations trained on, clipped at ±10 (RunningNormalizer).",
        choices=("none", "running"))
    engine: str = setting("torch", "torch: the update in torch (hand-written gradients; best for wide networks, "
                                   "the ant's 300-300); compiled: the whole update as one numba kernel "
                                   "(td3_kernels: for small networks such as the rooms' 30-30, several times "
                                   "faster; its random draws come from the learner's numpy RNG).",
                          choices=("torch", "compiled"))
    push_penalty: float = setting(10.0, "AntPush only: subtracted from the reward while the block's y "
                                        "displacement exceeds 0.01 (§3.2).", ge=0)

    def check(self) -> str | None:
        if self.engine == "compiled" and self.observation_normalization != "none":
            return ('engine: "compiled" trains on raw observations; set learner.observation_normalization = '
                    '"none" or learner.engine = "torch"')
        if self.train_every > self.steps:  # a round's step counter starts at 0: it would never reach a train step
            return (f"train_every: must be <= learner.steps ({self.steps}) (got {self.train_every}); a round of "
                    "fewer counted steps never trains")
        return replay_check(self.batch_size, self.buffer_size)

    def memory(self, spaces: Spaces) -> list[Need]:
        """The big arrays of one train job (bytes): the networks with their optimiser state, the replay
        buffer and a minibatch."""
        return td3_memory(self, self.hidden, spaces.obs, spaces.act, (300, 300))


def replay_check(batch_size: int, buffer_size: int) -> str | None:
    """A minibatch must fit in the replay buffer: training starts once the buffer holds ``batch_size``
    transitions, so a bigger batch would run every round to the end without one update."""
    if batch_size > buffer_size:
        return (f"batch_size: must be <= learner.buffer_size ({buffer_size}) (got {batch_size}); training "
                "waits for a full batch in the buffer, so it would never start")
    return None


def td3_memory(cfg: Any, hidden: tuple[int, int], obs: int, act: int, default_hidden: tuple[int, int],
               replay_row: int | None = None) -> list[Need]:
    """The big arrays of a ``TD3`` agent with ``cfg``'s ``batch_size`` and ``buffer_size`` (bytes, float32):
    each parameter with its target copy, gradient, Adam's two moments and the copies ``state()`` saves;
    the replay ring (``replay_row`` bytes a transition) and the copy ``replay()`` or ``load`` makes beside
    it; a minibatch with both critics' activations and their gradients."""
    def params(h0: int, h1: int) -> int:
        actor = network_size((obs, h0, h1, act))
        return actor + 2 * (obs * h0 + h0 + (h0 + act) * h1 + h1 + h1 + 1)

    row = (2 * obs + act + 2) * 4 if replay_row is None else replay_row
    nets = ("learner.hidden", list(hidden), params(*hidden) / params(*default_hidden))
    batch = factor(cfg, "batch_size", "learner.")
    return [need(7 * 4 * params(*hidden), nets),
            need(2 * cfg.buffer_size * row, factor(cfg, "buffer_size", "learner.")),
            need(cfg.batch_size * (row + 12 * 4 * sum(hidden)), batch, nets)]


class RunningNormalizer:
    """Per-dimension running mean and variance of every observation trained on (Welford's update), and
    the standardisation ``clip((obs − mean) / sqrt(var + 0.01), ±10)`` with the current statistics.

    Why: the ant's torso xy is an input of the networks. Far from the origin (AntMaze's r2 at
    (14, 14)) it dominates the first layer's pre-activations, so the critic barely sees the joints and
    the option learns no gait: measured on edge r2→goal alone, 110k steps left the final distance
    at 13.9 raw and brought it to 7.1 with this normaliser (bench/edge_bench.py, FIDELITY). The floor
    0.01 on the variance keeps near-constant dimensions (the time feature) from being blown up.
    """

    VAR_FLOOR, CLIP = 1e-2, 10.0

    def __init__(self, dim: int) -> None:
        self.count, self.mean, self.m2 = 0, np.zeros(dim), np.zeros(dim)
        self._shift_scale: tuple[torch.Tensor, torch.Tensor] | None = None  # for the current statistics

    def update(self, obs: np.ndarray) -> None:
        self.count += 1
        delta = obs - self.mean
        self.mean += delta / self.count
        self.m2 += delta * (obs - self.mean)
        self._shift_scale = None

    def __call__(self, obs: torch.Tensor) -> torch.Tensor:
        if self._shift_scale is None:  # once per new observation: an env step's act and update share it
            self._shift_scale = shift_scale(self.count, self.mean, self.m2)
        return standardised(obs, *self._shift_scale)

    def state(self) -> dict[str, torch.Tensor]:
        return {"count": torch.tensor(self.count), "mean": torch.from_numpy(self.mean.copy()),
                "m2": torch.from_numpy(self.m2.copy())}

    def load(self, state: dict[str, torch.Tensor]) -> None:
        self.count, self.mean, self.m2 = int(state["count"]), state["mean"].numpy().copy(), state["m2"].numpy().copy()
        self._shift_scale = None


def shift_scale(count: int, mean: np.ndarray, m2: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
    """``RunningNormalizer``'s standardisation as float32 (shift, scale), from its statistics."""
    scale = 1.0 / np.sqrt(m2 / max(count, 1) + RunningNormalizer.VAR_FLOOR)
    return torch.from_numpy(mean.astype(np.float32)), torch.from_numpy(scale.astype(np.float32))


def standardised(obs: torch.Tensor, shift: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    return ((obs - shift) * scale).clamp_(-RunningNormalizer.CLIP, RunningNormalizer.CLIP)


class Actor(nn.Module):
    def __init__(self, obs_dim: int, act_dim: int, hidden: tuple[int, int], bound: torch.Tensor) -> None:
        super().__init__()
        self.net = nn.Sequential(nn.Linear(obs_dim, hidden[0]), nn.ReLU(), nn.Linear(hidden[0], hidden[1]),
                                 nn.ReLU(), nn.Linear(hidden[1], act_dim), nn.Tanh())
        self.bound = bound  # per action dimension; not a parameter, so not in the state_dict

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        # the layers of ``net`` by hand, activations in place: a third fewer tensors than Sequential
        l1, _, l2, _, l3, _ = self.net
        h = nn.functional.linear(nn.functional.linear(obs, l1.weight, l1.bias).relu_(), l2.weight, l2.bias).relu_()
        return nn.functional.linear(h, l3.weight, l3.bias).tanh_() * self.bound


class TwinCritic(nn.Module):
    """Both critics, observation → h0 → concat action → h1 → 1 each (the reference's critic), as one
    module: every weight stacked on a leading axis of 2, so each layer of both is one batched matmul
    and one optimiser step covers both. The concat is split: ``[h, a] W2 = h W2h + a W2a``. Weights
    and biases start uniform in ±1/√fan_in, as ``nn.Linear``'s."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: tuple[int, int]) -> None:
        super().__init__()
        h0, h1 = hidden

        def uniform(fan_in: int, *shape: int) -> nn.Parameter:
            bound = 1.0 / fan_in**0.5
            return nn.Parameter(torch.empty(2, *shape).uniform_(-bound, bound))

        self.w1, self.b1 = uniform(obs_dim, obs_dim, h0), uniform(obs_dim, 1, h0)
        joint = h0 + act_dim
        self.w2h, self.w2a, self.b2 = uniform(joint, h0, h1), uniform(joint, act_dim, h1), uniform(joint, 1, h1)
        self.w3, self.b3 = uniform(h1, h1, 1), uniform(h1, 1, 1)

    def forward(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        """Q of both critics, (2, B)."""
        h = torch.baddbmm(self.b1, obs.expand(2, *obs.shape), self.w1).relu_()
        h = torch.baddbmm(self.b2, h, self.w2h).baddbmm_(act.expand(2, *act.shape), self.w2a).relu_()
        return last_layer(h, self.w3, self.b3)

    def first(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        """Q of the first critic alone, (B,): what the actor's loss needs."""
        h = torch.relu(torch.addmm(self.b1[0], obs, self.w1[0]))
        h = torch.relu(torch.addmm(torch.addmm(self.b2[0], h, self.w2h[0]), act, self.w2a[0]))
        return torch.addmm(self.b3[0], h, self.w3[0]).squeeze(-1)


def last_layer(h: torch.Tensor, w3: torch.Tensor, b3: torch.Tensor) -> torch.Tensor:
    """Both critics' output layer, (2, B): ``h @ w3 + b3`` as a multiply and a sum, since a batched
    matmul with one output column runs about 4× slower than that on this CPU's BLAS."""
    return torch.sum(h * w3.transpose(1, 2), -1) + b3[:, :, 0]


def adam_step(opt: torch.optim.Adam) -> None:
    """``opt.step()`` for a fused single-group Adam, by one call of its kernel: the same arithmetic on
    the same state tensors (so ``state_dict`` is unchanged), without ``Optimizer.step``'s per-call
    bookkeeping (about 0.25 ms, a twentieth of a TD3 update). The first step, which creates the
    state, goes through ``opt.step()``."""
    (group,) = opt.param_groups
    params = group["params"]
    states = [opt.state.get(p) for p in params]
    if not all(states):
        opt.step()
        return
    steps = [st["step"] for st in states]
    torch._foreach_add_(steps, 1)
    beta1, beta2 = group["betas"]
    torch._fused_adam_(params, [p.grad for p in params], [st["exp_avg"] for st in states],
                       [st["exp_avg_sq"] for st in states], [], steps, amsgrad=False, lr=group["lr"], beta1=beta1,
                       beta2=beta2, weight_decay=group["weight_decay"], eps=group["eps"], maximize=False,
                       grad_scale=None, found_inf=None)


class _Backprop:
    """Hand-written gradients of TD3's two losses into preallocated ``.grad`` buffers.

    Autograd's graph building and its per-op bookkeeping cost as much as the matmuls at these sizes
    (batch 100, 300-300). Here each layer is one (batched) matmul forward and two backward, ReLU's
    backward is ``threshold_backward`` on the saved activation, and every result goes into a buffer
    allocated once. The actor's loss backpropagates through the first critic to the action only:
    no critic weight gradient is formed. The parameters' ``.grad`` are these buffers for good, so
    the optimisers' ``zero_grad`` must never set them to None (``update_autograd`` zeroes them in
    place, and autograd then accumulates into them).
    """

    def __init__(self, actor: Actor, critics: TwinCritic) -> None:
        self.pi, self.q = actor, critics
        for p in (*actor.parameters(), *critics.parameters()):
            p.grad = torch.zeros_like(p)

    def critic_grads(self, obs: torch.Tensor, act: torch.Tensor, target: torch.Tensor) -> dict[str, float]:
        """Both critics' summed mean Huber loss (δ = 1) and its gradients."""
        c, n = self.q, obs.shape[0]
        obs2, act2 = obs.expand(2, *obs.shape), act.expand(2, *act.shape)
        h1 = torch.baddbmm(c.b1, obs2, c.w1).relu_()
        h2 = torch.baddbmm(c.b2, h1, c.w2h).baddbmm_(act2, c.w2a).relu_()
        q = last_layer(h2, c.w3, c.b3).unsqueeze(-1)  # (2, B, 1)
        err = q - target.view(1, n, 1)
        g3 = err.clamp(-1.0, 1.0).div_(n)  # d loss / d q
        loss = nn.functional.huber_loss(q, target.view(1, n, 1).expand_as(q), reduction="sum") / n
        # the output layer's products with one column as broadcasts (see last_layer)
        torch.sum(h2 * g3, 1, out=c.w3.grad.view(2, -1))
        torch.sum(g3, 1, keepdim=True, out=c.b3.grad)
        g2 = torch.ops.aten.threshold_backward(g3 * c.w3.transpose(1, 2), h2, 0)
        torch.bmm(h1.transpose(1, 2), g2, out=c.w2h.grad)
        torch.bmm(act2.transpose(1, 2), g2, out=c.w2a.grad)
        torch.sum(g2, 1, keepdim=True, out=c.b2.grad)
        g1 = torch.ops.aten.threshold_backward(torch.bmm(g2, c.w2h.transpose(1, 2)), h1, 0)
        torch.bmm(obs2.transpose(1, 2), g1, out=c.w1.grad)
        torch.sum(g1, 1, keepdim=True, out=c.b1.grad)
        return {"critic_loss": float(loss), "q": float(q[0].mean())}

    def actor_grads(self, obs: torch.Tensor) -> float:
        """The actor's loss −mean Q1(s, π(s)) and the actor's gradients (through critic 1's action input)."""
        (l1, _, l2, _, l3, _), c, n = self.pi.net, self.q, obs.shape[0]
        bound = self.pi.bound
        a1 = torch.addmm(l1.bias, obs, l1.weight.t()).relu_()
        a2 = torch.addmm(l2.bias, a1, l2.weight.t()).relu_()
        tanh = torch.addmm(l3.bias, a2, l3.weight.t()).tanh_()
        act = tanh * bound
        h1 = torch.addmm(c.b1[0], obs, c.w1[0]).relu_()
        h2 = torch.addmm(c.b2[0], h1, c.w2h[0]).addmm_(act, c.w2a[0]).relu_()
        loss = -float(torch.mv(h2, c.w3[0, :, 0]).mean() + c.b3[0, 0, 0])
        g2 = torch.ops.aten.threshold_backward(c.w3[0].t().expand(n, -1) * (-1.0 / n), h2, 0)
        g_pre = (g2 @ c.w2a[0].t()).mul_(bound).mul_(1.0 - tanh * tanh)  # through × bound and tanh
        torch.mm(g_pre.t(), a2, out=l3.weight.grad)
        torch.sum(g_pre, 0, out=l3.bias.grad)
        g_a2 = torch.ops.aten.threshold_backward(g_pre @ l3.weight, a2, 0)
        torch.mm(g_a2.t(), a1, out=l2.weight.grad)
        torch.sum(g_a2, 0, out=l2.bias.grad)
        g_a1 = torch.ops.aten.threshold_backward(g_a2 @ l2.weight, a1, 0)
        torch.mm(g_a1.t(), obs, out=l1.weight.grad)
        torch.sum(g_a1, 0, out=l1.bias.grad)
        return loss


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
    def __init__(self, obs_dim: int, act_dim: int, bound: np.ndarray, config: TD3Config, seed: int) -> None:
        self.config, self.bound = config, np.asarray(bound, dtype=float)
        bound_t = self.bound_t = torch.as_tensor(self.bound, dtype=torch.float32)
        torch.manual_seed(seed)
        self.rng = np.random.default_rng(seed)
        self.actor = Actor(obs_dim, act_dim, config.hidden, bound_t)
        self.critics = TwinCritic(obs_dim, act_dim, config.hidden)
        self.actor_target = Actor(obs_dim, act_dim, config.hidden, bound_t)
        self.critics_target = TwinCritic(obs_dim, act_dim, config.hidden)
        self.actor_target.load_state_dict(self.actor.state_dict())
        self.critics_target.load_state_dict(self.critics.state_dict())
        self.actor_opt = torch.optim.Adam(self.actor.parameters(), lr=config.actor_lr, fused=True)
        self.critic_opt = torch.optim.Adam(self.critics.parameters(), lr=config.critic_lr, fused=True)
        self.buffer = ReplayBuffer(obs_dim, act_dim, config.buffer_size)
        self.train_steps = 0
        self._backprop = _Backprop(self.actor, self.critics)
        self.normalizer = RunningNormalizer(obs_dim) if config.observation_normalization == "running" else None
        self.compiled = CompiledTD3(self) if config.engine == "compiled" else None

    def reload(self) -> None:
        """After the torch networks were changed in place (a custom initialisation): copy them into the
        compiled engine."""
        if self.compiled is not None:
            self.compiled.pull()

    def remember(self, obs: np.ndarray, act: np.ndarray, rew: float, next_obs: np.ndarray, done: bool) -> None:
        """One transition into the replay buffer; its observation into the normaliser's statistics."""
        if self.normalizer is not None:
            self.normalizer.update(obs)
        self.buffer.add(obs, act, rew, next_obs, done)

    def _sample(self) -> tuple[torch.Tensor, ...]:
        """A minibatch, its observations standardised with the current statistics (when normalising)."""
        obs, act, rew, next_obs, done = self.buffer.sample(self.config.batch_size, self.rng)
        if self.normalizer is not None:
            obs, next_obs = self.normalizer(obs), self.normalizer(next_obs)
        return obs, act, rew, next_obs, done

    def act(self, obs: np.ndarray, explore: bool) -> np.ndarray:
        if self.compiled is not None:
            a = self.compiled.policy(obs[None])[0].astype(float)
            if explore:
                a = a + self.rng.normal(0.0, self.config.exploration_std, size=a.shape)
            return np.clip(a, -self.bound, self.bound)
        with torch.no_grad():
            x = torch.as_tensor(obs, dtype=torch.float32)
            a = self.actor(x if self.normalizer is None else self.normalizer(x)).numpy()
        if explore:
            a = a + self.rng.normal(0.0, self.config.exploration_std, size=a.shape)
        return np.clip(a, -self.bound, self.bound)

    def policy(self, obs: np.ndarray) -> np.ndarray:
        """The current actor's deterministic actions for a batch of (unnormalised) observations."""
        if self.compiled is not None:
            if len(obs) <= 64:  # a few rows: the compiled forward; more: torch's matmuls are faster
                return self.compiled.policy(obs)
            self.compiled.push_actor()
        with torch.no_grad():
            x = torch.as_tensor(obs, dtype=torch.float32)
            return self.actor(x if self.normalizer is None else self.normalizer(x)).numpy()

    def update(self) -> dict[str, float]:
        """One TD3 train step with hand-written gradients (``_Backprop``): the same losses, targets and
        Adam steps as ``update_autograd``, without building a graph; equal to it up to float rounding
        (tested). With ``engine = "compiled"``, the same step by ``td3_kernels`` (also tested)."""
        if self.compiled is not None:
            if type(self.buffer) is ReplayBuffer:  # the kernel draws the minibatch itself
                loss, q, actor_loss = self.compiled.train(1)
            else:  # a buffer with its own sampling (HIRO's relabelling)
                loss, q, actor_loss = self.compiled.train_batch(tuple(t.numpy() for t in self._sample()))
            return {"critic_loss": loss, "q": q} | ({} if np.isnan(actor_loss) else {"actor_loss": actor_loss})
        cfg = self.config
        obs, act, rew, next_obs, done = self._sample()
        with torch.no_grad():
            target = self._td_target(rew, next_obs, done, act)
            out = self._backprop.critic_grads(obs, act, target)
            adam_step(self.critic_opt)
            self.train_steps += 1
            if self.train_steps % cfg.actor_every == 0:
                out["actor_loss"] = self._backprop.actor_grads(obs)
                adam_step(self.actor_opt)
            if self.train_steps % cfg.target_every == 0:
                torch._foreach_lerp_(self._target_params, self._online_params, cfg.tau)
        return out

    def _td_target(self, rew: torch.Tensor, next_obs: torch.Tensor, done: torch.Tensor,
                   act: torch.Tensor) -> torch.Tensor:
        cfg = self.config
        noise = (torch.randn_like(act) * cfg.target_noise).clamp(-cfg.target_noise_clip, cfg.target_noise_clip)
        next_act = torch.clamp(self.actor_target(next_obs) + noise, -self.bound_t, self.bound_t)
        target_q = self.critics_target(next_obs, next_act).amin(0)
        return rew + cfg.gamma * (1.0 - done) * target_q  # done: see timeout_terminal (Q17)

    def update_autograd(self) -> dict[str, float]:
        """The same train step by autograd: the reference for ``update``'s gradients (tests, benchmarks)."""
        cfg = self.config
        obs, act, rew, next_obs, done = self._sample()
        with torch.no_grad():
            target = self._td_target(rew, next_obs, done, act)
        q = self.critics(obs, act)
        # the sum of both critics' mean Huber losses
        critic_loss = nn.functional.huber_loss(q, target.expand_as(q), reduction="sum") / q.shape[1]
        self.critic_opt.zero_grad(set_to_none=False)
        critic_loss.backward()
        self.critic_opt.step()
        out = {"critic_loss": float(critic_loss.detach()), "q": float(q[0].detach().mean())}
        self.train_steps += 1
        if self.train_steps % cfg.actor_every == 0:
            self.critics.requires_grad_(False)  # the actor's loss needs no critic weight gradients
            actor_loss = -self.critics.first(obs, self.actor(obs)).mean()
            self.actor_opt.zero_grad(set_to_none=False)
            actor_loss.backward()
            self.actor_opt.step()
            self.critics.requires_grad_(True)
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
        if self.compiled is not None:
            self.compiled.push()
        return {
            "actor": self.actor.state_dict(), "critics": self.critics.state_dict(),
            "actor_target": self.actor_target.state_dict(), "critics_target": self.critics_target.state_dict(),
            "actor_opt": self.actor_opt.state_dict(), "critic_opt": self.critic_opt.state_dict(),
            "train_steps": self.train_steps, "rng": json.dumps(self.rng.bit_generator.state),
            "torch_rng": torch.get_rng_state(),
        } | ({} if self.normalizer is None else {"normalizer": self.normalizer.state()})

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
        if self.normalizer is not None and "normalizer" in state:
            self.normalizer.load(state["normalizer"])
        if rngs:
            self.rng.bit_generator.state = json.loads(state["rng"])
            torch.set_rng_state(state["torch_rng"])
        if replay is not None:
            self.buffer.load(replay)
        self.reload()


@dataclass
class TD3Progress:
    """Counters of one ``train_td3`` call; with the learner's state, enough to resume it bit-identically."""

    steps: int = 0  # counted env steps
    warmup_done: int = 0
    episodes: int = 0
    successes: deque[bool] = field(default_factory=lambda: deque(maxlen=20))  # recent training episodes
    history: list[dict[str, float]] = field(default_factory=list)  # one statistics row per episode

    @property
    def recent_success(self) -> float:
        return float(np.mean(self.successes)) if self.successes else 0.0

    def recent_means(self, n: int = 20) -> dict[str, float | None]:
        """Mean final distance to the target and critic loss of the last ``n`` episodes (progress reports)."""
        recent = self.history[-n:]
        losses = [h["critic_loss"] for h in recent if np.isfinite(h["critic_loss"])]
        return {"distance": float(np.mean([h["distance"] for h in recent])) if recent else None,
                "critic_loss": float(np.mean(losses)) if losses else None}


def train_td3(agent: TD3, env: EdgeMDP, sample_starts: StartSampler, progress: TD3Progress, warmup: int,
              total: int, on_episode: Callable[[TD3Progress], None] | None = None,
              stop: StopRule | None = None) -> TD3Progress:
    """Run whole episodes of the edge MDP until ``total`` counted steps, one update per counted step.

    The first ``warmup`` steps (first round only) fill the buffer with the noisy initial policy and
    are neither trained on nor counted; every ``train_every`` counted steps get one update (1: the
    code). ``on_episode`` is called after every episode (checkpoints, progress reports); the loop
    only stops between episodes, so a checkpoint there resumes exactly. With ``stop``, the loop also
    ends (after the warm-up) once the last episodes meet the rule.
    """
    cfg, rng = agent.config, agent.rng
    while progress.warmup_done < warmup or (progress.steps < total and not _stopped(stop, progress)):
        state = env.reset(sample_starts(1, rng), rng)
        obs = env.observe(state, 0)[0]
        success, ret, length, losses = False, 0.0, 0, []
        for t in range(1, env.max_steps + 2):  # at most max_steps + 1 steps (facts §3.2, §6.1)
            act = agent.act(obs, explore=True)
            state, crashed = env.step(state, act[None])
            next_obs = env.observe(state, t)[0]
            region = env.region(next_obs)
            terminated = crashed or (region >= 0 and region != env.source)
            timeout = not terminated and t > env.max_steps
            done = terminated or (timeout and cfg.timeout_terminal)
            reward = env.reward(next_obs)
            agent.remember(obs, act, reward, next_obs, done)
            ret, length = ret + reward, t
            if progress.warmup_done < warmup:
                progress.warmup_done += 1
            else:
                progress.steps += 1
                if len(agent.buffer) >= cfg.batch_size and progress.steps % cfg.train_every == 0:
                    losses.append(agent.update())
            obs = next_obs
            if terminated or timeout:
                success = not crashed and region == env.target
                break
        progress.episodes += 1
        progress.successes.append(success)
        progress.history.append({"episode": progress.episodes, "steps": progress.steps, "length": length,
                                 "return": ret, "success": float(success),
                                 "distance": env.distance(obs),
                                 **_means(losses)})
        if on_episode is not None:
            on_episode(progress)
    return progress


def _stopped(stop: StopRule | None, progress: TD3Progress) -> bool:
    if stop is None:
        return False
    return stop.reached(np.array([h["success"] for h in progress.history[-stop.window:]]))


def _means(losses: list[dict[str, float]]) -> dict[str, float]:
    keys = ("critic_loss", "actor_loss", "q")
    return {k: float(np.mean([x[k] for x in losses if k in x])) if losses else float("nan") for k in keys}


class TD3Learner(Learner):
    """TD3 options (facts §3.4): actor, critics, targets, optimisers and the replay buffer carry
    over from round to round (the buffer as an npz companion, ``replay``). A checkpoint (learner and
    buffer, each whole, tagged with the step) is written between episodes every
    ``checkpoint_steps`` counted steps."""

    name = "td3"
    budget = "steps"
    config = TD3Config
    carried = ("replay",)
    prunable = ("replay",)

    def train(self, job: TrainJob) -> TrainOutput:
        cfg: TD3Config = job.config
        problem = job.problem
        agent = TD3(problem.obs_dim, problem.act_dim, problem.action_scale, cfg, int(job.seed.generate_state(1)[0]))
        first_round = job.previous is None
        progress = self._restore(job, agent)
        resumed_from = None if progress is None else progress.steps
        if progress is None:
            progress = TD3Progress()
            if not first_round:  # the learner and its buffer carry over; this job's RNG streams are its own
                agent.load_state(job.previous, job.carried["replay"], rngs=False)
        env = problem.edge_env(job.source, job.target, cfg.push_penalty)
        last_checkpoint = progress.steps

        def on_episode(p: TD3Progress) -> None:
            nonlocal last_checkpoint
            saved = job.checkpoint_steps > 0 and p.steps - last_checkpoint >= job.checkpoint_steps \
                and p.steps < cfg.steps
            if saved:
                self._save(job, agent, p)
                last_checkpoint = p.steps
            job.report(lambda: {"unit": "steps", "done": p.steps, "total": cfg.steps, "episodes": p.episodes,
                                "success": p.recent_success, **p.recent_means()}, saved)

        train_td3(agent, env, job.starts, progress, cfg.warmup if first_round else 0, cfg.steps, on_episode,
                  job.stop)
        meta: dict[str, Any] = {"samples": progress.steps, "used": progress.steps,
                                "stopped_early": progress.steps < cfg.steps, "episodes": progress.episodes,
                                "recent_success": progress.recent_success, "warmup": progress.warmup_done,
                                "buffer": len(agent.buffer), "train_steps": agent.train_steps}
        if resumed_from is not None:
            meta["resumed_from_step"] = resumed_from
        return TrainOutput(agent.state(), meta, pd.DataFrame(progress.history), {"replay": agent.replay()})

    def actor(self, state: dict[str, Any], problem: Problem) -> PolicyActor:
        """The deterministic actor (clipped to the action bound), batched over observations."""
        sd = state["actor"]
        hidden = (sd["net.0.weight"].shape[0], sd["net.2.weight"].shape[0])
        bound = problem.action_scale
        net = Actor(sd["net.0.weight"].shape[1], sd["net.4.weight"].shape[0], hidden,
                    torch.as_tensor(bound, dtype=torch.float32))
        net.load_state_dict(sd)
        net.eval()

        stats = state.get("normalizer")
        if stats is not None:  # the statistics the option was trained with, fixed from now on
            stats = shift_scale(int(stats["count"]), stats["mean"].numpy(), stats["m2"].numpy())

        def act(obs: np.ndarray, rows: np.ndarray | None = None) -> np.ndarray:
            with torch.no_grad():
                x = torch.as_tensor(obs, dtype=torch.float32)
                a = net(x if stats is None else standardised(x, *stats)).numpy()
            return np.clip(a, -bound, bound).astype(float)

        return act

    # ------------------------------------------------------------------ checkpoints
    @staticmethod
    def _save(job: TrainJob, agent: TD3, progress: TD3Progress) -> None:
        """Learner (torch) and buffer (npz), each whole; the buffer first, both tagged with the step."""
        pt, npz = job.checkpoint_files(".pt", ".replay.npz")
        tag = {"steps": progress.steps, "warmup_done": progress.warmup_done, "episodes": progress.episodes,
               "successes": [bool(x) for x in progress.successes], "history": progress.history}
        save_atomically(npz, lambda f: np.savez(f, **agent.replay(), steps=np.array(progress.steps),
                                                episodes=np.array(progress.episodes)))
        save_atomically(pt, lambda f: torch.save(agent.state() | {"progress": json.dumps(tag)}, f))

    @staticmethod
    def _restore(job: TrainJob, agent: TD3) -> TD3Progress | None:
        """The job's checkpoint when both halves exist and belong together; else None."""
        if job.checkpoint is None:
            return None
        pt, npz = job.checkpoint_files(".pt", ".replay.npz")
        if not npz.exists():
            return None
        state = load_checkpoint(pt)
        if state is None:
            return None
        try:
            tag = json.loads(state.pop("progress"))
            replay = load_arrays(npz)
            if replay is None:  # failed its checksum (and is gone): the pair is of no use
                pt.unlink(missing_ok=True)
                return None
            if int(replay.pop("steps")) != tag["steps"] or int(replay.pop("episodes")) != tag["episodes"]:
                return None  # killed between writing the two halves: the pair does not match
            agent.load_state(state, replay)
        except Exception:  # a damaged checkpoint only costs the work since the job started
            pt.unlink(missing_ok=True)
            npz.unlink(missing_ok=True)
            return None
        return TD3Progress(tag["steps"], tag["warmup_done"], tag["episodes"], deque(tag["successes"], maxlen=20),
                           tag["history"])
