"""avi-orch: hierarchical RL by Abstract Value Iteration, with a job orchestrator and an artifact store.

Importing the package registers its Gymnasium environments (``avi_orch/Rooms-v0``,
``avi_orch/AntMaze-v0``, ``AntPush-v0``, ``AntFall-v0``); the ant's MuJoCo model is built only
when an ant env is made.
"""

__version__ = "0.2.0"

import avi_orch.envs  # noqa: F401  (registers the environments)
from avi_orch.tables import ResultStore, open_store

Store = ResultStore

__all__ = ["Store", "__version__", "open_store"]
