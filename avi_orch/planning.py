"""Value iteration on the abstract decision process (facts §4.4).

The ADP has one state per region plus a dummy "none" state (index K) for
timeouts outside regions and crashes. Options are flattened: option o leaves
region ``source[o]`` (it is that region's ``j[o]``-th out-edge) with reward
``R[o]`` and discounted transition weights ``P[o, k]`` (γ^steps folded in).
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np
import pandas as pd

from avi_orch.regions import Edges


def long_format(adp: ADP | Any, names: list[str], support: np.ndarray, values: dict[str, np.ndarray]) -> pd.DataFrame:
    """The adp table of an ADP (or its bounds): a row per option and successor where ``support`` is
    non-zero (a "none" row for an option with none); ``values`` are (O, K + 1) per successor or (O,)."""
    labels = [*names, "none"]
    rows = []
    for o in range(len(adp.source)):
        nz = np.nonzero(support[o])[0]
        for k in nz if len(nz) else [len(names)]:
            rows.append((labels[adp.source[o]], int(adp.j[o]), labels[adp.target[o]], labels[k],
                         *(float(v[o, k] if v.ndim == 2 else v[o]) for v in values.values())))
    return pd.DataFrame(rows, columns=["source", "option", "target", "successor", *values])


def frame_rows(adp: ADP | Any, names: list[str], df: pd.DataFrame) -> Iterator[tuple[int, int, Any]]:
    """(option row, successor index, record) for each record of an adp table (``long_format``'s inverse)."""
    index = {n: i for i, n in enumerate([*names, "none"])}
    row_of = {(int(q), int(j)): o for o, (q, j) in enumerate(zip(adp.source, adp.j, strict=True))}
    for rec in df.itertuples(index=False):
        yield row_of[(index[rec.source], int(rec.option))], index[rec.successor], rec


@dataclass
class ADP:
    """Estimated abstract decision process; rows of P and R are options in (source, j) order."""

    source: np.ndarray  # (O,) region index
    j: np.ndarray  # (O,) out-edge index within the source region
    target: np.ndarray  # (O,)
    P: np.ndarray  # (O, K + 1) discounted transition weights; column K is "none"
    R: np.ndarray  # (O,)

    @property
    def n_states(self) -> int:
        return self.P.shape[1]

    @classmethod
    def empty(cls, edges: Edges) -> ADP:
        src = np.array([q for q, out in enumerate(edges) for _ in out], dtype=np.int64)
        j = np.array([i for out in edges for i in range(len(out))], dtype=np.int64)
        tgt = np.array([t for out in edges for t in out], dtype=np.int64)
        return cls(src, j, tgt, np.zeros((len(src), len(edges) + 1)), np.zeros(len(src)))

    def to_frame(self, names: list[str]) -> pd.DataFrame:
        """Long format: one row per (option, successor) with a non-zero weight, plus the reward."""
        return long_format(self, names, self.P, {"probability": self.P, "reward": self.R})

    @classmethod
    def from_frame(cls, df: pd.DataFrame, names: list[str], edges: Edges) -> ADP:
        adp = cls.empty(edges)
        for o, k, rec in frame_rows(adp, names, df):
            adp.P[o, k] = rec.probability
            adp.R[o] = rec.reward
        return adp


def q_values(adp: ADP, values: np.ndarray) -> np.ndarray:
    return adp.R + adp.P @ values


def region_max(source: np.ndarray, q: np.ndarray, n_states: int, v_min: float) -> np.ndarray:
    """V(i) = max(v_min, max over i's options of q); 0 for regions without options."""
    best = np.full(n_states, -np.inf)
    np.maximum.at(best, source, q)
    return np.where(np.isneginf(best), 0.0, np.maximum(best, v_min))


def value_iteration(adp: ADP, sweeps: int = 500, v_min: float = -1.0, tolerance: float = 0.0) -> tuple[np.ndarray, int]:
    """Synchronous sweeps from V = 0; stops early when the sup-norm change is ≤ tolerance (> 0).

    ``tolerance = 0`` is the reference's fixed 500 sweeps.
    """
    values = np.zeros(adp.n_states)
    if not len(adp.source):
        return values, sweeps
    # options come in (source, j) order: each region's options are one segment, so its max is one
    # reduceat (the same values as ``region_max``, a fraction of the time of np.maximum.at)
    first = np.flatnonzero(np.r_[True, adp.source[1:] != adp.source[:-1]])
    regions = adp.source[first]
    assert np.all(np.diff(adp.source) >= 0), "options must be in source order"
    for sweep in range(1, sweeps + 1):
        new = np.zeros(adp.n_states)
        new[regions] = np.maximum(np.maximum.reduceat(q_values(adp, values), first), v_min)
        if tolerance > 0 and np.abs(new - values).max() <= tolerance:
            return new, sweep
        values = new
    return values, sweeps


def first_argmax(source: np.ndarray, j: np.ndarray, q: np.ndarray, n_states: int) -> np.ndarray:
    """Per region, the out-edge index j of the first option attaining the maximum q; -1 without options."""
    policy = np.full(n_states, -1)
    best = np.full(n_states, -np.inf)
    for o in range(len(q)):  # options are in (source, j) order, so strict > keeps the lowest j
        if q[o] > best[source[o]]:
            best[source[o]] = q[o]
            policy[source[o]] = j[o]
    return policy


def greedy_policy(adp: ADP, values: np.ndarray) -> np.ndarray:
    """π(i) = the first option of i attaining the maximum Q (ties → lowest j); -1 without options."""
    return first_argmax(adp.source, adp.j, q_values(adp, values), adp.n_states)


def plan_path(policy: np.ndarray, edges: Edges, start: int) -> list[int]:
    """Regions visited by following the plan from ``start`` until a sink or a repeat."""
    path, seen = [start], {start}
    while policy[path[-1]] >= 0:
        nxt = edges[path[-1]][policy[path[-1]]]
        path.append(nxt)
        if nxt in seen:
            break
        seen.add(nxt)
    return path
