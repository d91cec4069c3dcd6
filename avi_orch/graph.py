"""The job graph of A-AVI (facts §4): rounds of train → estimate → plan → collect → evaluate.

Jobs are declared as a graph. A job names its input jobs: its inputs are their outputs' keys. A
graph builder (``Rounds``, ``Transfer``; the whole-task baselines' ``FlatRounds``) gives the jobs
that need nothing yet (``start``) and, as each outcome comes in, the jobs it completes (``done``).
One executor, ``Scheduler.run_graph``, runs any builder. A job's identity (what it computes from
what) and its key (the identity under the current code) are known before it runs, so a job whose
output already exists in the store is skipped. That one rule gives resume (re-running a run redoes
nothing finished), sharing between runs and option reuse across tasks.
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Callable
from typing import Any

import numpy as np
import pandas as pd

from avi_orch.budgets import Budgets, merged_meta
from avi_orch.keys import companion_identity, identity, store_key
from avi_orch.learners import LEARNERS
from avi_orch.planning import plan_path
from avi_orch.scheduler import Outcome, Scheduler
from avi_orch.stages import STAGES, JobSpec
from avi_orch.store import ArtifactRef, Store, StoreError
from avi_orch.tables import table
from avi_orch.task import WHOLE_TASK, Task

Echo = Callable[[str], None]


def option_name(names: list[str], q: int, t: int) -> str:
    return f"{names[q]}->{names[t]}"


class AAVI:
    """Makes the jobs of a task (their identities and keys, from their input jobs' keys) and runs its
    rounds as a graph: ``run`` (training from scratch or from stored options) and ``plan_only``."""

    def __init__(self, task: Task, store: Store, scheduler: Scheduler, echo: Echo = print) -> None:
        self.task, self.store, self.scheduler, self.echo = task, store, scheduler, echo
        self.problem = task.problem()
        self.names = task.regions.names
        self.options = [(q, j, t) for q, out in enumerate(task.edges) for j, t in enumerate(out)]
        self.learner = LEARNERS.get(task.learner_kind)
        self._identities: dict[str, str] = {}  # store key -> identity, for the keys this graph made
        # (round, its evaluation row, wall seconds, found done in the store), e.g. a TensorBoard tracker
        self.on_round: Callable[[int, pd.Series, float, bool], None] | None = None

    def run(self, policies: list[str] | None = None, distribution: str | None = None) -> pd.DataFrame:
        """All rounds; ``policies`` and ``distribution`` seed the first round (fine-tuning stored options)."""
        self.scheduler.run_graph(Rounds(self, policies, distribution))
        return table(self.store, "evaluations", run=self.scheduler.run)

    def plan_only(self, policies: list[str], distribution: str | None) -> pd.DataFrame:
        """R-AVI transfer: bounds, robust plan and evaluation with stored options; no training."""
        for key, (q, _, t) in zip(policies, self.options, strict=True):
            self.store.add_ref(self.scheduler.run, key, "option", option_name(self.names, q, t), 0,
                               self.scheduler.wall())
        if distribution is not None:
            self.store.add_ref(self.scheduler.run, distribution, "distribution", "", 0, self.scheduler.wall())
        self.scheduler.run_graph(Transfer(self, policies, distribution))
        return table(self.store, "evaluations", run=self.scheduler.run)

    # ---------------------------------------------------------------- the jobs

    def spec(self, kind: str, config: dict[str, Any], inputs: dict[str, Any], edge: str, round_: int) -> JobSpec:
        """A job of ``kind`` on its input jobs' outputs (``inputs``: name -> key, or a list of keys)."""
        config = {"problem": self.problem, "seed": self.task.seed, **config}
        ids = {k: [self._identity_of(x) for x in v] if isinstance(v, list) else self._identity_of(v)
               for k, v in inputs.items()}
        ident = identity(kind, config, ids)
        key = store_key(ident, STAGES[kind].fingerprint(self.task.family, self.task.learner_kind))
        self._identities[key] = ident
        refs = {k: [self._ref(x) for x in v] if isinstance(v, list) else self._ref(v) for k, v in inputs.items()}
        return JobSpec(kind, key, ident, str(self.store.root.resolve()), config, refs, self.task.family,
                       self.task.learner_kind, edge, round_)

    def _identity_of(self, key: str | None) -> str | None:
        if key is None:
            return None
        if key not in self._identities:  # an artifact made elsewhere (a transfer's options)
            self._identities[key] = self.store.config(key).get("identity", key)
        return self._identities[key]

    def _ref(self, key: str | None) -> ArtifactRef | None:
        if key is None:
            return None
        ref = self.store.ref(key)
        if ref is None:
            raise StoreError(f"input artifact {key} is not in the catalog")
        return ref

    def train_inputs(self, previous: str | None, distribution: str | None) -> dict[str, Any]:
        """The edge's previous learner state, the companions its learner carries over (TD3's replay
        buffer), and D."""
        inputs: dict[str, Any] = {"policy": previous, "distribution": distribution}
        for kind in self.learner.carried:
            inputs[kind] = companion_identity(previous, kind) if previous else None
            if previous:
                self._identities[inputs[kind]] = companion_identity(self._identity_of(previous), kind)
        return inputs

    def train(self, o: int, chunk: int, previous: str | None, round_: int, distribution: str | None,
              budgets: Budgets) -> JobSpec:
        """Option o's training in round ``round_`` (its ``chunk``-th piece with ``avi.train_chunks`` > 1),
        continuing ``previous``."""
        q, _, t = self.options[o]
        chunks = self.task.avi.train_chunks
        config = {"source": q, "target": t, "learner": budgets.learner(o, chunk, chunks), "round": round_,
                  "start_sampling": self.task.avi.start_sampling, **budgets.stop(o)}
        if chunks > 1:  # only then: one job per option per round keeps its identity
            config["chunk"] = [chunk, chunks]
        label = option_name(self.names, q, t) + (f" [{chunk}/{chunks}]" if chunks > 1 else "")  # one ref per chunk
        return self.spec("train", config, self.train_inputs(previous, distribution), label, round_)

    def estimate(self, policies: list[str], distribution: str | None, i: int) -> JobSpec:
        """Stage 2 of a round: A-AVI's expected ADP, or R-AVI's bounds."""
        avi, ravi = self.task.avi, self.task.ravi
        if self.task.algorithm == "r-avi":
            cfg = {"method": "bounds", "bound_states": ravi.bound_states, "bound_rollouts": ravi.bound_rollouts,
                   "round": i, "start_sampling": avi.start_sampling}
        else:
            cfg = {"estimate_rollouts": avi.estimate_rollouts, "round": i, "start_sampling": avi.start_sampling}
            if avi.shared_estimate_rollouts:  # only then: the faithful setting keeps its identities
                cfg["shared_rollouts"] = True
        return self.spec("estimate", cfg, {"policies": policies, "distribution": distribution}, "", i)

    def plan(self, estimate: JobSpec) -> JobSpec:
        """Stage 3: value iteration on the ADP, or R-AVI's robust plan on the bounds."""
        avi, ravi, i = self.task.avi, self.task.ravi, estimate.round
        if self.task.algorithm == "r-avi":
            cfg = {"method": "robust", "vi_sweeps": ravi.vi_sweeps, "vi_tolerance": ravi.vi_tolerance,
                   "v_min": ravi.v_min, "round": i}
        else:
            cfg = {"vi_sweeps": avi.vi_sweeps, "vi_tolerance": avi.vi_tolerance, "v_min": avi.v_min, "round": i}
        return self.spec("plan", cfg, {"adp": estimate.key}, "", i)

    def collect(self, plan: JobSpec, policies: list[str], distribution: str | None) -> JobSpec:
        """Stage 4: walk the plan and add the arrivals to D."""
        return self.spec("collect", {"collect_rollouts": self.task.avi.collect_rollouts, "round": plan.round},
                         {"plan": plan.key, "policies": policies, "distribution": distribution}, "", plan.round)

    def evaluation(self, plan: JobSpec, policies: list[str], samples: int, i: int) -> JobSpec:
        """Stage 5: the final task under the plan; ``samples`` counts every sample up to round i."""
        return self.spec("evaluate", {"episodes": self.task.evaluation.episodes, "clock": self.task.evaluation.clock,
                                     "samples": samples, "round": i},
                         {"plan": plan.key, "policies": policies}, "", i)

    def report(self, evaluation: JobSpec, rounds: int, cached: bool) -> None:
        row = self.store.read(evaluation.key).iloc[0]
        wall = self.scheduler.wall_of(evaluation.key)
        self.echo(f"round {evaluation.round:>2}/{rounds}  samples {int(row.samples):>11,}  "
                  f"success {row.success_rate:.3f}  return {row.discounted_return:.3f}  wall {wall:6.1f}s  "
                  f"plan {row.plan}")
        if self.on_round is not None:
            self.on_round(evaluation.round, row, wall, cached)

    def plan_options(self, plan_key: str) -> list[int]:
        """The options the plan walks from the initial region, in order."""
        frame = self.store.read(plan_key)
        policy = np.array([*frame.option.to_numpy(), -1])  # the "none" sink has no option
        path = plan_path(policy, self.task.edges, self.task.regions.initial)
        index = {(q, j): o for o, (q, j, _) in enumerate(self.options)}
        return [index[(q, int(policy[q]))] for q in path if policy[q] >= 0 and (q, int(policy[q])) in index]

    def estimated_success(self, plan: JobSpec) -> list[float | None]:
        """Each option's success in its estimation rollouts this round (None without a success column)."""
        adp = self.store.read(plan.inputs["adp"].key)
        if "success" not in adp:
            return [None] * len(self.options)
        first = adp.drop_duplicates(["source", "option"]).set_index(["source", "option"]).success
        return [float(first.get((self.names[q], j), np.nan)) for q, j, _ in self.options]


class Rounds:
    """A-AVI's rounds as one job graph.

    Edge o's training in round i needs its round i-1 option, the D that round i-lag's collect made, and
    the budgets that round i-lag's plan granted. The round's estimate needs all its options; the plan,
    the estimate; the collect, the plan and the D that round i-1's collect made; the evaluation, the
    plan and the collect (its sample count takes in every job up to it).

    - ``lag = 1`` (the paper, ``avi.pipelined = false``): a round starts once the previous one is
      collected; only the previous round's evaluation runs beside its training.
    - ``lag = 2`` (``avi.pipelined``): an edge's round i+1 starts as soon as its round i is trained,
      from round i-1's D. Round i's estimate, plan, collect and evaluation run beside round i+1's
      training, and adaptive budgets lag the same way.

    The scheduler runs the oldest round's jobs first, and a round's train jobs start longest first
    (by the env steps each edge took in the round before), which shortens the wait for its last one.
    Every job is decided from stored outputs alone, so a resumed run makes the same jobs.
    """

    def __init__(self, graph: AAVI, policies: list[str] | None, distribution: str | None) -> None:
        self.graph, self.avi = graph, graph.task.avi
        self.rounds, self.n, self.lag = self.avi.rounds, len(graph.options), 2 if self.avi.pipelined else 1
        self.first = Budgets(self.avi, graph.task.learner_config(), graph.learner.budget, self.n)
        self.distribution = distribution  # every round's D without alternation
        self.budgets = dict.fromkeys(range(1, self.lag + 1), self.first)  # round -> its grants and stop rules
        self.made_by = dict.fromkeys(range(1, self.lag + 1), distribution)  # round -> the D it trains from
        self.chunk_of: dict[str, tuple[int, int]] = {}  # train job key -> (option, chunk)
        self.trained: defaultdict[int, list[str]] = defaultdict(lambda: [""] * self.n)  # round -> its options
        self.metas: defaultdict[int, list[dict[str, Any]]] = defaultdict(lambda: [{} for _ in range(self.n)])
        self.samples: defaultdict[int, int] = defaultdict(int)
        self.waiting = {1: list(enumerate(policies or [None] * self.n))}  # round -> (option, previous)
        self.plans: dict[int, JobSpec] = {}
        self.collected: set[int] = set()
        self.evaluated, self.counted = 0, 0  # the last round evaluated, and the samples up to it

    def start(self) -> list[JobSpec]:
        return self._released()

    def done(self, outcome: Outcome) -> list[JobSpec]:
        spec, made = outcome.spec, []
        i = spec.round
        if STAGES[spec.kind].counts_samples:
            self.samples[i] += int(outcome.meta["samples"])
        if spec.kind == "train":
            made += self._trained(outcome)
        elif spec.kind == "estimate":
            made.append(self.graph.plan(spec))
        elif spec.kind == "plan":
            self.plans[i] = spec
            self._grant()
            made += self._collect(i)
        elif spec.kind == "collect":
            self.made_by[i + self.lag] = spec.key
            made += self._collect(i + 1)
        elif spec.kind == "evaluate":
            self.graph.report(spec, self.rounds, outcome.cached)
        return made + self._released() + self._evaluations()

    def _d(self, i: int) -> str | None:
        return self.made_by[i] if self.avi.alternation else self.distribution

    def _train(self, o: int, i: int, chunk: int, previous: str | None) -> JobSpec:
        spec = self.graph.train(o, chunk, previous, i, self._d(i), self.budgets[i])
        self.chunk_of[spec.key] = (o, chunk)
        return spec

    def _released(self) -> list[JobSpec]:
        """The train jobs of each waiting round whose D and budgets are known, longest first."""
        ready = [i for i in sorted(self.waiting)
                 if i in self.budgets and (not self.avi.alternation or i in self.made_by)]
        made: list[JobSpec] = []
        for i in ready:
            last = self.metas.get(i - 1)
            edges = sorted(self.waiting.pop(i), key=lambda e: -int(last[e[0]].get("samples", 0)) if last else 0)
            made += [self._train(o, i, 1, previous) for o, previous in edges]
        return made

    def _trained(self, outcome: Outcome) -> list[JobSpec]:
        """An edge's chunk is in: its next chunk, or (the edge's round trained) the next round's wait
        and, once every edge is trained, the round's estimate."""
        spec, i, chunks = outcome.spec, outcome.spec.round, self.avi.train_chunks
        o, chunk = self.chunk_of[spec.key]
        self.metas[i][o] = merged_meta(self.metas[i][o], outcome.meta)
        if chunk < chunks and not outcome.meta.get("stopped_early"):
            return [self._train(o, i, chunk + 1, spec.key)]
        self.trained[i][o] = spec.key
        if chunks > 1:  # the round's option under the edge's own name (transfer, status, show)
            q, _, t = self.graph.options[o]
            self.graph.store.add_ref(self.graph.scheduler.run, spec.key, "train",
                                     option_name(self.graph.names, q, t), i, self.graph.scheduler.wall())
        if i < self.rounds:
            self.waiting.setdefault(i + 1, []).append((o, spec.key))
        return [self.graph.estimate(self.trained[i], self._d(i), i)] if all(self.trained[i]) else []

    def _grant(self) -> None:
        """Round i+lag's budgets from round i's outcomes and plan, in round order (the pool carries over)."""
        i = max(self.budgets) - self.lag + 1
        while i in self.plans and i + self.lag <= self.rounds:
            after = self.first
            if self.first.on:
                after = self.budgets[i + self.lag - 1].copy()  # the pool as the grants before it left it
                after.extra = list(self.budgets[i].extra)  # what round i was granted, which its metas used
                plan = self.plans[i]
                after.next_round(self.metas[i], self.graph.plan_options(plan.key), self.graph.estimated_success(plan))
            self.budgets[i + self.lag] = after
            i += 1

    def _collect(self, i: int) -> list[JobSpec]:
        """Round i's collect, once its plan and round i-1's D are in."""
        d = i - 1 + self.lag  # the round that trains from round i-1's D
        if not self.avi.alternation or i not in self.plans or d not in self.made_by or i in self.collected:
            return []
        self.collected.add(i)
        return [self.graph.collect(self.plans[i], self.trained[i], self.made_by[d])]

    def _evaluations(self) -> list[JobSpec]:
        """Evaluations in round order, each once its round's last counted job (collect, else plan) is in."""
        made = []
        while self.evaluated < self.rounds and (
                self.evaluated + 1 + self.lag in self.made_by if self.avi.alternation
                else self.evaluated + 1 in self.plans):
            self.evaluated += 1
            i = self.evaluated
            self.counted += self.samples[i]
            made.append(self.graph.evaluation(self.plans[i], self.trained[i], self.counted, i))
        return made


class Transfer:
    """R-AVI's transfer (``AAVI.plan_only``): bounds → robust plan → evaluation with stored options."""

    def __init__(self, graph: AAVI, policies: list[str], distribution: str | None) -> None:
        self.graph, self.policies, self.distribution, self.samples = graph, policies, distribution, 0

    def start(self) -> list[JobSpec]:
        return [self.graph.estimate(self.policies, self.distribution, 1)]

    def done(self, outcome: Outcome) -> list[JobSpec]:
        spec = outcome.spec
        if spec.kind == "estimate":
            self.samples = int(outcome.meta["samples"])
            return [self.graph.plan(spec)]
        if spec.kind == "plan":
            return [self.graph.evaluation(spec, self.policies, self.samples, 1)]
        self.graph.report(spec, 1, outcome.cached)
        return []


def expected_jobs(task: Task) -> int:
    if task.algorithm in WHOLE_TASK:
        return 3 * task.avi.rounds  # train, plan, evaluate
    per_round = sum(map(len, task.edges)) * task.avi.train_chunks + 3 + int(task.avi.alternation)  # train…, estimate,
    # plan, (collect), evaluate
    return per_round * task.avi.rounds
