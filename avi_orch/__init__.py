"""avi-orch: hierarchical RL by Abstract Value Iteration, with a job orchestrator and an artifact store."""

__version__ = "0.1.0"

from avi_orch.store import Store, open_store

__all__ = ["Store", "__version__", "open_store"]
