"""Running jobs: executors and the scheduler that skips, submits, retries and records them.

The executor is any ``concurrent.futures.Executor``: a local process pool by
default (spawn start method, safe with torch and MuJoCo; one BLAS/torch thread
per worker), ``InlineExecutor`` for debugging, or a Dask client's executor.

A job is done when its output artifact exists in the catalog and its checksum
verifies (Luigi's "complete" rule); such a job is not run again, which is also
how a resumed run skips finished work and how a run reuses another's options.
"""

from __future__ import annotations

import json
import logging
import multiprocessing as mp
import os
import signal
import threading
import time
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import FIRST_COMPLETED, Executor, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from typing import Any

from avi_orch.keys import companion_identity
from avi_orch.stages import STAGES, JobResult, JobSpec, execute
from avi_orch.store import PRUNED, ArtifactRef, Store, StoreError
from avi_orch.store.payloads import NO_SPACE

log = logging.getLogger("avi_orch")
THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS",
               "VECLIB_MAXIMUM_THREADS")


def init_worker(parent: int) -> None:
    """Worker set-up: one BLAS and one torch thread, no SIGINT, and exit when the coordinator dies.

    Ctrl-C reaches the whole process group; the coordinator alone decides what
    stops. A coordinator killed with SIGKILL cannot clean up, so each worker
    watches its parent and exits on its own instead of living on as an orphan.
    """
    for var in THREAD_VARS:
        os.environ[var] = "1"
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    import torch

    torch.set_num_threads(1)

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(0.5)
        os._exit(1)

    threading.Thread(target=watch, daemon=True).start()


class InlineExecutor(Executor):
    """Runs each job in the calling process at submit time (``--workers 0``).

    Torch is pinned to one thread here too, as in a worker: the jobs' small batches gain nothing
    from more, and spare threads spinning against busy cores made a TD3 update 30x slower.
    """

    def __init__(self) -> None:
        _pin_torch_threads()

    def submit(self, fn: Callable[..., Any], /, *args: Any, **kwargs: Any) -> Future:
        """Run ``fn`` now. Ctrl-C and SIGTERM (``KeyboardInterrupt``) stop it at once and propagate:
        they are not a job's failure."""
        future: Future = Future()
        try:
            future.set_result(fn(*args, **kwargs))
        except Exception as exc:
            future.set_exception(exc)
        return future


def process_pool(workers: int) -> ProcessPoolExecutor:
    # Children inherit the environment at spawn, before they import numpy.
    for var in THREAD_VARS:
        os.environ[var] = "1"
    return ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn"), initializer=init_worker,
                               initargs=(os.getpid(),))


def terminate_workers(executor: Executor | None) -> None:
    """Kill a process pool's workers now (they keep within-job checkpoints) and reap them."""
    processes = getattr(executor, "_processes", None) or {}
    for proc in list(processes.values()):
        proc.terminate()
    for proc in list(processes.values()):
        proc.join(timeout=5)


class DaskExecutor(Executor):
    """Jobs on a Dask ``distributed`` cluster, through the client's ``concurrent.futures`` executor.

    The store must be on a filesystem every Dask worker sees at the same path.
    Dask's nannies already start workers with one BLAS thread; torch is pinned
    here. Per-job timeouts are not applied on Dask (its futures do not report
    when they start running).
    """

    def __init__(self, address: str | Any) -> None:
        from distributed import Client

        self.owns_client = isinstance(address, str)
        self.client = Client(address) if self.owns_client else address
        self.client.run(_pin_torch_threads)
        self._executor = self.client.get_executor(pure=False)  # attempts of one job are distinct tasks

    def submit(self, fn: Callable[..., Any], /, *args: Any, **kwargs: Any) -> Future:
        return self._executor.submit(fn, *args, **kwargs)

    def shutdown(self, wait: bool = True, *, cancel_futures: bool = False) -> None:
        self._executor.shutdown(wait=wait and not cancel_futures)
        if self.owns_client:
            self.client.close()


def _pin_torch_threads() -> None:
    import torch

    torch.set_num_threads(1)


def default_workers() -> int:
    return max(1, len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1)


def _input_refs(spec: JobSpec) -> list[ArtifactRef]:
    return [ref for value in spec.inputs.values() for ref in (value if isinstance(value, list) else [value])
            if ref is not None]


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


