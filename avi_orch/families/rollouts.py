"""The paper's episode rules, written once over a family's batched simulator.

A family gives ``Problem.sim_reset / sim_observe / sim_position / sim_step`` over B states and its
``RegionSet``; everything an episode means comes from here:

* an option's rollout (facts §3.2, §4.3) ends on entering any region other than its source, on a
  collision (a failure, its final region NONE: Q4 fix), or after ``option_horizon + 1`` steps (Q6);
  ``closest`` is the best pre-action approach to the target's centre (Q7, as the code);
* a final-task rollout (§4.5) switches to the chosen option inside a region and keeps its current
  option in between; it succeeds on entering the goal within ``horizon + 1`` steps, and a collision
  ends it as a failure (no per-option time limit: Q21);
* an edge's training MDP (§3.2) is the option's episode one transition at a time, rewarded with
  minus the distance to the target's centre.

A family may still override any of the three on its ``Problem`` as a fast path (the rooms' compiled
option rollouts); tests check such a path against this one.
"""

from __future__ import annotations

import numpy as np

from avi_orch.families.base import Actor, OptionRollouts, Problem, TaskRollouts  # base imports this module lazily
from avi_orch.regions import NONE


class Episodes:
    """The bookkeeping of B final-task episodes from their positions: ``move`` after each step."""

    def __init__(self, problem: Problem, positions: np.ndarray) -> None:
        self.regions = problem.regions
        self.positions = positions.astype(float, copy=True)  # moved in place (SpectRL's monitor reads it)
        b = len(positions)
        self.alive = np.ones(b, dtype=bool)
        self.reached, self.crashed = np.zeros(b, dtype=bool), np.zeros(b, dtype=bool)
        self.steps = np.zeros(b, dtype=np.int64)
        self.region = self.regions.locate(positions)

    def live(self) -> np.ndarray:
        return np.flatnonzero(self.alive)

    def move(self, live: np.ndarray, positions: np.ndarray, blocked: np.ndarray) -> bool:
        """Episodes ``live`` moved to ``positions`` (``blocked``: collided); whether any goes on."""
        goal = self.regions.goal
        self.positions[live] = positions
        self.steps[live] += 1
        new_region = self.regions.locate(positions)
        self.crashed[live] = blocked
        self.reached[live] = ~blocked & (new_region == goal) & (self.region[live] != goal)
        self.region[live] = new_region
        self.alive[live] = ~blocked & ~self.reached[live]
        return bool(self.alive.any())

    def rollouts(self, trajectories: np.ndarray | None = None) -> TaskRollouts:
        return TaskRollouts(self.reached, self.steps, self.crashed, trajectories)


def option_rollouts(problem: Problem, source: int, target: int, actor: Actor, starts: np.ndarray,
                    rng: np.random.Generator, keep_visited: bool = False,
                    include_final: bool = False) -> OptionRollouts:
    """B rollouts of one option from ``starts``. ``include_final`` also counts the final state in
    ``closest`` (the reference does not, Q7). With ``problem.step_all_rows`` every row is advanced and
    shown to the actor each step, a finished one keeping its state (cheap simulators: masking costs
    less than gathering); otherwise only the live rows are."""
    regions, centre = problem.regions, problem.regions.centres[target]
    state = problem.sim_reset(starts, rng)
    b = len(state)
    alive = np.ones(b, dtype=bool)
    crashed = np.zeros(b, dtype=bool)
    steps = np.zeros(b, dtype=np.int64)
    closest = np.full(b, -np.inf)
    region = regions.locate(problem.sim_position(state))
    visited = []
    for t in range(problem.option_horizon + 1):
        live = np.flatnonzero(alive)
        rows = None if problem.step_all_rows else live  # what the actor and the simulator see
        seen = state if rows is None else state[live]
        obs = problem.sim_observe(seen, t)
        approach = -np.linalg.norm(problem.sim_position(seen) - centre, axis=1)
        closest[live] = np.maximum(closest[live], approach if rows is not None else approach[live])
        if keep_visited:
            visited.append(obs if rows is not None else obs[live])
        moved, blocked = problem.sim_step(seen, actor(obs, rows))
        if rows is None:
            state = np.where(alive[:, None], moved, state)
            blocked = blocked[live]
        else:
            state[live] = moved
        steps[live] += 1
        region[live] = regions.locate(problem.sim_position(state[live]))
        crashed[live] = blocked
        alive[live] = ~blocked & ((region[live] == source) | (region[live] == NONE))
        if not alive.any():
            break
    if include_final:
        np.maximum(closest, -np.linalg.norm(problem.sim_position(state) - centre, axis=1), out=closest)
    final = problem.sim_observe(state, steps)
    return OptionRollouts(final, steps, np.where(crashed, NONE, region), crashed, closest,
                          np.concatenate(visited) if keep_visited else np.empty((0, final.shape[1])))


def task_rollouts(problem: Problem, actors: list[Actor], choice: np.ndarray, starts: np.ndarray,
                  rng: np.random.Generator, record: bool = False, option_clock: bool = True) -> TaskRollouts:
    """B final-task rollouts of the hierarchical policy ``choice`` (region → option index, −1: none)
    from ``starts``; ``record`` keeps the (T+1, B, 2) positions. An episode that is in no region with
    a chosen option yet stands still. ``option_clock``: an option observes the steps since its region
    took over (it trained from t = 0 in that region), not the episode's (Q23)."""
    state = problem.sim_reset(starts, rng)
    episodes = Episodes(problem, problem.sim_position(state))
    current = np.full(len(state), -1)
    owner = np.full(len(state), -1)  # the region whose option runs, and the step it took over
    since = np.zeros(len(state), dtype=np.int64)
    path = [problem.sim_position(state).copy()] if record else None
    for t in range(problem.horizon + 1):
        region = episodes.region
        chosen = np.where(region >= 0, choice[np.maximum(region, 0)], -1)
        current = np.where(chosen >= 0, chosen, current)
        takeover = (chosen >= 0) & (region != owner)
        owner[takeover], since[takeover] = region[takeover], t
        live = episodes.live()
        moving = current[live] >= 0
        rows = live[moving]
        blocked = np.zeros(len(live), dtype=bool)
        if len(rows):
            clock = t - since[rows] if option_clock else t
            actions = problem.act_each(actors, current[rows], problem.sim_observe(state[rows], clock))
            state[rows], blocked[moving] = problem.sim_step(state[rows], actions)
        going = episodes.move(live, problem.sim_position(state[live]), blocked)
        if path is not None:
            path.append(problem.sim_position(state).copy())
        if not going:
            break
    return episodes.rollouts(np.stack(path) if path is not None else None)
