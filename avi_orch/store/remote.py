"""A store's objects under any fsspec URL (``s3://bucket/prefix`` through s3fs, or whatever backend
is installed), every call with a deadline.

An object store has no atomic rename, so a payload is written once under its final,
content-addressed path, and the catalog entry, made by the coordinator after it verified the
object's size and SHA-256, is the commit: an object without a catalog entry is garbage and never read.
"""

from __future__ import annotations

import contextlib
import hashlib
import math
import os
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, TypeVar

from avi_orch.store.objects import Objects
from avi_orch.store.payloads import (
    NO_SPACE,
    DiskFull,
    StoreError,
    StoreUnavailable,
    is_disk_full,
)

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


def open_remote(location: str | Path, proto: str, option: str = "--store") -> RemoteObjects:
    """The objects of a store at the URL ``location`` (protocol ``proto``), through its fsspec backend,
    opened once per URL and deadline. A protocol fsspec does not know, or whose package is missing,
    is one line naming the fix."""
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
