"""AntMaze benchmark: TD3 throughput against a plain single-file TD3, then A-AVI rounds at a stated budget.

1. Throughput on one core at the reference's sizes (300-300, batch 100, one update per env step):
   avi-orch's TD3 loop (``train_td3`` in AntMaze's edge start -> r1) and ``bench/plain_td3.py``,
   alternated A B A B so that drift hits both; it prints env steps/s (= updates/s), the update
   and env-step costs, and the ratio. Then the critic updates of a round's 3 edges as 3 separate
   models against one stacked model (batched matmuls), to see whether stacking the edges pays.
2. ``jobs/ant_maze.toml`` (or ``--task``: ``jobs/ant_push.toml``, ``jobs/ant_fall.toml``) through
   the real process pool for ``--rounds`` rounds with
   ``--steps`` counted TD3 steps per option per round (the paper: 100,000 and 50 rounds).
   ``--task jobs/ant_maze_flat.toml`` runs the flat baseline instead (one TD3 policy, 300k steps
   per round unless ``--steps`` says otherwise).
   Per round, from the store: samples, wall time, success rate of the hierarchical policy,
   and per option the estimated probability of reaching its target (P̂ from the ADP table)
   and its recent training-episode success.

    python bench/ant_bench.py [--rounds 1] [--steps 100000] [--store artifacts/bench-ant] [--no-train]
                              [--set avi.stop_success=0.8 ...] [--until 0.8] [--wall-budget 7200] [--name RUN]
                              [--task jobs/ant_push.toml]
    python bench/ant_bench.py --report ant-maze-100000     # the report again, from the store
"""

from __future__ import annotations

import argparse
import itertools
import os
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "bench"))


def ours(total: int, warmup: int = 500, train_every: int = 1, autograd: bool = False) -> dict[str, float]:
    import torch

    from avi_orch.families import FAMILIES
    from avi_orch.learners.td3 import TD3, TD3Config, TD3Progress, train_td3
    from avi_orch.task import load_task

    torch.set_num_threads(1)
    task = load_task(ROOT / "jobs" / "ant_maze.toml")
    problem = FAMILIES.get(task.family).problem(task.problem())
    agent = TD3(problem.obs_dim, problem.act_dim, problem.action_scale, TD3Config(train_every=train_every), 0)
    if autograd:  # the same step by autograd: the "before" of the hand-written gradients
        agent.update = agent.update_autograd  # type: ignore[method-assign]
    env = problem.edge_env(0, 1)
    rng = np.random.default_rng(0)

    def sampler(n: int, r: np.random.Generator) -> np.ndarray:
        return problem.initial_starts(0, n, r)

    progress = TD3Progress()
    train_td3(agent, env, sampler, progress, warmup, 0)  # fill the buffer first, as the plain loop does
    t0 = time.perf_counter()
    train_td3(agent, env, sampler, progress, 0, total)
    wall = time.perf_counter() - t0
    n = 300
    t1 = time.perf_counter()
    for _ in range(n):
        agent.update()
    update_ms = 1000 * (time.perf_counter() - t1) / n
    state = problem.batch.reset(sampler(1, rng), rng)
    t2 = time.perf_counter()
    for t in range(n):
        obs = problem.batch.obs(state, t)[0]
        state = problem.batch.step(state, agent.act(obs, True)[None])
    env_ms = 1000 * (time.perf_counter() - t2) / n
    return {"steps_per_s": progress.steps / wall, "update_ms": update_ms, "env_ms": env_ms}


def update_bursts(rounds: int = 40, burst: int = 50) -> dict[str, float]:
    """The train step alone, avi-orch's (hand-written and autograd) and the plain loop's, from replay
    buffers holding the same random transitions, in bursts of ``burst`` updates taken in turn,
    ``rounds`` times: each round's ratios are of neighbouring bursts, so the machine's drift (large
    on these shared cores) hits all three alike. Returns median ms per update and median ratios."""
    import plain_td3
    import torch

    from avi_orch.learners.td3 import TD3, TD3Config

    torch.set_num_threads(1)
    rng = np.random.default_rng(0)
    n = 5000
    obs, act = rng.normal(size=(n, 30)).astype(np.float32), rng.uniform(-30, 30, (n, 8)).astype(np.float32)
    rew, nxt = -rng.uniform(0, 10, n).astype(np.float32), rng.normal(size=(n, 30)).astype(np.float32)
    ours_, autograd = (TD3(30, 8, np.full(8, 30.0), TD3Config(), 0) for _ in range(2))
    plain = plain_td3.PlainTD3()
    for i in range(n):
        for add in (ours_.remember, autograd.remember, plain.add):
            add(obs[i], act[i], float(rew[i]), nxt[i], False)
    steps = {"hand-written": ours_.update, "autograd": autograd.update_autograd, "plain": plain.update}
    ms: dict[str, list[float]] = {k: [] for k in steps}
    for r in range(rounds + 2):
        for name, update in steps.items():
            t0 = time.perf_counter()
            for _ in range(burst):
                update()
            if r >= 2:  # two rounds of warm-up
                ms[name].append(1000 * (time.perf_counter() - t0) / burst)
    a, g, p = (np.array(ms[k]) for k in steps)
    return {"hand-written": float(np.median(a)), "autograd": float(np.median(g)), "plain": float(np.median(p)),
            "hand-written / plain": float(np.median(a / p)), "hand-written / autograd": float(np.median(a / g)),
            "autograd / plain": float(np.median(g / p))}


