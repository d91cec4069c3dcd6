"""The Python API as a user calls it: a plain script without a ``__main__`` guard, the run's tables,
and the hierarchical policy acting in the Gymnasium env."""

import re
import shutil
import subprocess
import sys
import textwrap

import numpy as np
import pytest

import avi_orch
from avi_orch.results_data import read_experiment, redraw
from avi_orch.runs import RunError
from avi_orch.task import TaskError, apply_overrides, task_from_dict
from tests.conftest import JOBS, ROOT

SCRIPT = """
import avi_orch

task = avi_orch.Task.from_toml({task!r}).replace(**{{"avi.rounds": 2}})
run = avi_orch.run(task, store={store!r}, workers=2, progress=False)
print("RESULT", run.name, run.evaluations.success_rate.iloc[-1])
"""


@pytest.fixture(scope="module")
def script_run(tmp_path_factory):
    """A script with no ``if __name__ == "__main__"`` guard, on a real pool of two workers."""
    tmp = tmp_path_factory.mktemp("api")
    script = tmp / "user_script.py"
    script.write_text(textwrap.dedent(SCRIPT.format(task=str(JOBS / "four_rooms_tiny.toml"), store=str(tmp / "store"))))
    res = subprocess.run([sys.executable, str(script)], cwd=tmp, capture_output=True, text=True, timeout=300,
                         env={"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin", "OMP_NUM_THREADS": "1"})
    return res, tmp / "store"


def test_a_script_without_a_main_guard_runs_once(script_run):
    res, _ = script_run
    assert res.returncode == 0, res.stderr[-2000:]
    results = [line for line in res.stdout.splitlines() if line.startswith("RESULT")]
    assert len(results) == 1, res.stdout  # the workers did not run the script's top level again
    assert results[0].split()[1] == "four-rooms-tiny"


def test_run_handle_reads_its_tables_from_the_store(script_run):
    res, store = script_run
    run = avi_orch.load_run(store, "four-rooms-tiny")
    tables = run.tables()
    assert {"evaluations", "training", "plans", "jobs"} <= set(tables)
    assert list(tables["evaluations"].iteration) == [1, 2]
    printed = float(res.stdout.split("RESULT")[1].split()[1])
    assert tables["evaluations"].success_rate.iloc[-1] == printed
    assert "done" in run.status()
    assert run.task.avi.rounds == 2


def test_policy_in_the_env_matches_the_evaluation_stage(script_run):
    _, store = script_run
    policy = avi_orch.load_run(store, "four-rooms-tiny").policy()
    assert policy.round == 2 and policy.path[0] == "door(0,0)-(0,1)" and policy.path[-1] == "door(1,0)-(1,1)"
    problem = policy.problem
    rng = np.random.default_rng(7)
    starts = problem.initial_starts(problem.regions.initial, 60, rng)
    evaluated = problem.task_rollouts(policy.actors, policy.choice, starts, rng)
    env = policy.make_env()
    reached, lengths = [], []
    for start in starts:
        obs, _ = env.reset(seed=0, options={"start": start})
        policy.reset()
        steps, done, reward = 0, False, 0.0
        while not done:
            obs, reward, terminated, truncated, _ = env.step(policy(obs))
            steps, done = steps + 1, terminated or truncated
        reached.append(reward == 1.0)
        lengths.append(steps)
    assert evaluated.reached.mean() > 0.5  # a policy that learned: the comparison is not all zeros
    np.testing.assert_array_equal(np.array(reached), evaluated.reached)
    np.testing.assert_array_equal(np.array(lengths), evaluated.steps)


def test_policy_predict_and_bad_calls(script_run):
    _, store = script_run
    run = avi_orch.load_run(store, "four-rooms-tiny")
    policy = run.policy(round=1)
    start = policy.problem.regions.centres[policy.problem.regions.initial]
    action, state = policy.predict(start, episode_start=np.array([True]))
    assert action.shape == (2,) and state is None and policy.option == "door(0,0)-(0,1)->" + policy.path[1]
    policy.predict(start, episode_start=True)
    with pytest.raises(RunError, match=r"round=9: run 'four-rooms-tiny' has rounds 1\.\.2"):
        run.policy(round=9)
    with pytest.raises(ValueError, match=r"obs: expected one observation of shape \(2,\)"):
        policy(np.zeros(3))
    with pytest.raises(RunError, match="no run named 'nope'"):
        avi_orch.load_run(store, "nope")


def test_task_replace_uses_the_cli_names():
    task = avi_orch.Task.from_toml(JOBS / "four_rooms_tiny.toml")
    changed = task.replace(seed=3, **{"avi.rounds": 2, "learner.iterations": 10})
    assert (changed.seed, changed.avi.rounds, changed.learner.iterations) == (3, 2, 10)
    assert task.avi.rounds != 2  # a copy: the task itself is unchanged
    via_cli = task_from_dict(apply_overrides(task.document, ["seed=3", "avi.rounds=2", "learner.iterations=10"]))
    assert changed.content_hash() == via_cli.content_hash()
    assert avi_orch.Task.from_dict(task.document).content_hash() == task.content_hash()


