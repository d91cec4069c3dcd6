"""The catalog of the artifact store: which artifacts exist, which runs used them, and the job log.

Layout under the store root (default ``artifacts/``)::

    catalog.sqlite              artifacts, runs, refs (which run used which artifact)
    objects/<kind>/<k[:2]>/<k>.parquet|.pt|.npz
    runs/<run>/task.toml        the task the run was started with
    runs/<run>/jobs/*.parquet   the job log, one file per execution attempt
    tmp/                        half-written files (cleaned on open)
    quarantine/                 artifacts that failed their checksum

An artifact's key is a hash of what produced it and of the code that did (``avi_orch.keys``), so
the same task and seed give the same keys under any run name or store path. Payloads
(``avi_orch.store.payloads``) are written to ``tmp/`` and renamed into place; their SHA-256 is
recorded here and verified on every read. Workers only write payloads; the coordinating process
alone writes the catalog. The store knows artifacts, runs and refs, not what the stages mean: the
results tables are built on it in ``avi_orch.tables``.
"""

from __future__ import annotations

import json
import os
import shutil
import sqlite3
import time
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

from avi_orch.config import NAME_PATTERN
from avi_orch.store.payloads import (
    FORMATS,
    ArtifactRef,
    ChecksumError,
    StoreError,
    payload_path,
    read_payload,
    sha256_of,
)

PRUNED = "pruned"  # the format of a catalog row whose payload was pruned (``gc --replays``)

_SCHEMA = """
CREATE TABLE IF NOT EXISTS artifacts (
    key TEXT PRIMARY KEY, kind TEXT NOT NULL, format TEXT NOT NULL, path TEXT NOT NULL,
    sha256 TEXT NOT NULL, bytes INTEGER NOT NULL, created REAL NOT NULL,
    parents TEXT NOT NULL, config TEXT NOT NULL, meta TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS runs (
    name TEXT PRIMARY KEY, task_name TEXT NOT NULL, task_hash TEXT NOT NULL, seed INTEGER NOT NULL,
    task TEXT NOT NULL, created REAL NOT NULL, status TEXT NOT NULL, options_from TEXT);
CREATE TABLE IF NOT EXISTS refs (
    run TEXT NOT NULL, key TEXT NOT NULL, stage TEXT NOT NULL, edge TEXT NOT NULL, round INTEGER NOT NULL,
    wall_seconds REAL NOT NULL, PRIMARY KEY (run, stage, edge, round));
"""


