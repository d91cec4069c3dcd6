"""Live tracking, written by the coordinator as jobs finish: TensorBoard scalars (``--tensorboard DIR``)
and the run's results as data (``--results-data DIR``).

Per round (step = the round): ``task/success``, ``task/return``, ``task/samples``, ``task/wall_seconds``,
and ``task_by_samples/success`` with the run's env samples as the step, the x-axis of the paper's
figures. Per option (step = the round): ``option/<edge>/<statistic>`` from the last row of the train
job's ``training`` table: success, distance to the target, and the learner's losses or objective.
Every value is read from the store, so the event files say what ``avi-orch results`` says.

``--results-data DIR`` exports the run into the experiment folder DIR (``results_data.export``, the
folder's name is the experiment's) after each newly evaluated round and when the run ends, so a run
longer than a working day leaves its finished rounds as tables to commit (docs/RESULTS.md, "Results as
data"). An export reads every round of the run, so it is skipped while the time since the last one is
under ``EXPORT_SPACING`` times that export's duration (at most about a tenth of the coordinator's time);
the run's end exports once more (the rounds skipped, and its final status). An interrupted run's
skipped rounds are exported when it is resumed and ends.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pandas as pd

from avi_orch.keys import companion_identity
from avi_orch.store import Store, StoreError

log = logging.getLogger(__name__)
EXPORT_SPACING = 10  # an export waits for 10x the last one's duration since it ended

# training-table columns written per option (those a learner's table has)
OPTION_COLUMNS = ("success", "distance", "crash", "critic_loss", "actor_loss", "objective_mean", "objective_max")


class TrackingError(ValueError):
    """A tracking destination that cannot be used (one line, before the run starts)."""


def check_tensorboard(logdir: str | Path) -> None:
    """``TrackingError`` (one line) unless TensorBoard event files can be written under ``logdir``."""
    try:
        import tensorboard  # noqa: F401  (torch's SummaryWriter needs it)
    except ImportError:
        raise TrackingError("--tensorboard: needs the tensorboard package; pip install tensorboard") from None
    root = Path(logdir)
    if not str(logdir).strip():
        raise TrackingError("--tensorboard: give a folder for the event files, e.g. --tensorboard runs/tb")
    for folder in (root, *root.parents):
        if folder.exists():
            if not folder.is_dir():
                raise TrackingError(f"--tensorboard {logdir}: {folder} is a file; give a folder for the event files")
            break


class TensorBoardTracker:
    """Writes one run's scalars under ``logdir/<run>`` (``tensorboard --logdir logdir`` shows them)."""

    def __init__(self, logdir: str | Path, run: str, store: Store) -> None:
        check_tensorboard(logdir)
        from torch.utils.tensorboard import SummaryWriter

        try:
            self.writer = SummaryWriter(log_dir=str(Path(logdir) / run))
        except OSError as exc:
            raise TrackingError(f"--tensorboard {logdir}: cannot write there ({exc.strerror})") from None
        self.store = store

    def on_event(self, what: str, outcome: Any, done: int, total: int) -> None:
        """The scheduler's event hook: a finished (or found) train job's last training statistics."""
        spec = outcome.spec
        if spec.kind != "train" or what == "progress":
            return
        try:
            training = self.store.read(companion_identity(spec.key, "training"))
        except (StoreError, KeyError, OSError):
            return  # a learner that keeps no training table
        if not isinstance(training, pd.DataFrame) or training.empty:
            return
        last = training.iloc[-1]
        for column in OPTION_COLUMNS:
            if column in training and _finite(last[column]):
                self.writer.add_scalar(f"option/{spec.edge}/{column}", float(last[column]), spec.round)

    def on_round(self, round_: int, row: pd.Series, wall_seconds: float, cached: bool) -> None:
        """A round's evaluation (the row ``avi-orch results`` shows)."""
        scalars = {"success": row.success_rate, "return": row.discounted_return, "samples": row.samples,
                   "wall_seconds": wall_seconds}
        for name, value in scalars.items():
            self.writer.add_scalar(f"task/{name}", float(value), round_)
        self.writer.add_scalar("task_by_samples/success", float(row.success_rate), int(row.samples))
        self.writer.flush()

    def close(self) -> None:
        self.writer.close()


def _finite(value: Any) -> bool:
    try:
        return math.isfinite(float(value))
    except (TypeError, ValueError):
        return False


def check_results_data(folder: str | Path) -> None:
    """``TrackingError`` (one line) unless ``folder`` can be an experiment folder for ``--results-data``: a
    new, empty or experiment's folder (``results_data.check_experiment_folder``) with an experiment's name."""
    from avi_orch.results_data import check_experiment_folder

    fix = "give an experiment's folder, e.g. --results-data docs/results/data/my-experiment"
    path = Path(folder)
    if not str(folder).strip() or path.name in ("", ".", ".."):
        raise TrackingError(f"--results-data {folder!r}: {fix}")
    for parent in path.parents:
        if parent.exists():
            if not parent.is_dir():
                raise TrackingError(f"--results-data {folder}: {parent} is a file; {fix}")
            break
    try:
        check_experiment_folder(path)
    except ValueError as exc:  # the message names the folder
        raise TrackingError(f"--results-data: {exc}") from None


class ResultsDataTracker:
    """Exports one run into the experiment folder ``folder`` as its rounds are evaluated (module docstring)."""

    def __init__(self, folder: str | Path, run: str, store: Store, warn: Callable[[str], None] = log.warning,
                 clock: Callable[[], float] = time.monotonic) -> None:
        check_results_data(folder)
        self.folder, self.run, self.store, self.warn, self.clock = Path(folder), run, store, warn, clock
        self.pending = False  # a round evaluated that the folder does not hold yet
        self.reported = False  # any round at all (the run's end then exports its final status)
        self.next_at = -math.inf  # the clock time before which an export is skipped
        self.exported = self._rounds_in_folder()  # a resume's found rounds that need no export
        self.seen: set[int] = set()  # the rounds reported so far, all in the store

    def _rounds_in_folder(self) -> set[int]:
        from avi_orch.results_data import read_experiment

        ev = read_experiment(self.folder)["evaluations"] if self.folder.is_dir() else pd.DataFrame()
        return set(ev.loc[ev.run == self.run, "iteration"].astype(int)) if len(ev) else set()

    def on_round(self, round_: int, row: pd.Series, wall_seconds: float, cached: bool) -> None:
        """A round found done (a resume) is exported only if the folder lacks it (a run stopped between
        its evaluation and its export); the run's end exports once more in any case."""
        self.pending = self.reported = True
        self.seen.add(round_)
        if (not cached or round_ not in self.exported) and self.clock() >= self.next_at:
            self.export(f"round {round_}")

    def export(self, what: str) -> None:
        from avi_orch.results_data import export

        began = self.clock()
        try:
            export(self.store, [self.run], self.folder)
        except (OSError, ValueError, StoreError) as exc:  # the run goes on; its store has every round
            self.warn(f"--results-data {self.folder}: {what} not exported ({exc}); export it later with "
                      f"'python bench/export_results.py --store {self.store.location} --experiment "
                      f"{self.folder.name} --data {self.folder.parent} {self.run}'")
            return
        ended = self.clock()
        self.pending, self.next_at = False, ended + EXPORT_SPACING * (ended - began)
        self.exported |= self.seen  # an export writes every round the store has

    def close(self) -> None:
        """The run has stopped: export once more, for the rounds skipped and the run's final status."""
        if self.reported:
            self.export("the run's end")
