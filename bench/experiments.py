"""Reproduce the paper's rooms comparisons at stated budgets; writes PNGs and a Markdown summary.

Variants (each over the given seeds, each a sweep whose runs interleave on one pool):
  * A-AVI vs the no-alternation ablation vs the flat baseline, on 9-Rooms and 16-Rooms, against samples
    and against minutes;
  * doorways vs room centres vs full rooms (9-Rooms);
  * random regions (9-Rooms).

    python bench/experiments.py --store artifacts --out artifacts/reports --seeds 0-1 --rounds 4 --iterations 100
    python bench/experiments.py --paper        # the paper's scale: seeds 0-9, 30 rounds, 200 iterations

Runs are keyed like any other, so an interrupted call resumes and the figures share runs by name.
"""

from __future__ import annotations

import argparse
import re
import subprocess
import sys
from pathlib import Path

import pandas as pd

ROOT = Path(__file__).resolve().parents[1]
TIME_FIGURES = {"baselines-9rooms", "baselines-16rooms"}  # also drawn against minutes
PAPER = {"seeds": "0-9", "rounds": 30, "iterations": 200}  # facts §7.3, §9.1 (the code's 200 iterations)
FIGURES = {
    "baselines-9rooms": ["nine_rooms", "nine_rooms_no_alternation", "nine_rooms_flat"],
    "baselines-16rooms": ["sixteen_rooms", "sixteen_rooms_no_alternation", "sixteen_rooms_flat"],
    "regions-9rooms": ["nine_rooms", "nine_rooms_room_centers", "nine_rooms_full_rooms"],
    "random-9rooms": ["nine_rooms", "nine_rooms_random"],
}


def task_file(stem: str, out: Path) -> Path:
    """Task files shipped in jobs/; the 16-Rooms ablation is derived from sixteen_rooms.toml."""
    path = ROOT / "jobs" / f"{stem}.toml"
    if path.exists():
        return path
    if stem.endswith("_flat"):
        base = task_file(stem.removesuffix("_flat"), out)
        text = base.read_text().replace('algorithm = "a-avi"', 'algorithm = "flat"')
        derived = out / f"{stem}.toml"
        derived.write_text(re.sub(r'^name = "(.*)"', r'name = "\1-flat"', text, count=1, flags=re.M))
        return derived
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
    ap.add_argument("--paper", action="store_true", help="the paper's scale: " + ", ".join(
        f"--{k} {v}" for k, v in PAPER.items()) + " (hours; resumable)")
    ap.add_argument("--bands", choices=["std", "paper"], default="std",
                    help="std: mean ± std over seeds; paper: x the max over seeds, mean ± 0.5 std")
    args = ap.parse_args()
    if args.paper:
        for k, v in PAPER.items():
            setattr(args, k, v)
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
        for x in ("samples", "minutes") if fig in TIME_FIGURES else ("samples",):
            for y in ("success", "return"):
                png = out / f"{fig}-{y}{'-minutes' if x == 'minutes' else ''}.png"
                plot_curves(store, runs, png, x, y, args.bands)
                lines.append(f"![{fig} {y} against {x}]({png.name})")
    (out / "summary.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines[:3 + len(summary) + 2]))
    print(f"wrote {out}/summary.md and {sum(1 for line in lines if line.startswith('!['))} figures")


if __name__ == "__main__":
    main()
