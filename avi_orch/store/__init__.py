"""The artifact store: content-addressed payloads (``payloads``) and their catalog (``catalog``).

Results tables built on the store are in ``avi_orch.tables``; ``avi_orch.open_store`` opens a
store with them.
"""

from avi_orch.store.catalog import PRUNED, Store
from avi_orch.store.payloads import Arrays, ArtifactRef, ChecksumError, StoreError, read_payload, write_payload

__all__ = ["PRUNED", "Arrays", "ArtifactRef", "ChecksumError", "Store", "StoreError", "read_payload",
           "write_payload"]
