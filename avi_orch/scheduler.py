"""Running jobs: executors and the scheduler that skips, submits, retries and records them.

The executor is any ``concurrent.futures.Executor``: a local process pool by
default (spawn start method, safe with torch and MuJoCo; one BLAS/torch thread
per worker), ``InlineExecutor`` for debugging, or ``DaskExecutor`` (a Dask
cluster: one task per attempt, the same retries and timeouts as the pool).
A job of a store on an object store runs through ``execute_staged``.

A job is done when its output artifact exists in the catalog and its checksum
verifies (Luigi's "complete" rule); such a job is not run again, which is also
how a resumed run skips finished work and how a run reuses another's options.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import logging
import multiprocessing as mp
import multiprocessing.connection
import os
import re
import shutil
import signal
import sys
import tempfile
import threading
import time
import traceback
from collections.abc import Callable, Iterable, Iterator, Sequence
from concurrent.futures import FIRST_COMPLETED, Executor, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from avi_orch.keys import companion_identity
from avi_orch.stages import STAGES, JobResult, JobSpec, execute
from avi_orch.store import PRUNED, ArtifactRef, Store, StoreError
from avi_orch.store.payloads import NO_SPACE, payload_path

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
    signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})  # blocked since the spawn (_WorkerProcess)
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


class _WorkerProcess(mp.context.SpawnProcess):
    """A spawned worker that starts with SIGINT blocked: a Ctrl-C that reached a worker still importing
    printed a stray traceback. The signal mask survives fork and exec, so the child cannot see SIGINT
    until ``init_worker`` ignores it and unblocks it (a pending one is then discarded). Blocking, not
    ignoring, in the coordinator: a Ctrl-C during the spawn stays pending there and is handled after."""

    def start(self) -> None:
        previous = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
        try:
            with _main_hidden():
                super().start()
        finally:
            signal.pthread_sigmask(signal.SIG_SETMASK, previous)


@contextlib.contextmanager
def _main_hidden() -> Iterator[None]:
    """Hide the coordinator's ``__main__`` while a worker is spawned. Spawn would import it again in
    the worker (as ``__mp_main__``), which runs a script's top level again, and a script that calls
    ``avi_orch.run`` without an ``if __name__ == "__main__"`` guard would start a pool in every worker.
    Workers run avi_orch's jobs, whose functions and plug-ins they import by module name."""
    main = sys.modules.get("__main__")
    if main is None:
        yield
        return
    saved = {name: main.__dict__[name] for name in ("__file__", "__spec__") if name in main.__dict__}
    main.__dict__.pop("__file__", None)
    main.__spec__ = None
    try:
        yield
    finally:
        main.__dict__.pop("__spec__", None)
        main.__dict__.update(saved)


class _SpawnContext(mp.context.SpawnContext):
    Process = _WorkerProcess


def process_pool(workers: int) -> ProcessPoolExecutor:
    # Children inherit the environment at spawn, before they import numpy.
    for var in THREAD_VARS:
        os.environ[var] = "1"
    return ProcessPoolExecutor(max_workers=workers, mp_context=_SpawnContext(), initializer=init_worker,
                               initargs=(os.getpid(),))


def terminate_workers(executor: Executor | None) -> None:
    """Kill a process pool's workers now (they keep within-job checkpoints) and reap them."""
    processes = getattr(executor, "_processes", None) or {}
    for proc in list(processes.values()):
        proc.terminate()
    for proc in list(processes.values()):
        proc.join(timeout=5)


WORKER_SUFFIX = ".worker"  # progress/<key>.worker: which pool worker runs the job (pid, attempt, since)


def worker_file(spec: JobSpec) -> Path:
    return spec.progress_file.with_suffix(WORKER_SUFFIX)


def _tracked(fn: Callable[..., JobResult], spec: JobSpec, *args: Any) -> JobResult:
    """A job in a pool worker: say which process runs it, then run it. A future says nothing of the
    worker it runs in, so this file is how the coordinator tells, when a worker dies and breaks the
    pool, which job died with it. A worker that dies leaves it; one that finishes removes it."""
    path = worker_file(spec)
    with contextlib.suppress(OSError):  # a folder it cannot write: the job runs, unattributed
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps({"pid": os.getpid(), "attempt": spec.attempt, "since": time.time()}))
    try:
        return fn(spec, *args)
    finally:
        with contextlib.suppress(OSError):
            path.unlink(missing_ok=True)


