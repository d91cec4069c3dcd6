"""Gymnasium conventions for the registered envs: check_env, registration, TimeLimit and render_mode.

Real MuJoCo throughout, no mocks. In this process the ant is only ever built with render_mode=None
or never asked for a frame: a failed GLFW context can abort a later attempt in the same process, so
everything that asks the ant for a frame runs in a fresh subprocess with its own MUJOCO_GL.
(The gym envs agreeing with the batched steppers is tested in test_rooms.py and test_ant.py.)
"""

from __future__ import annotations

import ctypes.util
import json
import os
import subprocess
import sys
import warnings
from collections.abc import Callable

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import avi_orch.envs  # noqa: F401 - registers the envs
from avi_orch.envs import RoomsEnv, builtin_layout
from avi_orch.envs.ant import AntMazeEnv

ROOMS = "avi_orch/Rooms-v0"
ANTS = ["avi_orch/AntMaze-v0", "avi_orch/AntPush-v0", "avi_orch/AntFall-v0"]

# The check_env warnings we accept, each for a reason; any other warning fails the test.
ACCEPTED = [
    "is different from the unwrapped version",  # check_env on a gym.make result: the wrappers are intended
    "recommend using a symmetric and normalized space",  # actions in physical units (v, θ; torques ±30)
]
ANT_ACCEPTED = [*ACCEPTED, "minimum value is -infinity", "maximum value is infinity"]  # velocities: no bound


def unexpected_warnings(messages: list[str], accepted: list[str]) -> list[str]:
    return [m for m in messages if not any(a in m for a in accepted)]


def checked(env: gym.Env, skip_render_check: bool) -> list[str]:
    """check_env's warnings (it raises on a failure)."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env, skip_render_check=skip_render_check)
    return [str(w.message) for w in caught]


def run_python(code: str, gl: str | None) -> subprocess.CompletedProcess[str]:
    """``code`` in a fresh interpreter without a display, MUJOCO_GL=gl (None: unset)."""
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY", "MUJOCO_GL")}
    if gl is not None:
        env["MUJOCO_GL"] = gl
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120)
    assert out.returncode == 0, out.stderr
    return out


def test_check_env_passes_for_rooms_with_rendering():
    env = gym.make(ROOMS, render_mode="rgb_array")
    for target in (env, env.unwrapped):  # render checks included: this env and a fresh spec.make one
        assert unexpected_warnings(checked(target, skip_render_check=False), ACCEPTED) == []
    env.close()


@pytest.mark.parametrize("env_id", ANTS)
def test_check_env_passes_for_the_ants_without_opengl(env_id):
    # The render checks ask for an rgb_array frame, which needs OpenGL; they run under EGL below.
    env = gym.make(env_id)
    for target in (env, env.unwrapped):
        assert unexpected_warnings(checked(target, skip_render_check=True), ANT_ACCEPTED) == []
    env.close()
    env.close()  # closing twice is allowed


def test_gym_make_right_after_importing_the_envs_package():
    code = ("import gymnasium as gym; import avi_orch.envs; env = gym.make('avi_orch/AntMaze-v0'); "
            "obs, _ = env.reset(seed=0); obs, *_ = env.step(env.action_space.sample()); "
            "print(obs.shape, obs.dtype, env.spec.max_episode_steps)")
    assert run_python(code, gl=None).stdout.split() == ["(30,)", "float64", "501"]


@pytest.mark.parametrize("env_id", [ROOMS, *ANTS])
def test_time_limit_is_the_envs_own_limit(env_id):
    spec = gym.spec(env_id)
    assert spec.max_episode_steps == gym.make(env_id).unwrapped.horizon + 1
    # with the registered TimeLimit, and with the bare env's own rule (-1: no TimeLimit)
    for max_episode_steps in (None, -1):
        env = gym.make(env_id, max_episode_steps=max_episode_steps)
        env.reset(seed=0)
        still = np.zeros(env.action_space.shape)  # standing still: never a crash, never the goal
        steps = 0
        while True:
            _, _, terminated, truncated, _ = env.step(still)
            steps += 1
            assert not terminated
            if truncated:
                break
        assert steps == spec.max_episode_steps


def test_rooms_renders_an_rgb_frame():
    env = gym.make(ROOMS, render_mode="rgb_array")
    obs, _ = env.reset(seed=0)
    frame = env.render()
    k = RoomsEnv.RENDER_SCALE
    extent = builtin_layout("nine-rooms").extent
    # oriented as `avi-orch show` draws the map: axis 0 across, axis 1 up
    assert frame.shape == (extent[1] * k, extent[0] * k, 3) and frame.dtype == np.uint8

    def pixel(frame: np.ndarray, s) -> tuple[int, ...]:
        row, col = env.unwrapped.to_pixels(np.array([s]))
        assert (row[0], col[0]) == (extent[1] * k - 1 - int(s[1] * k), int(s[0] * k))
        return tuple(int(c) for c in frame[row[0], col[0]])

    assert pixel(frame, obs) == RoomsEnv.AGENT
    assert pixel(frame, [4.0, 4.0]) == RoomsEnv.FREE  # the middle of room (0, 0)
    assert pixel(frame, [9.0, 2.0]) == RoomsEnv.WALL
    door = pixel(frame, [9.0, 4.0])  # the door below room (0, 0) is a region: tinted
    assert door not in (RoomsEnv.FREE, RoomsEnv.WALL, RoomsEnv.AGENT)
    obs2, _, terminated, _, _ = env.step(np.array([1.0, np.pi / 2]))  # out of the door into room (0, 1)
    assert not terminated
    frame2 = env.render()
    assert pixel(frame2, obs2) == RoomsEnv.AGENT and pixel(frame2, obs) != RoomsEnv.AGENT
    assert not np.shares_memory(frame2, env.render())  # a fresh array each call: callers may keep frames


def test_rooms_render_draws_obstacles():
    env = RoomsEnv("nine-rooms-obstacle", render_mode="rgb_array")
    env.reset(seed=0)
    k = RoomsEnv.RENDER_SCALE
    assert tuple(int(c) for c in env.render()[int(14.0 * k), int(14.0 * k)]) == RoomsEnv.OBSTACLE


@pytest.mark.parametrize("make", [RoomsEnv, lambda render_mode: AntMazeEnv("AntMaze", render_mode=render_mode)],
                         ids=["rooms", "ant"])
def test_render_mode_none_warns_and_returns_none(make: Callable[..., gym.Env]):
    env = make(render_mode=None)
    env.reset(seed=0)
    with pytest.warns(UserWarning, match="without specifying any render mode"):
        assert env.render() is None
    with pytest.raises(ValueError, match="render_mode"):
        make(render_mode="human")


NO_GL = """
import json
import numpy as np
import gymnasium as gym
import avi_orch.envs
env = gym.make("avi_orch/AntMaze-v0", render_mode="rgb_array")  # construction, reset and step need no OpenGL
env.reset(seed=0)
env.step(np.zeros(8))
results = []
for _ in range(2):  # the second request must not retry the context (a retry can abort the process)
    try:
        results.append(["frame", list(env.render().shape)])
    except Exception as exc:
        results.append([type(exc).__name__, str(exc)])
