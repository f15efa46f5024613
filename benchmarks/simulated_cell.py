"""Every scenario of the simulated cell (`cellctl simulate`), closed loop, and the drift open
loop beside it: one row each, the figures `cellctl simulate SCENARIO --json` prints.

Targets (issue 6): the 2-layer, 10-bead job in <= 60 s here; every mark of the job a slice
or a gap in every scenario. The width figures are the truth the process laid against the
job's target (the "settled" one leaves out the second after each edge of a disturbance),
half a bead width in from each end (the end caps, whose blobs no target describes); the ends
are scored beside them (issue 14): start / end = mean |laid width - target| over each bead's
first / last bead width, caps included; "worst bead %" = the largest |laid - target| / target
in the scored window, any bead (issue 14: <= 10 % for nominal and speed-ramp); "end slices" =
the ok slices within a bead width of an end off the laid width by more than 0.2 mm (issue 14:
none), of how many, and the largest such difference; nominal and speed-ramp are run a second
time with the model camera calibrated as a user would (config/sim-model-cal.yaml), and their
end slices are the ones checked (an uncalibrated camera's bias is issue 13's, not the
ends'). speed-ramp is also run without the plan's look ahead
(control.plan_ahead false: the feedforward on the measured speed's trend) and with a plan
whose acceleration is 20 % high (control.plan_job: the corners planned quicker than the
robot runs them), beside the plan of the job the fake IRC5 runs.
Run: .venv/bin/python benchmarks/simulated_cell.py   (about 6 minutes: each job in real time)
"""

from __future__ import annotations

import asyncio
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
ROOT = Path(__file__).resolve().parents[1]

import numpy as np  # noqa: E402
import yaml  # noqa: E402
from _common import check, machine, summary  # noqa: E402

from cellctl.config import load_settings  # noqa: E402
from cellctl.config.loader import default_config_path  # noqa: E402
from cellctl.log import configure_logging  # noqa: E402
from cellctl.sim.cell import simulate  # noqa: E402
from cellctl.sim.scenarios import SCENARIOS  # noqa: E402

CALIBRATION = ROOT / "config" / "sim-model-cal.yaml"
TREND = "speed-ramp (no plan ahead: control.plan_ahead false)"
PLAN_OFF = "speed-ramp (a plan 20 % off: its acceleration 1200 mm/s^2)"
MARKS = 210  # the cell job: 10 beads of 50 mm, a mark every 2.5 mm (speed-ramp has its own job)


def calibrated(name: str) -> str:
    return f"{name} (calibrated: config/sim-model-cal.yaml)"


def _row(name: str, d: dict) -> str:
    faults = ", ".join(f"{k} x{v}" if v > 1 else k for k, v in sorted(d["faults"].items()))
    return (f"| {name} | {d['slices']} / {d['gaps']} | {d['width_rms_error_mm']} / "
            f"{d['width_max_abs_error_mm']} | {d['width_rms_settled_mm']} | "
            f"{d['width_start_error_mm']} / {d['width_end_error_mm']} | {d['width_worst_pct']} | "
            f"{d['end_slices_over_0_2_mm']} of {d['end_slices_ok']} / {d['end_slice_max_abs_mm']} | "
            f"{d['height_rms_error_mm']} | {d['safe_while_laying_s']} | {d['latency_p99_ms']} | "
            f"{d['wall_s']} | {faults} |")


def main() -> int:
    configure_logging("json", "error")
    print(f"== the simulated cell, every scenario, {machine()}")
    print("| scenario | slices / gap marks | width RMS / max mm | settled width RMS mm | "
          "width start / end error mm | worst bead % | end slices > 0.2 mm / max mm | "
          "height RMS mm | valve safe while laying s | latency p99 ms | wall s | faults |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    results = {}
    with tempfile.TemporaryDirectory() as tmp:
        for name, closed in [(s, True) for s in SCENARIOS] + [("flow-drift", False)]:
            settings = load_settings(None, ["logging.level=error"])
            r = asyncio.run(simulate(settings, name, closed_loop=closed,
                                     db_path=Path(tmp) / f"{name}-{closed}.sqlite"))
            label = name if closed else f"{name} (open loop)"
            results[label] = r
            print(_row(label, r.summary()), flush=True)
        # the speed-ramp's corners without the plan's look ahead, and with a plan whose
        # motion model is off (its acceleration 20 % high: corners planned quicker than run)
        off = Path(tmp) / "corners-off.yaml"
        job = yaml.safe_load((ROOT / "config" / "jobs" / "corners_and_curve.yaml").read_text())
        job["acceleration_mm_s2"] = 1.2 * float(job["acceleration_mm_s2"])
        off.write_text(yaml.safe_dump(job))
        for label, sets in ((TREND, ["control.plan_ahead=false"]),
                            (PLAN_OFF, [f"control.plan_job={off}"])):
            settings = load_settings(None, ["logging.level=error", *sets])
            r = asyncio.run(simulate(settings, "speed-ramp", db_path=Path(tmp) / f"{label}.sqlite"))
            results[label] = r
            print(_row(label, r.summary()), flush=True)
        # the model camera calibrated as a user would (config/sim-model-cal.yaml: issue 13)
        settings = load_settings([default_config_path(), CALIBRATION], ["logging.level=error"])
        for name in ("nominal", "speed-ramp"):
            r = asyncio.run(simulate(settings, name, db_path=Path(tmp) / f"{name}-cal.sqlite"))
            results[calibrated(name)] = r
            print(_row(calibrated(name), r.summary()), flush=True)
    nominal = results["nominal"]
    check("2-layer, 10-bead job <= 60 s", nominal.wall_s <= 60.0,
          f"{nominal.wall_s:.1f} s for a {MARKS}-mark job")
    lost = {k: MARKS - (r.slices + r.gaps) for k, r in results.items()
            if not k.startswith("speed-ramp") and r.slices + r.gaps != MARKS}
    check("every mark a slice or a gap", not lost, f"unaccounted: {lost or 'none'}")
    for name in ("nominal", "speed-ramp", PLAN_OFF):  # issue 14
        worst = results[name].width_worst_relative
        check(f"{name}: every bead laid within +-10 % from 0.5 w to 0.5 w",
              worst <= 0.10, f"worst {100 * worst:.1f} %")
    # the end slices against what was laid there, through a calibrated camera: an uncalibrated
    # one's bias (the model camera reads a bead's foot wide) is issue 13's, not the ends'
    for name in (calibrated("nominal"), calibrated("speed-ramp")):
        ends = results[name].end_slice_errors_mm
        off = int(np.sum(np.abs(ends) > 0.2))
        check(f"{name}: end slices within 0.2 mm of laid, or ok: false", off == 0,
              f"{off} of {ends.size} ok end slices off by more"
              + (f", worst {np.max(np.abs(ends)):.2f} mm" if ends.size else ""))
    return summary()


if __name__ == "__main__":
    raise SystemExit(main())
