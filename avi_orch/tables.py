"""Results tables, built on the store from the stage registry (docs/TABLES.md).

Each stage's outputs (and companions, such as the per-iteration ``training`` statistics) are
Parquet payloads; a table is those payloads of one stage concatenated over the runs' refs, with the
run, round and wall clock added. ``open_store`` returns a store with a ``table`` method:

    >>> from avi_orch import open_store
    >>> open_store("artifacts").table("evaluations")
"""

from __future__ import annotations

from pathlib import Path

import pandas as pd

from avi_orch.stages import STAGES
from avi_orch.store import Store, StoreError

# table -> the stage (or companion kind) whose payloads it concatenates
SOURCES: dict[str, str] = {
    **{s.table: s.name for s in STAGES.values() if s.table},
    **{t: kind for s in STAGES.values() for kind, t in s.companion_tables.items()},
}
TABLES = (*SOURCES, "jobs", "catalog", "runs")


def table(store: Store, name: str, run: str | None = None) -> pd.DataFrame:
    """A results table as a pandas DataFrame, for one run or every run."""
    if name == "runs":
        runs = store.runs_table()
        runs["created"] = pd.to_datetime(runs["created"], unit="s", utc=True).dt.floor("s")
        return runs
    if name == "catalog":
        return store.catalog_table(run)
    if name == "jobs":
        return store.jobs_table(run)
    if name not in SOURCES:
        raise StoreError(f"unknown table {name!r}; tables are {', '.join(TABLES)}")
    frames = []
    for row in store.refs(SOURCES[name], run).itertuples():
        df = store.read(row.key)
        assert isinstance(df, pd.DataFrame)
        df.insert(0, "run", row.run)
        if "iteration" not in df and "round" not in df:
            df.insert(1, "iteration", row.round)
        if name == "evaluations":
            df["wall_seconds"] = row.wall_seconds
        frames.append(df)
    return pd.concat(frames, ignore_index=True) if frames else pd.DataFrame(columns=["run", "iteration"])


class ResultStore(Store):
    """A store with its results tables: what ``avi_orch.open_store`` returns."""

    TABLES = TABLES

    def table(self, name: str, run: str | None = None) -> pd.DataFrame:
        return table(self, name, run)


def open_store(path: str | Path = "artifacts", create: bool = False, catalog: str | Path | None = None,
               readonly: bool = False) -> ResultStore:
    """Open an existing store (``create=True`` makes a new one): a folder, or a URL such as
    ``s3://bucket/prefix`` whose catalog is kept in the local folder ``catalog`` (default: one per URL in
    the user's cache). ``readonly``: write nothing (a read-only folder or mount can be read)."""
    return ResultStore(path, create=create, catalog=catalog, readonly=readonly)
