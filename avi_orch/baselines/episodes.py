"""Final-task episodes for the whole-task baselines whose policies keep their own state (SpectRL's
monitor, HIRO's subgoal): B episodes advancing together, each ending on a collision or on entering
the goal region, at most ``horizon + 1`` steps (the families' ``task_rollouts`` rules). The family
steps them (``Problem.sim_step``); ``Episodes`` keeps the score from their positions."""

from __future__ import annotations

from typing import Any

import numpy as np

from avi_orch.families.base import TaskRollouts


class Episodes:
    """The bookkeeping of B episodes from their positions: ``move`` after each step."""

    def __init__(self, problem: Any, starts: np.ndarray) -> None:
        self.problem, self.regions = problem, problem.regions
        b = len(starts)
        self.s = starts.astype(float, copy=True)
        self.alive = np.ones(b, dtype=bool)
        self.reached, self.crashed = np.zeros(b, dtype=bool), np.zeros(b, dtype=bool)
        self.steps = np.zeros(b, dtype=np.int64)
        self.region = self.regions.locate(self.s)

    def live(self) -> np.ndarray:
        return np.flatnonzero(self.alive)

    def move(self, live: np.ndarray, s2: np.ndarray, blocked: np.ndarray) -> bool:
        """Episodes ``live`` moved to ``s2`` (``blocked``: collided); whether any episode goes on."""
        goal = self.regions.goal
        self.s[live] = s2
        self.steps[live] += 1
        new_region = self.regions.locate(s2)
        self.crashed[live] = blocked
        self.reached[live] = ~blocked & (new_region == goal) & (self.region[live] != goal)
        self.region[live] = new_region
        self.alive[live] = ~blocked & ~self.reached[live]
        return bool(self.alive.any())

    def rollouts(self) -> TaskRollouts:
        return TaskRollouts(self.reached, self.steps, self.crashed)
