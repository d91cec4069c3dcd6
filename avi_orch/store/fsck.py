"""Checking and repairing a store (``avi-orch fsck``).

The payloads and the manifests written beside them are the truth; ``catalog.sqlite`` is an index
of them:

    objects/<kind>/<k[:2]>/<k>.json   an artifact's catalog row (``Store.commit``)
    runs/<run>/run.json + task.toml   a run's row
    runs/<run>/refs.jsonl             a run's refs, appended whenever one is made or changes

``check`` verifies every catalogued payload against its size, SHA-256 and canonical path and
reports missing and damaged payloads, orphans (payload files the catalog does not know), lost or
missing manifests and stale temporary files; it changes nothing unless asked to (``fix``).
``avi_orch.store.rebuild`` writes a new catalog from the manifests (each payload verified first;
damaged ones go to quarantine) into a temporary file and renames it into place, keeping the old
catalog as ``catalog.sqlite.damaged-<time>``.

A store URL (``s3://bucket/prefix``) is checked and rebuilt the same way: the manifests and payloads
are read from the object store, the catalog is written in its local folder, and a rebuild makes that
catalog the store's (``CoordinatorLease``'s ``catalog.json``), so a second machine can take over a
store whose coordinator machine is gone.
"""

from __future__ import annotations

import fcntl
import io
import json
import os
import re
import sqlite3
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq

from avi_orch.store.catalog import ARTIFACT_COLUMNS, JSON_COLUMNS, PRUNED, REF_COLUMNS
from avi_orch.store.health import catalog_identity, misnamed_hint, misnamed_runs, stale_tmp
from avi_orch.store.layout import MARKER, is_store, refuse_links
from avi_orch.store.locks import store_lock
from avi_orch.store.objects import LEASE, Objects, default_catalog, lease_for, local_path, open_objects
from avi_orch.store.payloads import (
    FORMATS,
    KEY,
    KIND,
    StoreError,
    checked_body,
    manifest_path,
    object_path,
)


@dataclass
class Where:
    """A store being checked: its objects (a folder or a URL) and the local folder of its catalog."""

    objects: Objects
    catalog: Path  # the folder of catalog.sqlite, the locks and tmp/ (the store's folder, for a folder store)
    location: str  # what to pass as --store

    @property
    def remote(self) -> bool:
        return self.objects.remote


def where(location: str | Path, catalog: str | Path | None = None) -> Where:
    objects = open_objects(location)
    if not objects.remote:
        at = Where(objects, local_path(location), objects.url)
    else:
        at = Where(objects, Path(catalog) if catalog is not None else default_catalog(objects.url), objects.url)
    refuse_links(at.catalog)  # fsck follows no link out of the store, and so cleans nothing outside it
    return at

SHOWN = 10  # findings listed per class; the rest are counted


@dataclass
class Report:
    """What ``check`` or ``rebuild`` found (problems by class) and did."""

    root: Path | str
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


@contextmanager
def _store_lock(at: Where, adopt: bool = False) -> Iterator[Any]:
    """The gc protocol: refused while any run is running in the store (on this machine: the flock; on any
    machine, for a store URL: the coordinator lease, which a rebuild takes for its new catalog)."""
    with store_lock(at.catalog, "avi-orch fsck") as f:
        if not at.remote:
            yield f
            return
        with lease_for(at.objects, at.catalog, catalog_identity(at.catalog, at.objects)).held(adopt):
            yield f


def _lock_busy(at: Where) -> bool:
    """Whether a run holds the store lock: probed through a read-only descriptor, so a check writes
    nothing (and works on a read-only store)."""
    try:
        fd = os.open(at.catalog / "lock", os.O_RDONLY)
    except OSError:
        fd = -1
    if fd >= 0:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            return True
        except OSError:
            pass
        finally:
            os.close(fd)
    return at.remote and at.objects.exists(LEASE)  # another machine's coordinator may be writing


def _require_store(at: Where) -> None:
    if at.remote:
        if not ((at.catalog / "catalog.sqlite").exists() or at.objects.list("objects/*/*/*")
                or at.objects.list("runs/*/run.json")):
            raise StoreError(f"no avi-orch store at {at.location} (no objects there, and no catalog in {at.catalog})")
        return
    root = at.catalog
    if not root.is_dir() or not is_store(root):  # a folder that is not ours is never "repaired"
        raise StoreError(f"no avi-orch store at {root} (expected {root / 'catalog.sqlite'} or {root / MARKER})")


