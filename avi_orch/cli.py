"""The ``avi-orch`` command line (click)."""

from __future__ import annotations

import dataclasses
import json
import signal
import sys
from pathlib import Path

import click

from avi_orch.pipeline import (
    AAVI,
    RunError,
    default_run_name,
    final_options,
    fit_options,
    prepare_run,
    progress_printer,
    run_lock,
    run_status,
    run_sweep,
)
from avi_orch.reports import bound_report, evaluation_summary, format_table
from avi_orch.scheduler import (
    DaskExecutor,
    InlineExecutor,
    JobFailed,
    Scheduler,
    default_workers,
    process_pool,
    terminate_workers,
)
from avi_orch.store import Store, StoreError, open_store
from avi_orch.task import TaskError, apply_overrides, load_task, parse_task

store_option = click.option("--store", "store_path", default="artifacts", show_default=True,
                            type=click.Path(file_okay=False), help="Artifact store folder.")


def _fail(message: str) -> None:
    click.echo(f"avi-orch: error: {message}", err=True)
    sys.exit(2)


@click.group()
@click.version_option(package_name="avi-orch")
def main() -> None:
    """Hierarchical RL by Abstract Value Iteration, with a job orchestrator and an artifact store."""


def _terminate(signum: int, frame: object) -> None:
    raise KeyboardInterrupt


def _execute(task_text: str, origin: str, store_path: str, name: str | None, workers: int | None, seed: int | None,
             force: bool, job_timeout: float | None = None, checkpoint_every: int = 50, max_attempts: int = 3,
             options_from: str | None = None, algorithm: str | None = None,
             dask_address: str | None = None, checkpoint_steps: int = 10_000) -> None:
    """Run a task (A-AVI or R-AVI from scratch, or a transfer from another run's options) to completion."""
    try:
        task = parse_task(task_text, origin)
    except TaskError as exc:
        _fail(str(exc))
    if seed is not None:
        task = dataclasses.replace(task, seed=seed)
    if algorithm is not None:
        if task.maze and algorithm == "r-avi":
            _fail("--algorithm: the ant mazes support a-avi only (R-AVI's bounds are for the rooms); "
                  "use --algorithm a-avi")
        task = dataclasses.replace(task, algorithm=algorithm)
    store = Store(store_path)
    store.clean_tmp()
    policies: list[str] | None = None
    distribution = None
    if options_from is not None:
        try:
            available, distribution, source = final_options(store, options_from)
            task, policies = fit_options(task, source, available, options_from, click.echo)
        except RunError as exc:
            _fail(str(exc))
    run = name or (f"{task.name}-from-{options_from}" if options_from else default_run_name(task))
    n_workers = default_workers() if workers is None else workers
    if dask_address:
        factory = lambda: DaskExecutor(dask_address)  # noqa: E731
    elif n_workers == 0:
        factory = InlineExecutor
    else:
        factory = lambda: process_pool(n_workers)  # noqa: E731
    signal.signal(signal.SIGTERM, _terminate)
    origin_note = json.dumps({"run": options_from, "algorithm": task.algorithm}) if options_from else None
    try:
        with run_lock(store, run):
            offset = prepare_run(store, task, run, force, origin_note)
            what = (f"transfer from {options_from} with {task.algorithm}" if options_from
                    else f"{task.algorithm}, {task.avi.rounds} rounds")
            click.echo(f"run {run}: task {task.name}, seed {task.seed}, {sum(map(len, task.edges))} options, "
                       f"{what}, {('dask ' + dask_address) if dask_address else (n_workers or 'inline')} "
                       f"workers, store {store.root}"
                       + (" (resuming)" if offset else ""))
            scheduler = Scheduler(store, run, factory, clock_offset=offset,
                                  on_event=progress_printer(click.echo, sys.stdout.isatty()),
                                  job_timeout=job_timeout, checkpoint_every=checkpoint_every,
                                  checkpoint_steps=checkpoint_steps,
                                  max_attempts=max_attempts)
            pipeline = AAVI(task, store, scheduler, click.echo)
            try:
                if options_from and task.algorithm == "r-avi":
                    assert policies is not None
                    table = pipeline.plan_only(policies, distribution)
                else:
                    table = pipeline.run(policies, distribution)
            except KeyboardInterrupt:
                scheduler.close(cancel=True)
                store.set_status(run, "interrupted")
                click.echo(f"\ninterrupted; resume with: avi-orch resume {run} --store {store.root}", err=True)
                sys.exit(130)
            except JobFailed as exc:
                scheduler.close(cancel=True)
                store.set_status(run, "failed")
                click.echo(exc.error, err=True)
                _fail(str(exc))
            scheduler.close()
            store.set_status(run, "done")
    except (RunError, StoreError) as exc:
        _fail(str(exc))
    click.echo("")
    if task.algorithm == "r-avi":
        plans = store.table("plans", run=run)
        click.echo(bound_report(plans[plans.iteration == plans.iteration.max()], task.regions.names[task.initial]))
        click.echo("")
    click.echo(format_table(evaluation_summary(table)))


