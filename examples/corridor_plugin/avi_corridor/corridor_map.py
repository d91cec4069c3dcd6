"""The corridor's background for ``avi-orch show``: the free strip on a dark frame."""

from __future__ import annotations

from typing import Any


def draw_background(ax: Any, env: Any) -> tuple[tuple[float, float], tuple[float, float]]:
    from matplotlib.patches import Rectangle

    pad = env.width / 2
    ax.add_patch(Rectangle((-pad, -pad), env.length + 2 * pad, env.width + 2 * pad, color="0.35"))
    ax.add_patch(Rectangle((0, 0), env.length, env.width, color="white"))
    return (-pad, env.length + pad), (-pad, env.width + pad)