# ---------------------------------------------------------------------- reading what is there
def read_catalog(root: Path) -> tuple[dict[str, dict[str, Any]] | None, dict[str, dict[str, Any]], list[dict], str]:
    """The old catalog's artifacts, runs and refs as rows, and '' or why it cannot be read (then None)."""
    path = root / "catalog.sqlite"
    if not path.is_file():
        return None, {}, [], "it is missing"
    try:
        db = sqlite3.connect(f"{path.resolve().as_uri()}?mode=ro", uri=True, timeout=10)
        try:
            db.execute("SELECT count(*) FROM sqlite_master").fetchone()
        except sqlite3.OperationalError:  # a read-only folder, where SQLite cannot make the WAL's -shm
            db.close()
            db = sqlite3.connect(f"{path.resolve().as_uri()}?immutable=1", uri=True, timeout=10)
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


PAYLOAD_NAME = re.compile(r"objects/([a-z][a-z_]{0,31})/([0-9a-f]{2})/(\2[0-9a-f]{30})(\.parquet|\.pt|\.npz)")


def payload_files(at: Where) -> dict[str, str]:
    """Every payload under ``objects/`` by key, as a path in the store: only names the store gives its
    payloads (manifests, ``.json``, and whatever else lies there are not payloads, and never removed)."""
    return {m.group(3): rel for rel in at.objects.list("objects/*/*/*") if (m := PAYLOAD_NAME.fullmatch(rel))}


def read_manifests(at: Where, report: Report) -> dict[str, dict[str, Any]]:
    """The artifacts' manifests by key, as catalog rows; unreadable or inconsistent ones are reported."""
    rows: dict[str, dict[str, Any]] = {}
    for rel in at.objects.list("objects/*/*/*.json"):
        try:
            manifest = json.loads(at.objects.read(rel))
            row = {c: manifest[c] for c in ARTIFACT_COLUMNS}
            for c in JSON_COLUMNS:
                row[c] = json.dumps(row[c], sort_keys=True)  # as ``Store.commit`` wrote it
            expected = manifest_path(row["kind"], row["key"])
        except (OSError, ValueError, KeyError, TypeError, StoreError) as exc:
            report.add("unreadable manifests", f"{rel} ({type(exc).__name__})")
            continue
        if expected != rel or not _canonical(row):
            report.add("unreadable manifests", f"{rel} (names another artifact or path)")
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


def verify(at: Where, row: dict[str, Any]) -> str:
    """'' when the row's payload is whole, else what is wrong with it ('missing' or why it is damaged)."""
    if at.objects.links(row["path"]):
        return "damaged: a symbolic link (not followed)"
    try:
        size = at.objects.size(row["path"])
    except (FileNotFoundError, IsADirectoryError, NotADirectoryError):
        return "missing"
    if not at.remote and not (at.catalog / row["path"]).is_file():
        return "missing"
    if size != row["bytes"]:
        return f"damaged: {size:,} bytes, {row['bytes']:,} expected"
    if at.objects.sha256(row["path"]) != row["sha256"]:
        return "damaged: checksum mismatch"
    return ""


def _short(row: dict[str, Any]) -> str:
    return f"{row['kind']} {row['key']} ({row['path']})"


# ---------------------------------------------------------------------- check
def check(root: str | Path, fix: bool = False, catalog: str | Path | None = None) -> Report:
    """Verify the store; with ``fix``, quarantine damaged payloads, forget missing ones, and remove
    orphans and stale temporary files (under the store lock: no run may be running)."""
    at = where(root, catalog)
    _require_store(at)
    if fix:
        with _store_lock(at):
            return _check(at, True)
    return _check(at, False)


