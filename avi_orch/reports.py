"""Formatting tables for the terminal (the numbers come straight from the store's tables)."""

from __future__ import annotations

import pandas as pd

EVAL_COLUMNS = ["run", "iteration", "samples", "success_rate", "discounted_return", "wall_seconds", "plan"]


TABLE_LIMIT = 200  # rows the terminal table shows unless --limit says otherwise
EPOCH_COLUMNS = ("queued", "start", "end")  # the jobs table's times: seconds since the epoch in the store


def format_table(df: pd.DataFrame, fmt: str = "table", limit: int | None = None) -> str:
    """``df`` as csv, json or a terminal table. ``limit``: at most that many rows (0: all; the table
    format's default is ``TABLE_LIMIT``, csv and json give every row unless told). The table format
    shows epoch times as UTC dates; csv and json keep the stored numbers."""
    if limit is None:
        limit = TABLE_LIMIT if fmt == "table" else 0
    rest = max(len(df) - limit, 0) if limit else 0
    shown = df.head(limit) if rest else df
    if fmt == "csv":
        return shown.to_csv(index=False)
    if fmt == "json":
        return shown.to_json(orient="records", indent=1)
    if df.empty:
        return "(no rows)"
    shown = shown.copy()
    for col in EPOCH_COLUMNS:
        if col in shown and pd.api.types.is_float_dtype(shown[col]):
            shown[col] = pd.to_datetime(shown[col], unit="s", utc=True).dt.strftime("%Y-%m-%d %H:%M:%S")
    with pd.option_context("display.max_columns", 50, "display.width", 200, "display.max_colwidth", 120):
        text = shown.to_string(index=False)
    if rest:
        text += f"\n... {rest:,} more rows (--limit 0 shows all; --format csv writes them for pandas)"
    return text


def evaluation_summary(df: pd.DataFrame) -> pd.DataFrame:
    cols = [c for c in EVAL_COLUMNS if c in df.columns]
    return df[cols]


def bound_report(plan: pd.DataFrame, initial: str) -> str:
    """R-AVI's certificate for one plan table: the value interval, Theorem 3.1 and the regions behind the gap."""
    first = plan.iloc[0]
    init = plan[plan.region == initial].iloc[0]
    path = [initial]
    by_region = plan.set_index("region")
    while by_region.loc[path[-1], "target"] and len(path) <= len(plan):
        path.append(by_region.loc[path[-1], "target"])
        if path[-1] in path[:-1]:
            break
    lines = [
        "plan (conservative policy): " + " -> ".join(path),
        f"value of the initial region: V_low {init.value:.4f} <= V <= V_up {init.value_up:.4f}",
        f"Theorem 3.1: eps_T {first.eps_T:.4g}, eps_R {first.eps_R:.4g}, |S|*eps_T {first.regions_times_eps_T:.4g} "
        f"vs 1-gamma {first.one_minus_gamma:.4g}: "
        + (f"assumption holds; J(plan) >= J(best option policy) - {first.theorem_bound:.4g}"
           if bool(first.assumption_holds) else "assumption fails, so the theorem gives no guarantee"),
        "regions with the widest value gap (redesign these first):",
    ]
    gaps = plan.assign(gap=plan.value_up - plan.value).sort_values(["gap", "region_eps_T"], ascending=False)
    for row in gaps.head(4).itertuples():
        lines.append(f"  {row.region:<20} gap {row.gap:.4f}  [{row.value:.4f}, {row.value_up:.4f}]  "
                     f"eps_T {row.region_eps_T:.4g}  eps_R {row.region_eps_R:.4g}"
                     + ("  (on plan)" if row.on_plan else ""))
    return "\n".join(lines)


def markdown_table(df: pd.DataFrame) -> str:
    """A GitHub-flavoured Markdown table of a small DataFrame."""
    cols = [str(c) for c in df.columns]
    lines = ["| " + " | ".join(cols) + " |", "|" + "|".join("---" for _ in cols) + "|"]
    lines += ["| " + " | ".join(str(v) for v in row) + " |" for row in df.itertuples(index=False)]
    return "\n".join(lines)