class Store:
    """An artifact store rooted at a folder. ``open_store(path)`` is the public entry point."""

    def __init__(self, root: str | Path, create: bool = True) -> None:
        self.root = Path(root)
        if not create and not (self.root / "catalog.sqlite").exists():
            raise StoreError(f"no avi-orch store at {self.root} (expected {self.root / 'catalog.sqlite'})")
        for sub in ("objects", "runs", "tmp", "quarantine", "checkpoints"):
            (self.root / sub).mkdir(parents=True, exist_ok=True)
        self._db = sqlite3.connect(self.root / "catalog.sqlite", timeout=60, isolation_level=None)
        for attempt in range(50):  # switching a new database to WAL can be refused while another opens it
            try:
                self._db.execute("PRAGMA journal_mode=WAL")
                self._db.executescript(_SCHEMA)
                break
            except sqlite3.OperationalError:
                if attempt == 49:
                    raise
                time.sleep(0.1)

    def close(self) -> None:
        self._db.close()

    # ------------------------------------------------------------------ artifacts
    def clean_tmp(self) -> int:
        """Remove half-written files left by writers that have died (their pid is in the name)."""
        n = 0
        for f in list((self.root / "tmp").iterdir()) + list((self.root / "checkpoints").glob("*.tmp")):
            try:  # payloads: <key>.<pid>.<ns><ext>; checkpoints: <name>.<pid>.tmp
                pid = int(f.name.split(".")[1 if f.parent.name == "tmp" else -2])
                os.kill(pid, 0)
                continue  # its writer is still alive (another run in this store)
            except (IndexError, ValueError, ProcessLookupError):
                pass
            except PermissionError:
                continue
            f.unlink(missing_ok=True)
            n += 1
        return n

    def commit(self, ref: ArtifactRef, parents: Iterable[str], config: dict[str, Any], meta: dict[str, Any]) -> None:
        self._db.execute(
            "INSERT OR REPLACE INTO artifacts VALUES (?,?,?,?,?,?,?,?,?,?)",
            (ref.key, ref.kind, ref.format, ref.path, ref.sha256, ref.bytes, time.time(),
             json.dumps(sorted(set(parents))), json.dumps(config, sort_keys=True, default=str),
             json.dumps(meta, sort_keys=True)),
        )

    def ref(self, key: str) -> ArtifactRef | None:
        row = self._db.execute("SELECT key, kind, format, path, sha256, bytes FROM artifacts WHERE key=?",
                               (key,)).fetchone()
        return ArtifactRef(*row) if row else None

    def meta(self, key: str) -> dict[str, Any]:
        return self._json_column("meta", key)

    def config(self, key: str) -> dict[str, Any]:
        """The config the artifact was committed with (its producing job's config and identity)."""
        return self._json_column("config", key)

    def _json_column(self, column: str, key: str) -> dict[str, Any]:
        row = self._db.execute(f"SELECT {column} FROM artifacts WHERE key=?", (key,)).fetchone()
        if row is None:
            raise StoreError(f"no artifact with key {key}")
        return json.loads(row[0])

    def verified(self, key: str) -> ArtifactRef | None:
        """The artifact if it exists and checks out; a damaged one is quarantined and forgotten."""
        ref = self.ref(key)
        if ref is None or ref.format == PRUNED:
            return None
        if self.intact(ref):
            return ref
        self.quarantine(ref)
        return None

    def intact(self, ref: ArtifactRef) -> bool:
        """Whether the payload exists and matches its size and checksum (changes nothing)."""
        path = payload_path(self.root, ref)
        return path.exists() and path.stat().st_size == ref.bytes and sha256_of(path) == ref.sha256

    def quarantine(self, ref: ArtifactRef) -> None:
        path = payload_path(self.root, ref)
        if path.exists():
            shutil.move(str(path), self.root / "quarantine" / f"{ref.key}.{int(time.time())}{FORMATS[ref.format]}")
        self._db.execute("DELETE FROM artifacts WHERE key=?", (ref.key,))

    def read(self, key: str) -> pd.DataFrame | dict[str, Any]:
        ref = self.ref(key)
        if ref is None:
            raise StoreError(f"no artifact with key {key} in the catalog (a damaged one is quarantined and "
                             "forgotten); 'avi-orch resume RUN' recomputes what a run is missing")
        try:
            return read_payload(self.root, ref)
        except ChecksumError:
            self.quarantine(ref)
            raise

    # ------------------------------------------------------------------ runs
    def run_info(self, name: str) -> dict[str, Any] | None:
        cur = self._db.execute("SELECT * FROM runs WHERE name=?", (name,))
        row = cur.fetchone()
        return dict(zip([c[0] for c in cur.description], row, strict=True)) if row else None

    def run_dir(self, name: str) -> Path:
        """The folder of run ``name`` (a name that could leave ``runs/`` is refused)."""
        if not NAME_PATTERN.fullmatch(name) or ".." in name:
            raise StoreError(f"run name {name[:40]!r} is not valid; use letters, digits, '.', '_' or '-'")
        return self.root / "runs" / name

    def create_run(self, name: str, task_name: str, task_hash: str, seed: int, task_toml: str,
                   options_from: str | None = None) -> None:
        run_dir = self.run_dir(name)
        self._db.execute("INSERT INTO runs VALUES (?,?,?,?,?,?,?,?)",
                         (name, task_name, task_hash, seed, task_toml, time.time(), "running", options_from))
        (run_dir / "jobs").mkdir(parents=True, exist_ok=True)
        (run_dir / "task.toml").write_text(task_toml)

    def update_run_task(self, name: str, task_hash: str, seed: int, task_toml: str) -> None:
        self._db.execute("UPDATE runs SET task_hash=?, seed=?, task=? WHERE name=?", (task_hash, seed, task_toml, name))
        (self.run_dir(name) / "task.toml").write_text(task_toml)

    def set_status(self, name: str, status: str) -> None:
        self._db.execute("UPDATE runs SET status=? WHERE name=?", (status, name))

    def add_ref(self, run: str, key: str, stage: str, edge: str, round_: int, wall_seconds: float) -> None:
        """Record that ``run`` used ``key``; a ref that already points at the same key keeps its wall
        clock, so re-running a finished run changes no table."""
        self._db.execute("INSERT INTO refs VALUES (?,?,?,?,?,?) ON CONFLICT (run, stage, edge, round) DO UPDATE "
                         "SET key = excluded.key, wall_seconds = excluded.wall_seconds WHERE refs.key != excluded.key",
                         (run, key, stage, edge, round_, wall_seconds))

    def ref_wall(self, run: str, key: str) -> float:
        row = self._db.execute("SELECT MAX(wall_seconds) FROM refs WHERE run=? AND key=?", (run, key)).fetchone()
        return float(row[0]) if row and row[0] is not None else float("nan")

    def run_refs(self, run: str) -> pd.DataFrame:
        return pd.read_sql_query("SELECT * FROM refs WHERE run=? ORDER BY round, stage, edge", self._db,
                                 params=(run,))

    def elapsed(self, run: str) -> float:
        row = self._db.execute("SELECT MAX(wall_seconds) FROM refs WHERE run=?", (run,)).fetchone()
        return float(row[0] or 0.0)

    def log_job(self, run: str, record: dict[str, Any]) -> None:
        """Append one execution attempt to the run's job log (one Parquet file, atomically)."""
        jobs = self.run_dir(run) / "jobs"
        jobs.mkdir(parents=True, exist_ok=True)
        name = f"{time.time_ns()}-{record['kind']}-{record['key'][:12]}-a{record['attempt']}.parquet"
        tmp = self.root / "tmp" / f"jobs.{os.getpid()}.{name}"
        pq.write_table(pa.Table.from_pylist([record]), tmp)
        os.replace(tmp, jobs / name)

    def unreferenced(self) -> pd.DataFrame:
        """Artifacts that no run's refs point at (candidates for ``gc``)."""
        return pd.read_sql_query("SELECT key, kind, path, bytes FROM artifacts WHERE key NOT IN "
                                 "(SELECT DISTINCT key FROM refs) ORDER BY kind, key", self._db)

    def superseded(self, kinds: Iterable[str]) -> pd.DataFrame:
        """Artifacts of ``kinds`` that every run referencing them has a newer round of, for the same
        edge (for ``gc --replays``): only the newest is needed to go on; older ones only let an
        earlier round be re-run."""
        kinds = list(kinds)
        if not kinds:
            return pd.DataFrame(columns=["key", "kind", "path", "bytes"])
        marks = ",".join("?" * len(kinds))
        return pd.read_sql_query(
            f"SELECT key, kind, path, bytes FROM artifacts a WHERE kind IN ({marks}) AND format != ? AND NOT EXISTS ("
            " SELECT 1 FROM refs r WHERE r.key = a.key AND NOT EXISTS ("
            "  SELECT 1 FROM refs n WHERE n.run = r.run AND n.stage = a.kind AND n.edge = r.edge"
            "  AND n.round > r.round))"
            " AND EXISTS (SELECT 1 FROM refs r WHERE r.key = a.key) ORDER BY key", self._db, params=(*kinds, PRUNED))

    def prune(self, keys: Iterable[str]) -> None:
        """Remove payloads but keep their catalog rows, marked pruned: the jobs that made them stay done."""
        for key in keys:
            ref = self.ref(key)
            if ref is not None and ref.format != PRUNED:
                payload_path(self.root, ref).unlink(missing_ok=True)
                self._db.execute("UPDATE artifacts SET format=?, bytes=0 WHERE key=?", (PRUNED, key))

    def pruned(self, key: str) -> bool:
        ref = self.ref(key)
        return ref is not None and ref.format == PRUNED

    def delete(self, keys: Iterable[str]) -> None:
        for key in keys:
            ref = self.ref(key)
            if ref is not None:
                if ref.format != PRUNED:
                    payload_path(self.root, ref).unlink(missing_ok=True)
                self._db.execute("DELETE FROM artifacts WHERE key=?", (key,))

    def refs(self, stage: str, run: str | None = None) -> pd.DataFrame:
        """The refs of one stage (of one run, or of every run): run, key, round, edge, wall_seconds."""
        q = "SELECT run, key, round, edge, wall_seconds FROM refs WHERE stage=?" + (" AND run=?" if run else "")
        return pd.read_sql_query(q + " ORDER BY run, round, edge", self._db, params=(stage, run) if run else (stage,))

    def runs_table(self) -> pd.DataFrame:
        return pd.read_sql_query("SELECT name AS run, task_name AS task, seed, status, created, options_from "
                                 "FROM runs ORDER BY created", self._db)

    def catalog_table(self, run: str | None = None) -> pd.DataFrame:
        q = ("SELECT r.run, r.stage, r.edge, r.round, a.kind, a.key, a.format, a.path, a.bytes, a.sha256,"
             " a.created, a.parents, a.meta FROM refs r JOIN artifacts a ON a.key = r.key")
        return pd.read_sql_query(q + (" WHERE r.run=?" if run else "") + " ORDER BY r.run, r.round",
                                 self._db, params=(run,) if run else ())

    def jobs_table(self, run: str | None = None) -> pd.DataFrame:
        """Every execution attempt (of one run, or of every run), from the job log."""
        runs = [run] if run else [p.name for p in (self.root / "runs").iterdir() if p.is_dir()]
        files = sorted(f for r in runs for f in (self.root / "runs" / r / "jobs").glob("*.parquet"))
        if not files:
            return pd.DataFrame(columns=["run", "key", "kind", "edge", "round", "status", "attempt", "start",
                                         "end", "seconds", "samples", "worker_pid", "error"])
        df = pa.concat_tables([pq.read_table(f) for f in files]).to_pandas()
        return df.sort_values(["start", "run"], ignore_index=True)
