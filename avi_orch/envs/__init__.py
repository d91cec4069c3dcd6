"""Environments. Importing this package registers ``avi_orch/Rooms-v0`` and the ``avi_orch/Ant*-v0`` mazes."""

from gymnasium.envs.registration import register, registry

from avi_orch.envs.layouts import BUILTIN_LAYOUTS, Layout, builtin_layout
from avi_orch.envs.rooms import DEFAULT_HORIZON, RoomsEnv, RoomsGeometry

# Each TimeLimit equals the env's own limit (horizon + 1 steps, the reference's counter rule), so
# the wrapper never cuts an episode the env would continue. A larger ``horizon`` passed to
# ``gym.make`` needs ``max_episode_steps=horizon + 1`` as well.
ANT_HORIZON = 500  # MazeSpec.horizon, kept literal here so that registering does not import MuJoCo

if "avi_orch/Rooms-v0" not in registry:
    register(id="avi_orch/Rooms-v0", entry_point="avi_orch.envs.rooms:RoomsEnv",
             max_episode_steps=DEFAULT_HORIZON + 1)
for _maze in ("AntMaze", "AntPush", "AntFall"):
    if f"avi_orch/{_maze}-v0" not in registry:
        register(id=f"avi_orch/{_maze}-v0", entry_point="avi_orch.envs.ant:AntMazeEnv", kwargs={"maze": _maze},
                 max_episode_steps=ANT_HORIZON + 1)

__all__ = ["BUILTIN_LAYOUTS", "DEFAULT_HORIZON", "Layout", "RoomsEnv", "RoomsGeometry", "builtin_layout"]
