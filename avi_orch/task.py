"""Task files: one TOML file per task (see docs/TASKS.md for every field).

``load_task`` parses and validates a task completely before any job runs;
every problem is a ``TaskError`` whose one-line message names the field and
the fix.
"""

from __future__ import annotations

import hashlib
import json
import tomllib
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

from avi_orch.envs.ant import ANT_EDGES, MAZES, ant_regions
from avi_orch.envs.layouts import Layout, LayoutError, builtin_layout
from avi_orch.learners.ars import ARSConfig
from avi_orch.learners.td3 import TD3Config
from avi_orch.regions import (
    Edges,
    RegionError,
    RegionSet,
    doorway_edges,
    doorway_regions,
    nearest_edges,
    random_regions,
    reachable,
    room_edges,
    room_regions,
)


class TaskError(ValueError):
    """A task file is invalid; the message names the field and the fix."""


REGION_KINDS = ("doorways", "room-centers", "full-rooms", "random", "explicit")
EDGE_KINDS = ("derived", "k-nearest", "explicit")
ALGORITHMS = ("a-avi", "r-avi")


@dataclass(frozen=True)
class AVIConfig:
    rounds: int = 30
    alternation: bool = True  # the plan walk that re-estimates D (off = the ablation, facts §4.7)
    start_sampling: str = "centre"  # "uniform" over non-initial regions in the ablation
    collect_rollouts: int = 200  # per plan edge per round
    estimate_rollouts: int = 50  # for R, and again for P (separate rollouts, as the reference)
    vi_sweeps: int = 500
    vi_tolerance: float = 0.0  # 0 = always vi_sweeps sweeps, as the reference
    v_min: float = -1.0


@dataclass(frozen=True)
class RAVIConfig:
    bound_states: int = 10  # start states sampled from D per option (facts §5.1)
    bound_rollouts: int = 10  # rollouts per start state, for R and again for P
    vi_sweeps: int = 500
    vi_tolerance: float = 1e-10  # sup-norm change of V_low and V_up that ends robust value iteration
    v_min: float = -1.0


@dataclass(frozen=True)
class EvalConfig:
    episodes: int = 500


@dataclass
class Task:
    name: str
    seed: int
    algorithm: str
    layout: Layout | None  # None for the ant mazes
    regions: RegionSet
    edges: Edges
    region_spec: dict[str, Any]
    edge_spec: dict[str, Any]
    horizon: int = 250
    option_horizon: int = 20
    gamma: float = 0.99
    learner: ARSConfig | TD3Config = field(default_factory=ARSConfig)
    avi: AVIConfig = field(default_factory=AVIConfig)
    ravi: RAVIConfig = field(default_factory=RAVIConfig)
    evaluation: EvalConfig = field(default_factory=EvalConfig)
    source_text: str = ""
    maze: str = ""  # AntMaze | AntPush | AntFall for env.kind = "ant"

    @property
    def initial(self) -> int:
        return self.regions.initial

    @property
    def goal(self) -> int:
        return self.regions.goal

    def problem(self) -> dict[str, Any]:
        """What the environments of every job depend on (part of every job's config)."""
        if self.maze:
            return {"env": "ant", "maze": self.maze, "regions": self.regions.to_list(), "initial": self.initial,
                    "goal": self.goal, "edges": self.edges, "gamma": self.gamma, "horizon": self.horizon,
                    "option_horizon": self.option_horizon}
        return {
            "layout": self.layout.to_dict() | {"name": None},
            "regions": self.regions.to_list(),
            "initial": self.initial,
            "goal": self.goal,
            "centre_side": self.regions.centre_side,
            "edges": self.edges,
            "gamma": self.gamma,
            "horizon": self.horizon,
            "option_horizon": self.option_horizon,
        }

    def resolved(self) -> dict[str, Any]:
        return {
            "name": self.name, "seed": self.seed, "algorithm": self.algorithm, "problem": self.problem(),
            "learner": asdict(self.learner), "avi": asdict(self.avi), "ravi": asdict(self.ravi),
            "evaluation": asdict(self.evaluation),
        }

    def content_hash(self) -> str:
        """Hash of the resolved task (not the file's text): comments and layout of the file do not count."""
        return hashlib.sha256(json.dumps(self.resolved(), sort_keys=True).encode()).hexdigest()[:16]


