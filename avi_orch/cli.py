"""The ``avi-orch`` command line (click): parses options, calls ``avi_orch.runs`` and prints.

Every error a user can cause is one line on stderr, ``avi-orch: error: <field or command>: ...``,
with exit status 2 for bad input and 1 for a run whose job kept failing; Ctrl-C exits 130.
"""

from __future__ import annotations

import dataclasses
import errno
import logging
import os
import signal
import sys
import time
import traceback
from pathlib import Path
from typing import Any, NoReturn

import click
import pandas as pd
import tomli_w

from avi_orch.config import INT64_MAX, check_name, check_number
from avi_orch.dask_executor import check_dask
from avi_orch.executors import default_workers, process_pool, terminate_workers
from avi_orch.families import FAMILIES
from avi_orch.learners import LEARNERS
from avi_orch.progress import setup_logging
from avi_orch.reports import TABLE_LIMIT, bound_report, evaluation_summary, format_table
from avi_orch.runs import (
    RunError,
    RunFailed,
    RunRequest,
    execute_run,
    gc_lock,
    prunable_kinds,
    run_status,
    run_sweep,
    sweep_tasks,
)
from avi_orch.store import PRUNED, DiskFull, StoreError, StoreUnavailable
from avi_orch.store.catalog import catalog_json
from avi_orch.store.layout import MARKER, contents, unmake
from avi_orch.store.objects import is_remote, local_path
from avi_orch.store.payloads import payload_path
from avi_orch.tables import TABLES, ResultStore, open_store, table
from avi_orch.task import WHOLE_TASK, Task, TaskError, apply_overrides, load_task, parse_task, task_from_dict
from avi_orch.tracking import TrackingError, check_tensorboard


def _remember_catalog(ctx: click.Context, param: click.Parameter, value: str | None) -> None:
    ctx.meta["avi_orch.catalog"] = value


def store_option(f):
    """``--store`` (a folder or a URL) and ``--catalog`` (where a URL store's catalog lives), for every command."""
    f = click.option("--catalog", "catalog", metavar="DIR", expose_value=False, callback=_remember_catalog,
                     help="Local folder of the catalog of a store URL (default: one per URL under "
                          "~/.cache/avi-orch).")(f)
    # checked by the store: one line if it is a file, an unknown protocol or a backend not installed
    return click.option("--store", "store_path", default="artifacts", show_default=True, envvar="AVI_ORCH_STORE",
                        show_envvar=True,
                        help="Artifact store: a folder (local or a shared mount) or a URL such as "
                             "s3://bucket/prefix (any installed fsspec backend).")(f)


def set_option(f):
    """``--set KEY=VALUE`` (repeatable): a task field overridden in the parsed document, not the file."""
    return click.option("--set", "overrides", multiple=True, metavar="KEY=VALUE",
                        help="Override a task field, e.g. --set learner.iterations=100 (repeatable).")(f)


def _catalog() -> str | None:
    ctx = click.get_current_context(silent=True)
    return ctx.meta.get("avi_orch.catalog") if ctx is not None else None


def _code(exc: BaseException) -> int:
    """Exit status: 1 for a failure the user did not cause (a full disk, a store outage), 2 for bad input."""
    return 1 if isinstance(exc, (DiskFull, StoreUnavailable)) else 2


def _fail(message: str, code: int = 2) -> NoReturn:
    click.echo(f"avi-orch: error: {message}", err=True)
    sys.exit(code)


class AviOrch(click.Group):
    """click's own usage errors in avi-orch's one-line format (exit 2), like every other error."""

    def main(self, *args: object, **kwargs: object) -> object:  # type: ignore[override]
        kwargs["standalone_mode"] = False
        kwargs.setdefault("prog_name", "avi-orch")  # also under python -m avi_orch.cli
        try:
            code = super().main(*args, **kwargs)  # type: ignore[arg-type]
        except click.exceptions.Abort:  # Ctrl-C or end of input at a prompt
            click.echo("\ninterrupted", err=True)
            sys.exit(130)
        except click.ClickException as exc:
            ctx = getattr(exc, "ctx", None)
            if type(exc).__name__ == "NoArgsIsHelpError" and ctx is not None:  # bare 'avi-orch': its help
                click.echo(ctx.get_help())
                sys.exit(0)
            where = f" (see '{ctx.command_path} --help')" if ctx is not None else ""
            text = " ".join(exc.format_message().split()).rstrip(".")  # one line, whatever click wrapped
            _fail(text[:1].lower() + text[1:] + where if text else type(exc).__name__, exc.exit_code)
        sys.exit(code if isinstance(code, int) else 0)


