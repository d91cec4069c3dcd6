"""Checking and repairing a store (``avi-orch fsck``).

The payloads and the manifests written beside them are the truth; ``catalog.sqlite`` is an index
of them:

    objects/<kind>/<k[:2]>/<k>.json   an artifact's catalog row (``Store.commit``)
    runs/<run>/run.json + task.toml   a run's row
    runs/<run>/refs.jsonl             a run's refs, appended whenever one is made or changes

``check`` verifies every catalogued payload against its size, SHA-256 and canonical path and
reports missing and damaged payloads, orphans (payload files the catalog does not know), lost or
missing manifests and stale temporary files; it changes nothing unless asked to (``fix``).
``rebuild`` writes a new catalog from the manifests (each payload verified first; damaged ones
go to quarantine) into a temporary file and renames it into place, keeping the old catalog as
``catalog.sqlite.damaged-<time>``.
"""

from __future__ import annotations

import json
import os
import shutil
import sqlite3
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from avi_orch.store.catalog import (
    _SCHEMA,
    ARTIFACT_COLUMNS,
    JSON_COLUMNS,
    PRUNED,
    REF_COLUMNS,
    RUN_COLUMNS,
    catalog_error,
    os_error,
    stale_tmp,
)
from avi_orch.store.locks import store_lock
from avi_orch.store.payloads import (
    FORMATS,
    KEY,
    KIND,
    StoreError,
    manifest_path,
    object_path,
    sha256_of,
    write_json,
)

SHOWN = 10  # findings listed per class; the rest are counted


@dataclass
class Report:
    """What ``check`` or ``rebuild`` found (problems by class) and did."""

    root: Path
    problems: dict[str, list[str]] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)
    done: list[str] = field(default_factory=list)
    hint: str = ""

    def add(self, what: str, line: str) -> None:
        self.problems.setdefault(what, []).append(line)

    @property
    def clean(self) -> bool:
        return not any(self.problems.values())

    def text(self) -> str:
        lines = list(self.notes)
        for what, found in self.problems.items():
            lines += [f"{what}: {line}" for line in found[:SHOWN]]
            if len(found) > SHOWN:
                lines.append(f"{what}: ... and {len(found) - SHOWN} more")
        lines += self.done
        n = sum(map(len, self.problems.values()))
        if n:
            summary = ", ".join(f"{len(v)} {k}" for k, v in self.problems.items() if v)
            lines.append(f"{n} problems ({summary})" + (f"; {self.hint}" if self.hint else ""))
        else:
            lines.append("the store is clean")
        return "\n".join(lines)


def _store_lock(root: Path) -> Any:  # the gc protocol: refused while any run is running in the store
    return store_lock(root, "avi-orch fsck")


def _lock_busy(root: Path) -> bool:
    try:
        with _store_lock(root):
            return False
    except StoreError:
        return True


def _require_store(root: Path) -> None:
    if not root.is_dir() or not ((root / "catalog.sqlite").exists() or (root / "objects").is_dir()):
        raise StoreError(f"no avi-orch store at {root} (expected {root / 'catalog.sqlite'} or {root / 'objects'})")


# ---------------------------------------------------------------------- reading what is there
def read_catalog(root: Path) -> tuple[dict[str, dict[str, Any]] | None, dict[str, dict[str, Any]], list[dict], str]:
    """The old catalog's artifacts, runs and refs as rows, and '' or why it cannot be read (then None)."""
    path = root / "catalog.sqlite"
    if not path.is_file():
        return None, {}, [], "it is missing"
    try:
        db = sqlite3.connect(f"file:{path}?mode=ro", uri=True, timeout=10)
    except sqlite3.Error as exc:
        return None, {}, [], str(exc)
    try:
        verdict = db.execute("PRAGMA quick_check").fetchone()[0]
        if verdict != "ok":
            return None, {}, [], f"database disk image is malformed ({verdict})"
        db.row_factory = sqlite3.Row
        tables = {r[0] for r in db.execute("SELECT name FROM sqlite_master WHERE type='table'")}
        if not {"artifacts", "runs", "refs"} <= tables:
            return None, {}, [], "it is empty (no tables)"
        artifacts = {r["key"]: dict(r) for r in db.execute("SELECT * FROM artifacts")}
        runs = {r["name"]: dict(r) for r in db.execute("SELECT * FROM runs")}
        refs = [dict(r) for r in db.execute("SELECT * FROM refs ORDER BY rowid")]
        return artifacts, runs, refs, ""
    except sqlite3.Error as exc:
        return None, {}, [], str(exc)
    finally:
        db.close()


