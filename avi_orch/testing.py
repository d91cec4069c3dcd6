"""A conformance kit for plug-ins, as Gymnasium's ``check_env`` is for environments.

    >>> from avi_orch.testing import check_family, check_learner
    >>> check_family("rooms", "jobs/four_rooms_tiny.toml")
    >>> check_learner("ars", "jobs/four_rooms_tiny.toml")

Each check runs the member with tiny batches and raises ``ConformanceError`` (one line: the member,
what is wrong, the fix) at the first problem; it returns the list of what it checked. ``avi-orch check``
runs both on a task whose family or learner is a plug-in (``--conformance`` on any task).
"""

from __future__ import annotations

import dataclasses
import json
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from avi_orch.families import FAMILIES, rollouts
from avi_orch.families.base import (
    BASELINE_MEMBERS,
    Family,
    OptionRollouts,
    Problem,
    TaskRollouts,
    missing_members,
)
from avi_orch.learners import LEARNERS
from avi_orch.learners.base import Learner, TrainJob, TrainOutput
from avi_orch.regions import NONE
from avi_orch.store.payloads import PayloadError, check_torch_payload, read_payload, write_payload
from avi_orch.task import Task, load_task

SPEC_KEYS = ("regions", "initial", "goal", "edges", "gamma", "horizon", "option_horizon")


class ConformanceError(AssertionError):
    """A plug-in member that breaks the contract of ``families.base`` or ``learners.base``."""


def _fail(member: str, problem: str, fix: str) -> None:
    raise ConformanceError(f"{member}: {problem}; {fix}")


def _task(task: Task | str | Path) -> Task:
    return task if isinstance(task, Task) else load_task(task)


def _array(member: str, value: Any, shape: tuple[int, ...], kinds: str, finite: bool = True) -> np.ndarray:
    """``value`` as an array of ``shape`` whose dtype kind is one of ``kinds`` (numpy's letters)."""
    if not isinstance(value, np.ndarray):
        _fail(member, f"returned a {type(value).__name__}, not a numpy array", f"return an array of shape {shape}")
    if value.shape != shape:
        _fail(member, f"has shape {value.shape}, not {shape}", "return one row per episode")
    if value.dtype.kind not in kinds:
        _fail(member, f"has dtype {value.dtype}", f"return dtype kind {' or '.join(kinds)}")
    if finite and value.dtype.kind == "f" and not np.isfinite(value).all():
        _fail(member, "holds NaN or infinite values", "return finite numbers")
    return value


class _Zero:
    """An actor that never moves: the rollouts of a policy that learned nothing."""

    def __init__(self, act_dim: int) -> None:
        self.act_dim = act_dim

    def __call__(self, obs: np.ndarray, rows: np.ndarray | None = None) -> np.ndarray:
        return np.zeros((len(obs), self.act_dim))


