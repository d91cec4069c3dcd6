"""MuJoCo ant mazes (facts §6): AntMaze, AntPush and AntFall on the current ``mujoco`` bindings.

The HIRO ant is Gymnasium's ``ant.xml`` with the settings of facts §6.1a
changed through ``mujoco.MjSpec``: timestep 0.02 s, the reference's contact
softness, motors with ctrlrange ±30 and gear 1, a plain floor and no camera.
Mazes are data: a structure grid (1 wall, 0 free, r robot, M movable block,
-1 chasm) scaled by 8, walls 4 high; AntFall stands on platforms 4 high.

``AntBatch`` holds B copies of a maze's physics as one (B, nstate) array and
steps them together with ``mujoco.rollout`` (one C call per control step);
the gym env ``AntMazeEnv`` steps the same physics one copy at a time. Both
start every control step from a zero solver warm start, so a state array is
the whole simulator state: batched and single-env trajectories agree exactly,
and a checkpointed state resumes bit-identically.
"""

from __future__ import annotations

import os
import warnings
from dataclasses import dataclass
from functools import lru_cache
from typing import Any, ClassVar

import gymnasium as gym
import mujoco
import mujoco.rollout
import numpy as np

SCALING = 8.0
WALL_HEIGHT = 4.0
TIMESTEP = 0.02
FRAME_SKIP = 5  # control period 0.1 s
CLOCK = 0.001  # the observation's last entry is CLOCK·t, t the steps since the episode began


@dataclass(frozen=True)
class MazeSpec:
    name: str
    structure: tuple[tuple[Any, ...], ...]
    block: str = ""  # "" | "push" (slides x, y) | "fall" (slides y, falls z)
    elevated: bool = False
    horizon: int = 500


R, M, C = "r", "M", -1
MAZES = {
    "AntMaze": MazeSpec("AntMaze", ((1, 1, 1, 1, 1), (1, R, 0, 0, 1), (1, 1, 1, 0, 1), (1, 0, 0, 0, 1),
                                    (1, 1, 1, 1, 1))),
    "AntPush": MazeSpec("AntPush", ((1, 1, 1, 1, 1), (1, 0, R, 1, 1), (1, 0, M, 0, 1), (1, 1, 0, 1, 1),
                                    (1, 1, 1, 1, 1)), block="push"),
    "AntFall": MazeSpec("AntFall", ((1, 1, 1, 1), (1, R, 0, 1), (1, 0, M, 1), (1, C, C, 1), (1, 0, 0, 1),
                                    (1, 1, 1, 1)), block="fall", elevated=True),
}


def cell_centres(maze: MazeSpec) -> dict[tuple[int, int], tuple[float, float]]:
    """World (x, y) of each cell: row → y, column → x, the robot cell at the origin (facts §6.1)."""
    (ri, rj), = [(i, j) for i, row in enumerate(maze.structure) for j, v in enumerate(row) if v == R]
    return {(i, j): (SCALING * (j - rj), SCALING * (i - ri)) for i, row in enumerate(maze.structure)
            for j, _ in enumerate(row)}


def ant_xml_path() -> str:
    return os.path.join(os.path.dirname(gym.__file__), "envs", "mujoco", "assets", "ant.xml")


