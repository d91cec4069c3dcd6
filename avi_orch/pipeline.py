"""The A-AVI pipeline (facts §4): rounds of train → estimate → plan → collect → evaluate.

Each stage is a batch of jobs handed to the ``Scheduler``; each job's key is
computed from its config and its inputs' keys before it runs, so a job whose
output already exists in the store is skipped. That one rule gives resume
(re-running a run redoes nothing finished), sharing between runs and option
reuse across tasks.
"""

from __future__ import annotations

import fcntl
import os
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import asdict
from typing import Any

import pandas as pd

from avi_orch.scheduler import Outcome, Scheduler
from avi_orch.stages import JobSpec, companion_key, option_name
from avi_orch.store import Store, StoreError, artifact_key
from avi_orch.task import Task

Echo = Callable[[str], None]
KINDS = ("train", "estimate", "plan", "collect", "evaluate")


class RunError(RuntimeError):
    """A run cannot start or resume as asked."""


@contextmanager
def run_lock(store: Store, run: str) -> Iterator[None]:
    """One coordinator per run: a second ``avi-orch run`` on the same run is refused."""
    path = store.root / "runs" / run / "lock"
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w") as f:
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise RunError(f"run {run!r} is already running in another process (lock {path}); "
                           "wait for it or pick another --name") from None
        f.write(str(os.getpid()))
        f.flush()
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


def prepare_run(store: Store, task: Task, run: str, force: bool = False, options_from: str | None = None) -> float:
    """Register a new run or check that an existing one has the same task; returns elapsed seconds."""
    info = store.run_info(run)
    if info is None:
        store.create_run(run, task.name, task.content_hash(), task.seed, task.source_text, options_from)
        return 0.0
    if (info["options_from"] or None) != options_from:
        raise RunError(f"run {run!r} already exists with other options (from {info['options_from'] or 'training'}); "
                       "pick another --name")
    if info["task_hash"] != task.content_hash() and info["task"] == task.source_text and info["seed"] == task.seed:
        # the same file read by newer code (new defaults): the text is the user's intent
        store.update_run_task(run, task.content_hash(), task.seed, task.source_text)
    elif info["task_hash"] != task.content_hash():
        if not force:
            raise RunError(f"run {run!r} was started with a different task (stored in "
                           f"{store.root / 'runs' / run / 'task.toml'}); use a new --name, or --force to continue "
                           "it with the changed task (stages whose inputs changed are recomputed)")
        store.update_run_task(run, task.content_hash(), task.seed, task.source_text)
    store.set_status(run, "running")
    return store.elapsed(run)


