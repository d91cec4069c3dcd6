"""What the catalog and the commands say about a store's state: damaged catalog text and SQLite or
filesystem failures as one ``StoreError`` line with the fix, renamed run folders, the filesystem a
store lives on, stale temporary files, held locks, and the catalog's identity."""

from __future__ import annotations

import errno
import fcntl
import json
import os
import shutil
import sqlite3
from pathlib import Path
from typing import Any

from avi_orch.store.layout import own_tmp
from avi_orch.store.objects import (
    LocalObjects,
    Objects,
)
from avi_orch.store.payloads import (
    NO_SPACE,
    DiskFull,
    StoreError,
    is_disk_full,
)
from avi_orch.store.payloads import write_json as write_json_local


def catalog_json(text: Any, what: str, location: Path | str) -> Any:
    """A JSON column of the catalog, decoded; damaged text is one ``StoreError`` pointing at the rebuild
    (the manifests hold the same rows)."""
    try:
        return json.loads(text)
    except (TypeError, ValueError):
        raise StoreError(f"the catalog of {location} is damaged ({what} is not JSON); "
                         f"{rebuild_hint(location)}") from None


def rebuild_hint(root: Path | str) -> str:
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


def manifested_runs(root: Path | Objects) -> set[str]:
    """The runs whose manifest (``run.json``) is in the store."""
    if isinstance(root, Objects):
        return {rel.split("/")[1] for rel in root.list("runs/*/run.json")}
    return {p.parent.name for p in (root / "runs").glob("*/run.json")}


def misnamed_runs(root: Path | Objects) -> dict[str, str]:
    """Run folders whose manifest names another run (a renamed folder): folder -> the manifest's name.
    A run's name is its manifest's, since its refs and job log say that name."""
    objects = root if isinstance(root, Objects) else LocalObjects(root)
    found: dict[str, str] = {}
    for rel in objects.list("runs/*/run.json"):
        folder = rel.split("/")[1]
        try:
            name = json.loads(objects.read(rel)).get("name")
        except (OSError, ValueError, AttributeError):
            continue  # unreadable: fsck reports it as such
        if isinstance(name, str) and name != folder:
            found[folder] = name
    return found


def misnamed_hint(location: Path | str, folder: str, name: str) -> str:
    return (f"the run folder {location}/runs/{folder} holds the manifest of run {name!r} (renamed?); rename it "
            f"back (mv {location}/runs/{folder} {location}/runs/{name})")


def any_object(root: Path | Objects) -> bool:
    """Whether any payload or manifest is under ``objects/`` (cheap on a folder: stops at the first)."""
    if isinstance(root, Objects):
        return bool(root.list("objects/*/*/*"))
    return next((root / "objects").glob("*/*/*"), None) is not None


NETWORK_FILESYSTEMS = ("nfs", "nfs4", "cifs", "smb3", "smbfs", "fuse.sshfs", "lustre", "gpfs", "ceph", "fuse.ceph",
                       "glusterfs", "fuse.glusterfs", "9p", "afs", "beegfs", "fuse.s3fs", "fuse.gcsfuse")


def filesystem_type(path: Path, mountinfo: str | None = None) -> str:
    """The type of the filesystem ``path`` is on (from /proc/self/mountinfo; '' where unknown)."""
    if mountinfo is None:
        try:
            mountinfo = Path("/proc/self/mountinfo").read_text()
        except OSError:
            return ""
    best, kind = "", ""
    target = str(path.resolve())
    for line in mountinfo.splitlines():
        fields = line.split()
        if " - " not in line or len(fields) < 5:
            continue
        mount = fields[4].replace("\\040", " ")
        after = line.split(" - ", 1)[1].split()
        inside = target == mount or target.startswith(mount.rstrip("/") + "/")
        if after and inside and len(mount) >= len(best):
            best, kind = mount, after[0]
    return kind


def stale_tmp(root: Path) -> list[Path]:
    """Half-written files left by writers that have died: only names the store generates (with the
    writer's pid), never a link, never anything else a folder holds."""
    found = []
    for path, pid in own_tmp(root):
        try:
            os.kill(pid, 0)
            continue  # its writer is still alive (another run in this store)
        except ProcessLookupError:
            pass
        except (PermissionError, OverflowError):
            continue
        found.append(path)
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


def catalog_identity(catalog_dir: Path, objects: Objects) -> str:
    """A remote store's catalog folder names its store and has an id (``store.json``): a folder made for
    another store is refused, and the coordinator lease tells catalogs apart by the id."""
    path = catalog_dir / "store.json"
    try:
        info = json.loads(path.read_text())
    except FileNotFoundError:
        info = {"store": objects.url, "catalog_id": os.urandom(16).hex()}
        (catalog_dir / "tmp").mkdir(parents=True, exist_ok=True)
        write_json_local(catalog_dir, path, info)
    except ValueError:
        raise StoreError(f"{path} is damaged; remove the catalog folder {catalog_dir} and "
                         f"{rebuild_hint(objects.url)}") from None
    if info.get("store") != objects.url:
        raise StoreError(f"the catalog folder {catalog_dir} belongs to the store {info.get('store')}, not "
                         f"{objects.url}; pass another --catalog")
    return str(info["catalog_id"])
