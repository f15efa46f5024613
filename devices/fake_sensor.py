"""The fake camera's frame sensor, as configured (`camera.fake.sensor`): the exact render
through the sensor model, or the stereo pair and its matcher. A module of its own so that the
camera (devices/fake_camera.py) and its render worker (devices/render_worker.py) both take it
from here, and neither from the other (issue 18: that was a circle)."""

from __future__ import annotations

import dataclasses
from typing import Protocol

import numpy as np

from cellctl.config.schema import CameraSection
from cellctl.physics.depth_render import d405_intrinsics, sr300_intrinsics
from cellctl.physics.heightmap import HeightMap
from cellctl.physics.heightmap_render import HeightMapRenderer
from cellctl.physics.sensor_model import SensorModel, sensor_model_for
from cellctl.physics.stereo import StereoParams, StereoSensor


def fake_intrinsics(camera: CameraSection) -> np.ndarray:
    """The modelled camera's K at the configured resolution (nominal fields of view)."""
    make = d405_intrinsics if camera.model == "d405" else sr300_intrinsics
    return make(camera.width, camera.height)


def sensor_for(camera: CameraSection) -> SensorModel:
    """The model's preset with the config's overrides (null keeps the preset)."""
    preset = sensor_model_for(camera.model)
    fake = camera.fake
    changes = {k: v for k, v in {
        "depth_scale_m": camera.depth_units_m, "noise_mm_at_100mm": fake.noise_mm_at_100mm,
        "edge_blur_px": fake.edge_blur_px, "shadow_side": fake.shadow_side,
        "dropout": fake.dropout}.items() if v is not None}
    return dataclasses.replace(preset, **changes)


class FrameSensor(Protocol):
    """What makes a depth frame of the scene: the uint16 frame (units of depth_scale_m,
    0 = invalid) the camera at T_world_camera (metres) delivers."""

    depth_scale_m: float

    def frame(self, hm: HeightMap, T_world_camera: np.ndarray, rng: np.random.Generator, *,
              out: np.ndarray | None = None) -> np.ndarray: ...


class ModelSensor:
    """The exact render through the sensor model (`camera.fake.sensor: model`)."""

    def __init__(self, K: np.ndarray, width: int, height: int, model: SensorModel) -> None:
        self.K = K
        self.model = model
        self.depth_scale_m = model.depth_scale_m
        self.renderer = HeightMapRenderer(K, width, height)
        self._depth_m = np.empty((height, width), np.float32)  # scratch, reused

    def frame(self, hm: HeightMap, T_world_camera: np.ndarray, rng: np.random.Generator, *,
              out: np.ndarray | None = None) -> np.ndarray:
        depth_m = self.renderer.render(hm, T_world_camera, out=self._depth_m)
        return self.model.apply(depth_m, self.K, rng, out=out)


def stereo_params_for(camera: CameraSection) -> StereoParams:
    """The D405's stereo pair (its baseline from the model preset) with the config's matcher."""
    fake = camera.fake
    return StereoParams(baseline_mm=sensor_model_for(camera.model).shadow_baseline_mm,
                        block=fake.stereo_block, near_m=fake.stereo_near_m,
                        far_m=fake.stereo_far_m, depth_scale_m=camera.depth_units_m,
                        texture_mm=fake.stereo_texture_mm, ir_noise=fake.stereo_ir_noise,
                        subpixel=fake.stereo_subpixel)


def frame_sensor_for(camera: CameraSection) -> FrameSensor:
    """The configured frame sensor (`camera.fake.sensor`), for the camera's K and size."""
    K = fake_intrinsics(camera)
    if camera.fake.sensor == "stereo":
        return StereoSensor(K, camera.width, camera.height, stereo_params_for(camera))
    return ModelSensor(K, camera.width, camera.height, sensor_for(camera))
