"""Export a store's runs as an experiment's CSV tables in the repository (docs/RESULTS.md, "Results as data").

    python bench/export_results.py --store artifacts/experiments --experiment nine-rooms-30r 'nine-rooms-*-seed*'
    python bench/export_results.py --store S --experiment transfer --transfer RUN...  # + the transfer figure

Each RUN is a run's name or a glob over the store's runs (quote it). The folder
``DATA/EXPERIMENT`` keeps other runs' rows: a run exported again replaces its own.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from avi_orch import open_store  # noqa: E402
from avi_orch.results_data import export, select_runs  # noqa: E402


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--store", required=True)
    ap.add_argument("--experiment", required=True, help="the experiment's name: its folder under --data")
    ap.add_argument("--data", default=str(ROOT / "docs" / "results" / "data"))
    ap.add_argument("--transfer", action="store_true",
                    help="the experiment's figure is the transfer figure (learning runs against transfer runs)")
    ap.add_argument("runs", nargs="+", metavar="RUN", help="run names or globs")
    args = ap.parse_args(argv)
    store = open_store(args.store, readonly=True)
    try:
        runs = select_runs(store, args.runs)
    except ValueError as exc:
        ap.error(str(exc))
    figures = [{"file": "{experiment}.png", "kind": "transfer"}] if args.transfer else None
    folder = Path(args.data) / args.experiment
    try:
        export(store, runs, folder, args.experiment, figures, ROOT)  # None: keep the folder's list (new: the default)
    except ValueError as exc:
        ap.error(str(exc))
    print(f"exported {len(runs)} run(s) to {folder}: {', '.join(runs)}")


if __name__ == "__main__":
    main()