def _take(table: dict[str, Any], where: str, allowed: set[str]) -> None:
    unknown = set(table) - allowed
    if unknown:
        key = sorted(unknown)[0]
        raise TaskError(f"{where}{key}: unknown key; allowed keys here are {', '.join(sorted(allowed))}")


def _dataclass_from(cls: type, table: dict[str, Any], where: str) -> Any:
    names = {f.name: f for f in fields(cls)}
    _take(table, where, set(names))
    values: dict[str, Any] = {}
    for key, value in table.items():
        default = names[key].default
        if isinstance(default, bool) and not isinstance(value, bool):
            raise TaskError(f"{where}{key}: must be true or false")
        if isinstance(default, (int, float)) and not isinstance(default, bool):
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise TaskError(f"{where}{key}: must be a number")
            if isinstance(default, int) and not isinstance(value, int):
                raise TaskError(f"{where}{key}: must be a whole number")
        if isinstance(default, tuple):
            value = tuple(value)
        values[key] = value
    return cls(**values)


def _positive(obj: Any, where: str, names: tuple[str, ...]) -> None:
    for n in names:
        if getattr(obj, n) <= 0:
            raise TaskError(f"{where}{n}: must be positive (got {getattr(obj, n)})")


def _regions(spec: dict[str, Any], layout: Layout) -> RegionSet:
    kind = spec.get("kind", "doorways")
    common = {"kind", "initial", "goal", "centre_side"}
    if kind == "doorways" or kind in ("room-centers", "full-rooms"):
        _take(spec, "regions.", common)
        rs = doorway_regions(layout) if kind == "doorways" else room_regions(layout, kind)
    elif kind == "random":
        _take(spec, "regions.", common | {"n", "size", "seed", "free_space"})
        n, size = spec.get("n", 20), spec.get("size", layout.wall)
        if not isinstance(n, int) or n <= 0:
            raise TaskError("regions.n: must be a positive whole number of random squares")
        if size <= 0:
            raise TaskError("regions.size: must be positive")
        rs = random_regions(layout, n, float(size), int(spec.get("seed", 0)), bool(spec.get("free_space", True)))
    elif kind == "explicit":
        _take(spec, "regions.", common | {"list"})
        items = spec.get("list")
        if not items:
            raise TaskError("regions.list: give at least two [[regions.list]] entries with name, low and high")
        for i, item in enumerate(items):
            _take(item, f"regions.list[{i}].", {"name", "low", "high", "dims"})
            for k in ("name", "low", "high"):
                if k not in item:
                    raise TaskError(f"regions.list[{i}].{k}: missing")
            dims = item.get("dims", [0, 1])
            if list(dims) != [0, 1]:
                raise TaskError(f"regions.list[{i}].dims: rooms regions are boxes over the position, dims = [0, 1]")
            if not (len(item["low"]) == len(item["high"]) == len(dims)):
                raise TaskError(f"regions.list[{i}]: low, high and dims must have the same length")
            if any(h < lo for lo, h in zip(item["low"], item["high"], strict=True)):
                raise TaskError(f"regions.list[{i}] ({item['name']}): high must be >= low on every dimension")
        rs = RegionSet.from_list(items)
    else:
        raise TaskError(f"regions.kind: unknown kind {kind!r}; choose one of {', '.join(REGION_KINDS)}")
    initial = rs.index(spec["initial"]) if "initial" in spec else 0
    goal = rs.index(spec["goal"]) if "goal" in spec else len(rs) - 1
    return RegionSet(rs.regions, initial=initial, goal=goal, centre_side=float(spec.get("centre_side", 1.0)))


