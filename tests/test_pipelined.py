"""``avi.pipelined``: the rounds as one job graph, an edge's next round beside this round's estimate."""

import json
from types import SimpleNamespace

import numpy as np
import pytest

from avi_orch import open_store
from avi_orch.progress import progress_printer
from avi_orch.task import parse_task

from .conftest import JOBS
from .test_resume import assert_equal_tables, killed_and_resumed, run_cli

PIPELINED = (JOBS / "four_rooms_tiny.toml").read_text().replace("rounds = 3", "rounds = 4\npipelined = true")


def parents_of(store) -> dict[str, list[str]]:
    return {k: json.loads(p) for k, p in store.db.execute("SELECT key, parents FROM artifacts").fetchall()}


@pytest.fixture(scope="module")
def pipelined(tmp_path_factory):
    path = tmp_path_factory.mktemp("pipelined")
    task = path / "pipelined.toml"
    task.write_text(PIPELINED)
    out = run_cli("run", task, "--store", path / "store", "--name", "p", "--workers", "2")
    assert out.returncode == 0, out.stderr
    return task, open_store(path / "store")


def test_each_round_trains_from_the_distribution_of_two_rounds_before(pipelined):
    _, store = pipelined
    jobs = store.table("jobs", run="p").query("status == 'done'")
    key = {(k, r): g.key.tolist() for (k, r), g in jobs.groupby(["kind", "round"])}
    parents = parents_of(store)
    collect = {r: key[("collect", r)][0] for r in range(1, 5)}
    for r in range(1, 5):
        train = key[("train", r)]
        assert len(train) == 3
        want = {collect[r - 2]} if r >= 3 else set()  # rounds 1 and 2 start from the regions' samplers
        for k in train:
            assert set(parents[k]) & set(collect.values()) == want
        estimate = key[("estimate", r)][0]
        assert set(parents[estimate]) == set(train) | want  # estimated from the D the round trained from
        # the collect extends round r-1's D (D gathers every plan walk) and walks this round's plan
        assert set(parents[collect[r]]) & set(collect.values()) == ({collect[r - 1]} if r >= 2 else set())
        assert key[("plan", r)][0] in parents[collect[r]]


def test_evaluations_count_every_sample_up_to_their_round(pipelined):
    _, store = pipelined
    jobs = store.table("jobs", run="p").query("status == 'done'")
    ev = store.table("evaluations", run="p")
    assert ev.iteration.tolist() == [1, 2, 3, 4]
    counted = jobs[jobs.kind.isin(["train", "estimate", "collect"])].groupby("round").samples.sum().cumsum()
    np.testing.assert_array_equal(ev.samples, counted)


def next_round_queued_before_collected(store, run: str, rounds: int) -> list[bool]:
    """Per round r: was round r+1's first train job handed to the executor before round r's collect ended?"""
    jobs = store.table("jobs", run=run).query("status == 'done'")
    assert (jobs.queued <= jobs.start).all()
    return [bool(jobs[(jobs["round"] == r + 1) & (jobs.kind == "train")].queued.min()
                 < jobs[(jobs["round"] == r) & (jobs.kind == "collect")].end.max()) for r in range(1, rounds)]


def test_the_next_round_is_queued_before_this_round_is_collected(pipelined, tiny_reference):
    """Round r+1's first train job is ready no later than round r's collect (both wait for round r-1's
    collect; the collect also waits for round r's plan), and with a slot spare for it (at most round
    r-1's evaluation runs beside that collect) it is handed to the pool before the collect ends. With
    the barrier (``pipelined = false``) it is queued only after the coordinator has the collect.

    Compared by when jobs were queued, not started: a worker that the OS leaves waiting a few
    milliseconds may begin round r+1 after round r's short collect, though the two were sent together."""
    assert next_round_queued_before_collected(pipelined[1], "p", 4) == [True] * 3
    # the same task with the barrier, run by the same pool of two
    assert next_round_queued_before_collected(open_store(tiny_reference), "ref", 3) == [False] * 2


@pytest.mark.fault
def test_a_killed_pipelined_run_resumes_to_the_same_tables(pipelined, tmp_path):
    task, store = pipelined
    killed_and_resumed(task, tmp_path, "p", "--checkpoint-every", "5", train_jobs=5)
    assert_equal_tables(tmp_path, "p", store.root, "p", ["evaluations", "adp", "plans", "training"])
    done = open_store(tmp_path).table("jobs", run="p").query("status == 'done'")
    assert done.key.is_unique


