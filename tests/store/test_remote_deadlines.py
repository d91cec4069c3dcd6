"""A remote store that stops answering: every call has a deadline (AVI_ORCH_STORE_TIMEOUT, 2 s here),
after which it is StoreUnavailable with one line; the lease keeps renewing while another call hangs,
and a dead endpoint costs its renewal thread one warning per renewal, not a hang. The endpoint dies
on loopback: a socket that listens but never answers, or a relay to moto's server that stops."""

import json
import logging
import os
import socket
import subprocess
import threading
import time
from pathlib import Path
from urllib.parse import urlsplit

import pytest
import s3fs

from avi_orch.store import Store, StoreUnavailable
from avi_orch.store import remote as store_remote
from avi_orch.store.objects import LEASE, CoordinatorLease, open_objects
from avi_orch.store.remote import RemoteObjects

from ..test_hostile_input import one_line_error, slow_task
from ..test_resume import cli, run_cli, wait_for

pytestmark = pytest.mark.fault  # the whole module (see pyproject's markers)

DEADLINE = 2.0
MARGIN = 3.0  # thread start, a loaded machine


@pytest.fixture
def silent():
    """An endpoint that takes connections (the kernel's backlog) and never answers: a hung S3."""
    server = socket.create_server(("127.0.0.1", 0), backlog=64)
    try:
        yield f"http://127.0.0.1:{server.getsockname()[1]}"
    finally:
        server.close()


class Relay:
    """A TCP relay to moto's server that can stop answering, as a dead endpoint does: while ``frozen``
    is set it holds every byte, on connections old (kept alive by s3fs) and new."""

    def __init__(self, target: str) -> None:
        parts = urlsplit(target)
        self.target = (parts.hostname, parts.port)
        self.server = socket.create_server(("127.0.0.1", 0))
        self.url = f"http://127.0.0.1:{self.server.getsockname()[1]}"
        self.frozen = threading.Event()
        self.closed = threading.Event()
        threading.Thread(target=self._accept, daemon=True).start()

    def _accept(self) -> None:
        while True:
            try:
                client, _ = self.server.accept()
            except OSError:
                return
            upstream = socket.create_connection(self.target)
            for src, dst in ((client, upstream), (upstream, client)):
                threading.Thread(target=self._pump, args=(src, dst), daemon=True).start()

    def _pump(self, src: socket.socket, dst: socket.socket) -> None:
        try:
            while data := src.recv(65536):
                while self.frozen.is_set() and not self.closed.is_set():
                    time.sleep(0.02)
                dst.sendall(data)
        except OSError:
            pass
        finally:
            for s in (src, dst):
                s.close()

    def close(self) -> None:
        self.closed.set()
        self.server.close()


def fresh_filesystems() -> None:
    """Forget the opened stores and s3fs's instances: the next open reads the endpoint and deadline anew."""
    store_remote._OPENED.clear()
    s3fs.S3FileSystem.clear_instance_cache()


@pytest.fixture
def endpoint(monkeypatch, s3_env):
    """``endpoint(url)``: this process's S3 calls go to ``url``, each with the test's deadline."""
    monkeypatch.setenv("AVI_ORCH_STORE_TIMEOUT", f"{DEADLINE:g}")

    def to(url: str) -> None:
        monkeypatch.setenv("AWS_ENDPOINT_URL", url)
        fresh_filesystems()

    yield to
    fresh_filesystems()


def test_a_store_that_does_not_answer_is_one_line_within_its_deadline(endpoint, silent):
    endpoint(silent)
    objects = open_objects("s3://some-bucket/store")
    assert objects.fs.config_kwargs["read_timeout"] == DEADLINE  # botocore's own timeouts, for abandoned calls
    assert objects.fs.config_kwargs["connect_timeout"] == DEADLINE
    for rel, call in (("runs/r/run.json", lambda: objects.read("runs/r/run.json")),
                      ("objects/adp/aa/x.json", lambda: objects.write("objects/adp/aa/x.json", b"{}")),
                      ("runs/*/run.json", lambda: objects.list("runs/*/run.json"))):
        t0 = time.monotonic()
        with pytest.raises(StoreUnavailable) as failed:
            call()
        took = time.monotonic() - t0
        assert DEADLINE <= took < DEADLINE + MARGIN, (rel, took)
        message = str(failed.value)
        assert "\n" not in message and message.startswith(
            f"the store s3://some-bucket/store: {rel}: no answer within {DEADLINE:g} s (a network outage"), message


def test_any_backend_gets_the_deadline_and_a_transfer_that_moves_is_not_cut(monkeypatch, tmp_path):
    monkeypatch.setenv("AVI_ORCH_STORE_TIMEOUT", "0.5")
    fresh_filesystems()
    objects = open_objects("memory://deadlines/store")  # fsspec's in-memory backend: no s3fs options
    objects.write("a.json", b"{}")
    release = threading.Event()
    real = objects.fs.cat_file
    objects.fs.cat_file = lambda *a, **k: release.wait() and real(*a, **k)  # a sync backend that hangs
    t0 = time.monotonic()
    with pytest.raises(StoreUnavailable, match=r"memory://deadlines/store: a\.json: no answer within 0\.5 s"):
        objects.read("a.json")
    assert time.monotonic() - t0 < 0.5 + MARGIN
    release.set()

    class Trickle:  # a download of 2 s that reports a chunk every 0.1 s: slow, but answering
        def get_file(self, rpath, lpath, callback):
            for _ in range(20):
                time.sleep(0.1)
                callback.relative_update(1024)
            Path(lpath).write_bytes(b"done")

    slow = RemoteObjects("memory://trickle", Trickle(), "trickle", seconds=0.5)
    slow.get_file("big.npz", tmp_path / "big.npz")
    assert (tmp_path / "big.npz").read_bytes() == b"done"
    fresh_filesystems()


