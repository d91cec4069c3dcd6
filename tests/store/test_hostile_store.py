"""Issue 27, replayed: a store owns only what it made, no repair loses a run, every byte read is verified,
and careless input is one line. Real runs, real files, real SQLite; the cases' numbers are the issue's.

Cases 6, 10-13 and 21 (task limits) are in tests/test_task_limits.py, 9 and 18 (a store that stops
answering) in tests/store/test_remote_deadlines.py, 22 (a killed worker) in
tests/test_scheduler_attribution.py, and 7 (a superseded remote catalog) in tests/store/test_remote.py.
"""

from __future__ import annotations

import os
import shutil
import sqlite3
import subprocess
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from avi_orch import open_store
from avi_orch.learners.base import load_checkpoint, save_atomically
from avi_orch.store import StoreError
from avi_orch.store import fsck as store_fsck
from avi_orch.store.layout import MARKER

from ..test_resume import TINY, ars_train_spec, run_cli
from .test_fsck import one_line_error

RUN = "r"
TABLES = ("evaluations", "adp", "plans", "distributions", "catalog")


def tables(store: Path) -> dict[str, pd.DataFrame]:
    s = open_store(store, readonly=True)
    try:
        return {name: s.table(name, run=RUN) for name in TABLES}
    finally:
        s.close()  # an open catalog would keep a mount busy


