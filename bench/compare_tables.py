"""Compare one run's results tables in two stores: are the numbers identical?

Used to check that a change of code kept the numerics (a refactor, a speed-up): run the same task
and seed into two stores with the old and the new code, then

    python bench/compare_tables.py STORE_BEFORE STORE_AFTER RUN [RUN_AFTER]

prints, per table, the row counts and whether the tables are identical (wall-clock columns left out, and
columns only one side has named).
"""

from __future__ import annotations

import sys

from avi_orch import open_store

TABLES = ("evaluations", "adp", "plans", "distributions")


def main() -> None:
    if len(sys.argv) not in (4, 5):
        sys.exit(__doc__)
    before, after = open_store(sys.argv[1]), open_store(sys.argv[2])
    run_a, run_b = sys.argv[3], sys.argv[4] if len(sys.argv) == 5 else sys.argv[3]
    same = True
    for name in TABLES:
        a = before.table(name, run=run_a).drop(columns=["run", "wall_seconds"], errors="ignore")
        b = after.table(name, run=run_b).drop(columns=["run", "wall_seconds"], errors="ignore")
        shared = [c for c in a.columns if c in b.columns]  # a column one side added is reported, not compared
        extra = sorted(set(a.columns) ^ set(b.columns))
        equal = len(a) == len(b) and a[shared].reset_index(drop=True).equals(b[shared].reset_index(drop=True))
        same &= equal
        note = f" (compared without the columns only one side has: {', '.join(extra)})" if extra else ""
        print(f"{name:13} {len(a):>8} rows before, {len(b):>8} after, identical: {equal}{note}")
    sys.exit(0 if same else 1)


if __name__ == "__main__":
    main()
