"""The rooms family's region and graph builders (facts §2): doorways, room centres, full rooms,
random squares in free space, and the graphs derived from the room graph."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from avi_orch.envs.layouts import Layout
from avi_orch.regions import Edges, Region, RegionError, RegionSet

if TYPE_CHECKING:
    from avi_orch.envs.rooms import RoomsGeometry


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
    ``free_space`` a square is redrawn unless it lies entirely in free space
    (inside the rooms and doors, clear of every obstacle).
    Squares may not touch the doors or each other.
    """
    from avi_orch.envs.rooms import RoomsGeometry

    geometry = RoomsGeometry(layout)
    rng = np.random.default_rng(seed)
    start = _box(layout.door_rectangle(layout.doors[0]))
    goal = _box(layout.door_rectangle(layout.doors[-1]))
    # every placed box as rows of two arrays: one vectorised touch test per draw, not a Python loop
    # over the boxes (n may be 1,000 and a draw is retried up to 100,000 times)
    lows = np.empty((n + 2, 2))
    highs = np.empty((n + 2, 2))
    lows[:2], highs[:2] = (start[0], goal[0]), (start[1], goal[1])
    placed = 2
    extent = np.array(layout.extent)
    grid = np.stack(np.meshgrid(np.linspace(0, size, 9), np.linspace(0, size, 9)), -1).reshape(-1, 2)
    squares: list[Region] = []
    for _ in range(100_000):
        if len(squares) == n:
            break
        centre = rng.uniform(size / 2, extent - size / 2)
        low, high = centre - size / 2, centre + size / 2
        if np.all(np.maximum(low, lows[:placed]) <= np.minimum(high, highs[:placed]), axis=1).any():
            continue
        if free_space and not _free(geometry, low + grid).all():
            continue
        lows[placed], highs[placed] = low, high
        placed += 1
        squares.append(Region(f"random{len(squares) + 1}", tuple(low.tolist()), tuple(high.tolist())))
    else:
        raise RegionError(f"regions.n: could not place {n} random squares of size {size:g}; use fewer or smaller")
    regions = [Region(door_name(layout.doors[0]), *start), *squares,
               Region(door_name(layout.doors[-1]), *goal)]
    return RegionSet(regions, initial=0, goal=len(regions) - 1)


def _free(geometry: RoomsGeometry, points: np.ndarray) -> np.ndarray:
    """Whether each point is free space: legal (a room or a door) and in no (closed) obstacle box, as
    ``RoomsGeometry.in_obstacle``; one obstacle at a time, which keeps 8,064 doorway regions × 81 points ×
    256 obstacles within a second and without a (points × obstacles) temporary."""
    free = geometry.legal(points)
    x, y = points[:, 0], points[:, 1]  # columns: a reduction over an axis of length 2 is slow
    for (lo0, lo1), (hi0, hi1) in geometry.obstacles:
        free &= ~((x >= lo0) & (x <= hi0) & (y >= lo1) & (y <= hi1))
    return free


def regions_without_free_state(layout: Layout, regions: RegionSet, side: int = 9) -> list[int]:
    """Indices of the regions with no free state on a ``side × side`` grid of points over their box (as
    ``random_regions`` tests its squares): a region in a wall, outside the layout or under an obstacle
    can never be entered, so a run on it would train for all its rounds and report success 0."""
    from avi_orch.envs.rooms import RoomsGeometry

    geometry = RoomsGeometry(layout)
    t = np.linspace(0.0, 1.0, side)
    unit = np.stack(np.meshgrid(t, t), -1).reshape(-1, 2)  # (side², 2) in [0, 1]²
    low, high = regions.low[:, :2], regions.high[:, :2]  # rooms regions are boxes over dims (0, 1)
    points = low[:, None, :] + (high - low)[:, None, :] * unit[None]  # (K, side², 2)
    free = _free(geometry, points.reshape(-1, 2)).reshape(points.shape[:2]).any(1)
    return [int(i) for i in np.flatnonzero(~free)]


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
