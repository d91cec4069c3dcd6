"""Results as data: a store's runs exported as CSVs equal its tables, merge, and redraw without the store."""

from __future__ import annotations

import importlib.util
import itertools
import json
import re
import shutil
import subprocess
import sys
from pathlib import Path

import matplotlib.image as mpimg
import numpy as np
import pandas as pd
import pytest
from click.testing import CliRunner

from avi_orch import open_store
from avi_orch.cli import main
from avi_orch.figures import curve_data, curves_of
from avi_orch.results_data import (
    RECENT,
    check_experiment_folder,
    check_figure,
    export,
    export_replay,
    labelled,
    read_experiment,
    redraw,
    run_table,
    select_runs,
)

from .conftest import JOBS

ROOT = Path(__file__).resolve().parents[1]
RUNS = ["four-rooms-tiny", "four-rooms-tiny-seed1"]
FILES = {"evaluations.csv", "training.csv", "runs.csv", "meta.json"}


@pytest.fixture(scope="module")
def tiny_store(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("results-data")
    task = root / "tiny.toml"
    text = (JOBS / "four_rooms_tiny.toml").read_text()
    assert "rounds = 3" in text
    task.write_text(text.replace("rounds = 3", "rounds = 2", 1))
    runner = CliRunner()
    for seed in (0, 1):
        res = runner.invoke(main, ["run", str(task), "--store", str(root / "store"), "--workers", "0",
                                   "--seed", str(seed)])
        assert res.exit_code == 0, res.output
    return root / "store"


def snapshot(folder: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir())}


def test_exported_csvs_are_the_store_tables(tiny_store: Path, tmp_path: Path) -> None:
    store = open_store(tiny_store, readonly=True)
    assert select_runs(store, ["four-rooms-tiny*"]) == RUNS
    folder = export(store, RUNS, tmp_path / "tiny", repo=ROOT)
    assert {p.name for p in folder.iterdir()} == FILES  # no temporary file left behind
    data = read_experiment(folder)

    ev = store.table("evaluations")
    ev = ev[ev.run.isin(RUNS)].sort_values(["run", "iteration"]).reset_index(drop=True)
    got = data["evaluations"]
    assert got[["run", "iteration"]].values.tolist() == ev[["run", "iteration"]].values.tolist()
    assert len(got) == 4 and got.samples.tolist() == ev.samples.tolist()
    for col in ("success_rate", "discounted_return", "wall_seconds", "crash_rate", "estimated_value"):
        np.testing.assert_allclose(got[col], ev[col], rtol=1e-10, err_msg=col)
    assert got.plan.tolist() == ev.plan.tolist()
    assert got.seed.tolist() == [0, 0, 1, 1] and set(got.task) == {"four-rooms-tiny"} and set(got.algorithm) == {
        "a-avi"}

    tr = store.table("training")
    tr = tr[tr.run.isin(RUNS)]
    want = tr.sort_values(["run", "round", "edge", "iteration"]).groupby(["run", "round", "edge"]).agg(
        iterations=("iteration", "size"), samples=("samples", "max"), success_last=("success", "last"),
        success_best=("success", "max"), distance_last=("distance", "last")).reset_index()
    summary = data["training"]
    assert len(summary) == 2 * 2 * 3  # runs × rounds × edges, not one row per iteration
    pd.testing.assert_frame_equal(summary[want.columns], want, check_dtype=False, rtol=1e-10)
    recent = tr.sort_values("iteration").groupby(["run", "round", "edge"]).tail(RECENT).groupby(
        ["run", "round", "edge"]).agg(success_recent=("success", "mean"), distance_recent=("distance", "mean"))
    pd.testing.assert_frame_equal(summary.set_index(["run", "round", "edge"])[recent.columns], recent,
                                  check_dtype=False, rtol=1e-10)
    adp = store.table("adp")
    adp = adp[adp.run.isin(RUNS)]
    for _, row in summary.iterrows():  # P̂ of entering the option's target, from the round's ADP table
        source, target = row.edge.split("->")
        rows = adp[(adp.run == row.run) & (adp.iteration == row["round"]) & (adp.source == source)
                   & (adp.target == target)]
        assert len(rows) and row.p_reach == pytest.approx(rows.probability[rows.successor == target].sum())
        assert row.estimate_success == pytest.approx(rows.success.iloc[0])
    assert summary.p_reach.gt(0).any() and summary.p_reach.lt(summary.estimate_success + 1e-12).all()

    runs = data["runs"].set_index("run")
    for run in RUNS:
        info = store.run_info(run)
        assert info is not None
        assert runs.loc[run, "task_hash"] == info["task_hash"] and runs.loc[run, "seed"] == info["seed"]
        assert runs.loc[run, "status"] == "done" and runs.loc[run, "algorithm"] == "a-avi"
    meta = json.loads((folder / "meta.json").read_text())
    head = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "HEAD"], capture_output=True, text=True).stdout
    assert {meta["exports"][r]["commit"] for r in RUNS} == {head.strip()}
    assert meta["tasks"]["four-rooms-tiny"]["settings"]["avi"]["rounds"] == 2
    assert "rounds = 2" in meta["tasks"]["four-rooms-tiny"]["toml"]
    assert "replay" not in json.dumps(meta) and "s0" not in got  # no payloads, no distributions

    # the curves redrawn from the CSVs are the curves drawn from the store
    for x, y in (("samples", "success"), ("minutes", "return")):
        pd.testing.assert_frame_equal(curves_of(labelled(data), x, y), curve_data(store, RUNS, x, y), rtol=1e-10)


