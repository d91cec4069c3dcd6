"""Baseline ``spectrl``: the task as a specification of reach goals, learned by ARS over the product of
the environment and the specification's monitor (Jothimurugan et al. 2019; facts §8.1), in the rooms
and in the ant mazes (the reference's ant specs and settings: ``jobs/ant_maze_spectrl.toml``).

The specification is sequenced and chosen reach goals, written as routes: ``"9,4 14,9 14,19 19,24 |
9,4 19,4 24,9 24,19 19,24"`` is the reference's 9-Rooms spec ``reach (9,4); choose(reach (14,9);
reach (14,19) | reach (19,4); reach (24,9); reach (24,19)); reach (19,24)``. ``reach c`` holds in a
state s when its margin ``err − ‖s − c‖∞`` is positive (``err = 1``: the 2×2 door square).

The monitor is the routes' prefix tree: a state is the goals reached so far, a leaf is the spec
satisfied. Its one register holds the smallest margin at which a goal was reached (``err`` before
the first). From monitor state q the policy's extra outputs pick one of q's transitions (stay, or
move on to a child), and the first enabled one from there, cyclically, is taken (``monitor =
"choice"``, as the reference; ``"greedy"`` always tries the children first, the reference's
"deterministic" variant). A transition to a child is enabled when its goal's margin is positive.

The policy is one tanh MLP per monitor state on (observation, register), the observation being the
rooms' (x, y) or the ant's 30 (34) numbers; reach goals are points of the position (x, y), and the
ant has no collisions. ARS (``directions`` ± pairs, the
``top`` best, step ``α·ν/(b·σ_R)``, the reference's) perturbs all of them together, and all 2N
rollouts advance in one batched step. The objective of a rollout is the reference's shaped reward:
the register if the spec is satisfied, else, over the states spent in the last monitor state q,
the best ``min(register, margin of a child's goal) + C·(depth(q) − max depth)`` (C =
``local_reward_bound``). After each iteration ``test_rollouts`` rollouts of the current policy (not
counted) halve α (floor ``min_step_size``) once their success passes 80 % with a positive objective,
and the best policy by (test success, test objective) is kept: it is what a round returns and what
the evaluation runs.

Deliberate differences from the reference, each a setting or stated here:

* the 16-Rooms spec's last waypoint is ``(34, 29)`` (Q14: the code passes ``34.0, 29.0`` as goal and
  err, which fails when evaluated); the AntMaze spec's last is ``(0, 16)`` with ``err = 1``, where the
  code's ``reach(0., 16.)`` has the same slip;
* ``normalization = "per-dimension"`` (fixes Q1 as for ARS); ``"reference"`` is SpectRL's normaliser
  (one shift and scale from the sum of all coordinates, the second moment starting at ones);
* routes are a prefix tree, so a spec whose branches join again (``seq(choose(a, b), c)``) has one
  copy of ``c`` per branch (more networks, the same satisfaction);
* one register (the reference keeps one per nested operator);
* only the environment's steps count as samples (the reference also counts the two repeated final
  states its wrapper adds per rollout); the monitor still steps twice on the final state.

The final task is the environment: starts from the initial region's centre square, a collision ends
the episode, entering the goal region ends it (success, with the task's reward), ``horizon + 1``
steps at most.
"""

from __future__ import annotations

import itertools
import json
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import pandas as pd
import torch

from avi_orch.baselines.specs import parse_routes
from avi_orch.config import Need, factor, need, setting
from avi_orch.families import rooms_kernels
from avi_orch.families.base import Actor, Problem, Spaces, TaskRollouts
from avi_orch.families.rollouts import Episodes
from avi_orch.learners.ars import MAX_DIRECTIONS, MAX_ITERATIONS, NORMALISERS, ReferenceStats, RunningStats, ars_update
from avi_orch.learners.base import Learner, TrainJob, TrainOutput, load_checkpoint, save_atomically
from avi_orch.learners.policy import MAX_LAYERS, MAX_WIDTH, MLPPolicy
from avi_orch.learners.sampling import standard_normal


