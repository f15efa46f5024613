"""Fill beside the neighbour: a row of parallel beads with a pitch error.

Six beads of 6 x 2 mm at a 5 mm pitch, 40 mm long. The third is laid 1.5 mm too far out (a
gap: underfill) or 2 mm too close (crowding: overfill), and the rest follow it at the right
pitch. The scene conserves volume beside a neighbour (cellctl/sim/scene.py), so crowding
piles material into the groove.

Three ways to run the flow loop on it:
- `profiler area`: learn from the profiler's area (session 2): beside an overlapping
  neighbour it counts the neighbour's flank and misses what flowed over it, so the flow is
  set wrong bead after bead;
- `own area`: learn from the bead's own section, the surface after minus the previous bead's
  measurement of the surface before (cellctl/capture/surface.py; `control.own_area`, the
  default);
- `own area + fill correction`: with the fill-ratio correction of cellctl/control/geometry.py
  on as well (`control.fill_gain`, off by default).

Target (issue 5): back within 10 % of the target geometry within two beads. Here: the groove
height between beads 4 and 5 (two beads after the one off its pitch) within 0.2 mm (10 % of
the layer) of the groove between beads 1 and 2 (laid right), with the default configuration.
Also printed: each bead's laid section against the 8.0 mm^2 target.
Run: .venv/bin/python benchmarks/fill_control.py
"""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np  # noqa: E402
from _common import check, summary  # noqa: E402

from cellctl.evaluation.control import HEIGHT, run_fill  # noqa: E402

WAYS = {"profiler area": (False, False), "own area": (True, False),
        "own area + fill correction": (True, True)}
DEFAULT = "own area"


def main() -> int:
    print("== fill beside the neighbour: a row of 6 beads, the third off its pitch")
    for case in ("under", "over"):
        for name, (own, correct) in WAYS.items():
            rows, result = run_fill(case, correct, target=0.40, own_area=own)
            grooves = ", ".join(f"{a}-{b} ({r.pitch_mm:g} mm) {r.groove_mm:.2f}"
                                for r in rows for a, b in [r.pair])
            laid = [float(np.median(result.process.beads[b].arrays()["area"]))
                    for b in sorted(result.process.beads)]
            print(f"  {case:5} {name:27}: grooves {grooves} mm")
            print(f"  {'':5} {'':27}  laid sections {', '.join(f'{a:.2f}' for a in laid)} mm^2")
            if name == DEFAULT:
                planned, after = rows[0].groove_mm, rows[3].groove_mm
                check(f"{case}: groove back within 10 % of a layer two beads later",
                      abs(after - planned) <= 0.1 * HEIGHT,
                      f"beads 4-5 {after:.2f} mm against {planned:.2f} mm laid right")
    return summary()


if __name__ == "__main__":
    raise SystemExit(main())
