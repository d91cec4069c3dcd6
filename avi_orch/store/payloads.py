"""Payloads: the bytes of one artifact, written whole or not at all and checksum-verified on read.

A DataFrame is stored as Parquet, ``Arrays`` (plain numpy arrays) as npz read back with
``allow_pickle=False``, any other dict as a torch file loaded with ``weights_only=True``. Workers
call ``write_payload`` and return the ``ArtifactRef``; only the coordinator writes the catalog.
"""

from __future__ import annotations

import errno
import hashlib
import io
import json
import os
import re
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

FORMATS = {"parquet": ".parquet", "torch": ".pt", "npz": ".npz"}


class Arrays(dict):
    """A payload of plain numpy arrays, stored as npz (read back with ``allow_pickle=False``)."""


class StoreError(RuntimeError):
    """The store is missing, damaged or used inconsistently."""


class StoreUnavailable(StoreError):
    """The store's backend failed or stopped answering (a network or object-store outage): a run that
    meets it has failed (exit 1) and resumes once the store is back, unlike bad input (exit 2)."""


class ChecksumError(StoreError):
    """An artifact's bytes do not match its recorded checksum."""


NO_SPACE = os.strerror(errno.ENOSPC)  # "No space left on device": what a job's error text says on a full disk
_FULL = (errno.ENOSPC, errno.EDQUOT)


class PayloadError(StoreError):
    """A payload the store would write but could not read back safely (a learner's state holding a
    numpy array, say): refused at write time."""


class DiskFull(StoreError):
    """A write failed because the store's filesystem is full (or over its quota); ``detail`` says which."""

    errno = errno.ENOSPC

    def __init__(self, detail: str, hint: str = "free space, then run the command again") -> None:
        super().__init__(f"the store's disk is full ({detail}); {hint}")
        self.detail = detail


def is_disk_full(exc: BaseException | None) -> bool:
    """Whether ``exc`` or an exception it was raised from is ENOSPC/EDQUOT (torch, for one, reports a
    failed write as a RuntimeError raised while handling the OSError)."""
    seen: set[int] = set()
    while exc is not None and id(exc) not in seen:
        seen.add(id(exc))
        if isinstance(exc, DiskFull) or (isinstance(exc, OSError) and exc.errno in _FULL):
            return True
        exc = exc.__cause__ or exc.__context__
    return False


@dataclass(frozen=True)
class ArtifactRef:
    """Where a payload lives and what it must hash to: all a worker needs to read it."""

    key: str
    kind: str
    format: str
    path: str  # relative to the store root
    sha256: str
    bytes: int


