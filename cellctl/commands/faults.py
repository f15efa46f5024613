"""`cellctl faults`: the operator faults in the cell's run database, oldest first.

Every fault the daemon logged is in the store's `faults` table on the PC's monotonic clock;
the wall-clock time shown is `t + runs.mono_offset_s` (a run written before that offset was
stored shows its raw monotonic t instead). `--since` takes an ISO date or time
("2026-12-14", "2026-12-14 05:00", "2026-12-14T05:00:00", "05:00" for today; local time
unless it names a zone) or a duration back from now ("30s", "10m", "2h", "1d").
"""

from __future__ import annotations

import argparse
import json
import re
import sqlite3
import sys
import time
from datetime import date, datetime
from datetime import time as dtime
from pathlib import Path
from typing import Any

from cellctl.config import Settings
from cellctl.faults import CATALOGUE
from cellctl.store import StoreError, connect

SEVERITIES = ("info", "warning", "error", "critical")
_UNITS_S = {"s": 1.0, "m": 60.0, "h": 3600.0, "d": 86400.0}
_DURATION = re.compile(r"(\d+(?:\.\d+)?)([smhd])")
SINCE_FORMS = ('an ISO date or time ("2026-12-14", "2026-12-14 05:00", "2026-12-14T05:00:00", '
               '"05:00" for today) or a duration back from now ("30s", "10m", "2h", "1d")')


class UsageError(Exception):
    """A bad option value: the message names it and what is allowed (exit 2)."""


def register(sub: argparse._SubParsersAction, parent: argparse.ArgumentParser) -> None:
    p = sub.add_parser("faults", parents=[parent], help="list the operator faults in the run database",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--since", metavar="WHEN", default=None,
                   help="only faults at or after WHEN: " + SINCE_FORMS)
    p.add_argument("--run", type=int, metavar="RUN", default=None,
                   help="only this run (see `cellctl runs`); default: all runs")
    p.add_argument("--code", metavar="CODE", action="append", default=[],
                   help="only this fault code, e.g. LINK_STALLED (repeatable)")
    p.add_argument("--severity", metavar="LEVEL", default=None, type=str.lower,
                   help=f"only faults of LEVEL or worse ({', '.join(SEVERITIES)})")
    p.add_argument("--json", action="store_true", help="one JSON object per fault and line")
    p.set_defaults(handler=run_faults)


def parse_since(text: str, now: float | None = None) -> float:
    """WHEN as wall-clock seconds since the epoch."""
    value = text.strip()
    if m := _DURATION.fullmatch(value.lower()):
        return (time.time() if now is None else now) - float(m[1]) * _UNITS_S[m[2]]
    try:
        when = datetime.fromisoformat(value)
    except ValueError:
        try:  # a time of day alone: today
            when = datetime.combine(date.today(), dtime.fromisoformat(value))
        except ValueError:
            raise UsageError(f"--since {text!r} is neither a time nor a duration; allowed: "
                             f"{SINCE_FORMS}") from None
    return when.timestamp()  # naive: local time, like the table prints


def _check_filters(args: argparse.Namespace, db: sqlite3.Connection, path: Path) -> None:
    if args.severity is not None and args.severity not in SEVERITIES:
        raise UsageError(f"--severity {args.severity!r} is not a level; allowed: "
                         f"{', '.join(SEVERITIES)}")
    if args.run is not None and db.execute("SELECT 1 FROM runs WHERE id = ?",
                                           (args.run,)).fetchone() is None:
        known = [str(r[0]) for r in db.execute("SELECT id FROM runs ORDER BY id")]
        raise UsageError(f"no run {args.run} in {path} (runs: {', '.join(known) or 'none'})")
    # codes a past cellctl logged stay selectable even if the catalogue dropped them
    known_codes = set(CATALOGUE) | {r[0] for r in db.execute("SELECT DISTINCT code FROM faults")}
    for code in args.code:
        if code.upper() not in known_codes:
            raise UsageError(f"--code {code!r} is not a fault code; allowed: "
                             f"{', '.join(sorted(known_codes))}")


