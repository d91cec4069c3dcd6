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
from avi_orch.scheduler import Outcome, Scheduler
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
        """All rounds; round i's evaluation runs beside round i+1's train job (as in A-AVI's rounds)."""
        self.scheduler.run_graph(FlatRounds(self, policies[0] if policies else None))
        return table(self.store, "evaluations", run=self.scheduler.run)


class FlatRounds:
    """The job graph of a whole-task learner: round i's train job continues round i-1's; its plan
    selects the one option; its evaluation needs the plan, and round i+1's training starts beside it."""

    def __init__(self, graph: Flat, previous: str | None) -> None:
        self.graph, self.previous, self.rounds = graph, previous, graph.task.avi.rounds
        self.trained: dict[int, str] = {}
        self.samples = 0  # training's, up to the last round trained (only training counts)

    def start(self) -> list[JobSpec]:
        return [self._train(1, self.previous)]

    def done(self, outcome: Outcome) -> list[JobSpec]:
        spec, i = outcome.spec, outcome.spec.round
        if spec.kind == "train":
            self.samples += int(outcome.meta["samples"])
            self.trained[i] = spec.key
            return [self.graph.spec("plan", {"method": "flat", "round": i}, {}, "", i)]
        if spec.kind == "plan":
            evaluation = self.graph.evaluation(spec, [self.trained[i]], self.samples, i)
            return [evaluation] + ([self._train(i + 1, self.trained[i])] if i < self.rounds else [])
        self.graph.report(spec, self.rounds, outcome.cached)
        return []

    def _train(self, i: int, previous: str | None) -> JobSpec:
        task = self.graph.task
        return self.graph.spec("train", {"source": 0, "target": 1, "learner": task.learner_config(), "round": i,
                                         "start_sampling": task.avi.start_sampling},
                               self.graph.train_inputs(previous, None), option_name(self.graph.names, 0, 1), i)
