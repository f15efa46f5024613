"""`cellctl simulate [SCENARIO]`: the simulated cell, closed loop, in real time.

The daemon's own link, capture pipeline, profiler, control loop, Modbus driver and run
database run against fake devices that speak the real protocols: a fake IRC5 over TCP, a fake
camera rendering the part the process simulator lays, and a fake valve that is a pymodbus
server on loopback. It ends with a summary and a report (`cellctl report`, docs/report.md).
The run database also gets what the process really laid along each bead (table `laid`,
docs/store.md), which the report draws beside the measurement.
`--list` names the scenarios, `--open-loop` runs one without feedback, and `--json` prints
the summary as one object.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import sys
from pathlib import Path

from cellctl.config import ConfigError, Settings
from cellctl.sim.scenarios import SCENARIOS


def register(sub: argparse._SubParsersAction, parent: argparse.ArgumentParser) -> None:
    p = sub.add_parser("simulate", parents=[parent], help="run the simulated cell",
                       description=__doc__)
    p.add_argument("scenario", nargs="?", default="nominal", metavar="SCENARIO",
                   help=f"one of: {', '.join(SCENARIOS)} (default nominal)")
    p.add_argument("--list", action="store_true", help="list the scenarios and exit")
    p.add_argument("--open-loop", action="store_true", help="feedforward only, no feedback")
    p.add_argument("--out", metavar="DIR", default=None,
                   help="put the run database and the report there (default: the database at "
                   "store.path, the report beside it)")
    p.add_argument("--no-report", action="store_true", help="skip the report (PNG + HTML)")
    p.add_argument("--time-scale", type=float, default=1.0, metavar="K",
                   help="run the job K times faster than real time (0.25..4; default 1). The "
                   "daemon sees a cell K times quicker; at 2 the bead starts are rougher "
                   "(docs/service.md, 'The simulated cell')")
    p.add_argument("--json", action="store_true", help="end with one JSON summary object")
    p.set_defaults(handler=run)


def run(args: argparse.Namespace, settings: Settings) -> int:
    from cellctl.sim.cell import simulate

    if args.list:
        for name, what in SCENARIOS.items():
            print(f"{name:17} {what}")
        return 0
    if args.scenario not in SCENARIOS:
        print(f"cellctl: unknown scenario {args.scenario!r}; allowed: {', '.join(SCENARIOS)}",
              file=sys.stderr)
        return 2
    db = None
    if args.out:
        Path(args.out).mkdir(parents=True, exist_ok=True)
        db = Path(args.out) / "runs.sqlite"

    def progress(fraction: float) -> None:
        if sys.stderr.isatty() and not args.json:
            bar = "#" * int(40 * fraction)
            print(f"\r  {args.scenario} [{bar:40}] {100 * fraction:3.0f} %", end="",
                  file=sys.stderr, flush=True)

    if not 0.25 <= args.time_scale <= 4.0:
        print(f"cellctl: --time-scale {args.time_scale:g}: allowed 0.25..4", file=sys.stderr)
        return 2
    try:
        result = asyncio.run(simulate(settings, args.scenario, closed_loop=not args.open_loop,
                                      db_path=db, progress=progress, time_scale=args.time_scale,
                                      truth_dir=Path(args.out) / "truth" if args.out else None))
    except ConfigError as exc:  # control.plan_job: missing, or not a job
        print(f"cellctl: {exc}", file=sys.stderr)
        return 2
    if sys.stderr.isatty() and not args.json:
        print(file=sys.stderr)
    if not args.no_report and result.run_id is not None:
        from cellctl.report import write_report

        db_path = Path(result.run_db)
        result.report = str(write_report(db_path, result.run_id,
                                         db_path.parent / f"report-{result.run_id}"))
    summary = result.summary()
    print(json.dumps(summary) if args.json else
          "\n".join(f"{k:24} {v}" for k, v in summary.items()))
    return 0
