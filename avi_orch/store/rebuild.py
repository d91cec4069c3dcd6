"""``avi-orch fsck --rebuild``: the catalog rebuilt from the payloads' manifests and the runs' refs
and job logs, swapped in whole (the old one kept beside it), under the store lock."""

from __future__ import annotations

import json
import os
import sqlite3
import time
from pathlib import Path
from typing import Any

from avi_orch.store.catalog import _SCHEMA, ARTIFACT_COLUMNS, JSON_COLUMNS, PRUNED, REF_COLUMNS, RUN_COLUMNS
from avi_orch.store.fsck import (
    Report,
    Where,
    _canonical,
    _ref_slot,
    _require_store,
    _short,
    _store_lock,
    expected_refs,
    payload_files,
    read_catalog,
    read_manifests,
    set_aside,
    unreadable_job_logs,
    verify,
    where,
)
from avi_orch.store.health import catalog_error, misnamed_hint, misnamed_runs, os_error, stale_tmp
from avi_orch.store.payloads import (
    StoreError,
    manifest_path,
)


def rebuild(root: str | Path, remove_orphans: bool = False, catalog: str | Path | None = None) -> Report:
    """Rebuild ``catalog.sqlite`` from the manifests (under the store lock: no run may be running)."""
    at = where(root, catalog)
    _require_store(at)
    for sub in ("runs", "tmp", "checkpoints") if at.remote else ("objects", "runs", "tmp", "quarantine",
                                                                 "checkpoints"):
        (at.catalog / sub).mkdir(parents=True, exist_ok=True)
    with _store_lock(at, adopt=True):
        try:
            return _rebuild(at, remove_orphans)
        except sqlite3.Error as exc:
            raise catalog_error(at.catalog, exc) from None
        except OSError as exc:
            raise os_error(at.catalog, exc) from None


def _rebuild(at: Where, remove_orphans: bool) -> Report:
    misnamed = misnamed_runs(at.objects)
    if misnamed:  # a run's refs and job log name it: rebuilt under its folder's name it would own nothing
        folder, name = sorted(misnamed.items())[0]
        raise StoreError(misnamed_hint(at.location, folder, name) + "; nothing was changed")
    report = Report(at.location)
    old_artifacts, old_runs, old_refs, why = read_catalog(at.catalog)
    report.notes.append(f"old catalog: {'readable' if old_artifacts is not None else 'unusable, ' + why}")
    manifests = read_manifests(at, report)
    # a readable old catalog fills in what has no manifest (stores made before manifests existed)
    backfilled = {k: r for k, r in (old_artifacts or {}).items() if k not in manifests and _canonical(r)}
    artifacts: dict[str, dict[str, Any]] = {}
    for key, row in {**backfilled, **manifests}.items():
        if row["format"] == PRUNED:
            artifacts[key] = row
            continue
        problem = verify(at, row)
        if problem == "missing":
            report.add("missing", f"{_short(row)}: left out; 'avi-orch resume RUN' recomputes it")
            at.objects.remove(manifest_path(row["kind"], key))
        elif problem:
            report.add("damaged", f"{_short(row)}: {problem[9:]}; quarantined")
            at.objects.remove(manifest_path(row["kind"], key))
            if not at.objects.links(row["path"]):  # a link is left alone: the store removes only its own files
                at.objects.move(row["path"], f"quarantine/{key}.{int(time.time())}{Path(row['path']).suffix}")
        else:
            artifacts[key] = row
            if key in backfilled:
                at.objects.write_json(manifest_path(row["kind"], key), _manifest(row))
    runs = _rebuild_runs(at, old_runs, report)
    refs = _rebuild_refs(at, old_refs, runs, artifacts)
    orphans = sorted(p for k, p in payload_files(at).items() if k not in artifacts and k not in manifests)
    for rel in orphans:
        if remove_orphans:
            at.objects.remove(rel)
        else:
            report.add("orphans", f"{rel} (no manifest: never committed; --yes removes it)")
    tmp = stale_tmp(at.catalog)  # before our own temporary catalog is there
    for path in tmp:
        if remove_orphans:
            path.unlink(missing_ok=True)
        else:
            report.add("stale tmp", f"{path.relative_to(at.catalog)} (--yes removes it)")
    set_aside(at, unreadable_job_logs(at), report)  # a cut-short job-log file would break every jobs table
    kept = _swap_in(at.catalog, artifacts, runs, refs)
    report.done.append(f"rebuilt the catalog: {len(runs)} runs, {len(artifacts)} artifacts, {len(refs)} refs"
                       + (f"; the old catalog is kept as {kept}" if kept else ""))
    if remove_orphans and (orphans or tmp):
        report.done.append(f"removed {len(orphans)} orphans and {len(tmp)} stale temporary files")
    if report.problems.get("missing") or report.problems.get("damaged"):
        report.hint = "'avi-orch resume RUN' recomputes what a run lacks"
    return report


