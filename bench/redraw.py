"""Redraw every experiment's figures and summary table from the committed CSVs (no store needed).

    python bench/redraw.py [--data docs/results/data] [--out docs/results] [--only EXPERIMENT,...]

Each folder under --data is one experiment (bench/export_results.py writes it). Its meta.json's
``figures`` list says which PNGs it makes: ``{"file": NAME, "x": "samples"|"minutes", "y":
"success"|"return", "bands": "std"|"paper"}`` for learning curves (one curve per task, mean ± std
over seeds), or ``{"file": NAME, "kind": "transfer"}``; ``{experiment}`` in NAME is the folder's
name. For each experiment a Markdown table is printed: method | seeds | final success mean ± std |
samples to success ≥ 0.9 mean (runs that reached it).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from avi_orch.reports import markdown_table  # noqa: E402
from avi_orch.results_data import redraw  # noqa: E402


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default=str(ROOT / "docs" / "results" / "data"))
    ap.add_argument("--out", default=str(ROOT / "docs" / "results"))
    ap.add_argument("--only", default="", help="comma-separated experiments (default: every folder under --data)")
    args = ap.parse_args(argv)
    folders = sorted(p for p in Path(args.data).iterdir() if (p / "evaluations.csv").exists()) \
        if Path(args.data).is_dir() else []
    if args.only:
        folders = [f for f in folders if f.name in args.only.split(",")]
    if not folders:
        ap.error(f"no experiment folders (with evaluations.csv) under {args.data}")
    for folder in folders:
        try:
            written, table = redraw(folder, args.out)
        except ValueError as exc:
            sys.exit(f"redraw: error: {exc}")
        print(f"## {folder.name}\n\n{markdown_table(table)}\n")
        print(f"wrote {', '.join(p.name for p in written)}\n")


if __name__ == "__main__":
    main()