def build_spec(maze: MazeSpec, push_block_size: float = 1.0) -> mujoco.MjSpec:
    """The maze's model. ``push_block_size``: AntPush's block side as a fraction of its cell (the
    reference's 1 leaves it flush with the walls at three corners, which hold it; see
    ``bench/block_force.py``)."""
    spec = mujoco.MjSpec.from_file(ant_xml_path())
    spec.option.timestep = TIMESTEP
    # The reference sets these in the default class, so they hold for the ant's geoms and the floor too;
    # an MjSpec default changed after parsing reaches only the geoms added below, so set both.
    solref, solimp = [0.02, 1.0], [0.995, 0.995, 0.01, 0.5, 2.0] if maze.block else [0.8, 0.8, 0.01, 0.5, 2.0]
    spec.default.geom.solref, spec.default.geom.solimp = solref, solimp
    for geom in spec.geoms:
        geom.solref, geom.solimp = solref, solimp
    for act in spec.actuators:
        act.gear[0] = 1.0
        act.ctrlrange = [-30.0, 30.0]
    for cam in list(spec.cameras):
        spec.delete(cam)
    floor = next(g for g in spec.geoms if g.name == "floor")
    floor.material = ""
    base = WALL_HEIGHT if maze.elevated else 0.0
    torso = next(b for b in spec.bodies if b.name == "torso")
    torso.pos = [0.0, 0.0, 0.75 + base]
    half = SCALING / 2
    world = spec.worldbody
    for (i, j), (x, y) in cell_centres(maze).items():
        v = maze.structure[i][j]
        if maze.elevated and v != C:
            world.add_geom(name=f"platform_{i}_{j}", type=mujoco.mjtGeom.mjGEOM_BOX, size=[half, half, base / 2],
                           pos=[x, y, base / 2], conaffinity=1, rgba=[0.6, 0.6, 0.6, 1])
        if v == 1:
            world.add_geom(name=f"wall_{i}_{j}", type=mujoco.mjtGeom.mjGEOM_BOX,
                           size=[half, half, WALL_HEIGHT / 2], pos=[x, y, base + WALL_HEIGHT / 2], conaffinity=1,
                           rgba=[0.4, 0.4, 0.4, 1])
        if v == M:
            shrink = 0.99 if maze.block == "fall" else push_block_size
            body = world.add_body(name="block", pos=[x, y, base + WALL_HEIGHT / 2])
            axes = [(1, 0, 0), (0, 1, 0)] if maze.block == "push" else [(0, 1, 0), (0, 0, 1)]
            ranges = [None, None] if maze.block == "push" else [(-SCALING, SCALING), (-WALL_HEIGHT, 0.0)]
            for k, (axis, rng) in enumerate(zip(axes, ranges, strict=True)):
                # the reference's limit margin: a block pushed to its limit stays clear of the far
                # platform's contact margin, and falls, instead of hanging on it by friction
                joint = body.add_joint(name=f"block_slide_{k}", type=mujoco.mjtJoint.mjJNT_SLIDE, axis=list(axis),
                                       damping=0.0, armature=0.0, margin=0.01)
                joint.limited = mujoco.mjtLimited.mjLIMITED_TRUE if rng else mujoco.mjtLimited.mjLIMITED_FALSE
                if rng:
                    joint.range = list(rng)
            body.add_geom(name="block_geom", type=mujoco.mjtGeom.mjGEOM_BOX,
                          size=[half * shrink, half * shrink, WALL_HEIGHT / 2],
                          mass=0.0002 if maze.block == "push" else 0.001, conaffinity=1, rgba=[0.9, 0.5, 0.1, 1])
    return spec


PUSH_PENALTY_DISPLACEMENT = 0.01  # facts §3: AntPush's penalty is on past this y-displacement of the block


def push_penalty_threshold(push_block_size: float = 1.0) -> float:
    """The block's y-displacement past which AntPush's penalty is on: the reference's 0.01 past the
    walls. The reference's block is flush with them, so that is 0.01; a smaller block rattles in its
    clearance, 4·(1 − size) each way (at 0.99 it went from −0.037 to 0.037 under random actions from
    the gap's starts), and with 0.01 there the penalty was on in a third of those steps, for no push
    at all (bench/push_penalty.py)."""
    return PUSH_PENALTY_DISPLACEMENT + SCALING / 2 * (1.0 - push_block_size)


@lru_cache(maxsize=4)
def maze_model(maze: str, push_block_size: float = 1.0) -> mujoco.MjModel:
    if maze not in MAZES:
        raise ValueError(f"maze: unknown maze {maze!r}; choose one of {sorted(MAZES)}")
    if not 0.9 <= push_block_size <= 1.0:
        raise ValueError(f"push_block_size: {push_block_size!r} is outside [0.9, 1]")
    return build_spec(MAZES[maze], push_block_size).compile()


def pushed_block(model: mujoco.MjModel, newtons: float, seconds: float) -> float:
    """AntPush's block displacement along x after a constant push east of ``seconds``, the ant parked
    in the bottom-left cell (what holds the block: ``bench/block_force.py``)."""
    data = mujoco.MjData(model)
    data.qpos[0:2] = [-SCALING, 0.0]
    data.xfrc_applied[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "block"), 0] = newtons
    for _ in range(round(seconds / model.opt.timestep)):
        mujoco.mj_step(model, data)
    return float(data.qpos[15])


