"""TensorBoard scalars written as the jobs finish, read back with TensorBoard's own reader."""

import numpy as np
from click.testing import CliRunner
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from avi_orch import load_run
from avi_orch.cli import main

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