class AAVI:
    """Builds each round's jobs from the task and the keys of the previous round's outputs."""

    def __init__(self, task: Task, store: Store, scheduler: Scheduler, echo: Echo = print) -> None:
        self.task, self.store, self.scheduler, self.echo = task, store, scheduler, echo
        self.problem = task.problem()
        self.names = task.regions.names
        self.options = [(q, j, t) for q, out in enumerate(task.edges) for j, t in enumerate(out)]
        self.algorithm = task.algorithm

    def _spec(self, kind: str, config: dict[str, Any], inputs: dict[str, Any], edge: str, round_: int) -> JobSpec:
        config = {"problem": self.problem, "seed": self.task.seed, **config}
        key = artifact_key(kind, config, inputs)
        refs = {k: ([self._ref(x) for x in v] if isinstance(v, list) else self._ref(v)) for k, v in inputs.items()}
        return JobSpec(kind, key, str(self.store.root.resolve()), config, refs, edge, round_)

    def _ref(self, key: str | None):
        if key is None:
            return None
        ref = self.store.ref(key)
        if ref is None:
            raise StoreError(f"input artifact {key} is not in the catalog")
        return ref

    def _train_inputs(self, previous: str | None, distribution: str | None) -> dict[str, Any]:
        """The edge's previous learner (and, for TD3, its replay buffer, a companion artifact) and D."""
        inputs: dict[str, Any] = {"policy": previous, "distribution": distribution}
        if self.task.maze:
            inputs["replay"] = companion_key(previous, "replay") if previous else None
        return inputs

    def _estimate_and_plan(self, policies: list[str], distribution: str | None, i: int) -> tuple[JobSpec, int]:
        """Stages 2-3 of a round: A-AVI's expected ADP and value iteration, or R-AVI's bounds and robust plan."""
        avi, ravi = self.task.avi, self.task.ravi
        if self.algorithm == "r-avi":
            est_cfg = {"method": "bounds", "bound_states": ravi.bound_states, "bound_rollouts": ravi.bound_rollouts,
                       "round": i, "start_sampling": avi.start_sampling}
            plan_cfg = {"method": "robust", "vi_sweeps": ravi.vi_sweeps, "vi_tolerance": ravi.vi_tolerance,
                        "v_min": ravi.v_min, "round": i}
        else:
            est_cfg = {"estimate_rollouts": avi.estimate_rollouts, "round": i, "start_sampling": avi.start_sampling}
            plan_cfg = {"vi_sweeps": avi.vi_sweeps, "vi_tolerance": avi.vi_tolerance, "v_min": avi.v_min,
                        "round": i}
        est = self._spec("estimate", est_cfg, {"policies": policies, "distribution": distribution}, "", i)
        samples = sum(int(x.meta["samples"]) for x in self.scheduler.run_batch([est]))
        plan = self._spec("plan", plan_cfg, {"adp": est.key}, "", i)
        self.scheduler.run_batch([plan])
        return plan, samples

    def _evaluate(self, plan: JobSpec, policies: list[str], samples: int, i: int, rounds: int) -> None:
        ev = self._spec("evaluate", {"episodes": self.task.evaluation.episodes, "samples": samples, "round": i},
                        {"plan": plan.key, "policies": policies}, "", i)
        self.scheduler.run_batch([ev])
        row = self.store.read(ev.key).iloc[0]
        self.echo(f"round {i:>2}/{rounds}  samples {samples:>11,}  success {row.success_rate:.3f}  "
                  f"return {row.discounted_return:.3f}  wall {self.scheduler.wall():6.1f}s  plan {row.plan}")

    def run(self, policies: list[str | None] | None = None, distribution: str | None = None) -> pd.DataFrame:
        """All rounds; ``policies`` and ``distribution`` seed the first round (fine-tuning stored options)."""
        task, avi = self.task, self.task.avi
        current: list[str | None] = list(policies) if policies else [None] * len(self.options)
        samples = 0
        learner = asdict(task.learner)
        for i in range(1, avi.rounds + 1):
            train = [
                self._spec("train", {"source": q, "target": t, "learner": learner, "round": i,
                                     "start_sampling": avi.start_sampling},
                           self._train_inputs(current[o], distribution), option_name(self.names, q, t), i)
                for o, (q, j, t) in enumerate(self.options)
            ]
            outcomes = self.scheduler.run_batch(train)
            trained = [s.key for s in train]
            current = list(trained)
            samples += sum(int(x.meta["samples"]) for x in outcomes)
            plan, n = self._estimate_and_plan(trained, distribution, i)
            samples += n
            if avi.alternation:
                col = self._spec("collect", {"collect_rollouts": avi.collect_rollouts, "round": i},
                                 {"plan": plan.key, "policies": trained, "distribution": distribution}, "", i)
                samples += sum(int(x.meta["samples"]) for x in self.scheduler.run_batch([col]))
                distribution = col.key
            self._evaluate(plan, trained, samples, i, avi.rounds)
        return self.store.table("evaluations", run=self.scheduler.run)

    def plan_only(self, policies: list[str], distribution: str | None) -> pd.DataFrame:
        """R-AVI transfer: bounds, robust plan and evaluation with stored options; no training."""
        for key, (q, _, t) in zip(policies, self.options, strict=True):
            self.store.add_ref(self.scheduler.run, key, "option", option_name(self.names, q, t), 0,
                               self.scheduler.wall())
        if distribution is not None:
            self.store.add_ref(self.scheduler.run, distribution, "distribution", "", 0, self.scheduler.wall())
        plan, samples = self._estimate_and_plan(policies, distribution, 1)
        self._evaluate(plan, policies, samples, 1, 1)
        return self.store.table("evaluations", run=self.scheduler.run)


