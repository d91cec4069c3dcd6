"""Showing a run's progress: a tqdm bar per round's training batch on a terminal, plain lines in a log.

The scheduler calls ``on_event(what, outcome, done, total)`` when a job is found in the store
(``cached``), finishes (``done``), or reports progress while it runs (``progress``: the record a
learner wrote, e.g. ``{"unit": "steps", "done": 4200, "total": 100000, "success": 0.35}``).
Diagnostics go through ``logging`` (logger ``avi_orch``); ``--verbose`` shows them.
"""

from __future__ import annotations

import logging
import sys
import time
from collections.abc import Callable
from typing import Any

from tqdm import tqdm


def counted(n: int, noun: str) -> str:
    """``1 worker``, ``2 workers``: a count and its noun, plural unless it is one."""
    return f"{n} {noun}{'' if n == 1 else 's'}"

Echo = Callable[[str], None]
log = logging.getLogger("avi_orch")


LOG_FORMAT = "avi-orch: %(levelname)s: %(message)s"


class StderrHandler(logging.StreamHandler):
    """Writes each record to ``sys.stderr`` as it is then, as ``logging.lastResort`` does: a handler
    bound to the stream of the first call would write to a closed one once click's test runner, or a
    notebook, has swapped it."""

    def __init__(self) -> None:
        super().__init__()
        self.setFormatter(logging.Formatter(LOG_FORMAT))

    @property  # type: ignore[override]
    def stream(self) -> Any:
        return sys.stderr

    @stream.setter
    def stream(self, _: Any) -> None:
        pass


def setup_logging(verbose: bool) -> None:
    logging.basicConfig(level=logging.DEBUG if verbose else logging.WARNING, handlers=[StderrHandler()])


def describe(record: dict[str, Any]) -> str:
    """A running train job's progress record (``progress/<key>.json``) as one line: work done, recent
    success, and where the learner reports them its distance to the target and critic loss, so a
    stuck edge shows."""
    text = f"{record['done']:,}/{record['total']:,} {record['unit']}"
    if "episodes" in record:
        text += f", {record['episodes']} episodes"
    text += f", recent success {record['success']:.2f}"
    if record.get("distance") is not None:
        text += f", distance to target {record['distance']:.2f}"
    if record.get("critic_loss") is not None:
        text += f", critic loss {record['critic_loss']:.3g}"
    return text


LONG_JOB = 10.0  # seconds: without a terminal, only a job running longer than this prints its progress


def progress_printer(echo: Echo, tty: bool, per_round: int | None = None,
                     long_after: float = LONG_JOB) -> Callable[[str, Any, int, int], None]:
    """Live job progress of the training batches: a bar on a terminal; otherwise a line per tenth of a
    job running longer than ``long_after`` seconds and one at its end (shorter jobs print nothing:
    each round's summary line says what they did). ``per_round``: count each round's train jobs
    against this many, not against the batch's jobs (a batch also holds the round's evaluation; a
    pipelined run is one batch of all rounds)."""
    bars: dict[int, tqdm] = {}  # round -> its training bar
    shown: dict[str, int] = {}  # job key -> tenths of its progress already printed (non-terminal output)
    running: dict[str, str] = {}  # job key -> its latest progress, for the bar's postfix
    finished: dict[int, int] = {}  # round -> its train jobs done or found (with ``per_round``)
    first_seen: dict[str, float] = {}  # job key -> when its first progress record came (non-terminal output)

    def on_event(what: str, outcome: Any, done: int, total: int) -> None:
        spec = outcome.spec
        if spec.kind != "train":
            return
        if per_round is not None:
            finished[spec.round] = finished.get(spec.round, 0) + (what != "progress")
            done, total = finished[spec.round], per_round
        if tty:
            bar = bars.get(spec.round)
            if bar is None:
                bar = bars[spec.round] = tqdm(total=total, desc=f"round {spec.round} train", unit="option",
                                              leave=False, dynamic_ncols=True)
            if what == "progress":
                running[spec.key] = f"{spec.edge}: {describe(outcome.meta)}"
            else:
                running.pop(spec.key, None)
                bar.update(done - bar.n)
            bar.set_postfix_str("; ".join(running.values())[:120], refresh=True)
            if done == total and what != "progress":
                bar.close()
                bars.pop(spec.round, None)
            return
        if what == "progress":
            record = outcome.meta
            tenth = 10 * record["done"] // max(record["total"], 1)
            since = first_seen.setdefault(spec.key, time.monotonic())
            if time.monotonic() - since >= long_after and tenth > shown.get(spec.key, 0):
                shown[spec.key] = tenth
                echo(f"  round {spec.round} train {done}/{total} {spec.edge}: {describe(record)}")
        elif spec.key in shown:  # the end of a job whose progress was shown; short jobs print nothing
            shown.pop(spec.key)
            first_seen.pop(spec.key, None)
            echo(f"  round {spec.round} train {done}/{total} {what:6} {spec.edge}")

    return on_event
