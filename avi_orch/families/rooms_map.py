"""The rooms family's map background for ``avi-orch show``: walls, rooms, doors and obstacles."""

from __future__ import annotations

from typing import Any

from matplotlib.patches import Rectangle

from avi_orch.envs.layouts import Layout


def draw_background(ax: Any, env: Any) -> tuple[tuple[float, float], tuple[float, float]]:
    """Draw the task's layout (``env``: a ``RoomsEnvironment`` or a ``Layout``) on ``ax``; returns the (x, y)
    limits of the map."""
    layout: Layout = getattr(env, "layout", env)
    h, w = layout.extent
    ax.add_patch(Rectangle((0, 0), h, w, color="0.35"))
    p, r = layout.partition, layout.room_size
    for a in range(layout.rows):
        for b in range(layout.cols):
            ax.add_patch(Rectangle((p * a, p * b), r, r, color="white"))
    for door in layout.doors:
        (l0, h0), (l1, h1) = layout.door_rectangle(door)
        ax.add_patch(Rectangle((l0, l1), h0 - l0, h1 - l1, color="white"))
    for (l0, l1), (h0, h1) in layout.obstacles:
        ax.add_patch(Rectangle((l0, l1), h0 - l0, h1 - l1, color="black", label="obstacle"))
    return (-0.5, h + 0.5), (-0.5, w + 0.5)
