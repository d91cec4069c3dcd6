"""Reproduce the paper's rooms comparisons (facts §7.3) at stated budgets; writes PNGs and a Markdown summary.

Figures (each curve over the given seeds; each task is one sweep whose runs interleave on one pool):
  (a) A-AVI, the no-alternation ablation, and the flat, SpectRL and HIRO baselines on 9-Rooms and
      16-Rooms (9-Rooms: HIRO also on its own rooms, jobs/nine_rooms_hiro_env.toml), success and
      discounted return against samples and against minutes;
  (b) doorways vs room centres vs full rooms (9-Rooms);
  (c) random regions vs HIRO (9-Rooms), against samples and minutes;
  (d) the transfer: R-AVI re-planning 9-Rooms-Obstacle with the 9-Rooms options (`avi-orch plan
      --options-from`), against the first rounds of A-AVI learning that task from scratch.

    python bench/experiments.py --store artifacts --out artifacts/reports --seeds 0-1 --rounds 4 --iterations 100
    python bench/experiments.py --paper        # the paper's scale: 10 seeds, 30 rounds, ... (hours)
    python bench/experiments.py ... --data docs/results/data [--tag 30r]   # also export each figure's runs

With ``--data``, each figure's runs are exported (bench/export_results.py) as one experiment,
``DATA/<figure>[-<tag>]/``, with the figures it draws in its meta.json, so ``python bench/redraw.py``
redraws them without the store (docs/RESULTS.md, "Results as data").

Runs are keyed like any other, so an interrupted call resumes (run it again) and figures that share a
task share its runs by name.
"""

from __future__ import annotations

import argparse
import re
import subprocess
import sys
from pathlib import Path
from typing import TYPE_CHECKING

import pandas as pd

if TYPE_CHECKING:
    from avi_orch.store import Store

ROOT = Path(__file__).resolve().parents[1]
FIGURES = {
    "baselines-9rooms": ["nine_rooms", "nine_rooms_no_alternation", "nine_rooms_flat", "nine_rooms_spectrl",
                         "nine_rooms_hiro", "nine_rooms_hiro_env"],  # HIRO on avi-orch's rooms and on its own
    "baselines-16rooms": ["sixteen_rooms", "sixteen_rooms_no_alternation", "sixteen_rooms_flat",
                          "sixteen_rooms_spectrl", "sixteen_rooms_hiro"],
    "regions-9rooms": ["nine_rooms", "nine_rooms_room_centers", "nine_rooms_full_rooms"],
    "random-9rooms": ["nine_rooms_random", "nine_rooms_hiro"],
}
TIME_FIGURES = {"baselines-9rooms", "baselines-16rooms", "random-9rooms"}  # also drawn against minutes
TRANSFER = ("nine_rooms", "nine_rooms_obstacle")  # options from, task re-planned
# facts §7.3, §8.1, §9.1 (the code's 200 iterations). SpectRL per environment (facts §8.1, "Learner":
# /work/shared/reference/avi-reference-facts.md): 9-Rooms 50,000 ARS iterations = 100 rounds × 500,
# 16-Rooms 80,000 = 100 rounds × 800.
PAPER = {"seeds": "0-9", "rounds": 30, "iterations": 200, "spectrl_rounds": 100, "spectrl_iterations": 500,
         "spectrl_iterations_16rooms": 800, "hiro_rounds": 40, "hiro_steps": 50_000}


def task_file(stem: str, out: Path) -> Path:
    """Task files shipped in jobs/; the 16-Rooms ablation and the flat ones are derived."""
    path = ROOT / "jobs" / f"{stem}.toml"
    if path.exists():
        return path
    if stem.endswith("_flat"):
        text = task_file(stem.removesuffix("_flat"), out).read_text().replace('algorithm = "a-avi"',
                                                                              'algorithm = "flat"')
        return _derived(out, stem, re.sub(r'^name = "(.*)"', r'name = "\1-flat"', text, count=1, flags=re.M))
    if stem == "sixteen_rooms_no_alternation":
        text = (ROOT / "jobs" / "sixteen_rooms.toml").read_text()
        text = text.replace('name = "sixteen-rooms"', 'name = "sixteen-rooms-no-alternation"')
        text = text.replace("alternation = true", "alternation = false").replace(
            'start_sampling = "centre"', 'start_sampling = "uniform"')
        return _derived(out, stem, text)
    raise FileNotFoundError(path)


def _derived(out: Path, stem: str, text: str) -> Path:
    path = out / f"{stem}.toml"
    path.write_text(text)
    return path


