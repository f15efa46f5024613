"""Fill classification on pairs of parallel beads: gap, deep groove, proper overlap,
crowding (plateau) and ridge.

Target (issue 2): >= 95 % correct. The daemon knows where the neighbouring bead should be
(the job's bead pitch) and passes it as a hint; without it, a groove that has vanished
(plateau, ridge) cannot be told from one wide bead, so that figure is reported too.
Run: .venv/bin/python benchmarks/fill_pairs.py
"""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _common import check, summary  # noqa: E402

from cellctl.evaluation.fill import evaluate_fill, format_fill  # noqa: E402


def main(cases: int = 200) -> int:
    print(f"== fill on bead pairs, {cases} slices per scenario")
    hinted = evaluate_fill(cases, hint=True)
    print(format_fill(hinted, "with the neighbour's position (as the daemon runs)"))
    check("fill >= 95 % correct", hinted["accuracy"] >= 0.95, f"{100 * hinted['accuracy']:.1f} %")
    blind = evaluate_fill(cases, hint=False)
    print(format_fill(blind, "without it (cellctl profile on a bare cloud)"))
    visible = [blind["per_scenario"][k] for k in ("gap", "deep-groove", "overlap")]
    print(f"  where a groove is visible (gap, deep groove, overlap): "
          f"{100 * sum(visible) / len(visible):.1f} %")
    return summary()


if __name__ == "__main__":
    raise SystemExit(main())
