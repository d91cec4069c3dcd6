"""The store on a second fsspec backend: S3, served on loopback by moto's server and reached through
s3fs. Payloads are written once under their final keys and committed by the catalog after the
coordinator verified them; checksums hold on read; a second coordinator is kept out by the lease."""

import json
import os
import signal
import socket
import subprocess
import time
from pathlib import Path

import pandas as pd
import pytest
import s3fs
import torch

from avi_orch import open_store
from avi_orch.store import ChecksumError, Store, StoreError, write_payload
from avi_orch.store import fsck as store_fsck
from avi_orch.store import rebuild as store_rebuild
from avi_orch.store.objects import LEASE, process_space

from ..test_hostile_input import one_line_error, slow_task
from ..test_resume import COLS, TINY, cli, run_cli

pytestmark = pytest.mark.fault  # the whole module (see pyproject's markers)


def s3(s3_env) -> s3fs.S3FileSystem:
    return s3fs.S3FileSystem(skip_instance_cache=True)


def tables(url: str, catalog: Path, run: str) -> dict[str, pd.DataFrame]:
    store = open_store(url, catalog=catalog)
    return {name: store.table(name, run=run)[cols].reset_index(drop=True) for name, cols in COLS.items()}


@pytest.fixture(scope="module")
def local_reference(tiny_reference):
    """The tables of the session's tiny run on a local store (the pool of two)."""
    store = open_store(tiny_reference, readonly=True)
    return {name: store.table(name, run="ref")[cols].reset_index(drop=True) for name, cols in COLS.items()}


def uploaded(store: Store, scratch: Path, kind: str, key: str, payload):
    """A worker's write: the payload made in a local scratch, uploaded under its final key."""
    ref = write_payload(scratch, kind, key, payload)
    store.objects.put_file(scratch / ref.path, ref.path)
    return ref


def test_a_payload_counts_only_once_its_object_checks_out_and_the_catalog_commits_it(bucket, tmp_path, s3_env):
    url = f"s3://{bucket}/store"
    store = Store(url, catalog=tmp_path / "catalog")
    frame = pd.DataFrame({"x": [1.0, 2.0, 3.0]})
    ref = uploaded(store, tmp_path / "scratch", "adp", "a" * 32, frame)
    assert s3(s3_env).exists(f"{bucket}/store/{ref.path}")
    assert store.ref(ref.key) is None and store.verified(ref.key) is None  # uploaded, not committed: not there
    assert store.written(ref) == ""
    store.commit(ref, [], {"c": 1}, {"samples": 5})
    assert store.verified(ref.key) == ref
    pd.testing.assert_frame_equal(store.read(ref.key), frame)
    manifest = json.loads(s3(s3_env).cat_file(f"{bucket}/store/objects/adp/aa/{ref.key}.json"))
    assert manifest["sha256"] == ref.sha256 and manifest["meta"] == {"samples": 5}  # what a rebuild reads
    # an upload cut short is refused before the catalog ever names it
    bad = write_payload(tmp_path / "scratch", "adp", "b" * 32, pd.DataFrame({"x": range(100)}))
    store.objects.write(bad.path, (tmp_path / "scratch" / bad.path).read_bytes()[:-7])
    assert "does not match the size and checksum" in store.written(bad)
    # an object without a catalog entry is garbage: fsck reports it, and --yes removes it
    report = store_fsck.check(url, catalog=tmp_path / "catalog")
    assert [line.split()[0] for line in report.problems["orphans"]] == [bad.path]
    store_fsck.check(url, True, catalog=tmp_path / "catalog")
    assert not s3(s3_env).exists(f"{bucket}/store/{bad.path}") and store.verified(ref.key) == ref
    assert not (tmp_path / "catalog" / "objects").exists()  # the payloads are in the bucket only