def _check(at: Where, fix: bool) -> Report:
    from avi_orch.store.health import manifested_runs

    root = at.location
    report = Report(root)
    busy = not fix and _lock_busy(at)
    artifacts, runs, refs, why = read_catalog(at.catalog)
    manifests = read_manifests(at, report)
    rebuild_hint = f"run 'avi-orch fsck --store {root} --rebuild' to rebuild the catalog from the payloads"
    for folder, name in sorted(misnamed_runs(at.objects).items()):
        report.add("misnamed runs", misnamed_hint(root, folder, name))
    for rel in at.objects.links("objects/*/*/*") + at.objects.links("runs/*/*"):
        report.add("links", f"{rel} is a symbolic link; the store neither follows nor removes it (remove it by hand)")
    if artifacts is None:  # still verify what a rebuild would restore
        report.add("catalog", f"{at.catalog / 'catalog.sqlite'} cannot be used: {why}")
        report.notes.append(f"store {root}: {len(manifests)} artifacts in manifests")
    else:
        report.notes.append(f"store {root}: {len(artifacts)} artifacts, {len(runs)} runs in the catalog")
        for key in sorted(set(manifests) - set(artifacts)):
            report.add("lost from the catalog", f"{_short(manifests[key])} has a manifest but no catalog row")
        for name in sorted(manifested_runs(at.objects) - set(runs)):
            report.add("lost from the catalog", f"run {name} has a run.json but no catalog row")
        for problem in damaged_rows(artifacts, runs):
            report.add("damaged catalog rows", problem)
        for what, line in run_findings(at, artifacts, runs, refs):
            report.add(what, line)
    bad_logs = unreadable_job_logs(at)
    for rel in bad_logs:
        report.add("unreadable job logs", f"{rel} (cut short or damaged; --yes sets it aside in quarantine/)")
    bad_checkpoints = damaged_checkpoints(at.catalog)
    for path in bad_checkpoints:
        report.add("damaged checkpoints", f"{path.relative_to(at.catalog)} fails its checksum (--yes removes it; "
                                          "its job restarts from the round's start)")
    rows = manifests if artifacts is None else artifacts
    bad: list[dict[str, Any]] = []
    for row in rows.values():
        if not _canonical(row):
            report.add("bad paths", f"{row['kind']} {row['key']}: catalog path {row['path'][:80]!r}")
            continue
        if artifacts is not None and row["key"] not in manifests:
            report.add("without manifest", f"{_short(row)} (made before manifests; --rebuild writes them)")
        if row["format"] != PRUNED and (problem := verify(at, row)):
            report.add("missing" if problem == "missing" else "damaged",
                       _short(row) + ("" if problem == "missing" else f": {problem[9:]}"))
            bad.append(row)
    if any(report.problems.get(k) for k in ("catalog", "lost from the catalog", "without manifest", "lost refs",
                                             "damaged catalog rows")):
        report.hint = rebuild_hint
    if report.problems.get("misnamed runs"):
        report.hint = "rename each misnamed run folder back, then run fsck again"
    files = payload_files(at)
    orphans = sorted(files[k] for k in set(files) - set(rows))
    tmp = stale_tmp(at.catalog)
    for rel in orphans:
        line = f"{rel} ({at.objects.size(rel):,} bytes, in no catalog row)"
        if busy:  # a running run writes its payloads before it commits them
            report.notes.append(f"possibly in flight (a run is running): {line}")
        else:
            report.add("orphans", line)
    for path in tmp:
        report.add("stale tmp", f"{path.relative_to(at.catalog)}")
    if fix:
        if bad and artifacts is not None:
            _forget(at, bad, report)
            report.problems.pop("missing", None)
            report.problems.pop("damaged", None)
        for rel in orphans:
            at.objects.remove(rel)
        for path in tmp:
            path.unlink(missing_ok=True)
        if orphans or tmp:
            report.done.append(f"removed {len(orphans)} orphans and {len(tmp)} stale temporary files")
        set_aside(at, bad_logs, report)
        for path in bad_checkpoints:
            path.unlink(missing_ok=True)
        if bad_checkpoints:
            report.done.append(f"removed {len(bad_checkpoints)} damaged checkpoints")
        for what in ("orphans", "stale tmp", "unreadable job logs", "damaged checkpoints"):
            report.problems.pop(what, None)
    elif report.problems.get("orphans") or tmp or bad or bad_logs or bad_checkpoints:
        fix_hint = (f"'avi-orch fsck --store {root} --yes' quarantines damaged payloads, forgets missing ones and "
                    "removes orphans and stale temporary files; 'avi-orch resume RUN' recomputes what a run lacks")
        report.hint = f"{report.hint}; {fix_hint}" if report.hint else fix_hint
    return report


