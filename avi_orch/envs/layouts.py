"""Rooms layouts as plain data (facts §1.1-1.5).

A layout is a grid of rooms with doors between adjacent rooms and optional
obstacle boxes. Built-in layouts are dictionaries in the same shape a task file
uses under ``[env.layout]``, so a user can write a new one without code.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

Room = tuple[int, int]
Door = tuple[Room, Room]
Box = tuple[tuple[float, float], tuple[float, float]]


class LayoutError(ValueError):
    """A layout description is invalid."""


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
        known = {"rows", "cols", "doors", "room_size", "wall", "door_span", "obstacles",
                 "final_room", "name", "base"}
        unknown = set(spec) - known
        if unknown:
            raise LayoutError(f"env.layout: unknown key {sorted(unknown)[0]!r}; known keys are {sorted(known)}")
        if "base" in spec:  # start from a built-in layout and override some fields
            base = builtin_layout(spec["base"]).to_dict()
            base.update({k: v for k, v in spec.items() if k != "base"})
            spec = base
        try:
            rows, cols = int(spec["rows"]), int(spec["cols"])
            doors = tuple((tuple(map(int, r1)), tuple(map(int, r2))) for r1, r2 in spec["doors"])
        except KeyError as exc:
            raise LayoutError(f"env.layout.{exc.args[0]}: missing; give the grid size and the door list") from None
        except (TypeError, ValueError):
            raise LayoutError("env.layout.doors: each door must be [[row, col], [row, col]]") from None
        obstacles = tuple(
            (tuple(map(float, lo)), tuple(map(float, hi))) for lo, hi in spec.get("obstacles", []) or []
        )
        final = spec.get("final_room")
        layout = cls(
            rows=rows,
            cols=cols,
            doors=doors,  # type: ignore[arg-type]
            room_size=float(spec.get("room_size", 8.0)),
            wall=float(spec.get("wall", 2.0)),
            door_span=tuple(map(float, spec.get("door_span", (3.0, 5.0)))),  # type: ignore[arg-type]
            obstacles=obstacles,  # type: ignore[arg-type]
            final_room=tuple(final) if final else None,  # type: ignore[arg-type]
            name=str(spec.get("name", "custom")),
        )
        layout.validate()
        return layout

    def validate(self) -> None:
        if self.rows < 1 or self.cols < 1:
            raise LayoutError("env.layout.rows/cols: must be at least 1")
        if not self.doors:
            raise LayoutError("env.layout.doors: at least one door (the start and goal doors) is needed")
        lo, hi = self.door_span
        if not (0 <= lo < hi <= self.room_size):
            raise LayoutError("env.layout.door_span: need 0 <= lo < hi <= room_size")
        seen: set[frozenset[Room]] = set()
        for r1, r2 in self.doors:
            for a, b in (r1, r2):
                if not (0 <= a < self.rows and 0 <= b < self.cols):
                    raise LayoutError(f"env.layout.doors: room {(a, b)} is outside the {self.rows}×{self.cols} grid")
            if abs(r1[0] - r2[0]) + abs(r1[1] - r2[1]) != 1:
                raise LayoutError(f"env.layout.doors: rooms {r1} and {r2} are not adjacent")
            pair = frozenset((r1, r2))
            if pair in seen:
                raise LayoutError(f"env.layout.doors: door {r1}-{r2} is listed twice")
            seen.add(pair)
        for lo_, hi_ in self.obstacles:
            if any(h < low for low, h in zip(lo_, hi_, strict=True)):
                raise LayoutError("env.layout.obstacles: each box is [[low0, low1], [high0, high1]] with low <= high")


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
    try:
        spec = BUILTIN_LAYOUTS[name]
    except KeyError:
        raise LayoutError(f"env.layout: unknown built-in layout {name!r}; choose one of {sorted(BUILTIN_LAYOUTS)} "
                          "or give an inline [env.layout] table") from None
    return Layout.from_dict(spec)
