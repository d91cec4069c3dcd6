"""Rooms dynamics (facts §1.6-1.7): a vectorised stepper and a Gymnasium env.

``RoomsGeometry.step`` moves B states at once in numpy; it is the learners' hot
path. ``RoomsEnv`` is the single-episode final-task environment
(``avi_orch/Rooms-v0``) built on the same stepper.

Deliberate differences from the reference code:

* Q4: a blocked move is always a failure. The reference teleports the agent to
  the illegal end point; when that point lies inside a door the ADP counted it
  as a success. Here ``step`` returns ``blocked`` and callers treat it as a
  crash whatever region the end point lies in.
* Reward 1 (the paper's R ∈ [0, 1]) on entering the goal, not the code's 10.
* Speeds are clipped to [-1, 1] so one step can never jump a 2-thick wall,
  whatever a policy outputs (the reference relies on the tanh output).
"""

from __future__ import annotations

from typing import Any, ClassVar

import gymnasium as gym
import numpy as np

from avi_orch.envs.layouts import Layout, builtin_layout

ACTION_LOW = np.array([-1.0, -np.pi / 2])
ACTION_HIGH = np.array([1.0, np.pi / 2])
DEFAULT_HORIZON = 250  # the registered TimeLimit is DEFAULT_HORIZON + 1 (see RoomsEnv)


