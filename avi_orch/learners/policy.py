"""The option policy: a small tanh MLP evaluated for many parameter vectors at once.

Parameters live in one flat vector so that ARS can perturb all of them jointly;
``forward`` takes a (P, D) stack of parameter vectors and evaluates policy p on
state p in one batched matrix product per layer (P = 1 broadcasts one policy
over all states). On disk a policy is a torch ``state_dict`` laid out like
``nn.Sequential(Linear, ReLU, Linear, ReLU, Linear)`` plus the observation
normaliser, so it loads with ``torch.load(weights_only=True)`` and plugs into
an ``nn.Module`` of that shape.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    import torch


# Widest hidden layer and most layers a task may ask for (the memory estimate checks the rest).
MAX_WIDTH = 10_000
MAX_LAYERS = 16


def network_size(sizes: tuple[int, ...]) -> int:
    """Parameters (weights and biases) of an MLP with these layer widths."""
    return sum(a * b + b for a, b in itertools.pairwise(sizes))


@dataclass
class MLPPolicy:
    sizes: tuple[int, ...]  # (input, hidden..., output)
    action_scale: np.ndarray
    theta: np.ndarray = field(repr=False)  # flat parameters, shape (D,)
    obs_mean: np.ndarray = field(repr=False)
    obs_std: np.ndarray = field(repr=False)

    @classmethod
    def initial(cls, sizes: tuple[int, ...], action_scale: np.ndarray, rng: np.random.Generator) -> MLPPolicy:
        """PyTorch's default Linear init: weights and biases uniform in ±1/√fan_in (facts §3.3)."""
        parts = []
        for fan_in, fan_out in itertools.pairwise(sizes):
            bound = 1.0 / np.sqrt(fan_in)
            parts.append(rng.uniform(-bound, bound, size=fan_out * fan_in))
            parts.append(rng.uniform(-bound, bound, size=fan_out))
        return cls(tuple(sizes), np.asarray(action_scale, float), np.concatenate(parts),
                   np.zeros(sizes[0]), np.ones(sizes[0]))

    @property
    def dim(self) -> int:
        return self.theta.size

    def layers(self, thetas: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
        """Views (W as (P, in, out), b as (P, 1, out)) into a (P, D) parameter stack."""
        out, k = [], 0
        for fan_in, fan_out in zip(self.sizes[:-1], self.sizes[1:], strict=True):
            w = thetas[:, k:k + fan_out * fan_in].reshape(-1, fan_out, fan_in).transpose(0, 2, 1)
            k += fan_out * fan_in
            b = thetas[:, k:k + fan_out].reshape(-1, 1, fan_out)
            k += fan_out
            out.append((w, b))
        return out

    def forward(self, thetas: np.ndarray, states: np.ndarray) -> np.ndarray:
        """Actions for states (B, in) under parameters (P, D), P ∈ {1, B}."""
        x = ((states - self.obs_mean) / self.obs_std)[:, None, :]
        layers = self.layers(thetas)
        for w, b in layers[:-1]:
            x = np.maximum(x @ w + b, 0.0)
        w, b = layers[-1]
        return np.tanh(x @ w + b)[:, 0, :] * self.action_scale

    def act(self, states: np.ndarray) -> np.ndarray:
        return self.forward(self.theta[None], states)

    # ----------------------------------------------------------------- torch state_dict I/O
    def state_dict(self) -> dict[str, torch.Tensor]:
        import torch  # imported here: parsing a task or planning never loads torch

        sd: dict[str, torch.Tensor] = {}
        for i, (w, b) in enumerate(self.layers(self.theta[None])):
            sd[f"{2 * i}.weight"] = torch.from_numpy(np.ascontiguousarray(w[0].T))
            sd[f"{2 * i}.bias"] = torch.from_numpy(b[0, 0].copy())
        sd["obs_mean"] = torch.from_numpy(self.obs_mean.copy())
        sd["obs_std"] = torch.from_numpy(self.obs_std.copy())
        sd["action_scale"] = torch.from_numpy(self.action_scale.copy())
        return sd

    @classmethod
    def from_state_dict(cls, sd: dict[str, torch.Tensor]) -> MLPPolicy:
        n_layers = sum(1 for k in sd if k.endswith(".weight"))
        parts, sizes = [], []
        for i in range(n_layers):
            w = sd[f"{2 * i}.weight"].numpy()
            if not sizes:
                sizes.append(w.shape[1])
            sizes.append(w.shape[0])
            parts += [w.reshape(-1), sd[f"{2 * i}.bias"].numpy()]
        return cls(tuple(sizes), sd["action_scale"].numpy().astype(float), np.concatenate(parts).astype(float),
                   sd["obs_mean"].numpy().astype(float), sd["obs_std"].numpy().astype(float))