def _edges(spec: dict[str, Any], region_kind: str, layout: Layout | None, regions: RegionSet) -> Edges:
    kind = spec.get("kind", "k-nearest" if region_kind in ("random", "explicit") else "derived")
    if kind == "derived":
        _take(spec, "edges.", {"kind"})
        if region_kind == "doorways":
            return doorway_edges(layout, regions)
        if region_kind in ("room-centers", "full-rooms"):
            return room_edges(layout, regions)
        raise TaskError(f"edges.kind: 'derived' needs doorway or room regions, not {region_kind!r}; "
                        "use 'k-nearest' or 'explicit'")
    if kind == "k-nearest":
        _take(spec, "edges.", {"kind", "k"})
        k = spec.get("k", 7)
        if not isinstance(k, int) or k <= 0:
            raise TaskError("edges.k: must be a positive whole number")
        return nearest_edges(regions, k)
    if kind == "explicit":
        _take(spec, "edges.", {"kind", "list"})
        edges: Edges = [[] for _ in regions.regions]
        for i, pair in enumerate(spec.get("list", [])):
            if not (isinstance(pair, list) and len(pair) == 2):
                raise TaskError(f"edges.list[{i}]: each edge is [\"from-region\", \"to-region\"]")
            for name in pair:
                if name not in regions.names:
                    raise TaskError(f"edges.list[{i}]: region {name!r} does not exist; regions are {regions.names}")
            q, t = regions.index(pair[0]), regions.index(pair[1])
            if q == t:
                raise TaskError(f"edges.list[{i}]: an edge must join two different regions")
            if t in edges[q]:
                raise TaskError(f"edges.list[{i}]: edge {pair[0]} -> {pair[1]} is listed twice")
            edges[q].append(t)
        return edges
    raise TaskError(f"edges.kind: unknown kind {kind!r}; choose one of {', '.join(EDGE_KINDS)}")


