"""How hard must the ant push AntPush's block? (issue 29, item 2)

A constant force along x is applied to the block (``xfrc_applied``) with the ant parked in another
cell, and the block's x-displacement is read after ``--seconds`` of simulated time. Three models:

- ``as built``: the maze as the reference's XML makes it (the block fills its 8×8 cell, flush with
  the walls at three of its corners);
- ``block 0.99``: the block shrunk as AntFall's is, clear of the walls;
- ``no corner walls``: the three walls that touch the block's corners removed.

Usage: ``python bench/block_force.py [--seconds 2] [--forces 0.1,0.5,1,2,3,5,8]``
"""

from __future__ import annotations

from collections.abc import Callable

import click
import mujoco

from avi_orch.envs.ant import MAZES, SCALING, WALL_HEIGHT, build_spec, pushed_block

CORNER_WALLS = ("wall_1_3", "wall_3_1", "wall_3_3")  # AntPush's walls that touch the block's corners


def shrunk(spec: mujoco.MjSpec) -> None:
    block = next(g for g in spec.geoms if g.name == "block_geom")
    block.size = [SCALING / 2 * 0.99, SCALING / 2 * 0.99, WALL_HEIGHT / 2]


def without_corner_walls(spec: mujoco.MjSpec) -> None:
    for geom in [g for g in spec.geoms if g.name in CORNER_WALLS]:
        spec.delete(geom)


VARIANTS: dict[str, Callable[[mujoco.MjSpec], None] | None] = {
    "as built": None, "block 0.99": shrunk, "no corner walls": without_corner_walls}


@click.command()
@click.option("--seconds", default=2.0, show_default=True, help="Simulated seconds per push.")
@click.option("--forces", default="0.1,0.5,1,2,3,5,8", show_default=True, help="Forces in newtons, comma-separated.")
def main(seconds: float, forces: str) -> None:
    pushes = [float(f) for f in forces.split(",")]
    models = {}
    for name, change in VARIANTS.items():
        spec = build_spec(MAZES["AntPush"])
        if change is not None:
            change(spec)
        models[name] = spec.compile()
    ant = models["as built"]
    weight = float(ant.body_mass[1:mujoco.mj_name2id(ant, mujoco.mjtObj.mjOBJ_BODY, "block")].sum()) * 9.81
    print(f"AntPush block pushed along x for {seconds:g} s (mujoco {mujoco.__version__}); "
          f"the ant weighs {weight:.2f} N")
    print("| force (N) | " + " | ".join(f"{n}: x-displacement" for n in models) + " |")
    print("|---" * (len(models) + 1) + "|")
    for f in pushes:
        cells = [f"{pushed_block(m, f, seconds):.3f}" for m in models.values()]
        print(f"| {f:g} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
