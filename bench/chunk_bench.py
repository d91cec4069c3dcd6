"""Both cores busy (issue 12): AntMaze's 3 TD3 edges on 2 workers, one round, with and without
``avi.train_chunks``, alternated (A B A B) in one run so that drift hits both.

For each run, from the store's job log: the train batch's wall time (first train start to last train
end), the train jobs' summed seconds, and the workers' busy fraction over that span
(summed seconds / (workers × span)); and the round's task success, which chunking changes only
through the chunks' own random streams.

    python bench/chunk_bench.py [--steps 6000] [--chunks 4] [--repeats 2] [--store /tmp/chunk-bench]
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=6000, help="TD3 steps per option (the round's budget)")
    ap.add_argument("--chunks", type=int, default=4)
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--store", default="/tmp/chunk-bench")
    args = ap.parse_args()
    import tomli_w

    from avi_orch import open_store
    from avi_orch.task import apply_overrides

    store_path = Path(args.store)
    shutil.rmtree(store_path, ignore_errors=True)
    store_path.parent.mkdir(parents=True, exist_ok=True)
    rows = []
    for rep in range(args.repeats):
        for chunks in (1, args.chunks):
            name = f"chunks{chunks}-rep{rep}"
            doc = apply_overrides(tomllib.loads((ROOT / "jobs" / "ant_maze.toml").read_text()),
                                  ["avi.rounds=1", f"learner.steps={args.steps}", f"avi.train_chunks={chunks}"])
            task = store_path.parent / f"{store_path.name}-{name}.toml"
            task.write_text(tomli_w.dumps(doc))
            cmd = [sys.executable, "-m", "avi_orch.cli", "run", str(task), "--store", str(store_path), "--name", name,
                   "--workers", str(args.workers), "--seed", str(rep)]
            subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
            store = open_store(store_path)
            jobs = store.table("jobs", run=name)
            train = jobs[(jobs.kind == "train") & (jobs.status == "done")]
            span = float(train.end.max() - train.start.min())
            busy = float(train.seconds.sum())
            ev = store.table("evaluations", run=name).iloc[-1]
            rows.append((chunks, rep, len(train), span, busy, busy / (args.workers * span), ev.success_rate,
                         int(ev.samples)))
            print(f"chunks {chunks} (seed {rep}): {len(train)} train jobs, train batch {span:6.1f} s wall, "
                  f"{busy:6.1f} s of jobs, workers busy {busy / (args.workers * span):.0%}, "
                  f"success {ev.success_rate:.3f}, samples {int(ev.samples):,}", flush=True)
    for chunks in (1, args.chunks):
        mine = [r for r in rows if r[0] == chunks]
        print(f"chunks {chunks}: mean train batch {sum(r[3] for r in mine) / len(mine):.1f} s, "
              f"busy {sum(r[5] for r in mine) / len(mine):.0%}")
    base = sum(r[3] for r in rows if r[0] == 1)
    split = sum(r[3] for r in rows if r[0] == args.chunks)
    print(f"train batch wall, chunks {args.chunks} / chunks 1: {split / base:.2f}")


if __name__ == "__main__":
    main()
