"""Baseline ``flat``: one policy for the whole task, no subgoal regions (issue 13).

The flat task is the task with only its initial and goal regions, one edge between them, and the
final task's horizon as the option horizon. Its one option's training MDP is then the final task
itself: an episode starts from the initial region's sampler and ends on entering the goal, on a
collision, or after ``horizon + 1`` steps. The learner optimises its usual shaped objective towards
the goal (ARS: closest approach plus the discounted sparse reward, facts §1.9; TD3: minus the
distance to the goal's centre each step, §3.2).

Each round is a ``train`` job (the learner's budget per round, continuing the previous round's
state), a ``plan`` job that selects the one option (``method = "flat"``) and an ``evaluate`` job, so
the evaluations table has A-AVI's columns. Only training counts as samples: there is no estimation
and no plan walk.
"""

from __future__ import annotations

import dataclasses

import pandas as pd

from avi_orch.graph import AAVI, Echo, option_name
from avi_orch.regions import RegionSet
from avi_orch.scheduler import Scheduler
from avi_orch.stages import JobSpec
from avi_orch.store import Store
from avi_orch.tables import table
from avi_orch.task import Task


def flat_task(task: Task) -> Task:
    """The task reduced to its initial and goal regions (initial first, so a family's region samplers,
    indexed from 0 = the initial region, keep their meaning) and the edge between them."""
    regions = task.regions
    kept = RegionSet([regions.regions[task.initial], regions.regions[task.goal]], initial=0, goal=1,
                     centre_side=regions.centre_side)
    return dataclasses.replace(task, regions=kept, edges=[[1], []], option_horizon=task.horizon)


class Flat(AAVI):
    """The flat baseline's rounds: train → plan (the one option) → evaluate."""

    def __init__(self, task: Task, store: Store, scheduler: Scheduler, echo: Echo = print) -> None:
        super().__init__(flat_task(task), store, scheduler, echo)

    def run(self, policies: list[str] | None = None, distribution: str | None = None) -> pd.DataFrame:
        """All rounds; round i's evaluation runs beside round i+1's train job (as in ``AAVI.run``)."""
        rounds, learner = self.task.avi.rounds, self.task.learner_config()
        current = policies[0] if policies else None
        samples, evaluation = 0, None
        edge = option_name(self.names, 0, 1)
        for i in range(1, rounds + 1):
            train = self._spec("train", {"source": 0, "target": 1, "learner": learner, "round": i,
                                         "start_sampling": self.task.avi.start_sampling},
                               self._train_inputs(current, None), edge, i)
            samples += self._samples(self.scheduler.run_batch(([evaluation] if evaluation else []) + [train]))
            if evaluation is not None:
                self._report(evaluation, rounds)
            current = train.key
            evaluation = self._evaluation(self._plan(i), [train.key], samples, i)
        if evaluation is not None:
            self.scheduler.run_batch([evaluation])
            self._report(evaluation, rounds)
        return table(self.store, "evaluations", run=self.scheduler.run)

    def _plan(self, i: int) -> JobSpec:
        plan = self._spec("plan", {"method": "flat", "round": i}, {}, "", i)
        self.scheduler.run_batch([plan])
        return plan
