"""avi-orch: hierarchical RL by Abstract Value Iteration, with a job orchestrator and an artifact store.

Importing the package registers its Gymnasium environments (``avi_orch/Rooms-v0``,
``avi_orch/AntMaze-v0``, ``AntPush-v0``, ``AntFall-v0``); the ant's MuJoCo model is built only
when an ant env is made. The API: ``Task.from_toml``/``from_dict``/``replace``, ``run`` (a ``Run``
with ``tables()``, ``status()`` and ``policy()``), ``load_run`` and ``open_store`` (see ``avi_orch.api``).
"""

__version__ = "0.2.0"

import avi_orch.envs  # noqa: F401  (registers the environments)
from avi_orch.api import HierarchicalPolicy, Run, load_run, run
from avi_orch.tables import ResultStore, open_store
from avi_orch.task import Task, TaskError

Store = ResultStore

__all__ = ["HierarchicalPolicy", "Run", "Store", "Task", "TaskError", "__version__", "load_run", "open_store", "run"]
