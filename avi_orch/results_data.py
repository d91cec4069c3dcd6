"""Results as data: a store's runs exported as small CSV tables that live in the repository, and the
figures and summary tables redrawn from them without the store (docs/RESULTS.md, "Results as data").

An experiment's folder (``docs/results/data/<experiment>/``) holds

* ``evaluations.csv``: the evaluations table (docs/TABLES.md) of its runs, with each run's task,
  algorithm and seed; one row per run and round (``iteration``);
* ``training.csv``: the training table summarised per run, round and edge (ARS iterations or TD3
  episodes, samples, the last and best success, the last distance, their means over the last
  ``RECENT`` rows), never per iteration, with the ADP's estimate of the option that round where there
  is one (``p_reach``: P̂ of entering the target, discounted by steps; ``estimate_success``);
* ``runs.csv``: run, task, seed, algorithm, status, task_hash, created, options_from;
* ``meta.json``: per run, the code that exported it (git commit, dirty tree, date, machine); per
  task, its resolved settings and stored TOML text; and the figures the experiment draws.

No payload (policies, replay buffers, distributions) is exported. Exporting merges: a run exported
again replaces its own rows and every other run's rows stay, so seeds run on different machines add
up in one folder. Rows are sorted and floats written with ``FLOAT_FORMAT``, so exporting the same
runs again gives byte-identical CSVs; every file is written to a temporary file and renamed.
"""

from __future__ import annotations

import datetime as dt
import fcntl
import itertools
import json
import os
import platform
import subprocess
import tempfile
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from avi_orch.store import Store
from avi_orch.tables import table

FLOAT_FORMAT = "%.12g"  # 12 significant digits: compact, and a CSV read back writes the same bytes
KEYS = {"evaluations": ["run", "iteration"], "training": ["run", "round", "edge"], "runs": ["run"]}
FIRST = {  # leading columns of each file, in this order; the others follow sorted by name
    "evaluations": ["run", "task", "algorithm", "seed", "iteration", "samples", "success_rate",
                    "discounted_return", "wall_seconds"],
    "training": ["run", "round", "edge", "iterations", "episodes", "samples", "success_last", "success_best",
                 "distance_last", "success_recent", "distance_recent", "p_reach", "estimate_success"],
    "runs": ["run", "task", "seed", "algorithm", "status", "task_hash", "created", "options_from"],
}
RECENT = 50  # the training rows (TD3 episodes, ARS iterations) that ``*_recent`` average: the report's window
STRINGS = ["run", "task", "algorithm", "edge", "plan", "status", "task_hash", "created", "options_from"]
DEFAULT_FIGURES: list[dict[str, str]] = [
    {"file": f"{{experiment}}-{y}{'-minutes' if x == 'minutes' else ''}.png", "x": x, "y": y}
    for x in ("samples", "minutes") for y in ("success", "return")]


def select_runs(store: Store, patterns: Iterable[str]) -> list[str]:
    """Run names: each pattern is a run's name, or a glob (``nine-rooms-*``) over the store's runs."""
    from fnmatch import fnmatchcase

    names = table(store, "runs").run.tolist()
    chosen: list[str] = []
    for pattern in patterns:
        hits = [n for n in names if fnmatchcase(n, pattern)] if any(c in pattern for c in "*?[") else \
            [pattern] if pattern in names else []
        if not hits:
            raise ValueError(f"no run matches {pattern!r}; see 'avi-orch runs'")
        chosen += [h for h in hits if h not in chosen]
    return chosen


def _task_of(text: str, run: str) -> Any:
    from avi_orch.task import parse_task

    return parse_task(text, f"{run}/task.toml")


def store_tables(store: Store, runs: list[str]) -> dict[str, pd.DataFrame]:
    """The three tables of ``runs`` as they are exported (before sorting and formatting)."""
    all_runs = table(store, "runs").set_index("run")
    infos = {}
    for run in runs:
        info = store.run_info(run)
        if info is None:
            raise ValueError(f"no run named {run!r}; see 'avi-orch runs'")
        infos[run] = info
    tasks = {run: _task_of(info["task"], run) for run, info in infos.items()}
    runs_df = pd.DataFrame([{
        "run": run, "task": info["task_name"], "seed": int(info["seed"]), "algorithm": tasks[run].algorithm,
        "status": info["status"], "task_hash": info["task_hash"], "created": str(all_runs.loc[run, "created"]),
        "options_from": json.loads(info["options_from"])["run"] if info["options_from"] else ""}
        for run, info in infos.items()])
    ev = table(store, "evaluations")
    ev = ev[ev.run.isin(runs)].copy()
    by_run = runs_df.set_index("run")
    for col in ("task", "algorithm", "seed"):
        ev[col] = ev.run.map(by_run[col])
    training = table(store, "training")
    summary = training_summary(training[training.run.isin(runs)])
    adp = table(store, "adp")
    return {"evaluations": ev, "training": with_estimates(summary, adp[adp.run.isin(runs)]), "runs": runs_df}


