"""Where a store's payloads and manifests live: a local folder (or shared mount), or any fsspec URL.

``Objects`` is the small set of file operations the store needs, by path relative to the store:
read, write whole, append a line, list, move, remove, exclusive create. ``LocalObjects`` is the
POSIX folder of before (temporary file, fsync, rename); ``RemoteObjects`` is an fsspec filesystem
(``s3://bucket/prefix`` through s3fs, or whatever backend is installed). An object store has no
atomic rename, so there a payload is written once under its final, content-addressed path and the
catalog entry, made by the coordinator after it verified the object's size and SHA-256, is the
commit: an object without a catalog entry is garbage and never read.

The coordinator lease of a remote store is in ``store.lease`` (re-exported here).
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import math
import os
import shutil
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, TypeVar

import pandas as pd

from avi_orch.store.payloads import (
    NO_SPACE,
    ArtifactRef,
    ChecksumError,
    DiskFull,
    StoreError,
    StoreUnavailable,
    _decode,
    first_link,
    is_disk_full,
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


CALL_SECONDS = 30.0  # how long one call to a remote store may go unanswered (AVI_ORCH_STORE_TIMEOUT overrides)
SLOWEST = 1 << 20  # bytes/s: a transfer of known size gets size/SLOWEST more seconds (a slow link, not a dead one)
CHUNK = 1 << 20  # bytes read per call when hashing an object: each read has its own deadline
_T = TypeVar("_T")


def call_seconds() -> float:
    """The deadline of one remote store call: ``AVI_ORCH_STORE_TIMEOUT`` seconds, else ``CALL_SECONDS``."""
    raw = os.environ.get("AVI_ORCH_STORE_TIMEOUT", "").strip()
    if not raw:
        return CALL_SECONDS
    try:
        seconds = float(raw)
    except ValueError:
        seconds = math.nan
    if not (math.isfinite(seconds) and seconds > 0):
        raise StoreError(f"AVI_ORCH_STORE_TIMEOUT={raw[:40]!r}: give the seconds a store call may wait for an "
                         f"answer, a number above 0 (the default is {CALL_SECONDS:g})")
    return seconds


class RemoteObjects(Objects):
    """An fsspec filesystem under a URL prefix. Objects are written by one PUT each (whole or not at all
    on S3); the catalog entry, made after verification, is what commits a payload.

    Every backend call has a deadline (``seconds``; a transfer of known size gets more, and one that
    reports progress restarts it at each chunk): a store that stops answering is ``StoreUnavailable``
    after it, not a run stalled for minutes. The call runs in a daemon thread that the caller waits
    for, which works for any backend, sync or async, and for calls that are several requests (open,
    write, close); fsspec's own ``timeout=`` reaches only the async methods, not a file object's
    reads. An abandoned call ends on its own: on S3 through the connect and read timeouts
    ``open_objects`` gives botocore; its result is dropped (an unverified object is never read).
    """

    remote = True

    def __init__(self, url: str, fs: Any, base: str, seconds: float = CALL_SECONDS) -> None:
        self.url, self.fs, self.base = url.rstrip("/"), fs, base.rstrip("/")
        self.seconds = seconds
        self._appended: dict[str, bytes] = {}  # what this process last wrote of each appended object

    def _path(self, rel: str) -> str:
        return f"{self.base}/{rel}"

    def _silent(self, rel: str, seconds: float) -> str:
        """The one line of a call that got no answer (``seconds``: the deadline it was given)."""
        return (f"the store {self.url}: {rel}: no answer within {round(seconds, 1):g} s (a network outage, or the "
                "endpoint is down?); try again once it answers (AVI_ORCH_STORE_TIMEOUT sets the deadline)")

    def _call(self, rel: str, fn: Callable[..., _T], *args: Any, size: int = 0, moved: list[float] | None = None,
              **kwargs: Any) -> _T:
        """``fn(*args, **kwargs)``, or ``StoreUnavailable`` once it has not answered for the deadline
        (plus ``size / SLOWEST``). ``moved[0]``, stamped by a progress callback, restarts the deadline.

        Each call gets its own thread: a hung call never holds up another (the lease's renewals), and
        nothing is shared with it but the backend itself."""
        box: dict[str, Any] = {}
        done = threading.Event()

        def target() -> None:
            try:
                box["value"] = fn(*args, **kwargs)
            except BaseException as exc:  # handed to the caller's thread
                box["error"] = exc
            finally:
                done.set()

        since, seconds = time.monotonic(), self.seconds + size / SLOWEST
        threading.Thread(target=target, daemon=True, name="avi-orch-store-call").start()
        while not done.wait(max(0.0, since + seconds - time.monotonic())):
            if moved is not None and moved[0] > since:  # the transfer goes on: it has answered
                since, seconds = moved[0], self.seconds
                continue
            raise StoreUnavailable(self._silent(rel, seconds))
        if "error" in box:
            raise box["error"]
        return box["value"]

    def _progress(self) -> tuple[Any, list[float]]:
        """An fsspec callback and the time it last saw bytes move (what ``_call`` watches)."""
        from fsspec.callbacks import Callback

        moved = [time.monotonic()]
        return Callback(hooks={"moved": lambda *_, **__: moved.__setitem__(0, time.monotonic())}), moved

    @contextlib.contextmanager
    def _errors(self, rel: str, writing: bool = False) -> Iterator[None]:
        """Backend failures as one ``StoreError`` naming the object (a missing object read stays
        FileNotFoundError; one on a write means the bucket is missing)."""
        try:
            yield
        except FileNotFoundError:
            if writing:
                raise StoreError(f"the store {self.url}: cannot write {rel}: no such bucket or folder; create the "
                                 "bucket first (or check the URL)") from None
            raise
        except (FileExistsError, StoreError):
            raise
        except Exception as exc:
            text = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            if is_disk_full(exc):
                raise DiskFull(f"writing {self.url}/{rel}: {NO_SPACE}") from None
            if any("Timeout" in cls.__name__ for cls in type(exc).__mro__):  # the backend's own deadline passed
                raise StoreUnavailable(self._silent(rel, self.seconds)) from None
            raise StoreUnavailable(f"the store {self.url}: {rel}: {text} ({type(exc).__name__}); check the URL, "
                                   "the credentials and that the bucket exists") from None

    def read(self, rel: str) -> bytes:
        with self._errors(rel):
            return self._call(rel, self.fs.cat_file, self._path(rel))

    def write(self, rel: str, data: bytes) -> None:
        with self._errors(rel, writing=True):
            self._call(rel, self.fs.pipe_file, self._path(rel), data, size=len(data))
            self.fs.invalidate_cache(self._path(rel))

    def append(self, rel: str, line: str) -> None:
        """Object stores cannot append: rewrite the object with the line added (the coordinator, holding
        the lease, is its only writer)."""
        with self._errors(rel, writing=True):
            if rel not in self._appended:
                try:
                    self._appended[rel] = self._call(rel, self.fs.cat_file, self._path(rel))
                except FileNotFoundError:
                    self._appended[rel] = b""
            data = self._appended[rel] + line.encode()
            self._call(rel, self.fs.pipe_file, self._path(rel), data, size=len(data))
            self._appended[rel] = data

    def forget(self) -> None:
        self._appended.clear()
        self.fs.invalidate_cache()

    def exists(self, rel: str) -> bool:
        with self._errors(rel):
            self.fs.invalidate_cache(self._path(rel))
            return self._call(rel, self.fs.exists, self._path(rel))

    def size(self, rel: str) -> int:
        with self._errors(rel):
            self.fs.invalidate_cache(self._path(rel))
            return int(self._call(rel, self.fs.info, self._path(rel))["size"])

    def sha256(self, rel: str) -> str:
        h = hashlib.sha256()
        with self._errors(rel):
            f = self._call(rel, self.fs.open, self._path(rel), "rb", block_size=CHUNK)
            try:
                while chunk := self._call(rel, f.read, CHUNK):  # a deadline per chunk, whatever the size
                    h.update(chunk)
            finally:
                with contextlib.suppress(Exception):  # a read-only file: nothing to lose
                    f.close()
        return h.hexdigest()

    def remove(self, rel: str) -> None:
        with self._errors(rel):
            try:
                self._call(rel, self.fs.rm_file, self._path(rel))
            except FileNotFoundError:
                pass
            self.fs.invalidate_cache(self._path(rel))
            self._appended.pop(rel, None)

    def move(self, rel: str, to: str) -> None:
        with self._errors(rel):  # copy, then delete: the object stays readable until the copy exists
            self._call(rel, self.fs.copy, self._path(rel), self._path(to))
            self._call(rel, self.fs.rm_file, self._path(rel))
            self.fs.invalidate_cache()

    def list(self, pattern: str) -> list[str]:
        with self._errors(pattern):
            self.fs.invalidate_cache()
            found = self._call(pattern, self.fs.glob, self._path(pattern))
        prefix = self.base.split("://", 1)[-1] + "/"
        return sorted(p.split("://", 1)[-1][len(prefix):] for p in found)

    def _create(self, path: str, data: bytes) -> None:
        with self.fs.open(path, "xb") as f:  # S3: a conditional PUT (If-None-Match)
            f.write(data)

    def create(self, rel: str, data: bytes) -> bool:
        with self._errors(rel, writing=True):
            try:
                self._call(rel, self._create, self._path(rel), data, size=len(data))
            except FileExistsError:
                return False
            except (ValueError, NotImplementedError, TypeError):  # a backend without exclusive create
                if self._call(rel, self.fs.exists, self._path(rel)):
                    return False
                self._call(rel, self.fs.pipe_file, self._path(rel), data, size=len(data))
                time.sleep(0.5)  # best effort: whoever wrote last wins, and the other sees it is not theirs
                return self._call(rel, self.fs.cat_file, self._path(rel)) == data
            self.fs.invalidate_cache(self._path(rel))
            return True

    def put_file(self, local: Path, rel: str) -> None:
        with self._errors(rel, writing=True):
            callback, moved = self._progress()
            self._call(rel, self.fs.put_file, str(local), self._path(rel), callback=callback,
                       size=local.stat().st_size, moved=moved)
            self.fs.invalidate_cache(self._path(rel))

    def get_file(self, rel: str, local: Path) -> None:
        local.parent.mkdir(parents=True, exist_ok=True)
        with self._errors(rel):
            callback, moved = self._progress()
            self._call(rel, self.fs.get_file, self._path(rel), str(local), callback=callback, moved=moved)


_OPENED: dict[str, RemoteObjects] = {}


def open_objects(location: str | Path, option: str = "--store") -> Objects:
    """The objects of a store at ``location``: a folder, or a URL of any installed fsspec backend.
    A protocol fsspec does not know, or whose package is missing, is one line naming the fix."""
    proto = protocol_of(location)
    if proto is None:
        return LocalObjects(local_path(location))
    url = str(location).rstrip("/")
    if not str(location).split("://", 1)[1].strip("/"):
        raise StoreError(f"{option} {location}: name a bucket (and a prefix), e.g. {proto}://bucket/avi-orch")
    seconds = call_seconds()
    opened = f"{url} {seconds:g}"  # another deadline (a test's) is another filesystem
    if opened in _OPENED:
        return _OPENED[opened]
    try:
        import fsspec
        from fsspec.registry import known_implementations, registry
    except ImportError:
        raise StoreError(f"{option} {url}: a store URL needs fsspec; pip install 'avi-orch[s3]'") from None
    if proto not in known_implementations and proto not in registry:
        raise StoreError(f"{option} {url}: unknown protocol {proto!r}; give a folder, or a URL of an installed "
                         "fsspec backend such as s3://bucket/prefix")
    try:
        fs, base = fsspec.core.url_to_fs(url, **_deadlines(proto, seconds))
    except ImportError:
        package = {"s3": "s3fs", "s3a": "s3fs", "gs": "gcsfs", "gcs": "gcsfs", "az": "adlfs", "abfs": "adlfs"}.get(
            proto, "its fsspec package")
        extra = " (pip install 'avi-orch[s3]')" if package == "s3fs" else ""
        raise StoreError(f"{option} {url}: the {proto}:// backend needs {package}, which is not installed; "
                         f"pip install {package}{extra}") from None
    except Exception as exc:
        raise StoreError(f"{option} {url}: cannot open it ({type(exc).__name__}: {exc})") from None
    if proto in S3_PROTOCOLS and isinstance(getattr(fs, "retries", None), int):
        fs.retries = min(fs.retries, 2)  # s3fs's own retries (5) of each botocore call: 2 do for a hiccup
    objects = _OPENED[opened] = RemoteObjects(url, fs, base, seconds)
    return objects


S3_PROTOCOLS = ("s3", "s3a")


def _deadlines(proto: str, seconds: float) -> dict[str, Any]:
    """The backend's own timeouts: s3fs's botocore waits 60 s per read and retries, and s3fs retries
    that, so a dead endpoint held a call for many minutes; with these an abandoned call (see
    ``RemoteObjects``) ends soon after its deadline. What the user's fsspec config sets wins."""
    if proto not in S3_PROTOCOLS:
        return {}
    from fsspec.config import conf

    theirs = conf.get("s3", {}).get("config_kwargs") or {}
    return {"config_kwargs": {"connect_timeout": seconds, "read_timeout": seconds,
                              "retries": {"max_attempts": 2}} | theirs}


def default_catalog(url: str) -> Path:
    """Where a remote store's catalog lives by default: a folder per store URL in the user's cache."""
    cache = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    return cache / "avi-orch" / "catalogs" / hashlib.sha256(url.encode()).hexdigest()[:16]


# the lease, once here, is its own module; imported from here by older code
from avi_orch.store.lease import LEASE, LEASE_SECONDS, WRITER, CoordinatorLease, lease_for, process_space  # noqa: E402

__all__ = ["LEASE", "LEASE_SECONDS", "WRITER", "CoordinatorLease", "LocalObjects", "Objects", "RemoteObjects",
           "default_catalog", "is_remote", "lease_for", "local_path", "open_objects", "process_space", "protocol_of"]
