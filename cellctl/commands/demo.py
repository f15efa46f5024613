"""`cellctl demo`: the profiler on the thesis's synthetic test lines, beside the thesis.

Until the simulated cell exists this is what `make demo` shows: Appendix A of the reference
thesis regenerated (straight, offset and widening lines, 0.5 and 0.25 mm spacing, with and
without 0.1 mm noise), measured by the thesis's algorithm (our faithful reimplementation)
and by cellctl's `fit`, with the thesis's own reported error for each table.
"""

from __future__ import annotations

import argparse
import time

from cellctl.config import Settings
from cellctl.evaluation.thesis import evaluate_tables, format_table


def register(sub: argparse._SubParsersAction, parent: argparse.ArgumentParser) -> None:
    p = sub.add_parser("demo", parents=[parent], help="profiler vs the thesis's test lines",
                       description=__doc__)
    p.add_argument("--repeats", type=int, default=20,
                   help="noise draws per noisy table (default 20)")
    p.set_defaults(handler=run)


def run(args: argparse.Namespace, settings: Settings) -> int:
    if args.repeats < 1:
        print("cellctl: --repeats must be at least 1")
        return 2
    start = time.perf_counter()
    results = evaluate_tables(repeats=args.repeats)
    print(format_table(results))
    worse = [r.table for r in results if r.fit_width_err_mm > r.thesis_width_err_mm + 1e-9]
    halved = [r.table for r in results if r.fit_width_err_mm <= 0.5 * r.thesis_width_err_mm]
    print()
    print(f"fit is worse than the thesis on: {', '.join(worse) or 'no table'}; "
          f"at least halves its error on {len(halved)} of {len(results)} tables.")
    print(f"({time.perf_counter() - start:.1f} s; more figures: make bench, docs/profiler.md)")
    return 1 if worse else 0
