"""The rooms family (facts §1-2): a grid of rooms with doors, regions over the 2-D position.

Task tables: ``[env]`` (``layout``, horizons, ``gamma``), ``[regions]`` (doorways, room centres,
full rooms, random squares or an explicit list) and ``[edges]`` (derived from the room graph,
k-nearest or explicit); docs/TASKS.md documents every key. The state is the position; a policy
observes it as it is. Option rollouts advance every episode of the batch each step (a finished one
keeps its state): at these batch sizes masking is cheaper than gathering the live rows.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from avi_orch.config import ConfigError, build, check_keys, check_number, setting, shown
from avi_orch.envs.layouts import Layout, LayoutError, builtin_layout
from avi_orch.envs.rooms import ACTION_HIGH, RoomsGeometry
from avi_orch.families.base import (
    Actor,
    EnvSection,
    Family,
    OptionRollouts,
    PositionState,
    Problem,
    Spaces,
    TanhMLP,
)
from avi_orch.families.rooms_regions import (
    doorway_edges,
    doorway_regions,
    random_regions,
    regions_without_free_state,
    room_edges,
    room_regions,
)
from avi_orch.regions import Edges, RegionError, RegionSet, nearest_edges

if TYPE_CHECKING:
    from avi_orch.task import Task

REGION_KINDS = ("doorways", "room-centers", "full-rooms", "random", "explicit")
EDGE_KINDS = ("derived", "k-nearest", "explicit")
# Caps so that no task hangs: a rollout runs up to horizon + 1 steps in one uninterruptible numpy loop,
# and the region checks compare every pair of regions.
MAX_HORIZON = 100_000
MAX_RANDOM_REGIONS = 1000
MAX_EXPLICIT_REGIONS = 1000
ENGINES = ("compiled", "numpy")


@dataclass(frozen=True)
class RoomsEnvConfig:
    """``[env]`` of a rooms task (``layout`` is parsed on its own: a name or a table)."""

    kind: str = setting("rooms", "`\"rooms\"` (§1), or `\"ant\"` for the MuJoCo ant mazes.")
    horizon: int = setting(250, "Final-task step limit: an episode lasts at most `horizon + 1` steps (Q6).", gt=0,
                           le=MAX_HORIZON)
    option_horizon: int = setting(20, "Option step limit when training, estimating and walking the plan "
                                      "(`option_horizon + 1` steps, Q6).", gt=0, le=MAX_HORIZON)
    gamma: float = setting(0.99, "Discount of the ADP, the evaluation return and the ARS objective's bonus.",
                           gt=0, lt=1)
    engine: str = setting("compiled", "Option rollouts of tanh-MLP policies (ARS): one compiled kernel (numba), "
                                      "or numpy (the reference arithmetic; actions may differ in the last bits).",
                          choices=ENGINES)


@dataclass(frozen=True)
class RoomsEnvironment:
    """A rooms task's environment: the layout, and the engine that runs its option rollouts."""

    layout: Layout
    engine: str = "compiled"


@dataclass(frozen=True)
class RandomRegionsConfig:
    n: int = setting(20, "Number of random squares.", gt=0, le=MAX_RANDOM_REGIONS)
    size: float = setting(0.0, "Side of each square (0: the layout's wall thickness).", ge=0)
    seed: int = setting(0, "Seed of the region layout itself (independent of the task seed).", ge=0)
    free_space: bool = setting(True, "Redraw a square unless it lies entirely in free space.")


