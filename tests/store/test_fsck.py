"""A damaged catalog, a rebuild from the payloads, a full disk: real runs, real files, real SQLite."""

import os
import shutil
import sqlite3
import subprocess
from pathlib import Path

import pandas as pd
import pytest

from avi_orch import open_store
from avi_orch.store import write_payload

from ..test_resume import TINY, run_cli

RUN = "r"
TABLES = ("evaluations", "adp", "plans", "runs", "catalog")


def one_line_error(out: subprocess.CompletedProcess, code: int = 2) -> str:
    assert out.returncode == code, (out.returncode, out.stderr)
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("avi-orch: error: "), out.stderr
    return lines[0]


def snapshot(store: Path) -> dict[str, pd.DataFrame]:
    s = open_store(store)
    return {name: s.table(name, run=RUN) if name != "runs" else s.table("runs") for name in TABLES}


def done_jobs(store: Path) -> int:
    return int((open_store(store).table("jobs", run=RUN).status == "done").sum())


@pytest.fixture(scope="module")
def made(tmp_path_factory):
    """A store made by a real two-round run of the tiny task, copied as the run left it (every catalog
    row still in the WAL: a reader held the catalog open, so no checkpoint ran), and its tables."""
    root = tmp_path_factory.mktemp("made")
    task = root / "tiny.toml"
    task.write_text(TINY.read_text().replace("rounds = 3", "rounds = 2"))
    open_store(root / "live", create=True).close()
    reader = sqlite3.connect(root / "live" / "catalog.sqlite")
    reader.execute("SELECT COUNT(*) FROM runs").fetchone()
    out = run_cli("run", task, "--store", root / "live", "--name", RUN, "--workers", "2")
    assert out.returncode == 0, out.stderr
    shutil.copytree(root / "live", root / "s")
    reader.close()
    return root / "s", snapshot(root / "live")


@pytest.fixture
def store(made, tmp_path):
    copy = tmp_path / "s"
    shutil.copytree(made[0], copy)
    return copy


def test_a_made_store_is_clean(store):
    out = run_cli("fsck", "--store", store)
    assert out.returncode == 0 and "the store is clean" in out.stdout, out.stdout + out.stderr


