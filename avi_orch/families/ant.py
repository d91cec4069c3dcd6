"""The ant family (facts §6): AntMaze, AntPush and AntFall in MuJoCo, regions over the torso xy.

Task tables: ``[env]`` (``maze``, horizons, ``gamma``), ``[regions] kind = "maze"`` (the maze's own
rectangles) and ``[edges]`` (the maze's graph, or an explicit list). A policy observes qpos[:15(+2)],
qvel[:14(+2)] and 0.001·t (30 or 34 numbers); a distribution D stores full observations, and a start
state taken from D overwrites the ant's qpos and qvel. Only the live episodes of a batch are
simulated (a MuJoCo step costs far more than the gather).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from avi_orch.config import ConfigError, build, check_keys, setting, shown
from avi_orch.envs.ant import ANT_EDGES, MAZES, AntBatch, ant_regions, observation_dim, sample_start
from avi_orch.families.base import (
    Actor,
    EdgeMDP,
    EnvSection,
    Family,
    OptionRollouts,
    Problem,
    Spaces,
    TaskRollouts,
)
from avi_orch.families.rooms import MAX_HORIZON, explicit_edges
from avi_orch.regions import NONE

if TYPE_CHECKING:
    from avi_orch.task import Task

ACTION_BOUND = 30.0
HIRO_SUBGOAL_RANGE = np.array([0.5, 1, 1, 1, 1, 0.5, 0.3, 0.5, 0.3, 0.5, 0.3, 0.5, 0.3])  # z, quaternion, joints


@dataclass(frozen=True)
class AntEnvConfig:
    kind: str = setting("ant", "`\"ant\"`.")
    maze: str = setting("AntMaze", "The maze (§6.2-6.4).", choices=tuple(MAZES))
    # le: a rollout is one uninterruptible loop of horizon + 1 MuJoCo steps
    horizon: int = setting(500, "Final-task step limit: at most `horizon + 1` steps from region 0's sampler.", gt=0,
                           le=MAX_HORIZON)
    option_horizon: int = setting(100, "Option step limit when training and estimating (`+ 1` steps).", gt=0,
                                  le=MAX_HORIZON)
    gamma: float = setting(0.99, "The ADP's discount (TD3's own is `learner.gamma`).", gt=0, lt=1)


class AntProblem(Problem):
    """A maze, its regions over the torso xy and its graph."""

    action_scale = np.full(8, ACTION_BOUND)

    def __init__(self, spec: dict[str, Any]) -> None:
        super().__init__(spec)
        self.maze: str = spec["maze"]
        self.batch = AntBatch(self.maze)
        self.obs_dim = self.state_dim = self.batch.obs_dim

    def initial_starts(self, region: int, n: int, rng: np.random.Generator) -> np.ndarray:
        """The region's own sampler (facts §6.2-6.4, Q18); it has no ``start_sampling`` modes."""
        return np.stack([sample_start(self.maze, region, rng) for _ in range(n)])

    def option_rollouts(self, source: int, target: int, actor: Actor, starts: np.ndarray,
                        rng: np.random.Generator, keep_visited: bool = False,
                        include_final: bool = False) -> OptionRollouts:
        """An episode ends on entering any region other than ``source`` or after ``option_horizon + 1``
        steps (facts §6.1)."""
        batch, regions = self.batch, self.regions
        centre = regions.centres[target]
        state = batch.reset(starts, rng)
        b = len(state)
        alive = np.ones(b, dtype=bool)
        steps = np.zeros(b, dtype=np.int64)
        closest = np.full(b, -np.inf)
        visited = []
        region = regions.locate(batch.xy(state))
        for t in range(1, self.option_horizon + 2):
            live = np.flatnonzero(alive)
            obs = batch.obs(state[live], t - 1)
            closest[live] = np.maximum(closest[live], -np.linalg.norm(obs[:, :2] - centre, axis=1))
            if keep_visited:
                visited.append(obs)
            state[live] = batch.step(state[live], actor(obs, live))
            steps[live] = t
            region[live] = regions.locate(batch.xy(state[live]))
            alive[live] = (region[live] == source) | (region[live] == NONE)
            if not alive.any():
                break
        obs = batch.obs(state, steps)
        if include_final:
            np.maximum(closest, -np.linalg.norm(obs[:, :2] - centre, axis=1), out=closest)
        return OptionRollouts(obs, steps, region, np.zeros(b, dtype=bool), closest,
                              np.concatenate(visited) if keep_visited else np.empty((0, obs.shape[1])))

    def task_rollouts(self, actors: list[Actor], choice: np.ndarray, starts: np.ndarray,
                      rng: np.random.Generator, record: bool = False) -> TaskRollouts:
        """As for the rooms (facts §4.5): the agent switches to the chosen option inside a region and
        keeps its current option in between; success = entering the goal within ``horizon + 1`` steps."""
        batch, regions = self.batch, self.regions
        state = batch.reset(starts, rng)
        b = len(state)
        current = np.full(b, -1)
        alive = np.ones(b, dtype=bool)
        reached = np.zeros(b, dtype=bool)
        steps = np.zeros(b, dtype=np.int64)
        path = [batch.xy(state).copy()] if record else None
        region = regions.locate(batch.xy(state))
        for t in range(1, self.horizon + 2):
            chosen = np.where(region >= 0, choice[np.maximum(region, 0)], -1)
            current = np.where(chosen >= 0, chosen, current)
            live = np.flatnonzero(alive & (current >= 0))
            actions = self.act_each(actors, current[live], batch.obs(state[live], t - 1))
            state[live] = batch.step(state[live], actions)
            steps[alive] = t
            new_region = regions.locate(batch.xy(state))
            reached |= alive & (new_region == regions.goal) & (region != regions.goal)
            alive &= ~reached
            region = new_region
            if path is not None:
                path.append(batch.xy(state).copy())
            if not alive.any():
                break
        return TaskRollouts(reached, steps, np.zeros(b, dtype=bool), np.stack(path) if path is not None else None)

    # the state is the physics (``AntBatch``); the ant never collides
    def sim_reset(self, starts: np.ndarray, rng: np.random.Generator | None) -> np.ndarray:
        return self.batch.reset(starts, rng)

    def sim_observe(self, state: np.ndarray, t: np.ndarray | int) -> np.ndarray:
        return self.batch.obs(state, t)

    def sim_position(self, state: np.ndarray) -> np.ndarray:
        return self.batch.xy(state)

    def sim_step(self, state: np.ndarray, actions: np.ndarray,
                 reject_blocked: bool = False) -> tuple[np.ndarray, np.ndarray]:
        return self.batch.step(state, actions), np.zeros(len(state), dtype=bool)

    def goal_space(self, position_range: float) -> np.ndarray:
        """HIRO's ant subgoal: qpos[:15] (torso x, y, z, orientation quaternion, 8 joint angles)."""
        return np.r_[position_range, position_range, HIRO_SUBGOAL_RANGE]

    def edge_env(self, source: int, target: int, penalty: float = 0.0) -> AntEdgeEnv:
        return AntEdgeEnv(self, source, target, penalty if MAZES[self.maze].block == "push" else 0.0)