env.step(np.zeros(8))  # stepping still works after the error
env.close()
print(json.dumps(results))
"""


@pytest.mark.parametrize("gl", [None, "disable"], ids=["MUJOCO_GL-unset", "MUJOCO_GL-disable"])
def test_ant_rendering_without_opengl_is_one_clear_error(gl: str | None):
    out = run_python(NO_GL, gl)
    first, second = json.loads(out.stdout.strip().splitlines()[-1])
    if first[0] == "frame":
        pytest.skip(f"an OpenGL context was made here with MUJOCO_GL={gl}")
    kind, message = first
    assert kind == "RuntimeError" and "OpenGL" in message and "MUJOCO_GL=egl" in message
    assert second == first
    assert "GLFWError" not in out.stderr  # the backend's complaints are folded into the one error


EGL = """
import json, warnings
import numpy as np
import gymnasium as gym
from gymnasium.utils.env_checker import check_env
import avi_orch.envs
env = gym.make("avi_orch/AntMaze-v0", render_mode="rgb_array")
env.reset(seed=0)
env.step(np.zeros(8))
try:
    frame = env.render()
except RuntimeError as exc:
    print(json.dumps({"error": str(exc)}))
    raise SystemExit
with warnings.catch_warnings(record=True) as caught:
    warnings.simplefilter("always")
    check_env(env)
    check_env(env.unwrapped)
env.close()
print(json.dumps({"shape": list(frame.shape), "dtype": str(frame.dtype), "std": float(frame.std()),
                  "warnings": [str(w.message) for w in caught]}))
"""


def test_ant_rendering_and_full_check_env_under_egl():
    if not ctypes.util.find_library("EGL"):
        pytest.skip("no libEGL on this machine")
    result = json.loads(run_python(EGL, "egl").stdout.strip().splitlines()[-1])
    if "error" in result:
        pytest.skip(f"EGL is installed but gives no context here: {result['error']}")
    assert result["shape"] == [480, 480, 3] and result["dtype"] == "uint8"
    assert result["std"] > 10  # an image, not a blank
    assert unexpected_warnings(result["warnings"], ANT_ACCEPTED) == []