def throughput(steps: int) -> None:
    import plain_td3

    variants = {"avi-orch": ours, "avi-orch autograd": lambda n: ours(n, autograd=True), "plain": plain_td3.main,
                "avi-orch train_every=2": lambda n: ours(n, train_every=2)}
    results: dict[str, list[dict[str, float]]] = {name: [] for name in variants}
    for trial in range(2):
        for name, fn in variants.items():
            r = fn(steps)
            results[name].append(r)
            print(f"  trial {trial + 1} {name:22}: {r['steps_per_s']:6.1f} env steps/s, "
                  f"update {r['update_ms']:.2f} ms, env step {r['env_ms']:.3f} ms", flush=True)
    mean = {name: float(np.mean([r["steps_per_s"] for r in rs])) for name, rs in results.items()}
    u = update_bursts()
    print(f"TD3 update on one core (40 rounds of 50-update bursts in turn, medians): hand-written "
          f"{u['hand-written']:.2f} ms, autograd {u['autograd']:.2f} ms, plain loop {u['plain']:.2f} ms; "
          f"hand-written / plain {u['hand-written / plain']:.3f}, hand-written / autograd "
          f"{u['hand-written / autograd']:.3f}, autograd / plain {u['autograd / plain']:.3f}")
    print(f"TD3 env steps/s on one core (300-300, batch 100): avi-orch {mean['avi-orch']:.1f} "
          f"(= updates/s), plain {mean['plain']:.1f} (= updates/s), ratio {mean['avi-orch'] / mean['plain']:.2f}x; "
          f"with the paper's one update per 2 env steps {mean['avi-orch train_every=2']:.1f} "
          f"({mean['avi-orch train_every=2'] / mean['plain']:.2f}x)")


def stacked(agents: int = 3, n: int = 300) -> None:
    """Would one stacked model for a round's edges be faster? Critic updates of K agents, as K separate
    ``TwinCritic`` modules or as one module with (2K, ·, ·) weights and batched matmuls (the same FLOPs)."""
    import torch
    from torch import nn

    from avi_orch.learners.td3 import TwinCritic

    torch.set_num_threads(1)
    obs, act, target = torch.randn(100, 30), torch.randn(100, 8), torch.randn(100)
    separate = [TwinCritic(30, 8, (300, 300)) for _ in range(agents)]
    opts = [torch.optim.Adam(c.parameters(), fused=True) for c in separate]
    k = 2 * agents

    def weights(fan_in: int, fan_out: int) -> tuple[nn.Parameter, nn.Parameter]:
        b = fan_in ** -0.5
        return (nn.Parameter(torch.empty(k, fan_in, fan_out).uniform_(-b, b)),
                nn.Parameter(torch.empty(k, 1, fan_out).uniform_(-b, b)))

    (w1, b1), (w2, b2), (w3, b3) = weights(30, 300), weights(308, 300), weights(300, 1)
    opt = torch.optim.Adam([w1, b1, w2, b2, w3, b3], fused=True)

    def one_separate() -> None:
        for critics, o in zip(separate, opts, strict=True):
            q = critics(obs, act)
            loss = nn.functional.huber_loss(q, target.expand_as(q), reduction="sum") / len(target)
            o.zero_grad()
            loss.backward()
            o.step()

    def one_stacked() -> None:
        x = torch.relu(torch.baddbmm(b1, obs.expand(k, -1, -1), w1))
        x = torch.relu(torch.baddbmm(b2, torch.cat([x, act.expand(k, -1, -1)], -1), w2))
        q = torch.baddbmm(b3, x, w3).squeeze(-1)
        loss = nn.functional.huber_loss(q, target.expand(k, -1), reduction="none").mean(1).sum()
        opt.zero_grad()
        loss.backward()
        opt.step()

    times: dict[str, list[float]] = {"separate": [], "stacked": []}
    for _ in range(2):
        for name, fn in (("separate", one_separate), ("stacked", one_stacked)):
            for _ in range(20):
                fn()
            t0 = time.perf_counter()
            for _ in range(n):
                fn()
            times[name].append(1000 * (time.perf_counter() - t0) / n)
    a, b = np.mean(times["separate"]), np.mean(times["stacked"])
    print(f"critic updates of {agents} agents, one core: separate {a:.2f} ms, one stacked model {b:.2f} ms "
          f"(ratio {a / b:.2f}x)")


