"""The ant family's map background for ``avi-orch show``: the maze top-down (needs no OpenGL)."""

from __future__ import annotations

from typing import Any

from matplotlib.patches import Rectangle

from avi_orch.envs.ant import MAZES, SCALING, cell_centres


def draw_background(ax: Any, env: Any) -> tuple[tuple[float, float], tuple[float, float]]:
    """Draw the maze of ``env`` (walls grey, chasm black, movable block orange); returns the limits."""
    spec = MAZES[env.maze]
    half = SCALING / 2
    for (i, j), (x, y) in cell_centres(spec).items():
        style = {1: "0.35", -1: "black", "M": "tab:orange"}.get(spec.structure[i][j])
        if style:
            ax.add_patch(Rectangle((x - half, y - half), SCALING, SCALING, color=style))
    xs = [c[0] for c in cell_centres(spec).values()]
    ys = [c[1] for c in cell_centres(spec).values()]
    return (min(xs) - half, max(xs) + half), (min(ys) - half, max(ys) + half)
