"""The catalog of the artifact store: which artifacts exist, which runs used them, and the job log.

Layout under the store root (default ``artifacts/``)::

    catalog.sqlite              artifacts, runs, refs (which run used which artifact)
    objects/<kind>/<k[:2]>/<k>.parquet|.pt|.npz
    objects/<kind>/<k[:2]>/<k>.json   the artifact's catalog row (its manifest)
    runs/<run>/task.toml        the task the run was started with
    runs/<run>/run.json         the run's catalog row (less the task)
    runs/<run>/refs.jsonl       the run's refs, one line each time one is made or changes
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

import errno
import fcntl
import functools
import json
import os
import shutil
import sqlite3
import time
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any, TypeVar

import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

from avi_orch.config import NAME_PATTERN
from avi_orch.store.payloads import (
    FORMATS,
    NO_SPACE,
    ArtifactRef,
    ChecksumError,
    DiskFull,
    StoreError,
    is_disk_full,
    manifest_path,
    payload_path,
    read_payload,
    sha256_of,
    write_file,
    write_json,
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


def rebuild_hint(root: Path) -> str:
    return f"run 'avi-orch fsck --store {root} --rebuild' to rebuild the catalog from the payloads"


def catalog_error(root: Path, exc: BaseException) -> StoreError:
    """One line for an SQLite failure on the catalog: what happened to which file, and the fix."""
    cause: BaseException | None = exc
    while cause is not None and not isinstance(cause, sqlite3.Error):  # pandas wraps it
        cause = cause.__cause__ or cause.__context__
    text = str(cause or exc).splitlines()[0] if str(cause or exc) else type(exc).__name__
    path = root / "catalog.sqlite"
    low = text.lower()
    if "disk is full" in low or is_disk_full(exc) or ("disk i/o" in low and _nearly_full(root)):
        return DiskFull(f"writing the catalog {path}: {text}")
    if "locked" in low or "busy" in low:
        return StoreError(f"the catalog {path} is locked by another process ({text}); try again when it has finished")
    if "readonly" in low or "read-only" in low or "unable to open" in low:
        return StoreError(f"cannot write the catalog {path} ({text}); check that {root} is a writable folder")
    if isinstance(cause, sqlite3.IntegrityError):
        return StoreError(f"the catalog {path} refused a write ({text})")
    if isinstance(cause, (sqlite3.ProgrammingError, sqlite3.InterfaceError)):  # our misuse, not damage
        return StoreError(f"the catalog {path} was used wrongly ({text})")
    return StoreError(f"the catalog {path} is damaged ({text}); {rebuild_hint(root)}")


def _nearly_full(root: Path) -> bool:
    try:  # SQLite reports some failed writes (of its -shm, say) only as "disk I/O error"
        return shutil.disk_usage(root).free < 1 << 20
    except OSError:
        return False


def os_error(root: Path, exc: OSError) -> StoreError:
    """One line for a failed file operation in the store."""
    where = Path(exc.filename) if exc.filename else root
    try:
        where = where.relative_to(root)
    except ValueError:
        pass
    if is_disk_full(exc):
        return DiskFull(f"writing {where}: {NO_SPACE}")
    if exc.errno in (errno.EACCES, errno.EPERM, errno.EROFS):
        return StoreError(f"cannot write {root / where} ({exc.strerror}); check that {root} is a writable folder")
    return StoreError(f"{root / where}: {exc.strerror or exc}")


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


def manifested_runs(root: Path) -> set[str]:
    """The runs whose manifest (``run.json``) is in the store."""
    return {p.parent.name for p in (root / "runs").glob("*/run.json")}


def any_object(root: Path) -> bool:
    """Whether any payload or manifest is under ``objects/`` (cheap: stops at the first)."""
    return next((root / "objects").glob("*/*/*"), None) is not None


def stale_tmp(root: Path) -> list[Path]:
    """Half-written files left by writers that have died (their pid is in the name)."""
    tmp, ckpt = root / "tmp", root / "checkpoints"
    found = []
    for f in (list(tmp.iterdir()) if tmp.is_dir() else []) + (list(ckpt.glob("*.tmp")) if ckpt.is_dir() else []):
        try:  # payloads: <key>.<pid>.<ns><ext>; manifests, job logs: <what>.<pid>.<...>; checkpoints: <name>.<pid>.tmp
            pid = int(f.name.split(".")[1 if f.parent.name == "tmp" else -2])
            os.kill(pid, 0)
            continue  # its writer is still alive (another run in this store)
        except (IndexError, ValueError, ProcessLookupError):
            pass
        except PermissionError:
            continue
        found.append(f)
    return found


def lock_held(path: Path) -> bool:
    """Whether some process holds the flock on ``path`` (a run's lock: ``avi_orch.runs.run_lock``)."""
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return False
    try:
        fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
    except BlockingIOError:
        return True
    except OSError:
        return False
    finally:
        os.close(fd)  # closing drops a lock we took
    return False


class Store:
    """An artifact store rooted at a folder. ``open_store(path)`` is the public entry point."""

    def __init__(self, root: str | Path, create: bool = True) -> None:
        self.root = Path(root)
        self._db: sqlite3.Connection | None = None
        try:
            self._open(create)
        except BaseException:
            self.close()
            raise

    def _open(self, create: bool) -> None:
        catalog = self.root / "catalog.sqlite"
        above = next((p for p in (self.root, *self.root.parents) if p.exists()), None)
        if above is not None and not above.is_dir():
            what = "is not a folder" if above == self.root else f"cannot be made: {above} is a file"
            raise StoreError(f"the store {self.root} {what}; pass a folder (new or existing) with --store")
        if not catalog.exists():
            if any_object(self.root) or manifested_runs(self.root):
                raise StoreError(f"the catalog {catalog} is missing, but {self.root / 'objects'} holds payloads; "
                                 + rebuild_hint(self.root))
            if not create:
                raise StoreError(f"no avi-orch store at {self.root} (expected {catalog})")
        elif not catalog.is_file():
            raise StoreError(f"the catalog {catalog} is not a file; {rebuild_hint(self.root)}")
        for sub in ("objects", "runs", "tmp", "quarantine", "checkpoints"):
            (self.root / sub).mkdir(parents=True, exist_ok=True)
        self._db = sqlite3.connect(catalog, timeout=60, isolation_level=None)
        for attempt in range(50):  # switching a new database to WAL can be refused while another opens it
            try:
                self._refuse_lost_catalog()
                self.db.execute("PRAGMA journal_mode=WAL")
                self.db.executescript(_SCHEMA)
                break
            except sqlite3.OperationalError as exc:
                if attempt == 49 or not ("locked" in str(exc) or "busy" in str(exc)):
                    raise
                time.sleep(0.1)

    def _refuse_lost_catalog(self) -> None:
        """A catalog that is empty while payloads lie in ``objects/``, or that forgets runs whose manifests
        are there, was replaced or lost its -wal file: opening it would silently show an empty (or a
        shorter) store, so point at the rebuild."""
        on_disk = manifested_runs(self.root)  # first: a run's row is inserted before its manifest is written
        tables = {row[0] for row in self.db.execute("SELECT name FROM sqlite_master WHERE type='table'")}
        known = {row[0] for row in self.db.execute("SELECT name FROM runs")} if "runs" in tables else set()
        artifacts = "artifacts" in tables and self.db.execute("SELECT EXISTS(SELECT 1 FROM artifacts)").fetchone()[0]
        catalog = self.root / "catalog.sqlite"
        if not known and not artifacts and (on_disk or any_object(self.root)):
            raise StoreError(f"the catalog {catalog} is empty, but {self.root / 'objects'} holds payloads (the "
                             f"catalog was replaced, or lost its -wal file); {rebuild_hint(self.root)}")
        if on_disk - known:
            lost = sorted(on_disk - known)
            raise StoreError(f"the catalog {catalog} has lost run(s) {', '.join(lost[:5])}"
                             f"{' ...' if len(lost) > 5 else ''} that the store holds (catalog writes lost, e.g. "
                             f"its -wal file); {rebuild_hint(self.root)}")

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
        row = (ref.key, ref.kind, ref.format, ref.path, ref.sha256, ref.bytes, time.time(),
               json.dumps(sorted(set(parents))), json.dumps(config, sort_keys=True, default=str),
               json.dumps(meta, sort_keys=True))
        self._write_manifest(row)
        self.db.execute("INSERT OR REPLACE INTO artifacts VALUES (?,?,?,?,?,?,?,?,?,?)", row)

    def _write_manifest(self, row: tuple[Any, ...] | sqlite3.Row) -> None:
        manifest = dict(zip(ARTIFACT_COLUMNS, row, strict=True))
        for column in JSON_COLUMNS:
            manifest[column] = json.loads(manifest[column])
        write_json(self.root, self.root / manifest_path(manifest["kind"], manifest["key"]), manifest)

    def _drop_manifest(self, ref: ArtifactRef) -> None:
        (self.root / manifest_path(ref.kind, ref.key)).unlink(missing_ok=True)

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
        """Move a damaged payload aside and forget it (its manifest goes: a rebuild must not bring it back)."""
        path = payload_path(self.root, ref)
        self._drop_manifest(ref)
        if path.exists():
            shutil.move(str(path), self.root / "quarantine" / f"{ref.key}.{int(time.time())}{FORMATS[ref.format]}")
        self.db.execute("DELETE FROM artifacts WHERE key=?", (ref.key,))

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
        write_file(self.root, run_dir / "task.toml", task_toml.encode())
        self._write_run_manifest(name)

    def update_run_task(self, name: str, task_hash: str, seed: int, task_toml: str) -> None:
        self.db.execute("UPDATE runs SET task_hash=?, seed=?, task=? WHERE name=?", (task_hash, seed, task_toml, name))
        write_file(self.root, self.run_dir(name) / "task.toml", task_toml.encode())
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
            write_json(self.root, self.run_dir(name) / "run.json", info)

    def add_ref(self, run: str, key: str, stage: str, edge: str, round_: int, wall_seconds: float) -> None:
        """Record that ``run`` used ``key``; a ref that already points at the same key keeps its wall
        clock, so re-running a finished run changes no table. A new or changed ref is appended to the
        run's ``refs.jsonl`` first (a rebuild keeps the last line of each stage, edge and round)."""
        old = self.db.execute("SELECT key FROM refs WHERE run=? AND stage=? AND edge=? AND round=?",
                              (run, stage, edge, round_)).fetchone()
        if old is not None and old[0] == key:
            return
        line = json.dumps(dict(zip(REF_COLUMNS, (run, key, stage, edge, round_, wall_seconds), strict=True)))
        run_dir = self.run_dir(run)
        run_dir.mkdir(parents=True, exist_ok=True)
        with open(run_dir / "refs.jsonl", "a") as f:  # one write per line: no interleaving
            f.write(line + "\n")
        self.db.execute("INSERT INTO refs VALUES (?,?,?,?,?,?) ON CONFLICT (run, stage, edge, round) DO UPDATE "
                        "SET key = excluded.key, wall_seconds = excluded.wall_seconds WHERE refs.key != excluded.key",
                        (run, key, stage, edge, round_, wall_seconds))

    def ref_wall(self, run: str, key: str) -> float:
        row = self.db.execute("SELECT MAX(wall_seconds) FROM refs WHERE run=? AND key=?", (run, key)).fetchone()
        return float(row[0]) if row and row[0] is not None else float("nan")

    def run_refs(self, run: str) -> pd.DataFrame:
        return pd.read_sql_query("SELECT * FROM refs WHERE run=? ORDER BY round, stage, edge", self.db,
                                 params=(run,))

    def elapsed(self, run: str) -> float:
        row = self.db.execute("SELECT MAX(wall_seconds) FROM refs WHERE run=?", (run,)).fetchone()
        return float(row[0] or 0.0)

    def log_job(self, run: str, record: dict[str, Any]) -> None:
        """Append one execution attempt to the run's job log (one Parquet file, atomically)."""
        jobs = self.run_dir(run) / "jobs"
        jobs.mkdir(parents=True, exist_ok=True)
        name = f"{time.time_ns()}-{record['kind']}-{record['key'][:12]}-a{record['attempt']}.parquet"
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
                path = payload_path(self.root, ref)
                row = self.db.execute(f"SELECT {', '.join(ARTIFACT_COLUMNS)} FROM artifacts WHERE key=?",
                                      (key,)).fetchone()
                self._write_manifest((*row[:2], PRUNED, *row[3:5], 0, *row[6:]))
                path.unlink(missing_ok=True)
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
                    path.unlink(missing_ok=True)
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
        runs = [run] if run else [p.name for p in (self.root / "runs").iterdir() if p.is_dir()]
        files = sorted(f for r in runs for f in (self.root / "runs" / r / "jobs").glob("*.parquet"))
        if not files:
            return pd.DataFrame(columns=["run", "key", "kind", "edge", "round", "status", "attempt", "start",
                                         "end", "seconds", "samples", "worker_pid", "error"])
        df = pa.concat_tables([pq.read_table(f) for f in files]).to_pandas()
        return df.sort_values(["start", "run"], ignore_index=True)


for _name, _method in list(vars(Store).items()):  # every method of the store, SQLite and files, in one place
    if callable(_method) and (not _name.startswith("_") or _name == "__init__") and _name != "db":
        setattr(Store, _name, _guarded(_method))