def test_inline_runs_the_oldest_round_first(tmp_path):
    """One slot: the round's estimate overtakes the next round's train jobs queued before it."""
    task = tmp_path / "pipelined.toml"
    task.write_text(PIPELINED.replace("rounds = 4", "rounds = 2"))
    out = run_cli("run", task, "--store", tmp_path / "s", "--name", "p", "--workers", "0")
    assert out.returncode == 0, out.stderr
    jobs = open_store(tmp_path / "s").table("jobs", run="p").sort_values("start")
    order = list(zip(jobs.kind, jobs["round"], strict=True))
    round_1 = [("train", 1)] * 3 + [("estimate", 1), ("plan", 1), ("collect", 1), ("evaluate", 1)]
    assert order[:7] == round_1  # round 2's train jobs were made after round 1's first one, and waited
    assert order[7:10] == [("train", 2)] * 3


@pytest.mark.fault
def test_adaptive_budgets_lag_a_round_too(tmp_path):
    """Pipelined, round i+1 starts before round i's estimate: its stop prior is round i-1's estimated success."""
    task = tmp_path / "budgets.toml"
    task.write_text(PIPELINED.replace("pipelined = true", "pipelined = true\nstop_success = 0.5\nstop_window = 10"))
    out = run_cli("run", task, "--store", tmp_path / "s", "--name", "b")
    assert out.returncode == 0, out.stderr
    store = open_store(tmp_path / "s")
    train = store.table("jobs", run="b").query("status == 'done' and kind == 'train'")
    adp = store.table("adp", run="b").drop_duplicates(["iteration", "source", "option"])
    estimated = {(r.iteration, r.source, int(r.option)): r.success for r in adp.itertuples()}
    parsed = parse_task(PIPELINED)
    checked = 0
    for key, r in zip(train.key, train["round"], strict=True):
        config = store.config(key)
        prior = config["stop"]["prior"]
        if r <= 2:
            assert prior is None  # nothing was estimated before round 2 started
            continue
        q = config["source"]
        assert prior == estimated[(r - 2, parsed.regions.names[q], parsed.edges[q].index(config["target"]))]
        checked += 1
    assert checked == 2 * 3 and any(store.meta(k).get("stopped_early") for k in train.key)
    killed_and_resumed(task, tmp_path / "k", "b", "--checkpoint-every", "5", train_jobs=4)
    assert_equal_tables(tmp_path / "k", "b", tmp_path / "s", "b", ["evaluations", "adp", "plans", "training"])


def test_progress_counts_each_round_by_itself():
    """A pipelined run is one batch of every round: each round's train jobs count against that round's."""
    lines: list[str] = []
    show = progress_printer(lines.append, False, per_round=2, long_after=0.0)  # every job counts as long
    halfway = {"done": 5, "total": 10, "unit": "iterations", "success": 0.5}
    for i, r in enumerate([1, 2, 1], start=1):
        spec = SimpleNamespace(kind="train", round=r, edge=f"e{i}", key=str(i))
        show("progress", SimpleNamespace(spec=spec, meta=halfway), i, 9)  # a long job: its progress shows
        show("done", SimpleNamespace(spec=spec, meta={}), i, 9)
    ends = [line for line in lines if " done " in line]
    assert [line.split()[3] for line in ends] == ["1/2", "1/2", "2/2"]
    assert [line.split()[1] for line in ends] == ["1", "2", "1"]
    assert len(lines) == 6  # a progress line and an end line per job
    show("done", SimpleNamespace(spec=SimpleNamespace(kind="train", round=2, edge="e4", key="4"), meta={}), 4, 9)
    assert len(lines) == 6  # a job with no progress shown prints nothing
    quiet: list[str] = []
    brief = progress_printer(quiet.append, False, per_round=2)  # jobs shorter than LONG_JOB print nothing
    spec = SimpleNamespace(kind="train", round=1, edge="e", key="k")
    brief("progress", SimpleNamespace(spec=spec, meta=halfway), 0, 2)
    brief("done", SimpleNamespace(spec=spec, meta={}), 1, 2)
    assert quiet == []