def payload_files(root: Path) -> dict[str, Path]:
    """Every payload file under ``objects/`` by key (manifests, ``.json``, are not payloads)."""
    exts = set(FORMATS.values())
    objects = root / "objects"
    return {p.name.split(".")[0]: p for p in objects.glob("*/*/*") if p.suffix in exts} if objects.is_dir() else {}


def read_manifests(root: Path, report: Report) -> dict[str, dict[str, Any]]:
    """The artifacts' manifests by key, as catalog rows; unreadable or inconsistent ones are reported."""
    rows: dict[str, dict[str, Any]] = {}
    for path in sorted((root / "objects").glob("*/*/*.json")) if (root / "objects").is_dir() else []:
        try:
            manifest = json.loads(path.read_text())
            row = {c: manifest[c] for c in ARTIFACT_COLUMNS}
            for c in JSON_COLUMNS:
                row[c] = json.dumps(row[c], sort_keys=True)  # as ``Store.commit`` wrote it
            expected = manifest_path(row["kind"], row["key"])
        except (OSError, ValueError, KeyError, TypeError, StoreError) as exc:
            report.add("unreadable manifests", f"{path.relative_to(root)} ({type(exc).__name__})")
            continue
        if expected != path.relative_to(root).as_posix() or not _canonical(row):
            report.add("unreadable manifests", f"{path.relative_to(root)} (names another artifact or path)")
            continue
        rows[row["key"]] = row
    return rows


def _canonical(row: dict[str, Any]) -> bool:
    """Whether a row's path is its object path (a pruned row keeps the path of its former format)."""
    if not (isinstance(row["key"], str) and KEY.fullmatch(row["key"]) and isinstance(row["kind"], str)
            and KIND.fullmatch(row["kind"])):
        return False
    formats = list(FORMATS) if row["format"] == PRUNED else [row["format"]] if row["format"] in FORMATS else []
    return any(row["path"] == object_path(row["kind"], row["key"], f) for f in formats)


def verify(root: Path, row: dict[str, Any]) -> str:
    """'' when the row's payload is whole, else what is wrong with it ('missing' or why it is damaged)."""
    path = root / row["path"]
    if not path.is_file():
        return "missing"
    if path.stat().st_size != row["bytes"]:
        return f"damaged: {path.stat().st_size:,} bytes, {row['bytes']:,} expected"
    if sha256_of(path) != row["sha256"]:
        return "damaged: checksum mismatch"
    return ""


def _short(row: dict[str, Any]) -> str:
    return f"{row['kind']} {row['key']} ({row['path']})"


# ---------------------------------------------------------------------- check
def check(root: str | Path, fix: bool = False) -> Report:
    """Verify the store; with ``fix``, quarantine damaged payloads, forget missing ones, and remove
    orphans and stale temporary files (under the store lock: no run may be running)."""
    root = Path(root)
    _require_store(root)
    if fix:
        with _store_lock(root):
            return _check(root, True)
    return _check(root, False)


