"""Reproduce the paper's rooms comparisons at stated budgets; writes PNGs and a Markdown summary.

Variants (each over the given seeds, each a sweep whose runs interleave on one pool):
  * A-AVI vs the no-alternation ablation, on 9-Rooms and 16-Rooms;
  * doorways vs room centres vs full rooms (9-Rooms);
  * random regions (9-Rooms).

    python bench/experiments.py --store artifacts --out artifacts/reports --seeds 0-1 --rounds 4 --iterations 100
"""

from __future__ import annotations

import argparse
import subprocess
import sys
from pathlib import Path

import pandas as pd

ROOT = Path(__file__).resolve().parents[1]
FIGURES = {
    "baselines-9rooms": ["nine_rooms", "nine_rooms_no_alternation"],
    "baselines-16rooms": ["sixteen_rooms", "sixteen_rooms_no_alternation"],
    "regions-9rooms": ["nine_rooms", "nine_rooms_room_centers", "nine_rooms_full_rooms"],
    "random-9rooms": ["nine_rooms", "nine_rooms_random"],
}


def task_file(stem: str, out: Path) -> Path:
    """Task files shipped in jobs/; the 16-Rooms ablation is derived from sixteen_rooms.toml."""
    path = ROOT / "jobs" / f"{stem}.toml"
    if path.exists():
        return path
    if stem == "sixteen_rooms_no_alternation":
        text = (ROOT / "jobs" / "sixteen_rooms.toml").read_text()
        text = text.replace('name = "sixteen-rooms"', 'name = "sixteen-rooms-no-alternation"')
        text = text.replace("alternation = true", "alternation = false").replace(
            'start_sampling = "centre"', 'start_sampling = "uniform"')
        derived = out / f"{stem}.toml"
        derived.write_text(text)
        return derived
    raise FileNotFoundError(path)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--store", default="artifacts")
    ap.add_argument("--out", default="artifacts/reports")
    ap.add_argument("--seeds", default="0-1")
    ap.add_argument("--rounds", type=int, default=4)
    ap.add_argument("--iterations", type=int, default=100, help="ARS iterations per option per round")
    ap.add_argument("--workers", type=int, default=None)
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)

    from avi_orch import open_store
    from avi_orch.cli import _seeds
    from avi_orch.figures import plot_curves
    from avi_orch.reports import markdown_table
    from avi_orch.task import load_task

    overrides = ["--set", f"avi.rounds={args.rounds}", "--set", f"learner.iterations={args.iterations}"]
    suffix = f"-rounds{args.rounds}-iterations{args.iterations}"
    stems = sorted({s for group in FIGURES.values() for s in group})
    runs_of: dict[str, list[str]] = {}
    for stem in stems:
        path = task_file(stem, out)
        cmd = [sys.executable, "-m", "avi_orch.cli", "sweep", str(path), "--store", args.store, "--seeds",
               args.seeds, *overrides] + (["--workers", str(args.workers)] if args.workers else [])
        print(f"== {stem}: {' '.join(cmd[3:])}", flush=True)
        subprocess.run(cmd, check=True)
        name = load_task(path).name
        runs_of[stem] = [f"{name}{suffix}-seed{s}" for s in _seeds(args.seeds)]

    store = open_store(args.store)
    ev = store.table("evaluations")
    rows = []
    for stem, runs in runs_of.items():
        e = ev[ev.run.isin(runs)]
        last = e[e.iteration == e.iteration.max()]
        hits = e[e.success_rate >= 0.9].groupby("run").samples.min()
        rows.append({"task": stem, "runs": len(runs), "rounds": int(e.iteration.max()),
                     "final success (mean ± std)":
                         f"{last.success_rate.mean():.3f} ± {last.success_rate.std(ddof=0):.3f}",
                     "final discounted return": f"{last.discounted_return.mean():.3f}",
                     "runs reaching 0.9": f"{len(hits)}/{len(runs)}",
                     "samples to 0.9 (mean)": f"{hits.mean():,.0f}" if len(hits) else "—",
                     "samples per run": f"{last.samples.mean():,.0f}"})
    summary = pd.DataFrame(rows)
    lines = [f"# Rooms experiments (seeds {args.seeds}, {args.rounds} rounds, {args.iterations} ARS iterations "
             "per option per round)", "", markdown_table(summary), ""]
    for fig, stems_ in FIGURES.items():
        runs = [r for s in stems_ for r in runs_of[s]]
        for y in ("success", "return"):
            png = out / f"{fig}-{y}.png"
            plot_curves(store, runs, png, "samples", y)
            lines.append(f"![{fig} {y}]({png.name})")
    (out / "summary.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines[:3 + len(summary) + 2]))
    print(f"wrote {out}/summary.md and {len(FIGURES) * 2} figures")


if __name__ == "__main__":
    main()