def _execution_options(f):
    f = click.option("--workers", type=int, help="Worker processes (default: one per core; 0 runs jobs inline).")(f)
    f = click.option("--dask", "dask_address", metavar="ADDRESS",
                     help="Run the jobs on this Dask scheduler (e.g. tcp://10.0.0.5:8786) instead of a local pool; "
                          "the store must be on a filesystem all Dask workers share.")(f)
    f = click.option("--job-timeout", type=float, help="Seconds after which a running job is killed and retried.")(f)
    f = click.option("--checkpoint-every", type=int, default=50, show_default=True,
                     help="ARS iterations between within-job checkpoints (0: none).")(f)
    f = click.option("--checkpoint-steps", type=int, default=10_000, show_default=True,
                     help="TD3 env steps between within-job checkpoints (0: none).")(f)
    f = click.option("--max-attempts", type=int, default=3, show_default=True,
                     help="Attempts per job before the run fails.")(f)
    return f


@main.command()
@click.argument("task_file", type=click.Path(dir_okay=False))
@store_option
@click.option("--name", help="Run name (default: the task's name). An existing run with this name resumes.")
@click.option("--seed", type=int, help="Override the task's seed.")
@click.option("--force", is_flag=True, help="Continue an existing run although its task file changed.")
@_execution_options
def run(task_file: str, store_path: str, name: str | None, workers: int | None, seed: int | None,
        force: bool, job_timeout: float | None, checkpoint_every: int, checkpoint_steps: int, max_attempts: int,
        dask_address: str | None) -> None:
    """Run TASK_FILE with A-AVI (running it again resumes)."""
    try:
        load_task(task_file)
    except TaskError as exc:
        _fail(str(exc))
    _execute(Path(task_file).read_text(), task_file, store_path, name, workers, seed, force, job_timeout,
             checkpoint_every, max_attempts, dask_address=dask_address, checkpoint_steps=checkpoint_steps)


@main.command()
@click.argument("run_name")
@store_option
@_execution_options
def resume(run_name: str, store_path: str, workers: int | None, job_timeout: float | None, checkpoint_every: int,
           checkpoint_steps: int, max_attempts: int, dask_address: str | None) -> None:
    """Resume RUN_NAME from the task stored with it."""
    try:
        store = open_store(store_path)
    except StoreError as exc:
        _fail(str(exc))
    info = store.run_info(run_name)
    if info is None:
        _fail(f"no run named {run_name!r} in {store_path}; see 'avi-orch runs'")
    origin = json.loads(info["options_from"]) if info["options_from"] else {}
    _execute(info["task"], f"{run_name}/task.toml", store_path, run_name, workers, info["seed"], False,
             job_timeout, checkpoint_every, max_attempts, origin.get("run"), origin.get("algorithm"), dask_address,
             checkpoint_steps)


@main.command()
@click.argument("task_file", type=click.Path(dir_okay=False))
@click.option("--options-from", "options_from", required=True, metavar="RUN",
              help="Reuse the final options of this run (a store lookup: nothing is copied or retrained).")