def training_summary(training: pd.DataFrame) -> pd.DataFrame:
    """Per run, round and edge: ARS ``iterations`` or TD3 ``episodes`` (rows of the training table),
    ``samples`` (ARS samples or TD3 steps, summed over the round's chunks), the last and the best
    ``success`` and the last ``distance`` (where the learner records them)."""
    if training.empty or "edge" not in training:
        return pd.DataFrame(columns=FIRST["training"])
    chunk = "chunk" if "chunk" in training else None
    rows = []
    for (run, rnd, edge), g in training.groupby(["run", "round", "edge"], sort=True):
        row: dict[str, Any] = {"run": run, "round": int(rnd), "edge": edge}
        ars = "iteration" in g and g["iteration"].notna().any()
        g = g[g["iteration"].notna()] if ars else g
        row["iterations" if ars else "episodes"] = len(g)
        count = "samples" if ars else "steps"
        if count in g:
            parts = g.groupby(chunk)[count].max() if chunk and g[chunk].notna().any() else g[count].iloc[-1:]
            row["samples"] = int(parts.sum())
        order = [c for c in (chunk, "iteration" if ars else "episode") if c and c in g]
        g = g.sort_values(order) if order else g
        last, recent = g.iloc[-1], g.tail(RECENT)
        if "success" in g:
            row["success_last"], row["success_best"] = float(last["success"]), float(g["success"].max())
            row["success_recent"] = float(recent["success"].mean())
        if "distance" in g:
            row["distance_last"], row["distance_recent"] = float(last["distance"]), float(recent["distance"].mean())
        rows.append(row)
    return pd.DataFrame(rows)


def with_estimates(summary: pd.DataFrame, adp: pd.DataFrame) -> pd.DataFrame:
    """``summary`` with each option's ADP estimate of its round (A-AVI's ``adp`` table): ``p_reach``, the
    P̂ of its target (discounted by steps), and ``estimate_success``, its success in those rollouts."""
    if summary.empty or adp.empty or "probability" not in adp or adp.probability.isna().all():
        return summary
    reach = adp.assign(p_reach=adp.probability.where(adp.successor == adp.target, 0.0),
                       edge=adp.source + "->" + adp.target, round=adp.iteration.astype(int),
                       estimate_success=adp["success"] if "success" in adp else np.nan)
    per_option = reach.groupby(["run", "round", "edge"], sort=False).agg(
        p_reach=("p_reach", "sum"), estimate_success=("estimate_success", "first")).reset_index()
    return summary.merge(per_option, on=["run", "round", "edge"], how="left")


def _ordered(df: pd.DataFrame, name: str) -> pd.DataFrame:
    first = [c for c in FIRST[name] if c in df]
    df = df[first + sorted(c for c in df if c not in first)]
    return df.sort_values(KEYS[name], kind="mergesort").reset_index(drop=True)


def _read_csv(path: Path) -> pd.DataFrame:
    if not path.exists():
        return pd.DataFrame()
    head = pd.read_csv(path, nrows=0).columns
    return pd.read_csv(path, dtype={c: str for c in STRINGS if c in head}, keep_default_na=False,
                       na_values={c: [""] for c in head if c not in STRINGS})


def read_experiment(folder: str | Path) -> dict[str, Any]:
    """An experiment folder's tables (``evaluations``, ``training``, ``runs``) and its ``meta``."""
    folder = Path(folder)
    out: dict[str, Any] = {name: _read_csv(folder / f"{name}.csv") for name in KEYS}
    meta = folder / "meta.json"
    out["meta"] = json.loads(meta.read_text()) if meta.exists() else {}
    return out


def _write_atomic(path: Path, text: str) -> None:
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w", newline="") as f:
            f.write(text)
        os.chmod(tmp, 0o644)  # mkstemp makes it private; these files are the repository's
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _csv_text(df: pd.DataFrame) -> str:
    return df.to_csv(index=False, float_format=FLOAT_FORMAT, lineterminator="\n")