def test_export_is_byte_identical_and_merges_runs(tiny_store: Path, tmp_path: Path) -> None:
    store = open_store(tiny_store, readonly=True)
    merged = tmp_path / "merged"
    export(store, RUNS[:1], merged)
    assert read_experiment(merged)["evaluations"].run.unique().tolist() == RUNS[:1]
    export(store, RUNS[1:], merged)  # another seed, another day: added to the folder
    first = snapshot(merged)
    assert read_experiment(merged)["evaluations"].run.unique().tolist() == RUNS
    export(store, RUNS[:1], merged)  # a run exported again replaces its own rows
    again = snapshot(merged)
    csvs = [n for n in first if n.endswith(".csv")]
    assert {n: again[n] for n in csvs} == {n: first[n] for n in csvs}
    export(store, RUNS, tmp_path / "once")
    once = snapshot(tmp_path / "once")
    assert {n: once[n] for n in csvs} == {n: first[n] for n in csvs}  # merged = exported at once
    assert len(read_experiment(merged)["training"]) == 12


def test_redraw_needs_no_store(tiny_store: Path, tmp_path: Path) -> None:
    store = open_store(tiny_store, readonly=True)
    data = tmp_path / "data"
    export(store, RUNS, data / "tiny")
    ev = store.table("evaluations")
    final = ev[ev.run.isin(RUNS)].sort_values("iteration").groupby("run").success_rate.last()
    del store
    moved = tmp_path / "store-gone"
    shutil.move(tiny_store, moved)  # the store is gone while redrawing
    try:
        out = subprocess.run([sys.executable, str(ROOT / "bench" / "redraw.py"), "--data", str(data), "--out",
                              str(tmp_path / "figs")], capture_output=True, text=True, timeout=120)
    finally:
        shutil.move(moved, tiny_store)
    assert out.returncode == 0, out.stderr
    pngs = sorted(p.name for p in (tmp_path / "figs").iterdir())
    assert pngs == sorted(f"tiny-{y}{m}.png" for y in ("success", "return") for m in ("", "-minutes"))
    for png in pngs:
        img = mpimg.imread(tmp_path / "figs" / png)
        assert img.std() > 0.05 and img.shape[0] > 300
    row = f"| four-rooms-tiny | 2 | {final.mean():.3f} ± {final.std(ddof=0):.3f} |"
    assert row in out.stdout, out.stdout


def test_paper_preset_gives_spectrl_its_iterations_per_environment() -> None:
    spec = importlib.util.spec_from_file_location("experiments", ROOT / "bench" / "experiments.py")
    assert spec is not None and spec.loader is not None
    experiments = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(experiments)
    args = type("Args", (), {})()
    for k, v in experiments.PAPER.items():
        setattr(args, k, v)
    total = {}
    for stem in ("nine_rooms_spectrl", "sixteen_rooms_spectrl"):
        sets = dict(o.split("=") for o in experiments.budget(stem, args))
        total[stem] = int(sets["avi.rounds"]) * int(sets["learner.iterations"])
    assert total == {"nine_rooms_spectrl": 50_000, "sixteen_rooms_spectrl": 80_000}  # facts §8.1


@pytest.mark.parametrize(("field", "value"), [("kind", "bogus"), ("x", "foo"), ("y", "loss"), ("bands", "wide")])
def test_a_figure_redraw_cannot_draw_is_one_line_naming_the_field(tmp_path: Path, field: str, value: str) -> None:
    with pytest.raises(ValueError, match=f"figure 'f.png': {field} '{value}' is not one of"):
        check_figure(tmp_path, {"file": "f.png", field: value})
    check_figure(tmp_path, {"file": "f.png", "kind": "runs", "x": "minutes", "y": "return"})  # a good one passes


