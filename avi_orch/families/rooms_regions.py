"""The rooms family's region and graph builders (facts §2): doorways, room centres, full rooms,
random squares in free space, and the graphs derived from the room graph."""

from __future__ import annotations

import numpy as np

from avi_orch.envs.layouts import Layout
from avi_orch.regions import Edges, Region, RegionError, RegionSet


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
