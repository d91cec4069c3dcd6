"""Where jobs run: a local process pool (forkserver start method, safe with torch and MuJoCo; one
BLAS/torch thread per worker) or ``InlineExecutor`` (every job in the calling process), and how the
coordinator tells which worker ran which job when a worker dies."""

from __future__ import annotations

import contextlib
import ctypes
import json
import multiprocessing as mp
import multiprocessing.connection
import multiprocessing.forkserver
import os
import select
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator
from concurrent.futures import Executor, Future, ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from pathlib import Path
from types import FrameType
from typing import Any

from avi_orch.stages import JobResult, JobSpec
from avi_orch.store.lease import pid_alive

THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS",
               "VECLIB_MAXIMUM_THREADS")


# Imported once by the pool's fork server, before any thread starts, and inherited by every worker
# it forks: torch alone costs a spawned worker some 1.5 s of CPU. Third-party modules only: avi_orch
# and the plug-ins are imported afresh by each worker, so a worker runs the code its job's key hashed.
PRELOAD = ("numpy", "torch", "pandas", "pyarrow.parquet", "mujoco", "numba", "gymnasium")


def init_worker(coordinator: int, environ: dict[str, str]) -> None:
    """Worker set-up: the coordinator's environment as it is now, one BLAS and one torch thread, no
    SIGINT, and exit when the coordinator dies.

    The fork server was started with the environment of the first pool; a later pool's workers get
    today's (an ``AWS_*`` set since, say). Ctrl-C reaches the whole process group; the coordinator
    alone decides what stops. A coordinator killed with SIGKILL cannot clean up, so each worker
    watches it and exits on its own instead of living on as an orphan (the fork server lives as long
    as its workers do, so watching the parent would not do).
    """
    os.environ.clear()
    os.environ.update(environ)
    for var in THREAD_VARS:
        os.environ[var] = "1"
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})  # blocked since the start (_WorkerProcess)
    import torch

    torch.set_num_threads(1)
    threading.Thread(target=_exit_with, args=(coordinator,), daemon=True).start()


def _exit_with(pid: int) -> None:
    """End this process when process ``pid`` ends: a pidfd turns readable when it exits, zombie or not;
    where there is none, poll."""
    try:
        fd = os.pidfd_open(pid)
    except ProcessLookupError:
        os._exit(1)
    except (AttributeError, OSError):  # no pidfd_open (not Linux, or a kernel before 5.3)
        while pid_alive(pid):
            time.sleep(0.5)
        os._exit(1)
    select.select([fd], [], [])
    os._exit(1)


def interrupt(signum: int, frame: FrameType | None) -> None:
    """SIGINT and SIGTERM in a process that runs jobs itself (``--workers 0``, the coordinator):
    ``KeyboardInterrupt``, so the run is marked interrupted and resumes, but never inside
    ``ctypes.cast``.

    numba unboxes a kernel's ``np.random.Generator`` argument (ARS's normals, the compiled TD3
    engine) with three calls of ``ctypes.cast``, and it does not check what they return. An
    exception raised in one crashed the process with SIGSEGV (2 in 200 SIGTERMs of an inline
    ARS run; tests/test_executors.py makes it certain). The signal is sent again a millisecond later,
    once the cast has returned. Inside means any cast frame on the stack, not only the innermost: a
    handler that looked at the innermost alone raised in what a wrapped cast called (the test's, under
    load)."""
    if _inside_cast(frame):
        threading.Timer(0.001, os.kill, (os.getpid(), signum)).start()
        return
    raise KeyboardInterrupt


_CAST_CODE = ctypes.cast.__code__  # the library's, in case something wraps ctypes.cast later


def _inside_cast(frame: FrameType | None) -> bool:
    codes = (_CAST_CODE, getattr(ctypes.cast, "__code__", None))
    while frame is not None:
        if frame.f_code in codes:
            return True
        frame = frame.f_back
    return False