def damaged_rows(artifacts: dict[str, dict[str, Any]], runs: dict[str, dict[str, Any]]) -> list[str]:
    """Catalog rows whose JSON columns do not parse (the manifests hold them whole: a rebuild restores them)."""
    found = []
    for key, row in artifacts.items():
        for column in JSON_COLUMNS:
            try:
                json.loads(row[column])
            except (TypeError, ValueError):
                found.append(f"artifact {key}: its {column} is not JSON")
    for name, row in runs.items():
        if row.get("options_from"):
            try:
                json.loads(row["options_from"])
            except (TypeError, ValueError):
                found.append(f"run {name}: its options_from is not JSON")
    return found


def _ref_slot(ref: dict[str, Any]) -> tuple[str, str, str, int]:
    return ref["run"], ref["stage"], ref["edge"], int(ref["round"])


def logged_refs(at: Where, name: str) -> dict[tuple[str, str, str, int], dict[str, Any]]:
    """A run's refs as its own files record them: the last line of each slot in ``refs.jsonl``."""
    latest: dict[tuple[str, str, str, int], dict[str, Any]] = {}
    try:
        text = at.objects.read(f"runs/{name}/refs.jsonl").decode(errors="replace")
    except (FileNotFoundError, IsADirectoryError):
        return latest
    for line in text.splitlines():
        try:
            ref = json.loads(line)
            ref = {c: ref[c] for c in REF_COLUMNS}
            slot = _ref_slot(ref)
        except (ValueError, KeyError, TypeError):
            continue  # a line cut short by a crash
        if ref["run"] == name:
            latest[slot] = ref
    return latest


def job_log_history(at: Where, name: str) -> dict[tuple[str, str, str, int], list[dict[str, Any]]]:
    """Every finished job of a run's job log as a ref, per stage, edge and round, oldest first (by its
    wall clock from the run's start): the last one is the ref the job log implies."""
    found: dict[tuple[str, str, str, int], list[dict[str, Any]]] = {}
    created = None
    try:
        created = float(json.loads(at.objects.read(f"runs/{name}/run.json"))["created"])
    except (OSError, ValueError, KeyError, TypeError):
        pass
    for rel in at.objects.list(f"runs/{name}/jobs/*.parquet"):
        try:
            rows = pq.read_table(io.BytesIO(at.objects.read(rel)), use_threads=False).to_pylist()
        except (OSError, pa.ArrowException):
            continue
        for row in rows:
            if row.get("status") != "done" or row.get("run") != name:
                continue
            ref = {"run": name, "key": row["key"], "stage": row["kind"], "edge": row["edge"],
                   "round": int(row["round"]), "wall_seconds": float(row["end"]) - (created or float(row["start"]))}
            found.setdefault(_ref_slot(ref), []).append(ref)
    for history in found.values():
        history.sort(key=lambda r: r["wall_seconds"])  # stable: of equal times, the later line
    return found


def expected_refs(at: Where, name: str, artifacts: dict[str, dict[str, Any]]
                  ) -> dict[tuple[str, str, str, int], dict[str, Any]]:
    """Every ref a run's files say it has: ``refs.jsonl``, then its job log (with the companions each
    finished job's artifact names) for slots that file lacks, and for slots whose job ran again after
    the job of that file's ref (a coordinator killed between a job's log line and its ref: the newer
    artifact, if the catalog holds it, is the one the run goes on from)."""
    refs = logged_refs(at, name)
    for slot, history in job_log_history(at, name).items():
        ref = history[-1]
        if slot in refs:
            earlier = [r["key"] for r in history[:-1]]
            superseded = refs[slot]["key"] in earlier and ref["key"] != refs[slot]["key"]
            if not (superseded and ref["key"] in artifacts):
                continue
        refs[slot] = ref
        meta = artifacts.get(ref["key"], {}).get("meta") or "{}"
        try:
            companions = json.loads(meta).get("companions", {}) if isinstance(meta, str) else {}
        except (ValueError, AttributeError):
            companions = {}
        for kind, key in companions.items():
            refs.setdefault((name, kind, ref["edge"], ref["round"]), {**ref, "key": key, "stage": kind})
    return refs


