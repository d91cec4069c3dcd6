"""The artifact store: content-addressed payloads (``payloads``) and their catalog (``catalog``).

Results tables built on the store are in ``avi_orch.tables``; ``avi_orch.open_store`` opens a
store with them. ``avi_orch.store.fsck`` checks a store and rebuilds its catalog from the payloads'
manifests.
"""

from avi_orch.store.catalog import PRUNED, Store
from avi_orch.store.payloads import (
    Arrays,
    ArtifactRef,
    ChecksumError,
    DiskFull,
    PayloadError,
    StoreError,
    StoreUnavailable,
    is_disk_full,
    read_payload,
    write_payload,
)

__all__ = ["PRUNED", "Arrays", "ArtifactRef", "ChecksumError", "DiskFull", "PayloadError", "Store", "StoreError",
           "StoreUnavailable", "is_disk_full", "read_payload", "write_payload"]