def parse_task(text: str, origin: str = "<task>") -> Task:
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise TaskError(f"{origin}: not valid TOML ({exc})") from None
    _take(raw, "", {"name", "seed", "algorithm", "env", "regions", "edges", "learner", "avi", "ravi", "evaluation"})
    name = raw.get("name")
    if not isinstance(name, str) or not name:
        raise TaskError("name: missing; give the task a name, e.g. name = \"nine-rooms\"")
    seed = raw.get("seed", 0)
    if not isinstance(seed, int) or seed < 0:
        raise TaskError("seed: must be a non-negative whole number")
    algorithm = raw.get("algorithm", "a-avi")
    if algorithm not in ALGORITHMS:
        raise TaskError(f"algorithm: unknown algorithm {algorithm!r}; choose one of {', '.join(ALGORITHMS)}")

    env = raw.get("env", {})
    if env.get("kind", "rooms") == "ant":
        return _parse_ant_task(raw, text, name, seed, algorithm)
    _take(env, "env.", {"kind", "layout", "horizon", "gamma", "option_horizon"})
    if env.get("kind", "rooms") != "rooms":
        raise TaskError(f"env.kind: {env.get('kind')!r} is not supported; use \"rooms\" or \"ant\"")
    try:
        lay = env.get("layout", "nine-rooms")
        layout = builtin_layout(lay) if isinstance(lay, str) else Layout.from_dict(lay)
    except LayoutError as exc:
        raise TaskError(str(exc)) from None
    horizon, option_horizon, gamma = _env_numbers(env, 250, 20)

    region_spec = raw.get("regions", {})
    try:
        regions = _regions(region_spec, layout)
    except RegionError as exc:
        field_ = "regions.initial/goal" if "no region named" in str(exc) else "regions"
        raise TaskError(f"{field_}: {exc}") from None
    if regions.initial == regions.goal:
        raise TaskError("regions.goal: the goal region must differ from the initial region")
    overlap = regions.interiors_overlap()
    if overlap:
        raise TaskError(f"regions: {overlap[0]} and {overlap[1]} overlap; regions may touch but not overlap")
    edge_spec = raw.get("edges", {})
    try:
        edges = _edges(edge_spec, region_spec.get("kind", "doorways"), layout, regions)
    except RegionError as exc:
        raise TaskError(f"edges: {exc}") from None
    if edges[regions.goal]:
        bad = regions.names[edges[regions.goal][0]]
        raise TaskError(f"edges: the goal region {regions.names[regions.goal]} has an out-edge (to {bad}); "
                        "the goal is a sink, remove its edges")
    if regions.goal not in reachable(edges, regions.initial):
        raise TaskError(f"edges: no path from the initial region {regions.names[regions.initial]} to the goal "
                        f"{regions.names[regions.goal]}; add edges")

    learner_raw = dict(raw.get("learner", {}))
    if learner_raw.pop("kind", "ars") != "ars":
        raise TaskError("learner.kind: only \"ars\" is available for rooms (\"td3\" is for env.kind = \"ant\")")
    learner = _dataclass_from(ARSConfig, learner_raw, "learner.")
    _positive(learner, "learner.", ("iterations", "directions", "top", "noise", "step_size", "success_bonus"))
    if learner.crash_penalty < 0:
        raise TaskError("learner.crash_penalty: must be >= 0 (0 is the reference)")
    if learner.top > learner.directions:
        raise TaskError("learner.top: must not exceed learner.directions")
    if learner.normalization not in ("per-dimension", "none"):
        raise TaskError("learner.normalization: choose \"per-dimension\" or \"none\"")
    if not learner.hidden or any(not isinstance(h, int) or h <= 0 for h in learner.hidden):
        raise TaskError("learner.hidden: a list of positive layer widths, e.g. [30, 30]")
    avi = _avi(raw)
    ravi = _dataclass_from(RAVIConfig, raw.get("ravi", {}), "ravi.")
    _positive(ravi, "ravi.", ("bound_states", "bound_rollouts", "vi_sweeps"))
    if ravi.vi_tolerance < 0:
        raise TaskError("ravi.vi_tolerance: must be >= 0")
    evaluation = _evaluation(raw)
    return Task(name=name, seed=seed, algorithm=algorithm, layout=layout, regions=regions, edges=edges,
                region_spec=region_spec, edge_spec=edge_spec, horizon=horizon, option_horizon=option_horizon,
                gamma=float(gamma), learner=learner, avi=avi, ravi=ravi, evaluation=evaluation, source_text=text)


def _env_numbers(env: dict[str, Any], horizon: int, option_horizon: int) -> tuple[int, int, float]:
    horizon, option_horizon = env.get("horizon", horizon), env.get("option_horizon", option_horizon)
    gamma = env.get("gamma", 0.99)
    for key, value in (("horizon", horizon), ("option_horizon", option_horizon)):
        if not isinstance(value, int) or isinstance(value, bool) or value <= 0:
            raise TaskError(f"env.{key}: must be a positive whole number of steps")
    if not (isinstance(gamma, (int, float)) and 0 < gamma < 1):
        raise TaskError("env.gamma: must lie strictly between 0 and 1")
    return horizon, option_horizon, float(gamma)


def _avi(raw: dict[str, Any]) -> AVIConfig:
    avi = _dataclass_from(AVIConfig, raw.get("avi", {}), "avi.")
    _positive(avi, "avi.", ("rounds", "collect_rollouts", "estimate_rollouts", "vi_sweeps"))
    if avi.start_sampling not in ("centre", "uniform"):
        raise TaskError("avi.start_sampling: choose \"centre\" or \"uniform\"")
    if avi.vi_tolerance < 0:
        raise TaskError("avi.vi_tolerance: must be >= 0")
    return avi


def _evaluation(raw: dict[str, Any]) -> EvalConfig:
    evaluation = _dataclass_from(EvalConfig, raw.get("evaluation", {}), "evaluation.")
    _positive(evaluation, "evaluation.", ("episodes",))
    return evaluation


