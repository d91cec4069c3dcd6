"""Where a store's payloads and manifests live: a local folder (or shared mount), or any fsspec URL.

``Objects`` is the small set of file operations the store needs, by path relative to the store:
read, write whole, append a line, list, move, remove, exclusive create. ``LocalObjects`` is the
POSIX folder of before (temporary file, fsync, rename); ``store.remote.RemoteObjects`` is an fsspec
filesystem. The coordinator lease of a remote store is in ``store.lease`` (re-exported here).
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from pathlib import Path
from typing import Any

import pandas as pd

from avi_orch.store.payloads import (
    ArtifactRef,
    ChecksumError,
    StoreError,
    _decode,
    first_link,
    payload_path,
    read_payload,
    sha256_of,
    through_link,
    write_file,
    write_json,
)

LOCAL_PROTOCOLS = ("file", "local")


def protocol_of(location: str | Path) -> str | None:
    """The URL protocol of a ``--store`` value (``s3``), or None for a local folder."""
    text = str(location)
    if "://" not in text:
        return None
    proto = text.split("://", 1)[0].lower()
    return None if proto in LOCAL_PROTOCOLS else proto


def is_remote(location: str | Path) -> bool:
    return protocol_of(location) is not None


def local_path(location: str | Path) -> Path:
    """A local store's folder (``file://`` URLs included)."""
    text = str(location)
    return Path(text.split("://", 1)[1]) if "://" in text else Path(text)


class Objects:
    """File operations on the store by relative path (``objects/...``, ``runs/<run>/...``)."""

    url: str  # how messages name the store
    remote: bool = False

    def read(self, rel: str) -> bytes:
        raise NotImplementedError

    def write(self, rel: str, data: bytes) -> None:
        """Write a whole object: it appears whole or not at all (or, remotely, is never read unverified)."""
        raise NotImplementedError

    def write_json(self, rel: str, obj: Any) -> None:
        self.write(rel, (json.dumps(obj, sort_keys=True, indent=1) + "\n").encode())

    def append(self, rel: str, line: str) -> None:
        raise NotImplementedError

    def exists(self, rel: str) -> bool:
        raise NotImplementedError

    def size(self, rel: str) -> int:
        """Bytes of an object (FileNotFoundError if there is none)."""
        raise NotImplementedError

    def sha256(self, rel: str) -> str:
        raise NotImplementedError

    def remove(self, rel: str) -> None:
        """Remove an object if it exists."""
        raise NotImplementedError

    def move(self, rel: str, to: str) -> None:
        raise NotImplementedError

    def list(self, pattern: str) -> list[str]:
        """Relative paths matching a glob (``objects/*/*/*.json``), sorted."""
        raise NotImplementedError

    def create(self, rel: str, data: bytes) -> bool:
        """Create an object only if there is none (False if one exists)."""
        raise NotImplementedError

    def links(self, pattern: str) -> list[str]:
        """Matches that are symbolic links or lie behind one (an object store has none)."""
        return []

    def forget(self) -> None:
        """Drop what this process remembers of the store (another coordinator may have written it since)."""

    def put_file(self, local: Path, rel: str) -> None:
        """Upload a local file as an object."""
        self.write(rel, local.read_bytes())

    def get_file(self, rel: str, local: Path) -> None:
        local.parent.mkdir(parents=True, exist_ok=True)
        local.write_bytes(self.read(rel))

    def intact(self, ref: ArtifactRef) -> bool:
        """Whether ``ref``'s payload exists with its size and checksum."""
        rel = _rel(ref)
        try:
            return self.size(rel) == ref.bytes and self.sha256(rel) == ref.sha256
        except FileNotFoundError:
            return False

    def read_payload(self, ref: ArtifactRef) -> pd.DataFrame | dict[str, Any]:
        """Read and checksum-verify a payload (torch with ``weights_only=True``, npz without pickles)."""
        try:
            data = self.read(_rel(ref))
        except FileNotFoundError:
            raise ChecksumError(f"artifact {ref.kind}/{ref.key} is missing at {ref.path}") from None
        if hashlib.sha256(data).hexdigest() != ref.sha256:
            raise ChecksumError(f"artifact {ref.kind}/{ref.key} fails its checksum ({self.url}/{ref.path})")
        try:
            return _decode(data, ref)
        except Exception as exc:  # as payloads.read_payload: bytes that match but do not load
            raise ChecksumError(f"artifact {ref.kind}/{ref.key} ({ref.path}) cannot be loaded safely "
                                f"({type(exc).__name__}); it is not an avi-orch payload") from None