@dataclass(frozen=True)
class SpectRLConfig:
    spec: str = setting("", "Routes of reach goals, `x,y` points separated by spaces, routes by `|` (empty: the "
                            "reference's spec of the built-in `nine-rooms` or `sixteen-rooms` layout, or of the "
                            "ant's maze).")
    err: float = setting(1.0, "A goal is reached within this L∞ distance (the reference's 1: the door square).",
                         gt=0)
    iterations: int = setting(500, "ARS iterations per round (the reference: 50,000 in all on 9-Rooms, 80,000 "
                                   "on 16-Rooms).", gt=0, le=MAX_ITERATIONS)
    directions: int = setting(30, "Perturbation directions N per iteration (2N rollouts).", gt=0, le=MAX_DIRECTIONS)
    top: int = setting(8, "Best directions b used in the update (at most `directions`).", gt=0, le=MAX_DIRECTIONS)
    noise: float = setting(0.05, "Perturbation scale ν (the reference: 0.05 on 9-Rooms, 0.03 on 16-Rooms).", gt=0)
    step_size: float = setting(0.2, "Initial step size α (the reference: 0.2 on 9-Rooms, 0.1 on 16-Rooms).", gt=0)
    min_step_size: float = setting(0.05, "α halves, down to this, while the test success is above 80 %.", gt=0)
    hidden: tuple[int, ...] = setting((30, 30), "Hidden layer widths of each monitor state's network (at most 16 "
                                                "layers).", gt=0, le=MAX_WIDTH)
    local_reward_bound: float = setting(7.0, "C of the shaped objective: the weight of each monitor level.", gt=0)
    test_rollouts: int = setting(10, "Rollouts of the current policy after each iteration (not counted): α's "
                                     "schedule and the best policy.", gt=0, le=MAX_DIRECTIONS)
    monitor: str = setting("choice", "How the monitor's transition is picked: by the policy's extra outputs "
                                     "(the reference), or always trying to move on first.",
                           choices=("choice", "greedy"))
    normalization: str = setting("per-dimension", "Input normaliser: per dimension (fixes Q1), SpectRL's "
                                                  "(Q1), or none.", choices=("per-dimension", "reference", "none"))

    def check(self) -> str | None:
        if self.top > self.directions:
            return f"top: must not exceed learner.directions ({self.directions}) (got {self.top})"
        if self.min_step_size > self.step_size:
            return f"min_step_size: must not exceed learner.step_size ({self.step_size:g}) (got {self.min_step_size:g})"
        if len(self.hidden) > MAX_LAYERS:
            return f"hidden: at most {MAX_LAYERS} layers (got {len(self.hidden)})"
        if self.spec:
            try:
                parse_routes(self.spec)
            except ValueError as exc:
                return f"spec: {exc}"
        return None

    def memory(self, spaces: Spaces) -> list[Need]:
        """The big arrays of one train job (bytes): one network per monitor state, perturbed 2N times
        (plus the test rollouts), and the visited inputs the normaliser reads (final-task episodes)."""
        monitor = Monitor.from_routes(parse_routes(self.spec)) if self.spec else None
        states, choices = (monitor.n_states, monitor.n_choices) if monitor else (1, 2)
        n, t, moves = self.directions, self.test_rollouts, spaces.horizon + 1
        d = network_size((spaces.obs + 1, *self.hidden, spaces.act + choices))
        dirs = factor(self, "directions", "learner.")
        hidden = ("learner.hidden", list(self.hidden), d / network_size((spaces.obs + 1, 30, 30, spaces.act + choices)))
        spec = ("learner.spec", f"{states} monitor states", states / 8)
        needs = [
            # delta (N, M·D), thetas (2N + tests, M·D), the noise term twice; a batch's forward gathers its rows
            need((5 * n + t) * states * d * 8 + (2 * n + t) * d * 8, dirs, hidden, spec),
            need(self.iterations * len(TRACE) * 8, factor(self, "iterations", "learner.")),
        ]
        if self.normalization != "none":
            needs.append(need(2 * 2 * n * moves * (spaces.obs + 1) * 8, dirs, ("env.horizon", spaces.horizon,
                                                                               moves / 251)))
        return needs