@click.group(cls=AviOrch, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(package_name="avi-orch")
@click.option("-v", "--verbose", is_flag=True, help="Show diagnostics (logging at DEBUG level).")
def main(verbose: bool) -> None:
    """Hierarchical RL by Abstract Value Iteration, with a job orchestrator and an artifact store."""
    setup_logging(verbose)


def _terminate(signum: int, frame: object) -> None:
    raise KeyboardInterrupt


def _execute(req: RunRequest, seed: int | None = None, algorithm: str | None = None) -> None:
    """Run a request to completion and print its evaluations (and R-AVI's certificate)."""
    try:
        if seed is not None:
            req.task = dataclasses.replace(req.task, seed=check_number(seed, "--seed", {"ge": 0}, whole=True))
        if algorithm is not None:
            supported = FAMILIES.get(req.task.family).algorithms
            if algorithm not in supported:
                raise TaskError(f"--algorithm: {req.task.family} tasks support {', '.join(supported)} only; "
                                f"use --algorithm {supported[0]}")
            req.task = dataclasses.replace(req.task, algorithm=algorithm)
    except TaskError as exc:
        _fail(str(exc))
    req.tty = sys.stdout.isatty()
    signal.signal(signal.SIGTERM, _terminate)
    try:
        req.store.clean_tmp()
        run, evaluations = execute_run(req, click.echo)
    except KeyboardInterrupt:
        name = req.name or "RUN"
        click.echo(f"\ninterrupted; resume with: avi-orch resume {name} --store {req.store.location}", err=True)
        sys.exit(130)
    except RunFailed as exc:
        click.echo(exc.detail, err=True)
        _fail(str(exc), 1)
    except (DiskFull, StoreUnavailable) as exc:  # a failed run, not bad input: the run is marked interrupted
        _fail(str(exc) + (f"; 'avi-orch resume {req.name or 'RUN'}' goes on from there"
                          if isinstance(exc, StoreUnavailable) else ""), 1)
    except (RunError, StoreError, TaskError) as exc:
        _fail(str(exc), _code(exc))
    except OSError as exc:  # outside the store's own methods (a run's lock, the scheduler's state file)
        where = exc.filename or req.store.root
        if exc.errno in (errno.EACCES, errno.EPERM, errno.EROFS):
            _fail(f"cannot write {where} ({exc.strerror}); check that {req.store.root} is a writable folder")
        _fail(f"the run stopped: {exc.strerror or exc} ({where}); "
              f"'avi-orch resume {req.name or 'RUN'} --store {req.store.location}' goes on from there", 1)
    click.echo("")
    if req.task.algorithm == "r-avi":
        plans = table(req.store, "plans", run=run)
        click.echo(bound_report(plans[plans.iteration == plans.iteration.max()],
                                req.task.regions.names[req.task.initial]))
        click.echo("")
    click.echo(format_table(evaluation_summary(evaluations)))


def _execution_options(f):
    f = click.option("--workers", type=int, help="Worker processes (default: one per core; 0 runs jobs inline).")(f)
    f = click.option("--dask", "dask", metavar="ADDRESS",
                     help="Run the jobs on a Dask cluster instead of a local pool: a scheduler address "
                          "(tcp://10.0.0.5:8786), its scheduler file (.json), or local[:N] for a LocalCluster of N "
                          "workers started here (with its dashboard). The store must be a folder every worker "
                          "shares, or a URL (docs/DISTRIBUTED.md).")(f)
    f = click.option("--job-timeout", type=float, help="Seconds after which a running job is killed and retried.")(f)
    f = click.option("--checkpoint-every", type=int, default=50, show_default=True,
                     help="ARS iterations between within-job checkpoints (0: none).")(f)
    f = click.option("--checkpoint-steps", type=int, default=10_000, show_default=True,
                     help="TD3 env steps between within-job checkpoints (0: none).")(f)
    f = click.option("--max-attempts", type=int, default=3, show_default=True,
                     help="Attempts per job before the run fails.")(f)
    f = click.option("--tensorboard", metavar="DIR",
                     help="Write TensorBoard scalars under DIR/<run> as jobs finish (tensorboard --logdir DIR).")(f)
    return f


EXECUTION_BOUNDS = {"workers": {"ge": 0, "le": 1024}, "job_timeout": {"gt": 0}, "checkpoint_every": {"ge": 0},
                    "checkpoint_steps": {"ge": 0}, "max_attempts": {"ge": 1, "le": 100}}


def _check_options(name: str | None, seed: int | None, execution: dict[str, object]) -> None:
    """Every option checked before anything is written (the store is opened after this)."""
    try:
        if name is not None:
            check_name(name, "--name")
        if seed is not None:
            check_number(seed, "--seed", {"ge": 0}, whole=True)
        for key, bounds in EXECUTION_BOUNDS.items():
            if execution.get(key) is not None:
                check_number(execution[key], "--" + key.replace("_", "-"), bounds, whole=key != "job_timeout")
    except TaskError as exc:
        _fail(str(exc))
    if execution.get("dask") is not None and (problem := check_dask(str(execution["dask"]))):
        _fail(problem)
    if execution.get("tensorboard") is not None:
        try:
            check_tensorboard(str(execution["tensorboard"]))
        except TrackingError as exc:
            _fail(str(exc))


def _store(path: str, create: bool = False, readonly: bool = False) -> ResultStore:
    """The store, or one line and exit: 2 for bad input, 1 for a failure (a full disk, a store that does
    not answer). ``readonly``: the command only reads, so a read-only store works."""
    try:
        return open_store(path, create=create, catalog=_catalog(), readonly=readonly)
    except StoreError as exc:
        _fail(str(exc), _code(exc))
    except OSError as exc:  # the store's folder itself cannot be made or read
        _fail(f"--store {path}: {exc.strerror or exc}")


def _flat(tree: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    """A nested settings dict as ``section.key`` -> value."""
    out: dict[str, Any] = {}
    for key, value in tree.items():
        if isinstance(value, dict):
            out.update(_flat(value, f"{prefix}{key}."))
        else:
            out[f"{prefix}{key}"] = value
    return out


def _task(task_file: str, overrides: tuple[str, ...] = ()) -> Task:
    """The task of TASK_FILE with its ``--set`` overrides applied, or one line and exit 2."""
    try:
        task = load_task(task_file)
        if overrides:
            task = task_from_dict(apply_overrides(task.document, list(overrides)), f"{task_file} with --set")
        return task
    except TaskError as exc:
        _fail(str(exc))


@main.command()
@click.argument("task_file", type=click.Path(dir_okay=False))
@store_option
@click.option("--name", help="Run name (default: the task's name). An existing run with this name resumes.")
@click.option("--seed", type=int, help="Override the task's seed.")
@click.option("--force", is_flag=True, help="Continue an existing run although its task file changed.")
@set_option
@_execution_options
def run(task_file: str, store_path: str, name: str | None, seed: int | None, force: bool, overrides: tuple[str, ...],
        **execution: object) -> None:
    """Run TASK_FILE with A-AVI (running it again resumes)."""
    task = _task(task_file, overrides)
    _check_options(name, seed, execution)
    before = None if is_remote(store_path) else contents(local_path(store_path))
    fresh = not is_remote(store_path) and not (before or set()) - {MARKER}
    try:
        _execute(RunRequest(task, _store(store_path, create=True), name, force=force, **execution), seed)
    except SystemExit as exc:
        if exc.code and fresh:  # refused before the run began (an unreachable --dask, say): no empty store left
            unmake(local_path(store_path), before)
        raise


# what ``resume --set`` may change: fields no finished job's identity depends on
RESUMABLE_SETTINGS = ("avi.rounds",)


@main.command()
@click.argument("run_name")
@store_option
@click.option("--set", "overrides", multiple=True, metavar="KEY=VALUE",
              help=f"Change the stored task where no finished job depends on it: {', '.join(RESUMABLE_SETTINGS)} "
                   "(e.g. --set avi.rounds=40 to go on for more rounds).")
@_execution_options
def resume(run_name: str, store_path: str, overrides: tuple[str, ...], **execution: object) -> None:
    """Resume RUN_NAME from the task stored with it."""
    _check_options(None, None, execution)
    store = _store(store_path)
    info = store.run_info(run_name)
    if info is None:
        _fail(f"no run named {run_name!r} in {store_path}; see 'avi-orch runs'")
    try:
        task = parse_task(info["task"], f"{run_name}/task.toml")
    except TaskError as exc:
        _fail(f"run {run_name!r}: its stored task no longer parses ({exc})")
    if overrides:
        try:
            changed = task_from_dict(apply_overrides(task.document, list(overrides)), f"{run_name} with --set")
        except TaskError as exc:
            _fail(str(exc))
        before, after = _flat(task.resolved()), _flat(changed.resolved())
        identity = sorted(k for k in before.keys() | after.keys()
                          if before.get(k) != after.get(k) and k not in RESUMABLE_SETTINGS)
        if identity:
            _fail(f"--set {identity[0]}: it would change what run {run_name!r}'s finished jobs computed; resume "
                  f"changes only {', '.join(RESUMABLE_SETTINGS)} (start a new run with 'avi-orch run TASK --set "
                  f"{identity[0]}=... --name NEW')")
        task = changed
        store.update_run_task(run_name, task.content_hash(), task.seed, task.source_text)
    try:
        origin = catalog_json(info["options_from"], f"run {run_name}'s options_from", store.location) \
            if info["options_from"] else {}
    except StoreError as exc:
        _fail(str(exc), _code(exc))
    _execute(RunRequest(task, store, run_name, options_from=origin.get("run"), **execution), info["seed"],
             origin.get("algorithm"))


@main.command()
@click.argument("task_file", type=click.Path(dir_okay=False))
@click.option("--options-from", "options_from", required=True, metavar="RUN",
              help="Reuse the final options of this run (a store lookup: nothing is copied or retrained).")
@store_option
@click.option("--name", help="Run name (default: <task>-from-<RUN>).")
@click.option("--algorithm", type=click.Choice(["r-avi", "a-avi"]), default="r-avi", show_default=True,
              help="r-avi: plan with bounds, no training; a-avi: fine-tune the options on the new task.")
@click.option("--force", is_flag=True, help="Continue an existing run although its task file changed.")
@set_option
@_execution_options
def plan(task_file: str, options_from: str, store_path: str, name: str | None, algorithm: str, force: bool,
         overrides: tuple[str, ...], **execution: object) -> None:
    """Re-plan TASK_FILE with the options learned by another run."""
    task = _task(task_file, overrides)
    _check_options(name, None, execution)
    _execute(RunRequest(task, _store(store_path), name, force=force, options_from=options_from, **execution),
             algorithm=algorithm)


@main.command()
@click.argument("run_name")
@store_option
@click.option("--watch", is_flag=True, help="Show the status again every --every seconds until the run stops.")
@click.option("--every", type=click.FloatRange(min=0.5, max=3600), default=5.0, show_default=True,
              help="Seconds between two looks with --watch.")
def status(run_name: str, store_path: str, watch: bool, every: float) -> None:
    """Rounds done and jobs done, running, failed and pending for RUN_NAME."""
    while True:
        try:
            store = _store(store_path, readonly=True)
            try:
                report, running = run_status(store, run_name), store.run_info(run_name)["status"] == "running"
            finally:
                store.close()
        except (StoreError, RunError) as exc:
            _fail(str(exc), _code(exc))
        if watch and sys.stdout.isatty():
            click.clear()
        click.echo(report)
        if not (watch and running):
            return
        click.echo(f"(watching: again in {every:g} s; Ctrl-C stops)\n")
        try:
            time.sleep(every)
        except KeyboardInterrupt:
            sys.exit(130)


@main.command()
@store_option
@click.option("--yes", is_flag=True, help="Really delete (the default is a dry run that only lists).")
@click.option("--replays", is_flag=True,
              help="Also remove TD3 replay buffers superseded by a newer round of the same run and edge "
                   "(their jobs stay done; only re-running an earlier round would need them).")
def gc(store_path: str, yes: bool, replays: bool) -> None:
    """Remove artifacts that no run references (a dry run unless --yes)."""
    from avi_orch.store.fsck import gc_refusal

    store = _store(store_path)
    try:
        with gc_lock(store):
            if problem := gc_refusal(store):
                _fail(problem)
            _collect_garbage(store, yes, replays)
    except (RunError, StoreError) as exc:
        _fail(str(exc), _code(exc))


def _collect_garbage(store: ResultStore, yes: bool, replays: bool) -> None:
    orphans = store.unreferenced()
    stale = store.superseded(prunable_kinds()) if replays else orphans.iloc[:0]
    for key in [*orphans.key, *stale.key]:  # every path checked before anything is deleted
        ref = store.ref(key)
        if ref is not None and ref.format != PRUNED:
            payload_path(store.root, ref)
    for row in [*orphans.itertuples(), *stale.itertuples()]:
        click.echo(f"{row.kind:12} {row.key}  {row.bytes:>10,} B  {row.path}")
    total = int(orphans["bytes"].sum() + stale["bytes"].sum())
    what = f"{len(orphans)} unreferenced artifacts"
    if replays:
        what += f" and {len(stale)} superseded replay buffers"
    if yes:
        store.delete(orphans["key"].tolist())
        store.prune(stale["key"].tolist())
        click.echo(f"removed {what} ({total:,} bytes)")
    else:
        click.echo(f"{what} ({total:,} bytes); run with --yes to remove them")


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
        store = open_store(store_path, catalog=_catalog(), readonly=True)
        if run_name and store.run_info(run_name) is None:
            _fail(f"no run named {run_name!r} in {store_path}; see 'avi-orch runs'")
        df = store.table(table_name, run=run_name)
        if task_name is not None and "run" in df:
            runs_of = store.table("runs")
            df = df[df.run.isin(runs_of.loc[runs_of.task == task_name, "run"])]
        if iteration is not None:  # the A-AVI round: "round" where a table has both (training)
            column = next((c for c in ("round", "iteration") if c in df), None)
            if column is None:
                _fail(f"--iteration: the {table_name} table has no rounds; leave --iteration out")
            df = df[df[column] == iteration]
    except StoreError as exc:
        _fail(str(exc), _code(exc))
    click.echo(format_table(df, fmt, limit))


@main.command()
@click.argument("run_name")
@store_option
@click.option("--to", "to_dir", required=True, type=click.Path(file_okay=False), help="Folder to write into.")
def export(run_name: str, store_path: str, to_dir: str) -> None:
    """Write RUN_NAME's tables as plain Parquet files (read them with pandas.read_parquet)."""
    try:
        store = open_store(store_path, catalog=_catalog(), readonly=True)
        if store.run_info(run_name) is None:
            _fail(f"no run named {run_name!r} in {store_path}; see 'avi-orch runs'")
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
        _fail(str(exc), _code(exc))
    except OSError as exc:
        _fail(f"--to {to_dir}: cannot write there ({exc.strerror})")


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
        data = plot_curves(_store(store_path), list(runs_), output, x_axis, y_axis, bands)
    except (StoreError, ValueError) as exc:
        _fail(str(exc), _code(exc))
    except OSError as exc:
        _fail(f"-o {output}: cannot write the figure ({exc.strerror})")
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
        drawn = show_map(_store(store_path), run_name, output, iteration, trajectories)
    except (StoreError, ValueError) as exc:
        _fail(str(exc), _code(exc))
    except OSError as exc:
        _fail(f"-o {output}: cannot write the map ({exc.strerror})")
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
        store = _store(store_path)
        if store.run_info(run_name) is None:
            _fail(f"no run named {run_name!r} in {store_path}; see 'avi-orch runs'")
        policy = Run(store, run_name).policy(round_)
        frames, reached = episode_frames(policy, episodes, seed)
        write_video(frames, output, fps)
    except (TaskError, RunError, VideoError, StoreError, NotImplementedError) as exc:
        _fail(str(exc), _code(exc))
    except OSError as exc:
        _fail(f"-o {output}: cannot write the video ({exc.strerror})")
    click.echo(f"wrote {output}: round {policy.round}, {episodes} episode{'s' * (episodes != 1)}, "
               f"{len(frames)} frames, goal reached in {reached}; plan {' -> '.join(policy.path)}")


MAX_SEEDS = 10_000  # a sweep's runs each get a thread, a lock and a catalog connection


def _seeds(text: str) -> list[int]:
    """``0-9`` or ``0,3,5`` (or both): distinct seeds in order; one ``TaskError`` line for anything else."""
    out: list[int] = []
    fix = "give seeds like 0-9 or 0,3,5"
    for part in text.split(","):
        part = part.strip()
        if not part:
            continue
        lo_text, dash, hi_text = part.partition("-")
        if not (lo_text.isdigit() and (not dash or hi_text.isdigit())):
            raise TaskError(f"--seeds {text!r}: {part!r} is not a seed or a range of seeds; {fix}")
        lo, hi = int(lo_text), int(hi_text) if dash else int(lo_text)
        if hi < lo:
            raise TaskError(f"--seeds {text!r}: the range {part} runs backwards; write it low to high, {hi}-{lo}")
        if hi > INT64_MAX or hi - lo + 1 + len(out) > MAX_SEEDS:
            raise TaskError(f"--seeds {text!r}: at most {MAX_SEEDS:,} seeds (and each below 2**63) in one sweep; "
                            "split it into several sweeps")
        out += [seed for seed in range(lo, hi + 1) if seed not in out]
    if not out:
        raise TaskError(f"--seeds {text!r}: no seeds; {fix}")
    return out


@main.command()
@click.argument("task_file", type=click.Path(dir_okay=False))
@store_option
@click.option("--seeds", default="0", show_default=True, help="Seeds, e.g. 0-9 or 0,3,5.")
@click.option("--set", "overrides", multiple=True, metavar="KEY=VALUE",
              help="Override a task field, e.g. --set learner.iterations=100 (repeatable).")
@click.option("--workers", type=int, help="Worker processes shared by all runs (default: one per core).")
def sweep(task_file: str, store_path: str, seeds: str, overrides: tuple[str, ...], workers: int | None) -> None:
    """Run TASK_FILE for several seeds (and overrides) at once; the runs' jobs interleave on one pool."""
    base = _task(task_file)
    try:
        seed_list = _seeds(seeds)
        tasks = sweep_tasks(base, seed_list, list(overrides), task_file)
        for run_name, _ in tasks:  # a run name is a folder name: checked before the store is made
            check_name(run_name, "the sweep's run name (the task's name, the --set suffix and the seed)")
        if workers is not None:
            check_number(workers, "--workers", {"ge": 1, "le": 1024}, whole=True)  # the runs share one pool
    except TaskError as exc:
        _fail(str(exc))
    _store(store_path, create=True).close()  # one line for a file, a link or a foreign folder as --store
    n_workers = default_workers() if workers is None else workers
    executor = process_pool(n_workers)
    click.echo(f"sweep: {len(tasks)} runs of {base.name} on {n_workers} workers, store {store_path}")
    try:
        status = run_sweep(tasks, store_path, executor, click.echo, _catalog())
    except KeyboardInterrupt:
        terminate_workers(executor)
        click.echo("interrupted; re-run the same sweep command to resume", err=True)
        sys.exit(130)
    finally:
        executor.shutdown(wait=False, cancel_futures=True)
    for run_name, state in status.items():
        click.echo(f"{run_name}: {state}")
    _sweep_summary(store_path, list(status))
    if any(state != "done" for state in status.values()):
        sys.exit(1)


def _sweep_summary(store_path: str, runs_: list[str]) -> None:
    """Per round, the mean ± std over the sweep's runs of success, return and samples (from the store's
    evaluations table: ``avi-orch results --format csv`` gives the same rows)."""
    try:
        store = open_store(store_path, catalog=_catalog(), readonly=True)
        try:
            ev = store.table("evaluations")
        finally:
            store.close()
    except StoreError:
        return  # the runs' own lines above already said what happened
    ev = ev[ev.run.isin(runs_)]
    if ev.empty:
        return

    def spread(x: pd.Series) -> str:
        return f"{x.mean():.3f} ± {x.std(ddof=0):.3f}"

    rows = [{"round": int(r), "runs": len(g), "success": spread(g.success_rate), "return": spread(g.discounted_return),
             "samples": f"{g.samples.mean():,.0f}"} for r, g in ev.groupby("iteration")]
    click.echo(f"mean ± std over the {ev.run.nunique()} runs:")
    click.echo(format_table(pd.DataFrame(rows)))


@main.command()
@store_option
def runs(store_path: str) -> None:
    """List the runs in the store."""
    store = _store(store_path, readonly=True)
    try:
        click.echo(format_table(store.table("runs")))
    except StoreError as exc:
        _fail(str(exc), _code(exc))


@main.command()
@click.argument("task_file", type=click.Path(dir_okay=False))
@set_option
@click.option("--resolved", is_flag=True, help="Print every resolved setting (defaults included) as TOML.")
@click.option("--conformance", is_flag=True,
              help="Also run the conformance kit (avi_orch.testing) on the task's family and learner; it runs by "
                   "itself when either is a plug-in.")
def check(task_file: str, overrides: tuple[str, ...], resolved: bool, conformance: bool) -> None:
    """Validate TASK_FILE and print its regions and edges."""
    task = _task(task_file, overrides)
    if resolved:
        click.echo(tomli_w.dumps(_toml_ready(task.resolved())), nl=False)
        return
    names = task.regions.names
    click.echo(f"{task.name}: {len(names)} regions, {sum(map(len, task.edges))} options; "
               f"initial {names[task.initial]}, goal {names[task.goal]}")
    for q, out in enumerate(task.edges):
        click.echo(f"  {names[q]} -> {', '.join(names[t] for t in out) or '(sink)'}")
    plug_ins = [kind for kind, registry in ((task.family, FAMILIES), (task.learner_kind, LEARNERS))
                if not registry.module_of(kind).startswith("avi_orch.")]
    if conformance or plug_ins:
        _conformance(task)


def _conformance(task: Task) -> None:
    """The conformance kit on the task's family and (for option learners) its learner, one line each."""
    from avi_orch.testing import ConformanceError, check_family, check_learner

    checks = [("family", task.family, check_family)]
    if task.algorithm not in WHOLE_TASK:
        checks.append(("learner", task.learner_kind, check_learner))
    for what, kind, check_one in checks:
        try:
            done = check_one(kind, task)
        except ConformanceError as exc:
            _fail(f"conformance of {what} {kind!r}: {exc}")
        except Exception as exc:  # the plug-in's own code failed inside a member: said in one line
            where = traceback.extract_tb(exc.__traceback__)[-1]
            first = str(exc).splitlines()[0] if str(exc) else ""
            _fail(f"conformance of {what} {kind!r}: {type(exc).__name__}: {first} "
                  f"(at {Path(where.filename).name}:{where.lineno})")
        click.echo(f"conformance: {what} {kind} ok ({', '.join(done)})")


def _toml_ready(value: object) -> object:
    """``value`` with what TOML cannot hold made writable: None as the empty string, tuples as lists."""
    if isinstance(value, dict):
        return {str(k): _toml_ready(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_toml_ready(v) for v in value]
    return "" if value is None else value


@main.command()
@store_option
@click.option("--rebuild", is_flag=True,
              help="Rebuild the catalog from the payloads' manifests (each payload verified first; damaged ones "
                   "are quarantined); the old catalog is kept as catalog.sqlite.damaged-<time>.")
@click.option("--yes", is_flag=True,
              help="Repair: quarantine damaged payloads, forget missing ones, remove orphans and stale temporary "
                   "files (the default only reports).")
def fsck(store_path: str, rebuild: bool, yes: bool) -> None:
    """Check every payload against its size and checksum; report missing and damaged payloads, orphans,
    lost catalog rows and stale temporary files (exit 1 while problems remain)."""
    from avi_orch.store import fsck as store_fsck

    try:
        catalog = _catalog()
        report = store_fsck.rebuild(store_path, yes, catalog) if rebuild else store_fsck.check(store_path, yes,
                                                                                              catalog)
    except StoreError as exc:
        _fail(str(exc), _code(exc))
    except OSError as exc:  # a folder it may not read
        _fail(f"--store {store_path}: {exc.strerror or exc}{f' ({exc.filename})' if exc.filename else ''}")
    click.echo(report.text())
    sys.exit(0 if report.clean else 1)


# Commands that run no jobs leave without the interpreter's teardown once all is written and flushed:
# there pyarrow's thread pool can abort a finished process ("terminate called without an active
# exception", exit -6; apache/arrow#34314). Commands that run jobs exit normally, so their pools end cleanly.
QUICK = frozenset({"runs", "status", "results", "export", "gc", "fsck", "check", "plot", "show"})


def entry() -> NoReturn:
    """The ``avi-orch`` console script (``main`` is the click group, for ``CliRunner`` and embedding)."""
    try:
        main()
        code: object = 0
    except SystemExit as exc:
        code = exc.code
    status = code if isinstance(code, int) else 0 if code is None else 1
    if next((a for a in sys.argv[1:] if not a.startswith("-")), None) in QUICK:
        logging.shutdown()
        try:
            sys.stdout.flush()
            sys.stderr.flush()
        except BrokenPipeError:  # `avi-orch results | head`: the reader has all it wanted
            pass
        os._exit(status)
    sys.exit(status)


if __name__ == "__main__":
    entry()
