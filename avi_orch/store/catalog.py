"""The catalog of the artifact store: which artifacts exist, which runs used them, and the job log.

Layout under the store root (default ``artifacts/``)::

    catalog.sqlite              artifacts, runs, refs (which run used which artifact)
    objects/<kind>/<k[:2]>/<k>.parquet|.pt|.npz
    objects/<kind>/<k[:2]>/<k>.json   the artifact's catalog row (its manifest)
    runs/<run>/task.toml        the task the run was started with
    runs/<run>/run.json         the run's catalog row (less the task)
    runs/<run>/refs.jsonl       the run's refs, one line each time one is made or changes
    runs/<run>/clock.json       the run's wall clock, recorded as it runs (a resume goes on from it)
    runs/<run>/jobs/*.parquet   the job log, one file per execution attempt
    tmp/                        half-written files (cleaned on open)
    quarantine/                 artifacts that failed their checksum

An artifact's key is a hash of what produced it and of the code that did (``avi_orch.keys``), so
the same task and seed give the same keys under any run name or store path. Payloads
(``avi_orch.store.payloads``) are written to ``tmp/`` and renamed into place; their SHA-256 is
recorded here and verified on every read. Workers only write payloads; the coordinating process
alone writes the catalog. The store knows artifacts, runs and refs, not what the stages mean: the
results tables are built on it in ``avi_orch.tables``.

The payloads and the manifests beside them are the truth; the catalog is an index of them that
``avi-orch fsck --rebuild`` (``avi_orch.store.fsck``) can rebuild. Every SQLite or filesystem
failure inside a ``Store`` method comes out as one ``StoreError`` that names the file and the fix
(``DiskFull`` on a full disk).
"""

from __future__ import annotations

import contextlib
import functools
import io
import json
import logging
import math
import os
import sqlite3
import time
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any, TypeVar

import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

