"""What a learner gives the pipeline: the interface every option learner implements.

A learner trains one edge's option for one A-AVI round (facts §4.2 step 2) in the edge's training
MDP of any family whose spaces it supports, continuing from the state it left in the previous
round. It owns its within-job checkpoints (so a killed job resumes bit-identically), reports its
progress, returns per-iteration training statistics, and turns a stored state into an ``Actor``.
"""

from __future__ import annotations

import io
from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import pandas as pd

from avi_orch.families.base import Actor, Problem, StartSampler, TaskRollouts
from avi_orch.store.payloads import read_checked, write_checked


@dataclass(frozen=True)
class StopRule:
    """Adaptive budgets (``avi.stop_success``): end an option's round once the success rate of its last
    ``window`` training rollouts (ARS: the perturbed rollouts of its last iterations; TD3: episodes) is
    at least ``success``. ``prior`` is the success of its estimation rollouts from D in the previous
    round (None in round 1); below ``success`` the option trains its whole budget."""

    success: float
    window: int
    prior: float | None = None

    def allows_stop(self) -> bool:
        return self.prior is None or self.prior >= self.success

    def reached(self, recent: np.ndarray) -> bool:
        """Whether the success flags of the recent rollouts (newest last) meet the rule."""
        return self.allows_stop() and len(recent) >= self.window and float(recent[-self.window:].mean()) >= self.success


@dataclass
class TrainJob:
    """One edge's training for one round, as a learner sees it."""

    problem: Problem
    source: int
    target: int
    config: Any  # the learner's config dataclass
    starts: StartSampler  # start states from D_source
    seed: np.random.SeedSequence  # the job's own random stream (Q16 fix)
    previous: dict[str, Any] | None  # the learner's state after the previous round (None in round 1)
    carried: dict[str, Any] = field(default_factory=dict)  # the previous round's companions, by kind
    checkpoint: Path | None = None  # where within-job checkpoints go (stem; a learner adds suffixes)
    checkpoint_iterations: int = 0  # iteration-based learners: iterations between checkpoints (0: none)
    checkpoint_steps: int = 0  # step-based learners: env steps between checkpoints (0: none)
    # progress for the coordinator: report(make_record, now) writes make_record() at most once a second
    # (always when ``now``); the record is only built when it is written, so calling it is cheap
    report: Callable[[Callable[[], dict[str, Any]], bool], None] = lambda make_record, now=False: None
    stop: StopRule | None = None  # adaptive budgets; None: train the whole budget (the paper)

    def checkpoint_files(self, *suffixes: str) -> list[Path]:
        assert self.checkpoint is not None
        return [self.checkpoint.with_suffix(s) for s in suffixes]


@dataclass
class TrainOutput:
    state: dict[str, Any]  # the learner's state after this round (a torch payload)
    meta: dict[str, Any]  # at least "samples": counted env steps (facts §7.1)
    stats: pd.DataFrame  # one row per iteration or episode: the training statistics table
    carried: dict[str, Any] = field(default_factory=dict)  # companions the next round reads (kind -> payload)


class Learner(ABC):
    """An option learner. Register one in ``avi_orch.learners``."""

    name: ClassVar[str]
    budget: ClassVar[str]  # the config field that is a round's budget (ARS: "iterations", TD3: "steps")
    config: ClassVar[type]  # the ``[learner]`` table's schema (see ``avi_orch.config``)
    carried: ClassVar[tuple[str, ...]] = ()  # companion kinds handed from round to round
    prunable: ClassVar[tuple[str, ...]] = ()  # companions ``gc --replays`` may prune once superseded

    @abstractmethod
    def train(self, job: TrainJob) -> TrainOutput:
        """Continue training ``job``'s option for one round (resuming from its checkpoint if any)."""

    @abstractmethod
    def actor(self, state: dict[str, Any], problem: Problem) -> Actor:
        """The option as a batched policy, from a state ``train`` returned."""

    def task_rollouts(self, states: list[dict[str, Any]], problem: Problem, starts: np.ndarray,
                      rng: np.random.Generator) -> TaskRollouts | None:
        """The final task run by the learner itself, for a policy that keeps its own memory between
        steps (SpectRL's monitor); None (the default): the family runs the options as actors."""
        return None

    def config_dict(self, config: Any) -> dict[str, Any]:
        """The config as JSON data (part of the train jobs' identities)."""
        return asdict(config)

    def config_from(self, data: dict[str, Any]) -> Any:
        return self.config(**{k: tuple(v) if isinstance(v, list) else v for k, v in data.items()})


def save_atomically(path: Path, write: Callable[[Any], None]) -> None:
    """Write a checkpoint file whole or not at all, with its checksum (``store.payloads.write_checked``)."""
    write_checked(path, write)


def load_checkpoint(path: Path) -> dict[str, Any] | None:
    """A torch checkpoint (``weights_only``), or None when it is missing or damaged (it is removed:
    a damaged checkpoint only costs the work since the job started)."""
    body = read_checked(path)
    if body is None:
        return None
    import torch  # here: a command that loads no learner state never pays torch's import

    try:
        return torch.load(io.BytesIO(body), weights_only=True)
    except Exception:
        path.unlink(missing_ok=True)
        return None


def load_arrays(path: Path) -> dict[str, np.ndarray] | None:
    """A checkpoint of numpy arrays (npz, no pickles), or None when it is missing or damaged (removed)."""
    body = read_checked(path)
    if body is None:
        return None
    try:
        with np.load(io.BytesIO(body), allow_pickle=False) as arrays:
            return dict(arrays)
    except Exception:
        path.unlink(missing_ok=True)
        return None
    import torch  # here: a command that loads no learner state never pays torch's import

    try:
        return torch.load(path, weights_only=True)
    except Exception:
        path.unlink(missing_ok=True)
        return None