def _broke(fut: Future) -> bool:
    return fut.done() and not fut.cancelled() and isinstance(fut.exception(), BrokenProcessPool)


class _Deaths:
    """Which workers of a process pool were dead when it broke: the ones that broke it.

    A done-callback on each of its futures. The pool's own thread fails every future in flight with
    ``BrokenProcessPool`` and only then terminates the other workers (CPython's ``terminate_broken``),
    so the first such callback, run in that thread, sees only the workers that died on their own: those
    whose sentinel is ready, as the pool itself saw them (a dying process closes it before it can be
    reaped, so ``is_alive()`` may still say yes). Afterwards every worker is dead (the pool killed the
    rest), which is why a callback run later in the scheduler's thread (a future that broke before its
    callback was added) takes nothing."""

    def __init__(self, pool: Executor) -> None:
        self.pool, self.scheduler_thread = pool, threading.get_ident()
        self.dead: set[int] | None = None  # None: not seen

    def __call__(self, fut: Future) -> None:
        if self.dead is not None or threading.get_ident() == self.scheduler_thread or not _broke(fut):
            return
        processes = list((getattr(self.pool, "_processes", None) or {}).items())
        try:
            ended = set(mp.connection.wait([proc.sentinel for _, proc in processes], timeout=0))
        except (OSError, ValueError):  # a process object already closed: say nothing rather than guess
            return
        self.dead = {pid for pid, proc in processes if proc.sentinel in ended}


def _how(exitcode: int | None) -> str:
    """How a worker process ended, for the job log (``killed by SIGKILL``, ``exit status 1``)."""
    if exitcode is None:
        return "exit status unknown"
    if exitcode < 0:
        with contextlib.suppress(ValueError):
            return f"killed by {signal.Signals(-exitcode).name}"
    return f"exit status {exitcode}"


DASK_PROTOCOLS = ("tcp", "tls", "ws", "wss", "ucx", "inproc")
ADDRESS = re.compile(r"(?:(?P<proto>[a-z]+)://)?(?P<host>\[[0-9a-fA-F:.]+\]|[A-Za-z0-9_.-]+)(?::(?P<port>\d{1,5}))?")
STARTED = "avi-orch-started"  # the event topic a Dask task logs when it starts running


def check_dask(value: str) -> str:
    """'' when ``--dask`` names something to connect to (``local``, ``local:N``, an address, a
    scheduler file), else the one-line reason."""
    fix = "give tcp://HOST:PORT (see 'dask scheduler'), a scheduler file (.json) or local[:N]"
    if value == "local" or value.startswith("local:"):
        n = value[6:]
        if value != "local" and not (n.isdigit() and 1 <= int(n) <= 1024):
            return f"--dask {value}: the number of local workers must be a whole number from 1 to 1024, e.g. local:2"
    elif value.endswith(".json"):
        if not os.path.isfile(value):
            return f"--dask {value}: no scheduler file there; {fix}"
    else:
        m = ADDRESS.fullmatch(value)
        if m is None or (m["proto"] and m["proto"] not in DASK_PROTOCOLS) or (m["port"] and int(m["port"]) > 65535):
            return f"--dask {value}: not a Dask scheduler address; {fix}"
    try:
        import distributed  # noqa: F401
    except ImportError:
        return "--dask: the Dask cluster needs the distributed package; pip install 'avi-orch[distributed]'"
    return ""


def _on_dask(fn: Callable[..., Any], *args: Any) -> Any:
    """A job on a Dask worker: say it has started (the coordinator's timeout counts from then), run it."""
    try:
        from distributed import get_worker

        worker = get_worker()
        worker.log_event(STARTED, {"key": worker.get_current_task(), "worker": worker.address, "pid": os.getpid()})
    except Exception:  # not on a worker (tests that call it directly): nothing to report
        pass
    _pin_torch_threads()
    return fn(*args)


