"""Task files: one TOML file per task (docs/TASKS.md documents every field).

A task is data first: ``task_from_dict`` validates a parsed TOML document completely before any job
runs, so ``avi-orch sweep`` builds tasks by changing the dict, never the text. The environment
tables (``[env]``, ``[regions]``, ``[edges]``) belong to the task's family (``env.kind``); the
learner table to its learner (``learner.kind``, by default the family's). Every problem is a
``TaskError`` whose one-line message names the field and the fix.
"""

from __future__ import annotations

import copy
import hashlib
import json
import tomllib
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import tomli_w

from avi_orch.baselines.specs import spec_of
from avi_orch.config import (
    MAX_TASK_BYTES,
    ConfigError,
    Need,
    as_table,
    build,
    check_keys,
    check_memory,
    check_name,
    check_number,
    check_task_size,
    check_task_text,
    factor,
    machine_memory,
    need,
    setting,
    shown,
)
from avi_orch.families import FAMILIES
from avi_orch.families.base import Spaces, missing_members
from avi_orch.learners import LEARNERS
from avi_orch.regions import Edges, RegionSet, reachable

TaskError = ConfigError  # the name the rest of the package and its users know
ALGORITHMS = ("a-avi", "r-avi", "flat", "spectrl", "hiro")
WHOLE_TASK = ("flat", "spectrl", "hiro")  # baselines with one policy for the whole task (baselines.flat's graph)
OWN_LEARNER = {"spectrl": "spectrl", "hiro": "hiro"}  # baselines that are not options: their learner is theirs
TOP_LEVEL = {"name", "seed", "algorithm", "env", "regions", "edges", "learner", "avi", "ravi", "evaluation"}
# Upper bounds, far above any sane setting, so that a slip (1e12 sweeps, 1e9 rounds) is refused by name instead
# of a plan job that never ends or a coordinator that runs out of memory; the memory estimate checks the rest.
MAX_ROUNDS = 10_000
MAX_ROLLOUTS = 1_000_000
MAX_SWEEPS = 100_000
MAX_BOUND_SAMPLES = 10_000


@dataclass(frozen=True)
class AVIConfig:
    # le: the coordinator keeps per-round structures for every round (graph.Rounds)
    rounds: int = setting(30, "A-AVI rounds.", gt=0, le=MAX_ROUNDS)
    alternation: bool = setting(True, "Walk the plan to re-estimate the start distributions D (false: the "
                                      "ablation, §4.7).")
    start_sampling: str = setting("centre", "Start states of a region while its D is empty: the 1×1 square at "
                                            "its centre, or uniform over non-initial regions (the ablation).",
                                  choices=("centre", "uniform"))
    collect_rollouts: int = setting(200, "Plan-walk rollouts per plan edge per round.", gt=0, le=MAX_ROLLOUTS)
    estimate_rollouts: int = setting(50, "Rollouts per option for R, and again for P (separate, as the code).",
                                     gt=0, le=MAX_ROLLOUTS)
    shared_estimate_rollouts: bool = setting(False, "Estimate R and P from the same `estimate_rollouts` "
                                                    "rollouts (half the estimation samples; the code draws "
                                                    "two sets).")
    stop_success: float = setting(0.0, "Adaptive budgets: an option ends its round once the success of its last "
                                        "`stop_window` training rollouts (and of its last estimation) is at least "
                                        "this; 0: never (the paper).", ge=0, le=1)
    stop_scope: str = setting("option", "With `stop_success`: what it is the target of. `\"option\"`: each option's "
                                        "own success; `\"task\"`: the plan's, so each of the L options on the last "
                                        "plan stops only at `stop_success ** (1 / L)` (options off the plan at "
                                        "`stop_success`).", choices=("option", "task"))
    stop_window: int = setting(100, "Training rollouts (ARS) or episodes (TD3) the stop rule looks back over.", gt=0,
                               le=MAX_ROLLOUTS)
    reallocate: bool = setting(True, "With `stop_success`: the budget options leave unused goes to options still "
                                     "learning next round, those on the plan first (at most one budget extra each).")
    reallocate_order: str = setting("plan", "With `reallocate`: which of the plan's options still learning get the "
                                            "unused budget first: in plan order, or the weakest first (lowest "
                                            "estimated success, ties in plan order).",
                                    choices=("plan", "weakest"))
    train_chunks: int = setting(1, "Split each option's round of training into this many chained jobs, each with "
                                   "its share of the budget, so that a worker freed by one edge takes up the next "
                                   "piece of another (more edges than workers keep every core busy); 1: one job "
                                   "(the paper); at most the learner's budget (`iterations`, `steps`).",
                         gt=0, le=1000)
    pipelined: bool = setting(False, "Run the rounds as one job graph without a barrier: an edge's round i+1 "
                                     "starts once its round i is trained, from the D that round i-1's collect "
                                     "made, so the estimate, plan, collect and evaluation of round i run beside "
                                     "round i+1's training; false: every round waits for the previous one's "
                                     "collect (the paper).")
    vi_sweeps: int = setting(500, "Value-iteration sweeps.", gt=0, le=MAX_SWEEPS)
    vi_tolerance: float = setting(0.0, "Stop value iteration when the sup-norm change is below this "
                                       "(0: always `vi_sweeps`, as the code).", ge=0)
    v_min: float = setting(-1.0, "Lower clip of every region's value in value iteration (values start at 0).")


