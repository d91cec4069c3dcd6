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

from avi_orch.envs.ant import MAZES, build_spec, maze_model, pushed_block

CORNER_WALLS = ("wall_1_3", "wall_3_1", "wall_3_3")  # AntPush's walls that touch the block's corners


def without_corner_walls() -> mujoco.MjModel:
    spec = build_spec(MAZES["AntPush"])
    for geom in [g for g in spec.geoms if g.name in CORNER_WALLS]:
        spec.delete(geom)
    return spec.compile()


VARIANTS: dict[str, Callable[[], mujoco.MjModel]] = {
    "as built": lambda: maze_model("AntPush"), "block 0.99": lambda: maze_model("AntPush", 0.99),
    "no corner walls": without_corner_walls}


def parse_forces(ctx: click.Context, param: click.Parameter, value: str) -> list[float]:
    try:
        forces = [float(f) for f in value.split(",")]
    except ValueError:
        raise click.BadParameter(f"{value!r} is not a comma-separated list of numbers, e.g. 0.5,1,2") from None
    if not all(0 <= f < 1e4 for f in forces):  # also refuses nan
        raise click.BadParameter(f"{value!r}: each force must be a number from 0 to 10000 newtons")
    return forces


@click.command()
@click.option("--seconds", default=2.0, show_default=True, type=click.FloatRange(0.02, 600),
              help="Simulated seconds per push.")
@click.option("--forces", default="0.1,0.5,1,2,3,5,8", show_default=True, callback=parse_forces,
              help="Forces in newtons, comma-separated.")
def main(seconds: float, forces: list[float]) -> None:
    models = {name: make() for name, make in VARIANTS.items()}
    ant = models["as built"]
    weight = float(ant.body_mass[1:mujoco.mj_name2id(ant, mujoco.mjtObj.mjOBJ_BODY, "block")].sum()) * 9.81
    print(f"AntPush block pushed along x for {seconds:g} s (mujoco {mujoco.__version__}); "
          f"the ant weighs {weight:.2f} N")
    print("| force (N) | " + " | ".join(f"{n}: x-displacement" for n in models) + " |")
    print("|---" * (len(models) + 1) + "|")
    for f in forces:
        cells = [f"{pushed_block(m, f, seconds):.3f}" for m in models.values()]
        print(f"| {f:g} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