def test_a_figure_with_other_experiments_draws_their_curves_beside_its_own(tiny_store: Path, tmp_path: Path) -> None:
    store = open_store(tiny_store, readonly=True)
    data = tmp_path / "data"
    export(store, RUNS[:1], data / "mine")
    export(store, RUNS[1:], data / "theirs")
    fig = {"file": "both.png", "kind": "runs", "with": ["theirs"]}
    export(store, RUNS[:1], data / "mine", figures=[fig])
    written, table = redraw(data / "mine", tmp_path / "figs")
    assert [p.name for p in written] == ["both.png"] and len(table) == 1  # the summary stays its own
    export(store, RUNS[:1], data / "mine", figures=[{"file": "alone.png", "kind": "runs"}])
    redraw(data / "mine", tmp_path / "figs")
    both, alone = (mpimg.imread(tmp_path / "figs" / f) for f in ("both.png", "alone.png"))
    assert both.std() > 0.05 and (both.shape != alone.shape or np.abs(both - alone).max() > 0)  # theirs drawn too
    for bad, says in ((["../theirs"], "with must be a list"), ("theirs", "with must be a list"),
                      (["nowhere"], "with 'nowhere': no experiment there")):
        with pytest.raises(ValueError, match=re.escape(says)):
            check_figure(data / "mine", {"file": "f.png", "with": bad})