def query(db: sqlite3.Connection, *, since: float | None = None, run: int | None = None,
          codes: list[str] | tuple[str, ...] = (), severity: str | None = None) -> list[dict[str, Any]]:
    """Matching faults, oldest first, each with `wall` (None when the run has no offset)."""
    where, params = [], []
    if run is not None:
        where.append("f.run_id = ?")
        params.append(run)
    if codes:
        where.append(f"f.code IN ({', '.join('?' * len(codes))})")
        params += [c.upper() for c in codes]
    if severity is not None:
        levels = SEVERITIES[SEVERITIES.index(severity):]
        where.append(f"f.severity IN ({', '.join('?' * len(levels))})")
        params += levels
    if since is not None:
        where.append("f.t + r.mono_offset_s >= ?")  # NULL offset: not placeable, left out
        params.append(since)
    sql = ("SELECT f.run_id AS run, f.t, f.code, f.severity, f.message, f.detail, f.action, "
           "f.repeats, f.t + r.mono_offset_s AS wall FROM faults f JOIN runs r ON r.id = f.run_id"
           + (" WHERE " + " AND ".join(where) if where else "") + " ORDER BY f.run_id, f.t")
    return [dict(r) for r in db.execute(sql, params)]


def _unplaced(db: sqlite3.Connection, run: int | None) -> int:
    """Faults --since cannot place (runs without mono_offset_s)."""
    sql = ("SELECT COUNT(*) FROM faults f JOIN runs r ON r.id = f.run_id "
           "WHERE r.mono_offset_s IS NULL" + (" AND f.run_id = ?" if run is not None else ""))
    return int(db.execute(sql, () if run is None else (run,)).fetchone()[0])


def iso_time(wall: float | None) -> str | None:
    """ISO 8601 in local time with its offset (what a log reader compares with the journal)."""
    if wall is None:
        return None
    return datetime.fromtimestamp(wall).astimezone().isoformat(timespec="milliseconds")


def as_json(row: dict[str, Any]) -> dict[str, Any]:
    return {"time": iso_time(row["wall"]), "run": row["run"], "code": row["code"],
            "severity": row["severity"], "message": row["message"], "detail": row["detail"],
            "action": row["action"], "repeats": row["repeats"], "t_monotonic": row["t"]}


def as_text(row: dict[str, Any]) -> str:
    when = (time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(row["wall"]))
            if row["wall"] is not None else f"{row['t']:.3f} monotonic")
    repeats = f"  (×{row['repeats']} repeats)" if row["repeats"] else ""
    lines = [f"{when:<19}  {row['run']:>5}  {row['severity']:<8}  {row['code']:<22}  "
             f"{row['message']}{repeats}"]
    if row["detail"]:
        lines.append(f"    detail: {row['detail']}")
    if row["action"]:
        lines.append(f"    action: {row['action']}")
    return "\n".join(lines)


def open_existing(path: str | Path) -> sqlite3.Connection:
    """The database, which must exist: a reader must not create an empty one at a wrong path."""
    path = Path(path)
    if not path.is_file():
        raise StoreError(f"{path}: no run database there; point store.path at the daemon's "
                         f"(--config FILE or --set store.path=PATH)")
    return connect(path)


def run_faults(args: argparse.Namespace, settings: Settings) -> int:
    try:
        since = parse_since(args.since) if args.since is not None else None
        db = open_existing(settings.store.path)
    except (UsageError, StoreError) as exc:
        print(f"cellctl: {exc}", file=sys.stderr)
        return 2
    try:
        _check_filters(args, db, Path(settings.store.path))
        rows = query(db, since=since, run=args.run, codes=args.code, severity=args.severity)
        unplaced = _unplaced(db, args.run) if since is not None else 0
    except UsageError as exc:
        print(f"cellctl: {exc}", file=sys.stderr)
        return 2
    except sqlite3.Error as exc:
        print(f"cellctl: {settings.store.path}: cannot read the faults ({exc})", file=sys.stderr)
        return 2
    finally:
        db.close()
    _print(rows, args.json)
    if unplaced:
        print(f"cellctl: {unplaced} fault(s) of runs without a wall-clock offset (written by an "
              f"older cellctl) cannot be placed in time and were left out by --since",
              file=sys.stderr)
    return 0


def _print(rows: list[dict[str, Any]], as_json_lines: bool) -> None:
    if as_json_lines:
        for row in rows:
            print(json.dumps(as_json(row), ensure_ascii=False))
        return
    if not rows:
        print("no faults")
        return
    print(f"{'time':<19}  {'run':>5}  {'severity':<8}  {'code':<22}  message")
    for row in rows:
        print(as_text(row))
