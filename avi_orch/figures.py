"""Figures drawn from the store (or from exported tables, bench/redraw.py): learning curves and maps of
regions, plans and trajectories.

Each function returns the numbers it drew (a DataFrame or a dict), so what a
figure shows can be checked against the store's tables.
"""

from __future__ import annotations

import importlib
import textwrap
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")  # non-interactive: figures go to files
import matplotlib.pyplot as plt
import numpy as np
import pandas as pd
from matplotlib.patches import FancyArrowPatch, Rectangle

from avi_orch.progress import counted
from avi_orch.store import Store
from avi_orch.tables import table

X_LABELS = {"samples": "environment samples (steps)", "minutes": "wall time (minutes)"}
Y_COLUMNS = {"success": ("success_rate", "success rate"), "return": ("discounted_return", "discounted return")}
BANDS = {"std": ("mean", 1.0), "paper": ("max", 0.5)}  # x over runs, band half-width in stds


def evaluations(store: Store, runs: list[str]) -> pd.DataFrame:
    """The evaluations table of ``runs`` with each run's ``task`` (name): what the curves are drawn from."""
    ev = table(store, "evaluations")
    ev = ev[ev.run.isin(runs)]
    missing = sorted(set(runs) - set(ev.run))
    if missing:
        raise ValueError(f"no evaluations for run(s) {', '.join(missing)}; see 'avi-orch runs'")
    tasks = table(store, "runs").set_index("run")["task"]
    return ev.assign(task=ev.run.map(tasks))


def curve_data(store: Store, runs: list[str], x: str = "samples", y: str = "success",
               bands: str = "std") -> pd.DataFrame:
    """Per task and round: mean and std over the task's runs (seeds), truncated to the shortest run
    (``curves_of`` on the store's evaluations of ``runs``)."""
    return curves_of(evaluations(store, runs), x, y, bands)


def curves_of(ev: pd.DataFrame, x: str = "samples", y: str = "success", bands: str = "std") -> pd.DataFrame:
    """Per task and round of an evaluations table with a ``task`` column (one curve per task, in order of
    appearance): mean and std over the task's runs (seeds), truncated to the shortest run.

    Only measured points are drawn (the paper's figures also start each curve at an unmeasured
    (0, 0)). ``bands``: ``"std"``, x is the mean over runs and the band mean ± std; ``"paper"``, as the
    paper draws them (facts §7.3), x is the maximum over runs and the band mean ± 0.5 std. ``band`` is
    the band's half-width.
    """
    if bands not in BANDS:
        raise ValueError(f"bands: {bands!r} is not one of {', '.join(BANDS)}")
    x_of, width = BANDS[bands]
    ev = ev.assign(minutes=ev.wall_seconds / 60.0)
    ycol = Y_COLUMNS[y][0]
    rows = []
    for task, group in ev.groupby("task", sort=False):
        last = group.groupby("run").iteration.max().min()
        group = group[group.iteration <= last]
        for it, g in group.groupby("iteration"):
            std = float(g[ycol].std(ddof=0))
            rows.append({"task": task, "iteration": int(it), "x": float(getattr(g[x], x_of)()),
                         "y_mean": float(g[ycol].mean()), "y_std": std, "band": width * std, "n_runs": len(g)})
    return pd.DataFrame(rows)


def plot_curves(store: Store, runs: list[str], out: str | Path, x: str = "samples", y: str = "success",
                bands: str = "std") -> pd.DataFrame:
    """Learning curves: one line per task, the mean over its runs with a band (``curve_data``)."""
    return draw_curves(curve_data(store, runs, x, y, bands), out, x, y, bands)


def plot_curves_of(ev: pd.DataFrame, out: str | Path, x: str = "samples", y: str = "success",
                   bands: str = "std") -> pd.DataFrame:
    """``plot_curves`` from an evaluations table with a ``task`` column (no store: exported data)."""
    return draw_curves(curves_of(ev, x, y, bands), out, x, y, bands)