def _check(root: Path, fix: bool) -> Report:
    report = Report(root)
    busy = not fix and _lock_busy(root)
    artifacts, runs, _, why = read_catalog(root)
    manifests = read_manifests(root, report)
    rebuild_hint = f"run 'avi-orch fsck --store {root} --rebuild' to rebuild the catalog from the payloads"
    if artifacts is None:  # still verify what a rebuild would restore
        report.add("catalog", f"{root / 'catalog.sqlite'} cannot be used: {why}")
        report.notes.append(f"store {root}: {len(manifests)} artifacts in manifests")
    else:
        report.notes.append(f"store {root}: {len(artifacts)} artifacts, {len(runs)} runs in the catalog")
        for key in sorted(set(manifests) - set(artifacts)):
            report.add("lost from the catalog", f"{_short(manifests[key])} has a manifest but no catalog row")
        for name in sorted({p.parent.name for p in (root / "runs").glob("*/run.json")} - set(runs)):
            report.add("lost from the catalog", f"run {name} has a run.json but no catalog row")
    rows = manifests if artifacts is None else artifacts
    bad: list[dict[str, Any]] = []
    for row in rows.values():
        if not _canonical(row):
            report.add("bad paths", f"{row['kind']} {row['key']}: catalog path {row['path'][:80]!r}")
            continue
        if artifacts is not None and row["key"] not in manifests:
            report.add("without manifest", f"{_short(row)} (made before manifests; --rebuild writes them)")
        if row["format"] != PRUNED and (problem := verify(root, row)):
            report.add("missing" if problem == "missing" else "damaged",
                       _short(row) + ("" if problem == "missing" else f": {problem[9:]}"))
            bad.append(row)
    if report.problems.get("catalog") or report.problems.get("lost from the catalog") \
            or report.problems.get("without manifest"):
        report.hint = rebuild_hint
    files = payload_files(root)
    orphans = sorted(files[k] for k in set(files) - set(rows))
    tmp = stale_tmp(root)
    for path in orphans:
        line = f"{path.relative_to(root)} ({path.stat().st_size:,} bytes, in no catalog row)"
        if busy:  # a running run writes its payloads before it commits them
            report.notes.append(f"possibly in flight (a run is running): {line}")
        else:
            report.add("orphans", line)
    for path in tmp:
        report.add("stale tmp", f"{path.relative_to(root)}")
    if fix:
        if bad and artifacts is not None:
            _forget(root, bad, report)
            report.problems.pop("missing", None)
            report.problems.pop("damaged", None)
        for path in [*orphans, *tmp]:
            path.unlink(missing_ok=True)
        if orphans or tmp:
            report.done.append(f"removed {len(orphans)} orphans and {len(tmp)} stale temporary files")
        report.problems.pop("orphans", None)
        report.problems.pop("stale tmp", None)
    elif report.problems.get("orphans") or tmp or bad:
        fix_hint = (f"'avi-orch fsck --store {root} --yes' quarantines damaged payloads, forgets missing ones and "
                    "removes orphans and stale temporary files; 'avi-orch resume RUN' recomputes what a run lacks")
        report.hint = f"{report.hint}; {fix_hint}" if report.hint else fix_hint
    return report


def _forget(root: Path, rows: list[dict[str, Any]], report: Report) -> None:
    """Quarantine damaged payloads and forget missing ones (their jobs run again on resume)."""
    from avi_orch.store.catalog import Store

    store = Store(root, create=False)
    try:
        for row in rows:
            ref = store.ref(row["key"])
            if ref is not None:
                store.quarantine(ref)
    finally:
        store.close()
    report.done.append(f"quarantined or forgot {len(rows)} damaged or missing payloads; 'avi-orch resume RUN' "
                       "recomputes them")


# ---------------------------------------------------------------------- rebuild
def rebuild(root: str | Path, remove_orphans: bool = False) -> Report:
    """Rebuild ``catalog.sqlite`` from the manifests (under the store lock: no run may be running)."""
    root = Path(root)
    _require_store(root)
    with _store_lock(root):
        try:
            return _rebuild(root, remove_orphans)
        except sqlite3.Error as exc:
            raise catalog_error(root, exc) from None
        except OSError as exc:
            raise os_error(root, exc) from None


