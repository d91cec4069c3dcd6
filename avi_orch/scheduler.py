"""The scheduler that skips, submits, retries and records jobs.

The executor is any ``concurrent.futures.Executor``: a local process pool by
default (``executors.process_pool``), ``executors.InlineExecutor`` for debugging,
or ``dask_executor.DaskExecutor`` (a Dask cluster: one task per attempt, the same
retries and timeouts as the pool). A job of a store on an object store runs
through ``staging.execute_staged``.

A job is done when its output artifact exists in the catalog and its checksum
verifies (Luigi's "complete" rule); such a job is not run again, which is also
how a resumed run skips finished work and how a run reuses another's options.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import signal
import time
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import FIRST_COMPLETED, Executor, Future, ProcessPoolExecutor, wait
from dataclasses import dataclass
from typing import Any, Protocol

from avi_orch.dask_executor import DaskExecutor, check_dask, connect_dask
from avi_orch.executors import (
    InlineExecutor,
    WorkerDeaths,
    broke,
    default_workers,
    how_it_died,
    process_pool,
    terminate_workers,
    tracked,
    worker_file,
)
from avi_orch.keys import companion_identity
from avi_orch.stages import STAGES, JobResult, JobSpec, execute
from avi_orch.staging import execute_staged, input_refs
from avi_orch.store import PRUNED, Store, StoreError
from avi_orch.store.payloads import NO_SPACE

log = logging.getLogger("avi_orch")
CLOCK_EVERY = 30.0  # seconds between the records of the run's wall clock (``Store.record_elapsed``)


def _finished(fut: Future) -> JobResult | None:
    """The result of a future that finished its job successfully; None otherwise."""
    if not fut.done() or fut.cancelled() or fut.exception() is not None:
        return None
    result = fut.result()
    return result if result.ref is not None else None


class JobFailed(RuntimeError):
    def __init__(self, spec: JobSpec, error: str) -> None:
        last = error.strip().splitlines()[-1] if error.strip() else "unknown error"
        super().__init__(f"job {spec.kind} {spec.edge or ''} (round {spec.round}, key {spec.key[:12]}) failed "
                         f"after {spec.attempt} attempts: {last}")
        self.spec, self.error = spec, error


@dataclass
class Outcome:
    spec: JobSpec
    cached: bool
    meta: dict[str, Any]


Follow = Callable[[Outcome], "JobSpec | Sequence[JobSpec] | None"]  # the jobs an outcome makes ready


class JobGraph(Protocol):
    """Jobs declared as a graph: each job names its input jobs (its inputs are their outputs' keys),
    and is made once they are in."""

    def start(self) -> list[JobSpec]:
        """The jobs that need no job of the graph."""
        ...

    def done(self, outcome: Outcome) -> list[JobSpec]:
        """The jobs whose inputs this outcome completes (a cached one's too)."""
        ...


class Scheduler:
    """Runs batches of independent jobs for one run and records everything in the store.

    Only this (coordinating) process writes the catalog and the job log;
    workers write payloads and return metadata.
    """

    def __init__(self, store: Store, run: str, executor_factory: Callable[[], Executor], max_attempts: int = 3,
                 clock_offset: float = 0.0, on_event: Callable[[str, Outcome, int, int], None] | None = None,
                 job_timeout: float | None = None, checkpoint_every: int = 50, owns_executor: bool = True,
                 checkpoint_steps: int = 10_000, slots: int | None = None) -> None:
        self.store, self.run = store, run
        self.executor_factory = executor_factory
        self.executor: Executor | None = None
        self.max_attempts = max_attempts
        self.t0 = time.time() - clock_offset
        self.on_event = on_event
        self.job_timeout = job_timeout
        self.checkpoint_every = checkpoint_every
        self.checkpoint_steps = checkpoint_steps
        self._progress: dict[str, str] = {}  # key -> last progress record seen
        self.state_file = store.run_dir(run) / "running.json"
        self.owns_executor = owns_executor  # False when runs of a sweep share one pool
        # jobs handed to the executor at once (None: all that are ready). A local pool gets one more than
        # its workers: none waits for the coordinator, and a job that becomes ready (a round's estimate)
        # overtakes the queued jobs of a later round instead of waiting behind them.
        self.slots = slots
        self._deaths: WorkerDeaths | None = None  # the current process pool's dead workers, once it broke
        self._queued: dict[str, float] = {}  # key -> when its current attempt was handed to the executor
        self._clock_at = time.monotonic()  # when the run's wall clock was last recorded

    def wall(self) -> float:
        return time.time() - self.t0

    def record_clock(self) -> None:
        """Record the run's wall clock, so a resume counts the time of jobs it interrupts (best effort:
        on a failed write a resume counts from the run's last output, as before)."""
        self._clock_at = time.monotonic()
        with contextlib.suppress(StoreError):
            self.store.record_elapsed(self.run, self.wall())

    def wall_of(self, key: str) -> float:
        """The run's wall clock when the artifact ``key`` was first made or found (from the store)."""
        return self.store.ref_wall(self.run, key)

    def code_of(self, spec: JobSpec) -> dict[str, str]:
        """What the catalog records about a job's identity and code (``status`` compares the code)."""
        return {"stage": spec.kind, "identity": spec.identity, "family": spec.family, "learner": spec.learner,
                "code": STAGES[spec.kind].fingerprint(spec.family, spec.learner)}

    def _executor(self) -> Executor:
        if self.executor is None:
            self.executor = self.executor_factory()
        return self.executor

    def close(self, cancel: bool = False) -> None:
        """Shut the executor down; with ``cancel`` running jobs are killed, not awaited."""
        if self.executor is not None and self.owns_executor:
            if cancel:
                terminate_workers(self.executor)
            self.executor.shutdown(wait=True, cancel_futures=cancel)
        self.executor = None
        self.state_file.unlink(missing_ok=True)
        self.record_clock()

    def _record(self, spec: JobSpec, result: JobResult | None, status: str, error: str = "",
                start: float | None = None, pid: int | None = None) -> None:
        """One row of the job log (``pid``: the worker's, when there is no result to say it)."""
        start = result.start if result else (start or time.time())
        end = result.end if result else time.time()
        self.store.log_job(self.run, {
            "run": self.run, "key": spec.key, "kind": spec.kind, "edge": spec.edge, "round": spec.round,
            "status": status, "attempt": spec.attempt, "queued": self._queued.get(spec.key, start),
            "start": start, "end": end, "seconds": end - start,
            "samples": int(result.meta.get("samples", 0)) if result and status == "done" else 0,
            "worker_pid": result.pid if result else -1 if pid is None else pid, "error": error[-4000:],
        })

    def _commit(self, spec: JobSpec, result: JobResult) -> None:
        assert result.ref is not None
        parents = [ref.key for ref in input_refs(spec)]
        code = self.code_of(spec)
        for ref in result.companions:  # committed first: a committed job implies its companions
            self.store.commit(ref, parents, spec.config | code | {
                "companion_of": spec.key, "identity": companion_identity(spec.identity, ref.kind)}, {})
            self.store.add_ref(self.run, ref.key, ref.kind, spec.edge, spec.round, self.wall())
        self.store.commit(result.ref, parents, spec.config | code, result.meta)
        self._record(spec, result, "done")
        self.store.add_ref(self.run, spec.key, spec.kind, spec.edge, spec.round, self.wall())

    def _cached(self, spec: JobSpec) -> dict[str, Any] | None:
        """The job's metadata when its output and every companion exist and check out (else None)."""
        if self.store.verified(spec.key) is None:
            return None
        meta = self.store.meta(spec.key)
        companions = meta.get("companions", {})
        if any(self.store.verified(k) is None and not self.store.pruned(k) for k in companions.values()):
            return None
        self.store.add_ref(self.run, spec.key, spec.kind, spec.edge, spec.round, self.wall())
        for kind, key in companions.items():
            self.store.add_ref(self.run, key, kind, spec.edge, spec.round, self.wall())
        return meta

    def _write_state(self, futures: dict[Future, JobSpec], started: dict[str, float]) -> None:
        state = [{"key": sp.key, "kind": sp.kind, "edge": sp.edge, "round": sp.round, "attempt": sp.attempt,
                  "since": started.get(sp.key), "pid": (self._worker(sp) or {}).get("pid")}
                 for sp in futures.values()]
        tmp = self.state_file.with_suffix(".tmp")
        try:
            tmp.write_text(json.dumps(state))
            os.replace(tmp, self.state_file)
        except OSError:  # a full disk: the file only shows what runs, so drop it rather than leave half of it
            tmp.unlink(missing_ok=True)
            raise

    def run_graph(self, graph: JobGraph) -> list[Outcome]:
        """Run a job graph: its first jobs, then each job as soon as the outcomes it needs are in."""
        return self.run_batch(graph.start(), graph.done)

    def run_batch(self, specs: Sequence[JobSpec], follow: Follow | None = None) -> list[Outcome]:
        """Run independent jobs; returns their outcomes in input order (cached ones included).

        ``follow(outcome)`` may name jobs that need that outcome (the next chunk of an edge's
        training; with ``avi.pipelined`` the rest of the run): they are submitted as soon as the
        outcome is in, so they run while the batch's other jobs do, and their outcomes are returned
        after the inputs', in the order the jobs were made."""
        outcomes: dict[str, Outcome] = {}
        order, pending = list(specs), []  # order: the inputs, then the followers as they are made

        def take(spec: JobSpec) -> None:
            """A cached job's outcome (and its followers'), or the job queued to run."""
            queue = [spec]
            while queue:
                spec = queue.pop(0)
                meta = self._cached(spec)
                if meta is None:
                    for ref in input_refs(spec):
                        if ref.format == PRUNED:
                            raise StoreError(f"job {spec.kind} {spec.edge} (round {spec.round}) needs {ref.kind} "
                                             f"{ref.key}, which 'avi-orch gc --replays' removed; start a new run "
                                             "(--name) to train from scratch")
                    spec.checkpoint_every, spec.checkpoint_steps = self.checkpoint_every, self.checkpoint_steps
                    pending.append(spec)
                    continue
                outcomes[spec.key] = Outcome(spec, True, meta)
                self._event("cached", outcomes[spec.key], len(outcomes), len(order))
                queue.extend(self._followed(follow, outcomes[spec.key], order))

        futures: dict[Future, JobSpec] = {}
        started: dict[str, float] = {}

        def fill() -> None:
            """Submit queued jobs while a slot is free: the oldest round first, then in the order made."""
            while pending and (self.slots is None or len(futures) < self.slots):
                first = min(range(len(pending)), key=lambda k: pending[k].round)
                self._submit(pending.pop(first), futures)

        for spec in specs:
            take(spec)
        try:
            fill()
            while futures:
                self._write_state(futures, started)
                done, _ = wait(futures, timeout=1.0, return_when=FIRST_COMPLETED)
                now = time.time()
                for fut, spec in futures.items():
                    if spec.key not in started and fut.running():
                        started[spec.key] = now
                self._poll_progress(futures.values(), len(outcomes), len(order))
                if time.monotonic() - self._clock_at >= CLOCK_EVERY:
                    self.record_clock()
                if not done and self.job_timeout:
                    late = [sp for f, sp in futures.items() if now - started.get(sp.key, now) > self.job_timeout]
                    if late:
                        self._restart_pool(late, futures, started, f"timed out after {self.job_timeout:g} s")
                    continue
                if any(map(broke, done)):  # a worker died: the pool fails every job in flight
                    self._pool_broke(futures, started)
                    done = {f for f in done if f in futures}  # the results that came before it: kept
                for fut in done:
                    spec = futures.pop(fut)
                    try:
                        result = fut.result()
                    except Exception as exc:  # e.g. a Dask worker lost with the job (KilledWorker)
                        started.pop(spec.key, None)
                        self._record(spec, None, "failed", f"{type(exc).__name__}: {exc}")
                        self._retry(spec, f"{type(exc).__name__}: {exc}", futures)
                        continue
                    started.pop(spec.key, None)
                    if result.ref is not None and (bad := self._unverified(result)):  # a remote store's commit
                        result.ref, result.error = None, bad
                    if result.ref is None:
                        self._record(spec, result, "failed", result.error)
                        self._retry(spec, result.error, futures)
                        continue
                    self._commit(spec, result)
                    outcomes[spec.key] = Outcome(spec, False, result.meta)
                    self._event("done", outcomes[spec.key], len(outcomes), len(order))
                    for nxt in self._followed(follow, outcomes[spec.key], order):
                        take(nxt)
                fill()
        except KeyboardInterrupt:
            terminate_workers(self.executor)
            for fut, spec in futures.items():
                result = _finished(fut)
                if result is not None and not self._unverified(result):  # done before the interrupt: keep it
                    self._commit(spec, result)
                else:
                    self._record(spec, None, "interrupted", "interrupted by the user", started.get(spec.key),
                                 (self._worker(spec) or {}).get("pid"))
            raise
        return [outcomes[s.key] for s in order]

    @staticmethod
    def _followed(follow: Follow | None, outcome: Outcome, order: list[JobSpec]) -> list[JobSpec]:
        made = follow(outcome) if follow is not None else None
        nxt = [] if made is None else [made] if isinstance(made, JobSpec) else list(made)
        order.extend(nxt)
        return nxt

    def _poll_progress(self, running: Iterable[JobSpec], done: int, total: int) -> None:
        """Report what running jobs wrote to ``progress/<key>.json`` (steps done, recent success)."""
        for spec in running:
            path = spec.progress_file
            try:
                text = path.read_text()
            except OSError:
                continue
            if text != self._progress.get(spec.key):
                self._progress[spec.key] = text
                try:
                    record = json.loads(text)
                except ValueError:
                    continue
                self._event("progress", Outcome(spec, False, record), done, total)

    def _unverified(self, result: JobResult) -> str:
        """'' when every payload a job reports may be committed (remotely: each object verified)."""
        assert result.ref is not None
        return next((bad for ref in (*result.companions, result.ref) if (bad := self.store.written(ref))), "")

    def _submit(self, spec: JobSpec, futures: dict[Future, JobSpec]) -> None:
        executor = self._executor()
        self._queued[spec.key] = time.time()
        # workers of a remote store fetch the inputs, run in a local scratch, upload the outputs
        args: tuple[Any, ...] = (execute_staged, spec, self.store.objects.url) if self.store.objects.remote else (
            execute, spec)
        if not isinstance(executor, ProcessPoolExecutor):
            futures[executor.submit(*args)] = spec
            return
        with contextlib.suppress(OSError):  # an earlier attempt's: what is there from now on is this one's
            worker_file(spec).unlink(missing_ok=True)
        if self._deaths is None or self._deaths.pool is not executor:
            self._deaths = WorkerDeaths(executor)
        fut = executor.submit(tracked, *args)
        fut.add_done_callback(self._deaths)
        futures[fut] = spec

    def _worker(self, spec: JobSpec) -> dict[str, Any] | None:
        """What the pool worker running this attempt of ``spec`` said of itself (pid, since), if it did."""
        try:
            said = json.loads(worker_file(spec).read_text())
        except (OSError, ValueError):
            return None
        ok = isinstance(said, dict) and isinstance(said.get("pid"), int) and said.get("attempt") == spec.attempt
        return said if ok else None

    def _event(self, what: str, outcome: Outcome, done: int, total: int) -> None:
        if self.on_event is not None:
            self.on_event(what, outcome, done, total)

    def _retry(self, spec: JobSpec, error: str, futures: dict[Future, JobSpec]) -> None:
        if spec.attempt >= self.max_attempts or NO_SPACE in error or "database or disk is full" in error:
            raise JobFailed(spec, error)  # a full disk fails every attempt: no retries
        spec.attempt += 1
        self._submit(spec, futures)

    def _restart_pool(self, culprits: list[JobSpec], futures: dict[Future, JobSpec], started: dict[str, float],
                      error: str) -> None:
        """Jobs past ``--job-timeout``: a pool worker cannot be stopped alone, so the pool is rebuilt, the
        culprits retried and the rest resubmitted without using an attempt. On Dask only the culprits'
        tasks are stopped (their workers restarted); the rest run on. (A dead worker: ``_pool_broke``.)"""
        if isinstance(self.executor, DaskExecutor):
            lost = [f for f, sp in futures.items() if sp in culprits]
            self.executor.abandon(lost)
            for f in lost:
                futures.pop(f)
            log.warning("%s: %s; their Dask workers are restarted",
                        ", ".join(f"{c.kind} {c.edge}".strip() for c in culprits), error)
            for spec in culprits:
                self._record(spec, None, "failed", error, started.pop(spec.key, None))
                self._retry(spec, error, futures)
            return
        others = [sp for sp in futures.values() if all(sp is not c for c in culprits)]
        futures.clear()
        self._stop_pool()
        names = ", ".join(f"{c.kind} {c.edge}".strip() for c in culprits)
        log.warning("%s: %s; rebuilding the process pool", names, error)
        self._requeue([(c, (self._worker(c) or {}).get("pid")) for c in culprits], others, futures, started, error,
                      f"interrupted: the process pool was rebuilt ({names}: {error}); requeued without using an "
                      "attempt")

    def _stop_pool(self) -> None:
        """End the process pool and reap its workers (their exit codes are then known)."""
        terminate_workers(self.executor)
        if self.executor is not None:
            self.executor.shutdown(wait=True, cancel_futures=True)
            self.executor = None

    def _pool_broke(self, futures: dict[Future, JobSpec], started: dict[str, float]) -> None:
        """A worker process died, and the pool failed every job in flight (``BrokenProcessPool``): charge
        an attempt to the job that ran in the dead worker only, known by the pid it reported (``tracked``);
        the others are interrupted and requeued without using one. When the dead worker ran no job that
        said so (it died between jobs, or before the job began), none is charged: never a wrong one."""
        pool = self.executor
        processes = dict(getattr(pool, "_processes", None) or {})  # pid -> process; shutdown drops it
        # Join the pool's thread before reading anything: it fails the futures one by one (their callbacks
        # record the dead workers) and then ends and reaps the rest. A fork-server worker's exit status is
        # read from a pipe once, so a second thread polling it meanwhile reads EOF, "exit status 255".
        if pool is not None:
            pool.shutdown(wait=True, cancel_futures=True)
        deaths = self._deaths.dead if self._deaths is not None and self._deaths.pool is pool else None
        self._stop_pool()
        broken = {f: futures.pop(f) for f in list(futures) if not f.done() or broke(f)}
        if deaths is None:  # no callback saw the break: the workers the pool did not end itself (SIGTERM)
            deaths = {pid for pid, proc in processes.items() if proc.exitcode not in (None, -signal.SIGTERM)}
        ran = {id(spec): (self._worker(spec) or {}).get("pid") for spec in broken.values()}
        culprits = [(spec, ran[id(spec)]) for spec in broken.values() if ran[id(spec)] in deaths]
        others = [spec for spec in broken.values() if ran[id(spec)] not in deaths]
        how = ", ".join(f"worker process {pid} {how_it_died(processes[pid].exitcode if pid in processes else None)}"
                        for pid in sorted(deaths)) or "a worker process died"
        error = f"{how} (BrokenProcessPool)"
        if culprits:
            names = ", ".join(f"{c.kind} {c.edge}".strip() for c, _ in culprits)
            log.warning("%s: %s; rebuilding the process pool (%d other jobs requeued without using an attempt)",
                        names, error, len(others))
            why = f"interrupted: {how} running {names} (BrokenProcessPool); requeued without using an attempt"
        else:
            log.warning("%s, running no job known by name; rebuilding the process pool (%d jobs requeued without "
                        "using an attempt)", error, len(others))
            why = (f"interrupted: {how} (BrokenProcessPool), and which job it ran is not known; requeued without "
                   "using an attempt")
        self._requeue(culprits, others, futures, started, error, why)

    def _requeue(self, charged: list[tuple[JobSpec, int | None]], others: list[JobSpec],
                 futures: dict[Future, JobSpec], started: dict[str, float], error: str, why: str) -> None:
        """After the pool was rebuilt: retry the ``charged`` jobs (with the pid each died in) as failed
        attempts, and resubmit the ``others`` as they were; those that had begun get an interrupted row."""
        for spec in others:
            since = started.pop(spec.key, None)
            said = self._worker(spec)
            if said is not None:  # it had begun in a worker (a future handed to the pool may still be queued)
                self._record(spec, None, "interrupted", why, said.get("since") or since, said["pid"])
        for spec, pid in charged:
            self._record(spec, None, "failed", error, started.pop(spec.key, None), pid)
            self._retry(spec, error, futures)
        for spec in others:
            self._submit(spec, futures)


# the executors live in ``executors``, ``dask_executor`` and ``staging``; imported from here too
__all__ = ["DaskExecutor", "InlineExecutor", "JobFailed", "Outcome", "Scheduler", "check_dask", "connect_dask",
           "default_workers", "execute_staged", "process_pool", "terminate_workers"]