def draw_curves(data: pd.DataFrame, out: str | Path, x: str = "samples", y: str = "success",
                bands: str = "std") -> pd.DataFrame:
    """Draw ``curves_of``'s points to ``out``: one line per task with its band; returns ``data``."""
    fig, ax = plt.subplots(figsize=(7, 4.5))
    for task, d in data.groupby("task", sort=False):
        line, = ax.plot(d.x, d.y_mean, marker="o", markersize=3, label=f"{task} ({counted(d.n_runs.max(), 'run')})")
        low, high = d.y_mean - d.band, d.y_mean + d.band
        if y == "success":  # a probability: keep the band inside [0, 1]
            low, high = low.clip(0, 1), high.clip(0, 1)
        ax.fill_between(d.x, low, high, color=line.get_color(), alpha=0.2)
    ax.set_xlabel(X_LABELS[x])
    ax.set_ylabel(Y_COLUMNS[y][1])
    ax.set_ylim(-0.02, 1.02 if y == "success" else None)
    spread = "mean ± std" if bands == "std" else "mean ± 0.5 std, x the max"
    title = " vs ".join(data.task.unique()) + f": {Y_COLUMNS[y][1]} ({spread} over runs)"
    ax.set_title(textwrap.fill(title, 70), fontsize=10)
    _save(fig, ax, out)
    return data


def draw_runs(ev: pd.DataFrame, out: str | Path, x: str = "samples", y: str = "success") -> pd.DataFrame:
    """One line per run (seed), each out to its own last round: for a few seeds whose run lengths
    differ (runs stopped at a target), where ``curves_of``'s mean stops at the shortest run. Returns
    the points drawn (task, run, iteration, x, y)."""
    ev = ev.assign(minutes=ev.wall_seconds / 60.0)
    ycol = Y_COLUMNS[y][0]
    data = pd.DataFrame({"task": ev.task, "run": ev.run, "iteration": ev.iteration, "x": ev[x], "y": ev[ycol]})
    fig, ax = plt.subplots(figsize=(7, 4.5))
    for (task, run), d in data.groupby(["task", "run"], sort=False):
        ax.plot(d.x, d.y, marker="o", markersize=3, label=f"{task}: {run}")
    ax.set_xlabel(X_LABELS[x])
    ax.set_ylabel(Y_COLUMNS[y][1])
    ax.set_ylim(-0.02, 1.02 if y == "success" else None)
    ax.set_title(textwrap.fill(" vs ".join(data.task.unique()) + f": {Y_COLUMNS[y][1]}, each run", 70), fontsize=10)
    _save(fig, ax, out)
    return data


def transfer_data(store: Store, learning_runs: list[str], transfer_runs: list[str], bands: str = "std") -> pd.DataFrame:
    """Facts §7.3 (d): the first (up to 3) rounds of A-AVI learning a task, and the transfer
    (``transfer_of`` on the store's evaluations)."""
    return transfer_of(evaluations(store, learning_runs), evaluations(store, transfer_runs), bands)


def transfer_of(learning_ev: pd.DataFrame, transfer_ev: pd.DataFrame, bands: str = "std") -> pd.DataFrame:
    """Facts §7.3 (d): the first (up to 3) rounds of A-AVI learning a task (``learning_ev``, with a
    ``task`` column), and the transfer (``transfer_ev``): flat at the mean success of the transfer runs
    (R-AVI with reused options) from their mean sample count on, out to the learning curve's last x."""
    learning = curves_of(learning_ev, "samples", "success", bands)
    learning = learning[learning.iteration <= 3]
    t = transfer_ev
    x_t, y_t = float(getattr(t.samples, BANDS[bands][0])()), float(t.success_rate.mean())
    band = BANDS[bands][1] * float(t.success_rate.std(ddof=0))
    x_end = max(float(learning.x.max()), x_t)
    rows = [{"curve": "transfer", "x": x_t, "y_mean": y_t, "band": band},
            {"curve": "transfer", "x": x_end, "y_mean": y_t, "band": band}]
    rows += [{"curve": "learning", "x": r.x, "y_mean": r.y_mean, "band": r.band} for r in learning.itertuples()]
    return pd.DataFrame(rows)


def plot_transfer(store: Store, learning_runs: list[str], transfer_runs: list[str], out: str | Path,
                  bands: str = "std") -> pd.DataFrame:
    """The transfer figure (``transfer_data``): success against samples."""
    return draw_transfer(transfer_data(store, learning_runs, transfer_runs, bands), out, len(learning_runs),
                         len(transfer_runs))


def draw_transfer(data: pd.DataFrame, out: str | Path, n_learning: int, n_transfer: int) -> pd.DataFrame:
    """Draw ``transfer_of``'s points to ``out`` (the runs' counts label the curves); returns ``data``."""
    fig, ax = plt.subplots(figsize=(7, 4.5))
    labels = {"learning": f"A-AVI from scratch ({counted(n_learning, 'run')})",
              "transfer": f"R-AVI with reused options ({counted(n_transfer, 'run')})"}
    for curve, d in data.groupby("curve", sort=False):
        line, = ax.plot(d.x, d.y_mean, marker="o", markersize=3, label=labels[curve],
                        drawstyle="steps-post" if curve == "transfer" else "default")
        ax.fill_between(d.x, (d.y_mean - d.band).clip(0, 1), (d.y_mean + d.band).clip(0, 1), color=line.get_color(),
                        alpha=0.2, step="post" if curve == "transfer" else None)
    ax.set_xlabel(X_LABELS["samples"])
    ax.set_ylabel("success rate")
    ax.set_ylim(-0.02, 1.02)
    ax.set_title("transfer: re-planning with stored options against learning the task", fontsize=10)
    _save(fig, ax, out)
    return data


