"""Env steps per second of HIRO and of TD3 option training on 9-Rooms, torch engine against compiled,
measured side by side in one process (interleaved repeats, so machine noise hits both alike).

    python bench/td3_speed.py [--steps 3000] [--repeats 2]

HIRO: ``jobs/nine_rooms_hiro.toml`` (30-30 networks, batch 100, both levels trained as the agent goes,
relabelling on) on avi-orch's rooms and on HIRO's own (``env_variant = "hiro"``). TD3: the first edge
of ``jobs/nine_rooms_td3_smoke.toml`` with the rooms' sizes (30-30, batch 100, one update per step,
a 200k buffer). Each measurement starts from a buffer filled by untimed steps, so every timed step
trains; one torch thread, as a pool worker.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from avi_orch.baselines.flat import flat_task
from avi_orch.baselines.hiro import Agent, episode
from avi_orch.families import FAMILIES
from avi_orch.learners.td3 import TD3, TD3Progress, train_td3
from avi_orch.task import load_task

JOBS = Path(__file__).resolve().parents[1] / "jobs"


def hiro_rate(engine: str, variant: str, steps: int, seed: int = 0) -> float:
    task = flat_task(load_task(JOBS / "nine_rooms_hiro.toml"))
    problem = FAMILIES.get("rooms").problem(task.problem())
    agent = Agent(problem, replace(task.learner, engine=engine, env_variant=variant), seed)
    rng = np.random.default_rng(seed)
    counter = [0]
    start = lambda: problem.initial_starts(problem.regions.initial, 1, rng)[0]  # noqa: E731
    while counter[0] < 1000:  # fill both buffers past a batch, untimed
        episode(agent, start(), rng, counter, True)
    counter[0] = 0
    t = time.perf_counter()
    while counter[0] < steps:
        episode(agent, start(), rng, counter, True)
    return counter[0] / (time.perf_counter() - t)


def td3_rate(engine: str, steps: int, seed: int = 0) -> float:
    task = load_task(JOBS / "nine_rooms_td3_smoke.toml")
    problem = FAMILIES.get("rooms").problem(task.problem())
    cfg = replace(task.learner, engine=engine, hidden=(30, 30), batch_size=100, buffer_size=200_000)
    source, _, target = problem.options[0]
    agent = TD3(problem.obs_dim, problem.act_dim, problem.action_scale, cfg, seed)
    env = problem.edge_env(source, target)
    starts = lambda n, rng: problem.initial_starts(source, n, rng)  # noqa: E731
    progress = train_td3(agent, env, starts, TD3Progress(), 1000, 0)  # warm-up only, untimed
    t = time.perf_counter()
    train_td3(agent, env, starts, progress, 0, steps)
    return progress.steps / (time.perf_counter() - t)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=3000)
    ap.add_argument("--repeats", type=int, default=2)
    args = ap.parse_args()
    torch.set_num_threads(1)
    cases = {("HIRO", "avi"): lambda e: hiro_rate(e, "avi", args.steps),
             ("HIRO", "hiro"): lambda e: hiro_rate(e, "hiro", args.steps),
             ("TD3", "avi"): lambda e: td3_rate(e, args.steps)}
    for name, run in cases.items():
        run("compiled")  # compile (or load the cache) outside the timing
        rates: dict[str, list[float]] = {"torch": [], "compiled": []}
        for _ in range(args.repeats):
            for engine in rates:
                rates[engine].append(run(engine))
        t, c = np.median(rates["torch"]), np.median(rates["compiled"])
        print(f"{name[0]:5s} rooms={name[1]:5s} torch {t:8,.0f} steps/s   compiled {c:8,.0f} steps/s   "
              f"ratio {c / t:5.1f}   (each the median of {args.repeats}, {args.steps:,} trained steps)", flush=True)


if __name__ == "__main__":
    main()
