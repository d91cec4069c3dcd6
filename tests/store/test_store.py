import os
import re
import subprocess

import numpy as np
import pandas as pd
import pytest
import torch

from avi_orch import Store
from avi_orch.keys import identity as artifact_key
from avi_orch.store import ChecksumError, PayloadError, read_payload, write_payload


def test_key_depends_on_content_not_on_names():
    k1 = artifact_key("train", {"a": 1, "b": [1, 2]}, {"policy": None})
    assert k1 == artifact_key("train", {"b": [1, 2], "a": 1}, {"policy": None})
    assert k1 != artifact_key("train", {"a": 2, "b": [1, 2]}, {"policy": None})
    assert k1 != artifact_key("estimate", {"a": 1, "b": [1, 2]}, {"policy": None})
    assert k1 != artifact_key("train", {"a": 1, "b": [1, 2]}, {"policy": "abc"})


def test_atomic_write_leaves_no_temporary_file(tmp_path):
    store = Store(tmp_path)
    ref = write_payload(tmp_path, "adp", "c" * 32, pd.DataFrame({"x": [1, 2, 3]}))
    assert (tmp_path / ref.path).exists()
    assert list((tmp_path / "tmp").iterdir()) == []
    store.commit(ref, [], {"c": 1}, {"samples": 5})
    assert store.verified(ref.key) == ref
    assert store.read(ref.key)["x"].tolist() == [1, 2, 3]
    assert store.meta(ref.key) == {"samples": 5}


def test_failed_write_leaves_nothing_in_place(tmp_path, monkeypatch):
    Store(tmp_path)

    def boom(*a, **k):
        raise OSError("disk full")

    monkeypatch.setattr(os, "replace", boom)
    with pytest.raises(OSError):
        write_payload(tmp_path, "adp", "d" * 32, pd.DataFrame({"x": [1]}))
    assert not list((tmp_path / "objects").rglob("*.parquet"))


def test_checksum_mismatch_is_detected_and_quarantined(tmp_path):
    store = Store(tmp_path)
    ref = write_payload(tmp_path, "policy", "f" * 32, {"w": torch.ones(3)})
    store.commit(ref, [], {}, {})
    path = tmp_path / ref.path
    data = bytearray(path.read_bytes())
    data[-5] ^= 0xFF
    path.write_bytes(bytes(data))
    with pytest.raises(ChecksumError):
        read_payload(tmp_path, ref)
    assert store.verified(ref.key) is None  # quarantined and forgotten: its job will run again
    assert store.ref(ref.key) is None
    assert len(list((tmp_path / "quarantine").iterdir())) == 1


def test_torch_payloads_load_weights_only(tmp_path):
    Store(tmp_path)
    ref = write_payload(tmp_path, "policy", "1" * 32, {"w": torch.arange(4.0)})
    assert torch.equal(read_payload(tmp_path, ref)["w"], torch.arange(4.0))


@pytest.mark.parametrize(("state", "place"), [
    ({"w": torch.zeros(2), "stats": {"mean": np.zeros(3)}}, "['stats']['mean']: a numpy.ndarray"),
    ({"steps": np.int64(3)}, "['steps']: a numpy.int64"),
    ({"buffers": [torch.zeros(1), np.ones(2)]}, "['buffers'][1]: a numpy.ndarray"),
])
def test_a_state_torch_cannot_read_back_is_refused_when_written(tmp_path, state, place):
    """A learner state holding numpy values would be written, then refused on read as if damaged."""
    key = artifact_key("policy", {"state": place}, {})
    with pytest.raises(PayloadError, match=re.escape(place)) as info:
        write_payload(tmp_path, "policy", key, state)
    assert "torch.from_numpy" in str(info.value) and "\n" not in str(info.value)
    assert not any(p.is_file() for p in tmp_path.rglob("*"))  # nothing written, not even a temporary file
    ok = {"w": torch.zeros(2), "meta": {"n": 3, "name": "x", "shape": (2, 3), "none": None}}
    assert read_payload(tmp_path, write_payload(tmp_path, "policy", key, ok))["meta"] == ok["meta"]


