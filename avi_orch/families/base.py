"""What an environment family gives the pipeline: the interface every family implements.

A *family* (rooms, ant, ...) turns the environment-specific tables of a task file into a
``Problem`` spec (plain JSON data, part of every job's identity), and rebuilds a ``Problem`` from
that spec inside a worker. A ``Problem`` is a batched simulator plus its regions:

* the regions, the edges (the options) and the horizons;
* ``sim_reset / sim_observe / sim_position / sim_step``: B states advanced together;
* ``initial_starts``: a region's own start sampler, while its start distribution D holds no states.

From those, ``avi_orch.families.rollouts`` derives what the stages and learners run, with the
paper's episode rules written once: ``option_rollouts`` (B episodes of one option, facts §3.2),
``task_rollouts`` (the hierarchical policy in the final task, §4.5) and ``edge_env`` (one edge's
MDP one transition at a time, for off-policy learners). A family may override them as fast paths.

The learners see options through ``Actor``: a batched callable from observations to actions.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, ClassVar, Protocol

import numpy as np

from avi_orch.regions import Edges, RegionSet

if TYPE_CHECKING:
    from avi_orch.task import Task


class Actor(Protocol):
    """Actions for observations ``obs`` (n, obs_dim). ``rows`` says which rollouts of the batch the
    observations belong to (None: all of them, in order), for policies that differ per rollout
    (ARS's perturbations)."""

    def __call__(self, obs: np.ndarray, rows: np.ndarray | None = None) -> np.ndarray: ...


@dataclass(frozen=True)
class TanhMLP:
    """A batch of tanh MLPs as plain arrays. An actor that has one as its ``mlp`` attribute lets a
    family with compiled rollouts run the policy inside its kernel instead of calling back into Python.

    Layer l is ``x ← relu(x Wₗᵀ + bₗ)`` (tanh on the last, times ``action_scale``) on the normalised
    observation ``(obs − obs_mean) / obs_std``; ``params`` (P, D) holds each layer's W (out, in)
    row-major, then b; rollout i runs ``params[i]`` (P = 1: one policy for all)."""

    sizes: tuple[int, ...]
    params: np.ndarray
    obs_mean: np.ndarray
    obs_std: np.ndarray
    action_scale: np.ndarray


StartSampler = Callable[[int, np.random.Generator], np.ndarray]


@dataclass
class OptionRollouts:
    final_states: np.ndarray  # (B, state_dim): what D stores (a position, a full observation)
    steps: np.ndarray  # (B,) transitions in each rollout
    final_region: np.ndarray  # (B,) region of the final state; NONE after a crash (Q4 fix)
    crashed: np.ndarray  # (B,)
    closest: np.ndarray  # (B,) max over pre-action states of -‖xy - centre(target)‖ (Q7, as the code)
    visited: np.ndarray  # (n, obs_dim) all pre-action observations, for an observation normaliser

    @property
    def total_steps(self) -> int:
        return int(self.steps.sum())


@dataclass
class TaskRollouts:
    reached: np.ndarray  # (B,) goal entered without a collision within the horizon
    steps: np.ndarray  # (B,) steps taken; the goal is entered on the last one when reached
    crashed: np.ndarray
    trajectories: np.ndarray | None = None  # (T+1, B, 2) positions when recorded

    def discounted_return(self, gamma: float) -> np.ndarray:
        """Reward 1 on the step that enters the goal (paper's R ∈ [0, 1])."""
        return np.where(self.reached, gamma ** (self.steps - 1), 0.0)


class EdgeMDP:
    """One edge's training MDP (facts §3.2), one transition at a time (a batch of one episode), on
    the problem's simulator.

    The episode ends on entering any region other than ``source`` (success if it is ``target``), on
    a collision (a failure), or after ``max_steps + 1`` steps. The reward is minus the xy distance
    to the target region's centre; a family with a shaping term overrides ``reward``.
    """

    def __init__(self, problem: Problem, source: int, target: int) -> None:
        self.problem = problem
        self.source, self.target, self.max_steps = source, target, problem.option_horizon
        self.target_centre = problem.regions.centres[target]

    def reset(self, starts: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """The simulator state of start samples (a start from D, or a region sampler's)."""
        return self.problem.sim_reset(np.atleast_2d(starts), rng)

    def observe(self, state: np.ndarray, t: int) -> np.ndarray:
        """What the policy sees at step ``t``."""
        return self.problem.sim_observe(state, t)

    def step(self, state: np.ndarray, actions: np.ndarray) -> tuple[np.ndarray, bool]:
        """The next state and whether the move collided."""
        moved, blocked = self.problem.sim_step(state, actions)
        return moved, bool(blocked[0])

    def region(self, obs: np.ndarray) -> int:
        """The region an observation lies in (NONE: none)."""
        return int(self.problem.regions.locate(self.problem.obs_position(obs[None]))[0])

    def distance(self, obs: np.ndarray) -> float:
        return float(np.linalg.norm(obs[:2] - self.target_centre))

    def reward(self, obs: np.ndarray) -> float:
        return -self.distance(obs)


class Problem(ABC):
    """The environment, regions and graph a job works in, rebuilt from its spec."""

    obs_dim: int  # what a policy observes
    state_dim: int  # what a start distribution D stores per state
    action_scale: np.ndarray  # actions lie in [-action_scale, action_scale]

    def __init__(self, spec: dict[str, Any]) -> None:
        self.regions = RegionSet.from_list(spec["regions"], initial=spec["initial"], goal=spec["goal"],
                                           centre_side=spec.get("centre_side", 1.0))
        self.edges: Edges = spec["edges"]
        self.gamma: float = spec["gamma"]
        self.horizon: int = spec["horizon"]
        self.option_horizon: int = spec["option_horizon"]
        self.options = [(q, j, t) for q, out in enumerate(self.edges) for j, t in enumerate(out)]

    @property
    def act_dim(self) -> int:
        return len(self.action_scale)

    def act_each(self, actors: list[Actor], which: np.ndarray, obs: np.ndarray) -> np.ndarray:
        """Actions when observation i runs ``actors[which[i]]``: one batched call per distinct actor."""
        actions = np.zeros((len(obs), self.act_dim))
        for p in np.unique(which):
            mask = which == p
            actions[mask] = actors[p](obs[mask])
        return actions

    @abstractmethod
    def initial_starts(self, region: int, n: int, rng: np.random.Generator) -> np.ndarray:
        """The region's own start sampler: the plan walk's and the evaluation's starts (facts §1.10)."""

    def default_starts(self, region: int, n: int, rng: np.random.Generator, mode: str) -> np.ndarray:
        """Start states of a region whose D holds none (``mode``: ``avi.start_sampling``)."""
        return self.initial_starts(region, n, rng)

    # The simulator: B states advanced together. Everything an episode means (when it ends, what
    # it scores) is derived from these by ``avi_orch.families.rollouts``.
    step_all_rows: ClassVar[bool] = False  # True: option rollouts advance every row (cheap simulators)

    @abstractmethod
    def sim_reset(self, starts: np.ndarray, rng: np.random.Generator | None) -> np.ndarray:
        """Simulator states of B episodes from start samples (rows of D, or a region sampler's)."""

    @abstractmethod
    def sim_observe(self, state: np.ndarray, t: np.ndarray | int) -> np.ndarray:
        """What a policy observes of the states after ``t`` steps."""

    def reclock(self, obs: np.ndarray, t: np.ndarray | int) -> np.ndarray:
        """``obs`` (rows of observations) as seen ``t`` steps into an episode: what
        ``sim_observe(state, t)`` gives for the state ``obs`` shows. A family whose observation holds no
        time returns ``obs`` unchanged."""
        return obs

    @abstractmethod
    def sim_position(self, state: np.ndarray) -> np.ndarray:
        """The states' (x, y): what regions and reach goals are made of."""

    @abstractmethod
    def sim_step(self, state: np.ndarray, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Next states and collisions (a family whose moves never collide returns all False)."""

    def option_rollouts(self, source: int, target: int, actor: Actor, starts: np.ndarray,
                        rng: np.random.Generator, keep_visited: bool = False,
                        include_final: bool = False) -> OptionRollouts:
        """B = len(starts) episodes of one option in its edge's environment, stepped together."""
        from avi_orch.families import rollouts

        return rollouts.option_rollouts(self, source, target, actor, starts, rng, keep_visited, include_final)

    def task_rollouts(self, actors: list[Actor], choice: np.ndarray, starts: np.ndarray,
                      rng: np.random.Generator, record: bool = False, option_clock: bool = True) -> TaskRollouts:
        """The hierarchical policy: ``choice[q]`` indexes ``actors`` for region q's option (-1: none).
        ``option_clock``: each option observes the steps since it took over, as in its training (Q23);
        else the steps since the episode began (the reference)."""
        from avi_orch.families import rollouts

        return rollouts.task_rollouts(self, actors, choice, starts, rng, record, option_clock)

    def edge_env(self, source: int, target: int, penalty: float = 0.0) -> EdgeMDP:
        """Edge source → target's training MDP, one transition at a time; ``penalty`` weighs the
        family's shaping penalty where it has one (AntPush: the block pushed the wrong way)."""
        return EdgeMDP(self, source, target)

    def obs_position(self, obs: np.ndarray) -> np.ndarray:
        """The positions (the coordinates regions are boxes over) of observations ``obs`` (n, obs_dim):
        their first two coordinates; a family whose observations do not start with them overrides it."""
        return obs[:, :2]

    # Optional, HIRO's only (``BASELINE_MEMBERS``, checked when such a task is parsed).
    def goal_space(self, position_range: float) -> np.ndarray:
        """Bounds of a relative subgoal over the first ``len`` observation coordinates (HIRO), the
        position's ±``position_range`` first."""
        raise NotImplementedError(f"{type(self).__name__}.goal_space")


class PositionState:
    """A mixin for a ``Problem`` whose state is the (x, y) position and is what a policy observes
    (the rooms): every simulator member but ``sim_step``. List it before ``Problem``."""

    state_dim = obs_dim = 2

    def sim_reset(self, starts: np.ndarray, rng: np.random.Generator | None) -> np.ndarray:
        return starts.astype(float)

    def sim_observe(self, state: np.ndarray, t: np.ndarray | int) -> np.ndarray:
        return state

    def sim_position(self, state: np.ndarray) -> np.ndarray:
        return state


# What each whole-task baseline calls on a family's Problem beyond what A-AVI needs.
BASELINE_MEMBERS: dict[str, tuple[str, ...]] = {"hiro": ("goal_space",)}


def missing_members(problem: Problem, algorithm: str) -> list[str]:
    """The members ``algorithm`` needs that ``problem``'s class leaves at the base's default."""
    return [m for m in BASELINE_MEMBERS.get(algorithm, ()) if getattr(type(problem), m) is getattr(Problem, m)]


class StartStates:
    """Sampling start states from D_q (facts §4.1): uniform over stored states, else the region's sampler."""

    def __init__(self, problem: Problem, states: dict[int, np.ndarray], mode: str) -> None:
        self.problem, self.states, self.mode = problem, states, mode

    def sampler(self, region: int) -> StartSampler:
        stored = self.states.get(region)

        def sample(n: int, rng: np.random.Generator) -> np.ndarray:
            if stored is not None and len(stored):
                return stored[rng.integers(len(stored), size=n)]
            return self.problem.default_starts(region, n, rng, self.mode)

        return sample


@dataclass(frozen=True)
class EnvSection:
    """The family-specific part of a parsed task: the problem's environment, regions and graph."""

    env: Any  # the family's own description (a rooms ``RoomsEnvironment``, an ant maze name)
    regions: RegionSet
    edges: Edges
    horizon: int
    option_horizon: int
    gamma: float
    built_in: str | None = None  # the built-in layout's or maze's name (SpectRL's reference specs are keyed by it)


@dataclass(frozen=True)
class Spaces:
    """The sizes a task's jobs make their arrays of, known before any job runs (the memory estimate
    of ``avi_orch.task``): what a policy observes, its actions, what D stores per state, HIRO's
    subgoal, and the step limits."""

    obs: int
    act: int
    state: int
    goal: int
    option_horizon: int
    horizon: int


class Family(ABC):
    """An environment family: task sections in, problems out. Register one in ``avi_orch.families``."""

    name: ClassVar[str]
    default_learner: ClassVar[str]
    algorithms: ClassVar[tuple[str, ...]] = ("a-avi", "r-avi", "flat")
    blocked_moves: ClassVar[bool] = True  # a move can be blocked (HIRO's rooms variant rejects it instead)
    map_module: ClassVar[str]  # module with ``draw_background(ax, env)`` for ``avi-orch show`` (matplotlib)

    @abstractmethod
    def parse(self, raw: dict[str, Any]) -> EnvSection:
        """The ``[env]``, ``[regions]`` and ``[edges]`` tables of a task file, validated (``ConfigError``)."""

    def spaces(self, section: EnvSection) -> Spaces:
        """The sizes of a parsed section's spaces; a family without its own gives the smallest (its
        jobs' memory estimate is then a lower bound)."""
        return Spaces(1, 1, 1, 1, section.option_horizon, section.horizon)

    @abstractmethod
    def problem_spec(self, task: Task) -> dict[str, Any]:
        """What every job's environment depends on, as plain data (part of every job's identity)."""

    @abstractmethod
    def problem(self, spec: dict[str, Any]) -> Problem:
        """The ``Problem`` of a spec (called in workers; cached per process by the stages)."""

    def gym_env(self, task: Task) -> tuple[str, dict[str, Any]]:
        """The registered Gymnasium id of the task's final-task env and its ``gym.make`` keyword
        arguments (``avi_orch.HierarchicalPolicy.make_env``); a family without one says so."""
        raise NotImplementedError(f"the {self.name} family registers no Gymnasium env for its tasks")