def test_a_damaged_object_fails_its_checksum_and_is_quarantined(bucket, tmp_path, s3_env):
    url = f"s3://{bucket}/store"
    store = Store(url, catalog=tmp_path / "catalog")
    ref = uploaded(store, tmp_path / "scratch", "policy", "f" * 32, {"w": torch.arange(6.0)})
    store.commit(ref, [], {}, {})
    assert torch.equal(store.read(ref.key)["w"], torch.arange(6.0))  # weights_only load from the bucket
    fs = s3(s3_env)
    data = bytearray(fs.cat_file(f"{bucket}/store/{ref.path}"))
    data[-5] ^= 0xFF  # same size, other bytes
    fs.pipe_file(f"{bucket}/store/{ref.path}", bytes(data))
    with pytest.raises(ChecksumError, match="fails its checksum"):
        store.read(ref.key)
    assert store.ref(ref.key) is None  # forgotten: its job runs again
    assert not fs.exists(f"{bucket}/store/{ref.path}") and not fs.exists(f"{bucket}/store/objects/policy/ff/"
                                                                         f"{ref.key}.json")
    assert len(fs.ls(f"{bucket}/store/quarantine")) == 1


def test_lookup_by_key_and_tables_on_s3_and_from_a_rebuilt_catalog(bucket, tmp_path, s3_env):
    url = f"s3://{bucket}/store"
    store = Store(url, catalog=tmp_path / "one")
    store.create_run("r1", "task", "h", 0, "name = 'task'")
    ev = pd.DataFrame([{"iteration": 1, "samples": 10, "success_rate": 0.5, "discounted_return": 0.3}])
    ref = uploaded(store, tmp_path / "scratch", "evaluation", "e" * 32, ev)
    store.commit(ref, [], {}, {})
    store.add_ref("r1", ref.key, "evaluate", "", 1, 12.5)
    store.log_job("r1", {"run": "r1", "key": ref.key, "kind": "evaluate", "edge": "", "round": 1, "status": "done",
                         "attempt": 1, "start": 0.0, "end": 1.0, "seconds": 1.0, "samples": 10, "worker_pid": 1,
                         "error": ""})
    first = open_store(url, catalog=tmp_path / "one")
    assert first.ref(ref.key) == ref
    assert first.table("evaluations")[["run", "samples", "wall_seconds"]].values.tolist() == [["r1", 10, 12.5]]
    assert first.table("jobs").status.tolist() == ["done"]  # the job log is in the bucket too
    fs = s3(s3_env)
    assert json.loads(fs.cat_file(f"{bucket}/store/runs/r1/refs.jsonl").splitlines()[0])["key"] == ref.key
    # another machine: its catalog folder is empty, so it is pointed at the rebuild, which restores it all
    with pytest.raises(StoreError, match="--rebuild"):
        open_store(url, catalog=tmp_path / "two")
    report = store_rebuild.rebuild(url, catalog=tmp_path / "two")
    assert "rebuilt the catalog: 1 runs, 1 artifacts, 1 refs" in report.text()
    second = open_store(url, catalog=tmp_path / "two")
    assert second.ref(ref.key) == ref
    pd.testing.assert_frame_equal(second.table("evaluations"), first.table("evaluations"))
    pd.testing.assert_frame_equal(second.table("jobs"), first.table("jobs"))


def test_a_tiny_run_on_s3_gives_the_local_tables_and_another_machine_takes_the_store_over(bucket, tmp_path,
                                                                                          local_reference, s3_env):
    url, one, two = f"s3://{bucket}/runs", tmp_path / "one", tmp_path / "two"
    out = run_cli("run", TINY, "--store", url, "--catalog", one, "--workers", "2")
    assert out.returncode == 0, out.stderr
    got = tables(url, one, "four-rooms-tiny")
    for name in COLS:
        pd.testing.assert_frame_equal(got[name], local_reference[name], check_dtype=False)
    assert not (one / "objects").exists() and not s3(s3_env).exists(f"{bucket}/runs/{LEASE}")  # released
    done = (open_store(url, catalog=one).table("jobs").status == "done").sum()
    assert "--rebuild" in one_line_error(run_cli("runs", "--store", url, "--catalog", two))
    rebuilt = run_cli("fsck", "--store", url, "--catalog", two, "--rebuild")
    assert rebuilt.returncode == 0 and "the store is clean" in rebuilt.stdout, rebuilt.stdout + rebuilt.stderr
    again = run_cli("resume", "four-rooms-tiny", "--store", url, "--catalog", two, "--workers", "2")
    assert again.returncode == 0, again.stderr
    assert (open_store(url, catalog=two).table("jobs").status == "done").sum() == done  # nothing ran again
    # the first machine's catalog no longer is the store's: it may not write until it rebuilds
    line = one_line_error(run_cli("run", TINY, "--store", url, "--catalog", one))
    assert "last written through another catalog" in line and "--rebuild" in line
    # it may still be read, with one line saying it is out of date (issue 27, case 7)
    old = run_cli("results", "--store", url, "--catalog", one)
    assert old.returncode == 0 and "four-rooms-tiny" in old.stdout
    assert "not the store's current one" in old.stderr and "--rebuild" in old.stderr
    assert len(old.stderr.strip().splitlines()) == 1
    assert "not the store's current one" not in run_cli("results", "--store", url, "--catalog", two).stderr