def _manifest(row: dict[str, Any]) -> dict[str, Any]:
    return {c: json.loads(row[c]) if c in JSON_COLUMNS else row[c] for c in ARTIFACT_COLUMNS}


def _run_names(at: Where) -> list[str]:
    """The runs the store has files of (a folder under ``runs/``; remotely, a run.json or task.toml)."""
    if not at.remote:
        runs = at.catalog / "runs"
        return sorted(p.name for p in runs.iterdir() if p.is_dir()) if runs.is_dir() else []
    return sorted({rel.split("/")[1] for rel in at.objects.list("runs/*/*") if rel.endswith(("/run.json",
                                                                                              "/task.toml"))})


def _rebuild_runs(at: Where, old_runs: dict[str, dict[str, Any]], report: Report) -> dict[str, dict[str, Any]]:
    runs: dict[str, dict[str, Any]] = {}
    for name in _run_names(at):
        row: dict[str, Any] | None = None
        try:
            manifest = json.loads(at.objects.read(f"runs/{name}/run.json"))
            row = {c: manifest[c] for c in RUN_COLUMNS if c != "task"}
        except FileNotFoundError:
            if name in old_runs:
                row = {c: old_runs[name][c] for c in RUN_COLUMNS if c != "task"}
                at.objects.write_json(f"runs/{name}/run.json", row)  # made before manifests: written now
        except (OSError, ValueError, KeyError, TypeError) as exc:
            report.add("unreadable manifests", f"runs/{name}/run.json ({type(exc).__name__})")
        if row is None:
            if name not in old_runs and at.objects.exists(f"runs/{name}/task.toml"):
                report.add("runs not restored", f"{name}: no run.json (and no readable old catalog row)")
            continue
        try:
            row["task"] = at.objects.read(f"runs/{name}/task.toml").decode()
        except (OSError, UnicodeDecodeError):
            row["task"] = old_runs.get(name, {}).get("task", "")
            if not row["task"]:
                report.add("runs not restored", f"{name}: no task.toml")
                continue
        if row["status"] == "running":  # nothing runs during a rebuild (the store lock is ours)
            row["status"] = "interrupted"
        runs[name] = row
    return runs


def _rebuild_refs(at: Where, old_refs: list[dict[str, Any]], runs: dict[str, dict[str, Any]],
                  artifacts: dict[str, dict[str, Any]]) -> list[dict[str, Any]]:
    """The old catalog's refs (if readable) overlaid with what each run's files record (``expected_refs``:
    the last line of each slot of refs.jsonl, then the job log for slots it lacks), so a rebuilt
    catalog references everything the old one did; only refs whose artifact exists."""
    latest: dict[tuple[str, str, str, int], dict[str, Any]] = {_ref_slot(r): r for r in old_refs}
    for name in runs:
        latest.update(expected_refs(at, name, artifacts))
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
            stamp = f"catalog.sqlite.damaged-{time.strftime('%Y%m%dT%H%M%S')}"
            kept = next(name for n in range(1, 10_000) if not (root / (name := stamp + (f"-{n}" if n > 1 else "")))
                        .exists())  # two rebuilds within a second keep both old catalogs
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