@contextlib.contextmanager
def interrupts(*signums: int) -> Iterator[None]:
    """``interrupt`` handles ``signums`` for the block, then the handlers before it are back; nothing
    outside the main thread, where Python runs no signal handler."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = {s: signal.signal(s, interrupt) for s in signums}
    try:
        yield
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)


class InlineExecutor(Executor):
    """Runs each job in the calling process at submit time (``--workers 0``).

    Torch is pinned to one thread here too, as in a worker: the jobs' small batches gain nothing
    from more, and spare threads spinning against busy cores made a TD3 update 30x slower.
    """

    def __init__(self) -> None:
        pin_torch_threads()

    def submit(self, fn: Callable[..., Any], /, *args: Any, **kwargs: Any) -> Future:
        """Run ``fn`` now. Ctrl-C and SIGTERM (``KeyboardInterrupt``) stop it at once and propagate:
        they are not a job's failure."""
        future: Future = Future()
        try:
            future.set_result(fn(*args, **kwargs))
        except Exception as exc:
            future.set_exception(exc)
        return future


class _WorkerProcess(mp.context.ForkServerProcess):
    """A worker that starts with SIGINT blocked: a Ctrl-C that reached a worker still importing printed
    a stray traceback. The fork server is started by the first ``start``, inside this block, and the
    signal mask survives fork and exec, so no worker can see SIGINT until ``init_worker`` ignores it
    and unblocks it (a pending one is then discarded). Blocking, not ignoring, in the coordinator: a
    Ctrl-C during the start stays pending there and is handled after."""

    def start(self) -> None:
        previous = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
        try:
            with _main_hidden():
                try:
                    super().start()
                except (ConnectionRefusedError, FileNotFoundError):
                    # The fork server died (killed, or out of memory) but was not yet a zombie when
                    # ``ensure_running`` looked, so it was taken for alive; once it is, it is restarted.
                    _await_fork_server_exit()
                    super().start()
        finally:
            signal.pthread_sigmask(signal.SIG_SETMASK, previous)


def _await_fork_server_exit(timeout: float = 10.0) -> None:
    """Wait until the fork server has exited, without reaping it: ``ensure_running`` reaps it and
    starts another."""
    pid = mp.forkserver._forkserver._forkserver_pid
    deadline = time.monotonic() + timeout
    while pid is not None and time.monotonic() < deadline:
        try:
            if os.waitid(os.P_PID, pid, os.WEXITED | os.WNOHANG | os.WNOWAIT) is not None:
                return
        except ChildProcessError:  # reaped already
            return
        time.sleep(0.05)


@contextlib.contextmanager
def _main_hidden() -> Iterator[None]:
    """Hide the coordinator's ``__main__`` while a worker is started. The worker would import it again
    (as ``__mp_main__``), which runs a script's top level again, and a script that calls
    ``avi_orch.run`` without an ``if __name__ == "__main__"`` guard would start a pool in every
    worker. Workers run avi_orch's jobs, whose functions and plug-ins they import by module name."""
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


class _ForkServerContext(mp.context.ForkServerContext):
    Process = _WorkerProcess


def process_pool(workers: int) -> ProcessPoolExecutor:
    # The fork server inherits the environment when it starts, before it imports numpy and torch.
    for var in THREAD_VARS:
        os.environ[var] = "1"
    context = _ForkServerContext()
    context.set_forkserver_preload(list(PRELOAD))
    return ProcessPoolExecutor(max_workers=workers, mp_context=context, initializer=init_worker,
                               initargs=(os.getpid(), dict(os.environ)))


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


def tracked(fn: Callable[..., JobResult], spec: JobSpec, *args: Any) -> JobResult:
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


def broke(fut: Future) -> bool:
    return fut.done() and not fut.cancelled() and isinstance(fut.exception(), BrokenProcessPool)


class WorkerDeaths:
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
        if self.dead is not None or threading.get_ident() == self.scheduler_thread or not broke(fut):
            return
        processes = list((getattr(self.pool, "_processes", None) or {}).items())
        try:
            ended = set(mp.connection.wait([proc.sentinel for _, proc in processes], timeout=0))
        except (OSError, ValueError):  # a process object already closed: say nothing rather than guess
            return
        self.dead = {pid for pid, proc in processes if proc.sentinel in ended}


def how_it_died(exitcode: int | None) -> str:
    """How a worker process ended, for the job log (``killed by SIGKILL``, ``exit status 1``)."""
    if exitcode is None:
        return "exit status unknown"
    if exitcode < 0:
        with contextlib.suppress(ValueError):
            return f"killed by {signal.Signals(-exitcode).name}"
    return f"exit status {exitcode}"




def pin_torch_threads() -> None:
    import torch

    torch.set_num_threads(1)


def default_workers() -> int:
    return max(1, len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1)

