"""Runs: a named execution of a task in a store. One coordinator per run (a lock); preparing,
resuming and reporting a run; transferring another run's options; sweeps of several runs at once.

``execute_run`` is what ``avi-orch run``, ``resume`` and ``plan`` call; it raises ``RunError`` for
what the user can fix (exit 2) and ``RunFailed`` for a job that kept failing (exit 1).
"""

from __future__ import annotations

import dataclasses
import json
import os
import re
import threading
from collections.abc import Callable, Iterator
from concurrent.futures import Executor
from contextlib import contextmanager
from typing import Any

import pandas as pd

from avi_orch.baselines.flat import Flat
from avi_orch.config import check_name
from avi_orch.dask_executor import connect_dask
from avi_orch.executors import InlineExecutor, default_workers, process_pool
from avi_orch.graph import AAVI, expected_jobs, option_name
from avi_orch.learners import LEARNERS
from avi_orch.progress import counted, describe, progress_printer
from avi_orch.regions import reachable
from avi_orch.scheduler import JobFailed, Scheduler
from avi_orch.stages import STAGES
from avi_orch.store import DiskFull, Store, StoreError, is_disk_full
from avi_orch.store.health import catalog_json
from avi_orch.store.locks import file_lock, store_lock
from avi_orch.store.payloads import NO_SPACE
from avi_orch.task import WHOLE_TASK, Task, TaskError, apply_overrides, parse_task, task_from_dict
from avi_orch.tracking import (
    ResultsDataTracker,
    TensorBoardTracker,
    TrackingError,
    check_results_data,
    check_tensorboard,
)

Echo = Callable[[str], None]


class RunError(RuntimeError):
    """A run cannot start or resume as asked (the user can fix it)."""


class RunFailed(RuntimeError):
    """A job failed after all its attempts; ``detail`` is its last traceback."""

    def __init__(self, message: str, detail: str) -> None:
        super().__init__(message)
        self.detail = detail


@contextmanager
def run_lock(store: Store, run: str) -> Iterator[None]:
    """One coordinator per run (a second ``avi-orch run`` on the same run is refused), and no
    ``gc`` or ``fsck`` while any run is running: runs share the store's lock (``store.locks``)."""
    path = store.run_dir(run) / "lock"
    with file_lock(store.root / "lock", False, f"'avi-orch gc' or 'fsck' is working on {store.location}; run again "
                   "when it has finished"), \
            file_lock(path, True, f"run {run!r} is already running in another process (lock {path}); "
                      "wait for it or pick another --name") as f, store.lease():
        f.truncate(0)
        f.write(str(os.getpid()))
        f.flush()
        yield


@contextmanager
def gc_lock(store: Store) -> Iterator[Any]:
    """The store to itself: refused while any run (or sweep) is running in it (on this machine: the
    flock; on any machine, for a remote store: the coordinator lease)."""
    with store_lock(store.root, "avi-orch gc") as f, store.lease():
        yield f


def job_graph(task: Task, store: Store, scheduler: Scheduler, echo: Echo) -> AAVI:
    """The task's rounds of jobs: A-AVI's (R-AVI's), or a whole-task baseline's (``baselines.flat``)."""
    return (Flat if task.algorithm in WHOLE_TASK else AAVI)(task, store, scheduler, echo)


def prepare_run(store: Store, task: Task, run: str, force: bool = False, options_from: str | None = None) -> float:
    """Register a new run or check that an existing one has the same task; returns elapsed seconds."""
    info = store.run_info(run)
    if info is None:
        store.create_run(run, task.name, task.content_hash(), task.seed, task.source_text, options_from)
        return 0.0
    if (info["options_from"] or None) != options_from:
        raise RunError(f"run {run!r} already exists with other options (from {info['options_from'] or 'training'}); "
                       "pick another --name")
    if info["task_hash"] != task.content_hash() and info["task"] == task.source_text and info["seed"] == task.seed:
        # the same file read by newer code (new defaults): the text is the user's intent
        store.update_run_task(run, task.content_hash(), task.seed, task.source_text)
    elif info["task_hash"] != task.content_hash():
        if not force:
            raise RunError(f"run {run!r} was started with a different task (stored in "
                           f"{store.location}/runs/{run}/task.toml); use a new --name, or --force to continue "
                           "it with the changed task (stages whose inputs changed are recomputed)")
        store.update_run_task(run, task.content_hash(), task.seed, task.source_text)
    store.set_status(run, "running")
    return store.elapsed(run)


