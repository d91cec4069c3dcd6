"""Kill a 9-Rooms run at random moments, resume it each time, and compare with an uninterrupted run.

Reports whether the final tables are identical, how many finished jobs were
redone (target 0) and how much wall time the interruptions cost beyond the
in-flight work that was lost.

    python bench/resume_bench.py [--task jobs/nine_rooms.toml] [--kills 5] [--store artifacts/bench-resume]
"""

from __future__ import annotations

import argparse
import json
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd

ROOT = Path(__file__).resolve().parents[1]
TABLES = {"evaluations": ["iteration", "samples", "success_rate", "discounted_return", "plan"],
          "adp": ["iteration", "source", "option", "target", "successor", "probability", "reward"],
          "plans": ["iteration", "region", "value", "option", "target"]}


def cli(*args: object) -> list[str]:
    return [sys.executable, "-m", "avi_orch.cli", *map(str, args)]


def tables(store: Path, run: str) -> dict[str, pd.DataFrame]:
    from avi_orch import open_store

    s = open_store(store)
    return {n: s.table(n, run=run)[c].reset_index(drop=True) for n, c in TABLES.items()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--task", default=str(ROOT / "jobs" / "nine_rooms.toml"))
    ap.add_argument("--kills", type=int, default=5)
    ap.add_argument("--store", default="artifacts/bench-resume")
    ap.add_argument("--seed", type=int, default=1, help="seed of the kill moments")
    args = ap.parse_args()
    store = Path(args.store)
    shutil.rmtree(store, ignore_errors=True)

    t0 = time.perf_counter()
    subprocess.run(cli("run", args.task, "--store", store / "a", "--name", "r"), check=True,
                   stdout=subprocess.DEVNULL)
    reference_wall = time.perf_counter() - t0
    reference = tables(store / "a", "r")
    print(f"uninterrupted run: {reference_wall:.1f} s")

    rng = np.random.default_rng(args.seed)
    moments = np.sort(rng.uniform(0.05, 0.95, size=args.kills)) * reference_wall
    segments, lost, elapsed = [], 0.0, 0.0
    b = store / "b"
    for k, moment in enumerate(moments):
        cmd = cli("run", args.task, "--store", b, "--name", "r")
        t = time.perf_counter()
        proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        delay = max(moment - elapsed, 0.5)
        try:
            proc.wait(timeout=delay)
            print(f"kill {k + 1}: the run finished before its kill moment")
        except subprocess.TimeoutExpired:
            running = b / "runs" / "r" / "running.json"
            now = time.time()
            in_flight = json.loads(running.read_text()) if running.exists() else []
            ages = [now - j["since"] for j in in_flight if j.get("since")]  # started, not just queued
            proc.send_signal(signal.SIGKILL)
            proc.wait()
            lost += max(ages, default=0.0)  # running jobs overlap: the wall time lost is at most the oldest's age
            print(f"kill {k + 1} at {elapsed + delay:6.1f} s of run time: {len(ages)} jobs running, "
                  f"{len(in_flight) - len(ages)} queued ({sum(ages):.1f} worker-seconds in flight)")
        seg = time.perf_counter() - t
        segments.append(seg)
        elapsed += seg
    t = time.perf_counter()
    subprocess.run(cli("resume", "r", "--store", b), check=True, stdout=subprocess.DEVNULL)
    segments.append(time.perf_counter() - t)
    total = sum(segments)

    got = tables(b, "r")
    identical = all(got[n].equals(reference[n]) for n in TABLES)
    from avi_orch import open_store

    jobs = open_store(b).table("jobs", run="r")
    done = jobs[jobs.status == "done"]
    redone = int(done.duplicated("key").sum())
    print(f"final tables identical to the uninterrupted run: {identical}")
    print(f"finished jobs redone: {redone} (of {done['key'].nunique()} jobs; "
          f"{int((jobs.status == 'interrupted').sum())} interrupted attempts recorded)")
    cost = total - reference_wall
    print(f"wall: {total:.1f} s interrupted vs {reference_wall:.1f} s uninterrupted: the kills cost {cost:.1f} s, "
          f"of which at most {lost:.1f} s was in-flight work lost (less where a checkpoint saved it), leaving "
          f"{cost - lost:.1f} s of restart overhead ({(cost - lost) / max(args.kills, 1):.1f} s per restart)")


if __name__ == "__main__":
    main()
