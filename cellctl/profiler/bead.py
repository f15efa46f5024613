"""One bead's depth frames measured as `cellctl profile` measures a directory (a recording of
one bead): the shape learnt over all of them first, then each frame warm-started from the one
before. Here, not in the command, so that `cellctl calibrate beads` (cellctl.bead_calibration,
a layer below the commands) calibrates exactly what profile reads."""

from __future__ import annotations

import numpy as np

from cellctl.profiler.frame import profile_frame, slice_geometry
from cellctl.profiler.learner import ShapeLearner
from cellctl.profiler.params import ProfilerParams
from cellctl.profiler.result import SliceProfile
from cellctl.profiler.slice import fixed_shape


def measure_bead(frames: list, params: ProfilerParams, correction: np.ndarray,
                 neighbour_mm: float | None = None,
                 on_layer_mm: float | None = None) -> list[SliceProfile]:
    """One bead's frames (cellctl.inputs.DepthFrame) in order, as `cellctl profile` measures
    them: a first pass learns the shape, a second measures (each frame warm-started from the
    one before). `on_layer_mm`: the bead stands on a layer whose top is that high above the
    plate, and is measured as the daemon measures a later layer's bead (capture/pipeline.py):
    the slice's base lifted to that top, the substrate held there, the smear guard on."""
    shape = fixed_shape(params)

    def measure(frame, shape_, previous):
        T, corr, geometry = frame.T_world_camera, correction, None
        if on_layer_mm is not None:  # the geometry lifted: the correction applied to T here
            T, corr = np.asarray(correction, dtype=np.float64) @ T, None
            g = slice_geometry(T, travel_dir=frame.travel_dir, roi=frame.roi,
                               span_mm=params.span_mm, slice_mm=params.slice_mm)
            geometry = None if isinstance(g, str) else g.standing_on(on_layer_mm)
        return profile_frame(frame.depth_m, frame.K, T, params, travel_dir=frame.travel_dir,
                             roi=frame.roi, plane_correction=corr, geometry=geometry,
                             shape=shape_, previous=previous, neighbour_hint_mm=neighbour_mm,
                             substrate_z_mm=None if on_layer_mm is None else 0.0)

    if shape is None and params.method == "fit":
        learner = ShapeLearner(window=max(len(frames), 1))
        for frame in frames:
            learner.observe(measure(frame, None, None))
        shape = learner.shape()
    previous, out = None, []
    for frame in frames:
        prof = measure(frame, shape, previous)
        previous = prof if prof.ok else None
        out.append(prof)
    return out