@dataclass(frozen=True)
class Monitor:
    """The routes' prefix tree. State 0 is the root (nothing reached); state m > 0 was entered by
    reaching ``goals[m]``; ``children[m]`` pads with -1; a leaf (no child) is the spec satisfied."""

    goals: np.ndarray  # (M, 2)
    children: np.ndarray  # (M, K) int
    depth: np.ndarray  # (M,)

    @classmethod
    def from_routes(cls, routes: list[list[tuple[float, float]]]) -> Monitor:
        goals, kids, depth = [(math.nan, math.nan)], [[]], [0]
        for route in routes:
            node = 0
            for point in route:
                nxt = next((c for c in kids[node] if goals[c] == point), None)
                if nxt is None:
                    nxt = len(goals)
                    goals.append(point)
                    kids.append([])
                    depth.append(depth[node] + 1)
                    kids[node].append(nxt)
                node = nxt
        width = max(map(len, kids))
        children = np.array([k + [-1] * (width - len(k)) for k in kids])
        return cls(np.array(goals, float), children, np.array(depth))

    @property
    def n_states(self) -> int:
        return len(self.goals)

    @property
    def n_choices(self) -> int:
        """The policy's extra outputs: stay, or one of at most K children."""
        return 1 + self.children.shape[1]

    @property
    def final(self) -> np.ndarray:
        return self.children[:, 0] < 0

    def margins(self, s: np.ndarray, q: np.ndarray, err: float) -> np.ndarray:
        """(B, K): err − L∞ distance of s to each child's goal of q (−inf where q has no such child)."""
        kids = self.children[q]
        goal = self.goals[np.maximum(kids, 0)]
        m = err - np.abs(goal - s[:, None, :]).max(axis=2)
        return np.where(kids >= 0, m, -np.inf)

    def step(self, s: np.ndarray, q: np.ndarray, reg: np.ndarray, choice: np.ndarray | None,
             err: float) -> tuple[np.ndarray, np.ndarray]:
        """The next monitor state and register: from the picked transition (``choice`` (B, 1 + K) scores;
        None: children first), the first enabled one, cyclically; staying is always enabled."""
        margin = self.margins(s, q, err)
        n_out = 1 + (self.children[q] >= 0).sum(axis=1)
        first = np.ones(len(q), dtype=np.int64) if choice is None else np.argmax(
            np.where(np.arange(self.n_choices) < n_out[:, None], choice, -np.inf), axis=1)
        first = np.where(n_out > 1, first, 0)
        q2, reg2 = q.copy(), reg.copy()
        undecided = np.ones(len(q), dtype=bool)
        rows = np.arange(len(q))
        for i in range(self.n_choices):
            cand = (first + i) % n_out
            stay = undecided & (cand == 0)
            k = np.maximum(cand - 1, 0)
            move = undecided & (cand > 0) & (margin[rows, k] > 0)
            q2[move] = self.children[q[move], k[move]]
            reg2[move] = np.minimum(reg[move], margin[move, k[move]])
            undecided &= ~(stay | move)
        return q2, reg2

    def shaped(self, s: np.ndarray, q: np.ndarray, reg: np.ndarray, err: float, bound: float) -> np.ndarray:
        """The reference's shaped value of a product state that is not final (min reward 0)."""
        best = np.minimum(reg[:, None], self.margins(s, q, err)).max(axis=1)
        return best + bound * (self.depth[q] - self.depth.max())


@dataclass
class ProductRollouts:
    objective: np.ndarray  # (B,) the shaped objective
    satisfied: np.ndarray  # (B,) the spec's monitor ended in a leaf
    reached: np.ndarray  # (B,) the task's goal region entered without a collision
    crashed: np.ndarray
    steps: np.ndarray  # env steps
    visited: np.ndarray  # (n, 3) policy inputs seen, for the normaliser


