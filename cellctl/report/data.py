"""One run from the run database, as the arrays the report's plots and tables need.

Why a separate loader: the plots and the page then work on plain numpy arrays (NaN where the
database holds NULL) and never touch SQLite, so they are tested with made-up runs as easily
as with real ones. The database is only read.
"""

from __future__ import annotations

import itertools
import sqlite3
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from cellctl.store.db import StoreError, connect

# slice columns loaded as float arrays (NULL -> NaN)
FLOAT_COLUMNS = ("s_mm", "t", "x_mm", "y_mm", "z_mm", "width_mm", "height_mm", "area_mm2",
                 "flow_cmd", "latency_ms", "actuator_latency_ms", "behind_mm")
INT_COLUMNS = ("bead_id", "layer", "idx", "ok")
LAID_COLUMNS = ("s_mm", "width_mm", "height_mm", "area_mm2")  # per bead, as float arrays
TEXT_COLUMNS = ("fill", "reason")


class UnknownRun(StoreError):
    """The run id is not in the database; `known` lists the ids that are."""

    def __init__(self, path: Path, run_id: int, known: list[int]) -> None:
        self.known = known
        listed = ", ".join(map(str, known)) or "none"
        super().__init__(f"no run {run_id} in {path} (runs: {listed})")


@dataclass
class Slices:
    """Column arrays of a run's slices in time order, with each slice's bead target."""

    cols: dict[str, np.ndarray]

    def __len__(self) -> int:
        return len(self.cols["t"])

    def __getitem__(self, name: str) -> np.ndarray:
        return self.cols[name]

    def where(self, mask: np.ndarray) -> Slices:
        return Slices({k: v[mask] for k, v in self.cols.items()})

    @property
    def ok(self) -> np.ndarray:
        return self.cols["ok"].astype(bool)

    @property
    def width_error(self) -> np.ndarray:
        """Measured minus target width (mm); NaN for failed slices or beads without target."""
        return self.cols["width_mm"] - self.cols["target_width_mm"]

    @property
    def height_error(self) -> np.ndarray:
        return self.cols["height_mm"] - self.cols["target_height_mm"]


@dataclass
class RunData:
    """Everything the report shows about one run. Times (`t`) stay on the monotonic clock;
    `origin` is the monotonic time the report counts from and `wall(t)` converts."""

    path: Path
    run: dict[str, Any]
    beads: list[dict[str, Any]]
    slices: Slices
    gaps: list[dict[str, Any]]
    corrections: list[dict[str, Any]]
    faults: list[dict[str, Any]]
    events: list[dict[str, Any]] = field(default_factory=list)
    # a simulated run's truth (the `laid` table): bead id -> s_mm, width_mm, height_mm and
    # area_mm2 arrays in arc-length order; empty for a real run
    laid: dict[int, dict[str, np.ndarray]] = field(default_factory=dict)

    @property
    def run_id(self) -> int:
        return int(self.run["id"])

    @property
    def mono_offset_s(self) -> float | None:
        return self.run.get("mono_offset_s")

    @property
    def origin(self) -> float:
        """Monotonic time of the run's start when the wall-clock offset is known (the
        timeline then starts at `runs.started`), else the first slice's (old runs)."""
        if self.mono_offset_s is not None:
            return float(self.run["started"]) - float(self.mono_offset_s)
        times = [float(np.nanmin(self.slices["t"]))] if len(self.slices) else []
        times += [float(r["t"]) for r in self.faults + self.corrections + self.events]
        return min(times) if times else 0.0

    def wall(self, t: float) -> float | None:
        """Wall clock (s since the epoch) of a monotonic time, None if the run lacks the
        offset."""
        return None if self.mono_offset_s is None else t + float(self.mono_offset_s)

    def bead_ids(self, layer: int) -> list[int]:
        """The layer's beads in print order: from the beads table, plus any bead that has
        slices but no row there."""
        ids = [b["bead_id"] for b in self.beads if b["layer"] == layer]
        seen = set(ids)
        in_slices = self.slices["bead_id"][self.slices["layer"] == layer]
        ids += sorted({int(b) for b in in_slices} - seen)
        return ids

    @property
    def layers(self) -> list[int]:
        found = {b["layer"] for b in self.beads} | {int(v) for v in self.slices["layer"]}
        return sorted(found)

    def bead(self, bead_id: int) -> dict[str, Any] | None:
        return next((b for b in self.beads if b["bead_id"] == bead_id), None)


