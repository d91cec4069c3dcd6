"""Adaptive budgets (``avi.stop_success``): each option's grant and stop rule in a round, from the
previous round's stored outputs (docs/TASKS.md)."""

from __future__ import annotations

import copy
from typing import Any

import numpy as np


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


def merged_meta(total: dict[str, Any], part: dict[str, Any]) -> dict[str, Any]:
    """An edge's round from its chunks' metas: budget used summed, stopped early if its last chunk did."""
    if not total:
        return dict(part)
    return total | part | {"used": int(total.get("used", 0)) + int(part.get("used", 0)),
                           "samples": int(total.get("samples", 0)) + int(part.get("samples", 0))}
