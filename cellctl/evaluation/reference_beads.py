"""Reference beads for `cellctl calibrate beads`, made through the simulated cell's own camera.

A cell engineer calibrates the profiler by printing a few single beads on the bare plate,
taking a frame of each from the print pose, and measuring each with calipers (issue 13, item
3); and a few two-layer single-bead walls, whose top bead, measured the same way, tells how
the camera reads a later layer's flank beside the drop to the plate (`reference_walls`). In
the simulated cell the same is done here: straight beads of the cell's material (the process
simulator lays parabolic sections: cellctl.physics.process), painted on a flat plate,
seen by the fake camera the configuration describes (`camera.fake.sensor`: the sensor model
or the stereo pair, at the configured mount) with the tool at the job's layer height, and
"measured" as calipers would: the width and crest height the bead was painted with, and its
section's area as weighing a length of it would give.

`write_reference` writes one .npz per bead (what `cellctl profile` reads), a frame of the
bare plate (plate.npz) and REFERENCE.yaml beside them: `cellctl fake reference-beads --out
DIR`, then `cellctl calibrate plane DIR/plate.npz --out PLANE.yaml`, `cellctl calibrate beads
DIR/REFERENCE.yaml --config PLANE.yaml --out CAL.yaml`, and `cellctl simulate --config
PLANE.yaml --config CAL.yaml` (benchmarks/sim_cell_calibrated.py does all four).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import yaml

from cellctl.config.schema import CameraSection
from cellctl.inputs import write_frame_npz
from cellctl.link.motion import TOOL_DOWN
from cellctl.physics.heightmap import HeightMap, deposit_bead
from cellctl.physics.process import AREA_FACTOR
from devices.fake_camera import footprint_margin_mm
from devices.fake_sensor import FrameSensor, fake_intrinsics, frame_sensor_for
from devices.mount import CameraMount, tool_camera_transform

# the simulated cell's material and print height (cellctl.sim.scenarios.cell_job: 6 x 2 mm beads,
# layers of 2 mm); reference beads span what the cell lays, and some more either way
SHAPE = "parabolic"
WIDTH_MM = (4.5, 8.0)
ASPECT = (2.4, 3.6)  # width / height (the process lays 3)
STAND_OFF_MM = 2.0
RASTER_MM = 0.1
PLATE_FRAME = "plate.npz"  # the bare plate beside the beads' frames
PLATE_SEED = 11  # its patch of the plate and its noise


@dataclass(frozen=True)
class ReferenceCase:
    width_mm: float
    height_mm: float
    seed: int  # its patch of the plate (the stereo texture) and the frame's noise
    below: tuple[float, float] | None = None  # (width, height) of the bead it stands on

    @property
    def on_layer_mm(self) -> float | None:
        """The top of the layer it stands on, above the plate (None: on the plate)."""
        return None if self.below is None else self.below[1]

    @property
    def area_mm2(self) -> float:
        """The section laid (the shape's share of width x height): what weighing a length of
        the bead gives (mass / (density x length))."""
        return AREA_FACTOR[SHAPE] * self.width_mm * self.height_mm


def reference_beads(count: int = 12, seed: int = 7) -> list[ReferenceCase]:
    """`count` beads, width and aspect drawn uniformly (deterministic in the seed)."""
    gen = np.random.default_rng(seed)
    out = []
    for _ in range(count):
        width = float(gen.uniform(*WIDTH_MM))
        height = width / float(gen.uniform(*ASPECT))
        out.append(ReferenceCase(round(width, 2), round(height, 2), int(gen.integers(2**31))))
    return out


def reference_walls(count: int = 6, seed: int = 8) -> list[ReferenceCase]:
    """`count` two-layer single-bead walls, the top bead the reference: what a cell engineer
    prints so that the calibration can choose the camera's smear on a later layer's flank
    (bead_calibration.py). The lower bead is laid as the cell lays layer 0, a little narrower
    than the top one, so the plate shows beside it as it does between a wall's beads."""
    gen = np.random.default_rng(seed)
    out = []
    for top in reference_beads(count, seed):
        lower = round(top.width_mm * float(gen.uniform(0.9, 1.0)), 2)
        out.append(ReferenceCase(top.width_mm, top.height_mm, top.seed,
                                 (lower, round(lower / 3.0, 2))))
    return out


def render_reference(camera: CameraSection, bead: ReferenceCase,
                     sensor: FrameSensor | None = None) -> tuple[np.ndarray, np.ndarray, float]:
    """(depth uint16, T_world_camera, depth scale) of one bead laid along world y (on the
    bead below it, for a wall), the tool above its middle at the print height, pointing down,
    as the cell's camera sees it.
    `sensor`: the camera's frame sensor, made once for many beads (a stereo pair's texture
    and matcher take a while to build)."""
    rng = np.random.default_rng(bead.seed)
    hm, (x0, y0), reach = _patch(camera, rng)
    path = np.array([[x0, y0 - reach], [x0, y0 + reach]])
    base = 0.0
    if bead.below is not None:
        deposit_bead(hm, path, 0.0, 2.0 * reach, 0.0, bead.below[0], bead.below[1], SHAPE)
        base = bead.below[1]
    deposit_bead(hm, path, 0.0, 2.0 * reach, base, bead.width_mm, bead.height_mm, SHAPE)
    return _seen(camera, hm, np.array([x0, y0, base + STAND_OFF_MM]), rng, sensor)


def render_plate(camera: CameraSection, seed: int = PLATE_SEED,
                 sensor: FrameSensor | None = None) -> tuple[np.ndarray, np.ndarray, float]:
    """(depth uint16, T_world_camera, depth scale) of the bare plate, the tool at the print
    height pointing down: the frame `cellctl calibrate plane` levels the camera on."""
    rng = np.random.default_rng(seed)
    hm, (x0, y0), _ = _patch(camera, rng)
    return _seen(camera, hm, np.array([x0, y0, STAND_OFF_MM]), rng, sensor)


def _patch(camera: CameraSection, rng: np.random.Generator
           ) -> tuple[HeightMap, tuple[float, float], float]:
    """An empty patch of the plate somewhere on it, wide enough for the camera's footprint:
    (its height map, its centre, its half-width in mm)."""
    x0, y0 = (float(v) for v in rng.uniform(-40.0, 40.0, 2))
    reach = footprint_margin_mm(camera)
    hm = HeightMap.empty((x0 - reach, x0 + reach), (y0 - reach, y0 + reach), RASTER_MM)
    return hm, (x0, y0), reach


def _seen(camera: CameraSection, hm: HeightMap, tool_mm: np.ndarray, rng: np.random.Generator,
          sensor: FrameSensor | None) -> tuple[np.ndarray, np.ndarray, float]:
    """The frame of `hm` with the tool at `tool_mm` pointing down. It is taken from where the
    camera really sits (camera.fake.mount_error_*) and carries the mount the cell believes, as
    the cell's own camera does (devices/fake_camera.py)."""
    T = CameraMount(camera).uncorrected(tool_mm, TOOL_DOWN)
    as_built = tool_camera_transform(camera.fake.mount_error_mm, camera.fake.mount_error_deg)
    sensor = sensor or frame_sensor_for(camera)
    return sensor.frame(hm, T @ as_built, rng), T, sensor.depth_scale_m


def write_reference(camera: CameraSection, beads: list[ReferenceCase], out_dir: str | Path
                    ) -> Path:
    """One frame per bead (bead01.npz, ...), a frame of the bare plate (plate.npz, for
    `cellctl calibrate plane`) and REFERENCE.yaml in `out_dir`; returns the YAML's path."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    entries = []
    sensor, K = frame_sensor_for(camera), fake_intrinsics(camera)

    def save(name: str, frame: tuple[np.ndarray, np.ndarray, float]) -> None:
        depth, T, scale = frame
        write_frame_npz(out / name, depth, K, T, depth_scale=scale,
                        travel_dir=np.array([0.0, 1.0]))

    save(PLATE_FRAME, render_plate(camera, sensor=sensor))
    for i, bead in enumerate(beads, 1):
        name = f"bead{i:02d}.npz"
        save(name, render_reference(camera, bead, sensor))
        entry = {"frame": name, "width_mm": bead.width_mm, "height_mm": bead.height_mm}
        if bead.below is None:  # a wall's top bead cannot be weighed alone
            entry["area_mm2"] = round(bead.area_mm2, 3)
        else:
            entry["on_layer_mm"] = bead.on_layer_mm
        entries.append(entry)
    path = out / "REFERENCE.yaml"
    header = (f"# reference beads through the simulated cell's camera ({camera.model}, "
              f"camera.fake.sensor: {camera.fake.sensor}); width and height as laid\n"
              f"# {PLATE_FRAME} beside them is the bare plate, for `cellctl calibrate plane`\n")
    path.write_text(header + yaml.safe_dump({"beads": entries}, sort_keys=False),
                    encoding="utf-8")
    return path