def train(rounds: int, steps: int | None, store_root: str, workers: int, settings: list[str] | None = None,
          name: str | None = None, until: float = 0.8, wall_budget: float = float("inf"),
          task_file: Path = ROOT / "jobs" / "ant_maze.toml", results_data: str | None = None) -> None:
    """The ant task round after round until the task success reaches ``until`` or the run's wall clock passes
    ``wall_budget`` seconds (checked after each round), at most ``rounds`` rounds. Each step re-runs the
    task with one more round: the finished rounds are found in the store, so an interrupted benchmark
    resumes where it stopped (run it again with the same arguments). ``results_data``: an experiment
    folder the run is exported into after each round (``avi-orch run --results-data``)."""
    import tomllib

    from avi_orch import open_store
    from avi_orch.progress import progress_printer
    from avi_orch.results_data import export
    from avi_orch.runs import job_graph, prepare_run, run_lock
    from avi_orch.scheduler import Scheduler, process_pool
    from avi_orch.task import apply_overrides, task_from_dict
    from avi_orch.tracking import check_results_data

    if results_data is not None:
        check_results_data(results_data)

    settings = ([f"learner.steps={steps}"] if steps is not None else []) + list(settings or [])
    # the settings are checked before the store is made: bad input writes nothing
    checked = task_from_dict(apply_overrides(tomllib.loads(task_file.read_text()), settings), str(task_file))
    steps = getattr(checked.learner, "steps", steps)  # TD3's budget (an ARS task has iterations)
    run = name or f"{task_file.stem.replace('_', '-')}-{steps}"
    store = open_store(store_root, create=True)
    print(f"{task_file.name}: up to {rounds} rounds x {steps:,} TD3 steps per option (paper: 50 x 100,000), {workers} "
          f"worker{'s' * (workers != 1)}, until success >= {until} or {wall_budget:g} s of wall; settings {settings}; "
          f"run {run}")
    with run_lock(store, run):  # as `avi-orch run`: `avi-orch runs` and `status` see it running
        for r in range(1, rounds + 1):
            document = apply_overrides(tomllib.loads(task_file.read_text()), [f"avi.rounds={r}", *settings])
            task = task_from_dict(document, str(task_file))
            offset = prepare_run(store, task, run, force=True)
            scheduler = Scheduler(store, run, lambda: process_pool(workers), clock_offset=offset,
                                  on_event=progress_printer(print, False), slots=workers + 1)
            try:
                job_graph(task, store, scheduler, print).run()  # A-AVI, or the flat baseline (ant_maze_flat)
            finally:
                scheduler.close()
            if results_data is not None:
                export(store, [run], results_data)
            last = store.table("evaluations", run=run).iloc[-1]
            if last.success_rate >= until or last.wall_seconds >= wall_budget:
                break
        store.set_status(run, "done")
    if results_data is not None:
        export(store, [run], results_data)  # the final status
    report(store, run, task.avi.estimate_rollouts)


CHUNK = r" \[\d+/\d+\]$"  # a chunked train job's label suffix


