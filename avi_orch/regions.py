"""Subgoal regions (abstract states) and the abstract graph's edges (facts §2).

A region is a closed box over chosen state dimensions. ``RegionSet`` maps
concrete states to region indices in one vectorised call and samples start
states. Builders produce the paper's region choices from a rooms layout:
doorways, room centres, full rooms and random squares.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from avi_orch.envs.layouts import Layout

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
        c = self.regions[region].centre
        return c + rng.uniform(-self.centre_side / 2, self.centre_side / 2, size=(n, len(c)))

    def sample_uniform(self, region: int, n: int, rng: np.random.Generator) -> np.ndarray:
        r = self.regions[region]
        return rng.uniform(np.array(r.low), np.array(r.high), size=(n, len(r.low)))

    def sample(self, region: int, n: int, rng: np.random.Generator, mode: str = "centre") -> np.ndarray:
        if mode == "uniform" and region != self.initial:  # the initial region always uses its centre (§4.7)
            return self.sample_uniform(region, n, rng)
        return self.sample_centre(region, n, rng)

    def interiors_overlap(self) -> tuple[str, str] | None:
        """The first pair of regions whose interiors intersect (touching borders is allowed)."""
        for i in range(len(self)):
            for j in range(i + 1, len(self)):
                if np.all(np.maximum(self.low[i], self.low[j]) < np.minimum(self.high[i], self.high[j])):
                    return self.names[i], self.names[j]
        return None


# ----------------------------------------------------------------------------- builders

def door_name(door: tuple[tuple[int, int], tuple[int, int]]) -> str:
    (a, b), (c, d) = door
    return f"door({a},{b})-({c},{d})"


def room_name(room: tuple[int, int], kind: str) -> str:
    return f"{kind}({room[0]},{room[1]})"


def _box(rect: tuple[tuple[float, float], tuple[float, float]]) -> tuple[tuple[float, ...], tuple[float, ...]]:
    (l0, h0), (l1, h1) = rect
    return (l0, l1), (h0, h1)


def doorway_regions(layout: Layout) -> RegionSet:
    """One region per open door, in door-list order (facts §2.1)."""
    regions = [Region(door_name(d), *_box(layout.door_rectangle(d))) for d in layout.doors]
    return RegionSet(regions, initial=0, goal=len(regions) - 1)


def room_regions(layout: Layout, kind: str) -> RegionSet:
    """Start door, one region per room (``full-rooms`` or ``room-centers``), goal door (facts §2.2)."""
    p, r = layout.partition, layout.room_size
    lo, hi = layout.door_span
    regions = [Region(door_name(layout.doors[0]), *_box(layout.door_rectangle(layout.doors[0])))]
    for a in range(layout.rows):
        for b in range(layout.cols):
            if kind == "full-rooms":
                box = ((p * a, p * a + r), (p * b, p * b + r))
            else:  # same size and shape as the doorways
                box = ((p * a + lo, p * a + hi), (p * b + lo, p * b + hi))
            regions.append(Region(room_name((a, b), "room" if kind == "full-rooms" else "centre"), *_box(box)))
    regions.append(Region(door_name(layout.doors[-1]), *_box(layout.door_rectangle(layout.doors[-1]))))
    return RegionSet(regions, initial=0, goal=len(regions) - 1)


def random_regions(layout: Layout, n: int, size: float, seed: int, free_space: bool = True) -> RegionSet:
    """Start door + ``n`` random squares + goal door (facts §2.3), with the Q8 quirks fixed.

    The square's centre (not its corner) is uniform over the grid, and with
    ``free_space`` a square is redrawn unless it lies entirely in free space.
    Squares may not touch the doors or each other.
    """
    from avi_orch.envs.rooms import RoomsGeometry

    geometry = RoomsGeometry(layout)
    rng = np.random.default_rng(seed)
    start = _box(layout.door_rectangle(layout.doors[0]))
    goal = _box(layout.door_rectangle(layout.doors[-1]))
    boxes: list[tuple[np.ndarray, np.ndarray]] = [(np.array(start[0]), np.array(start[1])),
                                                  (np.array(goal[0]), np.array(goal[1]))]
    extent = np.array(layout.extent)
    grid = np.stack(np.meshgrid(np.linspace(0, size, 9), np.linspace(0, size, 9)), -1).reshape(-1, 2)
    squares: list[Region] = []
    for _ in range(100_000):
        if len(squares) == n:
            break
        centre = rng.uniform(size / 2, extent - size / 2)
        low, high = centre - size / 2, centre + size / 2
        if any(np.all(np.maximum(low, bl) <= np.minimum(high, bh)) for bl, bh in boxes):
            continue
        if free_space and not geometry.legal(low + grid).all():
            continue
        boxes.append((low, high))
        squares.append(Region(f"random{len(squares) + 1}", tuple(low.tolist()), tuple(high.tolist())))
    else:
        raise RegionError(f"regions.n: could not place {n} random squares of size {size}; use fewer or smaller")
    regions = [Region(door_name(layout.doors[0]), *start), *squares,
               Region(door_name(layout.doors[-1]), *goal)]
    return RegionSet(regions, initial=0, goal=len(regions) - 1)


# ----------------------------------------------------------------------------- edges

Edges = list[list[int]]  # edges[q] = target regions of q's options, in option order


def doorway_edges(layout: Layout, regions: RegionSet) -> Edges:
    """Line graph of the room graph (facts §2.1): each door links to every other door of both its rooms."""
    neighbours: dict[tuple[int, int], list[tuple[int, int]]] = {}
    for r1, r2 in layout.doors:
        neighbours.setdefault(r1, []).append(r2)
        neighbours.setdefault(r2, []).append(r1)
    index = {frozenset(d): i for i, d in enumerate(layout.doors)}
    edges: Edges = []
    for r1, r2 in layout.doors:
        out = [index[frozenset((r1, r))] for r in neighbours[r1] if r != r2]
        out += [index[frozenset((r2, r))] for r in neighbours[r2] if r != r1]
        edges.append(out)
    edges[regions.goal] = []
    return edges


def room_edges(layout: Layout, regions: RegionSet) -> Edges:
    """Room graph (facts §2.2), without the room links through the start and goal doors (Q9, as the code)."""
    cols = layout.cols
    start_door, goal_door = layout.doors[0], layout.doors[-1]
    final_room = layout.final_room or goal_door[0]
    edges: Edges = [[] for _ in regions.regions]
    edges[0] = [start_door[0][0] * cols + start_door[0][1] + 1]
    skip = {frozenset(start_door), frozenset(goal_door)}
    neighbours: dict[tuple[int, int], list[tuple[int, int]]] = {}
    for r1, r2 in layout.doors:
        if frozenset((r1, r2)) in skip:
            continue
        neighbours.setdefault(r1, []).append(r2)
        neighbours.setdefault(r2, []).append(r1)
    for a in range(layout.rows):
        for b in range(cols):
            edges[a * cols + b + 1] = [c * cols + d + 1 for c, d in neighbours.get((a, b), [])]
    edges[final_room[0] * cols + final_room[1] + 1].append(len(regions) - 1)
    return edges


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