@store_option
@click.option("--name", help="Run name (default: <task>-from-<RUN>).")
@click.option("--algorithm", type=click.Choice(["r-avi", "a-avi"]), default="r-avi", show_default=True,
              help="r-avi: plan with bounds, no training; a-avi: fine-tune the options on the new task.")
@click.option("--force", is_flag=True, help="Continue an existing run although its task file changed.")
@_execution_options
def plan(task_file: str, options_from: str, store_path: str, name: str | None, algorithm: str, force: bool,
         workers: int | None, job_timeout: float | None, checkpoint_every: int, checkpoint_steps: int,
         max_attempts: int, dask_address: str | None) -> None:
    """Re-plan TASK_FILE with the options learned by another run."""
    try:
        load_task(task_file)
        open_store(store_path)
    except (TaskError, StoreError) as exc:
        _fail(str(exc))
    _execute(Path(task_file).read_text(), task_file, store_path, name, workers, None, force, job_timeout,
             checkpoint_every, max_attempts, options_from, algorithm, dask_address, checkpoint_steps)


@main.command()
@click.argument("run_name")
@store_option
def status(run_name: str, store_path: str) -> None:
    """Rounds done and jobs done, running, failed and pending for RUN_NAME."""
    try:
        store = open_store(store_path)
        report = run_status(store, run_name)
    except (StoreError, RunError) as exc:
        _fail(str(exc))
    click.echo(report)


@main.command()
@store_option
@click.option("--yes", is_flag=True, help="Really delete (the default is a dry run that only lists).")
@click.option("--replays", is_flag=True,
              help="Also remove TD3 replay buffers superseded by a newer round of the same run and edge "
                   "(their jobs stay done; only re-running an earlier round would need them).")
def gc(store_path: str, yes: bool, replays: bool) -> None:
    """Remove artifacts that no run references (a dry run unless --yes)."""
    try:
        store = open_store(store_path)
    except StoreError as exc:
        _fail(str(exc))
    orphans = store.unreferenced()
    stale = store.stale_replays() if replays else orphans.iloc[:0]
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
              type=click.Choice(list(Store.TABLES)), help="Which table.")
@click.option("--task", "task_name", help="Only runs of this task.")
@click.option("--iteration", type=int, help="Only this round.")
@click.option("--format", "fmt", default="table", show_default=True, type=click.Choice(["table", "csv", "json"]))
def results(run_name: str | None, store_path: str, table_name: str, task_name: str | None, iteration: int | None,
            fmt: str) -> None:
    """Print a results table (of RUN_NAME, or of every run)."""
    try:
        store = open_store(store_path)
        if run_name and store.run_info(run_name) is None:
            _fail(f"no run named {run_name!r} in {store_path}; see 'avi-orch runs'")
        df = store.table(table_name, run=run_name)
        if task_name is not None and "run" in df:
            runs_of = store.table("runs")
            df = df[df.run.isin(runs_of.loc[runs_of.task == task_name, "run"])]
        if iteration is not None:
            column = "iteration" if "iteration" in df else "round"
            df = df[df[column] == iteration]
    except StoreError as exc:
        _fail(str(exc))
    click.echo(format_table(df, fmt))


@main.command()
@click.argument("run_name")
@store_option
@click.option("--to", "to_dir", required=True, type=click.Path(file_okay=False), help="Folder to write into.")
def export(run_name: str, store_path: str, to_dir: str) -> None:
    """Write RUN_NAME's tables as plain Parquet files (read them with pandas.read_parquet)."""
    try:
        store = open_store(store_path)
        if store.run_info(run_name) is None:
            _fail(f"no run named {run_name!r} in {store_path}; see 'avi-orch runs'")
        out = Path(to_dir)
        out.mkdir(parents=True, exist_ok=True)
        for name in Store.TABLES:
            df = store.table(name, run=run_name) if name != "runs" else store.table("runs")
            if name == "runs":
                df = df[df.run == run_name]
            tmp = out / f".{name}.parquet.tmp"
            df.to_parquet(tmp, index=False)
            tmp.replace(out / f"{name}.parquet")
            click.echo(f"{out / (name + '.parquet')}: {len(df)} rows")
    except StoreError as exc:
        _fail(str(exc))


