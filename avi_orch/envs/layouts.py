"""Rooms layouts as plain data (facts §1.1-1.5).

A layout is a grid of rooms with doors between adjacent rooms and optional
obstacle boxes. Built-in layouts are dictionaries in the same shape a task file
uses under ``[env.layout]``, so a user can write a new one without code.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from typing import Any

from avi_orch.config import ConfigError, check_number, shown

Room = tuple[int, int]
Door = tuple[Room, Room]
Box = tuple[tuple[float, float], tuple[float, float]]


class LayoutError(ConfigError):
    """A layout description is invalid (a ``ConfigError``: one line that names the field)."""


# Caps so that no layout makes a parse or a rollout hang: a 64×64 grid already has 8,064 doors
# (doorway regions); obstacles are tested against every state of every step.
MAX_GRID_SIDE = 64
MAX_OBSTACLES = 256
MAX_LENGTH = 1e6  # room_size and wall: beyond this, positions lose the precision the move test needs
MAX_COORDINATE = 1e15  # room indices and obstacle corners; also keeps huge ints (> 2**63) out


@dataclass(frozen=True)
class Layout:
    """Grid of ``rows × cols`` rooms; ``doors`` in list order (first = start door, last = goal door)."""

    rows: int
    cols: int
    doors: tuple[Door, ...]
    room_size: float = 8.0
    wall: float = 2.0
    door_span: tuple[float, float] = (3.0, 5.0)
    obstacles: tuple[Box, ...] = ()
    final_room: Room | None = None  # room that links to the goal door in room-region graphs
    name: str = "custom"
    extra: dict[str, Any] = field(default_factory=dict, compare=False, hash=False)

    @property
    def partition(self) -> float:
        return self.room_size + self.wall

    @property
    def extent(self) -> tuple[float, float]:
        return (self.partition * self.rows, self.partition * self.cols)

    def door_rectangle(self, door: Door) -> Box:
        """The 2×2 square that exactly fills a door's opening (facts §1.2)."""
        (a, b), (c, d) = sorted(door)
        p, r = self.partition, self.room_size
        lo, hi = self.door_span
        if c == a + 1 and d == b:  # axis-0 door
            return ((p * a + r, p * a + p), (p * b + lo, p * b + hi))
        return ((p * a + lo, p * a + hi), (p * b + r, p * b + p))

    def to_dict(self) -> dict[str, Any]:
        return {
            "rows": self.rows,
            "cols": self.cols,
            "doors": [[list(r1), list(r2)] for r1, r2 in self.doors],
            "room_size": self.room_size,
            "wall": self.wall,
            "door_span": list(self.door_span),
            "obstacles": [[list(lo), list(hi)] for lo, hi in self.obstacles],
            "final_room": list(self.final_room) if self.final_room else None,
            "name": self.name,
        }

    @classmethod
    def from_dict(cls, spec: dict[str, Any]) -> Layout:
        """A layout from its ``[env.layout]`` table: every field's type and shape checked here, the rules
        that join fields in ``validate``; each problem is one ``LayoutError`` line naming the field."""
        if not isinstance(spec, dict):
            raise LayoutError(f"env.layout: a built-in layout name or an [env.layout] table (got {shown(spec)})")
        known = {"rows", "cols", "doors", "room_size", "wall", "door_span", "obstacles",
                 "final_room", "name", "base"}
        unknown = sorted(set(spec) - known)
        if unknown:
            key = unknown[0] if re.fullmatch(r"[\w-]+", unknown[0]) else shown(unknown[0])  # one line
            raise LayoutError(f"env.layout.{key}: unknown key; allowed keys here are {', '.join(sorted(known))}")
        if "base" in spec:  # start from a built-in layout and override some fields
            base = spec["base"]
            if not isinstance(base, str) or base not in BUILTIN_LAYOUTS:
                raise LayoutError(f"env.layout.base: the name of a built-in layout, one of "
                                  f"{', '.join(sorted(BUILTIN_LAYOUTS))} (got {shown(base)})")
            merged = builtin_layout(base).to_dict()
            merged.update({k: v for k, v in spec.items() if k != "base"})
            spec = merged
        for key in ("rows", "cols", "doors"):
            if key not in spec:
                raise LayoutError(f"env.layout.{key}: missing; give rows, cols and doors, "
                                  "or start from a built-in layout with base = \"nine-rooms\"")
        rows = _whole(spec["rows"], "env.layout.rows", 1, MAX_GRID_SIDE)
        cols = _whole(spec["cols"], "env.layout.cols", 1, MAX_GRID_SIDE)
        final = spec.get("final_room")  # None: to_dict's "no final room"
        name = spec.get("name", "custom")
        if name is None:
            name = "custom"
        if not isinstance(name, str) or not name.isprintable() or len(name) > 128:
            raise LayoutError(f"env.layout.name: a label of at most 128 printable characters (got {shown(name)})")
        layout = cls(
            rows=rows,
            cols=cols,
            doors=_doors(spec["doors"], rows, cols),
            room_size=_length(spec.get("room_size", 8.0), "env.layout.room_size"),
            wall=_length(spec.get("wall", 2.0), "env.layout.wall"),
            door_span=_door_span(spec.get("door_span", (3.0, 5.0))),
            obstacles=_obstacles(spec.get("obstacles", [])),
            final_room=None if final is None else _room(final, "env.layout.final_room"),
            name=name,
        )
        layout.validate()
        return layout

    def validate(self) -> None:
        """The rules that join fields (also for a ``Layout`` built in code): rooms inside the grid,
        doors between neighbours and listed once, the door opening inside a room's side."""
        if not (1 <= self.rows <= MAX_GRID_SIDE and 1 <= self.cols <= MAX_GRID_SIDE):
            raise LayoutError(f"env.layout.rows/cols: each must be from 1 to {MAX_GRID_SIDE} "
                              f"(got {self.rows}×{self.cols})")
        if not self.doors:
            raise LayoutError("env.layout.doors: at least one door (the start and goal doors) is needed")
        for key, value in (("room_size", self.room_size), ("wall", self.wall)):
            if not (math.isfinite(value) and 0 < value <= MAX_LENGTH):
                raise LayoutError(f"env.layout.{key}: must be > 0 and <= {MAX_LENGTH:g} (got {value!r})")
        lo, hi = self.door_span
        if not (0 <= lo < hi <= self.room_size):  # False for NaN too
            raise LayoutError(f"env.layout.door_span: two numbers [lo, hi] with 0 <= lo < hi <= room_size "
                              f"({self.room_size:g}) (got {[lo, hi]})")
        seen: set[frozenset[Room]] = set()
        for i, (r1, r2) in enumerate(self.doors):
            where = f"env.layout.doors[{i}]"
            for room in (r1, r2):
                if not self.inside(room):
                    raise LayoutError(f"{where}: room {room} is outside the {self.rows}×{self.cols} grid")
            if abs(r1[0] - r2[0]) + abs(r1[1] - r2[1]) != 1:
                raise LayoutError(f"{where}: rooms {r1} and {r2} are not adjacent; a door joins two "
                                  "neighbouring rooms")
            pair = frozenset((r1, r2))
            if pair in seen:
                raise LayoutError(f"{where}: door {r1}-{r2} is listed twice")
            seen.add(pair)
        for i, (lo_, hi_) in enumerate(self.obstacles):
            if any(h < low for low, h in zip(lo_, hi_, strict=True)):
                raise LayoutError(f"env.layout.obstacles[{i}]: low must be <= high on both axes "
                                  f"(got {[list(lo_), list(hi_)]})")
        if self.final_room is not None and not self.inside(self.final_room):
            raise LayoutError(f"env.layout.final_room: room {self.final_room} is outside the "
                              f"{self.rows}×{self.cols} grid")

    def inside(self, room: Room) -> bool:
        return 0 <= room[0] < self.rows and 0 <= room[1] < self.cols


