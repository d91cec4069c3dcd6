"""Commands that read a run's results: results, export, plot, show, video."""

from __future__ import annotations

from pathlib import Path

import click

from avi_orch.cli.common import (
    catalog_dir,
    cli_store,
    exit_code,
    fail,
    main,
    store_option,
)
from avi_orch.config import check_number
from avi_orch.progress import counted
from avi_orch.reports import TABLE_LIMIT, format_table
from avi_orch.runs import RunError
from avi_orch.store import StoreError
from avi_orch.tables import TABLES, open_store
from avi_orch.task import TaskError


@main.command()
@click.argument("run_name", required=False)
@store_option
@click.option("--table", "table_name", default="evaluations", show_default=True,
              type=click.Choice(list(TABLES)), help="Which table.")
@click.option("--task", "task_name", help="Only runs of this task.")
@click.option("--iteration", type=int, help="Only this round.")
@click.option("--format", "fmt", default="table", show_default=True, type=click.Choice(["table", "csv", "json"]))
@click.option("--limit", type=click.IntRange(min=0), help=f"At most this many rows (0: all; default: {TABLE_LIMIT} "
                                                          "in the table format, all in csv and json).")
def results(run_name: str | None, store_path: str, table_name: str, task_name: str | None, iteration: int | None,
            fmt: str, limit: int | None) -> None:
    """Print a results table (of RUN_NAME, or of every run)."""
    try:
        store = open_store(store_path, catalog=catalog_dir(), readonly=True)
        if run_name and store.run_info(run_name) is None:
            fail(f"no run named {run_name!r} in {store_path}; see 'avi-orch runs'")
        df = store.table(table_name, run=run_name)
        if task_name is not None and "run" in df:
            runs_of = store.table("runs")
            df = df[df.run.isin(runs_of.loc[runs_of.task == task_name, "run"])]
        if iteration is not None:  # the A-AVI round: "round" where a table has both (training)
            column = next((c for c in ("round", "iteration") if c in df), None)
            if column is None:
                fail(f"--iteration: the {table_name} table has no rounds; leave --iteration out")
            df = df[df[column] == iteration]
    except StoreError as exc:
        fail(str(exc), exit_code(exc))
    click.echo(format_table(df, fmt, limit))


@main.command()
@click.argument("run_name")
@store_option
@click.option("--to", "to_dir", required=True, type=click.Path(file_okay=False), help="Folder to write into.")
def export(run_name: str, store_path: str, to_dir: str) -> None:
    """Write RUN_NAME's tables as plain Parquet files (read them with pandas.read_parquet)."""
    try:
        store = open_store(store_path, catalog=catalog_dir(), readonly=True)
        if store.run_info(run_name) is None:
            fail(f"no run named {run_name!r} in {store_path}; see 'avi-orch runs'")
        out = Path(to_dir)
        out.mkdir(parents=True, exist_ok=True)
        for name in TABLES:
            df = store.table(name, run=run_name) if name != "runs" else store.table("runs")
            if name == "runs":
                df = df[df.run == run_name]
            tmp = out / f".{name}.parquet.tmp"
            df.to_parquet(tmp, index=False)
            tmp.replace(out / f"{name}.parquet")
            click.echo(f"{out / (name + '.parquet')}: {len(df)} rows")
    except StoreError as exc:
        fail(str(exc), exit_code(exc))
    except OSError as exc:
        fail(f"--to {to_dir}: cannot write there ({exc.strerror})")


@main.command()
@click.argument("runs_", metavar="RUN...", nargs=-1, required=True)
@store_option
@click.option("--x", "x_axis", type=click.Choice(["samples", "minutes"]), default="samples", show_default=True)
@click.option("--y", "y_axis", type=click.Choice(["success", "return"]), default="success", show_default=True)
@click.option("--bands", type=click.Choice(["std", "paper"]), default="std", show_default=True,
              help="std: x the mean over runs, band mean ± std; paper: as the paper, x the maximum over runs, "
                   "band mean ± 0.5 std.")
