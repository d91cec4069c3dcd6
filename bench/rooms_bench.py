"""9-Rooms benchmark: time to first success >= 0.9, total time, env and ARS throughput.

Runs ``jobs/nine_rooms.toml`` (or --task) into a store and prints, from the
store's evaluations table, the wall seconds and samples to the first round with
success >= 0.9 and the total wall seconds; then the batched and B=1 rooms env
throughput and the ARS throughput (env steps/s) on one core.

    python bench/rooms_bench.py [--store artifacts/bench] [--task jobs/nine_rooms.toml] [--rounds N]
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def env_throughput(batch: int, seconds: float = 2.0) -> float:
    from avi_orch.envs import RoomsGeometry, builtin_layout

    layout = builtin_layout("nine-rooms")
    geometry = RoomsGeometry(layout)
    rng = np.random.default_rng(0)
    s = rng.uniform([10.5, 10.5], [17.5, 17.5], size=(batch, 2))
    actions = rng.uniform([-1, -np.pi / 2], [1, np.pi / 2], size=(256, batch, 2))
    steps, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        for a in actions[:32]:
            s2, blocked = geometry.step(s, a)
            s = np.where(blocked[:, None], s, s2)
            steps += batch
    return steps / (time.perf_counter() - t0)


def nine_rooms_problem():
    """9-Rooms with doorway regions, options of at most 21 steps, gamma 0.99 (the rooms family's problem)."""
    from avi_orch.families import FAMILIES
    from avi_orch.task import task_from_dict

    task = task_from_dict({"name": "bench", "env": {"kind": "rooms", "layout": "nine-rooms", "option_horizon": 20,
                                                    "gamma": 0.99}, "regions": {"kind": "doorways"}}, "bench")
    return FAMILIES.get(task.family).problem(task.problem())


def ars_throughput(seconds: float = 4.0) -> tuple[float, float]:
    from avi_orch.learners.ars import ARSConfig, train_ars
    from avi_orch.learners.policy import MLPPolicy

    problem = nine_rooms_problem()
    regions = problem.regions
    rng = np.random.default_rng(0)
    policy = MLPPolicy.initial((2, 30, 30, 2), np.array([1.0, np.pi / 2]), rng)
    cfg = ARSConfig(iterations=20)  # the shipped settings
    samples, iterations, t0 = 0, 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        policy, progress = train_ars(policy, cfg, problem, 1, 3, lambda k, r: regions.sample_centre(1, k, r), rng)
        samples += progress.samples
        iterations += cfg.iterations
    dt = time.perf_counter() - t0
    return samples / dt, iterations / dt


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--store", default="artifacts/bench")
    ap.add_argument("--task", default=str(ROOT / "jobs" / "nine_rooms.toml"))
    ap.add_argument("--name", default=None, help="run name (default: bench-<task stem>-<time>)")
    ap.add_argument("--seed", type=int, default=None)
    ap.add_argument("--skip-run", action="store_true", help="only measure throughput")
    args = ap.parse_args()
    os.environ.setdefault("OMP_NUM_THREADS", "1")

    from avi_orch import open_store

    if not args.skip_run:
        name = args.name or f"bench-{Path(args.task).stem}-{int(time.time())}"
        cmd = [sys.executable, "-m", "avi_orch.cli", "run", args.task, "--store", args.store, "--name", name]
        if args.seed is not None:
            cmd += ["--seed", str(args.seed)]
        t0 = time.perf_counter()
        subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
        total = time.perf_counter() - t0
        ev = open_store(args.store).table("evaluations", run=name)
        hit = ev[ev.success_rate >= 0.9]
        print(f"task {args.task}  run {name}  rounds {len(ev)}")
        if len(hit):
            first = hit.iloc[0]
            print(f"first success >= 0.9: round {int(first.iteration)}, {first.wall_seconds:.1f} s, "
                  f"{int(first.samples):,} samples (success {first.success_rate:.3f})")
        else:
            print(f"no round reached success 0.9 (best {ev.success_rate.max():.3f})")
        print(f"final round: success {ev.success_rate.iloc[-1]:.3f}, return {ev.discounted_return.iloc[-1]:.3f}, "
              f"{int(ev.samples.iloc[-1]):,} samples")
        print(f"total wall: {ev.wall_seconds.iloc[-1]:.1f} s in the run, {total:.1f} s for the whole command")
    for b in (1, 60, 4096):
        print(f"rooms env throughput B={b:>4}: {env_throughput(b):>12,.0f} state-steps/s")
    steps, its = ars_throughput()
    print(f"ARS (30 directions, 60 rollouts per batched step): {steps:,.0f} env steps/s, {its:.0f} iterations/s")


if __name__ == "__main__":
    main()
