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


SIGNAL_IN_CAST = """
import ctypes, os, signal, sys, time
import numpy as np
from avi_orch.executors import interrupt
from avi_orch.learners.sampling import standard_normal

rng, out = np.random.default_rng(0), np.empty(10)
standard_normal(rng, out)  # compiled, and its cache checked
raising = sys.argv[1] == "raising"
signal.signal(signal.SIGTERM, (lambda s, f: (_ for _ in ()).throw(KeyboardInterrupt())) if raising else interrupt)
real, sent = ctypes.cast, []

def cast_with_a_signal(obj, typ):  # numba calls ctypes.cast to unbox the Generator: a SIGTERM lands in it
    if not sent:
        sent.append(os.kill(os.getpid(), signal.SIGTERM))
        for _ in range(10_000):  # bytecode, so the handler runs here, inside the cast
            pass
    return real(obj, typ)

ctypes.cast = cast_with_a_signal
try:
    standard_normal(rng, out)
    time.sleep(5)  # the signal, sent again, lands here
    print("no interrupt")
except KeyboardInterrupt:
    print("interrupted after the kernel")
"""


def test_a_signal_inside_numbas_generator_unboxing_waits_instead_of_crashing(tmp_path):
    import subprocess
    import sys

    script = tmp_path / "cast.py"
    script.write_text(SIGNAL_IN_CAST)

    def run(mode):
        return subprocess.run([sys.executable, str(script), mode], capture_output=True, text=True, timeout=120)

    # what a handler that raises at once does there (the CLI's until 2026-12-24); if numba ever checks
    # the cast's result, this fails, and executors.interrupt's wait can go
    crashed = run("raising")
    assert crashed.returncode == -signal.SIGSEGV, (crashed.returncode, crashed.stdout, crashed.stderr)
    fixed = run("interrupt")
    assert fixed.returncode == 0 and fixed.stdout.strip() == "interrupted after the kernel", fixed.stderr


def test_interrupt_waits_in_any_cast_frame_on_the_stack_not_only_the_innermost(monkeypatch):
    """The numba test's wrapper calls the library's cast: a re-sent signal landing in that inner frame
    (it did once, under load) must wait too, or it raises inside the unboxing and the process crashes."""
    import ctypes
    import sys

    from avi_orch.executors import _inside_cast

    seen = {}
    real = ctypes.cast

    def probe(frame_of):  # what the handler would see, from inside a frame the wrapper called
        seen[frame_of] = _inside_cast(sys._getframe())

    def wrapper(obj, typ):
        probe("wrapper's callee")
        return real(obj, typ)

    monkeypatch.setattr(ctypes, "cast", wrapper)
    ctypes.cast(ctypes.c_void_p(0), ctypes.c_void_p)
    probe("outside")
    assert seen == {"wrapper's callee": True, "outside": False}