from avi_orch.config import NAME_PATTERN
from avi_orch.store.health import (
    NETWORK_FILESYSTEMS,
    any_object,
    catalog_error,
    catalog_identity,
    catalog_json,
    filesystem_type,
    lock_held,
    manifested_runs,
    misnamed_hint,
    misnamed_runs,
    os_error,
    rebuild_hint,
    stale_tmp,
)
from avi_orch.store.layout import CATALOG_FOLDER_FILES, PARTS, claim, is_store, mark, refuse_links
from avi_orch.store.objects import (
    WRITER,
    CoordinatorLease,
    Objects,
    default_catalog,
    lease_for,
    local_path,
    open_objects,
)
from avi_orch.store.payloads import (
    FORMATS,
    NO_SPACE,
    ArtifactRef,
    ChecksumError,
    DiskFull,
    StoreError,
    StoreUnavailable,
    is_disk_full,
    manifest_path,
    payload_path,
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


ARTIFACT_COLUMNS = ("key", "kind", "format", "path", "sha256", "bytes", "created", "parents", "config", "meta")
JSON_COLUMNS = ("parents", "config", "meta")  # JSON text in the catalog, JSON values in a manifest
RUN_COLUMNS = ("name", "task_name", "task_hash", "seed", "task", "created", "status", "options_from")
REF_COLUMNS = ("run", "key", "stage", "edge", "round", "wall_seconds")


F = TypeVar("F", bound=Callable[..., Any])


def _guarded(method: F) -> F:
    """SQLite and filesystem failures of one store method as one ``StoreError`` (nested calls pass it on)."""

    @functools.wraps(method)
    def wrapper(self: Store, *args: Any, **kwargs: Any) -> Any:
        try:
            return method(self, *args, **kwargs)
        except StoreError:
            raise
        except (sqlite3.Error, pd.errors.DatabaseError) as exc:
            raise catalog_error(self.root, exc) from None
        except OSError as exc:
            raise os_error(self.root, exc) from None

    return wrapper  # type: ignore[return-value]


class Store:
    """An artifact store. ``open_store(path)`` is the public entry point.

    ``location`` is a folder (a local disk or a shared mount: the catalog lives in it) or an fsspec URL
    such as ``s3://bucket/prefix`` (payloads and manifests there; the catalog in the local folder
    ``catalog``, by default one per URL in the user's cache). ``root`` is always the local folder
    of the catalog, the locks, the job scratch (checkpoints, progress) and the temporary files.
    """

    def __init__(self, root: str | Path, create: bool = True, catalog: str | Path | None = None,
                 readonly: bool = False) -> None:
        self._db: sqlite3.Connection | None = None
        self.readonly = readonly and not create  # reads only: works on a read-only folder or mount
        self._lease: CoordinatorLease | None = None
        self.objects: Objects = open_objects(root)
        self.location = self.objects.url  # how messages name the store (what to pass as --store)
        if self.objects.remote:
            self.root = Path(catalog) if catalog is not None else default_catalog(self.objects.url)
        elif catalog is not None:
            raise StoreError(f"--catalog {catalog}: only a store URL keeps its catalog apart; a folder store keeps "
                             "it inside (leave --catalog out)")
        else:
            self.root = local_path(root)
        try:
            self._open(create)
        except BaseException:
            self.close()
            raise

    def _open(self, create: bool) -> None:
        catalog = self.root / "catalog.sqlite"
        remote = self.objects.remote
        above = next((p for p in (self.root, *self.root.parents) if p.exists()), None)
        if above is not None and not above.is_dir():
            what = "is not a folder" if above == self.root else f"cannot be made: {above} is a file"
            if remote:
                raise StoreError(f"the catalog folder {self.root} {what}; pass a folder with --catalog")
            raise StoreError(f"the store {self.root} {what}; pass a folder (new or existing) with --store")
        held = self.objects if remote else self.root
        refuse_links(self.root)
        if not catalog.exists():
            if not remote and not is_store(self.root):
                if not create:
                    raise StoreError(f"no avi-orch store at {self.location} (expected {catalog})")
                claim(self.root)  # refused unless new or empty: the store owns only what it made
            if any_object(held) or manifested_runs(held):
                raise StoreError(f"the catalog {catalog} is missing, but {self.location}/objects holds payloads; "
                                 + rebuild_hint(self.location))
            if not create:
                raise StoreError(f"no avi-orch store at {self.location} (expected {catalog})")
            if remote:
                claim(self.root, CATALOG_FOLDER_FILES)
        elif not catalog.is_file():
            raise StoreError(f"the catalog {catalog} is not a file; {rebuild_hint(self.location)}")
        if self.readonly:
            self._open_readonly(catalog)
            return
        mark(self.root)  # a store made before the marker gets it
        for sub in ("runs", "tmp", "checkpoints") if remote else PARTS:
            (self.root / sub).mkdir(parents=True, exist_ok=True)
        if remote:
            self.catalog_id = self._catalog_identity()
        # WAL is not safe on a network filesystem (a shared mount): there the rollback journal, whose
        # locks NFS does carry; a remote store's catalog is on the local disk
        journal = "DELETE" if not remote and filesystem_type(self.root) in NETWORK_FILESYSTEMS else "WAL"
        self._db = sqlite3.connect(catalog, timeout=60, isolation_level=None)
        for attempt in range(50):  # switching a new database to WAL can be refused while another opens it
            try:
                self._refuse_lost_catalog()
                self.db.execute(f"PRAGMA journal_mode={journal}")
                self.db.executescript(_SCHEMA)
                break
            except sqlite3.OperationalError as exc:
                if attempt == 49 or not ("locked" in str(exc) or "busy" in str(exc)):
                    raise
                time.sleep(0.1)

    def _open_readonly(self, catalog: Path) -> None:
        """Open the catalog without writing anything: ``mode=ro``, or, where SQLite cannot even make the
        WAL's shared-memory file (a read-only folder, so no writer can be there), as immutable."""
        uri = catalog.resolve().as_uri()
        for flags in ("?mode=ro", "?immutable=1"):
            db = sqlite3.connect(uri + flags, uri=True, timeout=60, isolation_level=None)
            try:
                db.execute("SELECT count(*) FROM sqlite_master").fetchone()
            except sqlite3.OperationalError:
                db.close()
                if flags == "?immutable=1":
                    raise
                continue
            self._db = db
            break
        self._refuse_lost_catalog()
        if self.objects.remote:
            self._warn_superseded()

    def _warn_superseded(self) -> None:
        """A remote store's catalog that another catalog has written the store through since (a failover)
        may miss what that one wrote: its tables are read, with one line saying so."""
        try:
            ours = json.loads((self.root / "store.json").read_text()).get("catalog_id")
            writer = json.loads(self.objects.read(WRITER))
        except (OSError, ValueError, AttributeError):
            return
        if isinstance(writer, dict) and ours and writer.get("catalog_id") != ours:
            logging.getLogger("avi_orch").warning(
                "the catalog %s is not the store's current one (%s has been written through host %s, %s, since); "
                "its tables may be out of date: run 'avi-orch fsck --store %s --rebuild' to catch up",
                self.root, self.location, writer.get("host"), writer.get("catalog"), self.location)

    def _catalog_identity(self) -> str:
        return catalog_identity(self.root, self.objects)

    def lease(self, adopt: bool = False) -> Any:
        """Held while this process writes the store: nothing for a folder store (its locks are flocks in
        it), the coordinator lease for a remote one (``CoordinatorLease``)."""
        if not self.objects.remote:
            return contextlib.nullcontext()
        if self._lease is None:
            self._lease = lease_for(self.objects, self.root, self.catalog_id)
        return self._lease.held(adopt)

    def _refuse_lost_catalog(self) -> None:
        """A catalog that is empty while payloads lie in ``objects/``, or that forgets runs whose manifests
        are there, was replaced or lost its -wal file: opening it would silently show an empty (or a
        shorter) store, so point at the rebuild."""
        held = self.objects if self.objects.remote else self.root
        on_disk = manifested_runs(held)  # first: a run's row is inserted before its manifest is written
        tables = {row[0] for row in self.db.execute("SELECT name FROM sqlite_master WHERE type='table'")}
        known = {row[0] for row in self.db.execute("SELECT name FROM runs")} if "runs" in tables else set()
        artifacts = "artifacts" in tables and self.db.execute("SELECT EXISTS(SELECT 1 FROM artifacts)").fetchone()[0]
        catalog = self.root / "catalog.sqlite"
        if not known and not artifacts and (on_disk or any_object(held)):
            raise StoreError(f"the catalog {catalog} is empty, but {self.location}/objects holds payloads (the "
                             f"catalog was replaced, or lost its -wal file); {rebuild_hint(self.location)}")
        misnamed = misnamed_runs(held)
        if misnamed:
            folder, name = sorted(misnamed.items())[0]
            raise StoreError(misnamed_hint(self.location, folder, name))
        if on_disk - known:
            lost = sorted(on_disk - known)
            why = "written from another catalog" if self.objects.remote else "catalog writes lost, e.g. its -wal file"
            raise StoreError(f"the catalog {catalog} has lost run(s) {', '.join(lost[:5])}"
                             f"{' ...' if len(lost) > 5 else ''} that the store holds ({why}); "
                             f"{rebuild_hint(self.location)}")

    @property
    def db(self) -> sqlite3.Connection:
        if self._db is None:
            raise StoreError(f"the store {self.root} is closed")
        return self._db

    def close(self) -> None:
        if self._db is not None:
            self._db.close()
            self._db = None

    # ------------------------------------------------------------------ artifacts
    def clean_tmp(self) -> int:
        """Remove half-written files left by writers that have died (their pid is in the name)."""
        found = stale_tmp(self.root)
        for f in found:
            f.unlink(missing_ok=True)
        return len(found)

    def commit(self, ref: ArtifactRef, parents: Iterable[str], config: dict[str, Any], meta: dict[str, Any]) -> None:
        """Index a written payload: its manifest first (what a rebuild reads), then its catalog row."""
        if self._lease is not None and self._lease.lost:
            raise StoreUnavailable(self._lease.lost)  # a failure to resume from, not bad input
        row = (ref.key, ref.kind, ref.format, ref.path, ref.sha256, ref.bytes, time.time(),
               json.dumps(sorted(set(parents))), json.dumps(config, sort_keys=True, default=str),
               json.dumps(meta, sort_keys=True))
        self._write_manifest(row)
        self.db.execute("INSERT OR REPLACE INTO artifacts VALUES (?,?,?,?,?,?,?,?,?,?)", row)

    def written(self, ref: ArtifactRef) -> str:
        """'' when a payload a worker wrote may be committed, else what is wrong. A remote object is
        verified (size and SHA-256) first: its catalog entry is the commit. A local payload was renamed
        into place whole."""
        if not self.objects.remote:
            return ""
        return "" if self.objects.intact(ref) else (f"{ref.kind} {ref.key} in {self.location} does not match the "
                                                    "size and checksum its worker reported")

    def _write_manifest(self, row: tuple[Any, ...] | sqlite3.Row) -> None:
        manifest = dict(zip(ARTIFACT_COLUMNS, row, strict=True))
        for column in JSON_COLUMNS:
            manifest[column] = json.loads(manifest[column])
        self.objects.write_json(manifest_path(manifest["kind"], manifest["key"]), manifest)

    def _drop_manifest(self, ref: ArtifactRef) -> None:
        self.objects.remove(manifest_path(ref.kind, ref.key))

    def ref(self, key: str) -> ArtifactRef | None:
        row = self.db.execute("SELECT key, kind, format, path, sha256, bytes FROM artifacts WHERE key=?",
                              (key,)).fetchone()
        return ArtifactRef(*row) if row else None

    def meta(self, key: str) -> dict[str, Any]:
        return self._json_column("meta", key)

    def config(self, key: str) -> dict[str, Any]:
        """The config the artifact was committed with (its producing job's config and identity)."""
        return self._json_column("config", key)

    def _json_column(self, column: str, key: str) -> dict[str, Any]:
        row = self.db.execute(f"SELECT {column} FROM artifacts WHERE key=?", (key,)).fetchone()
        if row is None:
            raise StoreError(f"no artifact with key {key}")
        return catalog_json(row[0], f"the {column} of artifact {key}", self.location)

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
        return self.objects.intact(ref)

    def quarantine(self, ref: ArtifactRef) -> None:
        """Move a damaged payload aside and forget it (its manifest goes: a rebuild must not bring it back)."""
        payload_path(self.root, ref)  # a damaged row names no path to follow
        if self.readonly:  # a reader reports damage; moving it aside is for a command that may write
            return
        self._drop_manifest(ref)
        if self.objects.exists(ref.path) and not self.objects.links(ref.path):  # a link is not the store's to move
            self.objects.move(ref.path, f"quarantine/{ref.key}.{int(time.time())}{FORMATS[ref.format]}")
        self.db.execute("DELETE FROM artifacts WHERE key=?", (ref.key,))

    def read(self, key: str) -> pd.DataFrame | dict[str, Any]:
        ref = self.ref(key)
        if ref is None:
            raise StoreError(f"no artifact with key {key} in the catalog (a damaged one is quarantined and "
                             "forgotten); 'avi-orch resume RUN' recomputes what a run is missing")
        try:
            return self.objects.read_payload(ref)
        except ChecksumError:
            self.quarantine(ref)
            raise

    # ------------------------------------------------------------------ runs
    def run_info(self, name: str) -> dict[str, Any] | None:
        cur = self.db.execute("SELECT * FROM runs WHERE name=?", (name,))
        row = cur.fetchone()
        if not row:
            return None
        info = dict(zip([c[0] for c in cur.description], row, strict=True))
        info["status"] = self._live_status(name, info["status"])
        return info

    def _live_status(self, name: str, status: str) -> str:
        """A run marked running that no process holds the lock of was stopped without being marked (a
        SIGKILL, or a disk too full to record it): it is interrupted."""
        if status == "running" and not lock_held(self.root / "runs" / name / "lock"):
            return "interrupted"
        return status

    def run_dir(self, name: str) -> Path:
        """The folder of run ``name`` (a name that could leave ``runs/`` is refused)."""
        if not NAME_PATTERN.fullmatch(name) or ".." in name:
            raise StoreError(f"run name {name[:40]!r} is not valid; use letters, digits, '.', '_' or '-'")
        return self.root / "runs" / name

    def create_run(self, name: str, task_name: str, task_hash: str, seed: int, task_toml: str,
                   options_from: str | None = None) -> None:
        """Register a run. Its row comes first (a duplicate name is refused before any file is touched;
        opening a store checks manifests against rows in the other order), then its files."""
        run_dir = self.run_dir(name)
        self.db.execute("INSERT INTO runs VALUES (?,?,?,?,?,?,?,?)",
                        (name, task_name, task_hash, seed, task_toml, time.time(), "running", options_from))
        (run_dir / "jobs").mkdir(parents=True, exist_ok=True)
        self.objects.write(f"runs/{name}/task.toml", task_toml.encode())
        self._write_run_manifest(name)

    def update_run_task(self, name: str, task_hash: str, seed: int, task_toml: str) -> None:
        self.db.execute("UPDATE runs SET task_hash=?, seed=?, task=? WHERE name=?", (task_hash, seed, task_toml, name))
        self.run_dir(name)
        self.objects.write(f"runs/{name}/task.toml", task_toml.encode())
        self._write_run_manifest(name)

    def set_status(self, name: str, status: str) -> None:
        """The row first: on a full disk, marking the run is worth more than its manifest (a rebuild
        reads a manifest still saying running as interrupted)."""
        self.db.execute("UPDATE runs SET status=? WHERE name=?", (status, name))
        self._write_run_manifest(name)

    def _write_run_manifest(self, name: str) -> None:
        cur = self.db.execute("SELECT * FROM runs WHERE name=?", (name,))
        row = cur.fetchone()
        if row is not None:  # the task text is task.toml beside it
            info = {c[0]: v for c, v in zip(cur.description, row, strict=True) if c[0] != "task"}
            self.run_dir(name)
            self.objects.write_json(f"runs/{name}/run.json", info)

    def add_ref(self, run: str, key: str, stage: str, edge: str, round_: int, wall_seconds: float) -> None:
        """Record that ``run`` used ``key``; a ref that already points at the same key keeps its wall
        clock, so re-running a finished run changes no table. A new or changed ref is appended to the
        run's ``refs.jsonl`` first (a rebuild keeps the last line of each stage, edge and round)."""
        old = self.db.execute("SELECT key FROM refs WHERE run=? AND stage=? AND edge=? AND round=?",
                              (run, stage, edge, round_)).fetchone()
        if old is not None and old[0] == key:
            return
        line = json.dumps(dict(zip(REF_COLUMNS, (run, key, stage, edge, round_, wall_seconds), strict=True)))
        self.run_dir(run).mkdir(parents=True, exist_ok=True)
        self.objects.append(f"runs/{run}/refs.jsonl", line + "\n")
        self.db.execute("INSERT INTO refs VALUES (?,?,?,?,?,?) ON CONFLICT (run, stage, edge, round) DO UPDATE "
                        "SET key = excluded.key, wall_seconds = excluded.wall_seconds WHERE refs.key != excluded.key",
                        (run, key, stage, edge, round_, wall_seconds))

    def ref_wall(self, run: str, key: str) -> float:
        row = self.db.execute("SELECT MAX(wall_seconds) FROM refs WHERE run=? AND key=?", (run, key)).fetchone()
        return float(row[0]) if row and row[0] is not None else float("nan")

    def run_refs(self, run: str) -> pd.DataFrame:
        return pd.read_sql_query("SELECT * FROM refs WHERE run=? ORDER BY round, stage, edge", self.db,
                                 params=(run,))

    def record_elapsed(self, run: str, seconds: float) -> None:
        """The run's wall clock so far, written by its coordinator every ``CLOCK_EVERY`` seconds, so a
        resume goes on from there: the time spent on a job that was interrupted counts, as its
        checkpoints' progress does, and not only the time up to the run's last output."""
        self.objects.write_json(f"runs/{run}/clock.json", {"elapsed": round(float(seconds), 3)})

    def elapsed(self, run: str) -> float:
        """The run's wall clock at its last output or its last recorded clock, whichever is later (a
        missing or damaged ``clock.json`` is ignored: it only costs the time since the last output)."""
        row = self.db.execute("SELECT MAX(wall_seconds) FROM refs WHERE run=?", (run,)).fetchone()
        refs = float(row[0] or 0.0)
        clock = f"runs/{run}/clock.json"
        try:
            recorded = float(json.loads(self.objects.read(clock))["elapsed"]) if self.objects.exists(clock) else 0.0
        except (StoreError, OSError, ValueError, KeyError, TypeError):
            recorded = 0.0
        return max(refs, recorded) if math.isfinite(recorded) else refs

    def log_job(self, run: str, record: dict[str, Any]) -> None:
        """Append one execution attempt to the run's job log (one Parquet file, atomically)."""
        jobs = self.run_dir(run) / "jobs"
        name = f"{time.time_ns()}-{record['kind']}-{record['key'][:12]}-a{record['attempt']}.parquet"
        if self.objects.remote:  # beside the run's manifests, so a rebuilt catalog keeps the log
            buffer = io.BytesIO()
            pq.write_table(pa.Table.from_pylist([record]), buffer)
            self.objects.write(f"runs/{run}/jobs/{name}", buffer.getvalue())
            return
        jobs.mkdir(parents=True, exist_ok=True)
        tmp = self.root / "tmp" / f"jobs.{os.getpid()}.{name}"
        try:
            pq.write_table(pa.Table.from_pylist([record]), tmp)
            os.replace(tmp, jobs / name)
        except BaseException as exc:
            tmp.unlink(missing_ok=True)  # nothing half-written is left, on a full disk least of all
            if is_disk_full(exc):  # pyarrow's error names no file
                raise DiskFull(f"writing the job log {(jobs / name).relative_to(self.root)}: {NO_SPACE}") from None
            raise

    def unreferenced(self) -> pd.DataFrame:
        """Artifacts that no run's refs point at (candidates for ``gc``)."""
        return pd.read_sql_query("SELECT key, kind, path, bytes FROM artifacts WHERE key NOT IN "
                                 "(SELECT DISTINCT key FROM refs) ORDER BY kind, key", self.db)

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
            " AND EXISTS (SELECT 1 FROM refs r WHERE r.key = a.key) ORDER BY key", self.db, params=(*kinds, PRUNED))

    def prune(self, keys: Iterable[str]) -> None:
        """Remove payloads but keep their catalog rows, marked pruned: the jobs that made them stay done."""
        for key in keys:
            ref = self.ref(key)
            if ref is not None and ref.format != PRUNED:
                payload_path(self.root, ref)
                row = self.db.execute(f"SELECT {', '.join(ARTIFACT_COLUMNS)} FROM artifacts WHERE key=?",
                                      (key,)).fetchone()
                self._write_manifest((*row[:2], PRUNED, *row[3:5], 0, *row[6:]))
                self.objects.remove(ref.path)
                self.db.execute("UPDATE artifacts SET format=?, bytes=0 WHERE key=?", (PRUNED, key))

    def pruned(self, key: str) -> bool:
        ref = self.ref(key)
        return ref is not None and ref.format == PRUNED

    def delete(self, keys: Iterable[str]) -> None:
        for key in keys:
            ref = self.ref(key)
            if ref is not None:
                path = payload_path(self.root, ref) if ref.format != PRUNED else None
                self._drop_manifest(ref)
                if path is not None:
                    self.objects.remove(ref.path)
                self.db.execute("DELETE FROM artifacts WHERE key=?", (key,))

    def refs(self, stage: str, run: str | None = None) -> pd.DataFrame:
        """The refs of one stage (of one run, or of every run): run, key, round, edge, wall_seconds."""
        q = "SELECT run, key, round, edge, wall_seconds FROM refs WHERE stage=?" + (" AND run=?" if run else "")
        return pd.read_sql_query(q + " ORDER BY run, round, edge", self.db, params=(stage, run) if run else (stage,))

    def runs_table(self) -> pd.DataFrame:
        runs = pd.read_sql_query("SELECT name AS run, task_name AS task, seed, status, created, options_from "
                                 "FROM runs ORDER BY created", self.db)
        runs["status"] = [self._live_status(r, s) for r, s in zip(runs["run"], runs["status"], strict=True)]
        return runs

    def catalog_table(self, run: str | None = None) -> pd.DataFrame:
        q = ("SELECT r.run, r.stage, r.edge, r.round, a.kind, a.key, a.format, a.path, a.bytes, a.sha256,"
             " a.created, a.parents, a.meta FROM refs r JOIN artifacts a ON a.key = r.key")
        return pd.read_sql_query(q + (" WHERE r.run=?" if run else "") + " ORDER BY r.run, r.round",
                                 self.db, params=(run,) if run else ())

    def jobs_table(self, run: str | None = None) -> pd.DataFrame:
        """Every execution attempt (of one run, or of every run), from the job log."""
        if self.objects.remote:
            names = self.objects.list(f"runs/{self.run_dir(run).name if run else '*'}/jobs/*.parquet")
            files: list[Any] = [io.BytesIO(self.objects.read(rel)) for rel in names]
        else:
            runs = [run] if run else [p.name for p in (self.root / "runs").iterdir() if p.is_dir()]
            files = sorted(f for r in runs for f in (self.root / "runs" / r / "jobs").glob("*.parquet"))
        tables = []
        for f in files:
            try:
                tables.append(pq.read_table(f, use_threads=False))
            except (OSError, pa.ArrowException) as exc:  # cut short by a crash or damaged: the rest still counts
                name = getattr(f, "name", "a job-log file")
                logging.getLogger("avi_orch").warning("skipping the unreadable job-log file %s (%s); 'avi-orch fsck "
                                                      "--store %s --yes' sets it aside", name, type(exc).__name__,
                                                      self.location)
        if not tables:
            return pd.DataFrame(columns=["run", "key", "kind", "edge", "round", "status", "attempt", "queued",
                                         "start", "end", "seconds", "samples", "worker_pid", "error"])
        # promote: the rows of stores from before a column was added (``queued``) read as null there
        df = pa.concat_tables(tables, promote_options="default").to_pandas(use_threads=False)
        return df.sort_values(["start", "run"], ignore_index=True)


for _name, _method in list(vars(Store).items()):  # every method of the store, SQLite and files, in one place
    if callable(_method) and (not _name.startswith("_") or _name == "__init__") and _name != "db":
        setattr(Store, _name, _guarded(_method))
