"""TD3's train step compiled (numba), for the small networks of the rooms (30-30, batch 100).

At these sizes a torch update is about fifty small ops, each costing more in dispatch than in
arithmetic. Here the whole step is one compiled call over plain float32 arrays: the same losses,
targets, gradients and Adam arithmetic as ``td3.TD3.update`` (tested against it to float rounding),
every activation in a buffer allocated once. It takes about 190 µs (some 5,000 updates a second on
one core, about 13 GFLOP/s); the episode loops that call it once per env step stay in Python
(docs/FIDELITY.md A13).

Layout. Weights are stored (fan_in, fan_out), so every layer loops over blocks of four batch rows,
then over the inputs, with the outputs innermost and contiguous (vectorised); hidden widths are
padded to multiples of 8. Both critics are stacked on a leading axis of 2, as ``td3.TwinCritic``. A
learner's parameters, targets, gradients and Adam moments live in one float32 arena; ``level`` makes
the layer views of it inside the compiled code, so a call passes a few arrays (numba checks every
argument's type on every call). ``CompiledTD3.pull``/``push`` copy a ``td3.TD3``'s torch state in and
out (once per job, round or checkpoint), so checkpoints, option artifacts and ``TD3.state()`` keep
the torch format.

RNG. Minibatch indices and the target smoothing noise come from the learner's numpy Generator
(numba draws from the same bit generator), not from torch's global RNG: the compiled engine is
deterministic and resumes exactly, but does not reproduce the torch engine's random stream.
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import numpy as np
import torch
from numba import njit

# fastmath without the no-NaN / no-inf assumptions: sums may be reassociated (vectorised reductions)
FAST = {"reassoc", "contract", "nsz", "arcp"}


class MLP(NamedTuple):
    """The actor: input → h0 → h1 → act (relu, relu, tanh × bound), weights (fan_in, fan_out)."""

    w1: np.ndarray
    b1: np.ndarray
    w2: np.ndarray
    b2: np.ndarray
    w3: np.ndarray
    b3: np.ndarray


class Twin(NamedTuple):
    """Both critics, stacked on axis 0: obs → h0, then (h0, action) → h1 → 1, as ``td3.TwinCritic``."""

    w1: np.ndarray  # (2, obs, h0)
    b1: np.ndarray  # (2, h0)
    w2h: np.ndarray  # (2, h0, h1)
    w2a: np.ndarray  # (2, act, h1)
    b2: np.ndarray  # (2, h1)
    w3: np.ndarray  # (2, h1)
    b3: np.ndarray  # (2,)


class Level(NamedTuple):
    """One TD3 learner's arrays, all views of its arena: networks, targets, gradients, their flat
    spans (``*_flat``: Adam and the target update are single loops over them), Adam moments, the
    action bound, counters ``[train_steps, actor Adam steps, critic Adam steps]`` and ``HP``."""

    actor: MLP
    actor_target: MLP
    actor_grad: MLP
    critics: Twin
    critics_target: Twin
    critics_grad: Twin
    actor_flat: np.ndarray
    actor_target_flat: np.ndarray
    actor_grad_flat: np.ndarray
    actor_m: np.ndarray
    actor_v: np.ndarray
    critics_flat: np.ndarray
    critics_target_flat: np.ndarray
    critics_grad_flat: np.ndarray
    critics_m: np.ndarray
    critics_v: np.ndarray
    bound: np.ndarray
    counts: np.ndarray
    hp: np.ndarray


# the order of ``Level.hp``
HP = ("actor_lr", "critic_lr", "gamma", "tau", "target_noise", "target_noise_clip", "actor_every", "target_every",
      "beta1", "beta2", "eps")


class Scratch(NamedTuple):
    """A minibatch and every activation and gradient of one update, allocated once."""

    idx: np.ndarray
    obs: np.ndarray
    act: np.ndarray
    rew: np.ndarray
    next_obs: np.ndarray
    done: np.ndarray
    target: np.ndarray
    a1: np.ndarray  # actor activations (B, h0), (B, h1), tanh (B, act)
    a2: np.ndarray
    tanh: np.ndarray
    pi: np.ndarray  # (B, act): an action batch
    h1: np.ndarray  # critics' activations (2, B, h0), (2, B, h1)
    h2: np.ndarray
    g1: np.ndarray  # their gradients
    g2: np.ndarray
    g_act: np.ndarray  # (B, act)
    ga1: np.ndarray  # actor gradients (B, h0), (B, h1)
    ga2: np.ndarray
    q: np.ndarray  # (2, B)


# ---------------------------------------------------------------------------------------------- layers
# Each layer works on blocks of four rows, so that a row of weights loaded once serves four rows of
# the batch (about twice as fast as row by row at width 32); widths are padded to multiples of 8
# (``CompiledTD3``) so that the innermost loops run whole vectors.
@njit(cache=True, nogil=True, fastmath=FAST)
def _dense(x: np.ndarray, w: np.ndarray, b: np.ndarray, out: np.ndarray, relu: bool) -> None:
    """out = x w + b (relu'd)."""
    n, m = x.shape
    k = w.shape[1]
    i = 0
    while i + 4 <= n:
        o0, o1, o2, o3 = out[i], out[i + 1], out[i + 2], out[i + 3]
        for j in range(k):
            o0[j] = o1[j] = o2[j] = o3[j] = b[j]
        for p in range(m):
            x0, x1, x2, x3, wp = x[i, p], x[i + 1, p], x[i + 2, p], x[i + 3, p], w[p]
            for j in range(k):
                wj = wp[j]
                o0[j] += x0 * wj
                o1[j] += x1 * wj
                o2[j] += x2 * wj
                o3[j] += x3 * wj
        i += 4
    for r in range(i, n):
        o = out[r]
        for j in range(k):
            o[j] = b[j]
        for p in range(m):
            xp, wp = x[r, p], w[p]
            for j in range(k):
                o[j] += xp * wp[j]
    if relu:
        for r in range(n):
            for j in range(k):
                if out[r, j] < 0.0:
                    out[r, j] = 0.0


@njit(cache=True, nogil=True, fastmath=FAST)
def _add_dense(x: np.ndarray, w: np.ndarray, out: np.ndarray) -> None:
    """out += x w (x narrow: the action)."""
    n, m = x.shape
    k = w.shape[1]
    for i in range(n):
        o = out[i]
        for p in range(m):
            xp, wp = x[i, p], w[p]
            for j in range(k):
                o[j] += xp * wp[j]


@njit(cache=True, nogil=True, fastmath=FAST)
def _weight_grad(x: np.ndarray, g: np.ndarray, gw: np.ndarray, gb: np.ndarray) -> None:
    """gw = xᵀ g, gb = Σ_rows g."""
    n, m = x.shape
    k = g.shape[1]
    gw[:] = 0.0
    gb[:] = 0.0
    i = 0
    while i + 4 <= n:
        g0, g1, g2, g3 = g[i], g[i + 1], g[i + 2], g[i + 3]
        for j in range(k):
            gb[j] += g0[j] + g1[j] + g2[j] + g3[j]
        for p in range(m):
            x0, x1, x2, x3, gp = x[i, p], x[i + 1, p], x[i + 2, p], x[i + 3, p], gw[p]
            for j in range(k):
                gp[j] += x0 * g0[j] + x1 * g1[j] + x2 * g2[j] + x3 * g3[j]
        i += 4
    for r in range(i, n):
        gr = g[r]
        for j in range(k):
            gb[j] += gr[j]
        for p in range(m):
            xp, gp = x[r, p], gw[p]
            for j in range(k):
                gp[j] += xp * gr[j]


@njit(cache=True, nogil=True, fastmath=FAST)
def _input_grad(g: np.ndarray, w: np.ndarray, h: np.ndarray, out: np.ndarray) -> None:
    """out = (g wᵀ) where h > 0, else 0: the gradient at a relu layer's input."""
    n, k = g.shape
    m = w.shape[0]
    i = 0
    while i + 4 <= n:
        g0, g1, g2, g3 = g[i], g[i + 1], g[i + 2], g[i + 3]
        for p in range(m):
            wp = w[p]
            s0 = s1 = s2 = s3 = 0.0
            for j in range(k):
                wj = wp[j]
                s0 += g0[j] * wj
                s1 += g1[j] * wj
                s2 += g2[j] * wj
                s3 += g3[j] * wj
            out[i, p] = s0 if h[i, p] > 0.0 else 0.0
            out[i + 1, p] = s1 if h[i + 1, p] > 0.0 else 0.0
            out[i + 2, p] = s2 if h[i + 2, p] > 0.0 else 0.0
            out[i + 3, p] = s3 if h[i + 3, p] > 0.0 else 0.0
        i += 4
    for r in range(i, n):
        gr = g[r]
        for p in range(m):
            wp = w[p]
            s = 0.0
            for j in range(k):
                s += gr[j] * wp[j]
            out[r, p] = s if h[r, p] > 0.0 else 0.0


@njit(cache=True, nogil=True, fastmath=FAST)
def actor_forward(net: MLP, bound: np.ndarray, x: np.ndarray, a1: np.ndarray, a2: np.ndarray, tanh: np.ndarray,
                  out: np.ndarray) -> None:
    """The deterministic action ``tanh(...) × bound`` of every row of x (keeps the activations)."""
    _dense(x, net.w1, net.b1, a1, True)
    _dense(a1, net.w2, net.b2, a2, True)
    _dense(a2, net.w3, net.b3, tanh, False)
    for i in range(x.shape[0]):
        for j in range(out.shape[1]):
            t = math.tanh(tanh[i, j])
            tanh[i, j] = t
            out[i, j] = t * bound[j]


@njit(cache=True, nogil=True, fastmath=FAST)
def _critic_forward(c: Twin, k: int, obs: np.ndarray, act: np.ndarray, h1: np.ndarray, h2: np.ndarray,
                    q: np.ndarray) -> None:
    """Critic k's Q of every (obs, act) row into q (keeps its activations h1, h2)."""
    _dense(obs, c.w1[k], c.b1[k], h1, True)
    _dense(h1, c.w2h[k], c.b2[k], h2, False)
    _add_dense(act, c.w2a[k], h2)
    w3, b3 = c.w3[k], c.b3[k]
    for i in range(obs.shape[0]):
        s = b3
        for j in range(h2.shape[1]):
            v = h2[i, j]
            if v < 0.0:
                v = 0.0
                h2[i, j] = 0.0
            s += v * w3[j]
        q[i] = s


# ---------------------------------------------------------------------------------------------- optimiser
@njit(cache=True, nogil=True, fastmath=FAST)
def _adam(p: np.ndarray, g: np.ndarray, m: np.ndarray, v: np.ndarray, step: int, lr: float, beta1: float,
          beta2: float, eps: float) -> None:
    """torch's Adam (no weight decay, no amsgrad) at step ``step`` (1-based), as its fused kernel."""
    bias1 = 1.0 - beta1**step
    bias2_sqrt = math.sqrt(1.0 - beta2**step)
    step_size = lr / bias1
    for i in range(p.shape[0]):
        gi = g[i]
        m[i] = beta1 * m[i] + (1.0 - beta1) * gi
        v[i] = beta2 * v[i] + (1.0 - beta2) * gi * gi
        p[i] -= step_size * m[i] / (math.sqrt(v[i]) / bias2_sqrt + eps)


@njit(cache=True, nogil=True, fastmath=FAST)
def _lerp(target: np.ndarray, online: np.ndarray, tau: float) -> None:
    for i in range(target.shape[0]):
        target[i] += tau * (online[i] - target[i])


# ---------------------------------------------------------------------------------------------- the step
@njit(cache=True, nogil=True)
def _sample(obs: np.ndarray, act: np.ndarray, rew: np.ndarray, next_obs: np.ndarray, done: np.ndarray, stored: int,
            rng: Any, s: Scratch) -> None:
    """A uniform minibatch of the first ``stored`` transitions into the scratch arrays."""
    for i in range(s.idx.shape[0]):
        s.idx[i] = rng.integers(0, stored)
    for i in range(s.idx.shape[0]):
        r = s.idx[i]
        s.obs[i] = obs[r]
        s.act[i] = act[r]
        s.rew[i] = rew[r]
        s.next_obs[i] = next_obs[r]
        s.done[i] = done[r]


@njit(cache=True, nogil=True, fastmath=FAST)
def update(lv: Level, s: Scratch, rng: Any) -> tuple[float, float, float]:
    """One TD3 train step on the minibatch in ``s`` (``sample``): the critics' summed mean Huber loss
    and its Adam step; every ``actor_every`` train steps the actor's −mean Q1(s, π(s)) and its Adam
    step; every ``target_every`` the soft target update. Returns (critic loss, mean Q1, actor loss or
    NaN), as ``td3.TD3.update``."""
    hp = lv.hp
    actor_lr, critic_lr, gamma, tau = hp[0], hp[1], hp[2], hp[3]
    noise_std, noise_clip, actor_every, target_every = hp[4], hp[5], int(hp[6]), int(hp[7])
    beta1, beta2, eps = hp[8], hp[9], hp[10]
    n, n_act = s.act.shape
    bound = lv.bound
    c, cg = lv.critics, lv.critics_grad

    # TD target: smoothed target action, the smaller target critic
    actor_forward(lv.actor_target, bound, s.next_obs, s.a1, s.a2, s.tanh, s.pi)
    for i in range(n):
        for j in range(n_act):
            e = rng.standard_normal() * noise_std
            e = min(max(e, -noise_clip), noise_clip)
            s.pi[i, j] = min(max(s.pi[i, j] + e, -bound[j]), bound[j])
    _critic_forward(lv.critics_target, 0, s.next_obs, s.pi, s.h1[0], s.h2[0], s.q[0])
    _critic_forward(lv.critics_target, 1, s.next_obs, s.pi, s.h1[1], s.h2[1], s.q[1])
    for i in range(n):
        s.target[i] = s.rew[i] + gamma * (1.0 - s.done[i]) * min(s.q[0, i], s.q[1, i])

    # both critics: Huber loss (δ = 1) and its gradients
    loss, q_mean = 0.0, 0.0
    for k in range(2):
        _critic_forward(c, k, s.obs, s.act, s.h1[k], s.h2[k], s.q[k])
        h1, h2, g1, g2 = s.h1[k], s.h2[k], s.g1[k], s.g2[k]
        w3 = c.w3[k]
        gw3, gb = cg.w3[k], 0.0
        gw3[:] = 0.0
        for i in range(n):
            err = s.q[k, i] - s.target[i]
            a = abs(err)
            loss += (0.5 * err * err if a < 1.0 else a - 0.5) / n
            g = min(max(err, -1.0), 1.0) / n
            gb += g
            for j in range(h2.shape[1]):
                gw3[j] += g * h2[i, j]
                g2[i, j] = g * w3[j] if h2[i, j] > 0.0 else 0.0
            if k == 0:
                q_mean += s.q[0, i] / n
        cg.b3[k] = gb
        _weight_grad(h1, g2, cg.w2h[k], cg.b2[k])
        _weight_grad(s.act, g2, cg.w2a[k], cg.b2[k])
        _input_grad(g2, c.w2h[k], h1, g1)
        _weight_grad(s.obs, g1, cg.w1[k], cg.b1[k])
    lv.counts[2] += 1
    _adam(lv.critics_flat, lv.critics_grad_flat, lv.critics_m, lv.critics_v, lv.counts[2], critic_lr, beta1, beta2,
          eps)
    lv.counts[0] += 1

    actor_loss = np.nan
    if lv.counts[0] % actor_every == 0:  # −mean Q1(s, π(s)), through critic 1's action input only
        a, ag = lv.actor, lv.actor_grad
        actor_forward(a, bound, s.obs, s.a1, s.a2, s.tanh, s.pi)
        _critic_forward(c, 0, s.obs, s.pi, s.h1[0], s.h2[0], s.q[0])
        h2, g2 = s.h2[0], s.g2[0]
        w3 = c.w3[0]
        actor_loss = 0.0
        for i in range(n):
            actor_loss -= s.q[0, i] / n
            for j in range(h2.shape[1]):
                g2[i, j] = -w3[j] / n if h2[i, j] > 0.0 else 0.0
        w2a = c.w2a[0]
        for i in range(n):  # through the action, × bound, through tanh
            for p in range(n_act):
                acc = 0.0
                for j in range(g2.shape[1]):
                    acc += g2[i, j] * w2a[p, j]
                t = s.tanh[i, p]
                s.g_act[i, p] = acc * bound[p] * (1.0 - t * t)
        _weight_grad(s.a2, s.g_act, ag.w3, ag.b3)
        _input_grad(s.g_act, a.w3, s.a2, s.ga2)
        _weight_grad(s.a1, s.ga2, ag.w2, ag.b2)
        _input_grad(s.ga2, a.w2, s.a1, s.ga1)
        _weight_grad(s.obs, s.ga1, ag.w1, ag.b1)
        lv.counts[1] += 1
        _adam(lv.actor_flat, lv.actor_grad_flat, lv.actor_m, lv.actor_v, lv.counts[1], actor_lr, beta1, beta2, eps)
    if lv.counts[0] % target_every == 0:
        _lerp(lv.actor_target_flat, lv.actor_flat, tau)
        _lerp(lv.critics_target_flat, lv.critics_flat, tau)
    return loss, q_mean, actor_loss


# ---------------------------------------------------------------------------------------------- entry points
# Everything is passed as a few flat arrays (the views are made inside): numba checks the type of every
# argument on every call, and a Level of 57 arrays cost about 30 µs a call, a sixth of an update.
@njit(cache=True, nogil=True)
def _mlp(a: np.ndarray, o: int, din: int, h0: int, h1: int, act: int) -> tuple[MLP, int]:
    w1 = a[o:o + din * h0].reshape((din, h0))
    o += din * h0
    b1 = a[o:o + h0]
    o += h0
    w2 = a[o:o + h0 * h1].reshape((h0, h1))
    o += h0 * h1
    b2 = a[o:o + h1]
    o += h1
    w3 = a[o:o + h1 * act].reshape((h1, act))
    o += h1 * act
    b3 = a[o:o + act]
    return MLP(w1, b1, w2, b2, w3, b3), o + act


@njit(cache=True, nogil=True)
def _twin(a: np.ndarray, o: int, din: int, h0: int, h1: int, act: int) -> tuple[Twin, int]:
    w1 = a[o:o + 2 * din * h0].reshape((2, din, h0))
    o += 2 * din * h0
    b1 = a[o:o + 2 * h0].reshape((2, h0))
    o += 2 * h0
    w2h = a[o:o + 2 * h0 * h1].reshape((2, h0, h1))
    o += 2 * h0 * h1
    w2a = a[o:o + 2 * act * h1].reshape((2, act, h1))
    o += 2 * act * h1
    b2 = a[o:o + 2 * h1].reshape((2, h1))
    o += 2 * h1
    w3 = a[o:o + 2 * h1].reshape((2, h1))
    o += 2 * h1
    return Twin(w1, b1, w2h, w2a, b2, w3, a[o:o + 2]), o + 2


@njit(cache=True, nogil=True)
def level(arena: np.ndarray, dims: np.ndarray, counts: np.ndarray, hp: np.ndarray, bound: np.ndarray) -> Level:
    """The views of a learner's arena: actor, its target, gradient and Adam moments, then the same five
    of the critics. ``dims`` = (input, action, h0, h1) with the widths padded."""
    din, act, h0, h1 = dims[0], dims[1], dims[2], dims[3]
    na = din * h0 + h0 + h0 * h1 + h1 + h1 * act + act
    actor, o = _mlp(arena, 0, din, h0, h1, act)
    actor_t, o = _mlp(arena, o, din, h0, h1, act)
    actor_g, o = _mlp(arena, o, din, h0, h1, act)
    am, av = arena[o:o + na], arena[o + na:o + 2 * na]
    o += 2 * na
    c0 = o
    critics, o = _twin(arena, o, din, h0, h1, act)
    nc = o - c0
    critics_t, o = _twin(arena, o, din, h0, h1, act)
    critics_g, o = _twin(arena, o, din, h0, h1, act)
    return Level(actor, actor_t, actor_g, critics, critics_t, critics_g, arena[:na], arena[na:2 * na],
                 arena[2 * na:3 * na], am, av, arena[c0:c0 + nc], arena[c0 + nc:c0 + 2 * nc],
                 arena[c0 + 2 * nc:c0 + 3 * nc], arena[o:o + nc], arena[o + nc:o + 2 * nc], bound, counts, hp)


@njit(cache=True, nogil=True)
def _scratch(a: np.ndarray, idx: np.ndarray, dims: np.ndarray) -> Scratch:
    din, act, h0, h1 = dims[0], dims[1], dims[2], dims[3]
    b = idx.shape[0]
    shapes = ((b, din), (b, act), (b, 1), (b, din), (b, 1), (b, 1), (b, h0), (b, h1), (b, act), (b, act),
              (2 * b, h0), (2 * b, h1), (2 * b, h0), (2 * b, h1), (b, act), (b, h0), (b, h1), (2, b))
    views = []
    o = 0
    for r, c in shapes:
        views.append(a[o:o + r * c].reshape((r, c)))
        o += r * c
    return Scratch(idx, views[0], views[1], views[2][:, 0], views[3], views[4][:, 0], views[5][:, 0], views[6],
                   views[7], views[8], views[9], views[10].reshape((2, b, h0)), views[11].reshape((2, b, h1)),
                   views[12].reshape((2, b, h0)), views[13].reshape((2, b, h1)), views[14], views[15], views[16],
                   views[17])


def scratch_size(dims: np.ndarray, batch: int) -> int:
    din, act, h0, h1 = (int(d) for d in dims)
    return batch * (2 * din + 4 * act + 3 + 6 * h0 + 6 * h1) + 2 * batch  # the views of _scratch, in its order


@njit(cache=True, nogil=True)
def train(arena: np.ndarray, dims: np.ndarray, counts: np.ndarray, hp: np.ndarray, bound: np.ndarray,
          scratch: np.ndarray, idx: np.ndarray, obs: np.ndarray, act: np.ndarray, rew: np.ndarray,
          next_obs: np.ndarray, done: np.ndarray, stored: int, rng: Any, n: int) -> tuple[float, float, float]:
    """``n`` TD3 train steps, each on a fresh minibatch of the first ``stored`` replay rows; the last
    step's (critic loss, mean Q1, actor loss or NaN)."""
    lv = level(arena, dims, counts, hp, bound)
    s = _scratch(scratch, idx, dims)
    out = (np.nan, np.nan, np.nan)
    for _ in range(n):
        _sample(obs, act, rew, next_obs, done, stored, rng, s)
        out = update(lv, s, rng)
    return out


@njit(cache=True, nogil=True)
def train_batch(arena: np.ndarray, dims: np.ndarray, counts: np.ndarray, hp: np.ndarray, bound: np.ndarray,
                scratch: np.ndarray, idx: np.ndarray, obs: np.ndarray, act: np.ndarray, rew: np.ndarray,
                next_obs: np.ndarray, done: np.ndarray, rng: Any) -> tuple[float, float, float]:
    """One TD3 train step on the given minibatch (HIRO's relabelled high-level batch)."""
    lv = level(arena, dims, counts, hp, bound)
    s = _scratch(scratch, idx, dims)
    s.obs[:], s.act[:], s.rew[:], s.next_obs[:], s.done[:] = obs, act, rew, next_obs, done
    return update(lv, s, rng)


@njit(cache=True, nogil=True, fastmath=FAST)
def policy(arena: np.ndarray, dims: np.ndarray, bound: np.ndarray, x: np.ndarray, out: np.ndarray) -> None:
    """The actor's deterministic actions for the rows of x (float32) into out."""
    din, act, h0, h1 = dims[0], dims[1], dims[2], dims[3]
    net, _ = _mlp(arena, 0, din, h0, h1, act)
    n = x.shape[0]
    actor_forward(net, bound, x, np.empty((n, h0), np.float32), np.empty((n, h1), np.float32),
                  np.empty((n, act), np.float32), out)


# ---------------------------------------------------------------------------------------------- the bridge
def padded(width: int) -> int:
    """Hidden widths run as multiples of 8 (whole AVX vectors); the padding units are zero and stay
    zero (their inputs, outputs and gradients are all zero), so the arithmetic is the unpadded net's."""
    return -(-width // 8) * 8


class CompiledTD3:
    """A ``td3.TD3``'s networks, targets and Adam state as the compiled step's arena.

    ``pull`` copies the torch state in (after construction or ``load_state``); ``push`` copies it back
    (before ``state()``, or before the torch actor is used). The replay stays the torch learner's.
    Actor weights are (out, in) in torch and (in, out) here; the critics' layouts agree.
    """

    def __init__(self, agent: Any) -> None:
        self.agent = agent
        l1, l2, l3 = agent.actor.net[0], agent.actor.net[2], agent.actor.net[4]
        din, act, h0, h1 = l1.weight.shape[1], l3.weight.shape[0], l1.weight.shape[0], l2.weight.shape[0]
        self.act_dim = act
        self.dims = np.array([din, act, padded(h0), padded(h1)], np.int64)
        p0, p1 = int(self.dims[2]), int(self.dims[3])
        na = din * p0 + p0 + p0 * p1 + p1 + p1 * act + act
        nc = 2 * (din * p0 + p0 + p0 * p1 + act * p1 + p1 + p1 + 1)
        self.arena = np.zeros(5 * na + 5 * nc, np.float32)
        # the unpadded shapes of each view, in the views' order (actor: transposed from torch)
        self.actor_core = [(din, h0), (h0,), (h0, h1), (h1,), (h1, act), (act,)]
        self.critic_core = [(2, din, h0), (2, h0), (2, h0, h1), (2, act, h1), (2, h1), (2, h1), (2,)]
        cfg = agent.config
        beta1, beta2 = agent.actor_opt.param_groups[0]["betas"]
        hp = {"actor_lr": cfg.actor_lr, "critic_lr": cfg.critic_lr, "gamma": cfg.gamma, "tau": cfg.tau,
              "target_noise": cfg.target_noise, "target_noise_clip": cfg.target_noise_clip,
              "actor_every": cfg.actor_every, "target_every": cfg.target_every, "beta1": beta1, "beta2": beta2,
              "eps": agent.actor_opt.param_groups[0]["eps"]}
        self.hp = np.array([float(hp[k]) for k in HP])
        self.bound = np.asarray(agent.bound, np.float32)
        self.counts = np.zeros(3, np.int64)
        self.idx = np.zeros(cfg.batch_size, np.int64)
        self.scratch = np.zeros(scratch_size(self.dims, cfg.batch_size), np.float32)
        self.pull()

    def train(self, n: int = 1) -> tuple[float, float, float]:
        """``n`` train steps on the torch learner's replay and RNG."""
        b = self.agent.buffer
        return train(self.arena, self.dims, self.counts, self.hp, self.bound, self.scratch, self.idx, b.obs, b.act,
                     b.rew, b.next_obs, b.done, len(b), self.agent.rng, n)

    def train_batch(self, batch: tuple[np.ndarray, ...]) -> tuple[float, float, float]:
        """One train step on a given minibatch (obs, act, rew, next_obs, done)."""
        return train_batch(self.arena, self.dims, self.counts, self.hp, self.bound, self.scratch, self.idx,
                           *(np.ascontiguousarray(a, dtype=np.float32) for a in batch), self.agent.rng)

    def policy(self, x: np.ndarray) -> np.ndarray:
        """The current actor's deterministic actions for the rows of x."""
        out = np.empty((len(x), self.act_dim), np.float32)
        policy(self.arena, self.dims, self.bound, np.ascontiguousarray(x, dtype=np.float32), out)
        return out

    def _groups(self) -> list[tuple[list[np.ndarray], list[torch.Tensor], list[tuple[int, ...]], bool]]:
        """(arena views, torch tensors, unpadded shapes, transposed) of the networks and the targets."""
        lv, ag = level(self.arena, self.dims, self.counts, self.hp, self.bound), self.agent
        return [(list(lv.actor), _linear_params(ag.actor), self.actor_core, True),
                (list(lv.actor_target), _linear_params(ag.actor_target), self.actor_core, True),
                (list(lv.critics), list(ag.critics.parameters()), self.critic_core, False),
                (list(lv.critics_target), list(ag.critics_target.parameters()), self.critic_core, False)]

    def _moments(self) -> list[tuple[int, torch.optim.Optimizer, list[torch.Tensor], list[np.ndarray],
                                     list[np.ndarray], list[tuple[int, ...]], bool]]:
        """(counter, optimiser, its parameters, exp_avg views, exp_avg_sq views, shapes, transposed)."""
        lv, ag = level(self.arena, self.dims, self.counts, self.hp, self.bound), self.agent
        din, act, h0, h1 = (int(d) for d in self.dims)
        return [(1, ag.actor_opt, _linear_params(ag.actor), list(_mlp(lv.actor_m, 0, din, h0, h1, act)[0]),
                 list(_mlp(lv.actor_v, 0, din, h0, h1, act)[0]), self.actor_core, True),
                (2, ag.critic_opt, list(ag.critics.parameters()), list(_twin(lv.critics_m, 0, din, h0, h1, act)[0]),
                 list(_twin(lv.critics_v, 0, din, h0, h1, act)[0]), self.critic_core, False)]

    def pull(self) -> None:
        """Copy the torch learner's state in."""
        for views, params, shapes, transposed in self._groups():
            for view, p, shape in zip(views, params, shapes, strict=True):
                _put(view, p.detach().numpy(), shape, transposed)
        for k, opt, params, m, v, shapes, transposed in self._moments():
            self.counts[k] = 0
            for p, mv, vv, shape in zip(params, m, v, shapes, strict=True):
                st = opt.state.get(p)
                if not st:
                    mv[...], vv[...] = 0.0, 0.0
                    continue
                _put(mv, st["exp_avg"].numpy(), shape, transposed)
                _put(vv, st["exp_avg_sq"].numpy(), shape, transposed)
                self.counts[k] = int(st["step"])
        self.counts[0] = self.agent.train_steps

    def push_actor(self) -> None:
        """Copy the actor's weights alone into the torch actor (a big batch runs faster through torch's
        BLAS than through the compiled rows: HIRO's relabelling)."""
        views, params, shapes, transposed = self._groups()[0]
        with torch.no_grad():
            for view, p, shape in zip(views, params, shapes, strict=True):
                p.copy_(torch.from_numpy(_get(view, tuple(p.shape), shape, transposed)))

    def push(self) -> None:
        """Copy the state back into the torch learner."""
        with torch.no_grad():
            for views, params, shapes, transposed in self._groups():
                for view, p, shape in zip(views, params, shapes, strict=True):
                    p.copy_(torch.from_numpy(_get(view, tuple(p.shape), shape, transposed)))
        for k, opt, params, m, v, shapes, transposed in self._moments():
            if self.counts[k] == 0:
                continue  # no Adam step yet: torch makes the state on its first step
            for p, mv, vv, shape in zip(params, m, v, shapes, strict=True):
                opt.state[p] = {"step": torch.tensor(float(self.counts[k]), dtype=torch.float32),
                                "exp_avg": torch.from_numpy(_get(mv, tuple(p.shape), shape, transposed)),
                                "exp_avg_sq": torch.from_numpy(_get(vv, tuple(p.shape), shape, transposed))}
        self.agent.train_steps = int(self.counts[0])


def _linear_params(actor: Any) -> list[torch.Tensor]:
    (l1, _, l2, _, l3, _) = actor.net
    return [l1.weight, l1.bias, l2.weight, l2.bias, l3.weight, l3.bias]


def _put(view: np.ndarray, t: np.ndarray, shape: tuple[int, ...], transposed: bool) -> None:
    """A torch array into the top-left ``shape`` block of its (padded) arena view; the padding zeroed."""
    view[...] = 0.0
    view[tuple(slice(0, n) for n in shape)] = (t.T if transposed else t).reshape(shape)


def _get(view: np.ndarray, torch_shape: tuple[int, ...], shape: tuple[int, ...], transposed: bool) -> np.ndarray:
    """The torch array of an arena view: its ``shape`` block, reshaped (and transposed) to torch's."""
    block = view[tuple(slice(0, n) for n in shape)]
    return (block.T if transposed else block).copy().reshape(torch_shape)  # a copy: never the arena's memory
