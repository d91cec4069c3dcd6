"""The manifests beside the catalog stay in step with it, and every SQLite failure is one StoreError."""

import fcntl
import json
import sqlite3

import pandas as pd
import pytest

from avi_orch import Store
from avi_orch.store import PRUNED, DiskFull, StoreError, write_payload
from avi_orch.store.health import catalog_error
from avi_orch.store.payloads import manifest_path

KEY_A, KEY_B = "a" * 32, "b" * 32


def manifest(root, kind, key):
    return json.loads((root / manifest_path(kind, key)).read_text())


def test_commit_writes_the_row_beside_the_payload(tmp_path):
    store = Store(tmp_path)
    ref = write_payload(tmp_path, "adp", KEY_A, pd.DataFrame({"x": [1]}))
    store.commit(ref, ["c" * 32, "c" * 32], {"seed": 3, "t": (1, 2)}, {"samples": 5})
    m = manifest(tmp_path, "adp", KEY_A)
    row = store.db.execute("SELECT * FROM artifacts").fetchone()
    assert (m["key"], m["format"], m["path"], m["sha256"], m["bytes"], m["created"]) == \
        (row[0], row[2], row[3], row[4], row[5], row[6])
    assert m["parents"] == ["c" * 32] and m["config"] == {"seed": 3, "t": [1, 2]} and m["meta"] == {"samples": 5}
    assert list((tmp_path / "tmp").iterdir()) == []  # written atomically


def test_prune_delete_and_quarantine_keep_the_manifests_in_step(tmp_path):
    store = Store(tmp_path)
    a = write_payload(tmp_path, "replay", KEY_A, pd.DataFrame({"x": [1]}))
    b = write_payload(tmp_path, "adp", KEY_B, pd.DataFrame({"x": [2]}))
    for ref in (a, b):
        store.commit(ref, [], {}, {})
    store.prune([a.key])
    assert manifest(tmp_path, "replay", a.key)["format"] == PRUNED and manifest(tmp_path, "replay", a.key)["bytes"] == 0
    store.delete([a.key])
    assert not (tmp_path / manifest_path("replay", a.key)).exists()
    store.quarantine(store.ref(b.key))
    assert not (tmp_path / manifest_path("adp", b.key)).exists() and store.ref(b.key) is None


def test_run_manifests_follow_the_runs_row(tmp_path):
    store = Store(tmp_path)
    store.create_run("r", "task", "h1", 0, "name = 'task'\n")
    run_json = tmp_path / "runs" / "r" / "run.json"
    assert json.loads(run_json.read_text())["status"] == "running"
    store.update_run_task("r", "h2", 1, "name = 'task'\nseed = 1\n")
    store.set_status("r", "done")
    info = json.loads(run_json.read_text())
    assert (info["task_hash"], info["seed"], info["status"]) == ("h2", 1, "done") and "task" not in info
    assert (tmp_path / "runs" / "r" / "task.toml").read_text() == "name = 'task'\nseed = 1\n"


def test_refs_are_appended_only_when_made_or_changed(tmp_path):
    store = Store(tmp_path)
    store.create_run("r", "t", "h", 0, "")
    store.add_ref("r", KEY_A, "estimate", "", 1, 1.0)
    store.add_ref("r", KEY_A, "estimate", "", 1, 2.0)  # the same key again: no new line, the wall clock kept
    store.add_ref("r", KEY_B, "estimate", "", 1, 3.0)
    lines = [json.loads(line) for line in (tmp_path / "runs" / "r" / "refs.jsonl").read_text().splitlines()]
    assert [(r["key"], r["wall_seconds"]) for r in lines] == [(KEY_A, 1.0), (KEY_B, 3.0)]
    assert store.refs("estimate")[["key", "wall_seconds"]].values.tolist() == [[KEY_B, 3.0]]


def test_a_running_run_nobody_holds_reads_as_interrupted(tmp_path):
    store = Store(tmp_path)
    store.create_run("r", "t", "h", 0, "")  # marked running, as a killed coordinator leaves it
    assert store.run_info("r")["status"] == "interrupted"
    with open(tmp_path / "runs" / "r" / "lock", "a+") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        assert store.run_info("r")["status"] == "running"
        assert store.runs_table()["status"].tolist() == ["running"]


def test_sqlite_failures_become_one_store_error(tmp_path):
    store = Store(tmp_path)
    garbage = tmp_path / "garbage"
    garbage.write_bytes(b"not a database at all" * 100)
    store.db.close()
    store._db = sqlite3.connect(garbage)  # the catalog replaced under a live store
    for call in (store.runs_table, lambda: store.run_info("r"), lambda: store.ref(KEY_A)):
        with pytest.raises(StoreError, match=r"is damaged \(file is not a database\); run 'avi-orch fsck"):
            call()
    assert isinstance(catalog_error(tmp_path, sqlite3.OperationalError("database or disk is full")), DiskFull)
    malformed = catalog_error(tmp_path, sqlite3.DatabaseError("database disk image is malformed"))
    assert "--rebuild" in str(malformed) and "\n" not in str(malformed)


def test_a_job_that_failed_on_a_full_disk_interrupts_the_run(tmp_path, monkeypatch):
    """The worker's side of a full disk (the end-to-end test on a tmpfs mostly hits the coordinator's)."""
    from types import SimpleNamespace

    from avi_orch.runs import RunRequest, execute_run
    from avi_orch.scheduler import JobFailed
    from avi_orch.task import load_task

    from ..test_resume import TINY

    spec = SimpleNamespace(kind="train", edge="a->b", round=1, key="c" * 32, attempt=3)
    error = "Traceback ...\nDiskFull: the store's disk is full (writing x: No space left on device)"

    def full(self, *args):
        raise JobFailed(spec, error)

    monkeypatch.setattr("avi_orch.runs.AAVI.run", full)
    store = Store(tmp_path)
    with pytest.raises(DiskFull, match=r"\(job train a->b round 1: No space left on device\); free space, then "
                                       r"'avi-orch resume r --store "):
        execute_run(RunRequest(load_task(TINY), store, "r", workers=0), lambda line: None)
    assert store.db.execute("SELECT status FROM runs").fetchone()[0] == "interrupted"
