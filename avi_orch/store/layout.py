"""What in a folder belongs to the store, so the store touches nothing else.

A folder becomes a store only when it is empty (or new) or already is one: it holds the marker
``avi-orch-store.json`` or a catalog (stores made before the marker). Inside it the store follows no
symbolic link: its own folders may not be links, listings skip whatever lies behind one, and it
removes only the temporary files whose names it generates itself. So ``--store .`` on a project
folder is refused, and a ``tmp`` that points elsewhere never has its files deleted.
"""

from __future__ import annotations

import json
import os
import re
from pathlib import Path

from avi_orch.store.payloads import KEY, StoreError, through_link

__all__ = ["MARKER", "PARTS", "claim", "contents", "is_store", "mark", "own_tmp", "refuse_links", "through_link",
           "unmake"]

MARKER = "avi-orch-store.json"  # written when the store is made; what says "this folder is a store"
PARTS = ("objects", "runs", "tmp", "quarantine", "checkpoints", "progress")  # the store's own folders
CATALOG_FOLDER_FILES = ("store.json",)  # what a remote store's catalog folder may hold before its catalog
PLACEHOLDERS = ("README.md", ".gitignore", ".gitkeep")  # what keeps an empty folder in git (the repo's artifacts/)

# The temporary names the store's writers generate, each with its writer's pid (what decides "stale"):
#   tmp/<key>.<pid>.<ns><ext>  payloads           tmp/manifest.<pid>.<ns>.tmp   manifests
#   tmp/jobs.<pid>.<name>      job-log files      tmp/catalog.<pid>.<ns>.sqlite  a rebuilt catalog
#   checkpoints/<key>[.<part>].<pid>.tmp          within-job checkpoints
TMP_NAME = re.compile(r"(?:[0-9a-f]{32}|manifest|jobs|catalog)\.(\d{1,10})\..+")
CHECKPOINT_TMP = re.compile(r"[0-9a-f]{32}(?:\.[a-z]+)?\.(\d{1,10})\.tmp")


def is_store(root: Path) -> bool:
    """Whether ``root`` holds the marker or a catalog (a store made before markers), or a manifest of ours."""
    if (root / MARKER).is_file() or (root / "catalog.sqlite").is_file():
        return True
    if any(root.glob("catalog.sqlite.damaged-*")):
        return True
    return _has_manifest(root)


def _has_manifest(root: Path) -> bool:
    """A store whose catalog and marker were both lost still holds its manifests."""
    objects = root / "objects"
    if not objects.is_dir() or objects.is_symlink():
        return False
    for path in objects.glob("*/*/*.json"):
        if through_link(root, path) or not KEY.fullmatch(path.stem):
            continue
        try:
            manifest = json.loads(path.read_text())
        except (OSError, ValueError):
            continue
        if isinstance(manifest, dict) and manifest.get("key") == path.stem and "sha256" in manifest:
            return True
    return False


def claim(root: Path, allowed: tuple[str, ...] = ()) -> None:
    """Make ``root`` a store: refused unless it is new, empty (but for ``allowed`` names and placeholders such as
    a README) or already a store; the store never deletes a placeholder."""
    if root.is_dir() and not is_store(root):
        strangers = sorted(p.name for p in root.iterdir() if p.name not in (*allowed, *PLACEHOLDERS, MARKER))
        if strangers:
            shown = ", ".join(strangers[:3]) + (" ..." if len(strangers) > 3 else "")
            raise StoreError(f"--store {root}: the folder is not empty ({shown}) and is not an avi-orch store "
                             f"(no {MARKER}); give a new or empty folder, or an existing store")
    root.mkdir(parents=True, exist_ok=True)
    mark(root)


def mark(root: Path) -> None:
    """Write the marker if it is missing (made exclusively: never over a file that is there)."""
    path = root / MARKER
    if path.exists() or path.is_symlink():
        return
    try:
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
    except FileExistsError:
        return
    with os.fdopen(fd, "w") as f:
        f.write(json.dumps({"avi-orch-store": 1}) + "\n")


def refuse_links(root: Path, parts: tuple[str, ...] = PARTS) -> None:
    """The store's own folders must be folders, not links to somewhere the store would then write or clean."""
    for name in (*parts, MARKER, "catalog.sqlite", "lock"):
        path = root / name
        if path.is_symlink():
            raise StoreError(f"{path} is a symbolic link; a store follows no links (it could change or delete "
                             f"what the link points at): replace it with a {'folder' if name in parts else 'file'}")


def own_tmp(root: Path) -> list[tuple[Path, int]]:
    """The store's own temporary files (not links), with the pid of the process that writes each."""
    found: list[tuple[Path, int]] = []
    for folder, pattern in ((root / "tmp", TMP_NAME), (root / "checkpoints", CHECKPOINT_TMP)):
        if not folder.is_dir() or folder.is_symlink():
            continue
        for path in folder.iterdir():
            m = pattern.fullmatch(path.name)
            if m and not path.is_symlink() and path.is_file():
                found.append((path, int(m.group(1))))
    return found


def contents(root: Path) -> set[str] | None:
    """The names in ``root`` now (None when it does not exist): what ``unmake`` must leave."""
    try:
        return {p.name for p in root.iterdir()}
    except FileNotFoundError:
        return None
    except NotADirectoryError:
        return set()


STORE_FILES = (MARKER, "lock", "catalog.sqlite", "catalog.sqlite-wal", "catalog.sqlite-shm", "catalog.sqlite-journal")


def unmake(root: Path, before: set[str] | None) -> None:
    """Undo a store this command made and wrote nothing into (a run refused before it began): remove the
    files and empty folders that were not there ``before``, and ``root`` itself if it was made. Anything
    else, such as a folder holding something, stays."""
    if not root.is_dir() or any(p.is_dir() and any(p.iterdir()) for p in (root / "runs", root / "objects")):
        return  # a run began: the store holds what it wrote
    for name in STORE_FILES:
        if name not in (before or set()):
            (root / name).unlink(missing_ok=True)
    for name in PARTS:
        if name not in (before or set()):
            try:
                (root / name).rmdir()  # only if empty
            except OSError:
                pass
    if before is None:
        try:
            root.rmdir()
        except OSError:
            pass