STATE = mujoco.mjtState.mjSTATE_FULLPHYSICS  # [time, qpos, qvel]: everything that evolves


def observation_dim(maze: str) -> int:
    n = 2 if MAZES[maze].block else 0
    return 15 + n + 14 + n + 1


class AntBatch:
    """B copies of one maze's physics as a (B, nstate) array, stepped together (facts §6.1).

    Rows of a state array are [time, qpos, qvel]; ``step`` runs the 5 physics
    substeps of one control period for all rows in one ``mujoco.rollout`` call.
    """

    def __init__(self, maze: str, push_block_size: float = 1.0) -> None:
        self.maze = maze
        self.model = maze_model(maze, push_block_size)
        self.data = mujoco.MjData(self.model)
        self.n_block = 2 if MAZES[maze].block else 0
        self.nq, self.nv = self.model.nq, self.model.nv
        self.nstate = mujoco.mj_stateSize(self.model, STATE)
        self.obs_dim = observation_dim(maze)
        self.init_qpos = self.data.qpos.copy()

    def reset(self, starts: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """States for start samples: [x, y(, block_1, block_2)] or full observations (facts §6.1).

        The ant's joints get the reference's reset noise first: qpos ± U(0.1), qvel 0.1·N(0, 1),
        block joints at rest; a full observation then overwrites qpos and qvel, a short
        sample only the torso xy (and the block displacements).
        """
        starts = np.atleast_2d(np.asarray(starts, dtype=float))
        b, n = len(starts), self.n_block
        state = np.zeros((b, self.nstate))
        qpos, qvel = state[:, 1:1 + self.nq], state[:, 1 + self.nq:]
        qpos[:] = self.init_qpos
        qpos[:, :15] += rng.uniform(-0.1, 0.1, size=(b, 15))
        qvel[:, :14] = 0.1 * rng.standard_normal((b, 14))
        if starts.shape[1] >= 29 + 2 * n:  # a full observation (a state collected in D)
            qpos[:, :15 + n] = starts[:, :15 + n]
            qvel[:, :14 + n] = starts[:, 15 + n:29 + 2 * n]
        elif starts.shape[1] >= 2:
            qpos[:, :2] = starts[:, :2]
            if n and starts.shape[1] >= 4:
                qpos[:, 15:17] = starts[:, 2:4]
        return state

    def step(self, state: np.ndarray, actions: np.ndarray) -> np.ndarray:
        control = np.repeat(np.clip(actions, -30.0, 30.0)[:, None, :], FRAME_SKIP, axis=1)
        out, _ = mujoco.rollout.rollout(self.model, self.data, state, control, persistent_pool=False)
        return out[:, -1]

    def obs(self, state: np.ndarray, t: np.ndarray | int) -> np.ndarray:
        n, q0, v0 = self.n_block, 1, 1 + self.nq
        t = np.broadcast_to(np.asarray(t, dtype=float), (len(state),))
        return np.concatenate([state[:, q0:q0 + 15 + n], state[:, v0:v0 + 14 + n], CLOCK * t[:, None]], axis=1)

    @staticmethod
    def xy(state: np.ndarray) -> np.ndarray:
        return state[:, 1:3]


# Process-wide: once an OpenGL context has failed, a second mujoco.Renderer attempt can abort the
# whole process (GLFW without a display: libc++abi "recursive initialization"), so never retry.
_GL_FAILURE: str | None = None


def _no_gl_error(detail: str) -> RuntimeError:
    gl = os.environ.get("MUJOCO_GL")
    setting = f"MUJOCO_GL={gl!r}" if gl else "MUJOCO_GL unset"
    return RuntimeError(f"render_mode='rgb_array' needs an OpenGL context and none could be made ({setting}: "
                        f"{detail}). Set MUJOCO_GL=egl (headless) before importing mujoco, or use "
                        "render_mode=None: stepping needs no OpenGL")


class AntMazeEnv(gym.Env):
    """The ant in a maze: observation qpos[:15(+2)] + qvel[:14(+2)] + [0.001 t] (30 or 34 dims).

    Reward 1 (the paper's, not the code's 100) on entering the goal rectangle
    over the torso xy; the episode ends there or after ``horizon + 1`` steps
    (the registered ``max_episode_steps`` is the default ``horizon + 1``).

    ``render_mode="rgb_array"`` renders with ``mujoco.Renderer``, which needs an
    OpenGL context (``MUJOCO_GL=egl`` headless); without one, ``render()`` raises
    a RuntimeError and construction, reset and step are unaffected.
    """

    metadata: ClassVar[dict[str, Any]] = {"render_modes": ["rgb_array"],
                                          "render_fps": round(1.0 / (TIMESTEP * FRAME_SKIP))}  # 10
    RENDER_SIZE: ClassVar[int] = 480

    def __init__(self, maze: str = "AntMaze", goal: tuple[tuple[float, float], tuple[float, float]] | None = None,
                 horizon: int | None = None, render_mode: str | None = None, push_block_size: float = 1.0) -> None:
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode: {render_mode!r} is not supported; use None or 'rgb_array'")
        self.batch = AntBatch(maze, push_block_size)
        self.maze = MAZES[maze]
        self.model = self.batch.model
        self.data = mujoco.MjData(self.model)
        self.n_block = self.batch.n_block
        self.horizon = horizon or self.maze.horizon
        self.goal = np.array(goal or GOALS[maze], dtype=float)
        self.render_mode = render_mode
        obs_dim = 15 + self.n_block + 14 + self.n_block + 1
        # Unbounded on purpose: velocities (and a launched or fallen body) have no physical bound,
        # so any finite box would be violated, not merely loose.
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, shape=(obs_dim,), dtype=np.float64)
        self.action_space = gym.spaces.Box(-30.0, 30.0, shape=(8,), dtype=np.float64)
        self._t = 0
        self._renderer: mujoco.Renderer | None = None

    def _obs(self) -> np.ndarray:
        q, v, n = self.data.qpos, self.data.qvel, self.n_block
        return np.concatenate([q[:15 + n], v[:14 + n], [CLOCK * self._t]])

    def _in_goal(self) -> bool:
        xy = self.data.qpos[:2]
        return bool(np.all(xy >= self.goal[0]) and np.all(xy <= self.goal[1]))

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        mujoco.mj_resetData(self.model, self.data)
        # a start sample: torso xy (and the block displacements), or a full observation
        start = np.asarray(options["xy"], dtype=float) if options and "xy" in options else np.empty(0)
        state = self.batch.reset(start[None], self.np_random)[0]
        mujoco.mj_setState(self.model, self.data, state, STATE)
        mujoco.mj_forward(self.model, self.data)
        self._t = 0
        return self._obs(), {}

    def step(self, action: np.ndarray):
        was_in_goal = self._in_goal()
        self.data.ctrl[:] = np.clip(action, -30.0, 30.0)
        self.data.qacc_warmstart[:] = 0.0  # as AntBatch: each control step starts the solver cold
        mujoco.mj_step(self.model, self.data, nstep=FRAME_SKIP)
        self._t += 1
        reached = self._in_goal() and not was_in_goal
        truncated = not reached and self._t > self.horizon
        return self._obs(), float(reached), reached, truncated, {"xy": self.data.qpos[:2].copy()}

    def render(self) -> np.ndarray | None:
        if self.render_mode is None:
            name = self.spec.id if self.spec is not None else f"avi_orch/{self.maze.name}-v0"
            gym.logger.warn("You are calling render method without specifying any render mode. You can specify "
                            f'the render_mode at initialization, e.g. gym.make("{name}", render_mode="rgb_array")')
            return None
        if self._renderer is None:
            self._renderer = self._make_renderer()
        self._renderer.update_scene(self.data)
        return self._renderer.render()

    def _make_renderer(self) -> mujoco.Renderer:
        """A renderer, or one RuntimeError that says why (the backend's own messages folded in)."""
        global _GL_FAILURE
        if _GL_FAILURE is None:
            with warnings.catch_warnings(record=True) as caught:  # GLFW reports its failure as warnings
                warnings.simplefilter("always")
                try:
                    renderer = mujoco.Renderer(self.model, self.RENDER_SIZE, self.RENDER_SIZE)
                except Exception as exc:  # FatalError (no context), ImportError or AttributeError (no backend)
                    notes = [str(w.message) for w in caught] + [f"{type(exc).__name__}: {exc}"]
                    _GL_FAILURE = "; ".join(dict.fromkeys(notes))
            if _GL_FAILURE is None:
                for w in caught:  # a working backend's warnings are the user's business: pass them on
                    warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)
                return renderer
        raise _no_gl_error(_GL_FAILURE)

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None


