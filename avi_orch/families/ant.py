"""The ant family (facts §6): AntMaze, AntPush and AntFall in MuJoCo, regions over the torso xy.

Task tables: ``[env]`` (``maze``, horizons, ``gamma``), ``[regions] kind = "maze"`` (the maze's own
rectangles) and ``[edges]`` (the maze's graph, or an explicit list). A policy observes qpos[:15(+2)],
qvel[:14(+2)] and 0.001·t (30 or 34 numbers); a distribution D stores full observations, and a start
state taken from D overwrites the ant's qpos and qvel. The episodes come from
``avi_orch.families.rollouts``; only their live rows are simulated (a MuJoCo step costs far more
than the gather).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from avi_orch.config import ConfigError, build, check_keys, setting, shown
from avi_orch.envs.ant import (
    ANT_EDGES,
    CLOCK,
    MAZES,
    AntBatch,
    ant_regions,
    observation_dim,
    push_penalty_threshold,
    sample_start,
)
from avi_orch.families.base import (
    EdgeMDP,
    EnvSection,
    Family,
    Problem,
    Spaces,
)
from avi_orch.families.rooms import MAX_HORIZON, explicit_edges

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
    push_block_size: float = setting(1.0, "AntPush's movable block: its side as a fraction of its 8×8 cell. 1: "
                                          "the reference's, flush with the walls at three corners, which hold it "
                                          "(it moves only under more than 1 N, at a fifth of the speed it has "
                                          "clear of them); 0.99 clears them, as AntFall's block (RESULTS.md, "
                                          "AntPush). The −`learner.push_penalty` counts from the walls: it is on "
                                          "past 0.01 + 4·(1 − size) of the block's y-displacement, 0.01 for the "
                                          "reference's block and 0.05 at 0.99, whose block rattles within its 0.04 "
                                          "of clearance. AntPush only.", ge=0.9, le=1)


def block_size(env: AntEnvConfig) -> dict[str, float]:
    """``push_block_size`` where it changes the physics: the reference's block adds nothing to a
    job's identity, so the runs made before the setting keep their keys' inputs."""
    return {"push_block_size": env.push_block_size} if env.maze == "AntPush" and env.push_block_size != 1.0 else {}


class AntProblem(Problem):
    """A maze, its regions over the torso xy and its graph."""

    action_scale = np.full(8, ACTION_BOUND)

    def __init__(self, spec: dict[str, Any]) -> None:
        super().__init__(spec)
        self.maze: str = spec["maze"]
        self.batch = AntBatch(self.maze, spec.get("push_block_size", 1.0))
        self.push_threshold = push_penalty_threshold(spec.get("push_block_size", 1.0))
        self.obs_dim = self.state_dim = self.batch.obs_dim

    def initial_starts(self, region: int, n: int, rng: np.random.Generator) -> np.ndarray:
        """The region's own sampler (facts §6.2-6.4, Q18); it has no ``start_sampling`` modes."""
        return np.stack([sample_start(self.maze, region, rng) for _ in range(n)])

    # the state is the physics (``AntBatch``); the ant never collides
    def sim_reset(self, starts: np.ndarray, rng: np.random.Generator | None) -> np.ndarray:
        return self.batch.reset(starts, rng)

    def sim_observe(self, state: np.ndarray, t: np.ndarray | int) -> np.ndarray:
        return self.batch.obs(state, t)

    def reclock(self, obs: np.ndarray, t: np.ndarray | int) -> np.ndarray:
        out = np.array(obs, dtype=float)  # a copy: the caller's observation stays as the env gave it
        out[..., -1] = CLOCK * np.asarray(t)
        return out

    def sim_position(self, state: np.ndarray) -> np.ndarray:
        return self.batch.xy(state)

    def sim_step(self, state: np.ndarray, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return self.batch.step(state, actions), np.zeros(len(state), dtype=bool)

    def goal_space(self, position_range: float) -> np.ndarray:
        """HIRO's ant subgoal: qpos[:15] (torso x, y, z, orientation quaternion, 8 joint angles)."""
        return np.r_[position_range, position_range, HIRO_SUBGOAL_RANGE]

    def edge_env(self, source: int, target: int, penalty: float = 0.0) -> AntEdgeEnv:
        return AntEdgeEnv(self, source, target, penalty if MAZES[self.maze].block == "push" else 0.0)


class AntEdgeEnv(EdgeMDP):
    """An edge's training MDP (facts §3.2): reward −‖xy − centre(target)‖, minus AntPush's
    ``penalty`` while the block is pushed north (it jams the exit): 0.01 past the walls, as the
    reference's flush block (``push_penalty_threshold``)."""

    def __init__(self, problem: AntProblem, source: int, target: int, penalty: float) -> None:
        super().__init__(problem, source, target)
        self.penalty = penalty
        self.threshold = problem.push_threshold

    def reward(self, obs: np.ndarray) -> float:
        r = -self.distance(obs)
        if self.penalty and obs[16] > self.threshold:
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
                                                "max_episode_steps": task.horizon + 1} | block_size(task.env)

    def parse(self, raw: dict[str, Any]) -> EnvSection:
        env = build(AntEnvConfig, raw.get("env", {}), "env.")
        if env.push_block_size != 1.0 and env.maze != "AntPush":
            raise ConfigError(f"env.push_block_size: sets AntPush's block only, and the maze is {env.maze}; "
                              "remove the line")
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
                "option_horizon": task.option_horizon} | block_size(task.env)

    def problem(self, spec: dict[str, Any]) -> AntProblem:
        return AntProblem(spec)
