"""Commands that check tasks and look after a store: gc, check, fsck."""

from __future__ import annotations

import sys
import traceback
from pathlib import Path

import click
import tomli_w

from avi_orch.cli.common import (
    catalog_dir,
    cli_store,
    cli_task,
    exit_code,
    fail,
    main,
    set_option,
    store_option,
)
from avi_orch.families import FAMILIES
from avi_orch.learners import LEARNERS
from avi_orch.runs import (
    RunError,
    gc_lock,
    prunable_kinds,
)
from avi_orch.store import PRUNED, StoreError
from avi_orch.store.payloads import payload_path
from avi_orch.tables import ResultStore
from avi_orch.task import WHOLE_TASK, Task


@main.command()
@store_option
@click.option("--yes", is_flag=True, help="Really delete (the default is a dry run that only lists).")
@click.option("--replays", is_flag=True,
              help="Also remove TD3 replay buffers superseded by a newer round of the same run and edge "
                   "(their jobs stay done; only re-running an earlier round would need them).")
def gc(store_path: str, yes: bool, replays: bool) -> None:
    """Remove artifacts that no run references (a dry run unless --yes)."""
    from avi_orch.store.fsck import gc_refusal

    store = cli_store(store_path)
    try:
        with gc_lock(store):
            if problem := gc_refusal(store):
                fail(problem)
            _collect_garbage(store, yes, replays)
    except (RunError, StoreError) as exc:
        fail(str(exc), exit_code(exc))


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
@click.argument("task_file", type=click.Path(dir_okay=False))
@set_option
@click.option("--resolved", is_flag=True, help="Print every resolved setting (defaults included) as TOML.")
@click.option("--conformance", is_flag=True,
              help="Also run the conformance kit (avi_orch.testing) on the task's family and learner; it runs by "
                   "itself when either is a plug-in.")
def check(task_file: str, overrides: tuple[str, ...], resolved: bool, conformance: bool) -> None:
    """Validate TASK_FILE and print its regions and edges."""
    task = cli_task(task_file, overrides)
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
            fail(f"conformance of {what} {kind!r}: {exc}")
        except Exception as exc:  # the plug-in's own code failed inside a member: said in one line
            where = traceback.extract_tb(exc.__traceback__)[-1]
            first = str(exc).splitlines()[0] if str(exc) else ""
            fail(f"conformance of {what} {kind!r}: {type(exc).__name__}: {first} "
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
    from avi_orch.store import rebuild as store_rebuild

    try:
        catalog = catalog_dir()
        report = store_rebuild.rebuild(store_path, yes, catalog) if rebuild else store_fsck.check(store_path, yes,
                                                                                              catalog)
    except StoreError as exc:
        fail(str(exc), exit_code(exc))
    except OSError as exc:  # a folder it may not read
        fail(f"--store {store_path}: {exc.strerror or exc}{f' ({exc.filename})' if exc.filename else ''}")
    click.echo(report.text())
    sys.exit(0 if report.clean else 1)


