"""Batched rollouts in the rooms (facts §1.8) and the ant mazes (§6): the learners' hot path.

``option_rollouts`` runs B episodes of one option (or of B perturbed copies of
it) in the option-training / estimation environment of an edge, all advancing
one step together. ``task_rollouts`` runs the hierarchical policy in the final
task environment. ``ant_option_rollouts`` and ``ant_task_rollouts`` do the same
for the ant, with TD3 actors as the options.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from avi_orch.envs.ant import AntBatch
from avi_orch.envs.rooms import RoomsGeometry
from avi_orch.learners.policy import MLPPolicy, stack_forward
from avi_orch.regions import NONE, RegionSet


@dataclass
class OptionRollouts:
    final_states: np.ndarray  # (B, 2)
    steps: np.ndarray  # (B,) transitions in each rollout
    final_region: np.ndarray  # (B,) region of the final state; NONE after a crash (Q4 fix)
    crashed: np.ndarray  # (B,)
    closest: np.ndarray  # (B,) max over pre-action states of -‖s - centre(target)‖ (Q7, as the code)
    visited: np.ndarray  # (n, 2) all pre-action states, for the observation normaliser

    @property
    def total_steps(self) -> int:
        return int(self.steps.sum())


def option_rollouts(
    geometry: RoomsGeometry,
    regions: RegionSet,
    source: int,
    target_centre: np.ndarray,
    policy: MLPPolicy,
    thetas: np.ndarray,
    starts: np.ndarray,
    max_steps: int,
    keep_visited: bool = False,
    include_final: bool = False,
) -> OptionRollouts:
    """Run rollout i from ``starts[i]`` with parameters ``thetas[i]`` (or ``thetas[0]`` for all).

    An episode ends on entering any region other than ``source``, on a
    collision, or after ``max_steps + 1`` moves (the reference's counter, Q6).
    ``include_final`` also counts the final state in ``closest`` (the reference
    does not, Q7).
    """
    b = len(starts)
    s = starts.astype(float, copy=True)
    alive = np.ones(b, dtype=bool)
    crashed = np.zeros(b, dtype=bool)
    steps = np.zeros(b, dtype=np.int64)
    closest = np.full(b, -np.inf)
    visited = []
    for _ in range(max_steps + 1):
        np.maximum(closest, -np.linalg.norm(s - target_centre, axis=1), out=closest, where=alive)
        if keep_visited:
            visited.append(s[alive])
        s2, blocked = geometry.step(s, policy.forward(thetas, s))
        s = np.where(alive[:, None], s2, s)
        region = regions.locate(s)
        steps += alive
        crashed |= alive & blocked
        alive &= ~blocked & ((region == source) | (region == NONE))
        if not alive.any():
            break
    if include_final:
        np.maximum(closest, -np.linalg.norm(s - target_centre, axis=1), out=closest)
    final_region = np.where(crashed, NONE, region)  # region of the final states, from the last step
    return OptionRollouts(s, steps, final_region, crashed, closest,
                          np.concatenate(visited) if keep_visited else np.empty((0, s.shape[1])))


@dataclass
class TaskRollouts:
    reached: np.ndarray  # (B,) goal entered without a collision within the horizon
    steps: np.ndarray  # (B,) steps taken; the goal is entered on the last one when reached
    crashed: np.ndarray
    trajectories: np.ndarray | None = None  # (T+1, B, 2) when recorded

    def discounted_return(self, gamma: float) -> np.ndarray:
        """Reward 1 on the step that enters the goal (paper's R ∈ [0, 1])."""
        return np.where(self.reached, gamma ** (self.steps - 1), 0.0)


def task_rollouts(
    geometry: RoomsGeometry,
    regions: RegionSet,
    policies: list[MLPPolicy],
    choice: np.ndarray,
    starts: np.ndarray,
    horizon: int,
    record: bool = False,
) -> TaskRollouts:
    """Execute the hierarchical policy (facts §4.5).

    ``choice[q]`` indexes ``policies`` for the option chosen in region q (-1 if
    none). Inside a region with a chosen option the agent switches to it; in
    between regions it keeps running its current option. No per-option time
    limit applies here.
    """
    b = len(starts)
    s = starts.astype(float, copy=True)
    current = np.full(b, -1)
    alive = np.ones(b, dtype=bool)
    reached = np.zeros(b, dtype=bool)
    crashed = np.zeros(b, dtype=bool)
    steps = np.zeros(b, dtype=np.int64)
    path = [s.copy()] if record else None
    region = regions.locate(s)
    for _ in range(horizon + 1):
        chosen = np.where(region >= 0, choice[np.maximum(region, 0)], -1)
        current = np.where(chosen >= 0, chosen, current)
        moving = alive & (current >= 0)
        actions = np.zeros_like(s)
        if moving.any():
            actions[moving] = stack_forward(policies, current[moving], s[moving])
        s2, blocked = geometry.step(s, actions)
        s = np.where(alive[:, None], s2, s)
        new_region = regions.locate(s)
        steps += alive
        crashed |= alive & blocked
        reached |= alive & ~blocked & (new_region == regions.goal) & (region != regions.goal)
        alive &= ~blocked & ~reached
        region = new_region
        if path is not None:
            path.append(s.copy())
        if not alive.any():
            break
    return TaskRollouts(reached, steps, crashed, np.stack(path) if path is not None else None)


# ----------------------------------------------------------------------------- the ant mazes (facts §6)
Actor = Callable[[np.ndarray], np.ndarray]  # observations (B, obs_dim) -> actions (B, 8)


def ant_option_rollouts(batch: AntBatch, regions: RegionSet, source: int, actor: Actor, starts: np.ndarray,
                        max_steps: int, rng: np.random.Generator) -> OptionRollouts:
    """B episodes of one ant option in its edge's environment, stepped together (facts §6.1).

    An episode ends on entering any region other than ``source`` or after
    ``max_steps + 1`` steps; only the live episodes are simulated.
    """
    state = batch.reset(starts, rng)
    b = len(state)
    alive = np.ones(b, dtype=bool)
    steps = np.zeros(b, dtype=np.int64)
    region = regions.locate(batch.xy(state))
    for t in range(1, max_steps + 2):
        live = np.flatnonzero(alive)
        state[live] = batch.step(state[live], actor(batch.obs(state[live], t - 1)))
        steps[live] = t
        region[live] = regions.locate(batch.xy(state[live]))
        alive[live] = (region[live] == source) | (region[live] == NONE)
        if not alive.any():
            break
    obs = batch.obs(state, steps)
    return OptionRollouts(obs, steps, region, np.zeros(b, dtype=bool), np.full(b, -np.inf), np.empty((0, obs.shape[1])))


def ant_task_rollouts(batch: AntBatch, regions: RegionSet, actors: list[Actor], choice: np.ndarray,
                      starts: np.ndarray, horizon: int, rng: np.random.Generator) -> TaskRollouts:
    """The hierarchical policy in the final ant task: ≤ horizon + 1 steps, success = entering the goal.

    As for the rooms (facts §4.5), the agent switches to the chosen option inside a region and
    keeps its current option in between.
    """
    state = batch.reset(starts, rng)
    b = len(state)
    current = np.full(b, -1)
    alive = np.ones(b, dtype=bool)
    reached = np.zeros(b, dtype=bool)
    steps = np.zeros(b, dtype=np.int64)
    region = regions.locate(batch.xy(state))
    for t in range(1, horizon + 2):
        chosen = np.where(region >= 0, choice[np.maximum(region, 0)], -1)
        current = np.where(chosen >= 0, chosen, current)
        live = np.flatnonzero(alive & (current >= 0))
        obs = batch.obs(state[live], t - 1)
        actions = np.zeros((len(live), 8))
        for p in np.unique(current[live]):
            mask = current[live] == p
            actions[mask] = actors[p](obs[mask])
        state[live] = batch.step(state[live], actions)
        steps[alive] = t
        new_region = regions.locate(batch.xy(state))
        reached |= alive & (new_region == regions.goal) & (region != regions.goal)
        alive &= ~reached
        region = new_region
        if not alive.any():
            break
    return TaskRollouts(reached, steps, np.zeros(b, dtype=bool))