def _rebuild(root: Path, remove_orphans: bool) -> Report:
    report = Report(root)
    for sub in ("objects", "runs", "tmp", "quarantine", "checkpoints"):
        (root / sub).mkdir(parents=True, exist_ok=True)
    old_artifacts, old_runs, old_refs, why = read_catalog(root)
    report.notes.append(f"old catalog: {'readable' if old_artifacts is not None else 'unusable, ' + why}")
    manifests = read_manifests(root, report)
    # a readable old catalog fills in what has no manifest (stores made before manifests existed)
    backfilled = {k: r for k, r in (old_artifacts or {}).items() if k not in manifests and _canonical(r)}
    artifacts: dict[str, dict[str, Any]] = {}
    for key, row in {**backfilled, **manifests}.items():
        if row["format"] == PRUNED:
            artifacts[key] = row
            continue
        problem = verify(root, row)
        if problem == "missing":
            report.add("missing", f"{_short(row)}: left out; 'avi-orch resume RUN' recomputes it")
            (root / manifest_path(row["kind"], key)).unlink(missing_ok=True)
        elif problem:
            report.add("damaged", f"{_short(row)}: {problem[9:]}; quarantined")
            (root / manifest_path(row["kind"], key)).unlink(missing_ok=True)
            shutil.move(str(root / row["path"]),
                        root / "quarantine" / f"{key}.{int(time.time())}{Path(row['path']).suffix}")
        else:
            artifacts[key] = row
            if key in backfilled:
                write_json(root, root / manifest_path(row["kind"], key), _manifest(row))
    runs = _rebuild_runs(root, old_runs, report)
    refs = _rebuild_refs(root, old_refs, runs, artifacts)
    orphans = sorted(p for k, p in payload_files(root).items() if k not in artifacts and k not in manifests)
    for path in orphans:
        if remove_orphans:
            path.unlink(missing_ok=True)
        else:
            report.add("orphans", f"{path.relative_to(root)} (no manifest: never committed; --yes removes it)")
    tmp = stale_tmp(root)  # before our own temporary catalog is there
    for path in tmp:
        if remove_orphans:
            path.unlink(missing_ok=True)
        else:
            report.add("stale tmp", f"{path.relative_to(root)} (--yes removes it)")
    kept = _swap_in(root, artifacts, runs, refs)
    report.done.append(f"rebuilt the catalog: {len(runs)} runs, {len(artifacts)} artifacts, {len(refs)} refs"
                       + (f"; the old catalog is kept as {kept}" if kept else ""))
    if remove_orphans and (orphans or tmp):
        report.done.append(f"removed {len(orphans)} orphans and {len(tmp)} stale temporary files")
    if report.problems.get("missing") or report.problems.get("damaged"):
        report.hint = "'avi-orch resume RUN' recomputes what a run lacks"
    return report


def _manifest(row: dict[str, Any]) -> dict[str, Any]:
    return {c: json.loads(row[c]) if c in JSON_COLUMNS else row[c] for c in ARTIFACT_COLUMNS}


def _rebuild_runs(root: Path, old_runs: dict[str, dict[str, Any]], report: Report) -> dict[str, dict[str, Any]]:
    runs: dict[str, dict[str, Any]] = {}
    for run_dir in sorted(p for p in (root / "runs").iterdir() if p.is_dir()):
        name = run_dir.name
        row: dict[str, Any] | None = None
        try:
            manifest = json.loads((run_dir / "run.json").read_text())
            row = {c: manifest[c] for c in RUN_COLUMNS if c != "task"}
        except FileNotFoundError:
            if name in old_runs:
                row = {c: old_runs[name][c] for c in RUN_COLUMNS if c != "task"}
                write_json(root, run_dir / "run.json", row)  # made before manifests: written now
        except (OSError, ValueError, KeyError, TypeError) as exc:
            report.add("unreadable manifests", f"runs/{name}/run.json ({type(exc).__name__})")
        if row is None:
            if name not in old_runs and (run_dir / "task.toml").exists():
                report.add("runs not restored", f"{name}: no run.json (and no readable old catalog row)")
            continue
        try:
            row["task"] = (run_dir / "task.toml").read_text()
        except OSError:
            row["task"] = old_runs.get(name, {}).get("task", "")
            if not row["task"]:
                report.add("runs not restored", f"{name}: no task.toml")
                continue
        if row["status"] == "running":  # nothing runs during a rebuild (the store lock is ours)
            row["status"] = "interrupted"
        runs[name] = row
    return runs