def sha256_of(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def object_path(kind: str, key: str, fmt: str) -> str:
    return f"objects/{kind}/{key[:2]}/{key}{FORMATS[fmt]}"


def write_payload(root: str | Path, kind: str, key: str, payload: pd.DataFrame | dict[str, Any]) -> ArtifactRef:
    """Write a payload atomically (temporary file, fsync, rename). Safe to call from workers.

    A DataFrame becomes Parquet, ``Arrays`` npz, any other dict a torch file.
    """
    root = Path(root)
    fmt = "parquet" if isinstance(payload, pd.DataFrame) else "npz" if isinstance(payload, Arrays) else "torch"
    if fmt == "torch":
        check_torch_payload(payload, kind)  # refused now, not on read (where it would pass for damage)
    rel = object_path(kind, key, fmt)
    final = root / rel
    tmp = root / "tmp" / f"{key}.{os.getpid()}.{time.monotonic_ns()}{FORMATS[fmt]}"  # pid: see clean_tmp
    try:
        final.parent.mkdir(parents=True, exist_ok=True)
        tmp.parent.mkdir(parents=True, exist_ok=True)
        with open(tmp, "wb") as f:
            if fmt == "parquet":
                pq.write_table(pa.Table.from_pandas(payload, preserve_index=False), f)
            elif fmt == "npz":
                np.savez(f, **payload)
            else:
                import torch  # imported here: a command that touches only tables never loads torch

                torch.save(payload, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, final)
    except BaseException as exc:
        tmp.unlink(missing_ok=True)  # never leave a half-written file, least of all on a full disk
        if is_disk_full(exc):  # the text names ENOSPC, so a job's error says why it failed
            raise DiskFull(f"writing {rel}: {NO_SPACE}") from None
        raise
    return ArtifactRef(key, kind, fmt, rel, sha256_of(final), final.stat().st_size)


_SAFE_LEAVES = (str, bytes, int, float, complex, bool, type(None))


def check_torch_payload(payload: Any, kind: str, where: str = "") -> None:
    """``PayloadError`` unless ``torch.load(weights_only=True)`` can read ``payload`` back: tensors,
    plain Python values and dict/list/tuple/set of them. A numpy array or scalar in a learner's state
    is the usual slip; it is named with its place in the state."""
    import torch

    if isinstance(payload, (torch.Tensor, torch.Size, torch.dtype, torch.device, *_SAFE_LEAVES)):
        return
    if isinstance(payload, dict):
        for key, value in payload.items():
            if not isinstance(key, (str, int)):
                raise PayloadError(f"{kind} payload{where}: key {key!r} is a {type(key).__name__}; use str or int keys")
            check_torch_payload(value, kind, f"{where}[{key!r}]")
        return
    if isinstance(payload, (list, tuple, set, frozenset)):
        for i, value in enumerate(payload):
            check_torch_payload(value, kind, f"{where}[{i}]")
        return
    kind_of = f"{type(payload).__module__}.{type(payload).__qualname__}"
    fix = "torch.from_numpy(x) (or .item() for a scalar)" if type(payload).__module__ == "numpy" else \
        "a tensor or a plain Python value"
    raise PayloadError(f"{kind} payload{where}: a {kind_of}, which torch.load(weights_only=True) refuses to read; "
                       f"store it as {fix}")


def write_file(root: str | Path, target: Path, data: bytes) -> None:
    """Write a small file of the store (a manifest) whole or not at all: a temporary file in ``tmp/``
    (same filesystem, named for ``clean_tmp``), fsync, rename."""
    tmp = Path(root) / "tmp" / f"manifest.{os.getpid()}.{time.monotonic_ns()}.tmp"
    try:
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, target)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def write_json(root: str | Path, target: Path, obj: Any) -> None:
    write_file(root, target, (json.dumps(obj, sort_keys=True, indent=1) + "\n").encode())


CHECKED = b"avi-orch-checked sha256:"  # a within-job checkpoint's first line: this, its body's SHA-256, "\n"
_CHECKED_HEAD = len(CHECKED) + 64 + 1


def write_checked(path: Path, write: Any) -> None:
    """Write a within-job checkpoint whole or not at all, its body's SHA-256 on its first line, so a
    flipped bit is found on read (``read_checked``). ``write(f)`` writes the body to a binary file."""
    buffer = io.BytesIO()
    write(buffer)
    body = buffer.getbuffer()
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(f".{os.getpid()}.tmp")  # named for clean_tmp: <stem>.<pid>.tmp
    try:
        with open(tmp, "wb") as f:
            f.write(CHECKED + hashlib.sha256(body).hexdigest().encode() + b"\n")
            f.write(body)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException as exc:
        tmp.unlink(missing_ok=True)
        if is_disk_full(exc):
            raise DiskFull(f"writing the checkpoint {path.name}: {NO_SPACE}") from None
        raise


def checked_body(data: bytes) -> memoryview | None:
    """A checkpoint's body if its checksum line matches it, else None (damaged, cut short, or not one)."""
    head = data[:_CHECKED_HEAD]
    if len(head) < _CHECKED_HEAD or not head.startswith(CHECKED) or not head.endswith(b"\n"):
        return None
    body = memoryview(data)[_CHECKED_HEAD:]
    return body if hashlib.sha256(body).hexdigest().encode() == head[len(CHECKED):-1] else None