def files_under(folder: Path) -> dict[str, bytes]:
    return {p.relative_to(folder).as_posix(): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def made(tiny_finished) -> tuple[Path, dict[str, pd.DataFrame]]:
    """The session's finished two-round run of the tiny task (read only), and its tables."""
    return tiny_finished[0], tables(tiny_finished[0])


@pytest.fixture
def store(made, tmp_path) -> Path:
    copy = tmp_path / "s"
    shutil.copytree(made[0], copy, symlinks=True)
    return copy


@pytest.fixture
def victim(tmp_path) -> Path:
    """A folder outside every store, with files named as the store names its own."""
    folder = tmp_path / "victim"
    (folder / "ab").mkdir(parents=True)
    for name in ("notes.txt", "0123456789abcdef0123456789abcdef.1.2.parquet", "manifest.1.2.tmp",
                 "ab" * 16 + ".1.tmp", "ab/" + "ab" * 16 + ".parquet", "ab/data.pt"):
        (folder / name).write_text("keep me")
    return folder


# ---------------------------------------------------------------------- 1-4: the store owns only what it made
def test_1_a_folder_that_is_not_a_store_is_refused_and_left_as_it_was(tmp_path):
    folder = tmp_path / "project"
    (folder / "tmp").mkdir(parents=True)
    (folder / "checkpoints").mkdir()
    (folder / "tmp" / "notes.txt").write_text("mine")
    (folder / "checkpoints" / "model.1.tmp").write_text("mine")
    before = files_under(folder)
    for command in (("run", TINY), ("sweep", TINY)):
        line = one_line_error(run_cli(*command, "--store", folder))
        assert "is not empty" in line and "not an avi-orch store" in line and MARKER in line
    assert files_under(folder) == before and sorted(p.name for p in folder.iterdir()) == ["checkpoints", "tmp"]


def test_1_a_store_removes_only_the_temporary_files_it_names_itself(store):
    foreign = {"notes.txt": "mine", "0123456789abcdef0123456789abcdef.1.2.parquet.bak": "mine", "x.999999.tmp": "m"}
    for name, text in foreign.items():
        (store / "tmp" / name).write_text(text)
    (store / "checkpoints" / "my-model.999999.tmp").write_text("mine")
    stale = store / "tmp" / f"{'cd' * 16}.999999999.1.parquet"  # ours, and its writer (no such pid) is gone
    stale.write_text("half")
    assert run_cli("resume", RUN, "--store", store, "--workers", "0").returncode == 0
    assert not stale.exists()
    assert all((store / "tmp" / name).read_text() == text for name, text in foreign.items())
    assert (store / "checkpoints" / "my-model.999999.tmp").exists()


def test_1_an_empty_folder_becomes_a_store_and_so_does_the_repos_default(tmp_path):
    (tmp_path / "empty").mkdir()
    open_store(tmp_path / "empty", create=True).close()
    assert (tmp_path / "empty" / MARKER).is_file()
    default = tmp_path / "artifacts"  # `make pipeline`'s store as a clone has it: a README only
    shutil.copytree(Path(__file__).resolve().parents[2] / "artifacts", default)
    assert sorted(p.name for p in default.iterdir()) == ["README.md"]
    open_store(default, create=True).close()
    assert (default / MARKER).is_file() and (default / "README.md").is_file()


@pytest.mark.parametrize("command", [("resume", RUN), ("fsck", "--yes"), ("gc", "--yes"), ("fsck", "--rebuild")])
def test_2_a_tmp_that_is_a_link_is_refused_and_its_target_untouched(store, victim, command):
    shutil.rmtree(store / "tmp")
    (store / "tmp").symlink_to(victim, target_is_directory=True)
    before = files_under(victim)
    line = one_line_error(run_cli(*command, "--store", store))
    assert f"{store / 'tmp'} is a symbolic link" in line
    assert files_under(victim) == before


def test_3_fsck_follows_no_link_under_objects(store, victim, made):
    (store / "objects" / "policy_x").symlink_to(victim, target_is_directory=True)
    (store / "objects" / "adp" / "zz").symlink_to(victim / "ab", target_is_directory=True)
    before = files_under(victim)
    report = run_cli("fsck", "--store", store)
    assert report.returncode == 1 and "objects/policy_x is a symbolic link" in report.stdout
    for command in (("fsck", "--yes"), ("fsck", "--rebuild", "--yes"), ("gc", "--yes")):
        run_cli(*command, "--store", store)
        assert files_under(victim) == before, command
    for name, df in tables(store).items():
        pd.testing.assert_frame_equal(df, made[1][name], obj=name)


def test_4_a_renamed_run_folder_is_never_rebuilt_into_an_empty_run(store, made):
    (store / "runs" / RUN).rename(store / "runs" / "renamed")
    for command in (("fsck", "--rebuild"), ("gc", "--yes"), ("runs",)):
        line = one_line_error(run_cli(*command, "--store", store))
        assert "runs/renamed holds the manifest of run 'r'" in line and f"{store}/runs/{RUN}" in line
    assert run_cli("fsck", "--store", store).returncode == 1
    (store / "runs" / "renamed").rename(store / "runs" / RUN)
    assert run_cli("fsck", "--store", store).returncode == 0
    assert "0 unreferenced artifacts" in run_cli("gc", "--yes", "--store", store).stdout
    for name, df in tables(store).items():
        pd.testing.assert_frame_equal(df, made[1][name], obj=name)


def test_4_a_run_json_that_names_another_run_is_one_line(store):
    manifest = store / "runs" / RUN / "run.json"
    manifest.write_text(manifest.read_text().replace('"name": "r"', '"name": "other"'))
    line = one_line_error(run_cli("fsck", "--rebuild", "--store", store))
    assert "holds the manifest of run 'other'" in line and "nothing was changed" in line


def test_4_a_lost_refs_table_refuses_gc_and_the_rebuild_restores_it_from_the_job_log(store, made):
    db = sqlite3.connect(store / "catalog.sqlite")
    db.execute("DELETE FROM refs")
    db.commit()
    db.close()
    (store / "runs" / RUN / "refs.jsonl").unlink()  # and the run's own copy of them
    payloads = files_under(store / "objects")
    line = one_line_error(run_cli("gc", "--yes", "--store", store))
    assert "missing from the catalog" in line and "--rebuild" in line
    assert files_under(store / "objects") == payloads
    assert "lost refs" in run_cli("fsck", "--store", store).stdout
    assert run_cli("fsck", "--rebuild", "--store", store).returncode == 0
    assert "0 unreferenced artifacts" in run_cli("gc", "--yes", "--store", store).stdout
    for name, df in tables(store).items():  # the job log gives every ref back (wall clocks aside)
        if "wall_seconds" in df:
            df, expected = df.drop(columns="wall_seconds"), made[1][name].drop(columns="wall_seconds")
        else:
            expected = made[1][name]
        pd.testing.assert_frame_equal(df, expected, obj=name)


# ---------------------------------------------------------------------- 5, 8: every byte read is verified
def test_5_a_checkpoint_carries_its_checksum_and_a_flipped_bit_is_refused(tmp_path):
    import torch

    path = tmp_path / "checkpoints" / f"{'ab' * 16}.pt"
    save_atomically(path, lambda f: torch.save({"w": torch.arange(1000.0)}, f))
    assert torch.equal(load_checkpoint(path)["w"], torch.arange(1000.0))
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0x10
    path.write_bytes(bytes(data))
    assert load_checkpoint(path) is None and not path.exists()  # never loaded; it only costs the job's work


def test_5_a_job_resumed_from_a_damaged_checkpoint_starts_over_with_the_same_numbers(tmp_path, monkeypatch):
    from avi_orch import stages
    from avi_orch.learners.ars import ARS
    from avi_orch.stages import STAGES
    from avi_orch.store import read_payload

    spec = ars_train_spec(tmp_path)
    uninterrupted = read_payload(tmp_path, stages.execute(spec).ref)
    real_save = ARS._save
    calls = []

    def save_then_die(*args):
        real_save(*args)
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt

    monkeypatch.setattr(ARS, "_save", staticmethod(save_then_die))
    with pytest.raises(KeyboardInterrupt):
        STAGES["train"].run(spec)
    checkpoint = spec.checkpoint.with_suffix(".pt")
    data = bytearray(checkpoint.read_bytes())
    data[-100] ^= 0x01  # one bit, deep in the tensors
    checkpoint.write_bytes(bytes(data))
    report = store_fsck.damaged_checkpoints(tmp_path)
    assert report == [checkpoint]
    monkeypatch.setattr(ARS, "_save", staticmethod(real_save))
    second = stages.execute(spec)
    assert "resumed_from_iteration" not in second.meta or second.meta["resumed_from_iteration"] == 0
    resumed = read_payload(tmp_path, second.ref)
    for k in uninterrupted:
        assert np.array_equal(uninterrupted[k].numpy(), resumed[k].numpy()), k


def test_5_fsck_reports_a_damaged_checkpoint_and_yes_removes_it(store):
    bad = store / "checkpoints" / f"{'ef' * 16}.pt"
    bad.write_bytes(b"avi-orch-checked sha256:" + b"0" * 64 + b"\nnot what was hashed")
    out = run_cli("fsck", "--store", store)
    assert out.returncode == 1 and "damaged checkpoints" in out.stdout
    assert run_cli("fsck", "--yes", "--store", store).returncode == 0 and not bad.exists()


def _drop_evaluation(store: Path) -> str:
    s = open_store(store)
    key = s.refs("evaluate", run=RUN).key.iloc[-1]
    s.quarantine(s.ref(key))
    s.close()
    return key


@pytest.mark.parametrize("damage", ["quarantined evaluation", "dropped refs", "broken json", "truncated job log"])
def test_8_fsck_says_what_each_run_lacks(store, damage):
    if damage == "quarantined evaluation":
        key = _drop_evaluation(store)
        expect = f"runs lacking outputs: run {RUN}: evaluate - round 2 ({key})"
    elif damage == "dropped refs":
        db = sqlite3.connect(store / "catalog.sqlite")
        db.execute("DELETE FROM refs WHERE stage = 'plan'")
        db.commit()
        expect = "lost refs: run r: plan - round 1"
    elif damage == "broken json":
        db = sqlite3.connect(store / "catalog.sqlite")
        db.execute("UPDATE artifacts SET meta = '{not json' WHERE kind = 'adp'")
        db.commit()
        expect = "damaged catalog rows: artifact"
    else:
        log = sorted((store / "runs" / RUN / "jobs").glob("*.parquet"))[0]
        os.truncate(log, log.stat().st_size // 2)
        expect = f"unreadable job logs: runs/{RUN}/jobs/{log.name}"
    out = run_cli("fsck", "--store", store)
    assert out.returncode == 1 and expect in out.stdout, out.stdout
    assert "problems" in out.stdout.strip().splitlines()[-1]


# ---------------------------------------------------------------------- 14-17: one line, the right code
def test_14_garbage_json_in_the_catalog_is_one_line_and_a_rebuild_mends_it(store, made):
    db = sqlite3.connect(store / "catalog.sqlite")
    db.execute("UPDATE artifacts SET meta = 'garbage', config = 'garbage'")
    db.execute("UPDATE runs SET options_from = 'garbage'")
    db.commit()
    db.close()
    for command in (("status", RUN), ("resume", RUN, "--workers", "0")):
        line = one_line_error(run_cli(*command, "--store", store))
        assert "is not JSON" in line and "--rebuild" in line
    assert run_cli("fsck", "--rebuild", "--store", store).returncode == 0
    assert run_cli("status", RUN, "--store", store).returncode == 0
    pd.testing.assert_frame_equal(tables(store)["evaluations"], made[1]["evaluations"])


def test_14_a_truncated_job_log_breaks_nothing_and_fsck_sets_it_aside(store):
    log = sorted((store / "runs" / RUN / "jobs").glob("*.parquet"))[0]
    n = len(open_store(store).table("jobs", run=RUN))
    os.truncate(log, 40)
    for command in (("status", RUN), ("results", RUN, "--table", "jobs"), ("export", RUN, "--to", store.parent / "x")):
        out = run_cli(*command, "--store", store)
        assert out.returncode == 0 and "skipping the unreadable job-log file" in out.stderr, (command, out.stderr)
    out = run_cli("fsck", "--rebuild", "--store", store)
    assert out.returncode == 0 and "set aside 1 unreadable job-log files" in out.stdout
    assert not log.exists() and len(list((store / "quarantine").glob("runs--r--jobs--*"))) == 1
    assert len(open_store(store).table("jobs", run=RUN)) == n - 1
    assert run_cli("fsck", "--store", store).returncode == 0


def test_15_sweep_with_a_file_as_store_or_no_workers_is_one_line(tmp_path):
    (tmp_path / "file").write_text("x")
    assert "is not a folder" in one_line_error(run_cli("sweep", TINY, "--store", tmp_path / "file"))
    assert "is not a folder" in one_line_error(run_cli("sweep", TINY, "--store", "/dev/null"))
    assert "--workers: must be >= 1" in one_line_error(run_cli("sweep", TINY, "--workers", "0",
                                                               "--store", tmp_path / "s"))
    assert not (tmp_path / "s").exists()


def test_16_fsck_of_a_folder_it_may_not_read_is_one_line(tmp_path):
    line = one_line_error(run_cli("fsck", "--store", tmp_path / "nothing-here"))
    assert "no avi-orch store" in line
    (tmp_path / "f").write_text("x")
    assert "no avi-orch store" in one_line_error(run_cli("fsck", "--store", tmp_path / "f"))


@pytest.fixture
def read_only(store, tmp_path):
    """The store on a read-only bind mount (root can write anywhere else, so chmod would not do)."""
    mount = tmp_path / "ro"
    mount.mkdir()
    if subprocess.run(["mount", "--bind", str(store), str(mount)], capture_output=True).returncode != 0:
        pytest.skip("no bind mounts here (needs root in a mount namespace)")
    try:
        if subprocess.run(["mount", "-o", "remount,bind,ro", str(mount)], capture_output=True).returncode != 0:
            pytest.skip("no read-only remount here")
        yield mount
    finally:
        if subprocess.run(["umount", str(mount)], capture_output=True).returncode != 0:
            subprocess.run(["umount", "-l", str(mount)], capture_output=True)  # detached once nothing uses it


def test_17_a_read_only_store_can_be_read_and_checked(read_only, made):
    with pytest.raises(OSError):
        (read_only / "probe").write_text("x")
    for command in (("runs",), ("status", RUN), ("results", RUN), ("results", RUN, "--table", "jobs")):
        out = run_cli(*command, "--store", read_only)
        assert out.returncode == 0 and not out.stderr, (command, out.stderr)
    out = run_cli("fsck", "--store", read_only)
    assert out.returncode == 0 and "the store is clean" in out.stdout, out.stdout + out.stderr
    for name, df in tables(read_only).items():
        pd.testing.assert_frame_equal(df, made[1][name], obj=name)
    line = one_line_error(run_cli("resume", RUN, "--store", read_only))  # writing is refused, in one line
    assert "writable" in line


# ---------------------------------------------------------------------- 19, 20, 23: careless options
@pytest.mark.parametrize(("seeds", "expect"), [("5-3", "runs backwards; write it low to high, 3-5"),
                                               ("0-1000000000", "at most 10,000 seeds"),
                                               ("a", "is not a seed"), (",", "no seeds"), ("-1", "is not a seed")])
def test_19_20_careless_seeds_are_one_line_and_make_no_store(tmp_path, seeds, expect):
    assert expect in one_line_error(run_cli("sweep", TINY, "--seeds", seeds, "--store", tmp_path / "s"))
    assert not (tmp_path / "s").exists()


def test_20_an_over_long_sweep_name_and_an_unreachable_dask_make_no_store(tmp_path):
    long_name = "a" * 200  # over the limit by itself (a --set name= is not repeated in the run names)
    line = one_line_error(run_cli("sweep", TINY, "--set", f"name={long_name}", "--store", tmp_path / "s"))
    assert "is not a valid name" in line and not (tmp_path / "s").exists()
    (tmp_path / "empty").mkdir()
    quick = os.environ | {"DASK_DISTRIBUTED__COMM__TIMEOUTS__CONNECT": "2s"}  # nothing listens on port 9
    for store in (tmp_path / "new", tmp_path / "empty"):
        line = one_line_error(run_cli("run", TINY, "--store", store, "--dask", "tcp://127.0.0.1:9", env=quick), 2)
        assert "no Dask scheduler answers there" in line
    assert not (tmp_path / "new").exists() and not any((tmp_path / "empty").iterdir())


@pytest.mark.parametrize("args", [("run", "x.toml", "--workers", "abc"), ("run", "x.toml", "--seed", "nan"),
                                  ("results", "--table", "nope"), ("plot", "r", "-o", "/tmp"), ("check", "/tmp"),
                                  ("nosuch",), ("run",)])
def test_23_clicks_usage_errors_are_one_line_with_exit_2(args):
    line = one_line_error(run_cli(*args))
    assert "(see 'avi-orch" in line


def test_a_store_refuses_a_link_in_its_own_place_through_the_api(store, victim):
    shutil.rmtree(store / "checkpoints")
    (store / "checkpoints").symlink_to(victim, target_is_directory=True)
    with pytest.raises(StoreError, match="is a symbolic link"):
        open_store(store)
