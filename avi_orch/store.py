"""The artifact store: immutable, content-addressed artifacts plus a catalog.

Layout under the store root (default ``artifacts/``)::

    catalog.sqlite              artifacts, runs, refs (which run used which artifact)
    objects/<kind>/<k[:2]>/<k>.parquet|.pt|.npz
    runs/<run>/task.toml        the task the run was started with
    runs/<run>/jobs/*.parquet   the job log, one file per execution attempt
    tmp/                        half-written files (cleaned on open)
    quarantine/                 artifacts that failed their checksum

An artifact's key is a hash of its kind, the config that produced it, its
inputs' keys and the code version, so the same task and seed give the same
keys under any run name or store path. Payloads are written to ``tmp/`` and
renamed into place (whole or not at all); their SHA-256 is recorded in the
catalog and verified on every read. Workers only write payloads; the
coordinating process alone writes the catalog.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import shutil
import sqlite3
import time
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
import torch

from avi_orch import __version__

FORMATS = {"parquet": ".parquet", "torch": ".pt", "npz": ".npz"}


PRUNED = "pruned"  # the format of a catalog row whose payload ``gc --replays`` removed


class Arrays(dict):
    """A payload of plain numpy arrays, stored as npz (read back with ``allow_pickle=False``)."""


class StoreError(RuntimeError):
    """The store is missing, damaged or used inconsistently."""


class ChecksumError(StoreError):
    """An artifact's bytes do not match its recorded checksum."""


def artifact_key(kind: str, config: dict[str, Any], inputs: dict[str, str | None]) -> str:
    """Key = hash of kind, producing config, input keys and code version (never run name or path)."""
    blob = json.dumps({"kind": kind, "config": config, "inputs": inputs, "version": __version__},
                      sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha256(blob.encode()).hexdigest()[:32]


@dataclass(frozen=True)
class ArtifactRef:
    """Where a payload lives and what it must hash to: all a worker needs to read it."""

    key: str
    kind: str
    format: str
    path: str  # relative to the store root
    sha256: str
    bytes: int


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def object_path(kind: str, key: str, fmt: str) -> str:
    return f"objects/{kind}/{key[:2]}/{key}{FORMATS[fmt]}"


def write_payload(root: str | Path, kind: str, key: str, payload: pd.DataFrame | dict[str, Any]) -> ArtifactRef:
    """Write a payload atomically (temporary file, fsync, rename). Safe to call from workers.

    A DataFrame becomes Parquet, ``Arrays`` npz, any other dict a torch file.
    """
    root = Path(root)
    fmt = "parquet" if isinstance(payload, pd.DataFrame) else "npz" if isinstance(payload, Arrays) else "torch"
    rel = object_path(kind, key, fmt)
    final = root / rel
    final.parent.mkdir(parents=True, exist_ok=True)
    tmp = root / "tmp" / f"{key}.{os.getpid()}.{time.monotonic_ns()}{FORMATS[fmt]}"  # pid: see clean_tmp
    tmp.parent.mkdir(parents=True, exist_ok=True)
    with open(tmp, "wb") as f:
        if fmt == "parquet":
            pq.write_table(pa.Table.from_pandas(payload, preserve_index=False), f)
        elif fmt == "npz":
            np.savez(f, **payload)
        else:
            torch.save(payload, f)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, final)
    return ArtifactRef(key, kind, fmt, rel, _sha256(final), final.stat().st_size)