def read_checked(path: Path) -> memoryview | None:
    """The verified body of the checkpoint at ``path``; None when it is missing, a link, or fails its
    checksum (a damaged one is removed: it only costs the work since its job started)."""
    if not path.is_file() or path.is_symlink():
        return None
    body = checked_body(path.read_bytes())
    if body is None:
        path.unlink(missing_ok=True)
    return body


KEY = re.compile(r"[0-9a-f]{32}")
KIND = re.compile(r"[a-z][a-z_]{0,31}")


def manifest_path(kind: str, key: str) -> str:
    """The sidecar beside a payload (``objects/<kind>/<k[:2]>/<k>.json``): its catalog row, so the
    catalog can be rebuilt from the objects (``avi-orch fsck --rebuild``)."""
    if not (KEY.fullmatch(key) and KIND.fullmatch(kind)):
        raise StoreError(f"artifact {key[:40]!r} of kind {kind[:40]!r} has a damaged catalog row; "
                         "run 'avi-orch fsck' to check the store")
    return f"objects/{kind}/{key[:2]}/{key}.json"


def payload_path(root: str | Path, ref: ArtifactRef) -> Path:
    """Where ``ref``'s payload lies: always ``objects/<kind>/<k[:2]>/<k><ext>`` under the store. A catalog
    row that says otherwise (``../file``, an absolute path) is damage, never a path to follow."""
    if not (KEY.fullmatch(ref.key) and KIND.fullmatch(ref.kind) and ref.format in FORMATS
            and ref.path == object_path(ref.kind, ref.key, ref.format)):
        raise StoreError(f"the catalog row of artifact {ref.key[:40]!r} is damaged (path {ref.path[:80]!r}); "
                         "run 'avi-orch fsck' to check the store")
    return Path(root) / ref.path


def first_link(root: Path, path: Path) -> Path | None:
    """The link that ``path`` (under ``root``) is or lies behind, nearest ``root``; None if there is none."""
    try:
        rel = path.relative_to(root)
    except ValueError:
        return path
    here = root
    for part in rel.parts:
        here = here / part
        if here.is_symlink():
            return here
    return None


def through_link(root: Path, path: Path) -> bool:
    """Whether ``path`` (under ``root``) is a link or lies behind one."""
    return first_link(root, path) is not None


def read_payload(root: str | Path, ref: ArtifactRef) -> pd.DataFrame | dict[str, Any]:
    """Read and checksum-verify a payload. Torch files load with ``weights_only=True``; a payload behind
    a symbolic link is never followed."""
    path = payload_path(root, ref)
    if through_link(Path(root), path):
        raise ChecksumError(f"artifact {ref.kind}/{ref.key} ({ref.path}) lies behind a symbolic link, which the "
                            "store does not follow")
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise ChecksumError(f"artifact {ref.kind}/{ref.key} is missing at {ref.path}") from None
    if hashlib.sha256(data).hexdigest() != ref.sha256:
        raise ChecksumError(f"artifact {ref.kind}/{ref.key} fails its checksum ({ref.path})")
    try:
        return _decode(data, ref)
    except Exception as exc:  # bytes that match the checksum but do not load: a payload never written by us
        raise ChecksumError(f"artifact {ref.kind}/{ref.key} ({ref.path}) cannot be loaded safely "
                            f"({type(exc).__name__}); it is not an avi-orch payload") from None


def _decode(data: bytes, ref: ArtifactRef) -> pd.DataFrame | dict[str, Any]:
    if ref.format == "parquet":
        # payloads are small: Arrow's thread pool buys nothing, and its teardown at exit can abort the
        # process after all was written (apache/arrow#34314)
        return pq.read_table(io.BytesIO(data), use_threads=False).to_pandas(use_threads=False)
    if ref.format == "npz":
        with np.load(io.BytesIO(data), allow_pickle=False) as arrays:
            return Arrays(arrays)
    import torch

    return torch.load(io.BytesIO(data), weights_only=True)