# goal rectangles (x-range, y-range) -> as (low corner, high corner), facts §6.2-6.4
GOALS = {
    "AntMaze": ((-1.0, 15.0), (1.0, 17.0)),
    "AntPush": ((-0.5, 18.5), (0.5, 19.5)),
    "AntFall": ((-0.5, 26.5), (0.5, 27.5)),
}


# ----------------------------------------------------------------------------- regions (facts §6.2-6.4)
# Each region: torso-xy box, the half-extent of its default start sampler around the centre, and the
# block displacement of its default start sample.
@dataclass(frozen=True)
class AntRegion:
    name: str
    low: tuple[float, float]
    high: tuple[float, float]
    half: tuple[float, float]
    block: tuple[float, float] = (0.0, 0.0)
    # Q18: the block's first displacement adds U(the ant's own offset on this axis, its half-extent
    # there), as the reference draws it: the block never starts behind the ant, so the ant never
    # starts inside it
    block_follows: int | None = None

    @property
    def centre(self) -> np.ndarray:
        return (np.array(self.low) + np.array(self.high)) / 2


ANT_REGIONS: dict[str, list[AntRegion]] = {
    "AntMaze": [
        AntRegion("start", (-1, -1), (1, 1), (0.1, 0.1)),
        AntRegion("r1", (13, 1), (15, 3), (1, 1)),
        AntRegion("r2", (13, 13), (15, 15), (1, 1)),
        AntRegion("goal", (-1, 15), (1, 17), (1, 1)),
    ],
    "AntPush": [
        AntRegion("start", (-0.5, -0.5), (0.5, 0.5), (0.1, 0.1)),
        AntRegion("bottom-left", (-10, -0.5), (-9, 0.5), (0.5, 0.5)),
        AntRegion("top-left", (-10, 9), (-9, 10), (0.5, 0.5)),
        AntRegion("gap", (-2.1, 9), (-1.9, 10), (0.1, 0.5), (2.0, 0.0), block_follows=0),  # x in [1.9, 2.1]
        AntRegion("goal", (-0.5, 18.5), (0.5, 19.5), (0.5, 0.5), (2.1, 0.0)),
    ],
    "AntFall": [
        AntRegion("start", (-0.5, -0.5), (0.5, 0.5), (0.1, 0.1)),
        AntRegion("r1", (7.5, 2), (8.5, 3), (0.5, 0.5)),
        AntRegion("r2", (7.5, 10.5), (8.5, 11.5), (0.5, 0.5), (7.5, 0.0), block_follows=1),  # y in [7, 8]
        AntRegion("r3", (7.5, 22.5), (8.5, 23.5), (0.5, 0.5), (8.0, 0.0)),
        AntRegion("goal", (-0.5, 26.5), (0.5, 27.5), (0.5, 0.5), (8.0, 0.0)),
    ],
}
ANT_EDGES = {
    "AntMaze": [[1], [2], [3], []],
    "AntPush": [[1, 2], [2, 3], [3], [4], []],
    "AntFall": [[1], [2], [3], [4], []],
}


def ant_regions(maze: str):
    """The maze's regions as a ``RegionSet`` over the torso xy (observation dims 0 and 1)."""
    from avi_orch.regions import Region, RegionSet

    regs = ANT_REGIONS[maze]
    return RegionSet([Region(r.name, tuple(map(float, r.low)), tuple(map(float, r.high))) for r in regs],
                     initial=0, goal=len(regs) - 1)


def sample_start(maze: str, region: int, rng: np.random.Generator) -> np.ndarray:
    """A default start sample: [x, y] (AntMaze) or [x, y, block_1, block_2] (AntPush, AntFall)."""
    r = ANT_REGIONS[maze][region]
    offset = rng.uniform(-np.array(r.half), np.array(r.half))
    xy = r.centre + offset
    if not MAZES[maze].block:
        return xy
    block = np.array(r.block, dtype=float)
    if r.block_follows is not None:
        block[0] += rng.uniform(offset[r.block_follows], r.half[r.block_follows])
    return np.concatenate([xy, block])
