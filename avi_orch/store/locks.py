"""Advisory file locks (``flock``) that keep coordinators and cleaners of one store apart.

Every running run holds the store lock ``S/lock`` shared and its own ``runs/<run>/lock``
exclusively; ``gc`` and ``fsck --rebuild`` take the store lock exclusively, so they never race with
a run. The locks die with their process, so a killed run leaves nothing to clean up.
"""

from __future__ import annotations

import fcntl
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import IO

from avi_orch.store.payloads import NO_SPACE, DiskFull, StoreError, is_disk_full


@contextmanager
def file_lock(path: Path, exclusive: bool, busy: str) -> Iterator[IO[str]]:
    """Hold ``path`` locked (shared or exclusive) or raise ``StoreError(busy)`` at once."""
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        f = open(path, "a+")
    except OSError as exc:
        if is_disk_full(exc):
            raise DiskFull(f"creating {path}: {NO_SPACE}") from None
        raise StoreError(f"cannot lock {path} ({exc.strerror}); check that the store is a writable folder") from None
    with f:
        try:
            fcntl.flock(f, (fcntl.LOCK_EX if exclusive else fcntl.LOCK_SH) | fcntl.LOCK_NB)
        except BlockingIOError:
            raise StoreError(busy) from None
        try:
            yield f
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


def store_lock(root: Path, what: str) -> Iterator[IO[str]]:
    """The store to ourselves (``what``: the command, for the message); refused while a run runs."""
    return file_lock(root / "lock", True, f"a run is running in {root}; '{what}' could change what it is about "
                     "to use, so wait for it to finish (or stop it) and run it again")


def locked(path: Path) -> bool:
    """Whether some process holds ``path`` locked (a run's lock: the run is alive)."""
    if not path.exists():
        return False
    try:
        with file_lock(path, True, ""):
            return False
    except StoreError:
        return True