def network_size(sizes: tuple[int, ...]) -> int:
    """Parameters of one MLP with these layer widths."""
    return sum(a * b + b for a, b in itertools.pairwise(sizes))


class MonitorPolicies:
    """One tanh MLP per monitor state on (observation, register), outputs (action, transition scores);
    ``thetas`` (P, M·D): rollout i runs ``thetas[i]`` (P = 1: one policy for all). ``mlp`` holds the
    widths, the action scale and the normaliser."""

    def __init__(self, mlp: MLPPolicy, n_states: int, thetas: np.ndarray) -> None:
        self.mlp, self.n_states = mlp, n_states
        self.thetas = thetas.reshape(len(thetas), n_states, network_size(mlp.sizes))

    def __call__(self, obs: np.ndarray, q: np.ndarray, rows: np.ndarray) -> np.ndarray:
        out = np.empty((len(obs), self.mlp.sizes[-1]))
        which = rows if len(self.thetas) > 1 else np.zeros(len(rows), dtype=np.int64)
        for m in np.unique(q):
            sel = q == m
            thetas = self.thetas[which[sel], m] if len(self.thetas) > 1 else self.thetas[0, m][None]
            out[sel] = self.mlp.forward(thetas, obs[sel])
        return out


def product_rollouts(problem: Any, monitor: Monitor, policies: MonitorPolicies, starts: np.ndarray, err: float,
                     greedy: bool, bound: float = 0.0, keep_visited: bool = False,
                     visit_rows: int | None = None, rng: np.random.Generator | None = None) -> ProductRollouts:
    """B = len(starts) episodes of the final task with the monitor beside them, all advancing together
    (``err``, ``greedy``, ``bound``: the config's ``err``, ``monitor == "greedy"``, ``local_reward_bound``;
    ``rng``: the ant's reset noise)."""
    if getattr(problem, "engine", "numpy") == "compiled":
        mlp = policies.mlp
        out = rooms_kernels.product_rollouts(
            problem.geometry, problem.regions, mlp.sizes, policies.thetas.reshape(len(policies.thetas), -1),
            mlp.obs_mean, mlp.obs_std, mlp.action_scale, starts, problem.horizon + 1, monitor.goals, monitor.children,
            monitor.depth, err, bound, greedy, keep_visited, len(starts) if visit_rows is None else visit_rows)
        return ProductRollouts(*out)
    b = len(starts)
    sim = problem.sim_reset(starts, rng)
    episodes = Episodes(problem, problem.sim_position(sim))
    s = episodes.positions  # the positions, moved in place by ``episodes``: what the monitor reads
    act = len(problem.action_scale)
    q = np.zeros(b, dtype=np.int64)
    reg = np.full(b, err)
    best = np.full(b, -np.inf)  # shaped value over the states spent in the current monitor state
    visited = []

    def monitor_step(live: np.ndarray, out: np.ndarray) -> None:
        val = monitor.shaped(s[live], q[live], reg[live], err, bound)
        best[live] = np.maximum(best[live], val)
        q2, reg[live] = monitor.step(s[live], q[live], reg[live], None if greedy else out[:, act:], err)
        best[live] = np.where(q2 != q[live], -np.inf, best[live])  # a new monitor state: its own maximum
        q[live] = q2

    for t in range(problem.horizon + 1):
        live = episodes.live()
        obs = np.column_stack([problem.sim_observe(sim[live], t), reg[live]])
        if keep_visited:  # the inputs of the first ``visit_rows`` rollouts (the training ones)
            visited.append(obs if visit_rows is None else obs[live < visit_rows])
        out = policies(obs, q[live], live)
        monitor_step(live, out)  # the monitor reads the state the action is taken in, as the reference
        sim[live], blocked = problem.sim_step(sim[live], out[:, :act])
        if not episodes.move(live, problem.sim_position(sim[live]), blocked):
            break
    everyone = np.arange(b)
    final_obs = np.column_stack([problem.sim_observe(sim, episodes.steps), reg])
    for _ in range(2):  # the reference's wrapper repeats the final state twice for the monitor
        final_obs[:, -1] = reg
        monitor_step(everyone, policies(final_obs, q, everyone))
    final = monitor.final[q]
    objective = np.where(final, reg, best)
    return ProductRollouts(objective, final, episodes.reached, episodes.crashed, episodes.steps,
                           np.concatenate(visited) if keep_visited else np.empty((0, problem.obs_dim + 1)))


