"""The job graph of A-AVI (facts §4): rounds of train → estimate → plan → collect → evaluate.

Each stage is a batch of jobs handed to the ``Scheduler``. A job's identity (what it computes from
what) and its key (the identity under the current code) are computed before it runs, so a job whose
output already exists in the store is skipped. That one rule gives resume (re-running a run redoes
nothing finished), sharing between runs and option reuse across tasks.
"""

from __future__ import annotations

import copy
from collections.abc import Callable
from functools import partial
from typing import Any

import numpy as np
import pandas as pd

from avi_orch.keys import companion_identity, identity, store_key
from avi_orch.learners import LEARNERS
from avi_orch.planning import plan_path
from avi_orch.scheduler import Scheduler
from avi_orch.stages import STAGES, JobSpec
from avi_orch.store import ArtifactRef, Store, StoreError
from avi_orch.tables import table
from avi_orch.task import WHOLE_TASK, Task

Echo = Callable[[str], None]


def option_name(names: list[str], q: int, t: int) -> str:
    return f"{names[q]}->{names[t]}"


class AAVI:
    """Builds each round's jobs from the task and the keys of the previous round's outputs."""

    def __init__(self, task: Task, store: Store, scheduler: Scheduler, echo: Echo = print) -> None:
        self.task, self.store, self.scheduler, self.echo = task, store, scheduler, echo
        self.problem = task.problem()
        self.names = task.regions.names
        self.options = [(q, j, t) for q, out in enumerate(task.edges) for j, t in enumerate(out)]
        self.learner = LEARNERS.get(task.learner_kind)
        self._identities: dict[str, str] = {}  # store key -> identity, for the keys this graph made
        self.on_round: Callable[[int, pd.Series, float], None] | None = None  # e.g. a TensorBoard tracker

    def _identity_of(self, key: str | None) -> str | None:
        if key is None:
            return None
        if key not in self._identities:  # an artifact made elsewhere (a transfer's options)
            self._identities[key] = self.store.config(key).get("identity", key)
        return self._identities[key]

    def _spec(self, kind: str, config: dict[str, Any], inputs: dict[str, Any], edge: str, round_: int) -> JobSpec:
        config = {"problem": self.problem, "seed": self.task.seed, **config}
        ids = {k: [self._identity_of(x) for x in v] if isinstance(v, list) else self._identity_of(v)
               for k, v in inputs.items()}
        ident = identity(kind, config, ids)
        key = store_key(ident, STAGES[kind].fingerprint(self.task.family, self.task.learner_kind))
        self._identities[key] = ident
        refs = {k: [self._ref(x) for x in v] if isinstance(v, list) else self._ref(v) for k, v in inputs.items()}
        return JobSpec(kind, key, ident, str(self.store.root.resolve()), config, refs, self.task.family,
                       self.task.learner_kind, edge, round_)

    def _ref(self, key: str | None) -> ArtifactRef | None:
        if key is None:
            return None
        ref = self.store.ref(key)
        if ref is None:
            raise StoreError(f"input artifact {key} is not in the catalog")
        return ref

    def _train_inputs(self, previous: str | None, distribution: str | None) -> dict[str, Any]:
        """The edge's previous learner state, the companions its learner carries over (TD3's replay
        buffer), and D."""
        inputs: dict[str, Any] = {"policy": previous, "distribution": distribution}
        for kind in self.learner.carried:
            inputs[kind] = companion_identity(previous, kind) if previous else None
            if previous:
                self._identities[inputs[kind]] = companion_identity(self._identity_of(previous), kind)
        return inputs

    def _estimate(self, policies: list[str], distribution: str | None, i: int) -> JobSpec:
        """Stage 2 of a round: A-AVI's expected ADP, or R-AVI's bounds."""
        avi, ravi = self.task.avi, self.task.ravi
        if self.task.algorithm == "r-avi":
            cfg = {"method": "bounds", "bound_states": ravi.bound_states, "bound_rollouts": ravi.bound_rollouts,
                   "round": i, "start_sampling": avi.start_sampling}
        else:
            cfg = {"estimate_rollouts": avi.estimate_rollouts, "round": i, "start_sampling": avi.start_sampling}
            if avi.shared_estimate_rollouts:  # only then: the faithful setting keeps its identities
                cfg["shared_rollouts"] = True
        return self._spec("estimate", cfg, {"policies": policies, "distribution": distribution}, "", i)

    def _plan(self, estimate: JobSpec) -> JobSpec:
        """Stage 3: value iteration on the ADP, or R-AVI's robust plan on the bounds."""
        avi, ravi, i = self.task.avi, self.task.ravi, estimate.round
        if self.task.algorithm == "r-avi":
            cfg = {"method": "robust", "vi_sweeps": ravi.vi_sweeps, "vi_tolerance": ravi.vi_tolerance,
                   "v_min": ravi.v_min, "round": i}
        else:
            cfg = {"vi_sweeps": avi.vi_sweeps, "vi_tolerance": avi.vi_tolerance, "v_min": avi.v_min, "round": i}
        return self._spec("plan", cfg, {"adp": estimate.key}, "", i)

    def _collect(self, plan: JobSpec, policies: list[str], distribution: str | None) -> JobSpec:
        """Stage 4: walk the plan and add the arrivals to D."""
        return self._spec("collect", {"collect_rollouts": self.task.avi.collect_rollouts, "round": plan.round},
                          {"plan": plan.key, "policies": policies, "distribution": distribution}, "", plan.round)

    def _estimate_and_plan(self, policies: list[str], distribution: str | None, i: int) -> tuple[JobSpec, int]:
        """Stages 2-3 of a round, one after the other."""
        est = self._estimate(policies, distribution, i)
        samples = self._samples(self.scheduler.run_batch([est]))
        plan = self._plan(est)
        self.scheduler.run_batch([plan])
        return plan, samples

    @staticmethod
    def _samples(outcomes: list[Any]) -> int:
        return sum(int(x.meta["samples"]) for x in outcomes if STAGES[x.spec.kind].counts_samples)

    def _evaluation(self, plan: JobSpec, policies: list[str], samples: int, i: int) -> JobSpec:
        return self._spec("evaluate", {"episodes": self.task.evaluation.episodes, "samples": samples, "round": i},
                          {"plan": plan.key, "policies": policies}, "", i)

    def _report(self, ev: JobSpec, rounds: int) -> None:
        row = self.store.read(ev.key).iloc[0]
        wall = self.scheduler.wall_of(ev.key)
        self.echo(f"round {ev.round:>2}/{rounds}  samples {int(row.samples):>11,}  success {row.success_rate:.3f}  "
                  f"return {row.discounted_return:.3f}  wall {wall:6.1f}s  plan {row.plan}")
        if self.on_round is not None:
            self.on_round(ev.round, row, wall)

    def _evaluate(self, plan: JobSpec, policies: list[str], samples: int, i: int, rounds: int) -> None:
        ev = self._evaluation(plan, policies, samples, i)
        self.scheduler.run_batch([ev])
        self._report(ev, rounds)

    def run(self, policies: list[str] | None = None, distribution: str | None = None) -> pd.DataFrame:
        """All rounds; ``policies`` and ``distribution`` seed the first round (fine-tuning stored options).

        Round i's evaluation needs nothing of round i+1, so it runs at the head of round i+1's train batch
        instead of alone while a core idles. Train jobs start longest first (by the env steps each edge
        took last round), which shortens the wait for a batch's last job."""
        task, avi = self.task, self.task.avi
        if avi.pipelined:
            return self._run_pipelined(policies, distribution)
        current: list[str | None] = list(policies) if policies else [None] * len(self.options)
        samples = 0
        learner = task.learner_config()
        budgets = Budgets(avi, learner, self.learner.budget, len(self.options))
        work = [0] * len(self.options)  # env steps of each edge's last train job
        evaluation: JobSpec | None = None  # the previous round's, not run yet
        chunks = avi.train_chunks
        for i in range(1, avi.rounds + 1):
            chunk_of: dict[str, tuple[int, int]] = {}  # train job key -> (option, chunk)
            job = partial(self._train_job, round_=i, distribution=distribution, budgets=budgets, chunk_of=chunk_of)
            train = [job(o, 1, current[o]) for o in range(len(self.options))]
            order = sorted(range(len(train)), key=lambda o: -work[o])
            follow = partial(self._next_chunk, job=job, chunk_of=chunk_of, chunks=chunks) if chunks > 1 else None
            # the evaluation goes first: it finishes (and its wall time is taken) as soon as it would alone
            outcomes = self.scheduler.run_batch(([evaluation] if evaluation else []) + [train[o] for o in order],
                                                follow)
            trained: list[str] = [""] * len(train)
            metas: list[dict[str, Any]] = [{} for _ in train]
            work = [0] * len(train)
            for outcome in outcomes:  # an edge's chunks come in the order they were made: its last is its option
                if outcome.spec.key in chunk_of:
                    o = chunk_of[outcome.spec.key][0]
                    work[o] += int(outcome.meta.get("samples", 0))
                    metas[o] = _merged(metas[o], outcome.meta)
                    trained[o] = outcome.spec.key
            samples += self._samples(outcomes)
            if chunks > 1:  # the round's option of each edge under the edge's own name (transfer, status, show)
                for key, (q, _, t) in zip(trained, self.options, strict=True):
                    self.store.add_ref(self.scheduler.run, key, "train", option_name(self.names, q, t), i,
                                       self.scheduler.wall())
            if evaluation is not None:
                self._report(evaluation, avi.rounds)
            current = list(trained)
            plan, n = self._estimate_and_plan(trained, distribution, i)
            samples += n
            if budgets.on:
                budgets.next_round(metas, self._plan_options(plan.key), self._estimated_success(plan))
            if avi.alternation:
                col = self._collect(plan, trained, distribution)
                samples += self._samples(self.scheduler.run_batch([col]))
                distribution = col.key
            evaluation = self._evaluation(plan, trained, samples, i)
        if evaluation is not None:
            self.scheduler.run_batch([evaluation])
            self._report(evaluation, avi.rounds)
        return table(self.store, "evaluations", run=self.scheduler.run)

    def _run_pipelined(self, policies: list[str] | None, distribution: str | None) -> pd.DataFrame:
        """``avi.pipelined``: all rounds as one job graph, without a barrier between rounds.

        An edge's round i+1 starts as soon as its round i is trained, from the distribution D that
        round i-1's collect made (``run`` trains it from round i's). So round i's estimate, plan,
        collect and evaluation run beside round i+1's training, and no core waits for them; the
        scheduler runs the oldest round's jobs first. Round i estimates from the D it trained from, and
        its collect extends round i-1's D, so D still gathers every plan walk. Adaptive budgets lag
        the same way: round i+1's grants and stop priors come from round i-1. Every job is decided
        from stored outputs alone, so a resumed run makes the same jobs."""
        avi, rounds, n = self.task.avi, self.task.avi.rounds, len(self.options)
        first = Budgets(avi, self.task.learner_config(), self.learner.budget, n)
        budgets = {1: first, 2: first}  # round -> its grants and stop rules (round i's results: i + 2)
        if not first.on:
            budgets.update(dict.fromkeys(range(3, rounds + 1), first))
        chunk_of: dict[str, tuple[int, int]] = {}
        made_by = {1: distribution, 2: distribution}  # round -> the D it trains from (round i's collect: i + 2)
        trained: dict[int, list[str]] = {i: [""] * n for i in range(1, rounds + 1)}
        metas: dict[int, list[dict[str, Any]]] = {i: [{} for _ in range(n)] for i in range(1, rounds + 1)}
        waiting: dict[int, list[tuple[int, str]]] = {}  # round -> (option, previous) waiting for its D or budgets
        plans: dict[int, JobSpec] = {}
        collected: set[int] = set()
        samples = dict.fromkeys(range(1, rounds + 1), 0)
        evaluated = 0

        def d_of(i: int) -> str | None:
            return made_by[i] if avi.alternation else distribution

        def ready(i: int) -> bool:
            """Round i's train jobs can be made: its D and its budgets are known."""
            return (not avi.alternation or i in made_by) and i in budgets

        def train(o: int, i: int, chunk: int, previous: str | None) -> JobSpec:
            return self._train_job(o, chunk, previous, round_=i, distribution=d_of(i), budgets=budgets[i],
                                   chunk_of=chunk_of)

        def released() -> list[JobSpec]:
            return [train(o, i, 1, previous) for i in sorted(waiting) if ready(i) for o, previous in waiting.pop(i)]

        def collect(i: int) -> list[JobSpec]:
            """Round i's collect, once its plan and round i-1's D are in."""
            if not avi.alternation or i not in plans or (i + 1) not in made_by or i in collected:
                return []
            collected.add(i)
            return [self._collect(plans[i], trained[i], d_of(i + 1))]

        def grant() -> None:
            """Round i+2's budgets from round i's outcomes and plan, in round order (the pool carries over)."""
            i = max(budgets) - 1
            while first.on and i in plans and i + 2 <= rounds:
                after = budgets[i + 1].copy()  # the pool as the grants for round i+1 left it
                after.extra = list(budgets[i].extra)  # what round i was granted, which its metas used
                after.next_round(metas[i], self._plan_options(plans[i].key), self._estimated_success(plans[i]))
                budgets[i + 2] = after
                i += 1

        def follow(outcome: Any) -> list[JobSpec]:
            nonlocal evaluated
            spec, made = outcome.spec, []
            i = spec.round
            if STAGES[spec.kind].counts_samples:
                samples[i] += int(outcome.meta["samples"])
            if spec.kind == "train":
                o, chunk = chunk_of[spec.key]
                metas[i][o] = _merged(metas[i][o], outcome.meta)
                if chunk < avi.train_chunks and not outcome.meta.get("stopped_early"):
                    return [train(o, i, chunk + 1, spec.key)]
                trained[i][o] = spec.key
                if avi.train_chunks > 1:  # the round's option under the edge's own name, as in ``run``
                    q, _, t = self.options[o]
                    self.store.add_ref(self.scheduler.run, spec.key, "train", option_name(self.names, q, t), i,
                                       self.scheduler.wall())
                if i < rounds:
                    waiting.setdefault(i + 1, []).append((o, spec.key))
                if all(trained[i]):
                    made.append(self._estimate(trained[i], d_of(i), i))
            elif spec.kind == "estimate":
                made.append(self._plan(spec))
            elif spec.kind == "plan":
                plans[i] = spec
                grant()
                made += collect(i)
            elif spec.kind == "collect":
                made_by[i + 2] = spec.key
                made += collect(i + 1)
            elif spec.kind == "evaluate":
                self._report(spec, rounds)
            made += released()
            # evaluations in round order, once the round's last counted job (collect, else plan) is in
            while (evaluated + 3 in made_by) if avi.alternation else (evaluated + 1 in plans):
                evaluated += 1
                made.append(self._evaluation(plans[evaluated], trained[evaluated],
                                             sum(samples[r] for r in range(1, evaluated + 1)), evaluated))
            return made

        current = list(policies) if policies else [None] * n
        self.scheduler.run_batch([train(o, 1, 1, current[o]) for o in range(n)], follow)
        return table(self.store, "evaluations", run=self.scheduler.run)

    def _train_job(self, o: int, chunk: int, previous: str | None, round_: int, distribution: str | None,
                   budgets: Budgets, chunk_of: dict[str, tuple[int, int]]) -> JobSpec:
        """Option o's training in round ``round_`` (its ``chunk``-th piece with ``avi.train_chunks`` > 1),
        continuing ``previous``."""
        q, _, t = self.options[o]
        chunks = self.task.avi.train_chunks
        config = {"source": q, "target": t, "learner": budgets.learner(o, chunk, chunks), "round": round_,
                  "start_sampling": self.task.avi.start_sampling, **budgets.stop(o)}
        if chunks > 1:  # only then: one job per option per round keeps its identity
            config["chunk"] = [chunk, chunks]
        label = option_name(self.names, q, t) + (f" [{chunk}/{chunks}]" if chunks > 1 else "")  # one ref per chunk
        spec = self._spec("train", config, self._train_inputs(previous, distribution), label, round_)
        chunk_of[spec.key] = (o, chunk)
        return spec

    @staticmethod
    def _next_chunk(outcome: Any, job: Callable[..., JobSpec], chunk_of: dict[str, tuple[int, int]],
                    chunks: int) -> JobSpec | None:
        """An edge's next chunk of training, as soon as its last one is in (none once it stopped early)."""
        o, chunk = chunk_of.get(outcome.spec.key, (-1, chunks))
        if chunk >= chunks or outcome.meta.get("stopped_early"):
            return None
        return job(o, chunk + 1, outcome.spec.key)

    def _plan_options(self, plan_key: str) -> list[int]:
        """The options the plan walks from the initial region, in order."""
        frame = self.store.read(plan_key)
        policy = np.array([*frame.option.to_numpy(), -1])  # the "none" sink has no option
        path = plan_path(policy, self.task.edges, self.task.regions.initial)
        index = {(q, j): o for o, (q, j, _) in enumerate(self.options)}
        return [index[(q, int(policy[q]))] for q in path if policy[q] >= 0 and (q, int(policy[q])) in index]

    def _estimated_success(self, plan: JobSpec) -> list[float | None]:
        """Each option's success in its estimation rollouts this round (None without a success column)."""
        adp = self.store.read(plan.inputs["adp"].key)
        if "success" not in adp:
            return [None] * len(self.options)
        first = adp.drop_duplicates(["source", "option"]).set_index(["source", "option"]).success
        return [float(first.get((self.names[q], j), np.nan)) for q, j, _ in self.options]

    def plan_only(self, policies: list[str], distribution: str | None) -> pd.DataFrame:
        """R-AVI transfer: bounds, robust plan and evaluation with stored options; no training."""
        for key, (q, _, t) in zip(policies, self.options, strict=True):
            self.store.add_ref(self.scheduler.run, key, "option", option_name(self.names, q, t), 0,
                               self.scheduler.wall())
        if distribution is not None:
            self.store.add_ref(self.scheduler.run, distribution, "distribution", "", 0, self.scheduler.wall())
        plan, samples = self._estimate_and_plan(policies, distribution, 1)
        self._evaluate(plan, policies, samples, 1, 1)
        return table(self.store, "evaluations", run=self.scheduler.run)


