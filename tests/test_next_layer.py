"""The next layer corrected from the as-built map (issue 15): each bead's factor from its lane
in the map of the layer below, the worker's answer, and the geometry correction using it."""

from __future__ import annotations

import numpy as np
import pytest

from cellctl.asbuilt.fusion import HeightFusion
from cellctl.asbuilt.grid import LayerGrid
from cellctl.asbuilt.live import LiveFusion
from cellctl.asbuilt.next_layer import best_factor, layer_scales, next_layer_scales
from cellctl.asbuilt.plan import planned_surfaces
from cellctl.asbuilt.worker import FusionWorker
from cellctl.commands.status import render
from cellctl.config import load_settings
from cellctl.control.geometry import GeometryCorrection
from cellctl.control.slices import Ahead
from cellctl.link.jobs import Job
from cellctl.link.motion import TOOL_DOWN, plan_job
from cellctl.link.protocol import BeadEnd, BeadStart, JobStart
from cellctl.link.server import pose_state
from cellctl.physics.depth_render import d405_intrinsics
from cellctl.physics.heightmap import HeightMap, deposit_bead
from cellctl.physics.heightmap_render import HeightMapRenderer
from devices.mount import CameraMount

PITCH = 7.0
K = d405_intrinsics()
MOUNT = CameraMount(load_settings(None, []).camera)
ROI = (-15.0, 30.0, -15.0, 65.0, -5.0, 15.0)


def _job(layers: int = 2, beads: int = 3, off: float = 0.0) -> Job:
    """`layers` of `beads` along y, PITCH apart; the third `off` further out."""
    def x(k: int) -> float:
        return PITCH * k + (off if k == 2 else 0.0)

    return Job.model_validate({"name": "t", "speed_mm_s": 25.0, "width_mm": 6.0,
                               "nominal_flow": 2.0, "layers": [
                                   {"height_mm": 2.0, "beads": [
                                       {"id": 10 * (n + 1) + k,
                                        "points": [[x(k), 0.0], [x(k), 50.0]]}
                                       for k in range(beads)]} for n in range(layers)]})


def _layer0(built_change=None) -> tuple[LayerGrid, np.ndarray]:
    """Layer 0's map (its `planned` the design's) and the design's top after layer 1;
    `built_change(x, y, planned)` gives the built heights (default: as designed)."""
    traj = plan_job(_job())
    grid = LayerGrid.empty(-10.0, -10.0, 0.5, (150, 80))
    planned = planned_surfaces(traj, grid, [0, 1])
    grid.planned = planned[0]
    built = np.where(np.isfinite(planned[0]), planned[0], 0.0)
    if built_change is not None:
        xs, ys = grid.centres()
        gx, gy = np.meshgrid(xs, ys)
        built = built_change(gx, gy, built)
    grid.height, grid.count = built, np.ones(grid.shape, np.int64)
    return grid, planned[1]


def _mid(scales, bead_id: int) -> np.ndarray:
    on = (scales.bead_id == bead_id) & (scales.xy[:, 1] > 10) & (scales.xy[:, 1] < 40)
    return scales.k[on]


def test_a_layer_built_as_designed_gets_no_correction_along_its_beads():
    below, designed = _layer0()
    scales = layer_scales(below, designed, plan_job(_job()), 1)
    assert scales is not None and set(scales.bead_id) == {20, 21, 22}
    for bead in (20, 21, 22):
        assert np.all(np.abs(_mid(scales, bead) - 1.0) <= 0.05)


def test_a_low_layer_gets_the_section_that_raises_the_next_to_the_design():
    # every bead of layer 0 laid 0.4 mm low: a bead of height h rises by sqrt(k), so the next
    # layer's crest reaches the design with k = ((2 + 0.4) / 2)^2 = 1.44
    below, designed = _layer0(lambda x, y, b: np.maximum(b - 0.4, 0.0))
    scales = layer_scales(below, designed, plan_job(_job()), 1)
    assert np.median(_mid(scales, 21)) == pytest.approx(1.44, abs=0.08)


def _off_pitch_layer0(designed_off: float):
    """Layer 0 as the robot laid it with its third bead 1.5 mm off the pitch, and that bead
    laid fat (crest 0.3 mm high, as the fill correction lays into the gap); the design's
    third bead `designed_off` from the pitch."""
    design, robot = plan_job(_job(off=designed_off)), plan_job(_job(off=1.5))
    grid = LayerGrid.empty(-10.0, -10.0, 0.5, (150, 80))
    planned = planned_surfaces(design, grid, [0, 1])
    fine = HeightMap.empty((-10.2, 29.8), (-10.2, 64.8), 0.1)
    for x, w, h in ((0.0, 6.0, 2.0), (PITCH, 6.0, 2.0), (2 * PITCH + 1.5, 6.9, 2.3)):
        deposit_bead(fine, np.array([[x, 0.0], [x, 50.0]]), 0, np.inf, 0.0, w, h, "parabolic")
    ny, nx = grid.shape
    grid.height = fine.heights_mm[: ny * 5, : nx * 5].reshape(ny, 5, nx, 5).mean(axis=(1, 3))
    grid.count, grid.planned = np.ones(grid.shape, np.int64), planned[0]
    return layer_scales(grid, planned[1], robot, 1)