def load_run(path: str | Path, run_id: int) -> RunData:
    """Read one run. Raises StoreError if the database is missing or unusable, UnknownRun if
    the run is not in it."""
    path = Path(path)
    if not path.is_file():  # connect() would create an empty database
        raise StoreError(f"{path}: no run database there (store.path, or --db)")
    db = connect(path)
    try:
        run = db.execute("SELECT * FROM runs WHERE id = ?", (run_id,)).fetchone()
        if run is None:
            known = [r[0] for r in db.execute("SELECT id FROM runs ORDER BY id")]
            raise UnknownRun(path, run_id, known)
        beads = _rows(db, "SELECT * FROM beads WHERE run_id = ? ORDER BY layer, t_start, "
                      "bead_id", run_id)
        return RunData(
            path=path, run=dict(run), beads=beads,
            slices=_slices(db, run_id, beads),
            gaps=_rows(db, "SELECT * FROM gaps WHERE run_id = ? ORDER BY layer, bead_id, "
                       "s_from_mm", run_id),
            corrections=_rows(db, "SELECT * FROM corrections WHERE run_id = ? ORDER BY t",
                              run_id),
            faults=_rows(db, "SELECT * FROM faults WHERE run_id = ? ORDER BY t", run_id),
            events=_rows(db, "SELECT * FROM events WHERE run_id = ? ORDER BY t", run_id),
            laid=_laid(db, run_id))
    finally:
        db.close()


def _rows(db: sqlite3.Connection, sql: str, run_id: int) -> list[dict[str, Any]]:
    return [dict(r) for r in db.execute(sql, (run_id,))]


def _slices(db: sqlite3.Connection, run_id: int, beads: list[dict[str, Any]]) -> Slices:
    names = INT_COLUMNS + FLOAT_COLUMNS + TEXT_COLUMNS
    rows = db.execute(f"SELECT {', '.join(names)} FROM slices WHERE run_id = ? "
                      f"ORDER BY t, bead_id, idx", (run_id,)).fetchall()
    cols: dict[str, np.ndarray] = {}
    for i, name in enumerate(names):
        values = [r[i] for r in rows]
        if name in INT_COLUMNS:
            cols[name] = np.array(values, dtype=np.int64)
        elif name in FLOAT_COLUMNS:
            cols[name] = np.array([np.nan if v is None else v for v in values], dtype=float)
        else:
            cols[name] = np.array(values, dtype=object)
    targets = {b["bead_id"]: b for b in beads}
    for key in ("target_width_mm", "target_height_mm"):
        cols[key] = np.array([_num(targets.get(int(b), {}).get(key)) for b in cols["bead_id"]],
                             dtype=float)
    return Slices(cols)


def _laid(db: sqlite3.Connection, run_id: int) -> dict[int, dict[str, np.ndarray]]:
    out: dict[int, dict[str, np.ndarray]] = {}
    rows = db.execute(f"SELECT bead_id, {', '.join(LAID_COLUMNS)} FROM laid WHERE run_id = ? "
                      f"ORDER BY bead_id, s_mm", (run_id,)).fetchall()
    for bead_id, group in itertools.groupby(rows, key=lambda r: r[0]):
        mine = list(group)
        out[int(bead_id)] = {c: np.array([_num(r[i + 1]) for r in mine], dtype=float)
                             for i, c in enumerate(LAID_COLUMNS)}
    return out


def _num(v: Any) -> float:
    return np.nan if v is None else float(v)