def _rel(ref: ArtifactRef) -> str:
    """A ref's canonical path (a damaged catalog row is refused, as on the local disk)."""
    payload_path("", ref)
    return ref.path


class LocalObjects(Objects):
    """A POSIX folder: the store of before, byte for byte (temporary file in ``tmp/``, fsync, rename)."""

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)
        self.url = str(self.root)

    def read(self, rel: str) -> bytes:
        return (self.root / rel).read_bytes()

    def write(self, rel: str, data: bytes) -> None:
        target = self._own(rel, "write")
        target.parent.mkdir(parents=True, exist_ok=True)
        write_file(self.root, target, data)

    def write_json(self, rel: str, obj: Any) -> None:
        write_json(self.root, self._own(rel, "write"), obj)

    def append(self, rel: str, line: str) -> None:
        target = self._own(rel, "write")
        target.parent.mkdir(parents=True, exist_ok=True)
        with open(target, "a") as f:  # one write per line: no interleaving
            f.write(line)

    def exists(self, rel: str) -> bool:
        return (self.root / rel).exists()

    def size(self, rel: str) -> int:
        return (self.root / rel).stat().st_size

    def sha256(self, rel: str) -> str:
        return sha256_of(self.root / rel)

    def _own(self, rel: str, what: str) -> Path:
        """The path of ``rel``, refused if it is a link or lies behind one (the store changes nothing it
        would reach only through a link: that is outside it)."""
        path = self.root / rel
        if through_link(self.root, path):
            raise StoreError(f"{path} lies behind a symbolic link; the store does not {what} through links "
                             "(remove the link by hand if it is not wanted)")
        return path

    def remove(self, rel: str) -> None:
        self._own(rel, "delete").unlink(missing_ok=True)

    def move(self, rel: str, to: str) -> None:
        source, target = self._own(rel, "move files"), self._own(to, "move files")
        target.parent.mkdir(parents=True, exist_ok=True)
        shutil.move(str(source), target)

    def list(self, pattern: str) -> list[str]:
        """Matches that are plain files or folders of the store: nothing behind a symbolic link."""
        return sorted(p.relative_to(self.root).as_posix() for p in self.root.glob(pattern)
                      if not through_link(self.root, p))

    def links(self, pattern: str) -> list[str]:
        """The links that matches are or lie behind (what ``list`` leaves out, for fsck to report)."""
        return sorted({link.relative_to(self.root).as_posix() for p in self.root.glob(pattern)
                       if (link := first_link(self.root, p)) is not None})

    def create(self, rel: str, data: bytes) -> bool:
        target = self.root / rel
        target.parent.mkdir(parents=True, exist_ok=True)
        try:
            fd = os.open(target, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
        except FileExistsError:
            return False
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        return True

    def put_file(self, local: Path, rel: str) -> None:
        target = self.root / rel
        target.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(local, target)

    def read_payload(self, ref: ArtifactRef) -> pd.DataFrame | dict[str, Any]:
        return read_payload(self.root, ref)

    def intact(self, ref: ArtifactRef) -> bool:
        path = payload_path(self.root, ref)
        return (path.exists() and not through_link(self.root, path) and path.stat().st_size == ref.bytes
                and sha256_of(path) == ref.sha256)


def open_objects(location: str | Path, option: str = "--store") -> Objects:
    """The objects of a store at ``location``: a folder, or a URL of any installed fsspec backend
    (``store.remote``)."""
    proto = protocol_of(location)
    if proto is None:
        return LocalObjects(local_path(location))
    from avi_orch.store.remote import open_remote  # fsspec is imported only for a remote store

    return open_remote(location, proto, option)


def default_catalog(url: str) -> Path:
    """Where a remote store's catalog lives by default: a folder per store URL in the user's cache."""
    cache = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    return cache / "avi-orch" / "catalogs" / hashlib.sha256(url.encode()).hexdigest()[:16]


# the lease, once here, is its own module; imported from here by older code
from avi_orch.store.lease import LEASE, LEASE_SECONDS, WRITER, CoordinatorLease, lease_for, process_space  # noqa: E402

__all__ = ["LEASE", "LEASE_SECONDS", "WRITER", "CoordinatorLease", "LocalObjects", "Objects", "default_catalog",
           "is_remote", "lease_for", "local_path", "open_objects", "process_space", "protocol_of"]
