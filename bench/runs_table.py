"""Every run of the committed experiment folders in one table, from their CSVs (no store needed).

    python bench/runs_table.py [--data docs/results/data] [--only EXP,...] [--family ant] [--threshold 0.8]

One row per run (``results_data.run_table``): the method (algorithm, the final task's clock, the stop
rule), the rounds and samples it ran, its best success, the round, samples and wall at which it
first reached ``--threshold``, and the limiting option (the plan's option of lowest estimated success
in the last round below the threshold). ``--family ant`` keeps the ant tasks' runs, and the replays
(bench/option_clock.py) of runs that another folder holds.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import pandas as pd

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from avi_orch.results_data import run_table  # noqa: E402


def cell(value: object, spec: str = "") -> str:
    return "—" if value is None or (isinstance(value, float) and math.isnan(value)) else format(value, spec)


def markdown(table: pd.DataFrame, threshold: float) -> str:
    head = ["experiment", "run", "method", "seed", "rounds", "samples", "best success (round)",
            f"first ≥ {threshold:g}: round, samples, wall", "limiting option (success)"]
    lines = ["| " + " | ".join(head) + " |", "|---" * len(head) + "|"]
    for _, r in table.iterrows():
        method = ", ".join(m for m in (r.algorithm, r.clock and f"{r.clock} clock", r.stop_rule) if isinstance(m, str))
        reached = ("not reached" if pd.isna(r.round_to_threshold) else
                   f"{int(r.round_to_threshold)}, {int(r.samples_to_threshold):,}, {r.wall_to_threshold:,.0f} s")
        limiting = ("—" if not isinstance(r.limiting_option, str) else
                    f"{r.limiting_option} ({r.limiting_measure} {r.limiting_success:.2f})")
        lines.append("| " + " | ".join([r.experiment, r.run, method, cell(r.seed), str(r.rounds), f"{r.samples:,}",
                                         f"{r.best_success:.3f} ({r.best_round})", reached, limiting]) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default=str(ROOT / "docs" / "results" / "data"))
    ap.add_argument("--only", default="", help="comma-separated experiments (default: every folder under --data)")
    ap.add_argument("--family", default="", help="only the runs of this task family (e.g. ant, rooms)")
    ap.add_argument("--threshold", type=float, default=0.8, help="the success whose first round is reported")
    args = ap.parse_args(argv)
    if not 0.0 < args.threshold <= 1.0:  # NaN fails this too
        ap.error(f"--threshold {args.threshold}: give a success in (0, 1], e.g. 0.8")
    data = Path(args.data)
    folders = sorted(p for p in data.iterdir() if (p / "evaluations.csv").is_file()) if data.is_dir() else []
    if args.only:
        folders = [f for f in folders if f.name in args.only.split(",")]
    if not folders:
        ap.error(f"no experiment folders (with evaluations.csv) under {args.data}")
    try:
        tables = [t for t in (run_table(folder, args.threshold) for folder in folders) if len(t)]
    except ValueError as exc:
        sys.exit(f"runs_table: error: {exc}")
    table = pd.concat(tables, ignore_index=True) if tables else None
    if table is not None and args.family:  # a replay belongs to the family of the run it replays
        own = table.replay_of.isna()
        family_of = table[own].drop_duplicates("run", keep="last").set_index("run").family
        family = table.family.where(own, table.replay_of.map(family_of))
        table = table[family == args.family]
    if table is None or not len(table):
        sys.exit(f"runs_table: error: no runs{f' of family {args.family!r}' if args.family else ''} under {args.data}")
    print(markdown(table, args.threshold))


if __name__ == "__main__":
    main()