def run_findings(at: Where, artifacts: dict[str, dict[str, Any]], runs: dict[str, dict[str, Any]],
                 refs: list[dict[str, Any]]) -> list[tuple[str, str]]:
    """What each catalogued run lacks: refs its files record but the catalog does not ('lost refs': a
    rebuild restores them), and refs whose artifact is gone ('runs lacking outputs': resume recomputes)."""
    found: list[tuple[str, str]] = []
    have: dict[tuple[str, str, str, int], str] = {_ref_slot(r): r["key"] for r in refs}
    lacking: dict[str, int] = {}
    for name in sorted(runs):
        for slot, ref in sorted(expected_refs(at, name, artifacts).items()):
            if have.get(slot) != ref["key"] and ref["key"] in artifacts:
                had = f" (it has {have[slot]})" if slot in have else ""
                found.append(("lost refs", f"run {name}: {slot[1]} {slot[2] or '-'} round {slot[3]} -> {ref['key']} "
                                           f"is in its files but not in the catalog{had}"))
    for ref in refs:
        if ref["run"] in runs and ref["key"] not in artifacts:
            lacking[ref["run"]] = lacking.get(ref["run"], 0) + 1
            if lacking[ref["run"]] <= SHOWN:
                found.append(("runs lacking outputs", f"run {ref['run']}: {ref['stage']} {ref['edge'] or '-'} round "
                                                      f"{ref['round']} ({ref['key']}) is missing or quarantined; "
                                                      f"'avi-orch resume {ref['run']}' recomputes it"))
    return found


def gc_refusal(store: Any) -> str:
    """'' when ``gc`` may delete what the catalog calls unreferenced; else why not: a run whose own files
    reference artifacts the catalog's refs lack (a lost refs table, a rebuild from a renamed folder) would
    lose them."""
    at = Where(store.objects, store.root, store.location)
    artifacts, runs, refs, why = read_catalog(at.catalog)
    if artifacts is None:
        return f"gc: the catalog cannot be read ({why}); run 'avi-orch fsck --store {at.location}' first"
    misnamed = misnamed_runs(at.objects)
    if misnamed:
        folder, name = sorted(misnamed.items())[0]
        return f"gc: {misnamed_hint(at.location, folder, name)}; gc deletes nothing until then"
    lost = [line for what, line in run_findings(at, artifacts, runs, refs) if what == "lost refs"]
    if lost:
        return (f"gc: {len(lost)} refs that runs' files record are missing from the catalog (first: {lost[0]}); "
                f"gc would delete what they use: run 'avi-orch fsck --store {at.location} --rebuild' first")
    return ""


def unreadable_job_logs(at: Where) -> list[str]:
    """Job-log files that do not read as Parquet (cut short by a crash or damaged)."""
    bad = []
    for rel in at.objects.list("runs/*/jobs/*.parquet"):
        try:
            pq.read_table(io.BytesIO(at.objects.read(rel)), use_threads=False)
        except (OSError, pa.ArrowException):
            bad.append(rel)
    return bad


def set_aside(at: Where, rels: list[str], report: Report) -> None:
    """Move unreadable job-log files to ``quarantine/`` (kept, but no longer read)."""
    for rel in rels:
        at.objects.move(rel, f"quarantine/{rel.replace('/', '--')}")
    if rels:
        report.done.append(f"set aside {len(rels)} unreadable job-log files in quarantine/")


CHECKPOINT_NAME = re.compile(r"[0-9a-f]{32}(?:\.[a-z]+)*\.(?:pt|npz)")


def damaged_checkpoints(root: Path) -> list[Path]:
    """Within-job checkpoints (``checkpoints/<key>...``) that fail their checksum line."""
    folder = root / "checkpoints"
    if not folder.is_dir() or folder.is_symlink():
        return []
    return sorted(p for p in folder.iterdir() if CHECKPOINT_NAME.fullmatch(p.name) and p.is_file()
                  and not p.is_symlink() and checked_body(p.read_bytes()) is None)


def _forget(at: Where, rows: list[dict[str, Any]], report: Report) -> None:
    """Quarantine damaged payloads and forget missing ones (their jobs run again on resume)."""
    from avi_orch.store.catalog import Store

    store = Store(at.location, create=False, catalog=at.catalog if at.remote else None)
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