class AntEdgeEnv(EdgeMDP):
    """An edge's training MDP (facts §3.2) in the batched simulator: reward −‖xy − centre(target)‖,
    minus AntPush's ``penalty`` while the block is pushed north (it jams the exit)."""

    def __init__(self, problem: AntProblem, source: int, target: int, penalty: float) -> None:
        super().__init__(problem, source, target)
        self.problem, self.batch, self.penalty = problem, problem.batch, penalty

    def reset(self, starts: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        return self.batch.reset(starts, rng)

    def observe(self, state: np.ndarray, t: int) -> np.ndarray:
        return self.batch.obs(state, t)

    def step(self, state: np.ndarray, actions: np.ndarray) -> tuple[np.ndarray, bool]:
        return self.batch.step(state, actions), False

    def region(self, obs: np.ndarray) -> int:
        return int(self.problem.regions.locate(obs[None, :2])[0])

    def reward(self, obs: np.ndarray) -> float:
        r = -self.distance(obs)
        if self.penalty and obs[16] > 0.01:
            r -= self.penalty
        return r


class AntFamily(Family):
    name = "ant"
    default_learner = "td3"
    algorithms = ("a-avi", "flat", "spectrl", "hiro")  # R-AVI's bound estimation is validated for the rooms only
    blocked_moves = False
    map_module = "avi_orch.families.ant_map"

    def gym_env(self, task: Task) -> tuple[str, dict[str, Any]]:
        goal = task.regions.regions[task.regions.goal]
        return f"avi_orch/{task.env.maze}-v0", {"goal": (tuple(goal.low), tuple(goal.high)), "horizon": task.horizon,
                                                "max_episode_steps": task.horizon + 1}

    def parse(self, raw: dict[str, Any]) -> EnvSection:
        env = build(AntEnvConfig, raw.get("env", {}), "env.")
        region_spec = check_keys(raw.get("regions", {}), "regions.", {"kind"})
        if region_spec.get("kind", "maze") != "maze":
            raise ConfigError(f"regions.kind: the ant mazes use their own regions (facts §6.2-6.4); "
                              f"write kind = \"maze\" (got {shown(region_spec['kind'])})")
        regions = ant_regions(env.maze)
        edge_spec = check_keys(raw.get("edges", {}), "edges.", {"kind", "list"})
        kind = edge_spec.get("kind", "maze")
        if kind == "maze":
            check_keys(edge_spec, "edges.", {"kind"})
            edges = [list(out) for out in ANT_EDGES[env.maze]]
        elif kind == "explicit":
            edges = explicit_edges(edge_spec, regions)
        else:
            raise ConfigError(f"edges.kind: unknown kind {shown(kind)} for an ant maze; "
                              "choose \"maze\" or \"explicit\"")
        return EnvSection(env, regions, edges, env.horizon, env.option_horizon, float(env.gamma), env.maze)

    def spaces(self, section: EnvSection) -> Spaces:
        obs = observation_dim(section.env.maze)  # D stores full observations; HIRO's subgoal is qpos[:15]
        return Spaces(obs, len(AntProblem.action_scale), obs, 2 + len(HIRO_SUBGOAL_RANGE), section.option_horizon,
                      section.horizon)

    def problem_spec(self, task: Task) -> dict[str, Any]:
        return {"env": "ant", "maze": task.env.maze, "regions": task.regions.to_list(), "initial": task.initial,
                "goal": task.goal, "edges": task.edges, "gamma": task.gamma, "horizon": task.horizon,
                "option_horizon": task.option_horizon}

    def problem(self, spec: dict[str, Any]) -> AntProblem:
        return AntProblem(spec)
