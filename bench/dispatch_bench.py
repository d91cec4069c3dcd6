"""Local pool against Dask, 2 workers each, in one run: the per-job dispatch overhead, and the wall time
of 9-Rooms (jobs/nine_rooms.toml).

The Dask cluster is real processes on loopback, started as on several machines: ``dask scheduler``
and ``dask worker --nworkers 2 --nthreads 1``. The dispatch overhead is measured with a job that does
nothing but return (a JobSpec goes out, a string comes back), through the executors the runs use
(``process_pool``, ``DaskExecutor``): the round trip of one job at a time, and the cost per job of a
batch kept on both workers. 9-Rooms runs once on each, each in a fresh store, and the two evaluation
tables are compared.

    python bench/dispatch_bench.py                 # 9-Rooms as in the task file (30 rounds: long)
    python bench/dispatch_bench.py --rounds 2      # a quick check
"""

from __future__ import annotations

import argparse
import json
import operator
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from concurrent.futures import Executor, wait
from contextlib import contextmanager
from pathlib import Path

import pandas as pd

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from avi_orch.runs import RunRequest, execute_run  # noqa: E402
from avi_orch.scheduler import DaskExecutor, process_pool  # noqa: E402
from avi_orch.stages import JobSpec  # noqa: E402
from avi_orch.store import Store  # noqa: E402
from avi_orch.task import apply_overrides, load_task, task_from_dict  # noqa: E402

WORKERS = 2
JOB = operator.attrgetter("kind")  # a job that does nothing; importable in every worker


@contextmanager
def dask_cluster(folder: Path, workers: int) -> Iterator[str]:
    """``dask scheduler`` and ``dask worker`` processes on 127.0.0.1; yields the scheduler's address."""
    dask = Path(sys.executable).with_name("dask")
    sfile = folder / "scheduler.json"
    log = open(folder / "cluster.log", "w")
    procs = [subprocess.Popen([dask, "scheduler", "--host", "127.0.0.1", "--port", "0", "--scheduler-file", sfile,
                               "--no-dashboard"], stdout=log, stderr=log)]
    try:
        while not sfile.exists():
            if procs[0].poll() is not None:
                raise SystemExit(f"dask scheduler did not start; see {folder / 'cluster.log'}")
            time.sleep(0.1)
        procs.append(subprocess.Popen([dask, "worker", "--scheduler-file", sfile, "--nthreads", "1", "--nworkers",
                                       str(workers), "--no-dashboard", "--local-directory", folder / "workers"],
                                      stdout=log, stderr=log))
        time.sleep(0.5)
        address = json.loads(sfile.read_text())["address"]
        from distributed import Client

        with Client(address, timeout=60) as client:
            client.wait_for_workers(workers, timeout=120)
        yield address
    finally:
        for proc in reversed(procs):
            proc.terminate()
        for proc in procs:
            proc.wait(timeout=60)
        log.close()


def spec(i: int, root: str) -> JobSpec:
    return JobSpec("plan", f"{i:032x}", f"{i:032x}", root, {"seed": 0})


def dispatch(executor: Executor, n: int, root: str) -> tuple[float, float]:
    """Median round trip of one job at a time, and seconds per job of a batch of ``n`` (ms both)."""
    for i in range(2 * WORKERS):  # warm: workers started, modules imported
        executor.submit(JOB, spec(i, root)).result()
    trips = []
    for i in range(n):
        t0 = time.perf_counter()
        executor.submit(JOB, spec(10_000 + i, root)).result()
        trips.append(time.perf_counter() - t0)
    t0 = time.perf_counter()
    wait([executor.submit(JOB, spec(20_000 + i, root)) for i in range(n)])
    batch = time.perf_counter() - t0
    return 1000 * statistics.median(trips), 1000 * batch / n


def nine_rooms(rounds: int | None, store: Path, dask: str | None, quiet: bool = False) -> tuple[float, pd.DataFrame]:
    task = load_task(ROOT / "jobs" / "nine_rooms.toml")
    if rounds is not None:
        task = task_from_dict(apply_overrides(task.document, [f"avi.rounds={rounds}"]), "nine_rooms.toml")
    t0 = time.perf_counter()
    _, evaluations = execute_run(RunRequest(task, Store(store), "nine-rooms", workers=WORKERS, dask=dask),
                                 lambda line: print("   ", line, flush=True) if line.startswith("round") and not quiet
                                 else None)
    return time.perf_counter() - t0, evaluations


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--jobs", type=int, default=200, help="no-op jobs per dispatch measurement")
    ap.add_argument("--rounds", type=int, help="9-Rooms rounds (default: the task file's)")
    ap.add_argument("--store", type=Path, help="folder for the two stores (default: a temporary one)")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory(prefix="dispatch-bench-") as tmp:
        base = args.store or Path(tmp)
        base.mkdir(parents=True, exist_ok=True)
        (base / "cluster").mkdir(exist_ok=True)
        with dask_cluster(base / "cluster", WORKERS) as address:
            pool = process_pool(WORKERS)
            try:
                pool_trip, pool_batch = dispatch(pool, args.jobs, str(base))
            finally:
                pool.shutdown()
            dask = DaskExecutor(address)
            try:
                dask_trip, dask_batch = dispatch(dask, args.jobs, str(base))
            finally:
                dask.shutdown()
            print(f"dispatch overhead per job, {WORKERS} workers, {args.jobs} no-op jobs:")
            print(f"  local pool: {pool_trip:7.2f} ms round trip, {pool_batch:7.2f} ms per job in a batch")
            print(f"  Dask:       {dask_trip:7.2f} ms round trip, {dask_batch:7.2f} ms per job in a batch")
            what = f"{args.rounds} rounds" if args.rounds else "as in jobs/nine_rooms.toml"
            # one round of each first, in stores of their own: compiled code cached, the Dask workers' imports
            # done (they are long-lived; a pool is started per run, so its wall includes that start)
            nine_rooms(1, base / "warm-pool", None, quiet=True)
            nine_rooms(1, base / "warm-dask", address, quiet=True)
            print(f"9-Rooms ({what}), {WORKERS} workers, after a warm-up round on each:")
            print("  local pool:")
            pool_wall, pool_ev = nine_rooms(args.rounds, base / "pool", None)
            print("  Dask:")
            dask_wall, dask_ev = nine_rooms(args.rounds, base / "dask", address)
        cols = ["iteration", "samples", "success_rate", "discounted_return", "plan"]
        same = pool_ev[cols].reset_index(drop=True).equals(dask_ev[cols].reset_index(drop=True))
        print(f"  local pool: {pool_wall:8.1f} s wall")
        print(f"  Dask:       {dask_wall:8.1f} s wall ({dask_wall / pool_wall:.2f}x the pool's)")
        print(f"  evaluations identical: {'yes' if same else 'NO'}")
        if not same:
            sys.exit(1)


if __name__ == "__main__":
    main()
