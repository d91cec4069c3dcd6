"""R-AVI: planning on lower and upper bounds of the ADP (facts §5, paper §3).

For each option the bounds are the min and max over sampled start states of
the per-state reward and discounted transition weights. Robust value iteration
then computes V_low and V_up, the conservative policy maximises the lower
Q-values, and ``guarantee`` evaluates Theorem 3.1's bound for the plan.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd

from avi_orch.planning import ADP, first_argmax, frame_rows, long_format, region_max
from avi_orch.regions import Edges


@dataclass
class ADPBounds:
    """Options in (source, j) order, as ``ADP``; column K of the P bounds is "none"."""

    source: np.ndarray
    j: np.ndarray
    target: np.ndarray
    P_low: np.ndarray
    P_up: np.ndarray
    R_low: np.ndarray
    R_up: np.ndarray

    @property
    def n_states(self) -> int:
        return self.P_low.shape[1]

    @classmethod
    def empty(cls, edges: Edges) -> ADPBounds:
        a = ADP.empty(edges)
        return cls(a.source, a.j, a.target, a.P.copy(), a.P.copy(), a.R.copy(), a.R.copy())

    def to_frame(self, names: list[str]) -> pd.DataFrame:
        return long_format(self, names, self.P_up, {"p_low": self.P_low, "p_up": self.P_up, "r_low": self.R_low,
                                                    "r_up": self.R_up})

    @classmethod
    def from_frame(cls, df: pd.DataFrame, names: list[str], edges: Edges) -> ADPBounds:
        b = cls.empty(edges)
        for o, k, rec in frame_rows(b, names, df):
            b.P_low[o, k], b.P_up[o, k], b.R_low[o], b.R_up[o] = rec.p_low, rec.p_up, rec.r_low, rec.r_up
        return b


def bounds_from_samples(per_state_p: np.ndarray, per_state_r: np.ndarray) -> tuple[np.ndarray, ...]:
    """Elementwise min/max over start states: (n_states, K+1) and (n_states,) → P_low, P_up, R_low, R_up."""
    return per_state_p.min(0), per_state_p.max(0), per_state_r.min(), per_state_r.max()


def robust_q(bounds: ADPBounds, values: np.ndarray, lower: bool) -> np.ndarray:
    """Pessimistic (lower) or optimistic (upper) Q: each successor's probability bound is chosen by its value's sign."""
    if lower:
        p = np.where(values > 0, bounds.P_low, bounds.P_up)
        return bounds.R_low + (p * values).sum(1)
    p = np.where(values > 0, bounds.P_up, bounds.P_low)
    return bounds.R_up + (p * values).sum(1)


def robust_value_iteration(bounds: ADPBounds, sweeps: int = 500, v_min: float = -1.0,
                           tolerance: float = 1e-10) -> tuple[np.ndarray, np.ndarray, int]:
    """V_low and V_up by synchronous sweeps from 0 (facts §5.2); stops when both change by ≤ tolerance."""
    v_low = np.zeros(bounds.n_states)
    v_up = np.zeros(bounds.n_states)
    for sweep in range(1, sweeps + 1):
        new_low = region_max(bounds.source, robust_q(bounds, v_low, True), bounds.n_states, v_min)
        new_up = region_max(bounds.source, robust_q(bounds, v_up, False), bounds.n_states, v_min)
        change = max(np.abs(new_low - v_low).max(), np.abs(new_up - v_up).max())
        v_low, v_up = new_low, new_up
        if tolerance > 0 and change <= tolerance:
            return v_low, v_up, sweep
    return v_low, v_up, sweeps


def conservative_policy(bounds: ADPBounds, v_low: np.ndarray) -> np.ndarray:
    """π(q) = first option maximising the lower Q (facts §5.3).

    The reference always multiplied by P_low here (Q11); we use the same
    sign-dependent choice as inside value iteration, which is identical when
    values are ≥ 0 and correct when they are not.
    """
    return first_argmax(bounds.source, bounds.j, robust_q(bounds, v_low, True), bounds.n_states)


@dataclass
class Guarantee:
    """Theorem 3.1 for a set of ADP bounds."""

    eps_T: float
    eps_R: float
    n_regions: int
    gamma: float

    @property
    def s_eps_T(self) -> float:
        return self.n_regions * self.eps_T

    @property
    def assumption_holds(self) -> bool:
        """Assumption 3.2: |S̃|·ε_T < 1 − γ."""
        return self.s_eps_T < 1 - self.gamma

    @property
    def bound(self) -> float | None:
        """J(π_ρ̃) ≥ J(π_ρ*) − bound, when the assumption holds (else None: no guarantee)."""
        if not self.assumption_holds:
            return None
        g = self.gamma
        return ((1 - g) * self.eps_R + self.s_eps_T) / ((1 - g) * (1 - (g + self.s_eps_T)))


def guarantee(bounds: ADPBounds, gamma: float) -> Guarantee:
    """ε_T over real successor regions (the "none" sink excluded) and ε_R, as the paper defines them."""
    k = bounds.n_states - 1
    eps_t = float((bounds.P_up[:, :k] - bounds.P_low[:, :k]).max()) if len(bounds.source) else 0.0
    eps_r = float((bounds.R_up - bounds.R_low).max()) if len(bounds.source) else 0.0
    return Guarantee(eps_t, eps_r, k, gamma)


def gap_by_region(bounds: ADPBounds, v_low: np.ndarray, v_up: np.ndarray, names: list[str],
                  on_plan: set[int]) -> pd.DataFrame:
    """Per region: its value interval and its own worst ε_T and ε_R, largest gaps first."""
    k = len(names)
    rows = []
    for q in range(k):
        mask = bounds.source == q
        eps_t = float((bounds.P_up[mask, :k] - bounds.P_low[mask, :k]).max()) if mask.any() else 0.0
        eps_r = float((bounds.R_up[mask] - bounds.R_low[mask]).max()) if mask.any() else 0.0
        rows.append((names[q], float(v_low[q]), float(v_up[q]), float(v_up[q] - v_low[q]), eps_t, eps_r,
                     q in on_plan))
    df = pd.DataFrame(rows, columns=["region", "v_low", "v_up", "gap", "eps_T", "eps_R", "on_plan"])
    return df.sort_values(["gap", "eps_T"], ascending=False, kind="stable", ignore_index=True)