def _parse_ant_task(raw: dict[str, Any], text: str, name: str, seed: int, algorithm: str) -> Task:
    """An ant maze task (facts §6): the maze's own regions and graph, TD3 options."""
    env = raw["env"]
    _take(env, "env.", {"kind", "maze", "horizon", "gamma", "option_horizon"})
    maze = env.get("maze", "AntMaze")
    if maze not in MAZES:
        raise TaskError(f"env.maze: unknown maze {maze!r}; choose one of {', '.join(MAZES)}")
    if algorithm != "a-avi":
        raise TaskError("algorithm: the ant mazes support \"a-avi\" only (R-AVI's bounds are for the rooms)")
    horizon, option_horizon, gamma = _env_numbers(env, 500, 100)
    region_spec = raw.get("regions", {})
    _take(region_spec, "regions.", {"kind"})
    if region_spec.get("kind", "maze") != "maze":
        raise TaskError("regions.kind: the ant mazes use their own regions (facts §6.2-6.4); write kind = \"maze\"")
    regions = ant_regions(maze)
    edge_spec = raw.get("edges", {})
    kind = edge_spec.get("kind", "maze")
    if kind == "maze":
        _take(edge_spec, "edges.", {"kind"})
        edges = [list(out) for out in ANT_EDGES[maze]]
    elif kind == "explicit":
        edges = _edges(edge_spec, "explicit", None, regions)
    else:
        raise TaskError(f"edges.kind: unknown kind {kind!r} for an ant maze; choose \"maze\" or \"explicit\"")
    if edges[regions.goal]:
        raise TaskError(f"edges: the goal region {regions.names[regions.goal]} has an out-edge; remove it")
    if regions.goal not in reachable(edges, regions.initial):
        raise TaskError("edges: no path from the start region to the goal; add edges")
    learner_raw = dict(raw.get("learner", {}))
    if learner_raw.pop("kind", "td3") != "td3":
        raise TaskError("learner.kind: the ant mazes train options with \"td3\"")
    learner = _dataclass_from(TD3Config, learner_raw, "learner.")
    _positive(learner, "learner.", ("actor_lr", "critic_lr", "tau", "target_every", "actor_every", "batch_size",
                                    "buffer_size", "steps", "exploration_std", "train_every"))
    if not 0 < learner.gamma < 1:
        raise TaskError("learner.gamma: the TD discount must lie strictly between 0 and 1")
    if len(learner.hidden) != 2 or any(not isinstance(h, int) or h <= 0 for h in learner.hidden):
        raise TaskError("learner.hidden: two positive layer widths, e.g. [300, 300]")
    if learner.warmup < 0 or learner.push_penalty < 0:
        raise TaskError("learner.warmup and learner.push_penalty: must be >= 0")
    if "ravi" in raw:
        raise TaskError("ravi: the ant mazes support A-AVI only; remove the [ravi] table")
    return Task(name=name, seed=seed, algorithm=algorithm, layout=None, regions=regions, edges=edges,
                region_spec=region_spec, edge_spec=edge_spec, horizon=horizon, option_horizon=option_horizon,
                gamma=gamma, learner=learner, avi=_avi(raw), evaluation=_evaluation(raw), source_text=text,
                maze=maze)


def load_task(path: str | Path) -> Task:
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise TaskError(f"{path}: cannot read the task file ({exc.strerror})") from None
    return parse_task(text, str(path))


def apply_overrides(text: str, overrides: list[str]) -> str:
    """Task text with ``key.path=value`` overrides applied (value parsed as TOML, else taken as a string)."""
    import tomli_w

    raw = tomllib.loads(text)
    for item in overrides:
        if "=" not in item:
            raise TaskError(f"--set {item!r}: write it as section.key=value, e.g. learner.iterations=100")
        path, value_text = item.split("=", 1)
        try:
            value = tomllib.loads(f"v = {value_text}")["v"]
        except tomllib.TOMLDecodeError:
            value = value_text
        *parents, leaf = path.strip().split(".")
        table = raw
        for key in parents:
            table = table.setdefault(key, {})
            if not isinstance(table, dict):
                raise TaskError(f"--set {item!r}: {key} is not a table")
        table[leaf] = value
    return tomli_w.dumps(raw)