def read_payload(root: str | Path, ref: ArtifactRef) -> pd.DataFrame | dict[str, Any]:
    """Read and checksum-verify a payload. Torch files load with ``weights_only=True``."""
    path = Path(root) / ref.path
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise ChecksumError(f"artifact {ref.kind}/{ref.key} is missing at {ref.path}") from None
    if hashlib.sha256(data).hexdigest() != ref.sha256:
        raise ChecksumError(f"artifact {ref.kind}/{ref.key} fails its checksum ({ref.path})")
    if ref.format == "parquet":
        return pq.read_table(io.BytesIO(data)).to_pandas()
    if ref.format == "npz":
        with np.load(io.BytesIO(data), allow_pickle=False) as arrays:
            return Arrays(arrays)
    return torch.load(io.BytesIO(data), weights_only=True)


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
            try:
                pid = int(f.name.split(".")[1])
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
        row = self._db.execute("SELECT meta FROM artifacts WHERE key=?", (key,)).fetchone()
        if row is None:
            raise StoreError(f"no artifact with key {key}")
        return json.loads(row[0])

    def verified(self, key: str) -> ArtifactRef | None:
        """The artifact if it exists and checks out; a damaged one is quarantined and forgotten."""
        ref = self.ref(key)
        if ref is None or ref.format == PRUNED:
            return None
        path = self.root / ref.path
        if path.exists() and path.stat().st_size == ref.bytes and _sha256(path) == ref.sha256:
            return ref
        self.quarantine(ref)
        return None

    def quarantine(self, ref: ArtifactRef) -> None:
        path = self.root / ref.path
        if path.exists():
            shutil.move(str(path), self.root / "quarantine" / f"{ref.key}.{int(time.time())}{FORMATS[ref.format]}")
        self._db.execute("DELETE FROM artifacts WHERE key=?", (ref.key,))

    def read(self, key: str) -> pd.DataFrame | dict[str, Any]:
        ref = self.ref(key)
        if ref is None:
            raise StoreError(f"no artifact with key {key}")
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

    def create_run(self, name: str, task_name: str, task_hash: str, seed: int, task_toml: str,
                   options_from: str | None = None) -> None:
        self._db.execute("INSERT INTO runs VALUES (?,?,?,?,?,?,?,?)",
                         (name, task_name, task_hash, seed, task_toml, time.time(), "running", options_from))
        run_dir = self.root / "runs" / name
        (run_dir / "jobs").mkdir(parents=True, exist_ok=True)
        (run_dir / "task.toml").write_text(task_toml)

    def update_run_task(self, name: str, task_hash: str, seed: int, task_toml: str) -> None:
        self._db.execute("UPDATE runs SET task_hash=?, seed=?, task=? WHERE name=?", (task_hash, seed, task_toml, name))
        (self.root / "runs" / name / "task.toml").write_text(task_toml)

    def set_status(self, name: str, status: str) -> None:
        self._db.execute("UPDATE runs SET status=? WHERE name=?", (status, name))

    def add_ref(self, run: str, key: str, stage: str, edge: str, round_: int, wall_seconds: float) -> None:
        self._db.execute("INSERT OR REPLACE INTO refs VALUES (?,?,?,?,?,?)",
                         (run, key, stage, edge, round_, wall_seconds))

    def run_refs(self, run: str) -> pd.DataFrame:
        return pd.read_sql_query("SELECT * FROM refs WHERE run=? ORDER BY round, stage, edge", self._db,
                                 params=(run,))

    def elapsed(self, run: str) -> float:
        row = self._db.execute("SELECT MAX(wall_seconds) FROM refs WHERE run=?", (run,)).fetchone()
        return float(row[0] or 0.0)

    def log_job(self, run: str, record: dict[str, Any]) -> None:
        """Append one execution attempt to the run's job log (one Parquet file, atomically)."""
        jobs = self.root / "runs" / run / "jobs"
        jobs.mkdir(parents=True, exist_ok=True)
        name = f"{time.time_ns()}-{record['kind']}-{record['key'][:12]}-a{record['attempt']}.parquet"
        tmp = self.root / "tmp" / f"jobs.{os.getpid()}.{name}"
        pq.write_table(pa.Table.from_pylist([record]), tmp)
        os.replace(tmp, jobs / name)

    def unreferenced(self) -> pd.DataFrame:
        """Artifacts that no run's refs point at (candidates for ``gc``)."""
        return pd.read_sql_query("SELECT key, kind, path, bytes FROM artifacts WHERE key NOT IN "
                                 "(SELECT DISTINCT key FROM refs) ORDER BY kind, key", self._db)

    def stale_replays(self) -> pd.DataFrame:
        """Replay buffers that every run referencing them has a newer round of (for ``gc --replays``).

        Only the newest buffer of each run's edge is needed to go on training; older ones only
        let an earlier round be re-run.
        """
        return pd.read_sql_query(
            "SELECT key, kind, path, bytes FROM artifacts a WHERE kind = 'replay' AND format != ? AND NOT EXISTS ("
            " SELECT 1 FROM refs r WHERE r.key = a.key AND NOT EXISTS ("
            "  SELECT 1 FROM refs n WHERE n.run = r.run AND n.stage = 'replay' AND n.edge = r.edge"
            "  AND n.round > r.round))"
            " AND EXISTS (SELECT 1 FROM refs r WHERE r.key = a.key) ORDER BY key", self._db, params=(PRUNED,))

    def prune(self, keys: Iterable[str]) -> None:
        """Remove payloads but keep their catalog rows, marked pruned: the jobs that made them stay done."""
        for key in keys:
            ref = self.ref(key)
            if ref is not None and ref.format != PRUNED:
                (self.root / ref.path).unlink(missing_ok=True)
                self._db.execute("UPDATE artifacts SET format=?, bytes=0 WHERE key=?", (PRUNED, key))

    def pruned(self, key: str) -> bool:
        ref = self.ref(key)
        return ref is not None and ref.format == PRUNED

    def delete(self, keys: Iterable[str]) -> None:
        for key in keys:
            ref = self.ref(key)
            if ref is not None:
                (self.root / ref.path).unlink(missing_ok=True)
                self._db.execute("DELETE FROM artifacts WHERE key=?", (key,))

    # ------------------------------------------------------------------ tables
    TABLES = ("evaluations", "adp", "plans", "distributions", "jobs", "catalog", "runs")

    def table(self, name: str, run: str | None = None) -> pd.DataFrame:
        """A results table as a pandas DataFrame (see docs/TABLES.md)."""
        if name == "runs":
            return pd.read_sql_query("SELECT name AS run, task_name AS task, seed, status, created, options_from "
                                     "FROM runs ORDER BY created", self._db)
        if name == "catalog":
            q = ("SELECT r.run, r.stage, r.edge, r.round, a.kind, a.key, a.format, a.path, a.bytes, a.sha256,"
                 " a.created, a.parents, a.meta FROM refs r JOIN artifacts a ON a.key = r.key")
            return pd.read_sql_query(q + (" WHERE r.run=?" if run else "") + " ORDER BY r.run, r.round",
                                     self._db, params=(run,) if run else ())
        if name == "jobs":
            return self._jobs_table(run)
        stage = {"evaluations": "evaluate", "adp": "estimate", "plans": "plan", "distributions": "collect"}.get(name)
        if stage is None:
            raise StoreError(f"unknown table {name!r}; tables are {', '.join(self.TABLES)}")
        q = "SELECT run, key, round, wall_seconds FROM refs WHERE stage=?" + (" AND run=?" if run else "")
        refs = pd.read_sql_query(q + " ORDER BY run, round", self._db, params=(stage, run) if run else (stage,))
        frames = []
        for row in refs.itertuples():
            df = self.read(row.key)
            assert isinstance(df, pd.DataFrame)
            df.insert(0, "run", row.run)
            if "iteration" not in df:
                df.insert(1, "iteration", row.round)
            if name == "evaluations":
                df["wall_seconds"] = row.wall_seconds
            frames.append(df)
        return pd.concat(frames, ignore_index=True) if frames else pd.DataFrame(columns=["run", "iteration"])

    def _jobs_table(self, run: str | None) -> pd.DataFrame:
        runs = [run] if run else [p.name for p in (self.root / "runs").iterdir() if p.is_dir()]
        files = sorted(f for r in runs for f in (self.root / "runs" / r / "jobs").glob("*.parquet"))
        if not files:
            return pd.DataFrame(columns=["run", "key", "kind", "edge", "round", "status", "attempt", "start",
                                         "end", "seconds", "samples", "worker_pid", "error"])
        df = pa.concat_tables([pq.read_table(f) for f in files]).to_pandas()
        return df.sort_values(["start", "run"], ignore_index=True)


def open_store(path: str | Path = "artifacts", create: bool = False) -> Store:
    """Open an existing store (``create=True`` makes a new one)."""
    return Store(path, create=create)
