"""Commands that run jobs or report on runs: run, resume, plan, status, sweep, runs."""

from __future__ import annotations

import sys
import time

import click
import pandas as pd

from avi_orch.cli.common import (
    catalog_dir,
    check_options,
    cli_store,
    cli_task,
    execute,
    execution_options,
    exit_code,
    fail,
    flat_fields,
    main,
    set_option,
    store_option,
)
from avi_orch.config import INT64_MAX, check_name, check_number
from avi_orch.executors import default_workers, process_pool, terminate_workers
from avi_orch.progress import counted
from avi_orch.reports import format_table
from avi_orch.runs import (
    RunError,
    RunRequest,
    run_status,
    run_sweep,
    sweep_tasks,
)
from avi_orch.store import StoreError
from avi_orch.store.health import catalog_json
from avi_orch.store.layout import MARKER, contents, unmake
from avi_orch.store.objects import is_remote, local_path
from avi_orch.tables import open_store
from avi_orch.task import TaskError, apply_overrides, parse_task, task_from_dict
from avi_orch.tracking import TrackingError, check_results_data


@main.command()
@click.argument("task_file", type=click.Path(dir_okay=False))
@store_option
@click.option("--name", help="Run name (default: the task's name). An existing run with this name resumes.")
@click.option("--seed", type=int, help="Override the task's seed.")
@click.option("--force", is_flag=True, help="Continue an existing run although its task file changed.")
@set_option
@execution_options
def run(task_file: str, store_path: str, name: str | None, seed: int | None, force: bool, overrides: tuple[str, ...],
        **execution: object) -> None:
    """Run TASK_FILE with A-AVI (running it again resumes)."""
    task = cli_task(task_file, overrides)
    check_options(name, seed, execution)
    before = None if is_remote(store_path) else contents(local_path(store_path))
    fresh = not is_remote(store_path) and not (before or set()) - {MARKER}
    try:
        execute(RunRequest(task, cli_store(store_path, create=True), name, force=force, **execution), seed)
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
@execution_options
def resume(run_name: str, store_path: str, overrides: tuple[str, ...], **execution: object) -> None:
    """Resume RUN_NAME from the task stored with it."""
    check_options(None, None, execution)
    store = cli_store(store_path)
    info = store.run_info(run_name)
    if info is None:
        fail(f"no run named {run_name!r} in {store_path}; see 'avi-orch runs'")
    try:
        task = parse_task(info["task"], f"{run_name}/task.toml")
    except TaskError as exc:
        fail(f"run {run_name!r}: its stored task no longer parses ({exc})")
    if overrides:
        try:
            changed = task_from_dict(apply_overrides(task.document, list(overrides)), f"{run_name} with --set")
        except TaskError as exc:
            fail(str(exc))
        before, after = flat_fields(task.resolved()), flat_fields(changed.resolved())
        identity = sorted(k for k in before.keys() | after.keys()
                          if before.get(k) != after.get(k) and k not in RESUMABLE_SETTINGS)
        if identity:
            fail(f"--set {identity[0]}: it would change what run {run_name!r}'s finished jobs computed; resume "
                  f"changes only {', '.join(RESUMABLE_SETTINGS)} (start a new run with 'avi-orch run TASK --set "
                  f"{identity[0]}=... --name NEW')")
        task = changed
        store.update_run_task(run_name, task.content_hash(), task.seed, task.source_text)
    try:
        origin = catalog_json(info["options_from"], f"run {run_name}'s options_from", store.location) \
            if info["options_from"] else {}
    except StoreError as exc:
        fail(str(exc), exit_code(exc))
    execute(RunRequest(task, store, run_name, options_from=origin.get("run"), **execution), info["seed"],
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
@execution_options
def plan(task_file: str, options_from: str, store_path: str, name: str | None, algorithm: str, force: bool,
         overrides: tuple[str, ...], **execution: object) -> None:
    """Re-plan TASK_FILE with the options learned by another run."""
    task = cli_task(task_file, overrides)
    check_options(name, None, execution)
    execute(RunRequest(task, cli_store(store_path), name, force=force, options_from=options_from, **execution),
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
            store = cli_store(store_path, readonly=True)
            try:
                report, running = run_status(store, run_name), store.run_info(run_name)["status"] == "running"
            finally:
                store.close()
        except (StoreError, RunError) as exc:
            fail(str(exc), exit_code(exc))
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


MAX_SEEDS = 10_000  # a sweep's runs each get a thread, a lock and a catalog connection


def parse_seeds(text: str) -> list[int]:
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
@click.option("--results-data", metavar="DIR",
              help="Export every run's tables into the experiment folder DIR after each round and at its end.")
def sweep(task_file: str, store_path: str, seeds: str, overrides: tuple[str, ...], workers: int | None,
          results_data: str | None) -> None:
    """Run TASK_FILE for several seeds (and overrides) at once; the runs' jobs interleave on one pool."""
    base = cli_task(task_file)
    try:
        seed_list = parse_seeds(seeds)
        tasks = sweep_tasks(base, seed_list, list(overrides), task_file)
        for run_name, _ in tasks:  # a run name is a folder name: checked before the store is made
            check_name(run_name, "the sweep's run name (the task's name, the --set suffix and the seed)")
        if workers is not None:
            check_number(workers, "--workers", {"ge": 1, "le": 1024}, whole=True)  # the runs share one pool
        if results_data is not None:
            check_results_data(results_data)
    except (TaskError, TrackingError) as exc:
        fail(str(exc))
    cli_store(store_path, create=True).close()  # one line for a file, a link or a foreign folder as --store
    n_workers = default_workers() if workers is None else workers
    executor = process_pool(n_workers)
    click.echo(f"sweep: {len(tasks)} runs of {base.name} on {counted(n_workers, 'worker')}, "
               f"store {store_path}")
    try:
        status = run_sweep(tasks, store_path, executor, click.echo, catalog_dir(), results_data)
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
        store = open_store(store_path, catalog=catalog_dir(), readonly=True)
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
    store = cli_store(store_path, readonly=True)
    try:
        click.echo(format_table(store.table("runs")))
    except StoreError as exc:
        fail(str(exc), exit_code(exc))


