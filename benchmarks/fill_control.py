"""Fill beside the neighbour: a row of parallel beads with a pitch error.

Six beads of 6 x 2 mm at a 5 mm pitch, 40 mm long. The third is laid 1.5 mm too far out (a
gap: underfill) or 2 mm too close (crowding: overfill), and the rest follow it at the right
pitch. The scene conserves volume beside a neighbour (cellctl/physics/scene.py), so crowding
piles material into the groove.

Three ways to run the flow loop on it:
- `profiler area`: learn from the profiler's area (session 2): beside an overlapping
  neighbour it counts the neighbour's flank and misses what flowed over it, so the flow is
  set wrong bead after bead;
- `own area`: learn from the bead's own section, the surface after minus the previous bead's
  measurement of the surface before (cellctl/capture/surface.py; `control.own_area`);
- `own area + fill`: the default: with the fill correction as well (cellctl/control/fill.py,
  `control.fill_correction`): the bead beside the defect gets the strip of layer that differs
  from the planned pitch, the one after it half its neighbour's excess back.

Each runs on the default process (the section keeps its aspect as it grows) and, for the
default way, on one whose nozzle caps the height 10 % above the layer (more material makes
the bead wider, not taller, as under a real nozzle at its stand-off).

Targets (issue 5): back within 10 % of the target geometry within two beads: the groove
between beads 4 and 5 within 0.2 mm (10 % of the layer) of the groove between beads 1 and 2
(laid right), with the default configuration; and the fill correction must bring the
defect's own groove (beads 2-3) nearer the planned one than without it.
Run: .venv/bin/python benchmarks/fill_control.py
"""

from __future__ import annotations

import math
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np  # noqa: E402
from _common import check, summary  # noqa: E402

from cellctl.evaluation.control import HEIGHT, run_fill  # noqa: E402

WAYS = {"profiler area": (False, False), "own area": (True, False),
        "own area + fill": (True, True)}
DEFAULT = "own area + fill"
STANDOFF_MM = 1.1 * HEIGHT


def _row(case: str, own: bool, correct: bool, standoff: float = math.inf):
    rows, result = run_fill(case, correct, own_area=own, standoff_mm=standoff)
    laid = [float(np.median(result.process.beads[b].arrays()["area"]))
            for b in sorted(result.process.beads)]
    return rows, laid


def _print(case: str, name: str, rows, laid) -> None:
    planned = rows[0].groove_mm
    grooves = ", ".join(f"{a}-{b} {r.groove_mm:.2f}" for r in rows for a, b in [r.pair])
    worst = max(abs(r.groove_mm - planned) for r in rows[1:])
    print(f"  {case:5} {name:34}: grooves {grooves} mm (worst {worst:.2f} off)")
    print(f"  {'':5} {'':34}  laid sections {', '.join(f'{a:.2f}' for a in laid)} mm^2")


def main() -> int:
    print("== fill beside the neighbour: a row of 6 beads, the third off its pitch")
    for case in ("under", "over"):
        runs = {}
        for name, (own, correct) in WAYS.items():
            runs[name] = _row(case, own, correct)
            _print(case, name, *runs[name])
        capped = _row(case, True, True, STANDOFF_MM)
        _print(case, f"{DEFAULT}, height capped", *capped)
        _print(case, "own area, height capped", *_row(case, True, False, STANDOFF_MM))
        rows = runs[DEFAULT][0]
        planned, after = rows[0].groove_mm, rows[3].groove_mm
        check(f"{case}: groove back within 10 % of a layer two beads later",
              abs(after - planned) <= 0.1 * HEIGHT,
              f"beads 4-5 {after:.2f} mm against {planned:.2f} mm laid right")
        without = runs["own area"][0][1].groove_mm
        check(f"{case}: the fill correction brings the defect's groove nearer the plan",
              abs(rows[1].groove_mm - planned) < abs(without - planned),
              f"beads 2-3 {rows[1].groove_mm:.2f} mm, without it {without:.2f} mm "
              f"(planned {planned:.2f})")
    return summary()


if __name__ == "__main__":
    raise SystemExit(main())