@pytest.mark.parametrize(("call", "message"), [
    (lambda t: t.replace(**{"avi.rounds": "many"}), "avi.rounds"),
    (lambda t: t.replace(**{"avi..rounds": 2}), "name a field as section.key"),
    (lambda t: t.replace(**{"name.x": 2}), "name is not a table"),
    (lambda t: t.replace(**{"env.gamma": np.float32(0.9)}), "env.gamma"),
    (lambda t: avi_orch.Task.from_dict(["name"]), "give a dict"),
    (lambda t: avi_orch.run(ROOT / "no-such-task.toml"), "cannot read the task file"),
    (lambda t: avi_orch.run(t, workers="two"), "workers: must be a whole number"),
    (lambda t: avi_orch.run(t, workers=-1), "workers: must be"),
])
def test_bad_api_input_is_one_line(call, message):
    task = avi_orch.Task.from_toml(JOBS / "four_rooms_tiny.toml")
    with pytest.raises(TaskError, match=message) as info:
        call(task)
    assert "\n" not in str(info.value)


def test_video_of_the_policy_with_its_plan(script_run, tmp_path):
    from click.testing import CliRunner
    from PIL import Image

    from avi_orch.cli import main
    from avi_orch.video import PLAN

    _, store = script_run
    out = tmp_path / "run.gif"
    res = CliRunner().invoke(main, ["video", "four-rooms-tiny", "--store", str(store), "-o", str(out)])
    assert res.exit_code == 0, res.output
    frames = int(re.search(r"(\d+) frames", res.output).group(1))
    gif = Image.open(out)
    assert gif.n_frames == frames > 2
    gif.seek(frames - 1)
    last = np.asarray(gif.convert("RGB"))
    assert (last == PLAN).all(-1).sum() > 20  # the plan is drawn
    video = ["video", "four-rooms-tiny", "--store", str(store)]
    for bad, message in [("run.avi", "write a .gif or .mp4 file"), ("", "write a .gif or .mp4 file")]:
        res = CliRunner().invoke(main, [*video, "-o", str(tmp_path / bad)])
        assert res.exit_code == 2 and message in res.output and len(res.output.strip().splitlines()) == 1
    res = CliRunner().invoke(main, [*video, "--episodes", "0", "-o", "x.gif"])
    assert res.exit_code == 2 and "--episodes" in res.output
    if shutil.which("ffmpeg") is None:
        res = CliRunner().invoke(main, [*video, "-o", str(tmp_path / "a.mp4")])
        assert res.exit_code == 2 and "needs ffmpeg" in res.output
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run.gif"]  # nothing half-written


def test_option_clock_bench_replays_the_recorded_evaluations(script_run):
    """bench/option_clock.py replays each round's evaluate job from the store: with the clock the job ran
    with it must give the recorded success (the rooms observe no time, so the other clock gives it too)."""
    _, store = script_run
    data = store.parent / "replay-data"
    out = subprocess.run([sys.executable, str(ROOT / "bench" / "option_clock.py"), "--store", str(store),
                          "four-rooms-tiny", "--results-data", str(data)], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    rows = [line.split() for line in out.stdout.splitlines() if line.split()[:1] in (["1"], ["2"])]
    recorded = avi_orch.load_run(store, "four-rooms-tiny").evaluations.success_rate.tolist()
    assert [int(r[0]) for r in rows] == [1, 2] and max(recorded) > 0.5  # a policy that learned
    for row, success in zip(rows, recorded, strict=True):
        assert float(row[3]) == float(row[4]) == float(row[6]) == round(success, 3) and row[5] == "option"
    # --results-data keeps the other clock's successes as an experiment folder that redraw reads
    kept = read_experiment(data)["evaluations"]
    assert kept.task.unique().tolist() == ["four-rooms-tiny (episode clock, replayed)"]
    assert kept.iteration.tolist() == [1, 2] and kept.success_rate.tolist() == pytest.approx(recorded, abs=1e-9)
    assert (kept.recorded_clock == "option").all()
    assert kept.recorded_success_rate.tolist() == pytest.approx(recorded, abs=1e-9)
    written, _ = redraw(data, store.parent / "replay-figures")
    assert sorted(p.name for p in written) == ["replay-data-success-minutes.png", "replay-data-success.png"]
    (store.parent / "a-file").write_text("x")
    refused = subprocess.run([sys.executable, str(ROOT / "bench" / "option_clock.py"), "--store", str(store),
                              "four-rooms-tiny", "--results-data", str(store.parent / "a-file")],
                             capture_output=True, text=True, timeout=300)
    assert refused.returncode == 1 and "--results-data" in refused.stderr and "is a file" in refused.stderr
    assert "Traceback" not in refused.stderr and (store.parent / "a-file").read_text() == "x"
    bad = subprocess.run([sys.executable, str(ROOT / "bench" / "option_clock.py"), "--store", str(store), "nope"],
                         capture_output=True, text=True, timeout=300)
    assert bad.returncode == 1 and "no run 'nope'" in bad.stderr and "Traceback" not in bad.stderr
