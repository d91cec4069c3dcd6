"""Formatting tables for the terminal (the numbers come straight from the store's tables)."""

from __future__ import annotations

import pandas as pd

EVAL_COLUMNS = ["run", "iteration", "samples", "success_rate", "discounted_return", "wall_seconds", "plan"]


def format_table(df: pd.DataFrame, fmt: str = "table") -> str:
    if fmt == "csv":
        return df.to_csv(index=False)
    if fmt == "json":
        return df.to_json(orient="records", indent=1)
    if df.empty:
        return "(no rows)"
    with pd.option_context("display.max_rows", 500, "display.max_columns", 50, "display.width", 200,
                           "display.max_colwidth", 120):
        return df.to_string(index=False)


def evaluation_summary(df: pd.DataFrame) -> pd.DataFrame:
    cols = [c for c in EVAL_COLUMNS if c in df.columns]
    return df[cols]