def default_run_name(task: Task) -> str:
    return task.name if task.seed == 0 else f"{task.name}-seed{task.seed}"


@dataclasses.dataclass
class RunRequest:
    """Everything ``avi-orch run``, ``resume`` and ``plan`` ask for."""

    task: Task
    store: Store
    name: str | None = None
    workers: int | None = None  # None: one per core; 0: inline
    dask: str | None = None  # a Dask scheduler address
    force: bool = False
    job_timeout: float | None = None
    checkpoint_every: int = 50  # ARS iterations
    checkpoint_steps: int = 10_000  # TD3 env steps
    max_attempts: int = 3
    options_from: str | None = None  # reuse another run's final options
    tty: bool = False
    tensorboard: str | None = None  # a folder for TensorBoard event files (``tracking``)
    results_data: str | None = None  # an experiment folder the run is exported into as it goes (``tracking``)


def execute_run(req: RunRequest, echo: Echo) -> tuple[str, pd.DataFrame]:
    """Run a task to completion (A-AVI or R-AVI, or a transfer of another run's options); returns
    the run's name and its evaluations table. Interrupting it (``KeyboardInterrupt``) marks the run
    interrupted, and ``avi-orch resume`` goes on from there."""
    task, store = req.task, req.store
    policies: list[str] | None = None
    distribution = None
    if req.options_from is not None:
        available, distribution, source = final_options(store, req.options_from)
        task, policies = fit_options(task, source, available, req.options_from, echo)
    run = req.name = check_name(req.name, "--name") if req.name is not None else (
        f"{task.name}-from-{req.options_from}" if req.options_from else default_run_name(task))
    n_workers = default_workers() if req.workers is None else req.workers
    if req.dask:  # connected before anything is written: an address nothing answers at is one line
        try:
            dask = connect_dask(req.dask)
        except ValueError as exc:
            raise RunError(str(exc)) from None
        try:
            return _execute_run(req, echo, task, run, policies, distribution, lambda: dask, n_workers)
        finally:
            dask.shutdown(wait=False, cancel_futures=True)  # a no-op once the scheduler closed it
    if n_workers == 0:
        factory: Callable[[], Executor] = InlineExecutor
    else:
        factory = lambda: process_pool(n_workers)  # noqa: E731
    return _execute_run(req, echo, task, run, policies, distribution, factory, n_workers)


