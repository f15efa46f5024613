"""The bead profiler: a slice of surface behind the nozzle in, the bead's geometry out.

Pure numpy/OpenCV/SciPy: no I/O, no asyncio, no clocks. Everything is in millimetres in the
bead frame (x across the bead, y along travel, z up from the substrate).
"""

from cellctl.profiler.cloud import profile_cloud, profile_slices, tile_slices
from cellctl.profiler.learner import ShapeLearner
from cellctl.profiler.params import FillParams, GradientParams, ProfilerParams
from cellctl.profiler.result import SliceProfile
from cellctl.profiler.shapes import BOX, COSINE, ELLIPTICAL, PARABOLIC, PRESETS, BeadShape
from cellctl.profiler.slice import profile_slice

__all__ = [
    "BOX",
    "COSINE",
    "ELLIPTICAL",
    "PARABOLIC",
    "PRESETS",
    "BeadShape",
    "FillParams",
    "GradientParams",
    "ProfilerParams",
    "ShapeLearner",
    "SliceProfile",
    "profile_cloud",
    "profile_slice",
    "profile_slices",
    "tile_slices",
]
