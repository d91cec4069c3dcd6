"""Videos of a run's hierarchical policy in its Gymnasium env (``avi-orch video``).

Frames come from the env's ``render()``. On the rooms each frame also shows the plan (orange, through
the centres of its regions) and the agent's trail; the ant's frames are MuJoCo's, which need an
OpenGL context (``MUJOCO_GL=egl`` headless). A ``.gif`` is written with Pillow, an ``.mp4`` by piping
the frames to ``ffmpeg``; either appears whole or not at all (a temporary file renamed into place).
"""

from __future__ import annotations

import itertools
import os
import shutil
import subprocess
from pathlib import Path
from typing import Any

import numpy as np

from avi_orch.api import HierarchicalPolicy

PLAN = (255, 140, 0)
TRAIL = (0, 170, 200)
FORMATS = (".gif", ".mp4")


class VideoError(RuntimeError):
    """A video that cannot be made here (no OpenGL for the ant, no ffmpeg for .mp4, a bad output name)."""


def episode_frames(policy: HierarchicalPolicy, episodes: int = 1, seed: int = 0) -> tuple[list[np.ndarray], int]:
    """The frames of ``episodes`` episodes (seeds ``seed``, ``seed + 1``, ...) and how many reached the goal."""
    env = policy.make_env(render_mode="rgb_array")
    base = env.unwrapped
    plan = np.array([base.regions.centres[base.regions.index(name)] for name in policy.path]) \
        if hasattr(base, "to_pixels") else None
    frames: list[np.ndarray] = []
    successes = 0
    try:
        for k in range(episodes):
            obs, _ = env.reset(seed=seed + k)
            policy.reset()
            trail = [np.asarray(obs[:2], dtype=float)]
            frames.append(_decorated(base, _render(env), plan, trail))
            done, reward = False, 0.0
            while not done:
                obs, reward, terminated, truncated, _ = env.step(policy(obs))
                done = terminated or truncated
                trail.append(np.asarray(obs[:2], dtype=float))
                frames.append(_decorated(base, _render(env), plan, trail))
            successes += reward > 0
    finally:
        env.close()
    return frames, successes


def _render(env: Any) -> np.ndarray:
    try:
        return env.render()
    except RuntimeError as exc:  # the ant without an OpenGL context: the env's own one-line reason
        raise VideoError(str(exc).splitlines()[0]) from None


def _decorated(base: Any, frame: np.ndarray, plan: np.ndarray | None, trail: list[np.ndarray]) -> np.ndarray:
    """The rooms' frame with the plan's path and the agent's trail drawn in (the ant's: as rendered)."""
    if plan is None:
        return frame
    frame = frame.copy()
    _polyline(frame, base, plan, PLAN, width=1)
    _polyline(frame, base, np.array(trail), TRAIL, width=0)
    return frame


def _polyline(frame: np.ndarray, base: Any, points: np.ndarray, colour: tuple[int, int, int], width: int) -> None:
    if len(points) < 2:
        return
    # sample each segment at quarter-pixel spacing, then paint those pixels (and ``width`` around them)
    step = 0.25 / base.RENDER_SCALE
    pieces = [a + np.linspace(0.0, 1.0, max(2, int(np.linalg.norm(b - a) / step)))[:, None] * (b - a)
              for a, b in itertools.pairwise(points)]
    rows, cols = base.to_pixels(np.concatenate(pieces))
    h, w = frame.shape[:2]
    for dr in range(-width, width + 1):
        for dc in range(-width, width + 1):
            r, c = rows + dr, cols + dc
            keep = (r >= 0) & (r < h) & (c >= 0) & (c < w)
            frame[r[keep], c[keep]] = colour


def check_output(path: str | Path) -> Path:
    path = Path(path)
    if path.suffix.lower() not in FORMATS:
        raise VideoError(f"-o {path}: write a {' or '.join(FORMATS)} file, e.g. -o run.gif")
    if path.is_dir():
        raise VideoError(f"-o {path}: is a folder; give a file name, e.g. -o {path / 'run.gif'}")
    if path.suffix.lower() == ".mp4" and shutil.which("ffmpeg") is None:
        raise VideoError(f"-o {path}: an .mp4 needs ffmpeg on PATH, which this machine lacks; write a .gif instead")
    return path


def write_video(frames: list[np.ndarray], path: str | Path, fps: float) -> Path:
    """Write ``frames`` (uint8 RGB, all one size) as a GIF or MP4, atomically."""
    path = check_output(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp{path.suffix}")
    try:
        if path.suffix.lower() == ".gif":
            from PIL import Image

            images = [Image.fromarray(f) for f in frames]
            images[0].save(tmp, format="GIF", save_all=True, append_images=images[1:],
                           duration=round(1000 / fps), loop=0)
        else:
            h, w = frames[0].shape[:2]
            cmd = ["ffmpeg", "-loglevel", "error", "-y", "-f", "rawvideo", "-pix_fmt", "rgb24", "-s", f"{w}x{h}",
                   "-r", str(fps), "-i", "-", "-vf", "pad=ceil(iw/2)*2:ceil(ih/2)*2", "-pix_fmt", "yuv420p",
                   "-f", "mp4", str(tmp)]
            done = subprocess.run(cmd, input=b"".join(f.tobytes() for f in frames), capture_output=True, check=False)
            if done.returncode:
                raise VideoError(f"-o {path}: ffmpeg failed ({done.stderr.decode(errors='replace').strip()[:200]})")
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return path
