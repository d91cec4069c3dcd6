"""Figures come from the store: the plotted points are the table's numbers."""

import matplotlib.image as mpimg
import numpy as np
import pandas as pd
import pytest
from click.testing import CliRunner

from avi_orch import open_store
from avi_orch.baselines.flat import flat_task
from avi_orch.cli import main
from avi_orch.families import FAMILIES
from avi_orch.figures import draw_runs, plot_curves, plot_transfer, show_map
from avi_orch.task import parse_task

from .conftest import JOBS


@pytest.fixture(scope="module")
def tiny_store(tmp_path_factory):
    path = tmp_path_factory.mktemp("fig")
    runner = CliRunner()
    for seed in (0, 1):
        res = runner.invoke(main, ["run", str(JOBS / "four_rooms_tiny.toml"), "--store", str(path), "--workers", "0",
                                   "--seed", str(seed)])
        assert res.exit_code == 0, res.output
    return path


def not_blank(png):
    img = mpimg.imread(png)
    return img.std() > 0.05 and img.shape[0] > 300


def test_curves_plot_the_evaluations_table(tiny_store, tmp_path):
    store = open_store(tiny_store)
    runs = ["four-rooms-tiny", "four-rooms-tiny-seed1"]
    data = plot_curves(store, runs, tmp_path / "c.png")
    assert not_blank(tmp_path / "c.png")
    ev = store.table("evaluations")
    per_round = ev[ev.run.isin(runs)].groupby("iteration").agg(x=("samples", "mean"), y=("success_rate", "mean"),
                                                                  s=("success_rate", lambda v: v.std(ddof=0)))
    got = data[data.iteration > 0].set_index("iteration")
    pd.testing.assert_series_equal(got.x, per_round.x, check_names=False)
    pd.testing.assert_series_equal(got.y_mean, per_round.y, check_names=False)
    pd.testing.assert_series_equal(got.y_std, per_round.s, check_names=False)
    assert (data.n_runs[data.iteration > 0] == 2).all() and data.task.unique().tolist() == ["four-rooms-tiny"]
    minutes = plot_curves(store, runs, tmp_path / "m.png", x="minutes", y="return")
    assert minutes.x.max() == pytest.approx(ev[ev.run.isin(runs) & (ev.iteration == 3)].wall_seconds.mean() / 60)
    paper = plot_curves(store, runs, tmp_path / "p.png", bands="paper")  # facts §7.3: x the max, ± 0.5 std
    per_round_max = ev[ev.run.isin(runs)].groupby("iteration").samples.max()
    pd.testing.assert_series_equal(paper[paper.iteration > 0].set_index("iteration").x, per_round_max.astype(float),
                                   check_names=False)
    np.testing.assert_allclose(paper.band, 0.5 * paper.y_std)
    assert (per_round_max.to_numpy() > per_round.x.to_numpy()).any()  # the seeds' sample counts differ


def test_transfer_figure_is_the_learning_curve_against_a_step_at_the_transfer_success(tiny_store, tmp_path):
    obstacle = tmp_path / "tiny_obstacle.toml"
    obstacle.write_text((JOBS / "four_rooms_tiny.toml").read_text().replace(
        'name = "four-rooms-tiny"', 'name = "tiny-obstacle"').replace('algorithm = "a-avi"', 'algorithm = "r-avi"'))
    runner = CliRunner()
    transfers = []
    for seed in (0, 1):
        source = "four-rooms-tiny" if seed == 0 else "four-rooms-tiny-seed1"
        res = runner.invoke(main, ["plan", str(obstacle), "--options-from", source, "--store", str(tiny_store),
                                   "--workers", "0", "--name", f"t{seed}"])
        assert res.exit_code == 0, res.output
        transfers.append(f"t{seed}")
    store = open_store(tiny_store)
    learning = ["four-rooms-tiny", "four-rooms-tiny-seed1"]
    data = plot_transfer(store, learning, transfers, tmp_path / "t.png")
    assert not_blank(tmp_path / "t.png")
    ev = store.table("evaluations")
    t = ev[ev.run.isin(transfers)]
    step = data[data.curve == "transfer"]
    np.testing.assert_allclose(step.x.iloc[:1], [t.samples.mean()])
    np.testing.assert_allclose(step.y_mean, [t.success_rate.mean(), t.success_rate.mean()])
    curve = data[data.curve == "learning"]
    assert len(curve) == 3 and curve.x.iloc[-1] == step.x.iloc[-1]  # 3 measured rounds; the step reaches its end
    assert (curve.x > 0).all()  # no unmeasured (0, 0)
    with pytest.raises(ValueError, match="no evaluations for run"):
        plot_transfer(store, learning, ["nope"], tmp_path / "x.png")


def test_map_shows_the_stored_plan_and_distribution(tiny_store, tmp_path):
    store = open_store(tiny_store)
    drawn = show_map(store, "four-rooms-tiny", tmp_path / "map.png", iteration=2, trajectories=4)
    assert not_blank(tmp_path / "map.png")
    plans = store.table("plans", run="four-rooms-tiny")
    on_plan = plans[(plans.iteration == 2) & plans.on_plan & (plans.target != "")]
    assert [(a, b) for a, b, _ in drawn["plan_edges"]] == list(zip(on_plan.region, on_plan.target, strict=True))
    dist = store.table("distributions", run="four-rooms-tiny")
    assert drawn["distribution_points"] == (dist.iteration == 2).sum() > 0
    assert drawn["trajectories"] == 4
    adp = store.table("adp", run="four-rooms-tiny")
    first = drawn["plan_edges"][0]
    p = adp[(adp.iteration == 2) & (adp.source == first[0]) & (adp.successor == first[1])].probability.iloc[0]
    assert first[2] == f"P̂ {p:.2f}"


