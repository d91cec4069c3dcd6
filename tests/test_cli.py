import re
import subprocess
import sys

from click.testing import CliRunner

from avi_orch.cli import main

from .conftest import JOBS


def test_bad_task_fails_before_any_job(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text('name = "x"\n[avi]\nrounds = 0\n')
    result = CliRunner().invoke(main, ["run", str(bad), "--store", str(tmp_path / "store")])
    assert result.exit_code == 2
    assert "avi.rounds: must be positive" in result.output
    assert not (tmp_path / "store").exists()


def test_check_lists_edges():
    result = CliRunner().invoke(main, ["check", str(JOBS / "nine_rooms.toml")])
    assert result.exit_code == 0 and "18 options" in result.output


def test_run_results_and_runs_commands(tmp_path):
    store = str(tmp_path / "s")
    cmd = [sys.executable, "-m", "avi_orch.cli", "run", str(JOBS / "four_rooms_tiny.toml"), "--store", store,
           "--workers", "2"]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    assert "round  3/3" in out.stdout
    runner = CliRunner()
    res = runner.invoke(main, ["results", "four-rooms-tiny", "--store", store, "--format", "csv"])
    assert res.exit_code == 0 and res.output.splitlines()[0].startswith("run,iteration,samples,success_rate")
    listed = runner.invoke(main, ["runs", "--store", store]).output
    assert "four-rooms-tiny" in listed and re.search(r"20\d\d-\d\d-\d\d \d\d:\d\d:\d\d", listed)  # a date
    # the same command again resumes: nothing is recomputed
    again = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert again.returncode == 0 and "(resuming)" in again.stdout
    changed = tmp_path / "changed.toml"
    changed.write_text((JOBS / "four_rooms_tiny.toml").read_text().replace("episodes = 100", "episodes = 50"))
    refused = runner.invoke(main, ["run", str(changed), "--store", store])
    assert refused.exit_code == 2 and "different task" in refused.output


def test_set_overrides_run_and_check_and_the_store_comes_from_the_environment(tmp_path, monkeypatch):
    store = str(tmp_path / "s")
    cmd = [sys.executable, "-m", "avi_orch.cli", "run", str(JOBS / "four_rooms_tiny.toml"), "--store", store,
           "--workers", "1", "--set", "avi.rounds=1"]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    assert "round  1/1" in out.stdout and "round  2/" not in out.stdout
    monkeypatch.setenv("AVI_ORCH_STORE", store)  # no --store: the variable names it
    res = CliRunner().invoke(main, ["results", "four-rooms-tiny", "--format", "csv"])
    assert res.exit_code == 0 and len(res.output.strip().splitlines()) == 2  # the header and round 1
    resolved = CliRunner().invoke(main, ["check", str(JOBS / "nine_rooms.toml"), "--set", "avi.rounds=7",
                                         "--resolved"])
    assert resolved.exit_code == 0
    import tomllib
    assert tomllib.loads(resolved.output)["avi"]["rounds"] == 7
    bad = CliRunner().invoke(main, ["check", str(JOBS / "nine_rooms.toml"), "--set", "avi.rounds=-1"])
    assert bad.exit_code == 2 and "avi.rounds: must be positive" in bad.output
    # resume --set goes on for more rounds; the finished round is not recomputed
    refused = CliRunner().invoke(main, ["resume", "four-rooms-tiny", "--set", "learner.iterations=5"])
    assert refused.exit_code == 2 and "--set learner.iterations: it would change what run" in refused.output
    more = CliRunner().invoke(main, ["resume", "four-rooms-tiny", "--set", "avi.rounds=2", "--workers", "0"])
    assert more.exit_code == 0, more.output
    assert "round  1/2" in more.output and "round  2/2" in more.output
    from avi_orch import load_run
    run = load_run(store, "four-rooms-tiny")
    assert list(run.evaluations.iteration) == [1, 2] and run.task.avi.rounds == 2
    jobs = run.table("jobs")
    assert (jobs[jobs["round"] == 1].kind == "train").sum() == 3  # round 1's options trained once


def test_results_shows_dates_and_stops_at_a_limit(tmp_path):
    store = str(tmp_path / "s")
    cmd = [sys.executable, "-m", "avi_orch.cli", "run", str(JOBS / "four_rooms_tiny.toml"), "--store", store,
           "--workers", "1", "--set", "avi.rounds=1"]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    jobs = CliRunner().invoke(main, ["results", "four-rooms-tiny", "--store", store, "--table", "jobs", "--limit", "2"])
    lines = jobs.output.strip().splitlines()
    assert jobs.exit_code == 0 and len(lines) == 4 and re.match(r"\.\.\. \d+ more rows", lines[-1])
    assert re.search(r"20\d\d-\d\d-\d\d \d\d:\d\d:\d\d", lines[1]) and "e+09" not in jobs.output
    raw = CliRunner().invoke(main, ["results", "four-rooms-tiny", "--store", store, "--table", "jobs",
                                    "--format", "csv"])
    assert raw.exit_code == 0 and "more rows" not in raw.output  # csv: every row, the stored numbers
    assert len(raw.output.strip().splitlines()) > 4
    watched = CliRunner().invoke(main, ["status", "four-rooms-tiny", "--store", store, "--watch", "--every", "0.5"])
    assert watched.exit_code == 0 and watched.output.count("rounds done: 1/1") == 1  # a finished run: one look
    assert "watching" not in watched.output
    bad = CliRunner().invoke(main, ["status", "four-rooms-tiny", "--store", store, "--watch", "--every", "0"])
    assert bad.exit_code == 2 and "--every" in bad.output
