"""The A-AVI stages (facts §4.2) and their registry: train, estimate, plan, collect, evaluate.

``STAGES`` is the one list of stages that everything else reads: which module computes a stage
(its code fingerprint covers that module), what kind of artifact it writes, which results table is
built from its outputs, whether its rollouts count as samples, and whether it runs the options
(then the learner's code is part of its fingerprint too). ``execute`` is the worker entry point.
"""

from __future__ import annotations

import importlib
import os
import time
import traceback
from dataclasses import dataclass, field

import pandas as pd

from avi_orch.families import FAMILIES
from avi_orch.keys import companion_identity, fingerprint
from avi_orch.learners import LEARNERS
from avi_orch.stages.common import JobSpec, StageOutput, remember_table
from avi_orch.store.payloads import Arrays, ArtifactRef, write_payload


@dataclass(frozen=True)
class Stage:
    name: str
    module: str  # defines ``run(spec) -> StageOutput``
    output: str  # the artifact kind it writes
    table: str  # the results table built from its outputs
    counts_samples: bool  # its rollouts are samples on the x-axis (facts §7.1)
    uses_learner: bool  # it runs the options, so the learner's code is part of its fingerprint
    companion_tables: dict[str, str] = field(default_factory=dict)  # companion kind -> results table

    def run(self, spec: JobSpec) -> StageOutput:
        return importlib.import_module(self.module).run(spec)

    def fingerprint(self, family: str, learner: str) -> str:
        """The code that computes this stage's jobs for ``family`` and ``learner``."""
        modules = [self.module, __name__, FAMILIES.module_of(family)]
        if self.uses_learner:
            modules.append(LEARNERS.module_of(learner))
        return fingerprint(*modules)


STAGES: dict[str, Stage] = {s.name: s for s in (
    Stage("train", "avi_orch.stages.train", "policy", "", True, True, {"training": "training"}),
    Stage("estimate", "avi_orch.stages.estimate", "adp", "adp", True, True),
    Stage("plan", "avi_orch.stages.plan", "plan", "plans", False, False),
    Stage("collect", "avi_orch.stages.collect", "distribution", "distributions", True, True),
    Stage("evaluate", "avi_orch.stages.evaluate", "evaluation", "evaluations", False, True),
)}


def execute(spec: JobSpec) -> JobResult:
    """Worker entry point: run one job and write its payloads; errors come back as text."""
    start = time.time()
    try:
        out = STAGES[spec.kind].run(spec)
        companions = [write_payload(spec.root, kind, companion_identity(spec.key, kind),
                                    Arrays(part) if isinstance(part, dict) else part)
                      for kind, part in out.companions.items()]
        meta = dict(out.meta)
        if companions:
            meta["companions"] = {ref.kind: ref.key for ref in companions}
        ref = write_payload(spec.root, STAGES[spec.kind].output, spec.key, out.payload)
        if isinstance(out.payload, pd.DataFrame):  # the round's next stage may run in this process
            remember_table(spec.key, out.payload)
        for path in (*spec.checkpoint.parent.glob(f"{spec.key}.*"), spec.progress_file):
            path.unlink(missing_ok=True)
        return JobResult(spec.key, ref, meta, os.getpid(), start, time.time(), companions=companions)
    except Exception:
        return JobResult(spec.key, None, {}, os.getpid(), start, time.time(), traceback.format_exc())


@dataclass
class JobResult:
    key: str
    ref: ArtifactRef | None
    meta: dict
    pid: int
    start: float
    end: float
    error: str = ""
    companions: list[ArtifactRef] = field(default_factory=list)  # payloads written beside the output


__all__ = ["STAGES", "JobResult", "JobSpec", "Stage", "StageOutput", "execute"]