@dataclass(frozen=True)
class RAVIConfig:
    bound_states: int = setting(10, "Start states sampled from D per option (§5.1).", gt=0, le=MAX_BOUND_SAMPLES)
    bound_rollouts: int = setting(10, "Rollouts per start state, for R and again for P.", gt=0,
                                  le=MAX_BOUND_SAMPLES)
    vi_sweeps: int = setting(500, "Robust value-iteration sweeps.", gt=0, le=MAX_SWEEPS)
    vi_tolerance: float = setting(1e-10, "Sup-norm change of V_low and V_up that ends robust value iteration.",
                                  ge=0)
    v_min: float = setting(-1.0, "Lower clip of V_low and V_up in robust value iteration (they start at 0).")


@dataclass(frozen=True)
class EvalConfig:
    episodes: int = setting(500, "Final-task episodes per evaluation (own seeded stream, not counted).", gt=0,
                            le=MAX_ROLLOUTS)
    clock: str = setting("option", "The time an option observes in the final task (the ant's 0.001·t): "
                                   "`\"option\"`, the steps since it took over, as in its training and "
                                   "estimation (fixes Q23); `\"episode\"`, the steps since the episode began "
                                   "(the reference).", choices=("option", "episode"))


@dataclass
class Task:
    name: str
    seed: int
    algorithm: str
    family: str  # env.kind
    env: Any  # the family's description of the environment (a rooms ``RoomsEnvironment``, an ant env config)
    regions: RegionSet
    edges: Edges
    horizon: int
    option_horizon: int
    gamma: float
    learner_kind: str
    learner: Any  # the learner's config dataclass
    avi: AVIConfig = field(default_factory=AVIConfig)
    ravi: RAVIConfig = field(default_factory=RAVIConfig)
    evaluation: EvalConfig = field(default_factory=EvalConfig)
    document: dict[str, Any] = field(default_factory=dict)  # the parsed TOML the task was built from
    source_text: str = ""  # stored with the run; resuming reads it again

    @property
    def initial(self) -> int:
        return self.regions.initial

    @property
    def goal(self) -> int:
        return self.regions.goal

    def problem(self) -> dict[str, Any]:
        """What the environments of every job depend on (part of every job's identity)."""
        return FAMILIES.get(self.family).problem_spec(self)

    def learner_config(self) -> dict[str, Any]:
        return LEARNERS.get(self.learner_kind).config_dict(self.learner)

    def resolved(self) -> dict[str, Any]:
        return {
            "name": self.name, "seed": self.seed, "algorithm": self.algorithm, "family": self.family,
            "problem": self.problem(), "learner_kind": self.learner_kind, "learner": self.learner_config(),
            "avi": asdict(self.avi), "ravi": asdict(self.ravi), "evaluation": asdict(self.evaluation),
        }

    def content_hash(self) -> str:
        """Hash of the resolved task (not the file's text): comments and layout of the file do not count."""
        return hashlib.sha256(json.dumps(self.resolved(), sort_keys=True).encode()).hexdigest()[:16]

    @classmethod
    def from_toml(cls, path: str | Path) -> Task:
        """The task of a TOML task file (as ``avi-orch run`` reads it)."""
        return load_task(path)

    @classmethod
    def from_dict(cls, document: dict[str, Any]) -> Task:
        """The task of a document laid out as a task file, e.g. ``{"name": ..., "env": {...}, ...}``."""
        if not isinstance(document, dict):
            raise TaskError(f"Task.from_dict: give a dict laid out as a task file, not {type(document).__name__}")
        return task_from_dict(document, "Task.from_dict")

    def replace(self, **settings: Any) -> Task:
        """This task with fields set by the CLI's dotted names: ``task.replace(seed=3)``,
        ``task.replace(**{"avi.rounds": 5, "learner.iterations": 100})`` (as ``--set avi.rounds=5``)."""
        return task_from_dict(set_fields(self.document, settings), f"{self.name} with replace()")


