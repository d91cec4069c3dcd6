"""AntPush: how often the push penalty is on when nobody pushes (RESULTS.md, AntPush; FIDELITY Q22).

    python bench/push_penalty.py [--episodes 200] [--steps 101] [--seed 0]

For the reference's block (1) and the cleared one (0.99), from the gap's and top-left's own
samplers, under zero and uniform random actions: the share of episodes and of steps in which the
block's y-displacement is past the reference's 0.01 from its centre, and past
``push_penalty_threshold`` (0.01 from the walls), and the range the displacement stayed in.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from avi_orch.envs.ant import (  # noqa: E402
    ANT_REGIONS,
    PUSH_PENALTY_DISPLACEMENT,
    AntBatch,
    push_penalty_threshold,
    sample_start,
)
from avi_orch.families.ant import ACTION_BOUND  # noqa: E402


def displacements(size: float, region: int, actions: str, episodes: int, steps: int, seed: int) -> np.ndarray:
    """The block's y-displacement after each step of ``episodes`` episodes, shape (episodes, steps)."""
    batch, rng = AntBatch("AntPush", size), np.random.default_rng(seed)
    state = batch.reset(np.stack([sample_start("AntPush", region, rng) for _ in range(episodes)]), rng)
    y = np.empty((episodes, steps))
    for t in range(steps):
        a = np.zeros((episodes, 8)) if actions == "zero" else rng.uniform(-ACTION_BOUND, ACTION_BOUND, (episodes, 8))
        state = batch.step(state, a)
        y[:, t] = batch.obs(state, t + 1)[:, 16]
    return y


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=200)
    ap.add_argument("--steps", type=int, default=101)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    for flag, value, most in (("--episodes", args.episodes, 100_000), ("--steps", args.steps, 10_000)):
        if not 1 <= value <= most:
            sys.exit(f"push_penalty: error: {flag} must be a whole number from 1 to {most:,} (got {value})")
    names = {r.name: i for i, r in enumerate(ANT_REGIONS["AntPush"])}
    print(f"{'block':>5} {'starts':>8} {'actions':>7} {'threshold':>9} {'episodes on':>11} {'steps on':>8} "
          f"{'y-displacement range':>21}")
    for size in (1.0, 0.99):
        for region in ("gap", "top-left"):
            for actions in ("random", "zero"):
                y = displacements(size, names[region], actions, args.episodes, args.steps, args.seed)
                for threshold in sorted({PUSH_PENALTY_DISPLACEMENT, push_penalty_threshold(size)}):
                    on = y > threshold
                    print(f"{size:>5g} {region:>8} {actions:>7} {threshold:>9.3f} {on.any(axis=1).mean():>11.2f} "
                          f"{on.mean():>8.2f} {y.min():>10.3f} {y.max():>10.3f}", flush=True)


if __name__ == "__main__":
    try:
        main()
    except KeyboardInterrupt:
        sys.exit("push_penalty: interrupted")