def check_family(family: Family | str, task: Task | str | Path, n: int = 8, seed: int = 0) -> list[str]:
    """Check a family on one of its tasks: its attributes, the problem spec as JSON data, a ``Problem``
    with no abstract member left, start states, option and task rollouts (shapes, dtypes, bounds, the
    same numbers from the same seed), the edge MDP, and the final-task members its baselines need."""
    task = _task(task)
    fam = FAMILIES.get(family) if isinstance(family, str) else family
    done: list[str] = []
    for attr, kind in (("name", str), ("default_learner", str), ("algorithms", tuple), ("map_module", str)):
        if not isinstance(getattr(fam, attr, None), kind):
            _fail(f"{type(fam).__name__}.{attr}", "is missing or not a " + kind.__name__, "set it on the class")
    if fam.default_learner not in LEARNERS.available():
        _fail(f"{type(fam).__name__}.default_learner", f"{fam.default_learner!r} is not a registered learner",
              f"name one of {', '.join(LEARNERS.available())}")
    done.append("attributes")
    spec = fam.problem_spec(task)
    try:
        json.dumps(spec)
    except (TypeError, ValueError) as exc:
        _fail(f"{type(fam).__name__}.problem_spec", f"is not JSON data ({exc})",
              "return plain dicts, lists and numbers")
    missing = [k for k in SPEC_KEYS if k not in spec]
    if missing:
        _fail(f"{type(fam).__name__}.problem_spec", f"lacks {', '.join(missing)}", "include every key of SPEC_KEYS")
    done.append("problem_spec")
    try:
        problem = fam.problem(json.loads(json.dumps(spec)))
    except TypeError as exc:
        _fail(f"{type(fam).__name__}.problem", f"cannot build the Problem ({exc})", "implement every abstract member")
    name = type(problem).__name__
    for attr in ("obs_dim", "state_dim"):
        if not isinstance(getattr(problem, attr, None), int) or getattr(problem, attr) <= 0:
            _fail(f"{name}.{attr}", "is not a positive int", "set it on the class or in __init__")
    scale = np.asarray(problem.action_scale, dtype=float)
    if scale.ndim != 1 or not len(scale) or not (np.isfinite(scale) & (scale > 0)).all():
        _fail(f"{name}.action_scale", f"is {problem.action_scale!r}", "give a 1-d array of positive bounds")
    done.append("Problem")

    regions = problem.regions
    starts = problem.initial_starts(regions.initial, n, np.random.default_rng(seed))
    # a start sample is a full state or a part the edge MDP's reset completes (the ant: xy), so any
    # width from 1 to state_dim is allowed
    width = starts.shape[1] if isinstance(starts, np.ndarray) and starts.ndim == 2 else 0
    _array(f"{name}.initial_starts", starts, (n, width if 1 <= width <= problem.state_dim else problem.state_dim), "f")
    again = problem.initial_starts(regions.initial, n, np.random.default_rng(seed))
    if not np.array_equal(starts, again):
        _fail(f"{name}.initial_starts", "differs between two calls with the same seed", "draw only from the rng given")
    done.append("initial_starts")

    sim = problem.sim_reset(starts, np.random.default_rng(seed))
    _array(f"{name}.sim_position", problem.sim_position(sim), (n, 2), "f")
    _array(f"{name}.sim_observe", problem.sim_observe(sim, 0), (n, problem.obs_dim), "f")
    moved, crashed = problem.sim_step(sim, np.zeros((n, problem.act_dim)))
    _array(f"{name}.sim_step (collisions)", crashed, (n,), "b")
    if len(moved) != n:
        _fail(f"{name}.sim_step", f"returned {len(moved)} states for {n}", "return one next state per state")
    done.append("simulator")

    source, _, target = problem.options[0]
    zero = _Zero(problem.act_dim)
    ro = problem.option_rollouts(source, target, zero, starts, np.random.default_rng(seed))
    if not isinstance(ro, OptionRollouts):
        _fail(f"{name}.option_rollouts", f"returned a {type(ro).__name__}", "return families.base.OptionRollouts")
    member = f"{name}.option_rollouts"
    _array(f"{member}.final_states", ro.final_states, (n, problem.state_dim), "f")
    steps = _array(f"{member}.steps", ro.steps, (n,), "iu")
    if (steps < 1).any() or (steps > problem.option_horizon + 1).any():
        _fail(f"{member}.steps", f"ranges {steps.min()}..{steps.max()}",
              f"count 1..option_horizon + 1 = {problem.option_horizon + 1} moves per episode")
    final = _array(f"{member}.final_region", ro.final_region, (n,), "iu")
    if (final < NONE).any() or (final >= len(regions)).any():
        _fail(f"{member}.final_region", "holds an index outside the regions", "use a region index or NONE (-1)")
    _array(f"{member}.crashed", ro.crashed, (n,), "b")
    _array(f"{member}.closest", ro.closest, (n,), "f", finite=False)
    ro2 = problem.option_rollouts(source, target, zero, starts, np.random.default_rng(seed))
    if not (np.array_equal(ro.final_states, ro2.final_states) and np.array_equal(ro.steps, ro2.steps)):
        _fail(member, "differs between two calls with the same seed and starts", "draw only from the rng given")
    if type(problem).option_rollouts is not Problem.option_rollouts:  # a fast path keeps the episode rules
        ref = rollouts.option_rollouts(problem, source, target, zero, starts, np.random.default_rng(seed))
        if not (np.array_equal(ro.steps, ref.steps) and np.array_equal(ro.final_region, ref.final_region)
                and np.allclose(ro.final_states, ref.final_states)):
            _fail(member, "ends its episodes elsewhere than the generic rollouts (avi_orch.families.rollouts)",
                  "keep the episode rules of the generic path, or drop the override")
    done.append("option_rollouts")

    choice = np.full(len(regions), -1)
    choice[source] = 0
    tr = problem.task_rollouts([zero], choice, starts, np.random.default_rng(seed))
    if not isinstance(tr, TaskRollouts):
        _fail(f"{name}.task_rollouts", f"returned a {type(tr).__name__}", "return families.base.TaskRollouts")
    _array(f"{name}.task_rollouts.reached", tr.reached, (n,), "b")
    _array(f"{name}.task_rollouts.steps", tr.steps, (n,), "iu")
    _array(f"{name}.task_rollouts.crashed", tr.crashed, (n,), "b")
    done.append("task_rollouts")

    env = problem.edge_env(source, target)
    rng = np.random.default_rng(seed)
    state = env.reset(starts[:1], rng)  # a batch of one episode, as TD3 drives it
    member = type(env).__name__
    obs = np.asarray(env.observe(state, 0))
    if obs.shape != (1, problem.obs_dim):
        _fail(f"{member}.observe", f"has shape {obs.shape}",
              f"return a batch of one observation (1, {problem.obs_dim})")
    state, blocked = env.step(state, np.zeros((1, problem.act_dim)))
    if not isinstance(blocked, (bool, np.bool_)):
        _fail(f"{member}.step", f"returned a {type(blocked).__name__} as the collision", "return (next state, bool)")
    region = env.region(np.asarray(env.observe(state, 1))[0])
    if not isinstance(region, (int, np.integer)) or not NONE <= int(region) < len(regions):
        _fail(f"{member}.region", f"returned {region!r}", "return a region index or NONE (-1)")
    done.append("edge_env")

    for algorithm in BASELINE_MEMBERS:
        if algorithm in fam.algorithms and (gone := missing_members(problem, algorithm)):
            _fail(f"{type(fam).__name__}.algorithms", f"lists {algorithm}, whose final task needs "
                  f"{', '.join(gone)}", f"implement them on {name} or drop {algorithm!r}")
    return done