def task_from_dict(raw: dict[str, Any], origin: str = "<task>", text: str | None = None) -> Task:
    """A validated task from a parsed TOML document (``text``: its source, else the document dumped)."""
    check_keys(raw, "", TOP_LEVEL)
    if "name" not in raw:
        raise TaskError("name: missing; give the task a name, e.g. name = \"nine-rooms\"")
    name = check_name(raw["name"], "name")
    seed = int(check_number(raw.get("seed", 0), "seed", {"ge": 0}, whole=True))
    algorithm = raw.get("algorithm", "a-avi")
    if algorithm not in ALGORITHMS:
        raise TaskError(f"algorithm: unknown algorithm {algorithm!r}; choose one of {', '.join(ALGORITHMS)}")
    env = as_table(raw.get("env", {}), "env.")
    kind = env.get("kind", "rooms")
    if not isinstance(kind, str) or kind not in FAMILIES.available():
        raise TaskError(f"env.kind: {kind!r} is not supported; choose one of "
                        + ", ".join(f'"{k}"' for k in FAMILIES.available()))
    family = FAMILIES.get(kind)
    if algorithm not in family.algorithms:
        raise TaskError(f"algorithm: {kind} tasks support {', '.join(family.algorithms)} only; "
                        f"write algorithm = \"{family.algorithms[0]}\"")
    if "ravi" in raw and "r-avi" not in family.algorithms:
        raise TaskError(f"ravi: {kind} tasks do not support R-AVI; remove the [ravi] table")
    section = family.parse(raw)
    regions, edges = section.regions, section.edges
    flat = regions.first_flat()
    if flat is not None:  # any family's regions, the goal included: a box with no interior is never entered
        region = regions.regions[flat[0]]
        raise TaskError(f"regions: {region.name} has no extent on dimension {region.dims[flat[1]]} (low "
                        f"{region.low[flat[1]]:g}, high {region.high[flat[1]]:g}); a region needs high > low on "
                        "every dimension")
    if edges[regions.goal]:
        bad = regions.names[edges[regions.goal][0]]
        raise TaskError(f"edges: the goal region {regions.names[regions.goal]} has an out-edge (to {bad}); "
                        "the goal is a sink, remove its edges")
    if regions.goal not in reachable(edges, regions.initial):
        raise TaskError(f"edges: no path from the initial region {regions.names[regions.initial]} to the goal "
                        f"{regions.names[regions.goal]}; add edges")
    learner_raw = dict(as_table(raw.get("learner", {}), "learner."))
    learner_kind = learner_raw.pop("kind", OWN_LEARNER.get(algorithm, family.default_learner))
    if not isinstance(learner_kind, str) or learner_kind not in LEARNERS.available():
        raise TaskError(f"learner.kind: unknown learner {learner_kind!r}; choose one of "
                        + ", ".join(f'"{k}"' for k in LEARNERS.available()))
    for own in OWN_LEARNER.values():  # SpectRL and HIRO learn the whole task, not options
        if algorithm == own and learner_kind != own:
            raise TaskError(f"learner.kind: algorithm = \"{own}\" trains with its own learner, not "
                            f"{learner_kind!r}; remove learner.kind (or write kind = \"{own}\")")
        if learner_kind == own and algorithm != own:
            raise TaskError(f"learner.kind: \"{own}\" goes with algorithm = \"{own}\" only (this task's is "
                            f"{algorithm!r}); choose {family.default_learner!r}")
    learner = build(LEARNERS.get(learner_kind).config, learner_raw, "learner.")
    if learner_kind == "hiro" and not family.blocked_moves and learner.env_variant != "avi":
        raise TaskError(f"learner.env_variant: {kind} tasks have no blocked moves; \"hiro\" is HIRO's rooms, "
                        "write env_variant = \"avi\" or remove it")
    if learner_kind == "spectrl":  # the reference's spec of a built-in layout, made explicit (job identity)
        learner = replace(learner, spec=spec_of(learner.spec, section.built_in))
    avi = build(AVIConfig, raw.get("avi", {}), "avi.")
    budget = getattr(LEARNERS.get(learner_kind), "budget", "")
    total, every = getattr(learner, budget, None), getattr(learner, "train_every", 1)
    if algorithm not in WHOLE_TASK and isinstance(total, int) and avi.train_chunks > total // every:
        # a chunk's share of the round's budget would be 0 (or, for TD3, fewer steps than one train step
        # needs: each chunk counts its steps from 0): jobs that train nothing, by the thousand
        most = f"learner.{budget} ({total})" if every == 1 else \
            f"learner.{budget} / learner.train_every ({total // every})"
        raise TaskError(f"avi.train_chunks: must be <= {most} (got {avi.train_chunks}); each chunk trains a share "
                        f"of the round's {budget}")
    if text is None:  # a document built from data (sweeps, --set) is stored as this text and parsed again on resume
        try:
            text = tomli_w.dumps(raw)
        except TypeError as exc:  # a value TOML has no type for (a numpy number, a Path, None)
            raise TaskError(f"{origin}: {exc}; give plain str, int, float, bool, list and dict values") from None
        check_task_size(len(text.encode("utf-8", "surrogatepass")), origin)
    task = Task(name=name, seed=seed, algorithm=algorithm, family=kind, env=section.env, regions=regions,
                edges=edges, horizon=section.horizon, option_horizon=section.option_horizon, gamma=section.gamma,
                learner_kind=learner_kind, learner=learner,
                avi=avi, ravi=build(RAVIConfig, raw.get("ravi", {}), "ravi."),
                evaluation=build(EvalConfig, raw.get("evaluation", {}), "evaluation."), document=raw,
                source_text=text)
    spaces = family.spaces(section)
    if algorithm == "flat":  # its one option runs the whole final task (baselines.flat)
        spaces = replace(spaces, option_horizon=section.horizon)
    check_memory(job_memory(task, spaces), memory_limit())
    if not type(family).__module__.startswith("avi_orch."):
        # a plug-in family's Problem is built here once, so that a missing member is one line now
        # rather than a worker's traceback in the first job
        try:
            problem = family.problem(task.problem())
        except TypeError as exc:
            raise TaskError(f"env.kind: the {kind} family cannot make its Problem ({exc}); implement them "
                            "(docs/ARCHITECTURE.md, \"Adding a family\")") from None
        missing = missing_members(problem, algorithm)
        if missing:
            members = ", ".join(f"Problem.{m}" for m in missing)
            raise TaskError(f"algorithm: {algorithm} needs {members}, which the {kind} family does not implement; "
                            "use algorithm = \"a-avi\"")
    return task