def _fail(where: str, message: str) -> LayoutError:
    return LayoutError(f"{where}: {message}")


def _whole(value: Any, where: str, lo: int, hi: int) -> int:
    """A whole number in [lo, hi] (not a bool, not 3.0: the file should say what it means)."""
    if isinstance(value, bool) or not isinstance(value, int) or not lo <= value <= hi:
        raise _fail(where, f"must be a whole number from {lo} to {hi} (got {shown(value)})")
    return value


def _length(value: Any, where: str) -> float:
    try:
        return float(check_number(value, where, {"gt": 0, "le": MAX_LENGTH}, whole=False))
    except ConfigError as exc:
        raise LayoutError(str(exc)) from None


def _is_number(value: Any) -> bool:
    return (not isinstance(value, bool) and isinstance(value, (int, float))
            and math.isfinite(value) and abs(value) <= MAX_COORDINATE)


def _room(value: Any, where: str) -> Room:
    if not (isinstance(value, list | tuple) and len(value) == 2
            and all(isinstance(v, int) and not isinstance(v, bool) and abs(v) <= MAX_COORDINATE for v in value)):
        raise _fail(where, f"a room [row, col] of two whole numbers (got {shown(value)})")
    return (value[0], value[1])


def _doors(value: Any, rows: int, cols: int) -> tuple[Door, ...]:
    if not isinstance(value, list | tuple) or not value:
        raise _fail("env.layout.doors", f"a non-empty list of doors [[row, col], [row, col]] (got {shown(value)})")
    most = rows * (cols - 1) + cols * (rows - 1)  # pairs of neighbouring rooms
    if len(value) > most:
        raise _fail("env.layout.doors", f"{len(value)} doors, but a {rows}×{cols} grid has only {most} pairs "
                                        "of neighbouring rooms")
    doors = []
    for i, door in enumerate(value):
        where = f"env.layout.doors[{i}]"
        if not isinstance(door, list | tuple) or len(door) != 2:
            raise _fail(where, f"each door is [[row, col], [row, col]] (got {shown(door)})")
        try:
            doors.append((_room(door[0], where), _room(door[1], where)))
        except LayoutError:
            raise _fail(where, f"each door is [[row, col], [row, col]] of whole numbers (got {shown(door)})") from None
    return tuple(doors)


