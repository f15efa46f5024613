"""`cellctl replay DIR`: run a recording through the capture pipeline again.

The recorded settings are used (with --set on top; --config replaces them), the pose stream,
events and frames are fed in their recorded order, and the slices and gaps go to
DIR/replay.jsonl (or --out). With the recorded settings the result is the live result,
record for record; the command compares the two and exits 1 if they differ.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from cellctl.capture.recording import RecordingError, open_recording
from cellctl.capture.replay import replay
from cellctl.config import ConfigError, Settings
from cellctl.config.loader import settings_from_data

MISSING = "(missing)"

def register(sub: argparse._SubParsersAction, parent: argparse.ArgumentParser) -> None:
    p = sub.add_parser("replay", parents=[parent], help="re-process a recording",
                       description=__doc__)
    p.add_argument("recording", metavar="DIR", help="a directory made by `cellctl record`")
    p.add_argument("--out", metavar="FILE", default=None,
                   help="where the slices go (default DIR/replay.jsonl)")
    p.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    p.set_defaults(handler=run)


def run(args: argparse.Namespace, settings: Settings) -> int:
    try:
        rec = open_recording(args.recording)
        if args.config is None:
            settings = settings_from_data(rec.settings, args.overrides,
                                          f"{rec.dir}/session.json")
        out_path = Path(args.out) if args.out else rec.dir / "replay.jsonl"
        records: list[dict[str, Any]] = []
        with out_path.open("w", encoding="utf-8") as out:
            def sink(record: dict[str, Any]) -> None:
                records.append(record)
                out.write(json.dumps(record, allow_nan=False) + "\n")

            summary = replay(rec, settings, sink)
    except (RecordingError, ConfigError, OSError) as exc:
        print(f"cellctl: {exc}", file=sys.stderr)
        return 2
    live = rec.live_measurements()
    same = live == records
    result = {"recording": str(rec.dir), "out": str(out_path), "poses": summary.poses,
              "events": summary.events, "frame_offers": summary.offers,
              "slices": summary.slices, "gaps": summary.gaps,
              "live_slices": sum(1 for r in live if r["type"] == "slice"),
              "matches_live": same}
    if not same:
        result["first_difference"] = _first_difference(live, records)
    print(json.dumps(result) if args.json else
          "\n".join(f"{k:16} {v}" for k, v in result.items()))
    unchanged = args.config is None and not args.overrides
    return 1 if unchanged and not same else 0


def _first_difference(live: list[dict], again: list[dict]) -> str:
    for i, (a, b) in enumerate(zip(live, again, strict=False)):
        if a != b:
            keys = sorted(k for k in set(a) | set(b) if k not in a or k not in b or a[k] != b[k])
            moved = (f"{k} {a.get(k, MISSING)!r} -> {b.get(k, MISSING)!r}" for k in keys[:4])
            return f"record {i}: {', '.join(moved)}"
    return f"live has {len(live)} records, replay {len(again)}"