def code_version(repo: str | Path) -> dict[str, Any]:
    """The code that exports: ``git rev-parse HEAD`` of ``repo``, whether its tree is dirty, the date
    and the machine."""
    def git(*args: str) -> str | None:
        try:
            return subprocess.run(["git", "-C", str(repo), *args], capture_output=True, text=True, check=True,
                                  timeout=30).stdout.strip()
        except (OSError, subprocess.SubprocessError):
            return None
    status = git("status", "--porcelain", "--untracked-files=no")
    return {"commit": git("rev-parse", "HEAD"), "dirty": None if status is None else bool(status),
            "date": dt.datetime.now(dt.UTC).strftime("%Y-%m-%dT%H:%M:%SZ"), "nproc": os.cpu_count(),
            "platform": platform.platform(), "python": platform.python_version()}


def _jsonable(value: Any) -> Any:
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    return value


def check_experiment_folder(folder: str | Path, kind: str = "export") -> None:
    """``ValueError`` (one line) unless ``folder`` can take an export (``kind`` "export") or a replay
    (``"replay"``, ``export_replay``): absent, empty, or an experiment's folder of that kind (it has
    meta.json) whose tables read back. A file, a symbolic link or a folder of other files (a home
    directory, a source tree) is refused, since an export writes its tables there."""
    folder = Path(folder)
    _check_layout(folder)
    if (folder / "meta.json").is_file():
        _check_kind(folder, read_checked(folder)["meta"], kind)


def _check_kind(folder: Path, meta: dict[str, Any], kind: str) -> None:
    """One kind to a folder: an export would replace a replay's rows with the recorded ones, a replay
    the run's own rows with replayed ones."""
    if meta and meta.get("kind", "export") != kind:
        held = "a replay (bench/option_clock.py)" if kind == "export" else "an export of runs"
        raise ValueError(f"{folder} holds {held}, not {'an export' if kind == 'export' else 'a replay'}; "
                         "give a folder of its own")


def _check_layout(folder: Path) -> None:
    """``check_experiment_folder`` without reading the tables."""
    if folder.is_symlink():
        raise ValueError(f"{folder} is a symbolic link; give the experiment's folder itself")
    if not folder.exists():
        return
    if not folder.is_dir():
        raise ValueError(f"{folder} is a file; give an experiment's folder")
    if not (folder / "meta.json").is_file() and any(folder.iterdir()):
        raise ValueError(f"{folder} holds other files and no meta.json, so it is no experiment's folder; "
                         "give a new folder or an experiment's")


def read_checked(folder: Path) -> dict[str, Any]:
    """``read_experiment``, or one ``ValueError`` line saying the folder's tables do not read back."""
    try:
        return read_experiment(folder)
    except (OSError, ValueError, UnicodeDecodeError) as exc:
        raise ValueError(f"{folder}: its tables do not read back ({exc}); move the folder aside or repair "
                         "it from git") from None


def export(store: Store, runs: list[str], folder: str | Path, experiment: str | None = None,
           figures: list[dict[str, Any]] | None = None, repo: str | Path | None = None) -> Path:
    """Export ``runs`` of ``store`` into ``folder`` (the experiment's folder, made if missing), merged
    with what it holds: rows of ``runs`` are replaced, other runs' rows kept. ``figures``: the figure
    list of meta.json (kept as it is when None; ``DEFAULT_FIGURES`` in a new folder). ``repo``: the
    checkout whose commit is recorded (default: this package's)."""
    if not runs:
        raise ValueError("no runs to export")
    folder = Path(folder)
    _check_layout(folder)  # the tables are read once, under the lock
    folder.mkdir(parents=True, exist_ok=True)
    new = store_tables(store, runs)
    with _folder_locked(folder):
        _merge(store, runs, new, folder, experiment or folder.name, figures, repo)
    return folder


@contextmanager
def _folder_locked(folder: Path) -> Iterator[None]:
    """The experiment folder to one export at a time: a blocking flock on the folder itself (no lock file
    is left in the repository), so the runs of a sweep, or two processes, exporting into one folder
    merge one after another instead of dropping each other's rows."""
    fd = os.open(folder, os.O_RDONLY | os.O_DIRECTORY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)  # and with it the lock