class SpectRLReferenceStats(ReferenceStats):
    """SpectRL's normaliser (Q1, also in its own ARS): as ARS's reference one, the second moment
    starting at ones."""

    def __init__(self, dim: int) -> None:
        super().__init__(dim)
        self.total_sq = np.ones(dim)


def _normaliser(name: str, dim: int) -> RunningStats | None:
    if name == "reference":
        return SpectRLReferenceStats(dim)
    cls = NORMALISERS.get(name)
    return cls(dim) if cls else None


TRACE = ("samples", "objective_mean", "objective_max", "satisfied", "success", "crash", "test_success",
         "test_objective", "step_size")


class SpectRL(Learner):
    """``learner.kind = "spectrl"`` (with ``algorithm = "spectrl"``): the whole task's product-MDP policy.

    Its state (a torch payload) carries the current and the best policy, the normaliser and α from
    round to round: the rounds are one long ARS run, as the reference's single call, cut into
    evaluated chunks of ``iterations``."""

    name = "spectrl"
    budget = "iterations"
    config = SpectRLConfig

    def train(self, job: TrainJob) -> TrainOutput:
        cfg: SpectRLConfig = job.config
        problem = job.problem
        monitor = Monitor.from_routes(parse_routes(cfg.spec))
        rng = np.random.default_rng(job.seed)
        sizes = (problem.obs_dim + 1, *cfg.hidden, len(problem.action_scale) + monitor.n_choices)
        scale = np.concatenate([problem.action_scale, np.ones(monitor.n_choices)])
        state = self._restore(job, rng)
        resumed_from = None if state is None else int(state["done"])
        if state is None:
            state = (self._from_payload(job.previous) if job.previous is not None
                     else self._initial(sizes, scale, monitor, cfg, rng))
            state |= {"done": 0, "samples_round": 0, "trace": np.zeros((cfg.iterations, len(TRACE)))}
        mlp = MLPPolicy(sizes, scale, np.zeros(0), *state["norm"])
        stats = self._stats(cfg, state, sizes[0])
        greedy = cfg.monitor == "greedy"
        n, b = cfg.directions, cfg.top
        theta = state["theta"]
        d = theta.size
        delta, thetas = np.empty((n, d)), np.empty((2 * n + cfg.test_rollouts, d))
        t = cfg.test_rollouts
        starts = lambda k: problem.initial_starts(problem.regions.initial, k, rng)  # noqa: E731
        while state["done"] < cfg.iterations:
            # the test of the current policy rides in this iteration's batch: the same θ and normaliser
            # the reference tests after the previous update, and its α decides this update's step
            test_rows = 0 if state["tested"] else t
            standard_normal(rng, delta)
            np.add(theta, cfg.noise * delta, out=thetas[:n])
            np.subtract(theta, cfg.noise * delta, out=thetas[n:2 * n])
            thetas[2 * n:] = theta
            ro = product_rollouts(problem, monitor, MonitorPolicies(mlp, monitor.n_states, thetas[:2 * n + test_rows]),
                                  starts(2 * n + test_rows), cfg.err, greedy, cfg.local_reward_bound,
                                  keep_visited=stats is not None, visit_rows=2 * n, rng=rng)
            test = self._tested(state, theta, mlp, ro.objective[2 * n:], ro.satisfied[2 * n:], cfg) if test_rows \
                else (np.nan, np.nan)
            theta = theta + ars_update(delta, ro.objective[:n], ro.objective[n:2 * n], b,
                                       float(state["alpha"]) * cfg.noise)
            if stats is not None:
                stats.push(ro.visited)
                mlp.obs_mean, mlp.obs_std = stats.mean_std()
            train = slice(0, 2 * n)
            state["samples_round"] += int(ro.steps[train].sum())
            state["trace"][state["done"]] = (state["samples_round"], ro.objective[train].mean(),
                                             ro.objective[train].max(), ro.satisfied[train].mean(),
                                             ro.reached[train].mean(), ro.crashed[train].mean(), *test, state["alpha"])
            state |= {"done": state["done"] + 1, "theta": theta, "norm": (mlp.obs_mean, mlp.obs_std), "tested": False}
            if stats is not None:
                state["stats"] = (stats.n, stats.total, stats.total_sq)
            saved = self._maybe_save(job, state, rng)
            record = {"unit": "iterations", "done": int(state["done"]), "total": cfg.iterations,
                      "success": float(ro.reached[train].mean())}
            job.report(lambda r=record: r, saved)
        if not state["tested"]:  # the round's last policy, tested alone
            ro = product_rollouts(problem, monitor, MonitorPolicies(mlp, monitor.n_states, theta[None]), starts(t),
                                  cfg.err, greedy, cfg.local_reward_bound, rng=rng)
            self._tested(state, theta, mlp, ro.objective, ro.satisfied, cfg)
            state["tested"] = True
        trace = pd.DataFrame(state["trace"], columns=list(TRACE)).assign(iteration=np.arange(1, cfg.iterations + 1))
        trace["samples"] = trace.samples.astype(np.int64)
        meta: dict[str, Any] = {"samples": int(state["samples_round"]), "used": cfg.iterations, "stopped_early": False,
                                "spec_states": monitor.n_states}
        if resumed_from is not None:
            meta["resumed_from_iteration"] = resumed_from
        policy = self._payload(state) | {
            "sizes": list(sizes), "action_scale": torch.from_numpy(scale.copy()), "err": cfg.err, "greedy": greedy,
            "monitor_goals": torch.from_numpy(monitor.goals.copy()),
            "monitor_children": torch.from_numpy(monitor.children.copy()),
            "monitor_depth": torch.from_numpy(monitor.depth.copy())}
        return TrainOutput(policy, meta, trace[["iteration", *TRACE]])

    @staticmethod
    def _tested(state: dict[str, Any], theta: np.ndarray, mlp: MLPPolicy, objective: np.ndarray,
                satisfied: np.ndarray, cfg: SpectRLConfig) -> tuple[float, float]:
        """The reference's bookkeeping after a test: keep the best policy (by success, then objective) and
        halve α once the success passes 80 % with a positive objective."""
        success, mean = float(satisfied.mean()), float(objective.mean())
        if (success, mean) >= (float(state["best_success"]), float(state["best_objective"])):
            state |= {"best_theta": theta.copy(), "best_norm": (mlp.obs_mean.copy(), mlp.obs_std.copy()),
                      "best_success": success, "best_objective": mean}
        if success > 0.8 and mean > 0:
            state["alpha"] = max(float(state["alpha"]) / 2, cfg.min_step_size)
        return success, mean

    @staticmethod
    def _initial(sizes: tuple[int, ...], scale: np.ndarray, monitor: Monitor, cfg: SpectRLConfig,
                 rng: np.random.Generator) -> dict[str, Any]:
        theta = np.concatenate([MLPPolicy.initial(sizes, scale, rng).theta for _ in range(monitor.n_states)])
        norm = (np.zeros(sizes[0]), np.ones(sizes[0]))
        return {"theta": theta, "norm": norm, "alpha": cfg.step_size, "best_theta": theta.copy(), "best_norm": norm,
                "best_success": -1.0, "best_objective": -np.inf, "stats": None, "tested": False}

    @staticmethod
    def _stats(cfg: SpectRLConfig, state: dict[str, Any], dim: int) -> RunningStats | None:
        stats = _normaliser(cfg.normalization, dim)
        if stats is not None and state.get("stats") is not None:
            stats.n, total, total_sq = state["stats"]
            stats.total, stats.total_sq = np.array(total, float), np.array(total_sq, float)
        return stats

    # ------------------------------------------------------------------ payloads and checkpoints
    @staticmethod
    def _payload(state: dict[str, Any]) -> dict[str, Any]:
        """The learning state as tensors and plain numbers (loads with ``weights_only``)."""
        def t(x: Any) -> torch.Tensor:
            return torch.from_numpy(np.array(x, dtype=float))

        out: dict[str, Any] = {
            "theta": t(state["theta"]), "best_theta": t(state["best_theta"]),
            "obs_mean": t(state["norm"][0]), "obs_std": t(state["norm"][1]),
            "best_obs_mean": t(state["best_norm"][0]), "best_obs_std": t(state["best_norm"][1]),
            "alpha": float(state["alpha"]), "best_success": float(state["best_success"]),
            "best_objective": float(state["best_objective"]), "tested": bool(state["tested"]),
        }
        if state.get("stats") is not None:
            n, total, total_sq = state["stats"]
            out |= {"stats_n": int(n), "stats_total": t(np.asarray(total, float).copy()),
                    "stats_total_sq": t(np.asarray(total_sq, float).copy())}
        return out

    @staticmethod
    def _from_payload(p: dict[str, Any]) -> dict[str, Any]:
        a = lambda k: p[k].numpy().astype(float)  # noqa: E731
        return {"theta": a("theta"), "best_theta": a("best_theta"), "norm": (a("obs_mean"), a("obs_std")),
                "best_norm": (a("best_obs_mean"), a("best_obs_std")), "alpha": p["alpha"],
                "best_success": p["best_success"], "best_objective": p["best_objective"], "tested": p["tested"],
                "stats": (p["stats_n"], a("stats_total"), a("stats_total_sq")) if "stats_n" in p else None}

    def _maybe_save(self, job: TrainJob, state: dict[str, Any], rng: np.random.Generator) -> bool:
        every = job.checkpoint_iterations
        if job.checkpoint is None or every <= 0 or state["done"] % every or state["done"] >= job.config.iterations:
            return False
        payload = self._payload(state)
        payload |= {"done": int(state["done"]), "samples_round": int(state["samples_round"]),
                    "trace": torch.from_numpy(state["trace"].copy()), "rng": json.dumps(rng.bit_generator.state)}
        path, = job.checkpoint_files(".pt")
        save_atomically(path, lambda f: torch.save(payload, f))
        return True

    def _restore(self, job: TrainJob, rng: np.random.Generator) -> dict[str, Any] | None:
        if job.checkpoint is None:
            return None
        payload = load_checkpoint(job.checkpoint_files(".pt")[0])
        if payload is None:
            return None
        rng.bit_generator.state = json.loads(payload["rng"])
        return self._from_payload(payload) | {"done": payload["done"], "samples_round": payload["samples_round"],
                                              "trace": payload["trace"].numpy().copy()}

    # ------------------------------------------------------------------ the policy in the final task
    def actor(self, state: dict[str, Any], problem: Problem) -> Actor:
        raise TypeError("a SpectRL policy depends on its monitor's state: it runs through task_rollouts, "
                        "not as an option")

    def task_rollouts(self, states: list[dict[str, Any]], problem: Problem, starts: np.ndarray,
                      rng: np.random.Generator) -> TaskRollouts:
        """The best policy so far in the final task, its monitor beside it (all from the stored state)."""
        p, = states
        monitor = Monitor(p["monitor_goals"].numpy(), p["monitor_children"].numpy(), p["monitor_depth"].numpy())
        mlp = MLPPolicy(tuple(p["sizes"]), p["action_scale"].numpy(), np.zeros(0), p["best_obs_mean"].numpy(),
                        p["best_obs_std"].numpy())
        ro = product_rollouts(problem, monitor, MonitorPolicies(mlp, monitor.n_states, p["best_theta"].numpy()[None]),
                              starts, float(p["err"]), bool(p["greedy"]), rng=rng)
        return TaskRollouts(ro.reached, ro.steps, ro.crashed)


__all__ = ["Monitor", "SpectRL", "SpectRLConfig", "product_rollouts"]