def report(store, run: str, estimate_rollouts: int = 50) -> None:
    """Per round, from the store: samples, wall, success, and per option P̂(reach target) and recent success."""
    ev = store.table("evaluations", run=run)
    adp = store.table("adp", run=run)
    jobs = store.table("jobs", run=run)
    training = store.table("training", run=run)
    for _, row in ev.iterrows():
        i = int(row.iteration)
        print(f"round {i}: samples {int(row.samples):,}, wall {row.wall_seconds:.0f} s, "
              f"success {row.success_rate:.3f} over {int(row.episodes)} episodes, plan {row.plan}")
        train_jobs = jobs[(jobs.kind == "train") & (jobs["round"] == i) & (jobs.status == "done")]
        train_jobs = train_jobs.assign(edge=train_jobs.edge.str.replace(CHUNK, "", regex=True))  # avi.train_chunks
        episodes = training[training["round"] == i]
        estimated = adp[adp.iteration == i]
        if len(estimated):
            edges = [e for e, _ in estimated.groupby(["source", "target"], sort=False)]
        else:  # the flat baseline: nothing is estimated
            edges = [tuple(e.split("->")) for e in dict.fromkeys(train_jobs.edge)]
        for source, target in edges:
            reach = float("nan")
            if len(estimated):
                rows = estimated[(estimated.source == source) & (estimated.target == target)]
                reach = float(rows.loc[rows.successor == target, "probability"].sum())
            edge = f"{source}->{target}"
            job = train_jobs[train_jobs.edge == edge]
            meta = store.meta(job.key.iloc[-1]) if len(job) else {}
            seconds = float(job.seconds.sum()) if len(job) else float("nan")
            last = episodes[episodes.edge.str.replace(CHUNK, "", regex=True) == edge].tail(50)
            estimate = (f"P(reach {target}) ~ {reach:.3f} (discounted by steps, {estimate_rollouts} rollouts)"
                        if len(estimated) else "not estimated (flat)")
            print(f"  option {edge}: {estimate}, last 50 training episodes' success {last.success.mean():.2f} "
                  f"and final distance {last.distance.mean():.2f}, {int(job.samples.sum()) if len(job) else 0:,} "
                  f"steps in {len(job)} train job(s), {seconds:.0f} s")
            # the reward is -distance to the target: how close did training get? (TD3 options' replay buffer)
            if "replay" in meta.get("companions", {}):
                replay = store.read(meta["companions"]["replay"])
                n, ptr = len(replay["rew"]), int(replay["ptr"])
                rew = replay["rew"][np.r_[ptr:n, 0:ptr] if ptr < n else np.arange(n)]
                warm = f"warm-up (noisy initial policy) {-rew[:meta['warmup']].mean():.2f}, " if meta["warmup"] else ""
                print(f"    mean distance to {target}'s centre per training step: {warm}"
                      f"first 10k steps of the round {-rew[n - meta['samples']:][:10_000].mean():.2f}, "
                      f"last 10k {-rew[-10_000:].mean():.2f}")