def _merge(store: Store, runs: list[str], new: dict[str, pd.DataFrame], folder: Path, experiment: str,
           figures: list[dict[str, Any]] | None, repo: str | Path | None) -> None:
    old = read_checked(folder)
    _check_kind(folder, old["meta"], "export")
    for name in KEYS:
        kept = old[name][~old[name].run.isin(runs)] if len(old[name]) else old[name]
        frames = [f for f in (kept, new[name]) if len(f)]
        merged = pd.concat(frames, ignore_index=True) if frames else new[name]
        _write_atomic(folder / f"{name}.csv", _csv_text(_ordered(merged, name)))
    meta = old["meta"] or {"experiment": experiment, "figures": DEFAULT_FIGURES, "exports": {}, "tasks": {}}
    meta["experiment"] = experiment
    if figures is not None:
        meta["figures"] = figures
    version = code_version(repo or Path(__file__).resolve().parents[1])
    for run in runs:
        info = store.run_info(run)
        assert info is not None
        task = _task_of(info["task"], run)
        settings = {k: v for k, v in task.resolved().items() if k != "seed"}
        meta["exports"][run] = version
        entry = {"settings": _jsonable(settings), "toml": info["task"]}
        same = meta["tasks"].get(task.name)
        if same is not None and same["settings"] != entry["settings"]:  # another budget: keep both
            meta["tasks"][f"{task.name}@{info['task_hash']}"] = entry
        else:
            meta["tasks"][task.name] = entry
    meta["exports"] = dict(sorted(meta["exports"].items()))
    meta["tasks"] = dict(sorted(meta["tasks"].items()))
    _write_atomic(folder / "meta.json", json.dumps(meta, indent=1, sort_keys=False) + "\n")


REPLAY_FIGURES: list[dict[str, str]] = [f for f in DEFAULT_FIGURES if f["y"] == "success"]


def export_replay(evaluations: pd.DataFrame, folder: str | Path, replayed: dict[str, Any],
                  version: dict[str, Any] | None = None) -> Path:
    """A replay of recorded runs' evaluations (``bench/option_clock.py``) as an experiment folder that
    ``redraw`` and a figure's ``"with"`` read like any other: ``evaluations`` holds the store's rows of
    the replayed rounds with ``success_rate`` as replayed and ``task`` naming the replay; the rows of
    its runs replace theirs, other runs' rows are kept. ``replayed`` (what was replayed, from which
    store) goes into meta.json's ``exports``, beside the code that replayed it: ``version``, taken when
    the replay began (``code_version``; default: this package's checkout now)."""
    runs = sorted(set(evaluations.run))
    if not runs:
        raise ValueError("no replayed rounds to export")
    folder = Path(folder)
    _check_layout(folder)
    folder.mkdir(parents=True, exist_ok=True)
    with _folder_locked(folder):
        old = read_checked(folder)
        _check_kind(folder, old["meta"], "replay")
        ev = old["evaluations"]
        kept = ev[~ev.run.isin(runs)] if len(ev) else ev
        merged = pd.concat([f for f in (kept, evaluations) if len(f)], ignore_index=True)
        _write_atomic(folder / "evaluations.csv", _csv_text(_ordered(merged, "evaluations")))
        meta = old["meta"] or {"experiment": folder.name, "kind": "replay", "figures": REPLAY_FIGURES, "exports": {}}
        version = version or code_version(Path(__file__).resolve().parents[1])
        for run in runs:
            meta["exports"][run] = {**version, **_jsonable(replayed)}
        meta["exports"] = dict(sorted(meta["exports"].items()))
        _write_atomic(folder / "meta.json", json.dumps(meta, indent=1, sort_keys=False) + "\n")
    return folder


def labelled(data: dict[str, Any]) -> pd.DataFrame:
    """The experiment's evaluations with a ``task`` column that names each curve: the task, and for a
    transfer run (options from another run) the task with ``(R-AVI, reused options)``."""
    ev = data["evaluations"].copy()
    runs = data["runs"].set_index("run") if len(data["runs"]) else pd.DataFrame()
    transfer = ev.run.map(runs["options_from"]).fillna("") != "" if len(runs) else pd.Series(False, index=ev.index)
    ev["task"] = ev["task"].where(~transfer, ev["task"] + " (R-AVI, reused options)")
    return ev