class DaskExecutor(Executor):
    """Jobs on a Dask ``distributed`` cluster: ``address`` (``tcp://host:port``), a scheduler file,
    ``local[:N]`` (a LocalCluster of N one-thread worker processes, started and stopped here, with its
    dashboard) or a ``Client``.

    Each attempt is one task, keyed ``<kind>-<store key>-a<attempt>`` with ``pure=False`` and
    ``retries=0``, so the run's attempt loop (``Scheduler``) is the only retry loop: the scheduler is
    told to give up a task at the first worker lost with it (``allowed_failures = 0``: a
    ``KilledWorker``, one attempt) and to hand a worker one task per thread (``WORKER_SATURATION =
    1``), so a task sent to a worker is a task running there. A task logs an event when it starts
    (``STARTED``); its future then reports ``running()``, which is when ``--job-timeout`` starts
    counting. ``abandon`` cancels timed-out tasks and restarts their workers (their nannies start new
    processes), as the local pool is rebuilt.
    """

    def __init__(self, address: str | Any) -> None:
        from distributed import Client

        self.cluster: Any = None
        self.owns_client = isinstance(address, str)
        if not self.owns_client:
            self.client = address
        elif address == "local" or address.startswith("local:"):
            from distributed import LocalCluster

            n = int(address[6:]) if address != "local" else default_workers()
            self.cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True, host="127.0.0.1",
                                        dashboard_address="127.0.0.1:0")
            self.client = Client(self.cluster)
        elif address.endswith(".json"):
            self.client = Client(scheduler_file=address)
        else:
            self.client = Client(address)
        self.address = address if isinstance(address, str) else self.client.scheduler.address
        self._lock = threading.Lock()
        self._futures: dict[str, tuple[Any, Future]] = {}  # dask key -> (dask future, our future)
        self._workers: dict[str, str] = {}  # dask key -> the worker it started on
        self._closed = False
        try:
            self.client.run(_pin_torch_threads)
            self.client.run_on_scheduler(_one_task_per_thread_no_rescheduling)
            self.client.subscribe_topic(STARTED, self._started)
        except BaseException:
            self.shutdown()
            raise

    @property
    def dashboard(self) -> str:
        return str(self.client.dashboard_link or "")

    def _started(self, event: tuple[float, dict[str, Any]]) -> None:
        """On the client's event loop: a task started on a worker."""
        msg = event[1]
        with self._lock:
            entry = self._futures.get(msg.get("key"))
            self._workers[msg.get("key")] = msg.get("worker", "")
        if entry is not None and not entry[1].done() and not entry[1].running():
            entry[1].set_running_or_notify_cancel()

    def submit(self, fn: Callable[..., Any], /, *args: Any, **kwargs: Any) -> Future:
        spec = args[0] if args and isinstance(args[0], JobSpec) else None
        key = f"{spec.kind}-{spec.key}-a{spec.attempt}" if spec else None
        dask_future = self.client.submit(_on_dask, fn, *args, key=key, pure=False, retries=0, **kwargs)
        ours: Future = Future()
        with self._lock:
            self._futures[dask_future.key] = (dask_future, ours)
            if dask_future.key in self._workers:  # its start event came first
                ours.set_running_or_notify_cancel()
        dask_future.add_done_callback(lambda f: self._finished(f, ours))
        return ours

    def _finished(self, dask_future: Any, ours: Future) -> None:
        with self._lock:
            self._futures.pop(dask_future.key, None)
        if ours.done():
            return
        if dask_future.cancelled():
            ours.cancel()
            ours.set_running_or_notify_cancel()  # wakes wait()
            return
        try:
            ours.set_result(dask_future.result())
        except BaseException as exc:  # KilledWorker (the worker died with it), CommClosedError, ...
            ours.set_exception(exc)

    def abandon(self, futures: Iterable[Future]) -> None:
        """Stop tasks for good: cancel them and restart the workers they run on (a Dask task cannot be
        interrupted inside its worker)."""
        wanted = set(map(id, futures))
        with self._lock:
            found = [(k, f) for k, (f, ours) in self._futures.items() if id(ours) in wanted]
            workers = sorted({self._workers[k] for k, _ in found if self._workers.get(k)})
        self.client.cancel([f for _, f in found], force=True)
        if workers:
            try:
                self.client.restart_workers(workers, timeout=60, raise_for_error=False)
            except Exception as exc:  # no nanny: the stuck job keeps its worker until it returns
                log.warning("could not restart Dask worker(s) %s: %s", ", ".join(workers), exc)

    def shutdown(self, wait: bool = True, *, cancel_futures: bool = False) -> None:
        if self._closed:
            return
        self._closed = True
        with self._lock:
            running = [f for f, _ in self._futures.values()]
        try:
            if cancel_futures and running:
                with self._lock:
                    workers = sorted({self._workers[f.key] for f in running if self._workers.get(f.key)})
                self.client.cancel(running, force=True)
                if workers and self.owns_client and self.cluster is None:  # our jobs' workers, not the cluster
                    self.client.restart_workers(workers, timeout=30, raise_for_error=False)
            with contextlib.suppress(Exception):
                self.client.unsubscribe_topic(STARTED)
        finally:
            if self.owns_client:
                self.client.close()
            if self.cluster is not None:
                self.cluster.close()