def test_a_second_coordinator_is_refused_while_the_first_holds_the_lease(bucket, tmp_path, s3_env):
    url = f"s3://{bucket}/store"
    fs = s3(s3_env)
    env = {**os.environ, **s3_env}
    proc = subprocess.Popen(cli("run", slow_task(tmp_path, 100_000), "--store", url, "--catalog", tmp_path / "one",
                                "--workers", "1"), env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)
    try:
        t0 = time.time()
        while not fs.exists(f"{bucket}/store/{LEASE}"):
            assert proc.poll() is None and time.time() - t0 < 60
            time.sleep(0.1)
            fs.invalidate_cache()
        held = json.loads(fs.cat_file(f"{bucket}/store/{LEASE}"))
        assert held["pid"] == proc.pid and held["host"] == socket.gethostname()
        # another machine (catalog two) may neither rebuild its catalog nor run; another run here neither
        for catalog, command in ((tmp_path / "two", ["fsck", "--rebuild"]),
                                 (tmp_path / "one", ["run", TINY, "--name", "other"])):
            line = one_line_error(run_cli(*command, "--store", url, "--catalog", catalog))
            assert "in use by another coordinator" in line and f"pid {proc.pid}" in line, line
        assert "a run is running" in one_line_error(run_cli("gc", "--yes", "--store", url, "--catalog",
                                                            tmp_path / "one"))
        line = one_line_error(run_cli("run", TINY, "--store", url, "--catalog", tmp_path / "two"))
        assert "--rebuild" in line  # its empty catalog is refused first
    finally:
        os.killpg(proc.pid, signal.SIGTERM)
        proc.wait(timeout=60)
    fs.invalidate_cache()
    assert not fs.exists(f"{bucket}/store/{LEASE}")  # an interrupted coordinator gives it back


def test_a_stale_lease_is_taken_over_and_a_fresh_one_is_not(bucket, tmp_path, s3_env):
    url = f"s3://{bucket}/store"
    Store(url, catalog=tmp_path / "cat").close()
    fs = s3(s3_env)
    lock = f"{bucket}/store/{LEASE}"
    other = {"host": "machine-that-died", "pid": 4242, "catalog": "/elsewhere", "catalog_id": "x", "token": "t"}
    fs.pipe_file(lock, json.dumps({**other, "renewed": time.time()}).encode())
    line = one_line_error(run_cli("gc", "--yes", "--store", url, "--catalog", tmp_path / "cat"))
    assert "machine-that-died" in line and "pid 4242" in line
    fs.pipe_file(lock, json.dumps({**other, "renewed": time.time() - 3600}).encode())  # not renewed for an hour
    out = run_cli("gc", "--yes", "--store", url, "--catalog", tmp_path / "cat")
    assert out.returncode == 0, out.stderr
    dead = subprocess.Popen(["true"])
    dead.wait()
    fs.pipe_file(lock, json.dumps({**other, "host": socket.gethostname(), "space": "another-container",
                                   "pid": dead.pid, "renewed": time.time()}).encode())  # same name, other pids
    assert "in use by another coordinator" in one_line_error(run_cli("gc", "--yes", "--store", url, "--catalog",
                                                                     tmp_path / "cat"))
    fs.pipe_file(lock, json.dumps({**other, "host": socket.gethostname(), "space": process_space(), "pid": dead.pid,
                                   "renewed": time.time()}).encode())  # this machine, its process gone
    out = run_cli("gc", "--yes", "--store", url, "--catalog", tmp_path / "cat")
    assert out.returncode == 0, out.stderr
    fs.invalidate_cache()
    assert not fs.exists(lock)


