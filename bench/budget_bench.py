"""Adaptive budgets against full budgets: samples and wall time to the first round with success >= 0.9.

Runs a task (default: 9-Rooms) for each seed twice, one run after the other in one store: as
shipped (every option trains its whole budget every round) and with ``[avi] stop_success`` set
(adaptive budgets, docs/TASKS.md). Prints one row per run and the mean and spread per setting,
read back from the store's evaluations table.

    python bench/budget_bench.py [--task jobs/nine_rooms.toml] [--seeds 0-4] [--rounds 6]
                                 [--stop-success 0.9] [--stop-window 100] [--store artifacts/bench-budgets]
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
import tomllib
from pathlib import Path

import numpy as np
import pandas as pd
import tomli_w

ROOT = Path(__file__).resolve().parents[1]


def seeds(text: str) -> list[int]:
    lo, _, hi = text.partition("-")
    return list(range(int(lo), int(hi or lo) + 1))


def variant(task: Path, folder: Path, rounds: int, stop: float | None, window: int) -> Path:
    data = tomllib.loads(task.read_text())
    avi = data.setdefault("avi", {})
    avi["rounds"] = rounds
    if stop is not None:
        avi["stop_success"], avi["stop_window"] = stop, window
    folder.mkdir(parents=True, exist_ok=True)
    out = folder / f"{task.stem}-{'adaptive' if stop is not None else 'full'}.toml"
    out.write_text(tomli_w.dumps(data))
    return out


def first_success(store: Path, run: str) -> dict[str, float]:
    from avi_orch import open_store

    ev = open_store(store).table("evaluations", run=run)
    hit = ev[ev.success_rate >= 0.9]
    row = hit.iloc[0] if len(hit) else None
    return {"round": np.nan if row is None else int(row.iteration),
            "samples": np.nan if row is None else int(row.samples),
            "wall_s": np.nan if row is None else float(row.wall_seconds),
            "final_success": float(ev.success_rate.iloc[-1])}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--task", type=Path, default=ROOT / "jobs" / "nine_rooms.toml")
    ap.add_argument("--seeds", default="0-4")
    ap.add_argument("--rounds", type=int, default=6)
    ap.add_argument("--stop-success", type=float, default=0.9)
    ap.add_argument("--stop-window", type=int, default=100)
    ap.add_argument("--store", type=Path, default=Path("artifacts/bench-budgets"))
    args = ap.parse_args()
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    tasks = {"full": variant(args.task, args.store / "tasks", args.rounds, None, args.stop_window),
             "adaptive": variant(args.task, args.store / "tasks", args.rounds, args.stop_success, args.stop_window)}
    rows = []
    stamp = int(time.time())
    for seed in seeds(args.seeds):
        for setting, task in tasks.items():
            run = f"budgets-{setting}-s{seed}-{stamp}"
            subprocess.run([sys.executable, "-m", "avi_orch.cli", "run", str(task), "--store", str(args.store),
                            "--name", run, "--seed", str(seed)], check=True, stdout=subprocess.DEVNULL)
            rows.append({"setting": setting, "seed": seed, **first_success(args.store, run)})
            print(pd.DataFrame(rows[-1:]).to_string(index=False, header=len(rows) == 1), flush=True)
    df = pd.DataFrame(rows)
    summary = df.groupby("setting")[["round", "samples", "wall_s", "final_success"]].agg(["mean", "std"])
    print(f"\n{args.task.name}, seeds {args.seeds}, {args.rounds} rounds, stop_success {args.stop_success}, "
          f"stop_window {args.stop_window}: first round with success >= 0.9")
    print(summary.to_string(float_format=lambda x: f"{x:,.2f}"))
    full, adaptive = df[df.setting == "full"], df[df.setting == "adaptive"]
    print(f"adaptive / full: samples {adaptive.samples.mean() / full.samples.mean():.2f}, "
          f"wall {adaptive.wall_s.mean() / full.wall_s.mean():.2f}")


if __name__ == "__main__":
    main()