class RoomsGeometry:
    """Legality and the move test of facts §1.7, vectorised over a batch of states."""

    def __init__(self, layout: Layout) -> None:
        self.layout = layout
        self.rows, self.cols = layout.rows, layout.cols
        self.partition = layout.partition
        self.room = layout.room_size
        self.door_lo, self.door_hi = layout.door_span
        self.door_down = np.zeros((self.rows, self.cols), dtype=bool)  # door (a,b)-(a+1,b)
        self.door_right = np.zeros((self.rows, self.cols), dtype=bool)  # door (a,b)-(a,b+1)
        for door in layout.doors:
            (a, b), (c, _d) = sorted(door)
            (self.door_down if c == a + 1 else self.door_right)[a, b] = True
        self.obstacles = np.array(layout.obstacles, dtype=float).reshape(-1, 2, 2)

    def _split(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Partition index (float) and the position relative to it."""
        cell = np.floor(s * (1.0 / self.partition))
        return cell, s - self.partition * cell

    def _legal(self, s: np.ndarray, cell: np.ndarray, rel: np.ndarray) -> np.ndarray:
        lo, hi, r = self.door_lo, self.door_hi, self.room
        c0, c1 = cell[:, 0], cell[:, 1]
        valid = (s[:, 0] >= 0) & (s[:, 1] >= 0) & (c0 < self.rows) & (c1 < self.cols)
        a = np.clip(c0, 0, self.rows - 1).astype(np.intp)
        b = np.clip(c1, 0, self.cols - 1).astype(np.intp)
        p0, p1 = rel[:, 0], rel[:, 1]
        in_room = (p0 <= r) & (p1 <= r)
        in_down = (p0 > r) & (p1 >= lo) & (p1 <= hi) & self.door_down[a, b]
        in_right = (p1 > r) & (p0 >= lo) & (p0 <= hi) & self.door_right[a, b]
        return valid & (in_room | in_down | in_right)

    def legal(self, s: np.ndarray) -> np.ndarray:
        """Whether each point of ``s`` (B, 2) is free space (facts §1.7)."""
        return self._legal(s, *self._split(s))

    def in_obstacle(self, s: np.ndarray) -> np.ndarray:
        if not len(self.obstacles):
            return np.zeros(len(s), dtype=bool)
        lo, hi = self.obstacles[:, 0], self.obstacles[:, 1]
        return ((s[:, None, :] >= lo) & (s[:, None, :] <= hi)).all(-1).any(-1)

    def blocked(self, s1: np.ndarray, s2: np.ndarray) -> np.ndarray:
        """The move test: True where the move s1 → s2 collides (facts §1.7).

        Evaluated on the whole batch at once (no per-case subsets): cheaper
        than gathering the few room↔door moves for batches of this size.
        """
        cell1, rel1 = self._split(s1)
        cell2, rel2 = self._split(s2)
        bad = ~self._legal(s2, cell2, rel2)
        if len(self.obstacles):
            bad |= self.in_obstacle(s2)
        room1 = (rel1[:, 0] <= self.room) & (rel1[:, 1] <= self.room)
        room2 = (rel2[:, 0] <= self.room) & (rel2[:, 1] <= self.room)
        mixed = room1 != room2
        if not mixed.any():
            return bad
        # One end point r lies in a room, the other d in a door band: the
        # segment must cross the wall face through the opening.
        first_in_room = room1[:, None]
        r = np.where(first_in_room, s1, s2)
        d = np.where(first_in_room, s2, s1)
        d_cell = np.where(first_in_room, cell2, cell1)
        r_cell = np.where(first_in_room, cell1, cell2)
        axis0 = np.where(first_in_room[:, 0], rel2[:, 0], rel1[:, 0]) > self.room  # door crosses axis 0
        on = np.where(axis0, 0, 1)  # the axis whose wall face the segment crosses
        off = 1 - on
        rows = np.arange(len(s1))
        dc = d_cell[rows, on]
        face = self.partition * np.where(r_cell[rows, on] == dc, dc, dc + 1) + np.where(
            r_cell[rows, on] == dc, self.room, 0.0)
        dr = d[rows, on] - r[rows, on]
        t = (face - r[rows, on]) / np.where(dr == 0, 1.0, dr)
        cross = r[rows, off] + t * (d[rows, off] - r[rows, off])
        offset = cross - self.partition * d_cell[rows, off]
        through = (offset >= self.door_lo) & (offset <= self.door_hi)
        return bad | (mixed & ~through)

    def step(self, s: np.ndarray, action: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Move every state by its action (v, θ); returns (next states, blocked).

        On a blocked move the next state is the illegal end point, as in the
        reference; callers end the episode as a failure (Q4 fix).
        """
        v = np.clip(action[:, 0], ACTION_LOW[0], ACTION_HIGH[0])
        theta = action[:, 1]
        s2 = s + np.stack([v * np.cos(theta), v * np.sin(theta)], axis=1)
        return s2, self.blocked(s, s2)


def make_layout(layout: str | Layout | dict[str, Any]) -> Layout:
    if isinstance(layout, Layout):
        return layout
    if isinstance(layout, str):
        return builtin_layout(layout)
    return Layout.from_dict(layout)


class RoomsEnv(gym.Env):
    """The final-task rooms environment (facts §1.8, first row), one episode at a time.

    Start states are uniform in the 1×1 square at the centre of the initial
    region (``reset(options={"start": s})`` starts at ``s``); the episode
    terminates on entering the goal region (reward 1) or on a collision
    (reward 0, a failure), and is truncated after ``horizon + 1``
    steps (the reference's counter rule, Q6). ``avi_orch/Rooms-v0`` registers
    ``max_episode_steps = DEFAULT_HORIZON + 1``, the same step; pass
    ``max_episode_steps=horizon + 1`` to ``gym.make`` with a longer horizon.

    ``render_mode="rgb_array"`` draws a top-down map in numpy, oriented as
    ``avi-orch show`` draws it: image column ↔ state axis 0 (left to right), row ↔
    axis 1 (bottom to top), ``RENDER_SCALE`` pixels per unit (``to_pixels`` maps
    states to pixels).
    """

    metadata: ClassVar[dict[str, Any]] = {"render_modes": ["rgb_array"], "render_fps": 10}  # one move a frame
    RENDER_SCALE: ClassVar[int] = 8
    WALL: ClassVar[tuple[int, int, int]] = (40, 40, 40)
    OBSTACLE: ClassVar[tuple[int, int, int]] = (110, 110, 110)
    FREE: ClassVar[tuple[int, int, int]] = (255, 255, 255)
    AGENT: ClassVar[tuple[int, int, int]] = (20, 60, 200)
    INITIAL_TINT: ClassVar[tuple[int, int, int]] = (60, 180, 75)
    GOAL_TINT: ClassVar[tuple[int, int, int]] = (230, 70, 50)
    REGION_TINTS: ClassVar[tuple[tuple[int, int, int], ...]] = ((255, 200, 40), (70, 170, 230), (180, 90, 220),
                                                                  (240, 130, 180), (120, 200, 170))

    def __init__(
        self,
        layout: str | Layout | dict[str, Any] = "nine-rooms",
        regions: Any = None,
        initial: str | None = None,
        goal: str | None = None,
        horizon: int = DEFAULT_HORIZON,
        render_mode: str | None = None,
    ) -> None:
        from avi_orch.families.rooms_regions import doorway_regions
        from avi_orch.regions import RegionSet

        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode: {render_mode!r} is not supported; use None or 'rgb_array'")
        self.render_mode = render_mode
        self.layout = make_layout(layout)
        self.geometry = RoomsGeometry(self.layout)
        if regions is None:
            regions = doorway_regions(self.layout)
        elif not isinstance(regions, RegionSet):
            regions = RegionSet.from_list(regions)
        self.regions: RegionSet = regions
        self.initial = self.regions.index(initial) if initial else 0
        self.goal = self.regions.index(goal) if goal else len(self.regions) - 1
        self.horizon = horizon
        # Legal states lie in [0, extent); a blocked move's end point (returned before the episode
        # ends) is at most one unit beyond, since speeds are clipped to [-1, 1].
        extent = np.array(self.layout.extent, dtype=np.float64)
        self.observation_space = gym.spaces.Box(np.full(2, -1.0), extent + 1.0, dtype=np.float64)
        self.action_space = gym.spaces.Box(ACTION_LOW, ACTION_HIGH, dtype=np.float64)
        self._state = np.zeros(2)
        self._moves = 0
        self._background: np.ndarray | None = None

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        if options and "start" in options:  # a given start state, e.g. one of the evaluation stage's
            start = np.asarray(options["start"], dtype=np.float64)
            if start.shape != (2,) or not np.isfinite(start).all():
                raise ValueError(f"options['start']: give a finite state of shape (2,), got {options['start']!r}")
            self._state = start.copy()
        else:
            self._state = self.regions.sample_centre(self.initial, 1, self.np_random)[0]
        self._moves = 0
        return self._state.copy(), {"region": int(self.regions.locate(self._state[None])[0])}

    def step(self, action: np.ndarray):
        s = self._state[None]
        s2, blocked = self.geometry.step(s, np.asarray(action, dtype=float)[None])
        self._state = s2[0]
        region = int(self.regions.locate(s2)[0])
        crashed = bool(blocked[0])
        reached = not crashed and region == self.goal and self.regions.locate(s)[0] != self.goal
        if not crashed:
            self._moves += 1
        info = {"region": region, "crashed": crashed}
        truncated = not (crashed or reached) and self._moves > self.horizon
        return self._state.copy(), float(reached), crashed or reached, truncated, info

    def render(self) -> np.ndarray | None:
        if self.render_mode is None:
            name = self.spec.id if self.spec is not None else "avi_orch/Rooms-v0"
            gym.logger.warn("You are calling render method without specifying any render mode. You can specify "
                            f'the render_mode at initialization, e.g. gym.make("{name}", render_mode="rgb_array")')
            return None
        frame = self._map().copy()
        # the agent: a disc of radius 0.5 units at the state, clipped to the image
        u, v = self._pixel_centres()
        disc = (u[:, None] - self._state[0]) ** 2 + (v[None, :] - self._state[1]) ** 2 <= 0.25
        frame[disc] = self.AGENT
        return self._oriented(frame)

    def to_pixels(self, states: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Rows and columns of ``render()``'s frame at states (n, 2), unclipped."""
        k = self.RENDER_SCALE
        states = np.asarray(states, dtype=np.float64).reshape(-1, 2)
        rows = round(self.layout.extent[1] * k) - 1 - np.floor(states[:, 1] * k).astype(np.int64)
        return rows, np.floor(states[:, 0] * k).astype(np.int64)

    @staticmethod
    def _oriented(img: np.ndarray) -> np.ndarray:
        """An image indexed [axis 0, axis 1] as ``show`` draws it: axis 0 across, axis 1 up."""
        return np.ascontiguousarray(img.transpose(1, 0, 2)[::-1])

    def _pixel_centres(self) -> tuple[np.ndarray, np.ndarray]:
        """State coordinates of the pixel centres along axis 0 (rows) and axis 1 (columns)."""
        k = self.RENDER_SCALE
        h, w = (round(e * k) for e in self.layout.extent)
        return (np.arange(h) + 0.5) / k, (np.arange(w) + 0.5) / k

    def _map(self) -> np.ndarray:
        """The static layout image, built once: free space white, walls dark, regions tinted."""
        if self._background is None:
            u, v = self._pixel_centres()
            pts = np.stack(np.meshgrid(u, v, indexing="ij"), axis=-1).reshape(-1, 2)
            free = self.geometry.legal(pts)
            obstacle = self.geometry.in_obstacle(pts)
            img = np.empty((len(pts), 3), dtype=np.float64)
            img[:] = self.WALL
            img[free] = self.FREE
            # locate resolves overlapping boxes in the env's own priority order
            region = np.where(free & ~obstacle, self.regions.locate(pts), -1)
            for i in range(len(self.regions)):
                tint = (self.INITIAL_TINT if i == self.initial else self.GOAL_TINT if i == self.goal
                        else self.REGION_TINTS[i % len(self.REGION_TINTS)])
                img[region == i] = 0.55 * np.array(self.FREE) + 0.45 * np.array(tint)
            img[obstacle] = self.OBSTACLE
            self._background = img.round().astype(np.uint8).reshape(len(u), len(v), 3)
        return self._background
