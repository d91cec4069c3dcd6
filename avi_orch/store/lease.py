"""``CoordinatorLease`` keeps a second coordinator (another machine, with its own local catalog) from
writing the same store: a ``coordinator.lock`` object created exclusively, renewed while held."""

from __future__ import annotations

import contextlib
import json
import logging
import os
import socket
import threading
import time
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any

from avi_orch.store.payloads import StoreError

if TYPE_CHECKING:
    from avi_orch.store.objects import Objects

log = logging.getLogger("avi_orch")

LEASE = "coordinator.lock"  # present while a coordinator writes the store
WRITER = "catalog.json"  # which catalog last wrote the store (its id, host and folder)
LEASE_SECONDS = 120.0  # a lease not renewed for this long is stale (the holder's clock against ours)


def process_space() -> str:
    """Where a pid means one process: this kernel boot and pid namespace (hostnames repeat across
    containers and machines, so they do not tell whether a holder's pid can be checked here)."""
    try:
        boot = Path("/proc/sys/kernel/random/boot_id").read_text().strip()
        return f"{boot}:{os.stat('/proc/self/ns/pid').st_ino}"
    except OSError:
        return socket.gethostname()


def pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


class CoordinatorLease:
    """One coordinator process at a time writes a store that has its catalog elsewhere (a remote store).

    ``coordinator.lock`` holds the holder's host, pid, catalog folder, a token and the time it was last
    renewed. It is created with an exclusive create (a conditional PUT on S3), renewed every
    ``ttl / 4`` seconds by a daemon thread, and deleted on release. A held lease is refused at once
    with one line, unless it is stale: its process is gone (same host) or it was not renewed for
    ``ttl`` seconds (a machine that died). Re-entrant within a process (the runs of a sweep).

    ``catalog.json`` names the catalog that last wrote the store. A coordinator whose own catalog is
    another one is refused until it rebuilds its catalog from the store (``fsck --rebuild``), since
    the store may hold runs and artifacts its catalog has never seen.
    """

    def __init__(self, objects: Objects, catalog_dir: Path, catalog_id: str, ttl: float = LEASE_SECONDS) -> None:
        self.objects, self.catalog_dir, self.catalog_id, self.ttl = objects, catalog_dir, catalog_id, ttl
        self.token = uuid.uuid4().hex
        self.depth = 0
        self.lost = ""  # why the lease was lost while held ('' while it is ours)
        self._lock = threading.Lock()  # acquire and release only: never taken by the renewal thread
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._renewed = 0.0  # time.monotonic() of the last renewal that reached the store

    def _record(self) -> dict[str, Any]:
        return {"host": socket.gethostname(), "space": process_space(), "pid": os.getpid(),
                "catalog": str(self.catalog_dir),
                "catalog_id": self.catalog_id, "token": self.token, "renewed": time.time()}

    def holder(self) -> dict[str, Any] | None:
        try:
            return json.loads(self.objects.read(LEASE))
        except FileNotFoundError:
            return None
        except ValueError:  # a lock cut short: treat it as stale
            return {}

    def _stale(self, held: dict[str, Any]) -> bool:
        if not held or not isinstance(held.get("renewed"), (int, float)):
            return True
        if held.get("space") == process_space() and isinstance(held.get("pid"), int) and not pid_alive(held["pid"]):
            return True  # its process is gone: no need to wait for the lease to age
        return time.time() - held["renewed"] > self.ttl

    def acquire(self, adopt: bool = False) -> None:
        """Take the lease (``adopt``: this catalog becomes the store's, as after a rebuild)."""
        with self._lock:
            if self.depth:
                self.depth += 1
                return
            data = json.dumps(self._record()).encode()
            if not self.objects.create(LEASE, data):
                held = self.holder()
                if held is not None and not self._stale(held):
                    age = time.time() - float(held.get("renewed", 0))
                    raise StoreError(
                        f"the store {self.objects.url} is in use by another coordinator (host {held.get('host')}, "
                        f"pid {held.get('pid')}, catalog {held.get('catalog')}, renewed {age:.0f} s ago); wait for "
                        f"it to finish, or, if that machine is gone, try again once its lease is {self.ttl:.0f} s "
                        "old")
                self.objects.remove(LEASE)  # stale: its holder is gone
                if not self.objects.create(LEASE, data):
                    raise StoreError(f"the store {self.objects.url} was just taken by another coordinator; "
                                     "wait for it to finish")
            self.objects.forget()
            try:
                self._check_writer(adopt)
            except BaseException:
                self.objects.remove(LEASE)
                raise
            self.depth = 1
            self.lost = ""
            self._renewed = time.monotonic()
            self._stop.clear()
            self._thread = threading.Thread(target=self._renew, daemon=True, name="avi-orch-lease")
            self._thread.start()

    def _check_writer(self, adopt: bool) -> None:
        try:
            writer = json.loads(self.objects.read(WRITER))
        except (FileNotFoundError, ValueError):
            writer = None
        if writer is not None and writer.get("catalog_id") != self.catalog_id and not adopt:
            raise StoreError(
                f"the store {self.objects.url} was last written through another catalog (host {writer.get('host')}, "
                f"{writer.get('catalog')}); this catalog ({self.catalog_dir}) may miss what it wrote: run "
                f"'avi-orch fsck --store {self.objects.url} --rebuild' here first")
        if writer is None or writer.get("catalog_id") != self.catalog_id:
            self.objects.write_json(WRITER, {"catalog_id": self.catalog_id, "host": socket.gethostname(),
                                             "catalog": str(self.catalog_dir), "since": time.time()})

    def _renew(self) -> None:
        """The renewal thread. It shares no lock with the store calls of other threads, and its own calls
        have the store's deadline: a store that stops answering costs one warning per renewal, and once
        the lease has gone unrenewed for ``ttl`` another coordinator may take it, so this one stops."""
        while not self._stop.wait(self.ttl / 4):
            try:
                held = self.holder()
                if not held or held.get("token") != self.token:  # not renewed in time, and taken over
                    self.lost = (f"this coordinator lost its lease on {self.objects.url} to host "
                                 f"{(held or {}).get('host')} pid {(held or {}).get('pid')} (not renewed for "
                                 f"{self.ttl:.0f} s: a network outage?); it stops writing the store")
                    return
                self.objects.write(LEASE, json.dumps(self._record()).encode())
                self._renewed = time.monotonic()
            except StoreError as exc:  # a network hiccup: try again at the next renewal
                logging.getLogger("avi_orch").warning("renewing the lease on %s: %s", self.objects.url, exc)
                if time.monotonic() - self._renewed > self.ttl:
                    self.lost = (f"this coordinator could not renew its lease on {self.objects.url} for "
                                 f"{self.ttl:.0f} s (the store did not answer), so another may hold it now; it "
                                 "stops writing the store")
                    return

    def release(self) -> None:
        with self._lock:
            if self.depth == 0:
                return
            self.depth -= 1
            if self.depth:
                return
            self._stop.set()
            if self._thread is not None:
                self._thread.join(timeout=5)
            with contextlib.suppress(StoreError):
                held = self.holder()
                if held and held.get("token") == self.token:
                    self.objects.remove(LEASE)

    @contextlib.contextmanager
    def held(self, adopt: bool = False) -> Iterator[None]:
        self.acquire(adopt)
        try:
            yield
        finally:
            self.release()


_LEASES: dict[str, CoordinatorLease] = {}
_LEASES_LOCK = threading.Lock()


def lease_for(objects: Objects, catalog_dir: Path, catalog_id: str) -> CoordinatorLease:
    """The process's one lease on a store (the runs of a sweep share it)."""
    with _LEASES_LOCK:
        key = f"{objects.url}\n{catalog_id}"
        if key not in _LEASES:
            _LEASES[key] = CoordinatorLease(objects, catalog_dir, catalog_id)
        return _LEASES[key]