def _door_span(value: Any) -> tuple[float, float]:
    if not (isinstance(value, list | tuple) and len(value) == 2 and all(_is_number(v) for v in value)):
        raise _fail("env.layout.door_span", f"two numbers [lo, hi] with 0 <= lo < hi <= room_size "
                                            f"(got {shown(value)})")
    return (float(value[0]), float(value[1]))


def _obstacles(value: Any) -> tuple[Box, ...]:
    if not isinstance(value, list | tuple):
        raise _fail("env.layout.obstacles", f"a list of boxes [[low0, low1], [high0, high1]] (got {shown(value)})")
    if len(value) > MAX_OBSTACLES:
        raise _fail("env.layout.obstacles", f"at most {MAX_OBSTACLES} boxes (got {len(value)})")
    boxes = []
    for i, box in enumerate(value):
        if not (isinstance(box, list | tuple) and len(box) == 2
                and all(isinstance(c, list | tuple) and len(c) == 2 and all(_is_number(v) for v in c) for c in box)):
            raise _fail(f"env.layout.obstacles[{i}]", f"a box [[low0, low1], [high0, high1]] of finite numbers "
                                                      f"(got {shown(box)})")
        (l0, l1), (h0, h1) = box
        boxes.append(((float(l0), float(l1)), (float(h0), float(h1))))
    return tuple(boxes)


def _grid_doors(n: int, skip: set[frozenset[Room]], last: Door) -> list[list[list[int]]]:
    """The code's generation loop for the 4×4 grids (facts §1.1, env 3/4)."""
    doors: list[list[list[int]]] = []
    for a in range(n):
        for b in range(n):
            for r2 in ((a + 1, b), (a, b + 1)):
                if r2[0] < n and r2[1] < n and frozenset(((a, b), r2)) not in skip:
                    doors.append([[a, b], list(r2)])
    doors.append([list(last[0]), list(last[1])])
    return doors


_NINE_DOORS = [
    [[0, 0], [0, 1]], [[0, 0], [1, 0]], [[0, 1], [0, 2]], [[1, 0], [1, 1]], [[1, 0], [2, 0]],
    [[1, 1], [1, 2]], [[2, 0], [2, 1]], [[2, 1], [2, 2]], [[2, 2], [1, 2]],
]
_SIXTEEN_SKIP = {frozenset(p) for p in (
    ((2, 3), (3, 3)), ((0, 1), (1, 1)), ((0, 2), (1, 2)), ((1, 3), (2, 3)), ((1, 1), (2, 1)), ((2, 2), (3, 2)),
)}

BUILTIN_LAYOUTS: dict[str, dict[str, Any]] = {
    "nine-rooms": {"name": "nine-rooms", "rows": 3, "cols": 3, "doors": _NINE_DOORS, "final_room": [1, 2]},
    "nine-rooms-obstacle": {
        "name": "nine-rooms-obstacle", "rows": 3, "cols": 3, "doors": _NINE_DOORS, "final_room": [1, 2],
        "obstacles": [[[12.0, 12.0], [16.0, 16.0]]],
    },
    "sixteen-rooms": {
        "name": "sixteen-rooms", "rows": 4, "cols": 4, "final_room": [2, 3],
        "doors": _grid_doors(4, _SIXTEEN_SKIP, ((2, 3), (3, 3))),
    },
    "four-rooms": {  # the code's 2×2 toy grid (env 1), used by the tests
        "name": "four-rooms", "rows": 2, "cols": 2, "final_room": [1, 0],
        "doors": [[[0, 0], [0, 1]], [[0, 0], [1, 0]], [[1, 0], [1, 1]]],
    },
}


def builtin_layout(name: str) -> Layout:
    if not isinstance(name, str) or name not in BUILTIN_LAYOUTS:
        raise LayoutError(f"env.layout: unknown built-in layout {shown(name)}; choose one of "
                          f"{sorted(BUILTIN_LAYOUTS)} or give an inline [env.layout] table")
    return Layout.from_dict(BUILTIN_LAYOUTS[name])