def progress_printer(echo: Echo, tty: bool) -> Callable[[str, Outcome, int, int], None]:
    """Live job progress: one overwritten line on a terminal, a line per finished training job otherwise."""

    shown: dict[str, int] = {}  # job key -> tenths of its steps already reported (non-terminal output)

    def on_event(what: str, outcome: Outcome, done: int, total: int) -> None:
        spec = outcome.spec
        if spec.kind != "train":
            return
        if what == "progress":  # a running TD3 job: steps done/total and its recent training success
            p = outcome.meta
            text = (f"  round {spec.round} train {done}/{total} {spec.edge}: {p['steps']:,}/{p['total']:,} steps, "
                    f"{p['episodes']} episodes, recent success {p['recent_success']:.2f}")
            tenth = 10 * p["steps"] // max(p["total"], 1)
            if tty:
                print("\r" + text.ljust(78), end="", flush=True)
            elif tenth > shown.get(spec.key, 0):
                shown[spec.key] = tenth
                echo(text)
            return
        text = f"  round {spec.round} train {done}/{total} {what:6} {spec.edge}"
        if tty:
            end = "\n" if done == total else ""
            print("\r" + text.ljust(78), end=end, flush=True)
        elif done == total or what == "done":
            echo(text)

    return on_event


def default_run_name(task: Task) -> str:
    return task.name if task.seed == 0 else f"{task.name}-seed{task.seed}"


def expected_jobs(task: Task) -> int:
    per_round = sum(map(len, task.edges)) + 3 + int(task.avi.alternation)  # train…, estimate, plan, (collect), evaluate
    return per_round * task.avi.rounds


def run_status(store: Store, run: str) -> str:
    """A plain-text status report of a run, from the store alone."""
    import json

    from avi_orch.task import parse_task

    info = store.run_info(run)
    if info is None:
        raise RunError(f"no run named {run!r} in {store.root}; see 'avi-orch runs'")
    task = parse_task(info["task"], f"{run}/task.toml")
    origin = json.loads(info["options_from"]) if info["options_from"] else {}
    # a transfer with R-AVI is one estimate, plan and evaluate job; otherwise full rounds
    expected = 3 if origin.get("algorithm") == "r-avi" else expected_jobs(task)
    rounds = 1 if origin.get("algorithm") == "r-avi" else task.avi.rounds
    jobs = store.table("jobs", run=run)
    refs = store.run_refs(run)
    rounds_done = int(refs.loc[refs.stage == "evaluate", "round"].max()) if (refs.stage == "evaluate").any() else 0
    done_keys = set(refs.loc[refs.stage.isin(KINDS), "key"])
    running_file = store.root / "runs" / run / "running.json"
    running = json.loads(running_file.read_text()) if running_file.exists() and info["status"] == "running" else []
    failed = jobs[jobs.status == "failed"]
    lines = [
        f"run {run}: task {info['task_name']}, seed {info['seed']}, status {info['status']}",
        f"rounds done: {rounds_done}/{rounds}" + (f" (options from run {origin['run']})" if origin else ""),
        f"jobs: {len(done_keys)} done ({int((jobs.status == 'done').sum())} executed here, the rest found in the "
        f"store), {len(running)} running, {failed['key'].nunique()} failed at least once, "
        f"{max(expected - len(done_keys) - len(running), 0)} pending",
        f"attempts: {len(jobs)} executions, {int((jobs.status == 'interrupted').sum())} interrupted",
    ]
    for job in running:
        line = f"  running: {job['kind']} {job['edge']} round {job['round']} attempt {job['attempt']}"
        progress = store.root / "progress" / f"{job['key']}.json"
        if progress.exists():  # a TD3 job reports its steps and recent success while it runs
            try:
                p = json.loads(progress.read_text())
                line += f": {p['steps']:,}/{p['total']:,} steps, recent success {p['recent_success']:.2f}"
            except (OSError, ValueError, KeyError):
                pass
        lines.append(line)
    if len(failed):
        last = failed.iloc[-1]
        err = str(last.error).strip().splitlines()[-1] if str(last.error).strip() else ""
        lines.append(f"last error: {last.kind} {last.edge} round {last['round']} attempt {last.attempt}: {err}")
    return "\n".join(lines)


