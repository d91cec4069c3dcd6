"""What every command shares: the click group, the ``--store``/``--set``/execution options, the
one-line error exit, and running a request to its printed evaluations."""

from __future__ import annotations

import dataclasses
import errno
import signal
import sys
from typing import Any, NoReturn

import click

from avi_orch.config import check_name, check_number
from avi_orch.dask_executor import check_dask
from avi_orch.executors import interrupt
from avi_orch.families import FAMILIES
from avi_orch.progress import setup_logging
from avi_orch.reports import bound_report, evaluation_summary, format_table
from avi_orch.runs import (
    RunError,
    RunFailed,
    RunRequest,
    execute_run,
)
from avi_orch.store import DiskFull, StoreError, StoreUnavailable
from avi_orch.tables import ResultStore, open_store, table
from avi_orch.task import Task, TaskError, apply_overrides, load_task, task_from_dict
from avi_orch.tracking import TrackingError, check_results_data, check_tensorboard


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


def catalog_dir() -> str | None:
    ctx = click.get_current_context(silent=True)
    return ctx.meta.get("avi_orch.catalog") if ctx is not None else None


def exit_code(exc: BaseException) -> int:
    """Exit status: 1 for a failure the user did not cause (a full disk, a store outage), 2 for bad input."""
    return 1 if isinstance(exc, (DiskFull, StoreUnavailable)) else 2


def fail(message: str, code: int = 2) -> NoReturn:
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
            fail(text[:1].lower() + text[1:] + where if text else type(exc).__name__, exc.exit_code)
        sys.exit(code if isinstance(code, int) else 0)


@click.group(cls=AviOrch, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(package_name="avi-orch")
@click.option("-v", "--verbose", is_flag=True, help="Show diagnostics (logging at DEBUG level).")
def main(verbose: bool) -> None:
    """Hierarchical RL by Abstract Value Iteration, with a job orchestrator and an artifact store."""
    setup_logging(verbose)


def execute(req: RunRequest, seed: int | None = None, algorithm: str | None = None) -> None:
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
        fail(str(exc))
    req.tty = sys.stdout.isatty()
    for signum in (signal.SIGTERM, signal.SIGINT):  # both stop the run as Ctrl-C does (executors.interrupt)
        signal.signal(signum, interrupt)
    try:
        req.store.clean_tmp()
        run, evaluations = execute_run(req, click.echo)
    except KeyboardInterrupt:
        name = req.name or "RUN"
        click.echo(f"\ninterrupted; resume with: avi-orch resume {name} --store {req.store.location}", err=True)
        sys.exit(130)
    except RunFailed as exc:
        click.echo(exc.detail, err=True)
        fail(str(exc), 1)
    except (DiskFull, StoreUnavailable) as exc:  # a failed run, not bad input: the run is marked interrupted
        fail(str(exc) + (f"; 'avi-orch resume {req.name or 'RUN'}' goes on from there"
                          if isinstance(exc, StoreUnavailable) else ""), 1)
    except (RunError, StoreError, TaskError) as exc:
        fail(str(exc), exit_code(exc))
    except OSError as exc:  # outside the store's own methods (a run's lock, the scheduler's state file)
        where = exc.filename or req.store.root
        if exc.errno in (errno.EACCES, errno.EPERM, errno.EROFS):
            fail(f"cannot write {where} ({exc.strerror}); check that {req.store.root} is a writable folder")
        about = f" ({exc.filename})" if exc.filename else ""  # a socket's error names no file of the store
        fail(f"the run stopped: {exc.strerror or exc}{about}; "
              f"'avi-orch resume {req.name or 'RUN'} --store {req.store.location}' goes on from there", 1)
    click.echo("")
    if req.task.algorithm == "r-avi":
        plans = table(req.store, "plans", run=run)
        click.echo(bound_report(plans[plans.iteration == plans.iteration.max()],
                                req.task.regions.names[req.task.initial]))
        click.echo("")
    click.echo(format_table(evaluation_summary(evaluations)))


def execution_options(f):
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
    f = click.option("--results-data", metavar="DIR",
                     help="Export the run's tables into the experiment folder DIR after each round and at the end "
                          "(e.g. docs/results/data/my-experiment; redraw with bench/redraw.py).")(f)
    return f


EXECUTION_BOUNDS = {"workers": {"ge": 0, "le": 1024}, "job_timeout": {"gt": 0}, "checkpoint_every": {"ge": 0},
                    "checkpoint_steps": {"ge": 0}, "max_attempts": {"ge": 1, "le": 100}}


def check_options(name: str | None, seed: int | None, execution: dict[str, object]) -> None:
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
        fail(str(exc))
    if execution.get("dask") is not None and (problem := check_dask(str(execution["dask"]))):
        fail(problem)
    try:
        if execution.get("tensorboard") is not None:
            check_tensorboard(str(execution["tensorboard"]))
        if execution.get("results_data") is not None:
            check_results_data(str(execution["results_data"]))
    except TrackingError as exc:
        fail(str(exc))


def cli_store(path: str, create: bool = False, readonly: bool = False) -> ResultStore:
    """The store, or one line and exit: 2 for bad input, 1 for a failure (a full disk, a store that does
    not answer). ``readonly``: the command only reads, so a read-only store works."""
    try:
        return open_store(path, create=create, catalog=catalog_dir(), readonly=readonly)
    except StoreError as exc:
        fail(str(exc), exit_code(exc))
    except OSError as exc:  # the store's folder itself cannot be made or read
        fail(f"--store {path}: {exc.strerror or exc}")


def flat_fields(tree: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    """A nested settings dict as ``section.key`` -> value."""
    out: dict[str, Any] = {}
    for key, value in tree.items():
        if isinstance(value, dict):
            out.update(flat_fields(value, f"{prefix}{key}."))
        else:
            out[f"{prefix}{key}"] = value
    return out


def cli_task(task_file: str, overrides: tuple[str, ...] = ()) -> Task:
    """The task of TASK_FILE with its ``--set`` overrides applied, or one line and exit 2."""
    try:
        task = load_task(task_file)
        if overrides:
            task = task_from_dict(apply_overrides(task.document, list(overrides)), f"{task_file} with --set")
        return task
    except TaskError as exc:
        fail(str(exc))


