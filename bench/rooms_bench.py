"""9-Rooms benchmark: time to first success >= 0.9, total time, env and ARS throughput.

Runs ``jobs/nine_rooms.toml`` (or --task) into a store and prints, from the
store's evaluations table, the wall seconds and samples to the first round with
success >= 0.9 and the total wall seconds; then the batched and B=1 rooms env
throughput and the ARS throughput (env steps/s) on one core.

    python bench/rooms_bench.py [--store artifacts/bench] [--task jobs/nine_rooms.toml] [--engines compiled,numpy]

With several engines the task runs once per engine (``[env] engine`` set in a copy of the task file),
one after the other, in the same store; and by default twice for each, with the rounds' barrier (the
paper's) and with ``avi.pipelined = true`` (``--graph``).
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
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


def nine_rooms_problem(engine: str = "compiled"):
    """9-Rooms with doorway regions, options of at most 21 steps, gamma 0.99 (the rooms family's problem)."""
    from avi_orch.families import FAMILIES
    from avi_orch.task import task_from_dict

    task = task_from_dict({"name": "bench", "env": {"kind": "rooms", "layout": "nine-rooms", "option_horizon": 20,
                                                    "gamma": 0.99, "engine": engine},
                           "regions": {"kind": "doorways"}}, "bench")
    return FAMILIES.get(task.family).problem(task.problem())


def ars_throughput(engine: str, seconds: float = 4.0) -> tuple[float, float]:
    """Env steps/s and iterations/s of ``train_ars`` on edge 1 -> 3 of 9-Rooms, one core, shipped settings."""
    from avi_orch.learners.ars import ARSConfig, train_ars
    from avi_orch.learners.policy import MLPPolicy

    problem = nine_rooms_problem(engine)
    regions = problem.regions
    rng = np.random.default_rng(0)
    policy = MLPPolicy.initial((2, 30, 30, 2), np.array([1.0, np.pi / 2]), rng)
    cfg = ARSConfig(iterations=20)
    train_ars(policy, cfg, problem, 1, 3, lambda k, r: regions.sample_centre(1, k, r), rng)  # numba's cache
    samples, iterations, t0 = 0, 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        policy, progress = train_ars(policy, cfg, problem, 1, 3, lambda k, r: regions.sample_centre(1, k, r), rng)
        samples += progress.samples
        iterations += cfg.iterations
    dt = time.perf_counter() - t0
    return samples / dt, iterations / dt


def task_with_engine(task: str, engine: str, folder: Path, rounds: int | None = None,
                     pipelined: bool | None = None) -> str:
    """A copy of the task file with ``[env] engine`` (and ``[avi] rounds``, ``pipelined``) set."""
    import tomllib

    import tomli_w

    data = tomllib.loads(Path(task).read_text())
    data.setdefault("env", {})["engine"] = engine
    if rounds is not None:
        data.setdefault("avi", {})["rounds"] = rounds
    if pipelined is not None:
        data.setdefault("avi", {})["pipelined"] = pipelined
    folder.mkdir(parents=True, exist_ok=True)
    out = folder / f"{Path(task).stem}-{engine}{'-pipelined' if pipelined else ''}.toml"
    out.write_text(tomli_w.dumps(data))
    return str(out)


def run_task(args: argparse.Namespace, task: str, label: str, store_path: str) -> None:
    from avi_orch import open_store

    name = f"{args.name or f'bench-{Path(args.task).stem}-{int(time.time())}'}-{label}"
    cmd = [sys.executable, "-m", "avi_orch.cli", "run", task, "--store", store_path, "--name", name]
    if args.seed is not None:
        cmd += ["--seed", str(args.seed)]
    if args.workers is not None:
        cmd += ["--workers", str(args.workers)]
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
    total = time.perf_counter() - t0
    store = open_store(store_path)
    ev = store.table("evaluations", run=name)
    jobs = store.table("jobs", run=name)
    print(f"[{label}] task {args.task}  run {name}  rounds {len(ev)}")
    hit = ev[ev.success_rate >= 0.9]
    if len(hit):
        first = hit.iloc[0]
        print(f"[{label}] first success >= 0.9: round {int(first.iteration)}, {first.wall_seconds:.1f} s, "
              f"{int(first.samples):,} samples (success {first.success_rate:.3f})")
    else:
        print(f"[{label}] no round reached success 0.9 (best {ev.success_rate.max():.3f})")
    print(f"[{label}] final round: success {ev.success_rate.iloc[-1]:.3f}, return "
          f"{ev.discounted_return.iloc[-1]:.3f}, {int(ev.samples.iloc[-1]):,} samples")
    print(f"[{label}] total wall: {ev.wall_seconds.iloc[-1]:.1f} s in the run, {total:.1f} s for the whole command")
    workers = args.workers or os.cpu_count() or 1
    if not len(jobs) or jobs.seconds.sum() == 0:
        print(f"[{label}] jobs: every one was found done in {store_path} (give a new --store to time them)")
        return
    busy = jobs.end.max() - jobs.start.min()
    per_worker = jobs.seconds.sum() / workers
    print(f"[{label}] jobs: {len(jobs)}, {jobs.seconds.sum():.1f} s in all = {per_worker:.1f} s per worker; "
          f"first start to last end {busy:.1f} s ({100 * (busy / per_worker - 1):+.1f}% over the job time per "
          f"worker)")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--store", default="artifacts/bench")
    ap.add_argument("--task", default=str(ROOT / "jobs" / "nine_rooms.toml"))
    ap.add_argument("--name", default=None, help="run name prefix (default: bench-<task stem>-<time>)")
    ap.add_argument("--seed", type=int, default=None)
    ap.add_argument("--workers", type=int, default=None)
    ap.add_argument("--rounds", type=int, default=None, help="override the task's avi.rounds")
    ap.add_argument("--engines", default="compiled",
                    help="comma-separated env.engine values to run the task with (e.g. compiled,numpy)")
    ap.add_argument("--graph", choices=("barrier", "pipelined", "both"), default="both",
                    help="the rounds with a barrier (the paper's, the task file's default), with "
                         "avi.pipelined = true, or both, one after the other")
    ap.add_argument("--skip-run", action="store_true", help="only measure throughput")
    ap.add_argument("--skip-throughput", action="store_true", help="only run the task")
    args = ap.parse_args()
    os.environ.setdefault("OMP_NUM_THREADS", "1")

    engines = [e.strip() for e in args.engines.split(",") if e.strip()]
    graphs = {"barrier": [False], "pipelined": [True], "both": [False, True]}[args.graph]
    if not args.skip_run:
        # the task copies live outside the store: a store folder holds only what the store wrote
        with tempfile.TemporaryDirectory(prefix="rooms-bench-") as tasks:
            for engine in engines:
                for pipelined in graphs:
                    task = task_with_engine(args.task, engine, Path(tasks), args.rounds, pipelined)
                    # its own store: round 1 is the same jobs either way, and must not be found done
                    store = f"{args.store}-pipelined" if pipelined else args.store
                    run_task(args, task, engine + ("-pipelined" if pipelined else ""), store)
    if args.skip_throughput:
        return
    for b in (1, 60, 4096):
        print(f"rooms env throughput B={b:>4}: {env_throughput(b):>12,.0f} state-steps/s")
    for engine in engines:
        steps, its = ars_throughput(engine)
        print(f"ARS, {engine} engine (30 directions, 60 rollouts per iteration): {steps:,.0f} env steps/s, "
              f"{its:.0f} iterations/s")


if __name__ == "__main__":
    main()