def final_options(store: Store, run: str) -> tuple[dict[str, str], str | None, Task]:
    """The last round's option policies of a run by edge name, its last distribution D and its task."""
    from avi_orch.task import parse_task

    info = store.run_info(run)
    if info is None:
        raise RunError(f"--options-from: no run named {run!r} in {store.root}; see 'avi-orch runs'")
    refs = store.run_refs(run)
    options = refs[refs.stage.isin(["train", "option"])]
    if options.empty:
        raise RunError(f"--options-from: run {run!r} has no trained options yet")
    last = options.sort_values("round").groupby("edge").tail(1)
    dist = refs[refs.stage.isin(["collect", "distribution"])].sort_values("round")
    return dict(zip(last.edge, last.key, strict=True)), (dist.key.iloc[-1] if len(dist) else None), \
        parse_task(info["task"], f"{run}/task.toml")


def fit_options(task: Task, source: Task, available: dict[str, str], run: str, echo: Echo) -> tuple[Task, list[str]]:
    """Check a run's options fit a new task: same regions by name and box; keep the edges that have an option."""
    import dataclasses

    theirs = {r.name: r for r in source.regions.regions}
    for r in task.regions.regions:
        if r.name not in theirs:
            raise RunError(f"--options-from {run}: region {r.name!r} of task {task.name} is not a region of "
                           f"{source.name} (its regions are {sorted(theirs)}); options only transfer between "
                           "tasks with the same regions")
        o = theirs[r.name]
        if (o.low, o.high, o.dims) != (r.low, r.high, r.dims):
            raise RunError(f"--options-from {run}: region {r.name!r} differs between the tasks "
                           f"({list(o.low)}-{list(o.high)} on dims {list(o.dims)} vs {list(r.low)}-{list(r.high)} "
                           f"on dims {list(r.dims)})")
    names = task.regions.names
    edges, keys, dropped = [], [], []
    for q, out in enumerate(task.edges):
        kept = []
        for t in out:
            name = option_name(names, q, t)
            if name in available:
                kept.append(t)
                keys.append(available[name])
            else:
                dropped.append(name)
        edges.append(kept)
    if dropped:
        echo(f"note: {len(dropped)} edges of {task.name} have no option in {run} and are left out: "
             + ", ".join(dropped))
    from avi_orch.regions import reachable

    if task.goal not in reachable(edges, task.initial):
        raise RunError(f"--options-from {run}: with the options available there is no path from "
                       f"{names[task.initial]} to {names[task.goal]}")
    return dataclasses.replace(task, edges=edges), keys


def run_sweep(tasks: list[tuple[str, Task]], store_root: str, executor: Any, echo: Echo) -> dict[str, str]:
    """Run several runs at once on one shared executor, so their jobs interleave on the pool.

    Each run has its own thread, store connection, lock and scheduler; runs
    whose jobs have identical keys share the artifacts through the store.
    Returns each run's final status.
    """
    import threading

    status: dict[str, str] = {}
    Store(store_root).close()  # create the catalog once, before the threads open it together

    def one(run: str, task: Task) -> None:
        store = Store(store_root)
        try:
            with run_lock(store, run):
                offset = prepare_run(store, task, run)
                scheduler = Scheduler(store, run, lambda: executor, clock_offset=offset, owns_executor=False)
                AAVI(task, store, scheduler, lambda line: echo(f"[{run}] {line}")).run()
                store.set_status(run, "done")
                status[run] = "done"
        except Exception as exc:  # reported per run; the other runs go on
            store.set_status(run, "failed")
            status[run] = f"failed: {exc}"
            echo(f"[{run}] failed: {exc}")
        finally:
            store.close()

    threads = [threading.Thread(target=one, args=(run, task), daemon=True) for run, task in tasks]
    for t in threads:
        t.start()
    for t in threads:
        while t.is_alive():
            t.join(timeout=0.5)
    return status
