"""Appendix A of the thesis, regenerated: cellctl's `fit` beside the thesis, per table.

Targets (issue 2): `fit` is never worse than the thesis on any table, and at least halves its
mean width error where the data allow it.  Run: .venv/bin/python benchmarks/thesis_tables.py
"""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _common import check, summary  # noqa: E402

from cellctl.evaluation.thesis import evaluate_tables, format_table  # noqa: E402


def main(repeats: int = 100) -> int:
    print(f"== thesis Appendix A ({repeats} noise draws per noisy table)")
    results = evaluate_tables(repeats=repeats)
    print(format_table(results))
    worse = [f"{r.table} ({r.fit_width_err_mm:.3f} vs {r.thesis_width_err_mm:.3f})"
             for r in results if r.fit_width_err_mm > r.thesis_width_err_mm + 1e-9]
    check("never worse than the thesis", not worse, ", ".join(worse) or "all 13 tables")
    halved = [r.table for r in results if r.fit_width_err_mm <= 0.5 * r.thesis_width_err_mm]
    not_halved = [f"{r.table} ({r.ratio:.2f}x)" for r in results if r.table not in halved]
    print(f"  halved on {len(halved)} of {len(results)} tables; not on: {', '.join(not_halved)}")
    mean_ratio = sum(r.fit_width_err_mm for r in results) / sum(
        r.thesis_width_err_mm for r in results)
    check("mean width error over all tables at most half the thesis's", mean_ratio <= 0.5,
          f"{mean_ratio:.2f}x")
    return summary()


if __name__ == "__main__":
    raise SystemExit(main())