def test_store_urls_that_cannot_work_are_one_line(tmp_path, s3_env):
    blocker = tmp_path / "no_s3fs" / "s3fs"
    blocker.mkdir(parents=True)
    (blocker / "__init__.py").write_text("raise ImportError('No module named s3fs')\n")
    env = {**os.environ, "PYTHONPATH": str(blocker.parent)}
    out = subprocess.run(cli("run", TINY, "--store", "s3://b/x", "--catalog", tmp_path / "c"), env=env,
                         capture_output=True, text=True, timeout=120)
    line = one_line_error(out)
    assert "--store s3://b/x" in line and "s3fs" in line and "pip install" in line
    line = one_line_error(run_cli("run", TINY, "--store", "zzz://b/x", "--catalog", tmp_path / "c"))
    assert "unknown protocol 'zzz'" in line
    line = one_line_error(run_cli("run", TINY, "--store", "s3://no-such-bucket-here/x", "--catalog", tmp_path / "c"))
    assert "no-such-bucket-here" in line and "bucket" in line
    line = one_line_error(run_cli("runs", "--store", tmp_path / "folder", "--catalog", tmp_path / "c"))
    assert line.startswith("avi-orch: error: --catalog ")
    line = one_line_error(run_cli("runs", "--store", "s3://"))
    assert "name a bucket" in line
    assert not (tmp_path / "folder").exists()


def test_a_coordinator_that_lost_its_lease_stops_committing(bucket, tmp_path, s3_env):
    from avi_orch.store.objects import CoordinatorLease

    store = Store(f"s3://{bucket}/store", catalog=tmp_path / "catalog")
    ref = uploaded(store, tmp_path / "scratch", "adp", "c" * 32, pd.DataFrame({"x": [1]}))
    store._lease = lease = CoordinatorLease(store.objects, store.root, store.catalog_id, ttl=0.4)
    fs, lock = s3(s3_env), f"{bucket}/store/{LEASE}"
    with lease.held():
        assert json.loads(fs.cat_file(lock))["token"] == lease.token
        # another coordinator takes the lease over and keeps it, as its own renewals would: a renewal of ours
        # that read the lease just before the takeover may land after it once, and is overwritten again
        t0 = time.time()
        while not lease.lost:
            fs.pipe_file(lock, json.dumps({"host": "h2", "pid": 7, "token": "theirs", "renewed": time.time()}).encode())
            assert time.time() - t0 < 10
            time.sleep(0.05)
        with pytest.raises(StoreError, match=r"lost its lease .* host h2 pid 7"):
            store.commit(ref, [], {}, {})
    assert store.ref(ref.key) is None
    assert json.loads(fs.cat_file(lock))["token"] == "theirs"  # releasing leaves the new holder's lease alone


def test_a_shared_mount_is_told_from_a_local_disk_by_its_filesystem_type():
    from avi_orch.store.health import NETWORK_FILESYSTEMS, filesystem_type

    mountinfo = ("22 1 8:1 / / rw,relatime - ext4 /dev/sda1 rw\n"
                 "40 22 0:45 / /mnt/shared rw,relatime - nfs4 10.0.0.5:/export rw,vers=4.2\n"
                 "41 40 0:46 / /mnt/shared/local rw - tmpfs tmpfs rw\n")
    assert filesystem_type(Path("/mnt/shared/avi"), mountinfo) == "nfs4" in NETWORK_FILESYSTEMS
    assert filesystem_type(Path("/mnt/shared/local/x"), mountinfo) == "tmpfs"
    assert filesystem_type(Path("/mnt/sharedother"), mountinfo) == "ext4"
    assert filesystem_type(Path("/home/me/artifacts"), mountinfo) not in NETWORK_FILESYSTEMS