class RoomsProblem(PositionState, Problem):
    action_scale = ACTION_HIGH
    step_all_rows = True  # a move costs less than gathering the live rows

    def __init__(self, spec: dict[str, Any]) -> None:
        super().__init__(spec)
        self.layout = Layout.from_dict({k: v for k, v in spec["layout"].items() if k != "name"})
        self.geometry = RoomsGeometry(self.layout)
        self.engine = spec.get("engine", "numpy")  # specs without one predate the compiled engine

    def initial_starts(self, region: int, n: int, rng: np.random.Generator) -> np.ndarray:
        return self.regions.sample_centre(region, n, rng)

    def default_starts(self, region: int, n: int, rng: np.random.Generator, mode: str) -> np.ndarray:
        return self.regions.sample(region, n, rng, mode)

    def option_rollouts(self, source: int, target: int, actor: Actor, starts: np.ndarray,
                        rng: np.random.Generator, keep_visited: bool = False,
                        include_final: bool = False) -> OptionRollouts:
        """The generic rollouts (``avi_orch.families.rollouts``), or for a tanh MLP (ARS) with
        ``engine = "compiled"`` the same rules in one numba kernel (FIDELITY A6)."""
        mlp: TanhMLP | None = getattr(actor, "mlp", None)
        if self.engine == "compiled" and mlp is not None:
            from avi_orch.families import rooms_kernels  # numba compiles (or loads its cache) on first use

            return OptionRollouts(*rooms_kernels.option_rollouts(
                self.geometry, self.regions, mlp, source, target, starts, self.option_horizon + 1, keep_visited,
                include_final))
        return super().option_rollouts(source, target, actor, starts, rng, keep_visited, include_final)

    def sim_step(self, state: np.ndarray, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return self.geometry.step(state, actions)

    def goal_space(self, position_range: float) -> np.ndarray:
        return np.full(2, position_range)


class RoomsFamily(Family):
    name = "rooms"
    default_learner = "ars"
    algorithms = ("a-avi", "r-avi", "flat", "spectrl", "hiro")
    map_module = "avi_orch.families.rooms_map"

    def parse(self, raw: dict[str, Any]) -> EnvSection:
        env = dict(check_keys(raw.get("env", {}), "env.", {"kind", "layout", "horizon", "gamma",
                                                           "option_horizon", "engine"}))
        layout = _layout(env.pop("layout", "nine-rooms"))
        numbers = build(RoomsEnvConfig, env, "env.")
        region_spec = check_keys(raw.get("regions", {}), "regions.", {"kind", "initial", "goal", "centre_side",
                                                                      "n", "size", "seed", "free_space", "list"})
        regions = _regions(region_spec, layout)
        region_kind = region_spec.get("kind", "doorways")
        if regions.initial == regions.goal:
            raise ConfigError("regions.goal: the goal region must differ from the initial region")
        overlap = _first_overlap(regions)
        if overlap:
            raise ConfigError(f"regions: {overlap[0]} and {overlap[1]} overlap; regions may touch but not overlap")
        _check_free_state(region_kind, layout, regions, region_spec.get("free_space", True))
        try:
            edges = _edges(check_keys(raw.get("edges", {}), "edges.", {"kind", "k", "list"}),
                           region_kind, layout, regions)
        except RegionError as exc:
            raise ConfigError(f"edges: {exc}") from None
        return EnvSection(RoomsEnvironment(layout, numbers.engine), regions, edges, numbers.horizon,
                          numbers.option_horizon, float(numbers.gamma), getattr(layout, "name", None))

    def spaces(self, section: EnvSection) -> Spaces:
        return Spaces(2, 2, 2, 2, section.option_horizon, section.horizon)  # the state is the position

    def gym_env(self, task: Task) -> tuple[str, dict[str, Any]]:
        regions = task.regions
        return "avi_orch/Rooms-v0", {"layout": task.env.layout, "regions": regions,
                                     "initial": regions.names[regions.initial], "goal": regions.names[regions.goal],
                                     "horizon": task.horizon, "max_episode_steps": task.horizon + 1}

    def problem_spec(self, task: Task) -> dict[str, Any]:
        env: RoomsEnvironment = task.env
        # the numpy engine computes what every key before the compiled engine computed: same identity
        engine = {} if env.engine == "numpy" else {"engine": env.engine}
        return engine | {
            "layout": env.layout.to_dict() | {"name": None},  # the layout's name is a label, not identity
            "regions": task.regions.to_list(),
            "initial": task.initial,
            "goal": task.goal,
            "centre_side": task.regions.centre_side,
            "edges": task.edges,
            "gamma": task.gamma,
            "horizon": task.horizon,
            "option_horizon": task.option_horizon,
        }

    def problem(self, spec: dict[str, Any]) -> RoomsProblem:
        return RoomsProblem(spec)


def _layout(value: Any) -> Layout:
    try:
        if isinstance(value, str):
            return builtin_layout(value)
        if isinstance(value, dict):
            return Layout.from_dict(value)
    except LayoutError as exc:
        raise ConfigError(str(exc)) from None
    raise ConfigError(f"env.layout: a built-in layout name or an [env.layout] table (got {shown(value)})")


def _regions(spec: dict[str, Any], layout: Layout) -> RegionSet:
    kind = spec.get("kind", "doorways")
    common = {"kind", "initial", "goal", "centre_side"}
    if not isinstance(kind, str) or kind not in REGION_KINDS:
        raise ConfigError(f"regions.kind: unknown kind {shown(kind)}; choose one of {', '.join(REGION_KINDS)}")
    try:
        if kind in ("doorways", "room-centers", "full-rooms"):
            check_keys(spec, "regions.", common)
            rs = doorway_regions(layout) if kind == "doorways" else room_regions(layout, kind)
        elif kind == "random":
            check_keys(spec, "regions.", common | {"n", "size", "seed", "free_space"})
            extra = {k: spec[k] for k in ("n", "size", "seed", "free_space") if k in spec}
            cfg = build(RandomRegionsConfig, extra, "regions.")
            size = float(cfg.size or layout.wall)
            _check_square_size(size, cfg.free_space, layout)
            rs = random_regions(layout, cfg.n, size, cfg.seed, cfg.free_space)
            if (flat := rs.first_flat()) is not None:  # centre ± size/2 rounds to the centre: never entered
                raise ConfigError(f"regions.size: a square of side {size:g} has no extent at the layout's "
                                  f"coordinates ({rs.names[flat[0]]}); use a larger size")
        else:
            check_keys(spec, "regions.", common | {"list"})
            rs = RegionSet.from_list(_explicit_regions(spec.get("list")))
    except RegionError as exc:  # e.g. a start and goal door with one name (a one-door layout)
        text = str(exc)
        raise ConfigError(text if text.startswith("regions") else f"regions: {text}") from None
    index = {}
    for key in ("initial", "goal"):
        if key not in spec:
            continue
        name = spec[key]
        if not isinstance(name, str):
            raise ConfigError(f"regions.{key}: a region name, e.g. \"{rs.names[0]}\" (got {shown(name)})")
        if name not in rs.names:
            shown_names = rs.names if len(rs.names) <= 12 else [*rs.names[:12], "..."]
            raise ConfigError(f"regions.{key}: no region named {shown(name)}; regions are {shown_names}")
        index[key] = rs.names.index(name)
    side = check_number(spec.get("centre_side", 1.0), "regions.centre_side", {"gt": 0}, whole=False)
    return RegionSet(rs.regions, initial=index.get("initial", 0), goal=index.get("goal", len(rs) - 1),
                     centre_side=float(side))


def _check_square_size(size: float, free_space: bool, layout: Layout) -> None:
    """A random square must fit: in free space it lies in one room or door, so at most a room wide."""
    if free_space and size > layout.room_size:
        raise ConfigError(f"regions.size: a square of side {size:g} cannot lie in free space (rooms are "
                          f"{layout.room_size:g} wide); use a smaller size or free_space = false")
    if size > min(layout.extent):
        raise ConfigError(f"regions.size: a square of side {size:g} does not fit in the "
                          f"{layout.extent[0]:g}×{layout.extent[1]:g} layout; use a smaller size")


def _first_overlap(regions: RegionSet) -> tuple[str, str] | None:
    """The first pair (in list order) whose interiors intersect, as ``RegionSet.interiors_overlap``, with one
    vectorised test per region instead of one per pair (a 64×64 grid has 8,064 doorway regions)."""
    low, high = regions.low, regions.high
    for i in range(len(regions) - 1):
        hit = np.all(np.maximum(low[i], low[i + 1:]) < np.minimum(high[i], high[i + 1:]), axis=1)
        if hit.any():
            return regions.names[i], regions.names[i + 1 + int(hit.argmax())]
    return None


def _check_free_state(kind: str, layout: Layout, regions: RegionSet, free_space: Any) -> None:
    """Every region must hold free states: one the agent cannot enter makes a run that trains for all its
    rounds and reports success 0."""
    empty = regions_without_free_state(layout, regions)
    if not empty:
        return
    i = empty[0]
    name = regions.names[i]
    why = "it lies in a wall, outside the layout or under an obstacle"
    if kind == "explicit":
        raise ConfigError(f"regions.list[{i}]: region {name!r} contains no free state ({why}); "
                          "move it or the obstacle")
    if kind == "random" and free_space is False:
        raise ConfigError(f"regions: {name} contains no free state ({why}); set regions.free_space = true "
                          "or change regions.seed")
    raise ConfigError(f"regions: {name} contains no free state ({why}); move the obstacle or choose "
                      "other regions")


def _explicit_regions(items: Any) -> list[dict[str, Any]]:
    if not isinstance(items, list) or len(items) < 2:
        raise ConfigError("regions.list: give at least two [[regions.list]] entries with name, low and high")
    if len(items) > MAX_EXPLICIT_REGIONS:
        raise ConfigError(f"regions.list: at most {MAX_EXPLICIT_REGIONS} regions (got {len(items)})")
    seen: set[str] = set()
    for i, item in enumerate(items):
        where = f"regions.list[{i}]"
        check_keys(item, f"{where}.", {"name", "low", "high", "dims"})
        for k in ("name", "low", "high"):
            if k not in item:
                raise ConfigError(f"{where}.{k}: missing")
        name = item["name"]
        # names appear in messages, tables and plots: printable, one line, not too long
        if not isinstance(name, str) or not name or not name.isprintable() or len(name) > 128:
            raise ConfigError(f"{where}.name: a non-empty string of at most 128 printable characters "
                              f"(got {shown(name)})")
        if name in seen:
            raise ConfigError(f"{where}.name: {name!r} is used twice; region names must be unique")
        seen.add(name)
        dims = item.get("dims", [0, 1])
        # exact ints: [0, 1.0] or [false, true] compare equal to [0, 1] but would index the state wrongly
        if not (isinstance(dims, list) and [type(d) for d in dims] == [int, int] and dims == [0, 1]):
            raise ConfigError(f"{where}.dims: rooms regions are boxes over the position, dims = [0, 1] "
                              f"(got {shown(dims)})")
        for k in ("low", "high"):
            if not isinstance(item[k], list) or len(item[k]) != 2:
                raise ConfigError(f"{where}.{k}: two numbers [s0, s1] (got {shown(item[k])})")
            for j, v in enumerate(item[k]):
                check_number(v, f"{where}.{k}[{j}]", {"ge": -1e15, "le": 1e15}, whole=False)
        # a box of zero extent on a dimension is a point or a line: nothing enters it, its options never succeed
        if any(not h > lo for lo, h in zip(item["low"], item["high"], strict=True)):
            raise ConfigError(f"{where} ({name}): high must be > low on every dimension (got low {item['low']}, "
                              f"high {item['high']}); give the region a positive width and height")
    return items


def _edges(spec: dict[str, Any], region_kind: str, layout: Layout, regions: RegionSet) -> Edges:
    kind = spec.get("kind", "k-nearest" if region_kind in ("random", "explicit") else "derived")
    if kind == "derived":
        check_keys(spec, "edges.", {"kind"})
        if region_kind == "doorways":
            return doorway_edges(layout, regions)
        if region_kind in ("room-centers", "full-rooms"):
            return room_edges(layout, regions)
        raise ConfigError(f"edges.kind: 'derived' needs doorway or room regions, not {region_kind!r}; "
                          "use 'k-nearest' or 'explicit'")
    if kind == "k-nearest":
        check_keys(spec, "edges.", {"kind", "k"})
        # a k above the number of regions links every pair (so the default 7 suits small tasks too)
        k = check_number(spec.get("k", 7), "edges.k", {"gt": 0, "le": 1000}, whole=True)
        return nearest_edges(regions, int(k))
    if kind == "explicit":
        return explicit_edges(spec, regions)
    raise ConfigError(f"edges.kind: unknown kind {shown(kind)}; choose one of {', '.join(EDGE_KINDS)}")


def explicit_edges(spec: dict[str, Any], regions: RegionSet) -> Edges:
    """``[edges] kind = "explicit"``: exactly the listed ``["from", "to"]`` pairs, in order."""
    check_keys(spec, "edges.", {"kind", "list"})
    pairs = spec.get("list", [])
    if not isinstance(pairs, list):
        raise ConfigError(f"edges.list: a list of [\"from-region\", \"to-region\"] pairs (got {shown(pairs)})")
    index = {name: q for q, name in enumerate(regions.names)}  # a dict: the list may hold a million pairs
    edges: Edges = [[] for _ in regions.regions]
    for i, pair in enumerate(pairs):
        if not (isinstance(pair, list) and len(pair) == 2 and all(isinstance(n, str) for n in pair)):
            raise ConfigError(f"edges.list[{i}]: each edge is [\"from-region\", \"to-region\"] (got {shown(pair)})")
        for name in pair:
            if name not in index:
                names = regions.names if len(regions.names) <= 12 else [*regions.names[:12], "..."]
                raise ConfigError(f"edges.list[{i}]: region {shown(name)} does not exist; regions are {names}")
        q, t = index[pair[0]], index[pair[1]]
        if q == t:
            raise ConfigError(f"edges.list[{i}]: an edge must join two different regions")
        if t in edges[q]:
            raise ConfigError(f"edges.list[{i}]: edge {pair[0]} -> {pair[1]} is listed twice")
        edges[q].append(t)
    return edges
