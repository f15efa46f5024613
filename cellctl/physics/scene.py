"""The printed part as the simulated tool lays it: what the fake camera sees at any instant.

Each bead of a planned trajectory is painted onto a height map along the path the tool really
takes (`Trajectory.bead_path`, corners blended), up to where the nozzle is at the time asked
for: the part grows behind the nozzle as it would under a real one. Its size is the job's
target unless `bead_size` says otherwise: the process simulator (issue 5) supplies width and
height as functions of arc length from flow and speed. A bead is laid on
the layer below (`Bead.base_z_mm`); the nozzle rides at the top of its own layer, so a bead
lower than its layer leaves the stand-off the thesis measured.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from cellctl.link.jobs import Bead
from cellctl.link.motion import Trajectory, path_length, points_along
from cellctl.physics.beads import unit_section
from cellctl.physics.heightmap import HeightMap, Profile, deposit_bead

BeadSize = Callable[[Bead], tuple[Profile, Profile]]  # bead -> (width, height) along s
PIECE_MM = 1.0  # a bead is painted in pieces this long, each on the surface below it
ACROSS_MM = np.linspace(-12.0, 12.0, 241)  # where the surface across a path is sampled


def _at(profile: Profile, s: float) -> float:
    return float(profile(np.array([s]))[0]) if callable(profile) else float(profile)


def overlap_scale(old_rel: np.ndarray, x: np.ndarray, width: float, height: float) -> float:
    """How much a parabolic section must grow (area factor k, width and height by sqrt(k))
    so that the material it adds above what already stands there (`old_rel`, heights above
    the bead's base across it) is its own area: volume conservation beside a neighbour. 1
    when nothing stands in its way; at most 4."""
    target = (2.0 / 3.0) * width * height
    if target <= 0:
        return 1.0
    old = np.maximum(old_rel, 0.0)
    dx = float(x[1] - x[0])

    def added(k: float) -> float:
        r = math.sqrt(k)
        sec = height * r * unit_section("parabolic", 2.0 * x / (width * r))
        return float(np.maximum(sec - old, 0.0).sum()) * dx

    if added(1.0) >= 0.98 * target:
        return 1.0
    lo, hi = 1.0, 4.0
    if added(hi) < target:
        return hi
    for _ in range(14):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if added(mid) < target else (lo, mid)
    return hi


def target_size(bead: Bead) -> tuple[Profile, Profile]:
    return bead.width_mm, bead.height_mm


def surface_along(hm: HeightMap, path_xy: np.ndarray, nominal_z: float, step_mm: float = 0.25
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The surface under a path every `step_mm` of arc length: (s, x, y, z), z `nominal_z`
    where the map has none. What a bead is laid on (its base), sampled as it begins."""
    s = np.arange(0.0, path_length(path_xy) + step_mm, step_mm)
    x, y = points_along(path_xy, s)[0].T
    z = hm.z_at(x, y)
    return s, x, y, np.where(np.isfinite(z), z, nominal_z)


@dataclass(eq=False)
class _Laying:
    bead: Bead
    path_xy: np.ndarray  # (N, 2)
    base_z_nominal: float
    t: np.ndarray  # the trajectory's sample times on this bead
    s: np.ndarray  # the tool's arc length along path_xy at those times
    width: Profile
    height: Profile
    done_mm: float = 0.0
    base_s: np.ndarray | None = None  # the surface under the path when the bead began,
    base_z: np.ndarray | None = None  # sampled along it: what the bead is laid on
    across: np.ndarray | None = None  # (len(base_s), len(ACROSS_MM)): the surface across it
    painted: list[tuple[float, float, float, float]] = field(default_factory=list)  # (s0,
    # s1, width, height) of every piece as painted (a rounded-cap capsule each): what was laid


class TrajectoryScene:
    """`advance_to(t)` paints what the tool has laid by trajectory time t (never un-paints)."""

    def __init__(self, traj: Trajectory, *, raster_mm: float = 0.1, margin_mm: float = 40.0,
                 shape: str = "parabolic", bead_size: BeadSize = target_size,
                 substrate: Callable[[np.ndarray, np.ndarray], np.ndarray] | None = None) -> None:
        self.traj = traj
        self.shape = shape
        lo = traj.position[:, :2].min(axis=0) - margin_mm
        hi = traj.position[:, :2].max(axis=0) + margin_mm
        self.height_map = HeightMap.empty((lo[0], hi[0]), (lo[1], hi[1]), raster_mm)
        self._beads: list[_Laying] = []
        for i, bead in enumerate(traj.beads):
            path = traj.bead_path(i)
            times, s = traj.bead_samples(i)
            width, height = bead_size(bead)
            self._beads.append(_Laying(bead, path[:, :2], bead.base_z_mm, times, s, width,
                                       height))
        if substrate is not None:  # a warped build plate: the substrate height error
            hm = self.height_map
            ny, nx = hm.heights_mm.shape
            xs = hm.origin_mm[0] + hm.resolution_mm * np.arange(nx)
            ys = hm.origin_mm[1] + hm.resolution_mm * np.arange(ny)
            gx, gy = np.meshgrid(xs, ys)
            hm.heights_mm[:] = substrate(gx, gy)
        self.t = -np.inf

    def advance_to(self, t: float) -> None:
        if t <= self.t:
            return
        self.t = t
        for laying in self._beads:
            if laying.t[0] > t or laying.done_mm >= laying.s[-1]:
                continue
            s_now = float(np.interp(t, laying.t, laying.s))
            if laying.base_s is None:
                self._sample_base(laying)
            while s_now > laying.done_mm:  # in pieces: the base follows the surface below
                s1 = min(s_now, laying.done_mm + PIECE_MM)
                sc = 0.5 * (laying.done_mm + s1)
                i = int(np.clip(np.searchsorted(laying.base_s, sc), 0, len(laying.base_s) - 1))
                base = float(laying.base_z[i])
                w, h = _at(laying.width, sc), _at(laying.height, sc)
                k = overlap_scale(laying.across[i] - base, ACROSS_MM, w, h)
                w, h = w * math.sqrt(k), h * math.sqrt(k)
                deposit_bead(self.height_map, laying.path_xy, laying.done_mm, s1, base, w, h,
                             self.shape)
                laying.painted.append((laying.done_mm, s1, w, h))
                laying.done_mm = s1

    def _sample_base(self, laying: _Laying) -> None:
        """What the bead is laid on: the surface under its path as it begins (the layer below,
        a warped plate), never its own paint."""
        s, x, y, laying.base_z = surface_along(self.height_map, laying.path_xy,
                                               laying.base_z_nominal)
        laying.base_s = s
        # the surface across the path, before the bead: where a neighbour of this layer
        # already stands (above the base), the bead's material has to go elsewhere
        dx = np.gradient(x)
        dy = np.gradient(y)
        n = np.hypot(dx, dy)
        nx, ny = dy / np.where(n > 0, n, 1.0), -dx / np.where(n > 0, n, 1.0)
        xs = x[:, None] + nx[:, None] * ACROSS_MM[None, :]
        ys = y[:, None] + ny[:, None] * ACROSS_MM[None, :]
        across = self.height_map.z_at(xs.ravel(), ys.ravel()).reshape(xs.shape)
        laying.across = np.where(np.isfinite(across), across, laying.base_z[:, None])

    def painted(self) -> dict[int, np.ndarray]:
        """Per bead painted so far, its pieces as (n, 4): s0, s1, width, height (mm)."""
        return {b.bead.id: np.array(b.painted, dtype=float).reshape(-1, 4)
                for b in self._beads if b.painted}

    def base_at(self, bead_id: int, s_mm: np.ndarray) -> np.ndarray:
        """The surface a bead was laid on, along its arc length (NaN before it began)."""
        laying = next(b for b in self._beads if b.bead.id == bead_id)
        if laying.base_s is None:
            return np.full_like(np.asarray(s_mm, dtype=float), np.nan)
        return np.interp(s_mm, laying.base_s, laying.base_z)

    def tool_at(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """The tool's position (mm) and orientation (w, x, y, z) at trajectory time t."""
        i = int(np.clip(np.searchsorted(self.traj.t, t, side="right"), 1, len(self.traj.t) - 1))
        return self.traj.position_at(t), self.traj.orientation[i]
