"""Which way SpectRL's final policy goes on a rooms task (the paper: SpectRL "picks the wrong path"):
the rooms each of its episodes passes through, in order, beside A-AVI's plan.

    python bench/spectrl_routes.py --store STORE RUN [RUN ...] [--episodes 100] [--csv routes.csv]

The last round's SpectRL policy (the stored best parameters and monitor, as the evaluate stage runs
them) acts in the final task from the initial region's sampler, one episode at a time on the numpy
engine, which records its positions (the compiled engine gives the same episodes up to float
rounding, FIDELITY A6). Per run and route: episodes, the share that reach the goal, their mean steps
and discounted return. A route is the list of rooms entered, "(row,col)" by the layout's partition.
"""

from __future__ import annotations

import argparse
import itertools
from typing import Any

import numpy as np
import pandas as pd

from avi_orch import open_store
from avi_orch.families import FAMILIES
from avi_orch.figures import Recorded
from avi_orch.learners import LEARNERS
from avi_orch.task import parse_task


def rooms_of(path: list[np.ndarray], partition: float) -> str:
    """The rooms entered along ``path``, in order, each once per visit."""
    cells = [tuple(int(c) for c in np.floor(p / partition)) for p in path]
    route = [cells[0]] + [c for prev, c in itertools.pairwise(cells) if c != prev]
    return " ".join(f"({a},{b})" for a, b in route)


def routes(store: Any, run: str, episodes: int, seed: int = 0) -> pd.DataFrame:
    info = store.run_info(run)
    if info is None:
        raise SystemExit(f"no run named {run!r} in the store; see 'avi-orch runs'")
    task = parse_task(info["task"], f"{run}/task.toml")
    if task.algorithm != "spectrl":
        raise SystemExit(f"run {run!r} is a {task.algorithm} run, not spectrl")
    refs = store.run_refs(run)
    train = refs[refs.stage == "train"]
    last = int(train["round"].max())
    state = store.read(train.loc[train["round"] == last, "key"].iloc[0])
    problem = FAMILIES.get(task.family).problem(task.problem())
    learner = LEARNERS.get(task.learner_kind)
    rng = np.random.default_rng(seed)
    rows = []
    for start in problem.initial_starts(problem.regions.initial, episodes, rng):
        rec = Recorded(problem)
        ro = learner.task_rollouts([state], rec, start[None], rng)
        rows.append({"route": rooms_of(rec.path, problem.geometry.partition), "reached": bool(ro.reached[0]),
                     "crashed": bool(ro.crashed[0]), "steps": int(ro.steps[0]),
                     "return": float(ro.discounted_return(problem.gamma)[0])})
    df = pd.DataFrame(rows)
    out = df.groupby("route").agg(episodes=("reached", "size"), reached=("reached", "mean"),
                                  crashed=("crashed", "mean"), steps=("steps", "mean"),
                                  discounted_return=("return", "mean")).reset_index()
    out.insert(0, "run", run)
    out.insert(1, "seed", int(info.get("seed", task.seed)))
    out.insert(2, "round", last)
    return out.sort_values("episodes", ascending=False)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--store", required=True)
    ap.add_argument("runs", nargs="+")
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--csv", help="also write the table here")
    args = ap.parse_args()
    store = open_store(args.store, readonly=True)
    try:
        table = pd.concat([routes(store, run, args.episodes) for run in args.runs], ignore_index=True)
    finally:
        store.close()
    print(table.to_string(index=False, float_format=lambda v: f"{v:.3f}"))
    if args.csv:
        table.to_csv(args.csv, index=False, float_format="%.6g")


if __name__ == "__main__":
    main()
