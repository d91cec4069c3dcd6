"""One option's TD3 training alone: is an edge learnable under these learner settings?

Trains the option of edge SOURCE->TARGET of a TD3 task (default ``jobs/ant_maze.toml``) from its
source region's own start sampler, with the task's learner settings and ``--set`` overrides, and
prints every ``--every`` counted steps the last 50 training episodes' success and mean final
distance to the target's centre. No store, no A-AVI: a quick way to see why an edge is stuck, and
to compare settings (run two at once, one per core).

    python bench/edge_bench.py --edge r2-goal --steps 250000 --set learner.train_every=2
    python bench/edge_bench.py --edge r2-goal --steps 250000 --set learner.train_every=2 \\
        --set learner.observation_normalization=running
"""

from __future__ import annotations

import argparse
import json
import sys
import time
import tomllib
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--task", default=str(ROOT / "jobs" / "ant_maze.toml"))
    parser.add_argument("--edge", required=True, help="SOURCE-TARGET by region names, e.g. r2-goal")
    parser.add_argument("--steps", type=int, default=100_000, help="counted env steps")
    parser.add_argument("--every", type=int, default=10_000, help="print a line every this many steps")
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--set", dest="settings", action="append", default=[], metavar="KEY=VALUE")
    args = parser.parse_args()
    for flag, value in (("--steps", args.steps), ("--every", args.every)):
        if value <= 0:
            sys.exit(f"edge_bench: error: {flag} must be a positive whole number (got {value})")

    import torch

    from avi_orch.families import FAMILIES
    from avi_orch.learners.td3 import TD3, TD3Config, TD3Progress, train_td3
    from avi_orch.task import TaskError, apply_overrides, task_from_dict

    torch.set_num_threads(1)
    try:
        task = task_from_dict(apply_overrides(tomllib.loads(Path(args.task).read_text()), args.settings), args.task)
    except (OSError, tomllib.TOMLDecodeError) as exc:
        sys.exit(f"edge_bench: error: --task {args.task}: {exc}; give a TD3 task file such as jobs/ant_maze.toml")
    except TaskError as exc:
        sys.exit(f"edge_bench: error: {exc}")
    if not isinstance(task.learner, TD3Config):
        sys.exit(f"edge_bench: error: {args.task} trains its options with {task.learner_kind!r}; give a TD3 task")
    names = task.regions.names
    # region names may hold hyphens themselves (AntPush's top-left): split where both halves are names
    splits = [(s, t) for s in names for t in names if args.edge == f"{s}-{t}"]
    source, target = splits[0] if splits else ("", "")
    if not splits or names.index(target) not in task.edges[names.index(source)]:
        sys.exit(f"edge_bench: error: --edge {args.edge!r} is not an edge of {args.task}; its regions are {names}")
    problem = FAMILIES.get(task.family).problem(task.problem())
    q, t = names.index(source), names.index(target)
    agent = TD3(problem.obs_dim, problem.act_dim, problem.action_scale, task.learner, args.seed)
    env = problem.edge_env(q, t, task.learner.push_penalty)
    start, last = time.perf_counter(), 0

    def sampler(n: int, rng: np.random.Generator) -> np.ndarray:
        return problem.initial_starts(q, n, rng)

    def report(p: TD3Progress) -> None:
        recent = p.history[-50:]
        print(json.dumps({"edge": args.edge, "steps": p.steps, "wall_s": round(time.perf_counter() - start),
                          "success": round(float(np.mean([h["success"] for h in recent])), 2),
                          "distance": round(float(np.mean([h["distance"] for h in recent])), 2)}), flush=True)

    def on_episode(p: TD3Progress) -> None:
        nonlocal last
        if p.steps - last >= args.every:
            last = p.steps
            report(p)

    print(f"edge {args.edge} of {args.task}, seed {args.seed}, {args.steps:,} steps, settings {args.settings}",
          flush=True)
    progress = TD3Progress()
    try:
        train_td3(agent, env, sampler, progress, task.learner.warmup, args.steps, on_episode)
    except KeyboardInterrupt:  # it writes nothing, so nothing is lost
        sys.exit("edge_bench: interrupted")
    if progress.steps > last:  # the budget's end, short of the next --every
        report(progress)


if __name__ == "__main__":
    main()