class Budgets:
    """Adaptive budgets (``avi.stop_success`` > 0; docs/TASKS.md). Each round every option gets its
    learner's budget (ARS iterations, TD3 steps) plus what ``next_round`` granted it, and a stop rule
    with its last estimation success as the prior. What options that stopped left unused goes, in the
    next round, to options that did not stop: those on the current plan first, in plan order (or
    the weakest first, ``avi.reallocate_order``), at most one base budget each; the rest waits for a
    later round. Everything is decided from stored outputs, so a resumed run makes the same jobs.
    With ``stop_success = 0`` nothing changes: no job's identity carries a stop rule or a changed
    budget. ``stop_scope = "task"`` makes ``stop_success`` the plan's target: each of the L options
    on the last plan stops at ``stop_success ** (1 / L)``, so their product reaches it."""

    def __init__(self, avi: Any, config: dict[str, Any], field: str, n_options: int) -> None:
        self.on = avi.stop_success > 0
        self.success, self.window, self.reallocate = float(avi.stop_success), int(avi.stop_window), avi.reallocate
        self.weakest_first = avi.reallocate_order == "weakest"
        self.task_scope = avi.stop_scope == "task"
        self.plan: list[int] = []  # the options on the last plan (``stop_scope = "task"``)
        self.config, self.field, self.base = config, field, int(config[field])
        self.extra = [0] * n_options
        self.prior: list[float | None] = [None] * n_options
        self.pool = 0  # unused budget not granted yet

    def copy(self) -> Budgets:
        out = copy.copy(self)
        out.extra, out.prior, out.plan = list(self.extra), list(self.prior), list(self.plan)
        return out

    def learner(self, o: int, chunk: int = 1, chunks: int = 1) -> dict[str, Any]:
        """Option o's learner config: the task's, with its granted budget (its ``chunk``-th share of
        ``chunks``: the remainder goes to the first ones)."""
        total = self.base + self.extra[o]
        share = total // chunks + (1 if chunk <= total % chunks else 0)
        return self.config if share == self.base else self.config | {self.field: share}

    def stop(self, o: int) -> dict[str, Any]:
        if not self.on:
            return {}
        success = self.success
        if self.task_scope and o in self.plan:  # the plan's success is the product of its options'
            success = self.success ** (1.0 / len(set(self.plan)))
        return {"stop": {"success": success, "window": self.window, "prior": self.prior[o]}}

    def next_round(self, metas: list[dict[str, Any]], plan: list[int], success: list[float | None]) -> None:
        self.plan = list(plan)
        granted = [self.base + e for e in self.extra]
        stopped = [bool(m.get("stopped_early", False)) for m in metas]
        self.pool += sum(g - int(m.get("used", g)) for g, m, s in zip(granted, metas, stopped, strict=True) if s)
        self.prior = [None if x is None or np.isnan(x) else x for x in success]
        self.extra = [0] * len(metas)
        if not self.reallocate:
            self.pool = 0
            return
        learning = [o for o in range(len(metas)) if not stopped[o]]
        first = [o for o in dict.fromkeys(plan) if not stopped[o]]
        if self.weakest_first:  # the option that limits the plan most gets the pool first (stable: ties in plan order)
            first.sort(key=lambda o: self.prior[o] if self.prior[o] is not None else 0.0)
        for o in first + [o for o in learning if o not in first]:
            give = min(self.pool, self.base)
            self.extra[o], self.pool = give, self.pool - give


def _merged(total: dict[str, Any], part: dict[str, Any]) -> dict[str, Any]:
    """An edge's round from its chunks' metas: budget used summed, stopped early if its last chunk did."""
    if not total:
        return dict(part)
    return total | part | {"used": int(total.get("used", 0)) + int(part.get("used", 0)),
                           "samples": int(total.get("samples", 0)) + int(part.get("samples", 0))}


def expected_jobs(task: Task) -> int:
    if task.algorithm in WHOLE_TASK:
        return 3 * task.avi.rounds  # train, plan, evaluate
    per_round = sum(map(len, task.edges)) * task.avi.train_chunks + 3 + int(task.avi.alternation)  # train…, estimate,
    # plan, (collect), evaluate
    return per_round * task.avi.rounds