def test_a_groove_in_a_beads_lane_keeps_its_material_where_its_crest_alone_would_cut_it():
    # the bead above the fat one: its crest alone says 0.3 mm too high, k = (1.7 / 2)^2 = 0.72
    # (what the slices' term gives, and the map too when the design is where it was laid);
    # with the design on pitch, the groove its lane holds (where the design wanted material)
    # keeps most of its section
    on_its_path = _off_pitch_layer0(designed_off=1.5)
    on_pitch = _off_pitch_layer0(designed_off=0.0)
    assert np.median(_mid(on_its_path, 22)) == pytest.approx(0.72, abs=0.06)
    assert np.median(_mid(on_pitch, 22)) > np.median(_mid(on_its_path, 22)) + 0.1
    for scales in (on_its_path, on_pitch):  # the beads laid as designed: nothing
        assert np.all(np.abs(_mid(scales, 20) - 1.0) <= 0.05)


def test_an_overfilled_end_gets_less_material_above_it():
    def blob(x, y, b):  # bead 11's end at y = 50 laid 1.5 mm high
        return np.where((np.abs(x - PITCH) < 3.0) & (y > 46.0), b + 1.5, b)

    below, designed = _layer0(blob)
    scales = layer_scales(below, designed, plan_job(_job()), 1)
    on = scales.bead_id == 21
    end = on & (scales.xy[:, 1] > 47.0)
    assert scales.k[end].max() < 0.8 and np.median(_mid(scales, 21)) == pytest.approx(1, abs=0.05)


def test_where_the_map_never_saw_the_path_there_is_no_factor():
    below, designed = _layer0()
    below.height[:, np.abs(below.centres()[0] - PITCH) < 1.0] = np.nan  # bead 11 never seen
    scales = layer_scales(below, designed, plan_job(_job()), 1)
    assert 21 not in set(scales.bead_id) and {20, 22} <= set(scales.bead_id)


def test_the_factor_is_the_least_squares_one_within_its_bounds():
    u = np.arange(-3.0, 3.01, 0.25)
    built = np.zeros((1, len(u)))
    target = (2.0 * 1.2 * np.clip(1 - (2 * u / (6.0 * 1.2)) ** 2, 0, None))[None]  # k = 1.44
    ks = np.arange(0.5, 3.0, 0.01)
    assert best_factor(built, target, u, 6.0, 2.0, ks)[0] == pytest.approx(1.44, abs=0.011)
    assert best_factor(built, 10 * target, u, 6.0, 2.0, ks)[0] == pytest.approx(ks[-1])


def test_without_a_plan_or_a_map_below_the_answer_says_why():
    traj = plan_job(_job())
    assert "control.plan_job" in next_layer_scales(None, None, 1)
    assert "no map of layer 0" in next_layer_scales(HeightFusion((0, 25), extent_mm=80.0),
                                                     (traj, traj), 1)
    assert "no bead in layer 5" in _worker_answer(traj, layer=5, frames=True)


def _frames(hm: HeightMap, step: float = 10.0):
    r = HeightMapRenderer(K, 848, 480)
    for x in (0.0, PITCH, 2 * PITCH):
        for y in np.arange(0.0, 50.0, step):
            T = MOUNT.uncorrected(np.array([x, y, 2.0]), TOOL_DOWN)
            yield r.render(hm, T).copy(), T


def _worker_answer(traj, *, layer: int, frames: bool):
    hm = HeightMap.empty((-60, 80), (-60, 110), 0.1)
    for k in range(3):
        deposit_bead(hm, np.array([[PITCH * k, 0.0], [PITCH * k, 50.0]]), 0, 50, 0.0, 6.0, 2.0,
                     "parabolic")
    worker = FusionWorker(extent_mm=80.0)
    try:
        worker.start_grid((PITCH, 25.0))
        worker.plans(traj, traj)
        for depth, T in (_frames(hm) if frames else ()):
            while not worker.add(depth, None, K, T, 0, roi_mm=ROI):
                pass  # every frame, so the answer is deterministic
        worker.request_scales(layer)
        asked, answer = worker.scales.get(timeout=60.0)
        assert asked == layer
        return answer
    finally:
        worker.close()


def test_the_worker_answers_with_the_factors_once_the_frames_before_are_fused():
    answer = _worker_answer(plan_job(_job()), layer=1, frames=True)
    assert not isinstance(answer, str), answer
    assert set(answer.bead_id) == {20, 21, 22} and answer.from_layer == 0
    assert np.all(np.abs(_mid(answer, 21) - 1.0) <= 0.1)  # seen as designed


def _ahead(x: float, y: float) -> Ahead:
    return Ahead(x=x, y=y, z=4.0, heading=(0.0, 1.0))