@pytest.mark.parametrize("damage", ["truncated", "garbage"])
def test_a_damaged_catalog_is_one_line_with_the_fix(store, damage):
    catalog = store / "catalog.sqlite"
    db = sqlite3.connect(catalog)  # the WAL's rows into the file first, so the damage is to all of it
    db.execute("PRAGMA wal_checkpoint(TRUNCATE)")
    db.close()
    if damage == "truncated":
        os.truncate(catalog, catalog.stat().st_size // 3)
    else:
        catalog.write_bytes(os.urandom(8192))
    for command in (("runs",), ("status", RUN), ("results", RUN), ("resume", RUN)):
        line = one_line_error(run_cli(*command, "--store", store))
        assert str(catalog) in line and "damaged" in line
        assert f"'avi-orch fsck --store {store} --rebuild'" in line


def test_an_empty_catalog_beside_payloads_points_at_fsck(store):
    for side in ("catalog.sqlite-wal", "catalog.sqlite-shm"):
        (store / side).unlink(missing_ok=True)
    (store / "catalog.sqlite").write_bytes(b"")
    line = one_line_error(run_cli("runs", "--store", store))
    assert "is empty" in line and "--rebuild" in line
    one_line_error(run_cli("run", TINY, "--store", store, "--name", RUN))  # no run starts on it either
    assert (store / "catalog.sqlite").stat().st_size == 0  # and nothing was written into it


@pytest.mark.parametrize("lost", ["catalog", "wal"])
def test_rebuild_restores_the_runs_and_tables_and_resume_reruns_nothing(made, store, lost):
    _, before = made
    done = done_jobs(store)
    names = ["catalog.sqlite", "catalog.sqlite-wal", "catalog.sqlite-shm"] if lost == "catalog" else \
        ["catalog.sqlite-wal", "catalog.sqlite-shm"]  # the WAL of the killed writer holds the catalog's rows
    for name in names:
        (store / name).unlink(missing_ok=True)
    line = one_line_error(run_cli("runs", "--store", store))
    assert "--rebuild" in line
    out = run_cli("fsck", "--store", store, "--rebuild")
    assert out.returncode == 0, out.stdout + out.stderr
    assert "rebuilt the catalog: 1 runs" in out.stdout and "the store is clean" in out.stdout
    after = snapshot(store)
    for name, df in before.items():
        pd.testing.assert_frame_equal(df, after[name], obj=name)  # wall clocks, keys and creation times too
    assert run_cli("fsck", "--store", store).returncode == 0
    out = run_cli("resume", RUN, "--store", store, "--workers", "2")
    assert out.returncode == 0, out.stderr
    assert done_jobs(store) == done  # every job was found in the store: no new 'done' rows


def test_fsck_reports_a_flipped_byte_a_missing_payload_an_orphan_and_stale_tmp(made, store):
    catalog = open_store(store).table("catalog", run=RUN)
    adp = catalog[catalog.kind == "adp"].iloc[0]
    plan = catalog[catalog.kind == "plan"].iloc[-1]
    data = bytearray((store / adp.path).read_bytes())
    data[len(data) // 2] ^= 0x01
    (store / adp.path).write_bytes(bytes(data))
    (store / plan.path).unlink()
    orphan = write_payload(store, "evaluation", "f" * 32, pd.DataFrame({"x": [1.0]}))  # written, never committed
    dead = subprocess.Popen(["true"])
    dead.wait()
    (store / "tmp" / f"{'e' * 32}.{dead.pid}.1.parquet").write_bytes(b"half")
    out = run_cli("fsck", "--store", store)
    assert out.returncode == 1, out.stdout + out.stderr
    assert f"damaged: adp {adp.key}" in out.stdout and "checksum mismatch" in out.stdout
    assert f"missing: plan {plan.key}" in out.stdout
    assert f"orphans: {orphan.path}" in out.stdout and "stale tmp: tmp/" in out.stdout
    assert (store / adp.path).exists() and (store / orphan.path).exists()  # a check changes nothing

    out = run_cli("fsck", "--store", store, "--rebuild")  # the damaged payload goes to quarantine
    assert out.returncode == 1 and "quarantined" in out.stdout and "left out" in out.stdout, out.stdout
    assert not (store / adp.path).exists() and any((store / "quarantine").iterdir())
    assert any(store.glob("catalog.sqlite.damaged-*"))  # the replaced catalog is kept
    out = run_cli("fsck", "--store", store, "--yes")  # the orphan and the stale file go
    assert out.returncode == 0 and "removed 1 orphans and 1 stale" in out.stdout, out.stdout
    out = run_cli("resume", RUN, "--store", store, "--workers", "2")  # and the run recomputes what it lacks
    assert out.returncode == 0, out.stderr
    after = snapshot(store)
    for name in ("evaluations", "adp", "plans"):
        cols = [c for c in made[1][name] if c != "wall_seconds"]
        pd.testing.assert_frame_equal(made[1][name][cols], after[name][cols], obj=name)
    assert run_cli("fsck", "--store", store).returncode == 0


def test_a_store_below_a_file_is_one_line(tmp_path):
    (tmp_path / "file").write_text("x")
    line = one_line_error(run_cli("run", TINY, "--store", tmp_path / "file" / "s"))
    assert "is a file" in line
    line = one_line_error(run_cli("fsck", "--store", tmp_path / "nowhere"))
    assert "no avi-orch store" in line


@pytest.fixture
def mount(tmp_path):
    """Mount small tmpfs file systems (root only); unmounted afterwards."""
    mounted: list[Path] = []

    def make(name: str, options: str) -> Path:
        path = tmp_path / name
        path.mkdir()
        out = subprocess.run(["mount", "-t", "tmpfs", "-o", options, "tmpfs", str(path)], capture_output=True,
                             text=True)
        if out.returncode != 0:
            pytest.skip(f"cannot mount a tmpfs here ({out.stderr.strip() or 'mount failed'}): needs root")
        mounted.append(path)
        return path

    yield make
    for path in reversed(mounted):
        subprocess.run(["umount", "-l", str(path)], check=False)


def test_an_unwritable_store_is_one_line(made, mount):
    ro = mount("ro", "size=4m")
    shutil.copytree(made[0], ro / "s")
    subprocess.run(["mount", "-o", "remount,ro", str(ro)], check=True)
    line = one_line_error(run_cli("run", TINY, "--store", ro / "new"))
    assert f"cannot write {ro / 'new'} (Read-only file system); check that" in line
    out = run_cli("runs", "--store", ro / "s")  # SQLite reads a read-only WAL database only if its -shm is there
    assert out.returncode == 0 or "writable" in one_line_error(out)
    for command in (("resume", RUN), ("fsck", "--rebuild")):
        line = one_line_error(run_cli(*command, "--store", ro / "s"))
        assert str(ro / "s") in line and "writable" in line


@pytest.mark.parametrize("free_kib", [120, 400])
@pytest.mark.fault
def test_a_full_disk_ends_the_run_with_one_line_and_marks_it_interrupted(tmp_path, mount, free_kib):
    disk = mount("disk", "size=2m")
    filler = disk / "filler"  # leaves free_kib: the run fails part-way, wherever that falls
    filler.write_bytes(b"\0" * ((shutil.disk_usage(disk).free // 1024 - free_kib) * 1024))
    store = disk / "s"
    out = run_cli("run", TINY, "--store", store, "--workers", "2")
    line = one_line_error(out, 1)
    assert line.startswith("avi-orch: error: the store's disk is full (")
    assert f"free space, then 'avi-orch resume four-rooms-tiny --store {store}'" in line
    status = run_cli("status", "four-rooms-tiny", "--store", store)
    assert status.returncode == 0 and "status interrupted" in status.stdout, status.stdout + status.stderr
    assert list((store / "tmp").iterdir()) == []  # nothing half-written is left
    filler.unlink()
    out = run_cli("resume", "four-rooms-tiny", "--store", store, "--workers", "2")
    assert out.returncode == 0, out.stderr
    out = run_cli("fsck", "--store", store)
    assert out.returncode == 0, out.stdout
    assert open_store(store).run_info("four-rooms-tiny")["status"] == "done"