def test_a_bad_deadline_setting_is_one_line(monkeypatch):
    monkeypatch.setenv("AVI_ORCH_STORE_TIMEOUT", "soon")
    out = run_cli("runs", "--store", "s3://some-bucket/store", env={**os.environ})
    assert "AVI_ORCH_STORE_TIMEOUT='soon'" in one_line_error(out)


def test_the_cli_on_a_store_that_stopped_answering_exits_1_with_one_line(bucket, tmp_path, s3_env, silent):
    url = f"s3://{bucket}/store"
    Store(url, catalog=tmp_path / "catalog").close()  # a store that worked
    env = {**os.environ, **s3_env, "AWS_ENDPOINT_URL": silent, "AVI_ORCH_STORE_TIMEOUT": f"{DEADLINE:g}"}
    t0 = time.monotonic()
    out = run_cli("runs", "--store", url, "--catalog", tmp_path / "catalog", env=env, timeout=60)
    line = one_line_error(out, code=1)
    assert time.monotonic() - t0 < 20
    assert f"the store {url}: " in line and f"no answer within {DEADLINE:g} s" in line, line
    assert "Traceback" not in out.stderr + out.stdout


def test_a_run_whose_store_stops_answering_ends_with_one_line_and_is_marked_interrupted(bucket, tmp_path, s3_env):
    relay = Relay(s3_env["AWS_ENDPOINT_URL"])
    url, catalog = f"s3://{bucket}/store", tmp_path / "catalog"
    env = {**os.environ, **s3_env, "AWS_ENDPOINT_URL": relay.url, "AVI_ORCH_STORE_TIMEOUT": f"{DEADLINE:g}"}
    try:
        proc = subprocess.Popen(cli("run", slow_task(tmp_path), "--store", url, "--catalog", catalog, "--name", "r",
                                    "--workers", "1"), env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                                text=True)
        wait_for(lambda: (catalog / "runs" / "r" / "running.json").exists(), proc, timeout=60)  # jobs run
        relay.frozen.set()
        t0 = time.monotonic()
        _, err = proc.communicate(timeout=60)
        took = time.monotonic() - t0
        lines = err.strip().splitlines()
        assert proc.returncode == 1 and lines[-1].startswith("avi-orch: error: the store "), err
        assert f"no answer within {DEADLINE:g} s" in lines[-1] and "'avi-orch resume r' goes on" in lines[-1]
        # the first call's deadline, then the clean-up's and the pool's shutdown: seconds, where a store
        # without deadlines held the run for minutes (20.5 s seen with two test suites on 2 cores)
        assert "Traceback" not in err and took < 40, (took, err)
        relay.frozen.clear()
        status = run_cli("status", "r", "--store", url, "--catalog", catalog, env=env, timeout=60)
        assert status.returncode == 0 and "status interrupted" in status.stdout, status.stdout + status.stderr
    finally:
        relay.close()


def test_the_lease_renews_while_a_call_hangs_and_warns_once_per_renewal_when_the_store_dies(
        bucket, tmp_path, s3_env, endpoint, caplog):
    relay = Relay(s3_env["AWS_ENDPOINT_URL"])
    direct = s3fs.S3FileSystem(skip_instance_cache=True)  # moto itself, past the relay
    lock = f"{bucket}/store/{LEASE}"
    hang = threading.Event()
    try:
        endpoint(relay.url)
        store = Store(f"s3://{bucket}/store", catalog=tmp_path / "catalog")
        lease = CoordinatorLease(store.objects, store.root, store.catalog_id, ttl=6.0)  # renewed every 1.5 s
        fs = store.objects.fs
        real_cat = fs.cat_file

        def cat_file(path, *args, **kwargs):  # one object whose read never returns, as on a hung connection
            if path.endswith("/hung.json"):
                hang.wait()
            return real_cat(path, *args, **kwargs)

        fs.cat_file = cat_file
        with lease.held():
            first = json.loads(direct.cat_file(lock))["renewed"]
            t0 = time.monotonic()
            for _ in range(2):  # 4 s of calls that hang, in this thread
                with pytest.raises(StoreUnavailable, match=r"hung\.json: no answer within 2 s"):
                    store.objects.read("hung.json")
            assert time.monotonic() - t0 < 2 * (DEADLINE + MARGIN)
            direct.invalidate_cache()
            assert json.loads(direct.cat_file(lock))["renewed"] > first  # renewed meanwhile, by its own thread
            # the endpoint stops answering: each renewal waits out its deadline and warns once; after the
            # lease's ttl without a renewal another coordinator may take it, so this one says it stopped
            caplog.clear()
            with caplog.at_level(logging.WARNING, logger="avi_orch"):
                relay.frozen.set()
                t0 = time.monotonic()
                while not lease.lost:
                    assert time.monotonic() - t0 < 15
                    time.sleep(0.1)
                lease._thread.join(timeout=5)
                assert not lease._thread.is_alive()
            warnings = [r.getMessage() for r in caplog.records if "renewing the lease" in r.getMessage()]
            assert 1 <= len(warnings) <= 3 and all("no answer within 2 s" in w and "\n" not in w for w in warnings)
            assert "could not renew its lease" in lease.lost and "stops writing the store" in lease.lost
            relay.frozen.clear()
        direct.invalidate_cache()
        assert not direct.exists(lock)  # released once the store answered again
    finally:
        hang.set()
        relay.close()
