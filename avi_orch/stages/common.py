"""What every stage shares: the job description, its inputs, its problem and its options.

A ``JobSpec`` is a stage, the key and identity of the artifact it produces, a JSON config and the
refs of its input artifacts. A stage function runs in a worker process: it reads its inputs
(checksums verified), computes, and returns its payload; ``avi_orch.stages.execute`` writes it.
"""

from __future__ import annotations

import json
import os
import time
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from avi_orch.families import FAMILIES
from avi_orch.families.base import Actor, Problem, StartStates
from avi_orch.learners import LEARNERS
from avi_orch.learners.base import Learner
from avi_orch.store.payloads import ArtifactRef, read_payload


@dataclass
class JobSpec:
    kind: str  # a stage name (see ``avi_orch.stages.STAGES``)
    key: str  # the output's store key: identity + code fingerprint
    identity: str  # what the job computes from what; seeds its random streams
    root: str
    config: dict[str, Any]
    inputs: dict[str, Any] = field(default_factory=dict)  # name -> ArtifactRef | list[ArtifactRef] | None
    family: str = "rooms"
    learner: str = ""
    edge: str = ""
    round: int = 0
    attempt: int = 1
    checkpoint_every: int = 0  # iteration-based learners: iterations between checkpoints; not in the key
    checkpoint_steps: int = 0  # step-based learners: env steps between checkpoints; not in the key

    @property
    def seed(self) -> np.random.SeedSequence:
        """Every random stream derives from the task seed and the job's identity (fixes Q16)."""
        return np.random.SeedSequence([int(self.config["seed"]), int(self.identity[:16], 16)])

    @property
    def checkpoint(self) -> Path:
        """The stem of the job's within-job checkpoints (learners add their suffixes)."""
        return Path(self.root) / "checkpoints" / self.key

    @property
    def progress_file(self) -> Path:
        return Path(self.root) / "progress" / f"{self.key}.json"


@dataclass
class StageOutput:
    payload: pd.DataFrame | dict[str, Any]
    meta: dict[str, Any]  # at least "samples": env steps counted for the x-axis (facts §7.1)
    companions: dict[str, Any] = field(default_factory=dict)  # kind -> payload written beside the output


@lru_cache(maxsize=8)
def _problem(family: str, blob: str) -> Problem:
    return FAMILIES.get(family).problem(json.loads(blob))


def problem_of(spec: JobSpec) -> Problem:
    """The job's ``Problem``, cached per process (building an ant maze compiles a MuJoCo model)."""
    return _problem(spec.family, json.dumps(spec.config["problem"], sort_keys=True))


def learner_of(spec: JobSpec) -> Learner:
    return LEARNERS.get(spec.learner)


# This process's recent tables (D, the ADP, the plan) by store key, as with the options below: the next
# stage of a round, or the next round's train jobs, often run where the table was made or last read.
_TABLES: OrderedDict[str, pd.DataFrame] = OrderedDict()
TABLES_KEPT = 16


def remember_table(key: str, frame: pd.DataFrame) -> None:
    _TABLES[key] = frame
    _TABLES.move_to_end(key)
    while len(_TABLES) > TABLES_KEPT:
        _TABLES.popitem(last=False)


def load(root: str, ref: ArtifactRef | None) -> Any:
    """An input payload, checksum verified when read; a table this process has seen comes from memory
    (a copy: stages may change what they load)."""
    if ref is None:
        return None
    if ref.format != "parquet":
        return read_payload(root, ref)
    frame = _TABLES.get(ref.key)
    if frame is None:
        frame = read_payload(root, ref)
    remember_table(ref.key, frame)
    return frame.copy()


# This process's recent option states by store key: estimate, collect and evaluate read all options of
# a round, which a worker has mostly just trained or read (a store key names one content, always).
_OPTIONS: OrderedDict[str, dict[str, Any]] = OrderedDict()
OPTIONS_KEPT = 128


def remember_option(key: str, state: dict[str, Any]) -> None:
    _OPTIONS[key] = state
    _OPTIONS.move_to_end(key)
    while len(_OPTIONS) > OPTIONS_KEPT:
        _OPTIONS.popitem(last=False)


def option_state(root: str, ref: ArtifactRef) -> dict[str, Any]:
    """An option's learner state, read (checksum verified) only when this process has not seen it."""
    state = _OPTIONS.get(ref.key)
    if state is None:
        state = load(root, ref)
    remember_option(ref.key, state)
    return state


def actors(spec: JobSpec, problem: Problem) -> list[Actor]:
    """The options (one per edge, in option order) of the job's ``policies`` input. Learners build
    actors without changing the state they are given, so states are shared through the cache."""
    learner = learner_of(spec)
    return [learner.actor(option_state(spec.root, ref), problem) for ref in spec.inputs["policies"]]


def state_columns(distribution: pd.DataFrame) -> list[str]:
    """The state columns s0, s1, ... of a distribution table (2 for the rooms, an observation for the ant)."""
    return [c for c in distribution.columns if c[0] == "s" and c[1:].isdigit()]


def start_states(spec: JobSpec, problem: Problem) -> StartStates:
    """Start-state samplers from the job's distribution D (its ``distribution`` input; none in round 1)."""
    distribution = load(spec.root, spec.inputs.get("distribution"))
    states: dict[int, np.ndarray] = {}
    if distribution is not None and len(distribution):
        index = {n: i for i, n in enumerate(problem.regions.names)}
        columns = state_columns(distribution)
        for name, group in distribution.groupby("region", sort=False):
            states[index[name]] = group[columns].to_numpy()
    return StartStates(problem, states, spec.config["start_sampling"])


def distribution_frame(old: pd.DataFrame | None, new: dict[int, np.ndarray], names: list[str], round_: int,
                       dim: int) -> pd.DataFrame:
    """D_{i+1} = D_i ∪ new_i as a table: region, s0..s{dim-1}, added (the round a state came in)."""
    columns = [f"s{k}" for k in range(dim)]
    rows = [pd.DataFrame({"region": names[q], **dict(zip(columns, s.T, strict=True)), "added": round_})
            for q, s in new.items() if len(s)]
    parts = ([old] if old is not None else []) + rows
    if parts:
        return pd.concat(parts, ignore_index=True)
    return pd.DataFrame({"region": pd.Series(dtype=str), **{c: pd.Series(dtype=float) for c in columns},
                         "added": pd.Series(dtype=np.int64)})


def option_index(problem: Problem) -> dict[tuple[int, int], int]:
    """(region, out-edge index) -> the option's index in the option list."""
    return {(q, j): o for o, (q, j, _) in enumerate(problem.options)}


def option_choice(problem: Problem, plan_df: pd.DataFrame) -> np.ndarray:
    """Index into the option list of the option the plan chooses in each region (-1: none)."""
    index = option_index(problem)
    return np.array([index.get((q, int(j)), -1) for q, j in enumerate(plan_df["option"])])


def progress_reporter(spec: JobSpec, every: float = 1.0):
    """``report(make_record, now)``: writes ``make_record()`` to the job's progress file at most once
    per ``every`` seconds (always when ``now``), for the coordinator to show; a job shorter than that
    writes none. It never affects the job's numbers."""
    last = [time.monotonic()]

    def report(make_record: Callable[[], dict[str, Any]], now: bool = False) -> None:
        t = time.monotonic()
        if not now and t - last[0] < every:
            return
        last[0] = t
        path = spec.progress_file
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(f".{os.getpid()}.tmp")
        tmp.write_text(json.dumps(make_record()))
        os.replace(tmp, path)

    return report