def test_cli_plot_show_export_and_filters(tiny_store, tmp_path):
    runner = CliRunner()
    store = str(tiny_store)
    res = runner.invoke(main, ["plot", "four-rooms-tiny", "--store", store, "-o", str(tmp_path / "p.png")])
    assert res.exit_code == 0 and (tmp_path / "p.png").exists()
    res = runner.invoke(main, ["show", "four-rooms-tiny", "--store", store, "-o", str(tmp_path / "s.png")])
    assert res.exit_code == 0 and "plan door(0,0)-(0,1)" in res.output
    assert runner.invoke(main, ["plot", "nope", "--store", store, "-o", str(tmp_path / "x.png")]).exit_code == 2
    res = runner.invoke(main, ["results", "--store", store, "--task", "four-rooms-tiny", "--iteration", "2",
                               "--format", "csv"])
    assert res.exit_code == 0 and len(res.output.strip().splitlines()) == 3  # header + two runs
    res = runner.invoke(main, ["export", "four-rooms-tiny", "--store", store, "--to", str(tmp_path / "x")])
    assert res.exit_code == 0
    jobs = pd.read_parquet(tmp_path / "x" / "jobs.parquet")
    assert set(jobs.run) == {"four-rooms-tiny"} and "seconds" in jobs
    assert len(pd.read_parquet(tmp_path / "x" / "evaluations.parquet")) == 3


def test_sweep_interleaves_runs_on_one_pool(tmp_path):
    store = str(tmp_path / "s")
    res = CliRunner().invoke(main, ["sweep", str(JOBS / "four_rooms_tiny.toml"), "--store", store, "--seeds", "0-1",
                                    "--set", "avi.rounds=2", "--workers", "2"])
    assert res.exit_code == 0, res.output
    s = open_store(store)
    runs = sorted(s.table("runs").run)
    assert runs == ["four-rooms-tiny-rounds2", "four-rooms-tiny-rounds2-seed1"]  # named as `run` names them
    jobs = s.table("jobs")
    first, second = sorted((jobs[jobs.run == r] for r in runs), key=lambda j: j.end.max())
    # interleaved: the second run's jobs started before the first run had finished
    assert second.start.min() < first.end.max(), jobs[["run", "kind", "start", "end"]].to_string()
    assert (s.table("evaluations").groupby("run").iteration.max() == 2).all()
    # the closing summary: per round, the mean ± std over the runs, as the evaluations table gives it
    ev = s.table("evaluations")
    r2 = ev[ev.iteration == 2]
    assert "mean ± std over the 2 runs:" in res.output
    expected = f"{r2.success_rate.mean():.3f} ± {r2.success_rate.std(ddof=0):.3f}"
    assert any(line.split()[:2] == ["2", "2"] and expected in line for line in res.output.splitlines())


def test_draw_runs_draws_each_run_to_its_own_last_round(tmp_path):
    ev = pd.DataFrame({"task": "t", "run": ["a", "a", "a", "b", "b"], "iteration": [1, 2, 3, 1, 2],
                       "samples": [10, 20, 30, 10, 20], "success_rate": [0.0, 0.5, 0.9, 0.1, 0.8],
                       "discounted_return": 0.0, "wall_seconds": [60, 120, 180, 60, 120]})
    data = draw_runs(ev, tmp_path / "runs.png", "minutes", "success")
    assert (tmp_path / "runs.png").stat().st_size > 0
    assert data.groupby("run").iteration.max().to_dict() == {"a": 3, "b": 2}  # nothing cut to the shortest run
    assert data.x.tolist() == [1.0, 2.0, 3.0, 1.0, 2.0] and data.y.tolist() == [0.0, 0.5, 0.9, 0.1, 0.8]


def assert_whole_task_map(store_path, run, out, n=3):
    """``show`` of a whole-task baseline's run: the map of the task it ran (the initial and the goal
    region, one edge, no P̂) with ``n`` episodes of its policy, each a path from the initial region
    moving at most one action per step."""
    store = open_store(store_path)
    drawn = show_map(store, run, out, trajectories=n)
    assert not_blank(out) and drawn["trajectories"] == n == len(drawn["paths"])
    task = flat_task(parse_task(store.run_info(run)["task"]))
    problem = FAMILIES.get(task.family).problem(task.problem())
    assert [e[:2] for e in drawn["plan_edges"]] == [tuple(problem.regions.names)] and drawn["plan_edges"][0][2] == ""
    initial, limit = problem.regions.regions[problem.regions.initial], np.linalg.norm(problem.action_scale) + 1e-9
    for path in drawn["paths"]:
        assert 2 <= len(path) <= task.horizon + 2
        assert np.all(path[0] >= initial.low) and np.all(path[0] <= initial.high)
        assert np.linalg.norm(np.diff(path, axis=0), axis=1).max() <= limit
