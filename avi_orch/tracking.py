"""Live tracking: TensorBoard scalars written by the coordinator as jobs finish (``--tensorboard DIR``).

Per round (step = the round): ``task/success``, ``task/return``, ``task/samples``, ``task/wall_seconds``,
and ``task_by_samples/success`` with the run's env samples as the step, the x-axis of the paper's
figures. Per option (step = the round): ``option/<edge>/<statistic>`` from the last row of the train
job's ``training`` table: success, distance to the target, and the learner's losses or objective.
Every value is read from the store, so the event files say what ``avi-orch results`` says.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import pandas as pd

from avi_orch.keys import companion_identity
from avi_orch.store import Store, StoreError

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

    def on_round(self, round_: int, row: pd.Series, wall_seconds: float) -> None:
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
