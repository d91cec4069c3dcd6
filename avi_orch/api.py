"""The Python API: run a task, query its tables, and act with its hierarchical policy.

    >>> import avi_orch
    >>> task = avi_orch.Task.from_toml("jobs/four_rooms_tiny.toml").replace(**{"avi.rounds": 2})
    >>> run = avi_orch.run(task, store="artifacts")            # resumes when run again
    >>> run.evaluations[["iteration", "samples", "success_rate"]]
    >>> policy = run.policy()                                   # the last round's plan of options
    >>> env = policy.make_env()                                 # gym.make("avi_orch/Rooms-v0", ...)
    >>> obs, _ = env.reset(seed=0); policy.reset()
    >>> obs, reward, terminated, truncated, info = env.step(policy(obs))

``avi_orch.run`` needs no ``if __name__ == "__main__"`` guard: pool workers do not import the calling
script again (see ``avi_orch.scheduler``).
"""

from __future__ import annotations

import signal
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from avi_orch.config import check_number
from avi_orch.executors import interrupts
from avi_orch.families import FAMILIES
from avi_orch.families.base import Actor, Problem
from avi_orch.graph import option_name
from avi_orch.learners import LEARNERS
from avi_orch.planning import plan_path
from avi_orch.runs import RunError, RunRequest, execute_run, run_status
from avi_orch.stages.common import option_choice
from avi_orch.tables import TABLES, ResultStore, open_store
from avi_orch.task import WHOLE_TASK, Task, parse_task


class HierarchicalPolicy:
    """A round's plan of options as one policy acting in the task's Gymnasium env, by the rule of the
    evaluation stage: inside a region where the plan chooses an option it switches to that option;
    between regions it keeps its current one (before the first region: no move). With the task's
    ``evaluation.clock = "option"`` an option observes the steps since its region took over, as the
    evaluation stage gives it (Q23). It remembers the current option and the steps between calls, so
    call ``reset()`` at the start of each episode."""

    def __init__(self, task: Task, problem: Problem, actors: list[Actor], plan: pd.DataFrame, round_: int) -> None:
        self.task, self.problem, self.actors, self.round = task, problem, actors, round_
        self.choice = option_choice(problem, plan)
        self.path = [problem.regions.names[q] for q in
                     plan_path(plan["option"].to_numpy(), problem.edges, problem.regions.initial)]
        self.option_clock = task.evaluation.clock == "option"
        self.reset()

    @property
    def option(self) -> str | None:
        """The edge of the option now running (None before the first region)."""
        if self.current < 0:
            return None
        q, _, t = self.problem.options[self.current]
        return option_name(self.problem.regions.names, q, t)

    def reset(self) -> None:
        self.current, self.owner, self.steps, self.since = -1, -1, 0, 0

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        """The action for one observation of the env."""
        obs = np.asarray(obs, dtype=np.float64)
        if obs.shape != (self.problem.obs_dim,):
            raise ValueError(f"obs: expected one observation of shape ({self.problem.obs_dim},), got {obs.shape}")
        region = int(self.problem.regions.locate(self.problem.obs_position(obs[None]))[0])
        if region >= 0 and self.choice[region] >= 0:
            self.current = int(self.choice[region])
            if region != self.owner:
                self.owner, self.since = region, self.steps
        clock, self.steps = self.steps - self.since, self.steps + 1
        if self.current < 0:
            return np.zeros(self.problem.act_dim)
        seen = self.problem.reclock(obs[None], clock) if self.option_clock else obs[None]
        return np.asarray(self.actors[self.current](seen), dtype=np.float64)[0]

    def predict(self, observation: np.ndarray, state: Any = None, episode_start: Any = None,
                deterministic: bool = True) -> tuple[np.ndarray, None]:
        """Stable-Baselines3's signature; ``episode_start`` true resets the current option."""
        if episode_start is not None and bool(np.asarray(episode_start).any()):
            self.reset()
        return self(observation), None

    def make_env(self, **kwargs: Any) -> Any:
        """The task's final-task Gymnasium env, e.g. ``avi_orch/Rooms-v0`` with the task's layout, regions
        and horizon (``render_mode="rgb_array"`` and other keywords pass through to ``gym.make``)."""
        import gymnasium as gym

        env_id, env_kwargs = FAMILIES.get(self.task.family).gym_env(self.task)
        return gym.make(env_id, **{**env_kwargs, **kwargs})


