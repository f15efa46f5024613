"""A layer's 2.5D grid in the job's frame, and its file format.

`layer-N.npz` holds `height` (2-D, mm, NaN where never seen), `count` (observations fused
into each cell), `planned` (the layer's planned surface, mm, NaN where the plan has nothing),
`x0_mm`, `y0_mm` (the world x, y of cell [0, 0]'s centre) and `cell_mm`; rows run along y.
The simulated cell's truth (`truth/layer-N.npz`) is the same format; its `count` is how many of
the cell's 0.1 mm samples carry material (25 of 25: a cell beads cover whole), and it adds
`span_mm`, how far the true surface rises within each cell (a wall where it is large).
"""

from __future__ import annotations

import io
from dataclasses import dataclass
from pathlib import Path

import numpy as np


@dataclass
class LayerGrid:
    """Cell [i, j] is at (x0_mm + j * cell_mm, y0_mm + i * cell_mm)."""

    x0_mm: float
    y0_mm: float
    cell_mm: float
    height: np.ndarray  # (ny, nx) mm, NaN: never seen
    count: np.ndarray  # (ny, nx) observations
    planned: np.ndarray | None = None
    span: np.ndarray | None = None  # the truth's: max - min of the cell's true surface, mm

    @classmethod
    def empty(cls, x0_mm: float, y0_mm: float, cell_mm: float, shape: tuple[int, int]) -> LayerGrid:
        return cls(x0_mm, y0_mm, cell_mm, np.full(shape, np.nan), np.zeros(shape, np.int64))

    @property
    def shape(self) -> tuple[int, int]:
        return self.height.shape  # type: ignore[return-value]

    def centres(self) -> tuple[np.ndarray, np.ndarray]:
        """The cells' world x (columns) and y (rows), mm."""
        ny, nx = self.shape
        return self.x0_mm + self.cell_mm * np.arange(nx), self.y0_mm + self.cell_mm * np.arange(ny)

    def sample(self, values: np.ndarray, xy: np.ndarray) -> np.ndarray:
        """`values` (an array of this grid's shape) at the cell nearest each world point of
        `xy` (..., 2) mm; NaN outside the grid."""
        ny, nx = self.shape
        j = np.rint((xy[..., 0] - self.x0_mm) / self.cell_mm).astype(np.int64)
        i = np.rint((xy[..., 1] - self.y0_mm) / self.cell_mm).astype(np.int64)
        inside = (i >= 0) & (i < ny) & (j >= 0) & (j < nx)
        out = np.full(xy.shape[:-1], np.nan)
        out[inside] = values[i[inside], j[inside]]
        return out

    def cropped(self) -> LayerGrid:
        """The smallest grid holding every cell seen (or planned): what is stored."""
        seen = self.count > 0
        if self.planned is not None:
            seen |= np.isfinite(self.planned)
        if not seen.any():
            return self
        rows, cols = np.flatnonzero(seen.any(axis=1)), np.flatnonzero(seen.any(axis=0))
        r, c = slice(rows[0], rows[-1] + 1), slice(cols[0], cols[-1] + 1)
        return LayerGrid(self.x0_mm + c.start * self.cell_mm, self.y0_mm + r.start * self.cell_mm,
                         self.cell_mm, self.height[r, c].copy(), self.count[r, c].copy(),
                         None if self.planned is None else self.planned[r, c].copy())

    def save(self, path: str | Path) -> Path:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(self.to_bytes())
        return path

    def to_bytes(self) -> bytes:
        """The layer-N.npz file's bytes (what the store keeps)."""
        planned = self.planned if self.planned is not None else np.full(self.shape, np.nan)
        out = io.BytesIO()
        extra = {} if self.span is None else {"span_mm": self.span.astype(np.float32)}
        np.savez_compressed(out, height=self.height.astype(np.float32),
                            count=self.count.astype(np.int32), planned=planned.astype(np.float32),
                            x0_mm=self.x0_mm, y0_mm=self.y0_mm, cell_mm=self.cell_mm, **extra)
        return out.getvalue()

    @classmethod
    def from_bytes(cls, data: bytes) -> LayerGrid:
        return cls.load(io.BytesIO(data))

    @classmethod
    def load(cls, path: str | Path | io.BytesIO) -> LayerGrid:
        with np.load(path) as f:
            planned = f["planned"].astype(np.float64)
            return cls(float(f["x0_mm"]), float(f["y0_mm"]), float(f["cell_mm"]),
                       f["height"].astype(np.float64), f["count"].astype(np.int64),
                       planned if np.isfinite(planned).any() else None,
                       f["span_mm"].astype(np.float64) if "span_mm" in f.files else None)