def budget(stem: str, args: argparse.Namespace) -> list[str]:
    """The ``--set`` overrides of a task's runs: each learner's own budget fields."""
    if stem.endswith("_spectrl"):
        per_round = args.spectrl_iterations_16rooms if stem.startswith("sixteen_rooms") else None
        return [f"avi.rounds={args.spectrl_rounds}", f"learner.iterations={per_round or args.spectrl_iterations}"]
    if stem.endswith(("_hiro", "_hiro_env")):
        return [f"avi.rounds={args.hiro_rounds}", f"learner.steps={args.hiro_steps}"]
    if stem == TRANSFER[1]:  # A-AVI from scratch on the re-planned task: its first rounds (facts §7.3 (d))
        return ["algorithm=a-avi", f"avi.rounds={min(3, args.rounds)}", f"learner.iterations={args.iterations}"]
    return [f"avi.rounds={args.rounds}", f"learner.iterations={args.iterations}"]


def sweep(stem: str, args: argparse.Namespace, out: Path) -> list[str]:
    """Run (or resume) a task's sweep; its run names."""
    from avi_orch.cli.running import parse_seeds
    from avi_orch.runs import sweep_tasks
    from avi_orch.task import load_task

    path, overrides = task_file(stem, out), budget(stem, args)
    cmd = [sys.executable, "-m", "avi_orch.cli", "sweep", str(path), "--store", args.store, "--seeds", args.seeds,
           *[x for o in overrides for x in ("--set", o)]] + (["--workers", str(args.workers)] if args.workers else [])
    print(f"== {stem}: {' '.join(cmd[3:])}", flush=True)
    subprocess.run(cmd, check=True)
    return [name for name, _ in sweep_tasks(load_task(path), parse_seeds(args.seeds), list(overrides), str(path))]


def transfer(options_runs: list[str], args: argparse.Namespace) -> list[str]:
    """R-AVI on 9-Rooms-Obstacle with each 9-Rooms run's final options (no training)."""
    names = []
    for run in options_runs:
        name = f"obstacle-from-{run}"
        cmd = [sys.executable, "-m", "avi_orch.cli", "plan", str(ROOT / "jobs" / f"{TRANSFER[1]}.toml"),
               "--options-from", run, "--store", args.store, "--name", name]
        print(f"== transfer: {' '.join(cmd[3:])}", flush=True)
        subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
        names.append(name)
    return names


