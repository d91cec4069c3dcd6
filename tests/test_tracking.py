"""Live tracking: TensorBoard scalars read back with TensorBoard's own reader, and results data exported
as the rounds finish."""

import numpy as np
import pandas as pd
import pytest
from click.testing import CliRunner
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from avi_orch import load_run, open_store, results_data
from avi_orch.cli import main
from avi_orch.results_data import export, read_experiment
from avi_orch.tracking import ResultsDataTracker

from .conftest import JOBS


def test_tensorboard_scalars_say_what_the_tables_say(tmp_path):
    store, logdir = tmp_path / "s", tmp_path / "tb"
    res = CliRunner().invoke(main, ["run", str(JOBS / "four_rooms_tiny.toml"), "--store", str(store), "--workers", "0",
                                    "--set", "avi.rounds=2", "--tensorboard", str(logdir)])
    assert res.exit_code == 0, res.output
    events = EventAccumulator(str(logdir / "four-rooms-tiny"))
    events.Reload()
    tags = set(events.Tags()["scalars"])
    run = load_run(store, "four-rooms-tiny")
    ev = run.evaluations
    for tag, column in [("task/success", "success_rate"), ("task/return", "discounted_return"),
                        ("task/samples", "samples")]:
        got = events.Scalars(tag)
        assert [e.step for e in got] == [1, 2]
        np.testing.assert_allclose([e.value for e in got], ev[column].to_numpy(dtype=float), rtol=1e-6)
    by_samples = events.Scalars("task_by_samples/success")
    assert [e.step for e in by_samples] == ev.samples.tolist()
    training = run.table("training")
    for edge, group in training.groupby("edge"):
        assert f"option/{edge}/success" in tags and f"option/{edge}/distance" in tags
        last = group[group["round"] == 2].iloc[-1]
        got = {e.step: e.value for e in events.Scalars(f"option/{edge}/distance")}
        np.testing.assert_allclose(got[2], last.distance, rtol=1e-6)


