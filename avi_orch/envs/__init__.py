"""Environments. Importing this package registers ``avi_orch/Rooms-v0`` and the ``avi_orch/Ant*-v0`` mazes."""

from gymnasium.envs.registration import register, registry

from avi_orch.envs.layouts import BUILTIN_LAYOUTS, Layout, builtin_layout
from avi_orch.envs.rooms import RoomsEnv, RoomsGeometry

if "avi_orch/Rooms-v0" not in registry:
    register(id="avi_orch/Rooms-v0", entry_point="avi_orch.envs.rooms:RoomsEnv")
for _maze in ("AntMaze", "AntPush", "AntFall"):
    if f"avi_orch/{_maze}-v0" not in registry:
        register(id=f"avi_orch/{_maze}-v0", entry_point="avi_orch.envs.ant:AntMazeEnv", kwargs={"maze": _maze})

__all__ = ["BUILTIN_LAYOUTS", "Layout", "RoomsEnv", "RoomsGeometry", "builtin_layout"]