def report_data(folder: Path, run: str) -> None:
    """The per-round table of RUN from an experiment folder (the committed CSVs; no store), as docs/RESULTS.md
    prints it: each option cell is P̂ / success of the last 50 training episodes / their mean final
    distance to the target's centre / counted steps trained that round."""
    import pandas as pd

    from avi_orch.results_data import read_checked

    try:
        data = read_checked(folder)
    except ValueError as exc:
        sys.exit(f"ant_bench: error: --data {exc}")
    needed = {"evaluations": ("run", "iteration", "samples", "success_rate", "wall_seconds", "plan"),
              "training": ("run", "round", "edge", "samples")}
    for name, columns in needed.items():
        missing = [c for c in columns if c not in data[name]]
        if missing and not (name == "training" and data[name].empty):
            sys.exit(f"ant_bench: error: --data {folder}: {name}.csv lacks {', '.join(missing)}; it is not an "
                     "export of bench/export_results.py (repair it from git or export it again)")
    ev = data["evaluations"]
    # older exports lack the last-50 and P̂ columns: they print as '?' and 'n/a'
    tr = data["training"].reindex(columns=[*needed["training"], "success_recent", "distance_recent", "p_reach"])
    ev, tr = ev[ev.run == run], tr[tr.run == run]
    if ev.empty:
        sys.exit(f"ant_bench: error: --report {run}: no such run in {folder}; give one of "
                 f"{', '.join(sorted(set(data['evaluations'].run)))}")
    plan = str(ev.plan.dropna().iloc[-1]).split(" -> ") if ev.plan.notna().any() else []
    on_plan = [f"{a}->{b}" for a, b in itertools.pairwise(plan)]
    edges = [e for e in on_plan if e in set(tr.edge)] + [e for e in dict.fromkeys(tr.edge) if e not in on_plan]

    def number(value: float, spec: str, missing: str = "?") -> str:
        return format(value, spec) if pd.notna(value) else missing

    print("| " + " | ".join(["round", "samples", "wall", "task success", *(e.replace("->", " → ") for e in edges)])
          + " |")
    print("|---" * (4 + len(edges)) + "|")
    for _, row in ev.sort_values("iteration").iterrows():
        cells = []
        for edge in edges:
            o = tr[(tr["round"] == row.iteration) & (tr.edge == edge)]
            cells.append("—" if o.empty else " / ".join([
                number(o.p_reach.iloc[0], ".3f", "n/a"), number(o.success_recent.iloc[0], ".2f"),
                number(o.distance_recent.iloc[0], ".2f"), f"{int(o.samples.iloc[0]):,}"]))
        print("| " + " | ".join([str(int(row.iteration)), f"{int(row.samples):,}", f"{row.wall_seconds:,.0f} s",
                                 f"{row.success_rate:.3f}", *cells]) + " |")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--rounds", type=int, default=1)
    parser.add_argument("--steps", type=int, help="counted TD3 steps per option per round (default: the task "
                        "file's learner.steps, 100,000 in the ant presets)")
    parser.add_argument("--throughput-steps", type=int, default=1500)
    parser.add_argument("--store", default=str(ROOT / "artifacts" / "bench-ant"))
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--no-throughput", action="store_true")
    parser.add_argument("--no-train", action="store_true")
    parser.add_argument("--report", metavar="RUN", help="only print the per-round report of RUN from --store "
                        "(or, with --data, its Markdown table from an experiment folder)")
    parser.add_argument("--data", type=Path, metavar="DIR", help="with --report: read the run from this experiment "
                        "folder's CSVs instead of a store, e.g. docs/results/data/antmaze-aavi-seeds")
    parser.add_argument("--set", dest="settings", action="append", default=[], metavar="KEY=VALUE",
                        help="a task setting over the task file, e.g. avi.stop_success=0.8 (repeatable)")
    parser.add_argument("--name", help="run name (default: the task file's stem and STEPS, e.g. ant-maze-100000)")
    parser.add_argument("--task", type=Path, default=ROOT / "jobs" / "ant_maze.toml",
                        help="the ant task file of the A-AVI rounds (default jobs/ant_maze.toml)")
    parser.add_argument("--until", type=float, default=0.8, help="stop once the task success reaches this")
    parser.add_argument("--wall-budget", type=float, default=float("inf"), help="stop after this many seconds")
    parser.add_argument("--results-data", metavar="DIR",
                        help="export the run into this experiment folder after each round, e.g. "
                             "docs/results/data/antmaze-aavi-seeds")
    args = parser.parse_args()
    if args.data and not args.report:
        parser.error("--data goes with --report RUN: it prints a run's table from an experiment folder")
    if args.report and args.data:
        if not (args.data / "evaluations.csv").is_file():
            sys.exit(f"ant_bench: error: --data {args.data}: not an experiment folder (no evaluations.csv); give "
                     "one under docs/results/data")
        report_data(args.data, args.report)
        return
    if args.report:
        from avi_orch import open_store

        store = open_store(args.store)
        if store.run_info(args.report) is None:
            sys.exit(f"ant_bench: error: no run {args.report!r} in {args.store}; give a run name that "
                     "'avi-orch runs --store' lists")
        report(store, args.report)
        return
    if not args.no_throughput:
        throughput(args.throughput_steps)
        stacked()
    if not args.no_train:
        if not args.task.is_file():
            sys.exit(f"ant_bench: error: --task {args.task}: no such file; give an ant task file such as "
                     "jobs/ant_push.toml")
        import math
        import tomllib

        from avi_orch.store import StoreError
        from avi_orch.task import TaskError
        from avi_orch.tracking import TrackingError

        if math.isnan(args.wall_budget) or args.wall_budget <= 0 or args.rounds <= 0:
            sys.exit("ant_bench: error: --wall-budget and --rounds must be positive numbers")
        import signal

        from avi_orch.executors import interrupt

        for signum in (signal.SIGTERM, signal.SIGINT):  # both stop the rounds as Ctrl-C does, as `avi-orch run`
            signal.signal(signum, interrupt)
        try:
            train(args.rounds, args.steps, args.store, args.workers, args.settings, args.name, args.until,
                  args.wall_budget, args.task, args.results_data)
        except KeyboardInterrupt:  # finished jobs are in the store, whole; the rest are redone on resume
            print("\nant_bench: interrupted; the same command resumes from the store", file=sys.stderr)
            sys.exit(130)
        except TrackingError as exc:  # a bad --results-data
            sys.exit(f"ant_bench: error: {exc}")
        except StoreError as exc:  # the run is already running, the store is locked or damaged
            sys.exit(f"ant_bench: error: {exc}")
        except TaskError as exc:  # a bad --set or --steps
            sys.exit(f"ant_bench: error: {exc}")
        except tomllib.TOMLDecodeError as exc:
            sys.exit(f"ant_bench: error: --task {args.task}: {exc}")


if __name__ == "__main__":
    try:
        main()
        sys.stdout.flush()  # here, not at exit, so that a closed pipe is caught below
    except BrokenPipeError:  # `ant_bench.py --report RUN | head`: the reader has all it wanted
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())  # no second error at exit
        sys.exit(1)