def summary(ev: pd.DataFrame, threshold: float = 0.9) -> pd.DataFrame:
    """Per curve (``task``): seeds, the final success (each run's last round) mean ± std, and the mean
    samples at which a run first reached ``threshold`` success, with how many runs did."""
    rows = []
    for task, g in ev.groupby("task", sort=False):
        g = g.sort_values(["run", "iteration"])
        final = g.groupby("run").success_rate.last()
        reached = g[g.success_rate >= threshold].groupby("run").samples.min()
        rows.append({"method": task, "seeds": int(g.run.nunique()),
                     "final success (mean ± std)": f"{final.mean():.3f} ± {final.std(ddof=0):.3f}",
                     f"samples to success ≥ {threshold:g} (mean, n reached)":
                         f"{reached.mean():,.0f} ({len(reached)}/{len(final)})" if len(reached)
                         else f"— (0/{len(final)})"})
    return pd.DataFrame(rows)


def run_settings(data: dict[str, Any], run: str) -> dict[str, Any]:
    """The resolved settings ``run`` was exported with (meta.json's ``tasks``, under the task's name or,
    where the folder holds another budget of it, ``name@task_hash``); {} for a replay."""
    runs = data["runs"]
    row = runs[runs.run == run] if len(runs) else runs
    if row.empty:
        return {}
    task, task_hash = str(row.task.iloc[0]), str(row.task_hash.iloc[0])
    tasks = data["meta"].get("tasks", {})
    entry = tasks.get(f"{task}@{task_hash}", tasks.get(task, {}))
    return dict(entry.get("settings", {}))


def run_table(folder: str | Path, threshold: float = 0.8) -> pd.DataFrame:
    """One row per run of an experiment folder, from its CSVs: the method (algorithm, the final task's
    clock, the stop rule), the rounds and samples run, the best success, the first round at which the
    success reached ``threshold`` (its samples and wall seconds), and the limiting option: the plan's
    option of lowest estimated success (``estimate_success``; in folders exported before it, the
    recent training success) in the last round below ``threshold``, ties to the one that ended
    farthest from its target. A replay's runs are labelled with the clock they were replayed under,
    name the run they replay (``replay_of``) and have no options of their own; ``family`` is the
    task's family where the run's settings give it."""
    data = read_checked(Path(folder))
    ev, tr, meta = data["evaluations"], data["training"], data["meta"]
    missing = [c for c in ("run", "task", "iteration", "samples", "success_rate", "wall_seconds") if c not in ev]
    if missing and len(ev.columns):
        raise ValueError(f"{folder}: evaluations.csv lacks {', '.join(missing)}; it is not an export of "
                         "bench/export_results.py (repair it from git or export it again)")
    replay = meta.get("kind") == "replay"
    rows = []
    for run, g in ev.groupby("run", sort=True):
        g = g.sort_values("iteration")
        settings = run_settings(data, str(run))
        avi, evaluation = settings.get("avi", {}), settings.get("evaluation", {})
        export = meta.get("exports", {}).get(run, {}) if replay else {}
        if replay:
            clock = export.get("clock")
        else:  # exported before `evaluation.clock` (9ef56d2): the episode's; no settings at all: unknown
            clock = evaluation.get("clock", "episode") if settings else None
        algorithm = str(g.algorithm.iloc[0]) if "algorithm" in g and g.algorithm.notna().any() else "a-avi"
        hierarchical = algorithm in ("a-avi", "r-avi") or replay
        best = g.loc[g.success_rate.idxmax()]
        hit = g[g.success_rate >= threshold]
        below = g[g.iteration < hit.iteration.iloc[0]] if len(hit) else g
        row: dict[str, Any] = {
            "experiment": Path(folder).name, "run": run, "task": g.task.iloc[0],
            "family": settings.get("family"), "replay_of": export.get("replay_of"),
            "algorithm": algorithm + (" (replay)" if replay else ""),
            "seed": int(g.seed.iloc[0]) if "seed" in g and g.seed.notna().any() else None,
            "clock": clock if hierarchical else None,
            "stop_rule": (f"{avi.get('stop_scope', 'option')} {avi['stop_success']:g}, "
                          f"{avi.get('reallocate_order', 'plan')} first")
            if hierarchical and "stop_success" in avi else None,
            "rounds": len(g), "samples": int(g.samples.iloc[-1]),
            "best_success": float(best.success_rate), "best_round": int(best.iteration),
            "round_to_threshold": int(hit.iteration.iloc[0]) if len(hit) else None,
            "samples_to_threshold": int(hit.samples.iloc[0]) if len(hit) else None,
            "wall_to_threshold": float(hit.wall_seconds.iloc[0]) if len(hit) else None,
            "limiting_option": None, "limiting_success": None, "limiting_measure": None}
        if hierarchical and len(below) and len(tr) and "plan" in below:
            last = below.iloc[-1]
            plan = str(last.plan).split(" -> ")
            options = tr[(tr.run == run) & (tr["round"] == last.iteration)
                         & tr.edge.isin([f"{a}->{b}" for a, b in itertools.pairwise(plan)])]
            measure = next((c for c in ("estimate_success", "success_recent", "success_last")
                            if c in options and options[c].notna().any()), None)
            if measure is not None:  # ties (all at 0.00 early on) go to the option that ended farthest away
                by = [measure, *[c for c in ("distance_recent", "distance_last") if c in options][:1]]
                weakest = options.sort_values(by, ascending=[True, False][:len(by)], kind="mergesort").iloc[0]
                row |= {"limiting_option": str(weakest.edge).replace("->", " → "),
                        "limiting_success": float(weakest[measure]),
                        "limiting_measure": "estimated" if measure == "estimate_success" else "training"}
        rows.append(row)
    return pd.DataFrame(rows)