def memory_limit() -> int:
    """The most memory one job may need: this machine's (a function, so that tests can lower it)."""
    return machine_memory()


# The coordinator's bookkeeping (graph.Rounds: one job graph of every round): per train job, its key in
# ``chunk_of`` and its outcome in the scheduler; per option and round, its slot in ``trained`` and its merged meta.
BYTES_PER_TRAIN_JOB = 250
BYTES_PER_OPTION_ROUND = 700


def job_memory(task: Task, spaces: Spaces) -> dict[str, list[Need]]:
    """Estimated big allocations of each kind of job the task makes ("a train job" -> its needs, in bytes),
    from the settings alone: the learner's own (its config's ``memory``), the rollout batches of the
    estimate, collect and evaluate jobs, the start distribution D at its final size (every round's plan
    walk adds to it), the ADP, and the coordinator's per-round state. Deliberately on the high side:
    an estimate above the machine's memory is a task whose jobs would die mid-run."""
    learner, avi, ravi = task.learner, task.avi, task.ravi
    jobs: dict[str, list[Need]] = {"a train job": learner.memory(spaces) if hasattr(learner, "memory") else []}
    width = sum(getattr(learner, "hidden", ()))
    episode = 8 * (4 * spaces.state + 2 * spaces.obs + 2 * spaces.act + 8 + 2 * width)  # a batch's arrays, a row
    episodes = factor(task.evaluation, "episodes", "evaluation.")
    jobs["an evaluate job"] = [need(task.evaluation.episodes * episode, episodes)]
    if task.algorithm in WHOLE_TASK:
        return jobs
    options, k = sum(map(len, task.edges)), len(task.regions) + 1
    # P (options × regions + 1) as the planner holds it and as its long table; R-AVI's bounds hold two of each
    adp = Need((4 if task.algorithm == "r-avi" else 3) * options * k * 8, "edges", f"{options} options, {k} regions")
    jobs["a plan job"] = [adp]
    n = 2 * ravi.bound_states * ravi.bound_rollouts if task.algorithm == "r-avi" else 2 * avi.estimate_rollouts
    rollouts = need(n * episode, factor(avi, "estimate_rollouts", "avi."), factor(ravi, "bound_states", "ravi."),
                    factor(ravi, "bound_rollouts", "ravi."))
    jobs["an estimate job"] = [rollouts, adp]
    if avi.alternation:  # D: each round's plan walk adds at most collect_rollouts states per region it visits
        rows = avi.rounds * avi.collect_rollouts * min(k - 2, options)
        d = need(2 * rows * (spaces.state + 2) * 8, factor(avi, "collect_rollouts", "avi."),
                 factor(avi, "rounds", "avi."))
        jobs["a train job"].append(d)  # it samples its start states from D
        jobs["an estimate job"].append(d)
        jobs["a collect job"] = [need(avi.collect_rollouts * episode, factor(avi, "collect_rollouts", "avi.")), d]
    per_round = options * (avi.train_chunks * BYTES_PER_TRAIN_JOB + BYTES_PER_OPTION_ROUND)  # kept to the end
    jobs["the run's coordinator"] = [need(avi.rounds * per_round, factor(avi, "rounds", "avi."),
                                          factor(avi, "train_chunks", "avi."))]
    return jobs


