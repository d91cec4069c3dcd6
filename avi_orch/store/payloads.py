"""Payloads: the bytes of one artifact, written whole or not at all and checksum-verified on read.

A DataFrame is stored as Parquet, ``Arrays`` (plain numpy arrays) as npz read back with
``allow_pickle=False``, any other dict as a torch file loaded with ``weights_only=True``. Workers
call ``write_payload`` and return the ``ArtifactRef``; only the coordinator writes the catalog.
"""

from __future__ import annotations

import hashlib
import io
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
import torch

FORMATS = {"parquet": ".parquet", "torch": ".pt", "npz": ".npz"}


class Arrays(dict):
    """A payload of plain numpy arrays, stored as npz (read back with ``allow_pickle=False``)."""


class StoreError(RuntimeError):
    """The store is missing, damaged or used inconsistently."""


class ChecksumError(StoreError):
    """An artifact's bytes do not match its recorded checksum."""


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
    rel = object_path(kind, key, fmt)
    final = root / rel
    final.parent.mkdir(parents=True, exist_ok=True)
    tmp = root / "tmp" / f"{key}.{os.getpid()}.{time.monotonic_ns()}{FORMATS[fmt]}"  # pid: see clean_tmp
    tmp.parent.mkdir(parents=True, exist_ok=True)
    with open(tmp, "wb") as f:
        if fmt == "parquet":
            pq.write_table(pa.Table.from_pandas(payload, preserve_index=False), f)
        elif fmt == "npz":
            np.savez(f, **payload)
        else:
            torch.save(payload, f)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, final)
    return ArtifactRef(key, kind, fmt, rel, sha256_of(final), final.stat().st_size)


def read_payload(root: str | Path, ref: ArtifactRef) -> pd.DataFrame | dict[str, Any]:
    """Read and checksum-verify a payload. Torch files load with ``weights_only=True``."""
    path = Path(root) / ref.path
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise ChecksumError(f"artifact {ref.kind}/{ref.key} is missing at {ref.path}") from None
    if hashlib.sha256(data).hexdigest() != ref.sha256:
        raise ChecksumError(f"artifact {ref.kind}/{ref.key} fails its checksum ({ref.path})")
    if ref.format == "parquet":
        return pq.read_table(io.BytesIO(data)).to_pandas()
    if ref.format == "npz":
        with np.load(io.BytesIO(data), allow_pickle=False) as arrays:
            return Arrays(arrays)
    return torch.load(io.BytesIO(data), weights_only=True)


