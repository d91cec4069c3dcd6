"""``env.kind = "corridor"``: a point mass in a straight corridor, one region per gate along it.

The corridor is ``[0, length] × [0, width]``; an action (dx, dy) in [-1, 1]² moves the mass by it,
and a move that leaves the corridor collides. ``gates`` regions (squares of side ``width``) sit
evenly along it, the first the initial region, the last the goal; the options join neighbours.

This is the whole plug-in contract of a family: its task tables, its regions and graph, and a
batched simulator (``sim_reset / sim_observe / sim_position / sim_step``; ``PositionState`` gives
the first three when the state is the position). The options' rollouts,
the final-task rollouts and the edge MDP come from ``avi_orch.families.rollouts``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from avi_orch.config import ConfigError, build, check_keys, setting
from avi_orch.families.base import EnvSection, Family, PositionState, Problem, Spaces
from avi_orch.regions import Region, RegionSet

if TYPE_CHECKING:
    from avi_orch.task import Task


@dataclass(frozen=True)
class CorridorConfig:
    kind: str = setting("corridor", '`"corridor"`.')
    length: float = setting(24.0, "Length of the corridor.", gt=0, le=1000)
    width: float = setting(2.0, "Width of the corridor (and side of each gate).", gt=0, le=100)
    gates: int = setting(4, "Regions along the corridor, evenly spaced, first to last.", ge=2, le=100)
    horizon: int = setting(200, "Final-task step limit (`horizon + 1` steps).", gt=0, le=100_000)
    option_horizon: int = setting(40, "Option step limit (`option_horizon + 1` steps).", gt=0, le=100_000)
    gamma: float = setting(0.99, "The ADP's discount.", gt=0, lt=1)


class CorridorProblem(PositionState, Problem):  # the state is the position, and what a policy sees
    action_scale = np.ones(2)
    step_all_rows = True  # a move is cheaper than gathering the live rows

    def __init__(self, spec: dict[str, Any]) -> None:
        super().__init__(spec)
        self.extent = np.array([spec["length"], spec["width"]])

    def initial_starts(self, region: int, n: int, rng: np.random.Generator) -> np.ndarray:
        return self.regions.sample_centre(region, n, rng)

    def sim_step(self, state: np.ndarray, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        moved = state + np.clip(actions, -1.0, 1.0)
        return moved, ((moved < 0) | (moved > self.extent)).any(axis=1)


class CorridorFamily(Family):
    name = "corridor"
    default_learner = "cem"
    algorithms = ("a-avi", "flat")
    map_module = "avi_corridor.corridor_map"

    def parse(self, raw: dict[str, Any]) -> EnvSection:
        env = build(CorridorConfig, raw.get("env", {}), "env.")
        check_keys(raw.get("regions", {}), "regions.", set())
        check_keys(raw.get("edges", {}), "edges.", set())
        if env.length < env.gates * env.width:
            raise ConfigError(f"env.length: {env.gates} gates of side {env.width} need a corridor of length at least "
                              f"{env.gates * env.width:g}; make it longer or give fewer gates (got {env.length:g})")
        w, step = env.width, (env.length - env.width) / (env.gates - 1)
        regions = RegionSet([Region(f"gate{i}", (i * step, 0.0), (i * step + w, w)) for i in range(env.gates)],
                            initial=0, goal=env.gates - 1)
        edges = [[i + 1] for i in range(env.gates - 1)] + [[]]
        return EnvSection(env, regions, edges, env.horizon, env.option_horizon, env.gamma)

    def spaces(self, section: EnvSection) -> Spaces:
        return Spaces(2, 2, 2, 2, section.option_horizon, section.horizon)

    def problem_spec(self, task: Task) -> dict[str, Any]:
        return {"length": task.env.length, "width": task.env.width, "regions": task.regions.to_list(),
                "initial": task.initial, "goal": task.goal, "edges": task.edges, "gamma": task.gamma,
                "horizon": task.horizon, "option_horizon": task.option_horizon}

    def problem(self, spec: dict[str, Any]) -> CorridorProblem:
        return CorridorProblem(spec)
