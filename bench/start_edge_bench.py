"""How often one ARS round fails to learn 9-Rooms' start edge, per ARS objective setting.

The start edge door(0,0)-(0,1) -> door(0,0)-(1,0) is the only way out of the initial region, so a
run whose option for it gets stuck never succeeds. For each setting this trains the edge from a
fresh policy for one round (200 iterations) over many seeds and reports the share of seeds whose
option reaches its target in under half of 200 test rollouts, and the env steps used.

    python bench/start_edge_bench.py [--seeds 48]
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np

SETTINGS = {
    "reference (independent starts, no crash penalty)": {"paired_starts": False, "crash_penalty": 0.0},
    "paired starts only": {"paired_starts": True, "crash_penalty": 0.0},
    "crash penalty 10 only": {"paired_starts": False, "crash_penalty": 10.0},
    "paired starts + crash penalty 10 (shipped default)": {"paired_starts": True, "crash_penalty": 10.0},
}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=48)
    args = ap.parse_args()
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    from avi_orch.families import FAMILIES
    from avi_orch.learners.ars import ARSConfig, PerturbedPolicies, train_ars
    from avi_orch.learners.policy import MLPPolicy
    from avi_orch.task import task_from_dict

    # 9-Rooms, doorway regions, options of at most 21 steps, gamma 0.99
    task = task_from_dict({"name": "start-edge", "env": {"kind": "rooms", "layout": "nine-rooms", "option_horizon": 20,
                                                         "gamma": 0.99}, "regions": {"kind": "doorways"}}, "bench")
    problem = FAMILIES.get(task.family).problem(task.problem())
    regions = problem.regions
    source, target = 0, 1
    sampler = lambda n, r: regions.sample_centre(source, n, r)  # noqa: E731
    for label, overrides in SETTINGS.items():
        t0 = time.perf_counter()
        rates, samples = [], []
        for seed in range(args.seeds):
            rng = np.random.default_rng(np.random.SeedSequence([seed, 2021]))
            policy = MLPPolicy.initial((2, 30, 30, 2), np.array([1.0, np.pi / 2]), rng)
            policy, progress = train_ars(policy, ARSConfig(**overrides), problem, source, target, sampler, rng)
            test_rng = np.random.default_rng(seed)
            test = problem.option_rollouts(source, target, PerturbedPolicies(policy, policy.theta[None]),
                                           sampler(200, test_rng), test_rng)
            rates.append((test.final_region == target).mean())
            samples.append(progress.samples)
        rates = np.array(rates)
        print(f"{label:52} failed {int((rates < 0.5).sum()):>2}/{args.seeds} seeds, mean success "
              f"{rates.mean():.3f}, {np.mean(samples):,.0f} env steps per round ({time.perf_counter() - t0:.0f} s)")


if __name__ == "__main__":
    main()
