"""The plate as layer 0's slices see it (cellctl/capture/plate_level.py), and the capture
service's CAMERA_PLATE_OFFSET: a camera that reads the plate off reads every layer off, and
the layer-to-layer correction lays the next one thicker or thinner for it."""

from __future__ import annotations

import numpy as np
import pytest

from cellctl.capture.plate_level import SLICES, PlateLevel
from cellctl.capture.service import CaptureService
from cellctl.config import load_settings
from cellctl.faults import FaultLog
from cellctl.link.protocol import JobStart


def slice_at(plate_mm: float, *, layer: int = 0, ok: bool = True, height: float = 2.0,
             target: float = 2.0) -> dict:
    """A slice record of a bead on a plate the camera sees at `plate_mm` (the path's at 0):
    the nozzle path at the target height, the crest `height` above the plate seen."""
    z = target + 2.0 * layer
    return {"type": "slice", "layer": layer, "ok": ok, "z_mm": z, "target_height_mm": target,
            "height_mm": height, "top_z_mm": z - target + plate_mm + height}


def readings(offset: float, scatter: float, n: int = SLICES, seed: int = 1) -> list[dict]:
    rng = np.random.default_rng(seed)
    return [slice_at(offset + scatter * rng.standard_normal(),
                     height=2.0 + 0.05 * rng.standard_normal()) for _ in range(n)]


def test_a_camera_that_reads_the_plate_low_is_found_once_the_slices_are_in() -> None:
    level, got = PlateLevel(), []
    for record in readings(-0.034, 0.038):
        got.append(level.observe(record))
    assert got[:-1] == [None] * (SLICES - 1)
    offset = got[-1]
    assert offset is not None and offset.slices == SLICES
    assert offset.offset_mm == pytest.approx(-0.034, abs=0.012)
    assert offset.scatter_mm == pytest.approx(0.038, rel=0.35)
    assert offset.beyond(0.02)
    # every top reads low by as much: the next layer gets ((2 + 0.034) / 2)^2 of the section
    assert offset.next_layer_section() == pytest.approx(((2.0 - offset.offset_mm) / 2.0) ** 2)
    assert level.observe(readings(-0.034, 0.038)[0]) is None  # once a job


def test_within_the_tolerance_or_within_the_noise_is_not_an_offset() -> None:
    calibrated = PlateLevel()
    for record in readings(0.0, 0.038):
        result = calibrated.observe(record)
    assert result is not None and not result.beyond(0.02)
    noisy = PlateLevel()  # 0.03 off, but 0.3 mm of scatter: 3 standard errors are 0.18
    for record in readings(0.03, 0.3, seed=4):
        result = noisy.observe(record)
    assert result is not None and abs(result.offset_mm) > 0.02 and not result.beyond(0.02)


def test_only_usable_layer_0_slices_count_and_a_new_job_checks_again() -> None:
    level = PlateLevel(slices=3)
    skipped = [slice_at(-0.1, layer=1), slice_at(-0.1, ok=False),
               {**slice_at(-0.1), "top_z_mm": None}, {**slice_at(-0.1), "height_mm": float("nan")},
               {**slice_at(-0.1), "target_height_mm": 0.0}, {"type": "slice"}]
    assert all(level.observe(r) is None for r in skipped)
    assert [level.observe(slice_at(-0.1)) is None for _ in range(3)] == [True, True, False]
    level.reset()
    assert [level.observe(slice_at(+0.2)) for _ in range(3)][-1].offset_mm == pytest.approx(0.2)


def _service(*sets: str) -> tuple[CaptureService, FaultLog]:
    faults = FaultLog()
    return CaptureService(load_settings(None, ["logging.level=error", *sets]), None, None,
                          faults), faults


def test_the_capture_service_raises_it_with_what_it_does_to_the_next_layer() -> None:
    service, faults = _service()
    for record in readings(-0.05, 0.02):
        service._emit(record)
    assert faults.counts.get("CAMERA_PLATE_OFFSET") == 1
    (fault,) = [f for f in faults.recent if f.code == "CAMERA_PLATE_OFFSET"]
    off = service.plate_offset
    assert off is not None and off.offset_mm == pytest.approx(-0.05, abs=0.01)
    assert f"each layer reads {-off.offset_mm:.3f} mm low" in fault.detail
    assert f"lays the next with {off.next_layer_section():.3f}x the section" in fault.detail
    service.on_robot_event(JobStart(0, 0, 1, "next"))  # a new job: checked again
    assert service.plate_offset is None
    for record in readings(0.0, 0.02):
        service._emit(record)
    assert faults.counts.get("CAMERA_PLATE_OFFSET") == 1 and service.plate_offset is not None


def test_a_tolerance_of_0_turns_the_check_off() -> None:
    service, faults = _service("camera.plate_tolerance_mm=0")
    for record in readings(-0.5, 0.02):
        service._emit(record)
    assert "CAMERA_PLATE_OFFSET" not in faults.counts and service.plate is None