def _execute_run(req: RunRequest, echo: Echo, task: Task, run: str, policies: list[str] | None,
                 distribution: str | None,
                 factory: Callable[[], Executor], n_workers: int) -> tuple[str, pd.DataFrame]:
    store = req.store
    try:  # before anything is written
        if req.tensorboard:
            check_tensorboard(req.tensorboard)
        if req.results_data:
            check_results_data(req.results_data)
    except TrackingError as exc:
        raise RunError(str(exc)) from None
    origin = json.dumps({"run": req.options_from, "algorithm": task.algorithm}) if req.options_from else None
    with run_lock(store, run):
        offset = prepare_run(store, task, run, req.force, origin)
        what = (f"transfer from {req.options_from} with {task.algorithm}" if req.options_from
                else f"{task.algorithm}, {counted(task.avi.rounds, 'round')}")
        n_options = 1 if task.algorithm in WHOLE_TASK else sum(map(len, task.edges))
        where = (f"dask {req.dask} workers" if req.dask else
                 counted(n_workers, "worker") if n_workers else "inline (no pool)")
        echo(f"run {run}: task {task.name}, seed {task.seed}, {counted(n_options, 'option')} "
             f"({task.learner_kind}), {what}, {where}, store {store.location}" + (" (resuming)" if offset else ""))
        if req.dask and (link := getattr(factory(), "dashboard", "")):
            echo(f"Dask dashboard: {link}")
        # the counter runs over a round's train jobs only (a batch also holds the evaluation, and a
        # pipelined batch all rounds)
        per_round = n_options * task.avi.train_chunks
        printer = progress_printer(echo, req.tty, per_round)
        tracker = TensorBoardTracker(req.tensorboard, run, store) if req.tensorboard else None
        exporter = ResultsDataTracker(req.results_data, run, store) if req.results_data else None

        def on_event(what: str, outcome: Any, done: int, total: int) -> None:
            printer(what, outcome, done, total)
            if tracker is not None:
                tracker.on_event(what, outcome, done, total)

        scheduler = Scheduler(store, run, factory, clock_offset=offset, on_event=on_event,
                              job_timeout=req.job_timeout, checkpoint_every=req.checkpoint_every,
                              checkpoint_steps=req.checkpoint_steps, max_attempts=req.max_attempts,
                              slots=None if req.dask else n_workers + 1 if n_workers else 1)
        graph = job_graph(task, store, scheduler, echo)

        def on_round(round_: int, row: pd.Series, wall: float, cached: bool) -> None:
            for hook in (tracker, exporter):
                if hook is not None:
                    hook.on_round(round_, row, wall, cached)

        graph.on_round = on_round

        def disk_full(detail: str) -> DiskFull:
            """A full disk interrupts the run (it is not the job's fault): free what the killed workers left
            half-written, so there is room to record that, and say how to go on."""
            try:
                scheduler.state_file.with_suffix(".tmp").unlink(missing_ok=True)  # its half-written state
                store.clean_tmp()
                store.set_status(run, "interrupted")
            except (StoreError, OSError):
                pass  # too full even for that: a run marked running whose lock nobody holds reads as interrupted
            return DiskFull(detail, f"free space, then 'avi-orch resume {run} --store {store.location}'")

        try:
            if req.options_from and task.algorithm == "r-avi":
                assert policies is not None
                evaluations = graph.plan_only(policies, distribution)
            else:
                evaluations = graph.run(policies, distribution)
        except KeyboardInterrupt:
            scheduler.close(cancel=True)
            store.set_status(run, "interrupted")
            raise
        except JobFailed as exc:
            scheduler.close(cancel=True)
            if NO_SPACE in exc.error or "database or disk is full" in exc.error:  # a worker's write
                job = " ".join(filter(None, [exc.spec.kind, exc.spec.edge]))
                raise disk_full(f"job {job} round {exc.spec.round}: {NO_SPACE}") from None
            store.set_status(run, "failed")
            raise RunFailed(str(exc), exc.error) from None
        except BaseException as exc:
            scheduler.close(cancel=True)
            if is_disk_full(exc):  # the coordinator's own write: catalog, job log, state file
                where = getattr(exc, "filename", None) or f"in {store.root}"
                detail = exc.detail if isinstance(exc, DiskFull) else f"writing {where}: {NO_SPACE}"
                raise disk_full(detail) from None
            store.set_status(run, "interrupted")
            raise
        finally:
            if tracker is not None:
                tracker.close()
        scheduler.close()
        store.set_status(run, "done")
        if exporter is not None:  # after "done", so runs.csv says so
            exporter.close()
    return run, evaluations