def test_the_per_option_table_is_printed_from_the_committed_csvs(tiny_store: Path, tmp_path: Path) -> None:
    store = open_store(tiny_store, readonly=True)
    folder = export(store, RUNS, tmp_path / "tiny")
    out = subprocess.run([sys.executable, str(ROOT / "bench" / "ant_bench.py"), "--report", RUNS[0], "--data",
                          str(folder)], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    data = read_experiment(folder)
    ev, tr = data["evaluations"], data["training"]
    o = tr[(tr.run == RUNS[0]) & (tr["round"] == 2)].iloc[0]
    row = ev[(ev.run == RUNS[0]) & (ev.iteration == 2)].iloc[0]
    cell = f"{o.p_reach:.3f} / {o.success_recent:.2f} / {o.distance_recent:.2f} / {int(o.samples):,}"
    line = next(x for x in out.stdout.splitlines() if x.startswith("| 2 |"))
    assert line.startswith(f"| 2 | {int(row.samples):,} | {row.wall_seconds:,.0f} s | {row.success_rate:.3f} |")
    assert cell in line and line.count(" | ") == 3 + tr.edge.nunique()
    missing = subprocess.run([sys.executable, str(ROOT / "bench" / "ant_bench.py"), "--report", "nope", "--data",
                              str(folder)], capture_output=True, text=True, timeout=120)
    assert missing.returncode != 0 and "no such run" in missing.stderr and "Traceback" not in missing.stderr
    # `--report RUN | head -0`: the reader is gone before the table is written; no traceback
    closed = subprocess.Popen([sys.executable, str(ROOT / "bench" / "ant_bench.py"), "--report", RUNS[0], "--data",
                               str(folder)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    closed.stdout.close()
    _, err = closed.communicate(timeout=120)
    assert closed.returncode == 1 and err == "", err


def test_the_runs_table_reads_each_run_from_its_csvs(tiny_store: Path, tmp_path: Path) -> None:
    store = open_store(tiny_store, readonly=True)
    folder = export(store, RUNS, tmp_path / "tiny")
    data = read_experiment(folder)
    ev, tr = data["evaluations"], data["training"]
    limited = 0
    for threshold in (0.5, 1.0):
        table = run_table(folder, threshold).set_index("run")
        assert sorted(table.index) == sorted(RUNS)
        assert (table.family == "rooms").all() and table.replay_of.isna().all()
        for run, row in table.iterrows():
            g = ev[ev.run == run].sort_values("iteration")
            hit = g[g.success_rate >= threshold]
            assert row.rounds == len(g) and row.samples == g.samples.iloc[-1]
            assert row.best_success == g.success_rate.max() and row.clock == "option"
            assert row.stop_rule.startswith("option ")
            if len(hit):
                first = hit.iloc[0]
                assert (row.round_to_threshold, row.samples_to_threshold) == (first.iteration, first.samples)
            else:
                assert pd.isna(row.round_to_threshold)
            below = g[g.iteration < hit.iteration.iloc[0]] if len(hit) else g
            if below.empty:  # reached in round 1: nothing limited it
                assert pd.isna(row.limiting_option)
                continue
            plan = below.plan.iloc[-1].split(" -> ")
            options = tr[(tr.run == run) & (tr["round"] == below.iteration.iloc[-1])
                         & tr.edge.isin([f"{a}->{b}" for a, b in itertools.pairwise(plan)])]
            assert row.limiting_measure == "estimated"
            assert row.limiting_success == options.estimate_success.min()
            assert row.limiting_option.replace(" → ", "->") in set(
                options.edge[options.estimate_success == options.estimate_success.min()])
            limited += 1
    assert limited  # some run was below a threshold before reaching it, or never reached it
    cut = tmp_path / "cut"
    shutil.copytree(folder, cut)
    ev.drop(columns=["success_rate"]).to_csv(cut / "evaluations.csv", index=False)
    with pytest.raises(ValueError, match=re.escape("evaluations.csv lacks success_rate")):
        run_table(cut)
    shutil.rmtree(cut)
    # the committed AntMaze run with the options' clock: 0.890 in round 4 (docs/RESULTS.md)
    maze = run_table(ROOT / "docs" / "results" / "data" / "antmaze-aavi-clock").iloc[0]
    assert (maze.round_to_threshold, maze.samples_to_threshold, maze.limiting_option) == (4, 1_626_236, "start → r1")
    replayed = ev[ev.run == RUNS[0]].assign(task="four-rooms-tiny (episode clock, replayed)")
    replay = run_table(export_replay(replayed, tmp_path / "replay", {"replay_of": RUNS[0], "clock": "episode"}))
    assert replay.replay_of.tolist() == [RUNS[0]] and replay.clock.tolist() == ["episode"]
    out = subprocess.run([sys.executable, str(ROOT / "bench" / "runs_table.py"), "--data", str(tmp_path),
                          "--family", "rooms", "--threshold", "0.5"], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert sum(line.startswith("| tiny | ") for line in out.stdout.splitlines()) == len(RUNS)
    assert sum(line.startswith("| replay | ") for line in out.stdout.splitlines()) == 1  # the family of its run
    for bad, says in ((["--threshold", "nan"], "--threshold nan"), (["--family", "ant"], "no runs of family 'ant'")):
        refused = subprocess.run([sys.executable, str(ROOT / "bench" / "runs_table.py"), "--data", str(tmp_path), *bad],
                                 capture_output=True, text=True, timeout=120)
        assert refused.returncode != 0 and says in refused.stderr and "Traceback" not in refused.stderr, refused.stderr


def test_a_replay_and_an_export_never_share_a_folder(tiny_store: Path, tmp_path: Path) -> None:
    """A replay's rows carry the run's name: written into the run's export they would replace its
    recorded evaluations, and an export into a replay would replace the replayed ones. Each refuses
    the other's folder in one line, before writing anything."""
    store = open_store(tiny_store, readonly=True)
    exported = export(store, RUNS[:1], tmp_path / "exported")
    ev = read_experiment(exported)["evaluations"].assign(task="four-rooms-tiny (episode clock, replayed)")
    replay = export_replay(ev, tmp_path / "replay", {"replay_of": RUNS[0], "clock": "episode"})
    assert json.loads((replay / "meta.json").read_text())["kind"] == "replay"
    before = {"exported": snapshot(exported), "replay": snapshot(replay)}
    with pytest.raises(ValueError, match=r"exported holds an export of runs, not a replay; give a folder"):
        export_replay(ev, exported, {"replay_of": RUNS[0]})
    with pytest.raises(ValueError, match=r"exported holds an export of runs, not a replay"):
        check_experiment_folder(exported, kind="replay")
    with pytest.raises(ValueError, match=r"replay holds a replay \(bench/option_clock.py\), not an export"):
        export(store, RUNS[:1], replay)
    with pytest.raises(ValueError, match=r"replay holds a replay"):
        check_experiment_folder(replay)
    assert {"exported": snapshot(exported), "replay": snapshot(replay)} == before
    export_replay(ev, replay, {"replay_of": RUNS[0]}, {"commit": "abc123"})  # its own kind: replaced in place
    assert json.loads((replay / "meta.json").read_text())["exports"][RUNS[0]]["commit"] == "abc123"  # as it began
    assert read_experiment(replay)["evaluations"].task.unique().tolist() == [ev.task[0]]