def _rebuild_refs(root: Path, old_refs: list[dict[str, Any]], runs: dict[str, dict[str, Any]],
                  artifacts: dict[str, dict[str, Any]]) -> list[dict[str, Any]]:
    """The old catalog's refs (if readable) overlaid with each run's refs.jsonl: the last line of each
    (run, stage, edge, round) wins, as it did in the catalog; only refs whose artifact exists."""
    latest: dict[tuple[str, str, str, int], dict[str, Any]] = {}
    for ref in old_refs:
        latest[(ref["run"], ref["stage"], ref["edge"], ref["round"])] = ref
    for name in runs:
        path = root / "runs" / name / "refs.jsonl"
        if not path.exists():
            continue
        for line in path.read_text().splitlines():
            try:
                ref = json.loads(line)
                ref = {c: ref[c] for c in REF_COLUMNS}
            except (ValueError, KeyError, TypeError):
                continue  # a line cut short by a crash
            if ref["run"] == name:
                latest[(ref["run"], ref["stage"], ref["edge"], ref["round"])] = ref
    return [r for r in latest.values() if r["run"] in runs and r["key"] in artifacts]


def _swap_in(root: Path, artifacts: dict[str, dict[str, Any]], runs: dict[str, dict[str, Any]],
             refs: list[dict[str, Any]]) -> str:
    """Write the new catalog to a temporary file, then rename it into place; the old one (with its
    -wal, which must not be replayed onto the new file) is kept aside. Returns the old one's name."""
    tmp = root / "tmp" / f"catalog.{os.getpid()}.{time.monotonic_ns()}.sqlite"
    try:
        db = sqlite3.connect(tmp, isolation_level=None)
        try:
            db.executescript(_SCHEMA)
            db.execute("BEGIN")
            db.executemany(f"INSERT INTO artifacts VALUES ({','.join('?' * len(ARTIFACT_COLUMNS))})",
                           [tuple(r[c] for c in ARTIFACT_COLUMNS) for r in artifacts.values()])
            db.executemany(f"INSERT INTO runs VALUES ({','.join('?' * len(RUN_COLUMNS))})",
                           [tuple(r[c] for c in RUN_COLUMNS) for r in runs.values()])
            db.executemany(f"INSERT INTO refs VALUES ({','.join('?' * len(REF_COLUMNS))})",
                           [tuple(r[c] for c in REF_COLUMNS) for r in refs])
            db.execute("COMMIT")
        finally:
            db.close()
        with open(tmp, "rb") as f:
            os.fsync(f.fileno())
        catalog = root / "catalog.sqlite"
        kept = ""
        if catalog.exists():
            kept = f"catalog.sqlite.damaged-{time.strftime('%Y%m%dT%H%M%S')}"
            os.link(catalog, root / kept)
        for suffix in ("-wal", "-shm", "-journal"):
            side = root / f"catalog.sqlite{suffix}"
            if side.exists():
                if kept and suffix == "-wal":
                    os.replace(side, root / f"{kept}-wal")
                else:
                    side.unlink()
        os.replace(tmp, catalog)
        return kept
    finally:
        for leftover in (tmp, tmp.with_name(tmp.name + "-journal"), tmp.with_name(tmp.name + "-wal"),
                         tmp.with_name(tmp.name + "-shm")):
            leftover.unlink(missing_ok=True)