def test_lookup_by_key_and_tables(tmp_path):
    store = Store(tmp_path)
    store.create_run("r1", "task", "h", 0, "name = 'task'")
    ev = pd.DataFrame([{"iteration": 1, "samples": 10, "success_rate": 0.5, "discounted_return": 0.3}])
    ref = write_payload(tmp_path, "evaluation", "e" * 32, ev)
    store.commit(ref, [], {}, {})
    store.add_ref("r1", ref.key, "evaluate", "", 1, 12.5)
    table = store.table("evaluations")
    assert table[["run", "iteration", "samples", "success_rate", "wall_seconds"]].values.tolist() == [
        ["r1", 1, 10, 0.5, 12.5]]
    assert store.table("runs")["run"].tolist() == ["r1"]
    assert store.table("catalog")["key"].tolist() == [ref.key]


def test_clean_tmp_removes_only_dead_writers_files(tmp_path):
    store = Store(tmp_path)
    dead = subprocess.Popen(["true"])
    dead.wait()
    key = "ab" * 16  # the names the store's writers generate: only those are its to remove
    (tmp_path / "tmp" / f"{key}.{dead.pid}.1.parquet").write_bytes(b"half")
    (tmp_path / "tmp" / f"{key}.{os.getpid()}.2.parquet").write_bytes(b"in progress")
    (tmp_path / "tmp" / f"notes.{dead.pid}.txt").write_bytes(b"someone else's")
    (tmp_path / "checkpoints" / f"{key}.{dead.pid}.tmp").write_bytes(b"half")
    assert store.clean_tmp() == 2
    assert sorted(f.name for f in (tmp_path / "tmp").iterdir()) == [f"{key}.{os.getpid()}.2.parquet",
                                                                    f"notes.{dead.pid}.txt"]


def test_gc_lists_then_removes_unreferenced_artifacts(tmp_path):
    from click.testing import CliRunner

    from avi_orch.cli import main

    store = Store(tmp_path)
    store.create_run("r", "t", "h", 0, "")
    kept = write_payload(tmp_path, "adp", "a" * 32, pd.DataFrame({"x": [1]}))
    orphan = write_payload(tmp_path, "adp", "b" * 32, pd.DataFrame({"x": [2]}))
    for ref in (kept, orphan):
        store.commit(ref, [], {}, {})
    store.add_ref("r", kept.key, "estimate", "", 1, 0.0)
    runner = CliRunner()
    dry = runner.invoke(main, ["gc", "--store", str(tmp_path)])
    assert dry.exit_code == 0 and orphan.key in dry.output and kept.key not in dry.output
    assert (tmp_path / orphan.path).exists()
    real = runner.invoke(main, ["gc", "--store", str(tmp_path), "--yes"])
    assert real.exit_code == 0 and "removed 1" in real.output
    assert not (tmp_path / orphan.path).exists() and (tmp_path / kept.path).exists()
    assert store.ref(orphan.key) is None and store.ref(kept.key) is not None


def test_a_job_log_from_before_the_queued_column_reads_beside_a_new_one(tmp_path):
    store = Store(tmp_path)
    row = {"run": "r", "key": "k1", "kind": "train", "edge": "a->b", "round": 1, "status": "done", "attempt": 1,
           "start": 10.0, "end": 12.0, "seconds": 2.0, "samples": 5, "worker_pid": 7, "error": ""}
    store.log_job("r", row)  # as written before ``queued`` was logged
    store.log_job("r", row | {"key": "k2", "queued": 19.5, "start": 20.0, "end": 21.0, "seconds": 1.0})
    jobs = store.table("jobs", run="r")
    assert jobs.key.tolist() == ["k1", "k2"]
    assert np.isnan(jobs.queued.iloc[0]) and jobs.queued.iloc[1] == 19.5