@main.command()
@click.argument("runs_", metavar="RUN...", nargs=-1, required=True)
@store_option
@click.option("--x", "x_axis", type=click.Choice(["samples", "minutes"]), default="samples", show_default=True)
@click.option("--y", "y_axis", type=click.Choice(["success", "return"]), default="success", show_default=True)
@click.option("-o", "--output", required=True, type=click.Path(dir_okay=False), help="PNG file to write.")
def plot(runs_: tuple[str, ...], store_path: str, x_axis: str, y_axis: str, output: str) -> None:
    """Learning curves of RUN... (runs of one task are averaged, with a mean ± std band)."""
    from avi_orch.figures import plot_curves

    try:
        data = plot_curves(open_store(store_path), list(runs_), output, x_axis, y_axis)
    except (StoreError, ValueError) as exc:
        _fail(str(exc))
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
        drawn = show_map(open_store(store_path), run_name, output, iteration, trajectories)
    except (StoreError, ValueError) as exc:
        _fail(str(exc))
    click.echo(f"wrote {output}: round {drawn['iteration']}, plan "
               + " -> ".join([e[0] for e in drawn["plan_edges"]] + [drawn["plan_edges"][-1][1]]
                             if drawn["plan_edges"] else ["(none)"]))


def _seeds(text: str) -> list[int]:
    out: list[int] = []
    for part in text.split(","):
        if "-" in part:
            lo, hi = part.split("-", 1)
            out += list(range(int(lo), int(hi) + 1))
        elif part.strip():
            out.append(int(part))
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
    try:
        seed_list = _seeds(seeds)
    except ValueError:
        _fail(f"--seeds {seeds!r}: give seeds like 0-9 or 0,3,5")
    try:
        text = apply_overrides(Path(task_file).read_text(), list(overrides)) if overrides \
            else Path(task_file).read_text()
        base = parse_task(text, task_file)
    except TaskError as exc:
        _fail(str(exc))
    suffix = "".join(f"-{o.split('=')[0].split('.')[-1]}{o.split('=', 1)[1]}" for o in overrides)
    tasks = []
    for seed in seed_list:
        seeded = text.replace(f"seed = {base.seed}\n", f"seed = {seed}\n", 1) if f"seed = {base.seed}\n" in text \
            else f"seed = {seed}\n" + text
        task = parse_task(seeded, task_file)
        tasks.append((f"{task.name}{suffix}-seed{seed}", task))
    n_workers = default_workers() if workers is None else workers
    executor = process_pool(n_workers)
    click.echo(f"sweep: {len(tasks)} runs of {base.name} on {n_workers} workers, store {store_path}")
    try:
        status = run_sweep(tasks, store_path, executor, click.echo)
    except KeyboardInterrupt:
        terminate_workers(executor)
        click.echo("interrupted; re-run the same sweep command to resume", err=True)
        sys.exit(130)
    finally:
        executor.shutdown(wait=False, cancel_futures=True)
    for run_name, state in status.items():
        click.echo(f"{run_name}: {state}")
    if any(state != "done" for state in status.values()):
        sys.exit(1)


@main.command()
@store_option
def runs(store_path: str) -> None:
    """List the runs in the store."""
    try:
        store = open_store(store_path)
    except StoreError as exc:
        _fail(str(exc))
    click.echo(format_table(store.table("runs")))


@main.command()
@click.argument("task_file", type=click.Path(dir_okay=False))
def check(task_file: str) -> None:
    """Validate TASK_FILE and print its regions and edges."""
    try:
        task = load_task(task_file)
    except TaskError as exc:
        _fail(str(exc))
    names = task.regions.names
    click.echo(f"{task.name}: {len(names)} regions, {sum(map(len, task.edges))} options; "
               f"initial {names[task.initial]}, goal {names[task.goal]}")
    for q, out in enumerate(task.edges):
        click.echo(f"  {names[q]} -> {', '.join(names[t] for t in out) or '(sink)'}")


if __name__ == "__main__":
    main()