def test_the_map_factor_replaces_the_slices_height_term_on_its_beads_only():
    g = GeometryCorrection()
    g.heights.add(0, 0.0, 25.0, 0.5)  # the slices: layer 0 half a millimetre low at bead 20
    g.heights.add(0, PITCH, 35.0, 0.5)
    g.use_map(1, np.array([21, 21]), np.array([[PITCH, 24.5], [PITCH, 25.0]]),
              np.array([0.8, 0.8]))
    assert g.corrections[-1][0] == "layer_map"
    g.start_bead(20, 1, 6.0, 2.0)
    assert g.scale_at(_ahead(0.0, 25.0)) == pytest.approx((2.5 / 2.0) ** 2)  # the slices'
    g.start_bead(21, 1, 6.0, 2.0)
    assert g.scale_at(_ahead(PITCH, 25.0)) == pytest.approx(0.8)  # the map's
    assert g.map_factor == pytest.approx(0.8)
    assert g.scale_at(_ahead(PITCH, 35.0)) == pytest.approx((2.5 / 2.0) ** 2)  # beyond reach
    assert g.map_factor is None


def _bead_start(bead_id: int, layer: int, x: float, y: float) -> BeadStart:
    return BeadStart(0, 0, 1, bead_id, 6.0, 2.0, layer, 2.0, 25.0, x, y, 2.0 * (layer + 1))


def _live(frames: bool, plans: bool = True) -> tuple[LiveFusion, list]:
    """The daemon's side of the map, in the loop (asbuilt.worker false): layer 0's beads
    seen (or not), then layer 1's first bead starts."""
    settings = load_settings(None, ["asbuilt.enabled=true", "asbuilt.worker=false",
                                    "asbuilt.extent_mm=80"])
    live = LiveFusion(settings.asbuilt, pose_state(settings.robot)[1])
    got: list = []
    live.on_scales = lambda layer, answer: got.append((layer, answer))
    traj = plan_job(_job())
    if plans:
        live.plans(traj, traj)
    live.on_event(_bead_start(10, 0, 0.0, 0.0))
    hm = HeightMap.empty((-60, 80), (-60, 110), 0.1)
    for k in range(3):
        deposit_bead(hm, np.array([[PITCH * k, 0.0], [PITCH * k, 50.0]]), 0, 50, 0.0, 6.0, 2.0,
                     "parabolic")
    for k in range(3):  # the tool's way along each bead, so the region of interest follows
        live.on_event(_bead_start(10 + k, 0, PITCH * k, 0.0))
        live.on_event(BeadEnd(0, 0, 1, 10 + k, PITCH * k, 50.0, 2.0))
    for depth, T in (_frames(hm) if frames else ()):
        live.on_frame(depth, None, K, T)
    live.on_event(_bead_start(20, 1, 0.0, 50.0))
    live.poll()
    return live, got


def test_at_a_layers_first_bead_the_daemon_gets_its_factors_once():
    live, got = _live(frames=True)
    assert [layer for layer, _ in got] == [1]
    layer, scales = got[0]
    assert not isinstance(scales, str) and set(scales.bead_id) == {20, 21, 22}
    live.on_event(_bead_start(21, 1, PITCH, 0.0))  # the layer's next bead: not asked again
    live.poll()
    assert len(got) == 1
    snap = live.snapshot()
    assert snap["layer"] == 1 and snap["next_layer"] == {1: pytest.approx(1.0, abs=0.1)}
    assert "next layer from the map: layer 1 x1.0" in render({"asbuilt": snap})


def test_a_layer_without_a_map_below_is_answered_with_why_and_without_a_plan_not_asked():
    live, got = _live(frames=False)
    assert got == [(1, "no map of layer 0: no frame of it was fused")]
    assert live.snapshot()["next_layer"] == {1: got[0][1]}
    assert _live(frames=True, plans=False)[1] == []


def test_a_new_job_asks_again_and_drops_the_last_jobs_factors():
    live, got = _live(frames=True)
    live.on_event(JobStart(0, 0, 1, "next"))
    live.on_event(_bead_start(20, 1, 0.0, 50.0))  # the same ids, the new job's
    live.poll()
    assert [layer for layer, _ in got] == [1, 1]
    g = GeometryCorrection()
    g.use_map(1, np.array([21]), np.array([[PITCH, 25.0]]), np.array([0.8]))
    g.new_job()
    g.start_bead(21, 1, 6.0, 2.0)
    assert g.scale_at(_ahead(PITCH, 25.0)) == 1.0 and g.map_factor is None


def test_a_failure_in_the_factors_is_an_answer_not_a_dead_worker(monkeypatch):
    fusion = HeightFusion((PITCH, 25.0), extent_mm=80.0)
    hm = HeightMap.empty((-60, 80), (-60, 110), 0.1)
    deposit_bead(hm, np.array([[0.0, 0.0], [0.0, 50.0]]), 0, 50, 0.0, 6.0, 2.0, "parabolic")
    for depth, T in list(_frames(hm))[:3]:
        fusion.add(depth, None, K, T, 0, roi_mm=ROI)

    def broken(*args, **kwargs):
        raise ValueError("a path of one point")

    monkeypatch.setattr("cellctl.asbuilt.next_layer.layer_scales", broken)
    traj = plan_job(_job())
    answer = next_layer_scales(fusion, (traj, traj), 1)
    assert answer == "the factors could not be computed (ValueError: a path of one point)"