def test_a_bad_tensorboard_folder_is_one_line_before_anything_is_written(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    res = CliRunner().invoke(main, ["run", str(JOBS / "four_rooms_tiny.toml"), "--store", str(tmp_path / "s"),
                                    "--tensorboard", str(blocker / "tb")])
    assert res.exit_code == 2 and "--tensorboard" in res.output and "is a file" in res.output
    assert len(res.output.strip().splitlines()) == 1
    assert not (tmp_path / "s").exists()


def test_results_data_holds_each_round_as_the_run_goes_and_matches_an_export(tmp_path):
    store, data = tmp_path / "s", tmp_path / "data"
    args = ["--store", str(store), "--workers", "0", "--results-data", str(data / "tiny")]
    res = CliRunner().invoke(main, ["run", str(JOBS / "four_rooms_tiny.toml"), "--set", "avi.rounds=1", *args])
    assert res.exit_code == 0, res.output
    assert read_experiment(data / "tiny")["evaluations"].iteration.tolist() == [1]
    res = CliRunner().invoke(main, ["resume", "four-rooms-tiny", "--set", "avi.rounds=2", *args])
    assert res.exit_code == 0, res.output
    got = read_experiment(data / "tiny")
    assert got["evaluations"].iteration.tolist() == [1, 2] and got["runs"].status.tolist() == ["done"]
    run = load_run(store, "four-rooms-tiny")
    np.testing.assert_array_equal(got["evaluations"].success_rate, run.evaluations.success_rate)
    assert set(got["meta"]["exports"]) == {"four-rooms-tiny"}
    # the same tables as an export made afterwards from the store alone
    export(open_store(store, readonly=True), ["four-rooms-tiny"], data / "again", "tiny")
    for name in ("evaluations.csv", "training.csv", "runs.csv"):
        assert (data / "tiny" / name).read_bytes() == (data / "again" / name).read_bytes(), name


def test_results_data_exports_are_spaced_by_their_cost_and_a_failed_one_only_warns(tmp_path, monkeypatch):
    store = tmp_path / "s"
    res = CliRunner().invoke(main, ["run", str(JOBS / "four_rooms_tiny.toml"), "--store", str(store),
                                    "--workers", "0", "--set", "avi.rounds=1"])
    assert res.exit_code == 0, res.output
    now, calls, warnings = [0.0], [], []

    def slow_export(*args, **kw):  # each export takes 1 s of the fake clock
        calls.append(now[0])
        now[0] += 1.0
        return real_export(*args, **kw)

    real_export = results_data.export
    monkeypatch.setattr(results_data, "export", slow_export)
    tracker = ResultsDataTracker(tmp_path / "exp", "four-rooms-tiny", open_store(store, readonly=True),
                                 warnings.append, lambda: now[0])
    row = pd.Series({"success_rate": 1.0})
    tracker.on_round(1, row, 0.0, True)  # found done, but not in the folder: exported at t = 0
    assert calls == [0.0] and not tracker.pending and tracker.exported == {1}
    now[0] = 11.0  # the next export waits until 1 + 10 x 1
    tracker.on_round(1, row, 0.0, True)  # found done and in the folder (a resume): nothing to do
    assert calls == [0.0]
    now[0] = 11.0
    tracker.on_round(2, row, 0.0, False)  # a new round: exported
    now[0] = 21.5
    tracker.on_round(3, row, 0.0, False)  # within 10 x 1 s of the last export's end: skipped
    assert calls == [0.0, 11.0] and tracker.pending
    now[0] = 22.0
    tracker.on_round(4, row, 0.0, False)
    assert calls == [0.0, 11.0, 22.0] and not tracker.pending
    (tmp_path / "exp" / "meta.json").write_text("{damaged")
    tracker.close()  # the end exports (the final status), and fails here
    assert len(calls) == 4
    assert len(warnings) == 1 and "not exported" in warnings[0] and "bench/export_results.py" in warnings[0]


@pytest.mark.parametrize("damage", ["file", "meta", "dots"])
def test_a_bad_results_data_folder_is_one_line_before_anything_is_written(tmp_path, damage):
    folder = tmp_path / "exp"
    if damage == "file":
        folder.write_text("x")
    elif damage == "meta":
        folder.mkdir()
        (folder / "meta.json").write_text("{not json")
    else:
        folder = f"{tmp_path}/.."  # no experiment's name
    res = CliRunner().invoke(main, ["run", str(JOBS / "four_rooms_tiny.toml"), "--store", str(tmp_path / "s"),
                                    "--results-data", str(folder)])
    assert res.exit_code == 2 and res.output.startswith("avi-orch: error: --results-data"), res.output
    assert len(res.output.strip().splitlines()) == 1
    assert not (tmp_path / "s").exists()


def test_a_sweep_exports_every_run_into_one_folder(tmp_path):
    store, folder = tmp_path / "s", tmp_path / "data" / "sweep"
    res = CliRunner().invoke(main, ["sweep", str(JOBS / "four_rooms_tiny.toml"), "--store", str(store), "--seeds",
                                    "0-2", "--workers", "1", "--set", "avi.rounds=2", "--results-data", str(folder)])
    assert res.exit_code == 0, res.output
    got = read_experiment(folder)
    runs = ["four-rooms-tiny-rounds2", "four-rooms-tiny-rounds2-seed1", "four-rooms-tiny-rounds2-seed2"]
    assert sorted(got["runs"].run) == runs and set(got["runs"].status) == {"done"}
    assert got["evaluations"].groupby("run").iteration.apply(list).to_dict() == {run: [1, 2] for run in runs}
    assert sorted(got["meta"]["exports"]) == runs
    export(open_store(store, readonly=True), runs, tmp_path / "again", "sweep")
    for name in ("evaluations.csv", "training.csv", "runs.csv"):
        assert (folder / name).read_bytes() == (tmp_path / "again" / name).read_bytes(), name


@pytest.mark.parametrize("kind", ["symlink", "foreign"])
def test_results_data_never_writes_into_a_link_or_a_folder_of_other_files(tmp_path, kind):
    target = tmp_path / "elsewhere"
    target.mkdir()
    (target / "notes.txt").write_text("mine")
    folder, empty = tmp_path / "exp", tmp_path / "empty"
    empty.mkdir()
    if kind == "symlink":
        folder.symlink_to(empty, target_is_directory=True)
    else:
        folder = target
    res = CliRunner().invoke(main, ["run", str(JOBS / "four_rooms_tiny.toml"), "--store", str(tmp_path / "s"),
                                    "--results-data", str(folder)])
    assert res.exit_code == 2 and len(res.output.strip().splitlines()) == 1, res.output
    assert ("symbolic link" if kind == "symlink" else "no experiment's folder") in res.output
    assert sorted(p.name for p in target.iterdir()) == ["notes.txt"] and not (tmp_path / "s").exists()
    assert not any(empty.iterdir())
