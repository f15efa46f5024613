"""`cellctl report RUN`: the operator's report of one run (PNG figures and an index.html)
from the run database. How to read it: docs/report.md."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from cellctl.config import Settings
from cellctl.store import StoreError


def register(sub: argparse._SubParsersAction, parent: argparse.ArgumentParser) -> None:
    p = sub.add_parser("report", parents=[parent], help="write the HTML report of one run",
                       description=__doc__)
    p.add_argument("run", type=int, metavar="RUN", help="run id (see `cellctl runs`)")
    p.add_argument("--out", metavar="DIR", default=None,
                   help="where to write it (default: report-RUN beside the database)")
    p.add_argument("--db", metavar="PATH", default=None,
                   help="the run database (default: store.path)")
    p.set_defaults(handler=run_report)


def run_report(args: argparse.Namespace, settings: Settings) -> int:
    # matplotlib loads only for this command, not for every `cellctl` start
    from cellctl.report import write_report

    db = Path(args.db or settings.store.path)
    out = Path(args.out) if args.out else db.parent / f"report-{args.run}"
    try:
        index = write_report(db, args.run, out)
    except (StoreError, OSError) as exc:
        print(f"cellctl: {exc}", file=sys.stderr)
        return 2
    print(index)
    return 0