def run_status(store: Store, run: str) -> str:
    """A plain-text status report of a run, from the store alone."""
    info = store.run_info(run)
    if info is None:
        raise RunError(f"no run named {run!r} in {store.location}; see 'avi-orch runs'")
    try:
        task = parse_task(info["task"], f"{run}/task.toml")
    except TaskError as exc:
        raise RunError(f"run {run!r}: its stored task no longer parses ({exc})") from None
    origin = catalog_json(info["options_from"], f"run {run}'s options_from", store.location) \
        if info["options_from"] else {}
    # a transfer with R-AVI is one estimate, plan and evaluate job; otherwise full rounds
    expected = 3 if origin.get("algorithm") == "r-avi" else expected_jobs(task)
    rounds = 1 if origin.get("algorithm") == "r-avi" else task.avi.rounds
    jobs = store.jobs_table(run)
    refs = store.run_refs(run)
    rounds_done = int(refs.loc[refs.stage == "evaluate", "round"].max()) if (refs.stage == "evaluate").any() else 0
    stage_refs = refs[refs.stage.isin(list(STAGES))]
    done_keys = {k for k in stage_refs.key if (ref := store.ref(k)) is not None and store.intact(ref)}
    stale = [k for k in done_keys if _made_by_other_code(store, k)]
    running_file = store.run_dir(run) / "running.json"
    try:  # written whole by the live run; unreadable only if damaged, and then it shows nothing running
        running = json.loads(running_file.read_text()) if running_file.exists() and info["status"] == "running" else []
    except (OSError, ValueError):
        running = []
    failed = jobs[jobs.status == "failed"]
    lines = [
        f"run {run}: task {info['task_name']}, seed {info['seed']}, status {info['status']}",
        f"rounds done: {rounds_done}/{rounds}" + (f" (options from run {origin['run']})" if origin else ""),
        f"jobs: {len(done_keys)} done ({int((jobs.status == 'done').sum())} executed here, the rest found in the "
        f"store), {len(running)} running, {failed['key'].nunique()} failed at least once, "
        f"{max(expected - len(done_keys) - len(running), 0)} pending",
        f"attempts: {len(jobs)} executions, {int((jobs.status == 'interrupted').sum())} interrupted",
    ]
    if len(stage_refs) > len(done_keys):
        lines.append(f"missing: {len(stage_refs) - len(done_keys)} finished jobs' outputs are missing or damaged; "
                     f"'avi-orch resume {run}' recomputes them")
    if stale:
        lines.append(f"code: {len(stale)} finished jobs were made by other code (their stage, family or learner "
                     f"changed since); 'avi-orch resume {run}' recomputes them with the current code")
    for job in running:
        line = f"  running: {job['kind']} {job['edge']} round {job['round']} attempt {job['attempt']}"
        progress = store.root / "progress" / f"{job['key']}.json"
        if progress.exists():  # a running train job reports its progress and recent success
            try:
                p = json.loads(progress.read_text())
                line += f": {describe(p)}"
            except (OSError, ValueError, KeyError):
                pass
        lines.append(line)
    if len(failed):
        last = failed.iloc[-1]
        err = str(last.error).strip().splitlines()[-1] if str(last.error).strip() else ""
        lines.append(f"last error: {last.kind} {last.edge} round {last['round']} attempt {last.attempt}: {err}")
    return "\n".join(lines)


def _made_by_other_code(store: Store, key: str) -> bool:
    config = store.config(key)
    if "code" not in config:
        return True  # written before code fingerprints existed
    try:
        return STAGES[config["stage"]].fingerprint(config["family"], config["learner"]) != config["code"]
    except KeyError:  # a family or learner that is no longer installed
        return True


def final_options(store: Store, run: str) -> tuple[dict[str, str], str | None, Task]:
    """The last round's option policies of a run by edge name, its last distribution D and its task."""
    info = store.run_info(run)
    if info is None:
        raise RunError(f"--options-from: no run named {run!r} in {store.location}; see 'avi-orch runs'")
    refs = store.run_refs(run)
    options = refs[refs.stage.isin(["train", "option"])]
    if options.empty:
        raise RunError(f"--options-from: run {run!r} has no trained options yet")
    last = options.sort_values("round").groupby("edge").tail(1)
    dist = refs[refs.stage.isin(["collect", "distribution"])].sort_values("round")
    return dict(zip(last.edge, last.key, strict=True)), (dist.key.iloc[-1] if len(dist) else None), \
        parse_task(info["task"], f"{run}/task.toml")


def fit_options(task: Task, source: Task, available: dict[str, str], run: str, echo: Echo) -> tuple[Task, list[str]]:
    """Check a run's options fit a new task: same family and learner, same regions by name and box;
    keep the edges that have an option."""
    if (source.family, source.learner_kind) != (task.family, task.learner_kind):
        raise RunError(f"--options-from {run}: its options are {source.learner_kind} options for {source.family} "
                       f"tasks; task {task.name} is a {task.family} task with {task.learner_kind} options")
    theirs = {r.name: r for r in source.regions.regions}
    for r in task.regions.regions:
        if r.name not in theirs:
            raise RunError(f"--options-from {run}: region {r.name!r} of task {task.name} is not a region of "
                           f"{source.name} (its regions are {sorted(theirs)}); options only transfer between "
                           "tasks with the same regions")
        o = theirs[r.name]
        if (o.low, o.high, o.dims) != (r.low, r.high, r.dims):
            raise RunError(f"--options-from {run}: region {r.name!r} differs between the tasks "
                           f"({list(o.low)}-{list(o.high)} on dims {list(o.dims)} vs {list(r.low)}-{list(r.high)} "
                           f"on dims {list(r.dims)})")
    names = task.regions.names
    edges, keys, dropped = [], [], []
    for q, out in enumerate(task.edges):
        kept = []
        for t in out:
            name = option_name(names, q, t)
            if name in available:
                kept.append(t)
                keys.append(available[name])
            else:
                dropped.append(name)
        edges.append(kept)
    if dropped:
        echo(f"note: {len(dropped)} edges of {task.name} have no option in {run} and are left out: "
             + ", ".join(dropped))
    if task.goal not in reachable(edges, task.initial):
        raise RunError(f"--options-from {run}: with the options available there is no path from "
                       f"{names[task.initial]} to {names[task.goal]}")
    return dataclasses.replace(task, edges=edges), keys