def _one_task_per_thread_no_rescheduling(dask_scheduler: Any) -> None:
    """On the Dask scheduler: a task whose worker dies fails at once (the run retries it, as one attempt),
    and a worker gets no more tasks than threads (a task sent is a task running)."""
    dask_scheduler.allowed_failures = 0
    dask_scheduler.WORKER_SATURATION = 1.0


def connect_dask(address: str) -> DaskExecutor:
    """A Dask executor, or a ``ValueError`` with one line when nothing answers at ``address``."""
    problem = check_dask(address)
    if problem:
        raise ValueError(problem)
    try:
        return DaskExecutor(address)
    except (OSError, TimeoutError) as exc:
        why = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise ValueError(f"--dask {address}: no Dask scheduler answers there ({why[:160]}); start one with "
                         "'dask scheduler' (docs/DISTRIBUTED.md), or use --dask local") from None


def execute_staged(spec: JobSpec, url: str) -> JobResult:
    """A job of a remote store (an object store URL), in any worker: its inputs are fetched into a
    local scratch folder, the job runs there as on a local store (``execute``), and its payloads are
    uploaded under their final paths. Only keys and metadata go back to the coordinator, which
    verifies the uploaded objects before it commits them.

    The scratch is the coordinator's own catalog folder when this worker is on its machine (then the
    coordinator sees the job's progress and within-job checkpoints), else a folder in the temporary
    directory; a job's files live in ``staging/<pid>.<ns>`` there, with ``checkpoints`` and
    ``progress`` shared by the jobs of that machine."""
    from avi_orch.store.objects import open_objects

    start = time.time()
    base = Path(spec.root)
    if not (base.is_dir() and os.access(base, os.W_OK)):
        base = Path(tempfile.gettempdir()) / f"avi-orch-{os.getuid()}" / hashlib.sha256(url.encode()).hexdigest()[:16]
    staging = base / "staging"
    work = staging / f"{os.getpid()}.{time.monotonic_ns()}"
    try:
        _clean_staging(staging)
        for sub in ("checkpoints", "progress"):
            (base / sub).mkdir(parents=True, exist_ok=True)
        (work / "tmp").mkdir(parents=True)
        for sub in ("checkpoints", "progress"):
            (work / sub).symlink_to(base / sub, target_is_directory=True)
        objects = open_objects(url)
        for ref in _input_refs(spec):
            if ref.format != PRUNED:
                objects.get_file(ref.path, payload_path(work, ref))
        result = execute(dataclasses.replace(spec, root=str(work)))
        if result.ref is not None:
            for ref in (*result.companions, result.ref):  # straight to their final paths; the catalog commits
                objects.put_file(payload_path(work, ref), ref.path)
        return result
    except Exception:
        return JobResult(spec.key, None, {}, os.getpid(), start, time.time(), traceback.format_exc())
    finally:
        shutil.rmtree(work, ignore_errors=True)