def _save(fig: Any, ax: Any, out: str | Path) -> None:
    """A curve figure's grid and legend, written to ``out``."""
    ax.grid(alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    fig.tight_layout()
    fig.savefig(out, dpi=120)
    plt.close(fig)


class Recorded:
    """A problem that keeps every position it reports, on the numpy engine (the compiled rooms kernel
    reports none): run one episode at a time, its positions are that episode's path."""

    engine = "numpy"

    def __init__(self, problem: Any) -> None:
        self.problem, self.path = problem, []

    def __getattr__(self, name: str) -> Any:
        return getattr(self.problem, name)

    def sim_position(self, sim: np.ndarray) -> np.ndarray:
        pos = self.problem.sim_position(sim)
        self.path.extend(pos.copy())
        return pos


def whole_task_paths(store: Store, run: str, task: Any, problem: Any, plan: pd.DataFrame, iteration: int,
                     n: int, seed: int = 0) -> list[np.ndarray]:
    """``n`` episodes of a whole-task baseline's policy of round ``iteration``, as its evaluate stage runs
    it: a policy with its own memory (SpectRL's monitor, HIRO's subgoal) through its learner's
    ``task_rollouts``, flat's one option through the task's. Each is its (steps + 1, 2) positions."""
    from avi_orch.learners import LEARNERS
    from avi_orch.stages.common import option_choice

    refs = store.run_refs(run)
    train = refs[(refs.stage == "train") & (refs["round"] == iteration)]
    if train.empty:
        return []
    state, learner = store.read(train.key.iloc[0]), LEARNERS.get(task.learner_kind)
    rng = np.random.default_rng(seed)
    paths = []
    for start in problem.initial_starts(problem.regions.initial, n, rng):
        recorded = Recorded(problem)
        if learner.task_rollouts([state], recorded, start[None], rng) is not None:
            paths.append(np.array(recorded.path))
            continue
        ro = problem.task_rollouts([learner.actor(state, problem)], option_choice(problem, plan), start[None], rng,
                                   record=True)
        paths.append(ro.trajectories[: ro.steps[0] + 1, 0])
    return paths


def show_map(store: Store, run: str, out: str | Path, iteration: int | None = None, trajectories: int = 5,
             seed: int = 0) -> dict[str, Any]:
    """The environment (drawn by its family) with regions, edges, the plan (with P̂), sampled
    trajectories of the hierarchical policy and the start states D, for one round of a run."""
    from avi_orch.api import Run, RunError
    from avi_orch.baselines.flat import flat_task
    from avi_orch.families import FAMILIES
    from avi_orch.task import WHOLE_TASK, parse_task

    info = store.run_info(run)
    if info is None:
        raise ValueError(f"no run named {run!r}; see 'avi-orch runs'")
    task = parse_task(info["task"], f"{run}/task.toml")
    whole_task = task.algorithm in WHOLE_TASK
    if whole_task:  # the task it ran: the initial and the goal region, one edge (baselines.flat)
        task = flat_task(task)
    refs = store.run_refs(run)
    plans = table(store, "plans", run=run)
    if plans.empty:
        raise ValueError(f"run {run!r} has no plan yet")
    iteration = int(plans.iteration.max()) if iteration is None else iteration
    plan = plans[plans.iteration == iteration]
    if plan.empty:
        raise ValueError(f"run {run!r} has no round {iteration}; rounds are 1..{int(plans.iteration.max())}")
    adp = table(store, "adp", run=run)
    adp = adp[adp.iteration == iteration]
    family = FAMILIES.get(task.family)
    background = importlib.import_module(family.map_module)
    problem = family.problem(task.problem())
    names = problem.regions.names
    fig, ax = plt.subplots(figsize=(7.5, 7.5))
    (x0, x1), (y0, y1) = background.draw_background(ax, task.env)
    for i, reg in enumerate(problem.regions.regions):
        colour = "tab:green" if i == problem.regions.initial else "tab:red" if i == problem.regions.goal else \
            "tab:blue"
        ax.add_patch(Rectangle((reg.low[0], reg.low[1]), reg.high[0] - reg.low[0], reg.high[1] - reg.low[1],
                               fill=True, alpha=0.35, color=colour, lw=1.5))
        c = reg.centre
        ax.text(c[0], c[1] + 1.3, reg.name, ha="center", fontsize=6.5, color=colour,
                bbox={"facecolor": "white", "alpha": 0.7, "pad": 0.5, "lw": 0})
    dist = refs[(refs.stage == "collect") & (refs["round"] == iteration)]
    if dist.empty:  # a transfer run draws its start states from the distribution it reused
        dist = refs[refs.stage == "distribution"]
    n_points = 0
    if len(dist):
        d = store.read(dist.key.iloc[0])
        n_points = len(d)
        ax.scatter(d.s0, d.s1, s=2, color="tab:purple", alpha=0.4, label=f"start states D ({n_points})")
    centres = np.array([reg.centre for reg in problem.regions.regions])
    plan_edges = []
    by_region = plan.set_index("region")
    for q, out_edges in enumerate(problem.edges):
        for t in out_edges:
            ax.add_patch(FancyArrowPatch(centres[q], centres[t], arrowstyle="-|>", mutation_scale=8, color="0.6",
                                         lw=0.6, alpha=0.7, shrinkA=6, shrinkB=6,
                                         connectionstyle="arc3,rad=0.12"))  # both directions stay visible
        chosen = by_region.loc[names[q], "target"] if len(out_edges) else ""
        if chosen and bool(by_region.loc[names[q], "on_plan"]):
            t = names.index(chosen)
            row = adp[(adp.source == names[q]) & (adp.target == chosen) & (adp.successor == chosen)] if len(adp) \
                else adp  # a whole-task run has no ADP
            col = "probability" if "probability" in row and row["probability"].notna().any() else "p_low"
            label = f"P̂ {row[col].iloc[0]:.2f}" if len(row) else "" if whole_task else "P̂ 0"
            if col == "p_low" and len(row):
                label = f"P̂ [{row.p_low.iloc[0]:.2f}, {row.p_up.iloc[0]:.2f}]"
            ax.add_patch(FancyArrowPatch(centres[q], centres[t], arrowstyle="-|>", mutation_scale=14,
                                         color="tab:orange", lw=2.5, shrinkA=6, shrinkB=6))
            mid = (centres[q] + centres[t]) / 2
            ax.text(mid[0], mid[1], label, fontsize=7, color="tab:orange", ha="center",
                    bbox={"facecolor": "white", "alpha": 0.8, "pad": 0.5, "lw": 0})
            plan_edges.append((names[q], chosen, label))
    paths: list[np.ndarray] = []
    if trajectories and whole_task:
        paths = whole_task_paths(store, run, task, problem, plan, iteration, trajectories, seed)
    elif trajectories:
        try:
            policy = Run(store, run).policy(iteration)
        except RunError:  # a round whose options are not all trained yet: the map without trajectories
            policy = None
        if policy is not None:
            rng = np.random.default_rng(seed)
            starts = problem.initial_starts(problem.regions.initial, trajectories, rng)
            ro = problem.task_rollouts(policy.actors, policy.choice, starts, rng, record=True,
                                       option_clock=policy.option_clock)
            paths = [ro.trajectories[: ro.steps[k] + 1, k] for k in range(trajectories)]
    for k, path in enumerate(paths):
        ax.plot(path[:, 0], path[:, 1], lw=0.9, color="tab:cyan", alpha=0.9,
                label=(f"{task.algorithm} policy" if whole_task else "hierarchical policy") if k == 0 else None)
    drawn = len(paths)
    ev = table(store, "evaluations", run=run)
    ev = ev[ev.iteration == iteration]
    success = f", success {ev.success_rate.iloc[0]:.2f}" if len(ev) else ""
    ax.set_xlim(x0, x1)
    ax.set_ylim(y0, y1)
    ax.set_aspect("equal")
    ax.set_xlabel("s0")
    ax.set_ylabel("s1")
    ax.set_title(f"{task.name}, round {iteration}{success}\n"
                 + ("green: initial, red: goal, orange: the task's one edge" if whole_task else
                    "green: initial, red: goal, orange: plan (P̂: estimated discounted transition)"), fontsize=10)
    handles, _ = ax.get_legend_handles_labels()
    if handles:
        ax.legend(loc="upper left", fontsize=7, framealpha=0.9)
    fig.tight_layout()
    fig.savefig(out, dpi=120)
    plt.close(fig)
    return {"iteration": iteration, "plan_edges": plan_edges, "distribution_points": n_points,
            "trajectories": drawn, "paths": paths}