def export_figures(store: Store, figures: dict[str, list[str]], runs_of: dict[str, list[str]],
                   transfer_runs: list[str], args: argparse.Namespace) -> None:
    """Each figure's runs as one experiment under ``args.data`` (its meta.json lists the figure's PNGs)."""
    from avi_orch.results_data import export

    for fig, stems_ in figures.items():
        name = f"{fig}-{args.tag}" if args.tag else fig
        pngs = [{"file": f"{{experiment}}-{y}{'-minutes' if x == 'minutes' else ''}.png", "x": x, "y": y,
                 "bands": args.bands} for x in (("samples", "minutes") if fig in TIME_FIGURES else ("samples",))
                for y in ("success", "return")]
        export(store, [r for s in stems_ for r in runs_of[s]], Path(args.data) / name, name, pngs, ROOT)
        print(f"exported {fig} to {Path(args.data) / name}")
    if transfer_runs:
        name = f"transfer-9rooms-obstacle-{args.tag}" if args.tag else "transfer-9rooms-obstacle"
        export(store, runs_of[TRANSFER[1]] + transfer_runs, Path(args.data) / name, name,
               [{"file": "{experiment}.png", "kind": "transfer", "bands": args.bands}], ROOT)
        print(f"exported the transfer to {Path(args.data) / name}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--store", default="artifacts")
    ap.add_argument("--out", default="artifacts/reports")
    ap.add_argument("--seeds", default="0-1")
    ap.add_argument("--rounds", type=int, default=4, help="A-AVI, ablation, regions and flat: rounds")
    ap.add_argument("--iterations", type=int, default=100, help="ARS iterations per option (flat: policy) per round")
    ap.add_argument("--spectrl-rounds", type=int, default=4)
    ap.add_argument("--spectrl-iterations", type=int, default=500, help="SpectRL's ARS iterations per round")
    ap.add_argument("--spectrl-iterations-16rooms", type=int, default=None,
                    help="16-Rooms SpectRL's ARS iterations per round (default: --spectrl-iterations)")
    ap.add_argument("--hiro-rounds", type=int, default=4)
    ap.add_argument("--hiro-steps", type=int, default=20_000, help="HIRO's env steps per round")
    ap.add_argument("--workers", type=int, default=None)
    ap.add_argument("--only", default="", help="comma-separated figures to make (default: all, and the transfer)")
    ap.add_argument("--paper", action="store_true", help="the paper's scale: " + ", ".join(
        f"--{k.replace('_', '-')} {v}" for k, v in PAPER.items()) + " (hours; resumable)")
    ap.add_argument("--bands", choices=["std", "paper"], default="std",
                    help="std: mean ± std over seeds; paper: x the max over seeds, mean ± 0.5 std")
    ap.add_argument("--data", default="", help="export each figure's runs to DATA/<figure>[-<tag>]/ (e.g. "
                    "docs/results/data; bench/redraw.py redraws them)")
    ap.add_argument("--tag", default="", help="with --data: a suffix of each experiment's name, e.g. 30r")
    args = ap.parse_args()
    if args.paper:
        for k, v in PAPER.items():
            setattr(args, k, v)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    figures = {k: v for k, v in FIGURES.items() if not args.only or k in args.only.split(",")}
    with_transfer = not args.only or "transfer" in args.only.split(",")

    from avi_orch import open_store
    from avi_orch.figures import plot_curves, plot_transfer
    from avi_orch.reports import markdown_table

    stems = list(dict.fromkeys(s for group in figures.values() for s in group))
    if with_transfer:
        stems += [s for s in TRANSFER if s not in stems]
    runs_of = {stem: sweep(stem, args, out) for stem in stems}
    transfer_runs = transfer(runs_of[TRANSFER[0]], args) if with_transfer else []

    store = open_store(args.store)
    ev = store.table("evaluations")
    rows = []
    for stem, runs in runs_of.items():
        e = ev[ev.run.isin(runs)]
        last = e[e.iteration == e.iteration.max()]
        hits = e[e.success_rate >= 0.9].groupby("run")
        first = hits.samples.min()
        minutes = hits.wall_seconds.min() / 60
        rows.append({"task": stem, "runs": len(runs), "rounds": int(e.iteration.max()),
                     "final success (mean ± std)":
                         f"{last.success_rate.mean():.3f} ± {last.success_rate.std(ddof=0):.3f}",
                     "final discounted return (mean ± std)":
                         f"{last.discounted_return.mean():.3f} ± {last.discounted_return.std(ddof=0):.3f}",
                     "runs reaching 0.9": f"{len(first)}/{len(runs)}",
                     "samples to 0.9 (mean ± std)": f"{first.mean():,.0f} ± {first.std(ddof=0):,.0f}" if len(first)
                     else "—",
                     "minutes to 0.9 (mean)": f"{minutes.mean():.2f}" if len(first) else "—",
                     "samples per run": f"{last.samples.mean():,.0f}"})
    if transfer_runs:
        t = ev[ev.run.isin(transfer_runs)]
        rows.append({"task": "transfer (R-AVI, 9-Rooms options)", "runs": len(transfer_runs), "rounds": 1,
                     "final success (mean ± std)": f"{t.success_rate.mean():.3f} ± {t.success_rate.std(ddof=0):.3f}",
                     "final discounted return (mean ± std)":
                         f"{t.discounted_return.mean():.3f} ± {t.discounted_return.std(ddof=0):.3f}",
                     "runs reaching 0.9": f"{int((t.success_rate >= 0.9).sum())}/{len(transfer_runs)}",
                     "samples to 0.9 (mean ± std)": "—", "minutes to 0.9 (mean)": "—",
                     "samples per run": f"{t.samples.mean():,.0f}"})
    summary = pd.DataFrame(rows)
    lines = [f"# Rooms experiments (seeds {args.seeds}; A-AVI, ablation, regions, flat: {args.rounds} rounds × "
             f"{args.iterations} ARS iterations; SpectRL: {args.spectrl_rounds} × {args.spectrl_iterations} "
             + (f"(16-Rooms × {args.spectrl_iterations_16rooms}) " if args.spectrl_iterations_16rooms else "")
             + f"iterations; HIRO: {args.hiro_rounds} × {args.hiro_steps:,} steps)", "", markdown_table(summary), ""]
    for fig, stems_ in figures.items():
        runs = [r for s in stems_ for r in runs_of[s]]
        for x in ("samples", "minutes") if fig in TIME_FIGURES else ("samples",):
            for y in ("success", "return"):
                png = out / f"{fig}-{y}{'-minutes' if x == 'minutes' else ''}.png"
                plot_curves(store, runs, png, x, y, args.bands)
                lines.append(f"![{fig} {y} against {x}]({png.name})")
    if transfer_runs:
        png = out / "transfer-9rooms-obstacle.png"
        plot_transfer(store, runs_of[TRANSFER[1]], transfer_runs, png, args.bands)
        lines.append(f"![transfer]({png.name})")
    (out / "summary.md").write_text("\n".join(lines) + "\n")
    if args.data:
        export_figures(store, figures, runs_of, transfer_runs, args)
    print("\n".join(lines[:3 + len(summary) + 2]))
    print(f"wrote {out}/summary.md and {sum(1 for line in lines if line.startswith('!['))} figures")


if __name__ == "__main__":
    main()
