"""Subgoal regions (abstract states) and the abstract graph's edges (facts §2), for every family.

A region is a closed box over chosen state dimensions. ``RegionSet`` maps concrete states to
region indices in one vectorised call and samples start states. The rooms' own region choices
(doorways, room centres, full rooms, random squares) are built in ``avi_orch.families.rooms_regions``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

NONE = -1  # "no region": timeouts outside regions and crashes (an explicit sink, Q10)


class RegionError(ValueError):
    """A region or edge description is invalid."""


@dataclass(frozen=True)
class Region:
    name: str
    low: tuple[float, ...]
    high: tuple[float, ...]
    dims: tuple[int, ...] = (0, 1)

    @property
    def centre(self) -> np.ndarray:
        return (np.array(self.low) + np.array(self.high)) / 2

    def to_dict(self) -> dict[str, Any]:
        return {"name": self.name, "low": list(self.low), "high": list(self.high), "dims": list(self.dims)}


class RegionSet:
    """Regions in index order; ``initial`` and ``goal`` are indices.

    Membership is a closed-box test. When boxes touch (full rooms touch the
    doors, Q20) a point belongs to the first match in priority order: the
    initial region, the goal region, then list order, as the reference's maps do.
    """

    def __init__(self, regions: Sequence[Region], initial: int = 0, goal: int | None = None,
                 centre_side: float = 1.0) -> None:
        self.regions = list(regions)
        self.names = [r.name for r in self.regions]
        if len(set(self.names)) != len(self.names):
            dup = next(n for n in self.names if self.names.count(n) > 1)
            raise RegionError(f"regions: name {dup!r} is used twice; region names must be unique")
        self.initial = initial
        self.goal = len(self.regions) - 1 if goal is None else goal
        self.centre_side = centre_side
        self.dims = sorted({d for r in self.regions for d in r.dims})
        k, n = len(self.regions), len(self.dims)
        self.low = np.full((k, n), -np.inf)
        self.high = np.full((k, n), np.inf)
        for i, r in enumerate(self.regions):
            for d, lo, hi in zip(r.dims, r.low, r.high, strict=True):
                self.low[i, self.dims.index(d)] = lo
                self.high[i, self.dims.index(d)] = hi
        rest = [i for i in range(k) if i not in (self.initial, self.goal)]
        first = [self.initial, self.goal] if self.initial != self.goal else [self.initial]
        self.priority = np.array([*first, *rest])
        self._low_p, self._high_p = self.low[self.priority], self.high[self.priority]
        self.centres = [r.centre for r in self.regions]  # computed once: the rollouts' hot path reads them

    def __len__(self) -> int:
        return len(self.regions)

    def index(self, name: str) -> int:
        try:
            return self.names.index(name)
        except ValueError:
            raise RegionError(f"no region named {name!r}; regions are {self.names}") from None

    @classmethod
    def from_list(cls, items: Sequence[dict[str, Any] | Region], **kw: Any) -> RegionSet:
        return cls([r if isinstance(r, Region) else Region(r["name"], tuple(r["low"]), tuple(r["high"]),
                                                           tuple(r.get("dims", (0, 1)))) for r in items], **kw)

    def to_list(self) -> list[dict[str, Any]]:
        return [r.to_dict() for r in self.regions]

    def contains(self, states: np.ndarray) -> np.ndarray:
        """(B, K) closed-box membership of every state in every region (list order)."""
        x = states[:, self.dims][:, None, :]
        return ((x >= self.low) & (x <= self.high)).all(-1)

    def locate(self, states: np.ndarray) -> np.ndarray:
        """Region index of each state, or NONE (-1)."""
        x = states[:, self.dims][:, None, :]
        inside = ((x >= self._low_p) & (x <= self._high_p)).all(-1)
        first = inside.argmax(1)
        return np.where(inside.any(1), self.priority[first], NONE)

    def sample_centre(self, region: int, n: int, rng: np.random.Generator) -> np.ndarray:
        """Uniform in the square of side ``centre_side`` at the region centre (facts §1.10)."""
        c = self.centres[region]
        return c + rng.uniform(-self.centre_side / 2, self.centre_side / 2, size=(n, len(c)))

    def sample_uniform(self, region: int, n: int, rng: np.random.Generator) -> np.ndarray:
        r = self.regions[region]
        return rng.uniform(np.array(r.low), np.array(r.high), size=(n, len(r.low)))

    def sample(self, region: int, n: int, rng: np.random.Generator, mode: str = "centre") -> np.ndarray:
        if mode == "uniform" and region != self.initial:  # the initial region always uses its centre (§4.7)
            return self.sample_uniform(region, n, rng)
        return self.sample_centre(region, n, rng)

    def first_flat(self) -> tuple[int, int] | None:
        """(region, dimension) of the first region with no extent (high <= low) on a dimension, or None.
        Such a box has no interior: a point or a line the agent steps over, so its options never succeed."""
        for i, r in enumerate(self.regions):
            for d, (lo, hi) in enumerate(zip(r.low, r.high, strict=True)):
                if not hi > lo:
                    return i, d
        return None

    def interiors_overlap(self) -> tuple[str, str] | None:
        """The first pair of regions whose interiors intersect (touching borders is allowed)."""
        for i in range(len(self)):
            for j in range(i + 1, len(self)):
                if np.all(np.maximum(self.low[i], self.low[j]) < np.minimum(self.high[i], self.high[j])):
                    return self.names[i], self.names[j]
        return None


# ----------------------------------------------------------------------------- edges

Edges = list[list[int]]  # edges[q] = target regions of q's options, in option order


def nearest_edges(regions: RegionSet, k: int) -> Edges:
    """Each non-goal region links to its k nearest other regions by centre distance (facts §2.3).

    The initial region is never a target. Fix of Q8: the initial region keeps
    its true nearest neighbour (the code dropped it).
    """
    centres = np.array([r.centre for r in regions.regions])
    edges: Edges = []
    for i in range(len(regions)):
        if i == regions.goal:
            edges.append([])
            continue
        candidates = [j for j in range(len(regions)) if j not in (i, regions.initial)]
        dist = np.linalg.norm(centres[candidates] - centres[i], axis=1)
        edges.append([candidates[j] for j in np.argsort(dist, kind="stable")[:k]])
    return edges


def reachable(edges: Edges, start: int) -> set[int]:
    seen, stack = {start}, [start]
    while stack:
        for t in edges[stack.pop()]:
            if t not in seen:
                seen.add(t)
                stack.append(t)
    return seen