def check_learner(learner: Learner | str, task: Task | str | Path, budget: int = 3, seed: int = 0) -> list[str]:
    """Check a learner on one edge of a task with a tiny budget: its attributes, a round of training
    (meta, statistics), its state through the store's payload I/O (refused at write if torch cannot
    read it back), the same actions from the stored state, the same state from the same seed, and a
    second round continuing from the first."""
    task = _task(task)
    lrn = LEARNERS.get(learner) if isinstance(learner, str) else learner
    cls = type(lrn).__name__
    for attr, kind in (("name", str), ("budget", str), ("config", type)):
        if not isinstance(getattr(lrn, attr, None), kind):
            _fail(f"{cls}.{attr}", f"is missing or not a {kind.__name__}", "set it on the class")
    fields = {f.name for f in dataclasses.fields(lrn.config)}
    if lrn.budget not in fields:
        _fail(f"{cls}.budget", f"{lrn.budget!r} is not a field of {lrn.config.__name__}", "name the budget field")
    done = ["attributes"]
    problem = FAMILIES.get(task.family).problem(task.problem())
    config: Any = task.learner if type(task.learner) is lrn.config else lrn.config()
    config = dataclasses.replace(config, **{lrn.budget: budget})
    source, _, target = problem.options[0]

    def job(previous: dict[str, Any] | None, carried: dict[str, Any] | None = None) -> TrainJob:
        return TrainJob(problem, source, target, config, lambda k, rng: problem.initial_starts(source, k, rng),
                        np.random.SeedSequence(seed), previous, carried or {})

    out = lrn.train(job(None))
    if not isinstance(out, TrainOutput):
        _fail(f"{cls}.train", f"returned a {type(out).__name__}", "return learners.base.TrainOutput")
    if not isinstance(out.meta.get("samples"), (int, np.integer)) or out.meta["samples"] < 0:
        _fail(f"{cls}.train", "meta['samples'] is missing or not a count", "count the env steps it took")
    if not isinstance(out.stats, pd.DataFrame):
        _fail(f"{cls}.train", "stats is not a DataFrame", "return one row per iteration or episode")
    done.append("train")
    try:
        check_torch_payload(out.state, "the learner state")
    except PayloadError as exc:
        _fail(f"{cls}.train", str(exc), "keep tensors and plain values in the state")
    with tempfile.TemporaryDirectory() as root:
        ref = write_payload(root, "policy", "0" * 32, out.state)
        stored = read_payload(root, ref)
    env, rng = problem.edge_env(source, target), np.random.default_rng(seed)
    obs = np.concatenate([env.observe(env.reset(s[None], rng), 0) for s in problem.initial_starts(source, 4, rng)])
    live, back = lrn.actor(out.state, problem)(obs), lrn.actor(stored, problem)(obs)
    _array(f"{cls}.actor", np.asarray(live), (4, problem.act_dim), "f")
    if not np.allclose(live, back, rtol=0, atol=1e-6):
        _fail(f"{cls}.actor", "acts differently from its state read back from the store",
              "keep all it needs in the state")
    done.append("state round trip")
    again = lrn.train(job(None))
    if not np.allclose(lrn.actor(again.state, problem)(obs), live, rtol=0, atol=1e-6):
        _fail(f"{cls}.train", "gives another policy from the same seed", "draw only from job.seed's streams")
    done.append("determinism")
    missing = [kind for kind in lrn.carried if kind not in out.carried]
    if missing:
        _fail(f"{cls}.train", f"declares carried {', '.join(missing)} but returned none", "return them in carried")
    lrn.train(job(out.state, out.carried))  # the next round, from this round's state and companions
    done.append("second round")
    return done
