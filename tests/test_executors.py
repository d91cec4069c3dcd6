"""The process pool: workers forked from a fork server started once per coordinator, which must not
pin them to the environment or the state of the first pool."""

import os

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
