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
from avi_orch.config import ConfigError, as_table, build, check_keys, check_name, check_number, setting
from avi_orch.families import FAMILIES
from avi_orch.learners import LEARNERS
from avi_orch.regions import Edges, RegionSet, reachable

TaskError = ConfigError  # the name the rest of the package and its users know
ALGORITHMS = ("a-avi", "r-avi", "flat", "spectrl", "hiro")
WHOLE_TASK = ("flat", "spectrl", "hiro")  # baselines with one policy for the whole task (baselines.flat's graph)
OWN_LEARNER = {"spectrl": "spectrl", "hiro": "hiro"}  # baselines that are not options: their learner is theirs
TOP_LEVEL = {"name", "seed", "algorithm", "env", "regions", "edges", "learner", "avi", "ravi", "evaluation"}


@dataclass(frozen=True)
class AVIConfig:
    rounds: int = setting(30, "A-AVI rounds.", gt=0)
    alternation: bool = setting(True, "Walk the plan to re-estimate the start distributions D (false: the "
                                      "ablation, §4.7).")
    start_sampling: str = setting("centre", "Start states of a region while its D is empty: the 1×1 square at "
                                            "its centre, or uniform over non-initial regions (the ablation).",
                                  choices=("centre", "uniform"))
    collect_rollouts: int = setting(200, "Plan-walk rollouts per plan edge per round.", gt=0)
    estimate_rollouts: int = setting(50, "Rollouts per option for R, and again for P (separate, as the code).",
                                     gt=0)
    shared_estimate_rollouts: bool = setting(False, "Estimate R and P from the same `estimate_rollouts` "
                                                    "rollouts (half the estimation samples; the code draws "
                                                    "two sets).")
    stop_success: float = setting(0.0, "Adaptive budgets: an option ends its round once the success of its last "
                                        "`stop_window` training rollouts (and of its last estimation) is at least "
                                        "this; 0: never (the paper).", ge=0, le=1)
    stop_window: int = setting(100, "Training rollouts (ARS) or episodes (TD3) the stop rule looks back over.", gt=0)
    reallocate: bool = setting(True, "With `stop_success`: the budget options leave unused goes to options still "
                                     "learning next round, those on the plan first (at most one budget extra each).")
    reallocate_order: str = setting("plan", "With `reallocate`: which of the plan's options still learning get the "
                                            "unused budget first: in plan order, or the weakest first (lowest "
                                            "estimated success, ties in plan order).",
                                    choices=("plan", "weakest"))
    train_chunks: int = setting(1, "Split each option's round of training into this many chained jobs, each with "
                                   "its share of the budget, so that a worker freed by one edge takes up the next "
                                   "piece of another (more edges than workers keep every core busy); 1: one job "
                                   "(the paper).", gt=0, le=1000)
    pipelined: bool = setting(False, "Run the rounds as one job graph without a barrier: an edge's round i+1 "
                                     "starts once its round i is trained, from the D that round i-1's collect "
                                     "made, so the estimate, plan, collect and evaluation of round i run beside "
                                     "round i+1's training; false: every round waits for the previous one's "
                                     "collect (the paper).")
    vi_sweeps: int = setting(500, "Value-iteration sweeps.", gt=0)
    vi_tolerance: float = setting(0.0, "Stop value iteration when the sup-norm change is below this "
                                       "(0: always `vi_sweeps`, as the code).", ge=0)
    v_min: float = setting(-1.0, "Lower clip of every region's value in value iteration (values start at 0).")


@dataclass(frozen=True)
class RAVIConfig:
    bound_states: int = setting(10, "Start states sampled from D per option (§5.1).", gt=0)
    bound_rollouts: int = setting(10, "Rollouts per start state, for R and again for P.", gt=0)
    vi_sweeps: int = setting(500, "Robust value-iteration sweeps.", gt=0)
    vi_tolerance: float = setting(1e-10, "Sup-norm change of V_low and V_up that ends robust value iteration.",
                                  ge=0)
    v_min: float = setting(-1.0, "Lower clip of V_low and V_up in robust value iteration (they start at 0).")


@dataclass(frozen=True)
class EvalConfig:
    episodes: int = setting(500, "Final-task episodes per evaluation (own seeded stream, not counted).", gt=0)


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


def task_from_dict(raw: dict[str, Any], origin: str = "<task>", text: str | None = None) -> Task:
    """A validated task from a parsed TOML document (``text``: its source, else the document dumped)."""
    check_keys(raw, "", TOP_LEVEL)
    if "name" not in raw:
        raise TaskError("name: missing; give the task a name, e.g. name = \"nine-rooms\"")
    name = check_name(raw["name"], "name")
    seed = check_number(raw.get("seed", 0), "seed", {"ge": 0}, whole=True)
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
        if (OWN_LEARNER.get(algorithm) == own) != (learner_kind == own):
            raise TaskError(f"learner.kind: \"{own}\" goes with algorithm = \"{own}\" and only with it; "
                            + ("remove learner.kind" if algorithm == own else f"choose {family.default_learner!r}"))
    learner = build(LEARNERS.get(learner_kind).config, learner_raw, "learner.")
    if learner_kind == "hiro" and not family.blocked_moves and learner.env_variant != "avi":
        raise TaskError(f"learner.env_variant: {kind} tasks have no blocked moves; \"hiro\" is HIRO's rooms, "
                        "write env_variant = \"avi\" or remove it")
    if learner_kind == "spectrl":  # the reference's spec of a built-in layout, made explicit (job identity)
        learner = replace(learner, spec=spec_of(learner.spec, section.built_in))
    avi = build(AVIConfig, raw.get("avi", {}), "avi.")
    return Task(name=name, seed=seed, algorithm=algorithm, family=kind, env=section.env, regions=regions,
                edges=edges, horizon=section.horizon, option_horizon=section.option_horizon, gamma=section.gamma,
                learner_kind=learner_kind, learner=learner,
                avi=avi, ravi=build(RAVIConfig, raw.get("ravi", {}), "ravi."),
                evaluation=build(EvalConfig, raw.get("evaluation", {}), "evaluation."), document=raw,
                source_text=tomli_w.dumps(raw) if text is None else text)


def parse_task(text: str, origin: str = "<task>") -> Task:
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
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError:
        raise TaskError(f"{path}: the task file is not UTF-8 text") from None
    except OSError as exc:
        raise TaskError(f"{path}: cannot read the task file ({exc.strerror})") from None
    return parse_task(text, str(path))


def apply_overrides(raw: dict[str, Any], overrides: list[str]) -> dict[str, Any]:
    """A copy of the document ``raw`` with ``key.path=value`` overrides (value parsed as TOML, else a string)."""
    out = copy.deepcopy(raw)
    for item in overrides:
        if "=" not in item:
            raise TaskError(f"--set {item!r}: write it as section.key=value, e.g. learner.iterations=100")
        path, value_text = item.split("=", 1)
        try:
            value = tomllib.loads(f"v = {value_text}")["v"]
        except tomllib.TOMLDecodeError:
            value = value_text
        *parents, leaf = path.strip().split(".")
        table = out
        for key in parents:
            table = table.setdefault(key, {})
            if not isinstance(table, dict):
                raise TaskError(f"--set {item!r}: {key} is not a table")
        table[leaf] = value
    return out


__all__ = ["WHOLE_TASK", "AVIConfig", "EvalConfig", "RAVIConfig", "Task", "TaskError", "apply_overrides", "load_task",
           "parse_task", "task_from_dict"]
