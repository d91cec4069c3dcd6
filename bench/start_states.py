"""The paper's explanation of the no-alternation ablation's failure, measured: are uniform start states
in a region nearer the walls than the states A-AVI's plan walk reaches (its D)?

    python bench/start_states.py --store STORE [--runs 'nine-rooms-seed*'] [--task jobs/nine_rooms.toml]

For every region with stored D states (the store's ``distributions`` table, all rounds of the matched
runs), 5,000 uniform samples of the region against 5,000 of its D: the share of unit moves (16 headings)
from each state that collide, its mean, and the share of states with more than half of them blocked.
"""

from __future__ import annotations

import argparse
import fnmatch

import numpy as np
import pandas as pd

from avi_orch import open_store
from avi_orch.families import FAMILIES
from avi_orch.task import load_task


def blocked_share(geometry, x: np.ndarray, headings: int = 16) -> np.ndarray:
    """Per state, the share of unit moves in ``headings`` directions that collide."""
    theta = np.tile(np.linspace(-np.pi, np.pi, headings, endpoint=False), len(x))
    start = np.repeat(x, headings, axis=0)
    end = start + np.stack([np.cos(theta), np.sin(theta)], axis=1)
    return geometry.blocked(start, end).reshape(len(x), headings).mean(1)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--store", required=True)
    ap.add_argument("--runs", default="nine-rooms-seed*", help="glob of the A-AVI runs whose D is read")
    ap.add_argument("--task", default="jobs/nine_rooms.toml")
    args = ap.parse_args()
    problem = FAMILIES.get("rooms").problem(load_task(args.task).problem())
    store = open_store(args.store, readonly=True)
    try:
        d = store.table("distributions")
    finally:
        store.close()
    d = d[[fnmatch.fnmatchcase(r, args.runs) for r in d.run]]
    rng = np.random.default_rng(0)
    rows = []
    for q, name in enumerate(problem.regions.names):
        x = d.loc[d.region == name, ["s0", "s1"]].to_numpy()
        if q == problem.regions.initial or not len(x):
            continue
        uniform = blocked_share(problem.geometry, problem.regions.sample_uniform(q, 5000, rng))
        reached = blocked_share(problem.geometry, x[rng.choice(len(x), min(5000, len(x)), replace=False)])
        rows.append({"region": name, "D states": len(x), "uniform: moves blocked": uniform.mean(),
                     "uniform: states > half blocked": (uniform > 0.5).mean(), "D: moves blocked": reached.mean(),
                     "D: states > half blocked": (reached > 0.5).mean()})
    print(pd.DataFrame(rows).to_string(index=False, float_format=lambda v: f"{v:.3f}"))


if __name__ == "__main__":
    main()
