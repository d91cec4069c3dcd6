"""The process pool: workers forked from a fork server started once per coordinator, which must not
pin them to the environment or the state of the first pool."""

import os
import signal
from multiprocessing import forkserver

from avi_orch.executors import process_pool


def test_a_later_pool_s_workers_see_the_environment_as_it_is_now(monkeypatch):
    with process_pool(1) as first:
        first_pid = first.submit(os.getpid).result(timeout=60)
        assert first.submit(os.getenv, "AVI_ORCH_TEST_SET_LATER").result(timeout=60) is None
    monkeypatch.setenv("AVI_ORCH_TEST_SET_LATER", "yes")  # set after the fork server started
    with process_pool(1) as second:
        assert second.submit(os.getenv, "AVI_ORCH_TEST_SET_LATER").result(timeout=60) == "yes"
        assert second.submit(os.getenv, "OMP_NUM_THREADS").result(timeout=60) == "1"
        assert second.submit(os.getpid).result(timeout=60) not in (first_pid, os.getpid())


def test_a_pool_starts_when_the_fork_server_died_but_was_taken_for_alive(monkeypatch):
    """The CI flake of test_killed_worker_is_retried: the fork server was killed, and ``ensure_running``
    looked before it was a zombie, took it for alive and connected to its closed socket."""
    with process_pool(1) as first:
        first.submit(os.getpid).result(timeout=60)
    server = forkserver._forkserver._forkserver_pid
    os.kill(server, signal.SIGKILL)
    os.waitid(os.P_PID, server, os.WEXITED | os.WNOWAIT)  # until it is a zombie, not reaped
    real_waitpid, looked = os.waitpid, []

    def still_running_once(pid, options):  # what ensure_running saw in the race
        if pid == server and not looked:
            looked.append(pid)
            return 0, 0
        return real_waitpid(pid, options)

    monkeypatch.setattr(os, "waitpid", still_running_once)
    with process_pool(1) as second:
        assert second.submit(os.getppid).result(timeout=60) != server
    assert looked == [server] and forkserver._forkserver._forkserver_pid != server