@click.option("-o", "--output", required=True, type=click.Path(dir_okay=False), help="PNG file to write.")
def plot(runs_: tuple[str, ...], store_path: str, x_axis: str, y_axis: str, bands: str, output: str) -> None:
    """Learning curves of RUN... (runs of one task are averaged, with a band over them)."""
    from avi_orch.figures import plot_curves

    try:
        data = plot_curves(cli_store(store_path), list(runs_), output, x_axis, y_axis, bands)
    except (StoreError, ValueError) as exc:
        fail(str(exc), exit_code(exc))
    except OSError as exc:
        fail(f"-o {output}: cannot write the figure ({exc.strerror})")
    click.echo(f"wrote {output}: {data.task.nunique()} curves, {len(data)} points")


@main.command()
@click.argument("run_name")
@store_option
@click.option("--iteration", type=int, help="Round to show (default: the last).")
@click.option("--trajectories", type=int, default=5, show_default=True, help="Sampled episodes to draw.")
@click.option("-o", "--output", required=True, type=click.Path(dir_okay=False), help="PNG file to write.")
def show(run_name: str, store_path: str, iteration: int | None, trajectories: int, output: str) -> None:
    """A map of RUN_NAME's environment with its regions, edges, plan, trajectories and start states."""
    from avi_orch.figures import show_map

    try:
        check_number(trajectories, "--trajectories", {"ge": 0, "le": 1000}, whole=True)
        drawn = show_map(cli_store(store_path), run_name, output, iteration, trajectories)
    except (StoreError, ValueError) as exc:
        fail(str(exc), exit_code(exc))
    except OSError as exc:
        fail(f"-o {output}: cannot write the map ({exc.strerror})")
    click.echo(f"wrote {output}: round {drawn['iteration']}, plan "
               + " -> ".join([e[0] for e in drawn["plan_edges"]] + [drawn["plan_edges"][-1][1]]
                             if drawn["plan_edges"] else ["(none)"]))


@main.command()
@click.argument("run_name")
@store_option
@click.option("--round", "round_", type=int, help="Round whose policy to film (default: the last).")
@click.option("--episodes", type=int, default=1, show_default=True, help="Episodes, one after the other.")
@click.option("--seed", type=int, default=0, show_default=True, help="Seed of the first episode's start state.")
@click.option("--fps", type=float, default=10.0, show_default=True, help="Frames (env steps) per second.")
@click.option("-o", "--output", required=True, type=click.Path(), help="A .gif (or .mp4, with ffmpeg) to write.")
def video(run_name: str, store_path: str, round_: int | None, episodes: int, seed: int, fps: float,
          output: str) -> None:
    """A video of RUN_NAME's hierarchical policy in its env (the rooms with the plan drawn; the ant needs OpenGL)."""
    from avi_orch.api import Run
    from avi_orch.video import VideoError, check_output, episode_frames, write_video

    try:
        check_number(episodes, "--episodes", {"ge": 1, "le": 100}, whole=True)
        check_number(seed, "--seed", {"ge": 0}, whole=True)
        check_number(fps, "--fps", {"gt": 0, "le": 240}, whole=False)
        check_output(output)
        store = cli_store(store_path)
        if store.run_info(run_name) is None:
            fail(f"no run named {run_name!r} in {store_path}; see 'avi-orch runs'")
        policy = Run(store, run_name).policy(round_)
        frames, reached = episode_frames(policy, episodes, seed)
        write_video(frames, output, fps)
    except (TaskError, RunError, VideoError, StoreError, NotImplementedError) as exc:
        fail(str(exc), exit_code(exc))
    except OSError as exc:
        fail(f"-o {output}: cannot write the video ({exc.strerror})")
    click.echo(f"wrote {output}: round {policy.round}, {counted(episodes, 'episode')}, "
               f"{len(frames)} frames, goal reached in {reached}; plan {' -> '.join(policy.path)}")


