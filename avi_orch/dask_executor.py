"""``DaskExecutor``: the same jobs on a Dask cluster (one task per attempt, the same retries and
timeouts as the pool), and checking and connecting a ``--dask`` address."""

from __future__ import annotations

import contextlib
import logging
import os
import re
import threading
from collections.abc import Callable, Iterable
from concurrent.futures import Executor, Future
from typing import Any

from avi_orch.executors import default_workers, pin_torch_threads
from avi_orch.stages import JobSpec

log = logging.getLogger("avi_orch")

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
    pin_torch_threads()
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
            self.client.run(pin_torch_threads)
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


