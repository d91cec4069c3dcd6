"""The final task's success under each option clock (``evaluation.clock``, FIDELITY Q23), from a store.

    python bench/option_clock.py --store S RUN [--rounds 3-6] [--results-data docs/results/data/EXP]

For each round: the success the evaluate stage recorded, then the round's hierarchical policy again
on the same episodes (the evaluate job's own seeded stream), once with the clock the run evaluated
with and once with the other. The first must equal the recorded success: that checks the replay.
``--results-data`` keeps the other clock's successes as an experiment folder (``task`` "TASK (CLOCK
clock, replayed)", written after each round), so a figure's ``"with"`` draws them beside the run.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import pandas as pd

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from avi_orch import open_store  # noqa: E402
from avi_orch.api import Run, RunError  # noqa: E402
from avi_orch.results_data import check_experiment_folder, code_version, export_replay  # noqa: E402
from avi_orch.stages.common import JobSpec  # noqa: E402
from avi_orch.task import WHOLE_TASK  # noqa: E402


def rounds_of(text: str | None, last: int) -> list[int]:
    if text is None:
        return list(range(1, last + 1))
    first, _, end = text.partition("-")
    if not (first.isdigit() and (end or first).isdigit()):
        sys.exit(f"option_clock: error: --rounds {text!r}: give a round or a range, e.g. 3-6")
    return [r for r in range(int(first), int(end or first) + 1) if 1 <= r <= last]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--store", required=True)
    ap.add_argument("run")
    ap.add_argument("--rounds", help="a round or a range, e.g. 3-6 (default: every evaluated round)")
    ap.add_argument("--results-data", help="an experiment folder to keep the other clock's successes in")
    args = ap.parse_args()
    if args.results_data:
        try:
            check_experiment_folder(args.results_data, kind="replay")
        except ValueError as exc:
            sys.exit(f"option_clock: error: --results-data: {exc}")
    import torch

    torch.set_num_threads(1)  # as the worker that ran the evaluate job: the same float sums
    if not Path(args.store, "catalog.sqlite").is_file():
        sys.exit(f"option_clock: error: --store {args.store}: not a store (no catalog.sqlite)")
    store = open_store(args.store, readonly=True)
    if store.run_info(args.run) is None:
        sys.exit(f"option_clock: error: no run {args.run!r} in {args.store}; see 'avi-orch runs --store'")
    run = Run(store, args.run)
    task = run.task
    if task.algorithm in WHOLE_TASK:
        sys.exit(f"option_clock: error: {args.run} is a {task.algorithm} run: one policy, one clock")
    refs = store.run_refs(args.run)
    evaluations = refs[refs.stage == "evaluate"].set_index("round")
    ev = run.evaluations.set_index("iteration")
    rounds = rounds_of(args.rounds, int(ev.index.max()) if len(ev) else 0)
    if not rounds:
        sys.exit(f"option_clock: error: {args.run} has no evaluated round {args.rounds or ''}; rounds are "
                 f"1..{int(ev.index.max()) if len(ev) else 0}")
    print(f"{args.run}: success over each evaluate job's own episodes, with the clock it ran with (jobs made "
          "before evaluation.clock existed ran with the episode's) and with the other")
    print(f"{'round':>5} {'samples':>11} {'episodes':>8} {'recorded':>9} {'replayed':>9} {'clock':>8} "
          f"{'other clock':>11}")
    replayed, version = [], code_version(ROOT)  # the code that replays, before the checkout can move on
    for r in rounds:
        try:
            policy = run.policy(r)
        except RunError as exc:
            sys.exit(f"option_clock: error: {exc}")
        job = store.config(evaluations.loc[r, "key"])  # the evaluate job's config: its seed and episodes
        recorded = job.get("clock", "episode")
        problem, successes = policy.problem, []
        for clock in (recorded, "episode" if recorded == "option" else "option"):
            rng = np.random.default_rng(JobSpec("evaluate", "", job["identity"], "", {"seed": job["seed"]}).seed)
            starts = problem.initial_starts(problem.regions.initial, int(job["episodes"]), rng)
            ro = problem.task_rollouts(policy.actors, policy.choice, starts, rng, option_clock=clock == "option")
            successes.append(float(ro.reached.mean()))
        print(f"{r:>5} {int(ev.loc[r, 'samples']):>11,} {int(job['episodes']):>8} {ev.loc[r, 'success_rate']:>9.3f} "
              f"{successes[0]:>9.3f} {recorded:>8} {successes[1]:>11.3f}", flush=True)
        if args.results_data:
            other = "episode" if recorded == "option" else "option"
            row = ev.loc[[r]].reset_index().drop(columns=["discounted_return", "crash_rate"], errors="ignore")
            replayed.append(row.assign(task=f"{task.name} ({other} clock, replayed)", success_rate=successes[1],
                                       recorded_success_rate=ev.loc[r, "success_rate"], recorded_clock=recorded,
                                       replayed_recorded_clock=successes[0]))
            export_replay(pd.concat(replayed, ignore_index=True), args.results_data,
                          {"replay_of": args.run, "store": str(Path(args.store).resolve()), "clock": other}, version)


if __name__ == "__main__":
    try:
        main()
    except KeyboardInterrupt:  # it only reads the store: nothing to clean up
        sys.exit("option_clock: interrupted")