@dataclass(frozen=True)
class Run:
    """A run in a store: its tables, its status and its policies, all read from the store."""

    store: ResultStore
    name: str

    def __repr__(self) -> str:
        return f"Run({self.name!r}, store={str(self.store.location)!r})"

    @property
    def task(self) -> Task:
        info = self.store.run_info(self.name)
        if info is None:
            raise RunError(f"no run named {self.name!r} in {self.store.location}")
        return parse_task(info["task"], f"{self.name}/task.toml")

    def table(self, name: str) -> pd.DataFrame:
        """One results table of this run (docs/TABLES.md), e.g. ``"evaluations"``, ``"training"``."""
        return self.store.table(name, run=self.name)

    def tables(self) -> dict[str, pd.DataFrame]:
        """Every results table of this run, by name."""
        return {name: self.table(name) for name in TABLES if name != "runs"}

    @property
    def evaluations(self) -> pd.DataFrame:
        return self.table("evaluations")

    def status(self) -> str:
        """The report ``avi-orch status`` prints."""
        return run_status(self.store, self.name)

    def policy(self, round: int | None = None) -> HierarchicalPolicy:
        """The hierarchical policy of a round (default: the last planned one)."""
        task = self.task
        if task.algorithm in WHOLE_TASK:
            raise RunError(f"run {self.name!r} is a {task.algorithm} run: it has no plan of options to act with")
        plans = self.table("plans")
        if plans.empty:
            raise RunError(f"run {self.name!r} has no plan yet")
        last = int(plans.iteration.max())
        round_ = last if round is None else round
        plan = plans[plans.iteration == round_]
        if plan.empty:
            raise RunError(f"round={round!r}: run {self.name!r} has rounds 1..{last}")
        refs = self.store.run_refs(self.name)
        # the options of that round (a transfer run's reused options are round-0 "option" refs)
        keys = refs[refs.stage.isin(["train", "option"]) & refs["round"].isin([round_, 0])].set_index("edge")["key"]
        problem = FAMILIES.get(task.family).problem(task.problem())
        learner = LEARNERS.get(task.learner_kind)
        names = problem.regions.names
        missing = [option_name(names, q, t) for q, _, t in problem.options if option_name(names, q, t) not in keys]
        if missing:
            raise RunError(f"run {self.name!r} round {round_}: no trained option for {', '.join(missing)}")
        actors = [learner.actor(self.store.read(keys[option_name(names, q, t)]), problem)
                  for q, _, t in problem.options]
        return HierarchicalPolicy(task, problem, actors, plan.reset_index(drop=True), round_)


def run(task: Task | str | Path, store: str | Path = "artifacts", *, name: str | None = None,
        workers: int | None = None, force: bool = False, progress: bool = True,
        tensorboard: str | Path | None = None, results_data: str | Path | None = None) -> Run:
    """Run ``task`` (a ``Task`` or a task file's path) to completion in ``store``, as ``avi-orch run``
    does: running it again resumes, and finished jobs are store lookups. ``workers``: processes (default
    one per core; 0 runs every job in this process). ``progress``: print the per-round lines.
    ``tensorboard``: a folder for TensorBoard scalars, written as the jobs finish; ``results_data``: an
    experiment folder the run's tables are exported into after each round (both ``avi_orch.tracking``)."""
    if not isinstance(task, Task):
        task = Task.from_toml(task)
    if workers is not None:
        check_number(workers, "workers", {"ge": 0, "le": 1024}, whole=True)
    result_store = open_store(store, create=True)
    result_store.clean_tmp()
    request = RunRequest(task, result_store, name, workers=workers, force=force,
                         tensorboard=None if tensorboard is None else str(tensorboard),
                         results_data=None if results_data is None else str(results_data))
    with interrupts(signal.SIGINT):  # Ctrl-C as ever, but not where it would crash numba (executors.interrupt)
        run_name, _ = execute_run(request, print if progress else _quiet)
    return Run(result_store, run_name)


def load_run(store: str | Path, name: str) -> Run:
    """A run already in ``store``, by name (``avi-orch runs`` lists them)."""
    result_store = open_store(store, readonly=True)
    if result_store.run_info(name) is None:
        runs = list(result_store.runs_table().run)
        listed = ", ".join(runs[:10]) + (f" and {len(runs) - 10} more" if len(runs) > 10 else "")
        raise RunError(f"no run named {name!r} in {store}; runs: {listed or 'none'}")
    return Run(result_store, name)


def _quiet(line: str) -> None:
    pass


__all__ = ["HierarchicalPolicy", "Run", "load_run", "run"]