def check_figure(folder: Path, fig: Any) -> None:
    """A meta.json figure entry that ``redraw`` can draw, or one ``ValueError`` line naming the field."""
    from avi_orch.figures import BANDS, X_LABELS, Y_COLUMNS

    where = f"{folder / 'meta.json'}: figure {fig.get('file') if isinstance(fig, dict) else fig!r}"
    if not isinstance(fig, dict) or not isinstance(fig.get("file"), str):
        raise ValueError(f"{where}: give each figure as an object with a \"file\" name")
    for field, allowed, default in (("kind", (None, "runs", "transfer"), None), ("x", tuple(X_LABELS), "samples"),
                                    ("y", tuple(Y_COLUMNS), "success"), ("bands", tuple(BANDS), "std")):
        if fig.get(field, default) not in allowed:
            names = ", ".join(repr(a) for a in allowed if a is not None)
            raise ValueError(f"{where}: {field} {fig[field]!r} is not one of {names}")
    others = fig.get("with", [])
    if not isinstance(others, list) or not all(isinstance(o, str) and o and "/" not in o and "\\" not in o
                                               and not o.startswith(".") for o in others):
        raise ValueError(f"{where}: with must be a list of the names of experiment folders beside {folder.name}")
    for other in others:
        if not (folder.parent / other / "evaluations.csv").is_file():
            raise ValueError(f"{where}: with {other!r}: no experiment there ({folder.parent / other} has no "
                             "evaluations.csv)")


def redraw(folder: str | Path, out: str | Path) -> tuple[list[Path], pd.DataFrame]:
    """The figures meta.json lists for the experiment in ``folder``, written to ``out``, and its
    summary table. A figure is ``{"file", "x": samples|minutes, "y": success|return, "bands"}`` (the
    mean over seeds), ``{"file", "kind": "runs", "x", "y"}`` (one line per run) or ``{"file", "kind":
    "transfer"}`` (learning runs against transfer runs); ``{experiment}`` in a file name is the
    experiment's name. A curve figure's ``"with": [EXPERIMENT, ...]`` draws the curves of those
    experiments (folders beside this one) in it too, e.g. the baselines beside A-AVI; the summary
    table is this experiment's own."""
    from avi_orch.figures import draw_runs, draw_transfer, plot_curves_of, transfer_of

    folder, out = Path(folder), Path(out)
    out.mkdir(parents=True, exist_ok=True)
    data = read_experiment(folder)
    if data["evaluations"].empty:
        raise ValueError(f"{folder}: no evaluations.csv rows")
    experiment = data["meta"].get("experiment", folder.name)
    ev = labelled(data)
    written = []
    for fig in data["meta"].get("figures", DEFAULT_FIGURES):
        check_figure(folder, fig)
        png = out / fig["file"].format(experiment=experiment)
        bands = fig.get("bands", "std")
        if fig.get("kind") == "transfer":
            transfer = ev.task.str.endswith("(R-AVI, reused options)")
            learning, moved = ev[~transfer], ev[transfer]
            draw_transfer(transfer_of(learning, moved, bands), png, learning.run.nunique(), moved.run.nunique())
        else:
            drawn = pd.concat([ev] + [labelled(read_experiment(folder.parent / o)) for o in fig.get("with", [])],
                              ignore_index=True)
            if fig.get("kind") == "runs":
                draw_runs(drawn, png, fig.get("x", "samples"), fig.get("y", "success"))
            else:
                plot_curves_of(drawn, png, fig.get("x", "samples"), fig.get("y", "success"), bands)
        written.append(png)
    return written, summary(ev)
