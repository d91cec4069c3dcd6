"""``env.kind = "corridor"``: a row of ``env.rooms`` rooms joined by doors, one region per door.

The dynamics, rollouts and region rules are the rooms family's (this family only builds its layout),
which is the point of the example: a family is its parsing plus a ``Problem``; the rest of avi-orch
(jobs, store, planning, evaluation) comes as it is.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from avi_orch.config import ConfigError, build, setting
from avi_orch.families.base import EnvSection
from avi_orch.families.rooms import RoomsFamily


@dataclass(frozen=True)
class CorridorConfig:
    rooms: int = setting(4, "Rooms in the row (each 8×8, walls 2 thick, a door between neighbours).", ge=2, le=16)


class CorridorFamily(RoomsFamily):
    name = "corridor"
    default_learner = "cem"
    algorithms = ("a-avi", "r-avi", "flat")

    def parse(self, raw: dict[str, Any]) -> EnvSection:
        env = dict(raw.get("env", {}))
        if "layout" in env:
            raise ConfigError("env.layout: a corridor builds its own layout; give env.rooms = N instead")
        n = build(CorridorConfig, {"rooms": env.pop("rooms", 4)}, "env.").rooms
        doors = [[[0, i], [0, i + 1]] for i in range(n - 1)]
        layout = {"name": f"corridor-{n}", "rows": 1, "cols": n, "doors": doors, "final_room": [0, n - 1]}
        regions = {"kind": "doorways", "initial": _door(0), "goal": _door(n - 2), **raw.get("regions", {})}
        return super().parse({**raw, "env": {**env, "kind": "rooms", "layout": layout}, "regions": regions})


def _door(i: int) -> str:
    return f"door(0,{i})-(0,{i + 1})"