class Scheduler:
    """Runs batches of independent jobs for one run and records everything in the store.

    Only this (coordinating) process writes the catalog and the job log;
    workers write payloads and return metadata.
    """

    def __init__(self, store: Store, run: str, executor_factory: Callable[[], Executor], max_attempts: int = 3,
                 clock_offset: float = 0.0, on_event: Callable[[str, Outcome, int, int], None] | None = None,
                 job_timeout: float | None = None, checkpoint_every: int = 50, owns_executor: bool = True,
                 checkpoint_steps: int = 10_000) -> None:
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

    def wall(self) -> float:
        return time.time() - self.t0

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

    def _record(self, spec: JobSpec, result: JobResult | None, status: str, error: str = "",
                start: float | None = None) -> None:
        start = result.start if result else (start or time.time())
        end = result.end if result else time.time()
        self.store.log_job(self.run, {
            "run": self.run, "key": spec.key, "kind": spec.kind, "edge": spec.edge, "round": spec.round,
            "status": status, "attempt": spec.attempt, "start": start, "end": end, "seconds": end - start,
            "samples": int(result.meta.get("samples", 0)) if result and status == "done" else 0,
            "worker_pid": result.pid if result else -1, "error": error[-4000:],
        })

    def _commit(self, spec: JobSpec, result: JobResult) -> None:
        assert result.ref is not None
        parents = [ref.key for ref in _input_refs(spec)]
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
                  "since": started.get(sp.key)} for sp in futures.values()]
        tmp = self.state_file.with_suffix(".tmp")
        try:
            tmp.write_text(json.dumps(state))
            os.replace(tmp, self.state_file)
        except OSError:  # a full disk: the file only shows what runs, so drop it rather than leave half of it
            tmp.unlink(missing_ok=True)
            raise

    def run_batch(self, specs: Sequence[JobSpec]) -> list[Outcome]:
        """Run independent jobs; returns their outcomes in input order (cached ones included)."""
        outcomes: dict[str, Outcome] = {}
        pending: list[JobSpec] = []
        for spec in specs:
            if (meta := self._cached(spec)) is not None:
                outcomes[spec.key] = Outcome(spec, True, meta)
                self._event("cached", outcomes[spec.key], len(outcomes), len(specs))
            else:
                for ref in _input_refs(spec):
                    if ref.format == PRUNED:
                        raise StoreError(f"job {spec.kind} {spec.edge} (round {spec.round}) needs {ref.kind} "
                                         f"{ref.key}, which 'avi-orch gc --replays' removed; start a new run "
                                         "(--name) to train from scratch")
                spec.checkpoint_every, spec.checkpoint_steps = self.checkpoint_every, self.checkpoint_steps
                pending.append(spec)
        futures: dict[Future, JobSpec] = {}
        started: dict[str, float] = {}
        try:
            for spec in pending:
                self._submit(spec, futures)
            while futures:
                self._write_state(futures, started)
                done, _ = wait(futures, timeout=1.0, return_when=FIRST_COMPLETED)
                now = time.time()
                for fut, spec in futures.items():
                    if spec.key not in started and fut.running():
                        started[spec.key] = now
                self._poll_progress(futures.values(), len(outcomes), len(specs))
                if not done and self.job_timeout:
                    late = [sp for f, sp in futures.items() if now - started.get(sp.key, now) > self.job_timeout]
                    if late:
                        self._restart_pool(late, futures, started, f"timed out after {self.job_timeout:g} s")
                    continue
                for fut in done:
                    spec = futures.pop(fut)
                    try:
                        result = fut.result()
                    except BrokenProcessPool:
                        self._restart_pool([spec], futures, started, "worker process died (BrokenProcessPool)")
                        break
                    except Exception as exc:  # e.g. a Dask worker lost with the job (KilledWorker)
                        started.pop(spec.key, None)
                        self._record(spec, None, "failed", f"{type(exc).__name__}: {exc}")
                        self._retry(spec, f"{type(exc).__name__}: {exc}", futures)
                        continue
                    started.pop(spec.key, None)
                    if result.ref is None:
                        self._record(spec, result, "failed", result.error)
                        self._retry(spec, result.error, futures)
                        continue
                    self._commit(spec, result)
                    outcomes[spec.key] = Outcome(spec, False, result.meta)
                    self._event("done", outcomes[spec.key], len(outcomes), len(specs))
        except KeyboardInterrupt:
            terminate_workers(self.executor)
            for fut, spec in futures.items():
                result = _finished(fut)
                if result is not None:  # done before the interrupt (inline jobs, or not yet collected): keep it
                    self._commit(spec, result)
                else:
                    self._record(spec, None, "interrupted", "interrupted by the user", started.get(spec.key))
            raise
        return [outcomes[s.key] for s in specs]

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

    def _submit(self, spec: JobSpec, futures: dict[Future, JobSpec]) -> None:
        futures[self._executor().submit(execute, spec)] = spec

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
        """A dead or stuck worker breaks the pool: rebuild it, retry the culprits, resubmit the rest."""
        others = [sp for sp in futures.values() if sp not in culprits]
        futures.clear()
        terminate_workers(self.executor)
        if self.executor is not None:
            self.executor.shutdown(wait=True, cancel_futures=True)
            self.executor = None
        log.warning("%s: %s; rebuilding the process pool", ", ".join(f"{c.kind} {c.edge}".strip() for c in culprits),
                    error)
        for spec in culprits:
            self._record(spec, None, "failed", error, started.pop(spec.key, None))
            self._retry(spec, error, futures)
        for spec in others:
            started.pop(spec.key, None)
            self._submit(spec, futures)
