"""Where the slices land: the capture scheduler against the simulator's true tool path.

Jobs with acceleration ramps, fly-by corners (a U and an arc, as `config/jobs/corners_and_curve`)
and `fine` corners where the tool stops (a zigzag with zone 0), at commanded speeds from 5 to
100 mm/s, with a 30 and a 90 fps camera, through `cellctl.sim.capture_sim`: the real pose
buffer, clock estimator and scheduler, a robot clock with an offset and 30 ppm of drift,
0.3-0.8 ms of network latency, 0.1 ms RMS of error in the camera's exposure stamps.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cellctl.config import load_settings
from cellctl.link.jobs import Job
from cellctl.link.motion import plan_job
from cellctl.physics.depth_render import d405_intrinsics
from cellctl.sim.capture_sim import SimResult, SimTiming, simulate_capture

SPEEDS = (5.0, 10.0, 25.0, 50.0, 100.0)
FPS = (30.0, 90.0)
ARC = [[5.0, 40.0]] + [[30.0 - 25.0 * np.cos(np.radians(a)), 60.0 + 25.0 * np.sin(np.radians(a))]
                       for a in range(0, 181, 5)] + [[55.0, 40.0]]


def test_job(speed: float, zone_mm: float) -> Job:
    """Three beads: a U (two 90 degree corners), an arc, a zigzag (four 60 degree corners)."""
    zigzag = [[0.0, 100.0], [20.0, 110.0], [40.0, 100.0], [60.0, 110.0], [80.0, 100.0],
              [100.0, 110.0]]
    return Job.model_validate({
        "name": f"capture-{speed:g}", "speed_mm_s": speed, "acceleration_mm_s2": 1000.0,
        "zone_mm": zone_mm, "width_mm": 6.0,
        "layers": [{"height_mm": 2.0, "beads": [
            {"id": 1, "points": [[0.0, 0.0], [60.0, 0.0], [60.0, 30.0], [0.0, 30.0]]},
            {"id": 2, "points": [[round(x, 3), round(y, 3)] for x, y in ARC]},
            {"id": 3, "points": zigzag}]}]})


@dataclass(frozen=True)
class CaseResult:
    speed: float
    fps: float
    zone_mm: float
    errors_mm: np.ndarray  # per slice, distance of the slice centre from its mark
    along_mm: np.ndarray
    marks_expected: int
    marks_accounted: int
    gap_marks: int
    frames_dropped: int

    @property
    def rms(self) -> float:
        return float(np.sqrt(np.mean(self.errors_mm**2))) if len(self.errors_mm) else float("nan")

    @property
    def worst(self) -> float:
        return float(self.errors_mm.max()) if len(self.errors_mm) else float("nan")


# The pose sources compared (issue 16): the socket link as the simulation has always fed it
# (every 4 ms trajectory sample, stamped exactly), as a RAPID CRobT/ClkRead loop can be (its
# stated minimum of 100 Hz, rapid/README.md, each stamp up to 2 ms after its position was
# read), and EGM position streaming beside that loop (250 Hz, the controller's own stamps)
POSE_SOURCES: dict[str, dict[str, object]] = {
    "socket, ideal": {},
    "socket, RAPID loop": {"socket_rate_hz": 100.0, "stamp_late_ms": 2.0},
    "EGM": {"socket_rate_hz": 100.0, "stamp_late_ms": 2.0, "pose_source": "egm"},
}


def run_case(speed: float, fps: float, zone_mm: float, *, seed: int = 0,
             drop_frames: float = 0.0, sets: tuple[str, ...] = (),
             source: str = "socket, ideal") -> CaseResult:
    settings = load_settings(None, [f"camera.fps={fps}", *sets])
    timing = SimTiming(seed=seed, drop_frames=drop_frames, **POSE_SOURCES[source])  # type: ignore[arg-type]
    result: SimResult = simulate_capture(plan_job(test_job(speed, zone_mm)), settings,
                                         d405_intrinsics(), timing)
    return CaseResult(speed, fps, zone_mm, np.array([p.error_mm for p in result.placements]),
                      np.array([p.along_error_mm for p in result.placements]),
                      result.marks_expected, result.marks_accounted,
                      sum(g.marks for g in result.gaps), result.frames_dropped)


def evaluate(seeds: int = 3) -> list[CaseResult]:
    out = []
    for fps in FPS:
        for speed in SPEEDS:
            for zone in (1.0, 0.0):
                parts = [run_case(speed, fps, zone, seed=s) for s in range(seeds)]
                out.append(CaseResult(
                    speed, fps, zone, np.concatenate([p.errors_mm for p in parts]),
                    np.concatenate([p.along_mm for p in parts]),
                    sum(p.marks_expected for p in parts), sum(p.marks_accounted for p in parts),
                    sum(p.gap_marks for p in parts), sum(p.frames_dropped for p in parts)))
    return out


def by_pose_source(seeds: int = 3, speeds: tuple[float, ...] = (25.0, 50.0, 100.0)
                   ) -> dict[tuple[float, float, str], float]:
    """Slice position RMS (mm) per (fps, speed, pose source), fly-by corners, all seeds."""
    out = {}
    for fps in FPS:
        for speed in speeds:
            for source in POSE_SOURCES:
                errs = np.concatenate([run_case(speed, fps, 1.0, seed=s, source=source).errors_mm
                                       for s in range(seeds)])
                out[(fps, speed, source)] = float(np.sqrt(np.mean(errs ** 2)))
    return out