def _clean_staging(staging: Path) -> None:
    """Remove the scratch of jobs whose worker died (its pid is in the name)."""
    for leftover in staging.glob("*.*") if staging.is_dir() else []:
        try:
            os.kill(int(leftover.name.split(".")[0]), 0)
        except ProcessLookupError:
            shutil.rmtree(leftover, ignore_errors=True)
        except (ValueError, PermissionError):
            pass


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


Follow = Callable[[Outcome], "JobSpec | Sequence[JobSpec] | None"]  # the jobs an outcome makes ready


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
        self._deaths: _Deaths | None = None  # the current process pool's dead workers, once it broke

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
                start: float | None = None, pid: int | None = None) -> None:
        """One row of the job log (``pid``: the worker's, when there is no result to say it)."""
        start = result.start if result else (start or time.time())
        end = result.end if result else time.time()
        self.store.log_job(self.run, {
            "run": self.run, "key": spec.key, "kind": spec.kind, "edge": spec.edge, "round": spec.round,
            "status": status, "attempt": spec.attempt, "start": start, "end": end, "seconds": end - start,
            "samples": int(result.meta.get("samples", 0)) if result and status == "done" else 0,
            "worker_pid": result.pid if result else -1 if pid is None else pid, "error": error[-4000:],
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
                  "since": started.get(sp.key), "pid": (self._worker(sp) or {}).get("pid")}
                 for sp in futures.values()]
        tmp = self.state_file.with_suffix(".tmp")
        try:
            tmp.write_text(json.dumps(state))
            os.replace(tmp, self.state_file)
        except OSError:  # a full disk: the file only shows what runs, so drop it rather than leave half of it
            tmp.unlink(missing_ok=True)
            raise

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
                    for ref in _input_refs(spec):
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
                if not done and self.job_timeout:
                    late = [sp for f, sp in futures.items() if now - started.get(sp.key, now) > self.job_timeout]
                    if late:
                        self._restart_pool(late, futures, started, f"timed out after {self.job_timeout:g} s")
                    continue
                if any(map(_broke, done)):  # a worker died: the pool fails every job in flight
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
        # workers of a remote store fetch the inputs, run in a local scratch, upload the outputs
        args: tuple[Any, ...] = (execute_staged, spec, self.store.objects.url) if self.store.objects.remote else (
            execute, spec)
        if not isinstance(executor, ProcessPoolExecutor):
            futures[executor.submit(*args)] = spec
            return
        with contextlib.suppress(OSError):  # an earlier attempt's: what is there from now on is this one's
            worker_file(spec).unlink(missing_ok=True)
        if self._deaths is None or self._deaths.pool is not executor:
            self._deaths = _Deaths(executor)
        fut = executor.submit(_tracked, *args)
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
        an attempt to the job that ran in the dead worker only, known by the pid it reported (``_tracked``);
        the others are interrupted and requeued without using one. When the dead worker ran no job that
        said so (it died between jobs, or before the job began), none is charged: never a wrong one."""
        processes = dict(getattr(self.executor, "_processes", None) or {})  # pid -> process; shutdown drops it
        deaths = self._deaths.dead if self._deaths is not None and self._deaths.pool is self.executor else None
        self._stop_pool()  # joins the pool's thread, which fails the futures one by one: now all are settled
        broken = {f: futures.pop(f) for f in list(futures) if not f.done() or _broke(f)}
        if deaths is None:  # no callback saw the break: the workers the pool did not end itself (SIGTERM)
            deaths = {pid for pid, proc in processes.items() if proc.exitcode not in (None, -signal.SIGTERM)}
        ran = {id(spec): (self._worker(spec) or {}).get("pid") for spec in broken.values()}
        culprits = [(spec, ran[id(spec)]) for spec in broken.values() if ran[id(spec)] in deaths]
        others = [spec for spec in broken.values() if ran[id(spec)] not in deaths]
        how = ", ".join(f"worker process {pid} {_how(processes[pid].exitcode if pid in processes else None)}"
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