def parse_task(text: str, origin: str = "<task>") -> Task:
    check_task_text(text, origin)  # before tomllib, which is quadratic in a long dotted key
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise TaskError(f"{origin}: not valid TOML ({exc})") from None
    except RecursionError:
        raise TaskError(f"{origin}: not valid TOML (nested too deeply)") from None
    return task_from_dict(raw, origin, text)


def load_task(path: str | Path) -> Task:
    path = Path(path)
    try:
        with path.open("rb") as f:
            body = f.read(MAX_TASK_BYTES + 1)  # no more: a huge file (or /dev/zero) is refused unread
            if len(body) > MAX_TASK_BYTES:  # a file's size is its stat's; a stream's is unknown
                regular = path.is_file()
                check_task_size(max(path.stat().st_size, len(body)) if regular else len(body), str(path), not regular)
        text = body.decode("utf-8")
    except UnicodeDecodeError:
        raise TaskError(f"{path}: the task file is not UTF-8 text") from None
    except OSError as exc:
        raise TaskError(f"{path}: cannot read the task file ({exc.strerror})") from None
    return parse_task(text, str(path))


def apply_overrides(raw: dict[str, Any], overrides: list[str]) -> dict[str, Any]:
    """A copy of the document ``raw`` with ``key.path=value`` overrides (value parsed as TOML, else a string)."""
    settings: dict[str, Any] = {}
    for item in overrides:
        if "=" not in item:
            raise TaskError(f"--set {item!r}: write it as section.key=value, e.g. learner.iterations=100")
        path, value_text = item.split("=", 1)
        check_task_text(item, f"--set {shown(item, 40)}")  # its value is parsed as TOML too
        try:
            value = tomllib.loads(f"v = {value_text}")["v"]
        except tomllib.TOMLDecodeError:
            value = value_text
        settings[path.strip()] = value
    return set_fields(raw, settings, "--set")


def set_fields(raw: dict[str, Any], settings: dict[str, Any], what: str = "replace") -> dict[str, Any]:
    """A copy of the document ``raw`` with each dotted ``section.key`` of ``settings`` set to its value."""
    out = copy.deepcopy(raw)
    for path, value in settings.items():
        if not isinstance(path, str) or not path or any(not part for part in path.split(".")):
            raise TaskError(f"{what} {path!r}: name a field as section.key, e.g. avi.rounds")
        *parents, leaf = path.split(".")
        table = out
        for key in parents:
            table = table.setdefault(key, {})
            if not isinstance(table, dict):
                raise TaskError(f"{what} {path}={value!r}: {key} is not a table")
        table[leaf] = copy.deepcopy(value)
    return out


__all__ = ["WHOLE_TASK", "AVIConfig", "EvalConfig", "RAVIConfig", "Task", "TaskError", "apply_overrides", "job_memory",
           "load_task", "memory_limit", "parse_task", "set_fields", "task_from_dict"]