def sweep_tasks(base: Task, seeds: list[int], overrides: list[str], origin: str) -> list[tuple[str, Task]]:
    """The runs of a sweep, as data: each seed (the task's top-level ``seed``) and ``--set`` override
    changes the parsed document, never the file's text. Names follow ``run``'s: seed 0 has no suffix."""
    document = apply_overrides(base.document, overrides)
    suffix = "".join(f"-{o.split('=')[0].split('.')[-1]}{o.split('=', 1)[1]}" for o in overrides
                     if o.split("=")[0].strip() != "name")  # a new name is already in the run's name
    suffix = re.sub(r"[^A-Za-z0-9._-]+", "", suffix)  # a run name is a folder name
    out = []
    for seed in seeds:
        task = task_from_dict(document | {"seed": seed}, f"{origin} (seed {seed})")
        out.append((f"{task.name}{suffix}" + (f"-seed{seed}" if seed else ""), task))  # as ``run`` names it
    return out


def run_sweep(tasks: list[tuple[str, Task]], store_root: str, executor: Any, echo: Echo,
              catalog: str | None = None, results_data: str | None = None) -> dict[str, str]:
    """Run several runs at once on one shared executor, so their jobs interleave on the pool.

    Each run has its own thread, store connection, lock and scheduler; runs whose jobs have
    identical keys share the artifacts through the store. ``results_data``: an experiment folder every
    run is exported into as it goes (``tracking.ResultsDataTracker``). Returns each run's final status.
    """
    status: dict[str, str] = {}
    Store(store_root, catalog=catalog).close()  # create the catalog once, before the threads open it together

    def one(run: str, task: Task) -> None:
        try:
            store = Store(store_root, catalog=catalog)
        except StoreError as exc:
            status[run] = f"failed: {exc}"
            echo(f"[{run}] failed: {exc}")
            return
        try:
            with run_lock(store, run):
                offset = prepare_run(store, task, run)
                scheduler = Scheduler(store, run, lambda: executor, clock_offset=offset, owns_executor=False)
                graph = job_graph(task, store, scheduler, lambda line: echo(f"[{run}] {line}"))
                exporter = ResultsDataTracker(results_data, run, store) if results_data else None
                if exporter is not None:
                    graph.on_round = exporter.on_round
                graph.run()
                store.set_status(run, "done")
                if exporter is not None:
                    exporter.close()
                status[run] = "done"
        except Exception as exc:  # reported per run; the other runs go on
            state = "interrupted" if is_disk_full(exc) or NO_SPACE in str(exc) else "failed"
            try:
                store.set_status(run, state)
            except StoreError:  # the disk is too full even for that: status reads an unlocked run as interrupted
                pass
            status[run] = f"{state}: {exc}"
            echo(f"[{run}] {state}: {exc}")
        finally:
            store.close()

    threads = [threading.Thread(target=one, args=(run, task), daemon=True) for run, task in tasks]
    for t in threads:
        t.start()
    for t in threads:
        while t.is_alive():
            t.join(timeout=0.5)
    return status


def prunable_kinds() -> list[str]:
    """Companion kinds that ``gc --replays`` may prune once a newer round superseded them."""
    return sorted({kind for name in LEARNERS.available() for kind in LEARNERS.get(name).prunable})


__all__ = [
    "RunError",
    "RunFailed",
    "RunRequest",
    "StoreError",
    "default_run_name",
    "execute_run",
    "final_options",
    "fit_options",
    "gc_lock",
    "prepare_run",
    "prunable_kinds",
    "run_lock",
    "run_status",
    "run_sweep",
    "sweep_tasks",
]
