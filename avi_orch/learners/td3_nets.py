"""TD3's parts: the observation normaliser, the actor, the twin critic with its hand-written
backward pass (``_Backprop``), the fused Adam step and the replay buffer (``learners.td3`` puts
them together; its docstring says why they are written this way)."""

from __future__ import annotations

import numpy as np
import torch
from torch import nn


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
