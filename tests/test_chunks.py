"""``avi.train_chunks``: an option's round of training as chained jobs that share the workers."""

import json
from types import SimpleNamespace

import numpy as np
import pytest

from avi_orch import open_store
from avi_orch.budgets import Budgets

from .conftest import JOBS
from .test_resume import assert_equal_tables, killed_and_resumed, run_cli

CHUNKED = (JOBS / "four_rooms_tiny.toml").read_text().replace("rounds = 3", "rounds = 2\ntrain_chunks = 3")


def test_chunks_share_the_granted_budget():
    budgets = Budgets(SimpleNamespace(stop_success=0.0, stop_window=10, reallocate=True, reallocate_order="plan",
                                      stop_scope="option"),
                      {"iterations": 61},
                      "iterations", 2)
    shares = [budgets.learner(0, c, 3)["iterations"] for c in (1, 2, 3)]
    assert shares == [21, 20, 20] and sum(shares) == 61
    assert budgets.learner(0) == {"iterations": 61}  # one chunk: the task's config itself (its identity too)


@pytest.mark.fault
def test_chunked_run_chains_each_edge_and_resumes_identically(tmp_path):
    task = tmp_path / "chunked.toml"
    task.write_text(CHUNKED)
    ref = run_cli("run", task, "--store", tmp_path / "ref", "--name", "c")
    assert ref.returncode == 0, ref.stderr
    store = open_store(tmp_path / "ref")
    jobs = store.table("jobs", run="c")
    train = jobs[jobs.kind == "train"]
    assert len(train) == 2 * 3 * 3 and train.edge.str.partition(" [")[0].nunique() == 3
    assert train.groupby(["round", train.edge.str.partition(" [")[0]]).size().eq(3).all()
    training = store.table("training", run="c")
    assert training.groupby("round").size().eq(3 * 60).all()  # 3 edges x 60 iterations, in chunks of 20
    assert training.groupby(["round", "edge", "chunk"]).size().eq(20).all() and training.edge.nunique() == 3
    # each chunk continues the one before: its policy input is the previous chunk's output
    chunk = {k: store.config(k)["chunk"] for k in train.key}
    assert sorted(set(map(tuple, chunk.values()))) == [(1, 3), (2, 3), (3, 3)]
    parents = dict(store.db.execute("SELECT key, parents FROM artifacts").fetchall())
    for k, (c, _) in chunk.items():
        trained_before = [p for p in json.loads(parents[k]) if p in chunk]
        if c == 1:
            assert all(chunk[p][0] == 3 for p in trained_before)  # the edge's last chunk of the round before
        else:
            assert [chunk[p][0] for p in trained_before] == [c - 1]  # the chunk before, of the same edge
    refs = store.run_refs("c")
    last = refs[(refs.stage == "train") & ~refs.edge.str.contains(r"\[")]  # each round's option by its edge's name
    assert len(last) == 2 * 3 and set(last.key) == {k for k, c in chunk.items() if c[0] == 3}
    ev = store.table("evaluations", run="c")
    per_round = jobs[jobs.kind.isin(["train", "estimate", "collect"])].groupby("round").samples.sum().cumsum()
    np.testing.assert_array_equal(ev.samples, per_round)

    # killed while chunks run, resumed: the same tables, no finished chunk again
    path = tmp_path / "killed"
    killed_and_resumed(task, path, "c", "--checkpoint-every", "5", train_jobs=5)
    assert_equal_tables(path, "c", store.root, "c", ["evaluations", "adp", "plans", "training"])
    done = open_store(path).table("jobs", run="c").query("status == 'done'")
    assert done.key.is_unique
