"""The as-built map (issue 15): fusing frames into a layer's height map, the planned surface,
the deviation, the file formats, the store, the worker process and `cellctl asbuilt`."""

from __future__ import annotations

import numpy as np
import pytest

from cellctl.asbuilt import worker as worker_module
from cellctl.asbuilt.deviation import LayerDeviation, deviation
from cellctl.asbuilt.fusion import HeightFusion, depth_jumps, image_box
from cellctl.asbuilt.grid import LayerGrid
from cellctl.asbuilt.plan import planned_surfaces, surface_on
from cellctl.asbuilt.truth import map_vs_truth, truth_layers
from cellctl.asbuilt.worker import FusionWorker
from cellctl.cli import main
from cellctl.config import load_settings
from cellctl.link.jobs import Job
from cellctl.link.motion import TOOL_DOWN, plan_job
from cellctl.physics.depth_render import d405_intrinsics
from cellctl.physics.heightmap import HeightMap, deposit_bead
from cellctl.physics.heightmap_render import HeightMapRenderer
from cellctl.physics.process import BeadRecord
from cellctl.store import RunStore, layer_map_blobs
from devices.mount import CameraMount

K = d405_intrinsics()
# The scenes below were made for a camera 120 mm above the nozzle (the simulated mount until
# session 16): a pixel there is 0.27 mm, two to a 0.5 mm cell, and the model camera's 1 px blur
# across a drop hangs 0.37 mm of flank. Closer (the 95 mm default) both effects shrink, so
# the tests keep the view they were designed on rather than lose their case.
MOUNT = CameraMount(load_settings(None, ["camera.mount.translation_mm=[0,0,-120]"]).camera)
ROI = (-15.0, 30.0, -15.0, 65.0, -5.0, 15.0)


def _scene(beads: int = 3) -> HeightMap:
    hm = HeightMap.empty((-60, 80), (-60, 110), 0.1)
    for k in range(beads):
        deposit_bead(hm, np.array([[7.0 * k, 0.0], [7.0 * k, 50.0]]), 0, 50, 0.0, 6.0, 2.0,
                     "parabolic")
    return hm


def _frames(hm: HeightMap, xs=(0.0, 7.0, 14.0), step=1.0):
    """Exact depth (metres) from the tool over each bead, moving along it."""
    r = HeightMapRenderer(K, 848, 480)
    for x in xs:
        for y in np.arange(0.0, 50.0, step):
            T = MOUNT.uncorrected(np.array([x, y, 2.0]), TOOL_DOWN)
            yield r.render(hm, T).copy(), T


def _job() -> Job:
    return Job.model_validate({"name": "t", "speed_mm_s": 25.0, "width_mm": 6.0,
                               "nominal_flow": 2.0, "layers": [{"height_mm": 2.0, "beads": [
                                   {"id": k, "points": [[7.0 * k, 0.0], [7.0 * k, 50.0]]}
                                   for k in range(3)]}]})


def test_exact_frames_fuse_to_the_surface_within_a_twentieth_of_a_millimetre():
    """Exact depth: what is left is the cell's sampling, a mean of the pixels that land in it
    against the mean over its area, on flanks of slope up to 1.3 (0.048 mm RMS here)."""
    hm = _scene()
    f = HeightFusion((7.0, 25.0), cell_mm=0.5, extent_mm=120.0)
    for depth, T in _frames(hm):
        f.add(depth, None, K, T, 0, roi_mm=ROI)
    g = f.layers()[0]
    truth, cover, _ = surface_on(g, hm.z_at)
    whole = cover >= 25
    assert (g.count[whole] > 0).mean() > 0.98
    seen = whole & (g.count > 0)
    assert np.sqrt(np.mean((g.height - truth)[seen] ** 2)) < 0.06


def test_a_bead_laid_on_a_cell_replaces_what_was_below_within_its_looks():
    f = HeightFusion((0.0, 0.0), cell_mm=0.5, extent_mm=20.0, average_frames=5)
    plate = HeightMap.empty((-40, 40), (-40, 40), 0.1)
    r = HeightMapRenderer(K, 848, 480)
    views = [MOUNT.uncorrected(np.array([0.0, 0.5 * k - 14.0, 2.0]), TOOL_DOWN)
             for k in range(55)]  # a camera moving 0.5 mm a frame
    for T in views[:30]:
        f.add(r.render(plate, T).copy(), None, K, T, 0)
    bead = HeightMap.empty((-40, 40), (-40, 40), 0.1)
    bead.heights_mm[:] = 2.0  # the surface rose 2 mm under the whole view
    for T in views[30:]:
        f.add(r.render(bead, T).copy(), None, K, T, 0)
    g = f.layers()[0]
    assert np.nanmedian(g.height) == pytest.approx(2.0, abs=0.02)


def test_a_crop_sent_with_its_place_fuses_as_the_whole_frame_does():
    hm = _scene(1)
    whole, crop = (HeightFusion((0.0, 25.0), extent_mm=80.0) for _ in range(2))
    for depth, T in _frames(hm, xs=(0.0,), step=5.0):
        whole.add(depth, None, K, T, 0, roi_mm=ROI)
        rows, cols = image_box(ROI, K, T, depth.shape)  # what the worker is sent
        crop.add(depth[rows, cols], None, K, T, 0, roi_mm=ROI, crop_at=(rows.start, cols.start),
                 frame_shape=depth.shape)
    a, b = whole.layers()[0], crop.layers()[0]
    assert a.shape == b.shape and np.array_equal(a.count, b.count)
    assert np.array_equal(a.height, b.height, equal_nan=True)


def test_frames_of_the_next_layer_build_its_own_map():
    hm = _scene(1)
    f = HeightFusion((0.0, 25.0), extent_mm=80.0)
    frames = list(_frames(hm, xs=(0.0,), step=10.0))
    for depth, T in frames:
        f.add(depth, None, K, T, 0, roi_mm=ROI)
    for depth, T in frames[:2]:
        f.add(depth, None, K, T, 1, roi_mm=ROI)
    maps = f.layers()
    assert set(maps) == {0, 1}
    assert maps[0].count.max() == len(frames) and maps[1].count.max() == 2  # looks, per layer


def _plate_view(z_mm: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Exact depth (metres) of a flat plate at z_mm, the tool 2 mm above the origin."""
    plate = HeightMap.empty((-40, 40), (-40, 40), 0.1)
    plate.heights_mm[:] = z_mm
    T = MOUNT.uncorrected(np.array([0.0, 0.0, 2.0]), TOOL_DOWN)
    return HeightMapRenderer(K, 848, 480).render(plate, T).copy(), T


def test_a_pixel_hanging_between_its_neighbours_is_marked_and_a_cliff_a_slope_or_a_hole_not():
    slope = 2.0 / K[0, 0]  # 0.54 mm at 120 mm
    z = np.full((5, 9), 0.120)
    z[:, 5:] += 0.002  # a sharp 2 mm cliff between columns 4 and 5: both sides real
    assert not depth_jumps(z, slope).any()
    z[:, 5] = 0.121  # column 5 now hangs halfway down it (a blur across the drop)
    marked = depth_jumps(z, slope)
    assert marked[:, 5].all() and marked.sum() == 5
    z[2, 5] = 0.0  # a hole: no depth, nothing to mark
    z[2, 4] = 0.0  # and a pixel beside a hole has one neighbour on that row: kept
    assert not depth_jumps(z, slope)[2].any()
    spike = np.full((5, 9), 0.120)
    spike[2, 3] -= 0.001  # one pixel 1 mm off both ways
    assert depth_jumps(spike, slope).sum() == 1
    gentle = 0.120 + 0.0004 * np.arange(9)[None, :].repeat(5, 0)  # 0.4 mm per pixel
    assert not depth_jumps(gentle, slope).any()


def test_points_hanging_off_their_neighbours_weigh_a_twentieth_and_a_cell_only_they_see_keeps_them():
    """A streak of pixels 1 mm off a flat plate, each between two neighbours on the plate, pulls
    the cells it lands in by 2/3 mm when every pixel weighs 1; weighed edge_weight, by under
    0.1 mm. Where every pixel hangs so, the map still has every cell the unweighted one
    has."""
    depth, T = _plate_view()
    streak = depth.copy()
    streak[:, 420] -= 0.001  # one image column, 1 mm nearer the camera
    maps = {}
    for slope in (None, 2.0):
        f = HeightFusion((0.0, 0.0), extent_mm=40.0, edge_slope=slope)
        f.add(streak, None, K, T, 0, roi_mm=(-10, 10, -10, 10, -5, 5))
        maps[slope] = f.layers()[0]
    worst = {k: float(np.nanmax(np.abs(g.height))) for k, g in maps.items()}
    assert worst[None] > 0.5 and worst[2.0] < 0.1  # 0.67 and 0.09 mm: a cell of 2 in 3 such
    checker = depth.copy()
    checker[::2, ::2] -= 0.001  # every pixel 1 mm off its row's and column's neighbours
    checker[1::2, 1::2] -= 0.001
    seen = {}
    for slope in (None, 2.0):
        f = HeightFusion((0.0, 0.0), extent_mm=40.0, edge_slope=slope)
        f.add(checker, None, K, T, 0, roi_mm=(-10, 10, -10, 10, -5, 5))
        seen[slope] = f.layers()[0].count > 0
    assert np.array_equal(seen[None], seen[2.0]) and seen[2.0].sum() > 1000


def test_a_flank_beside_a_drop_seen_from_the_side_through_the_model_camera_reads_true():
    """Three beads on two layers, the camera over the middle one's start (x 7, y 0): it sees
    the last bead's outer flank (x 16.5, y 10-20) from the side, and the model camera's blur
    across the drop beyond that flank's foot hangs points between flank and floor. With them
    at full weight the flank reads 0.37 mm low; weighed edge_weight, within 0.1 mm."""
    from devices.fake_sensor import fake_intrinsics, frame_sensor_for

    camera = load_settings(None, []).camera
    sensor, Kc = frame_sensor_for(camera), fake_intrinsics(camera)
    hm = HeightMap.empty((-60, 80), (-60, 110), 0.1)
    for layer in range(2):
        for k in range(3):
            deposit_bead(hm, np.array([[7.0 * k, 0.0], [7.0 * k, 50.0]]), 0, 50, 2.0 * layer,
                         6.0, 2.0, "parabolic")
    T = MOUNT.uncorrected(np.array([7.0, 0.0, 4.0]), TOOL_DOWN)
    frames = [sensor.frame(hm, T, np.random.default_rng(k)) for k in range(10)]
    err = {}
    for slope in (None, 2.0):
        f = HeightFusion((7.0, 25.0), extent_mm=80.0, edge_slope=slope)
        for d in frames:
            f.add(d, sensor.depth_scale_m, Kc, T, 1, roi_mm=(-10, 24, 0, 50, -5, 15))
        g = f.layers()[1]
        truth = surface_on(g, hm.z_at)[0]
        xs, ys = g.centres()
        j, rows = int(np.argmin(abs(xs - 16.5))), (ys > 10) & (ys < 20)
        err[slope] = float(np.mean(g.height[rows, j] - truth[rows, j]))
    assert err[None] < -0.25 and abs(err[2.0]) < 0.1


def test_a_camera_that_waits_counts_a_tenth_a_frame_and_still_sees_a_bead_laid_under_it():
    """The same view sent again and again (the robot waiting) moves the average a tenth as
    fast as new views would: 20 frames of a view 0.2 mm off. A surface 2 mm higher seen by the
    waiting camera does not start the cell's average again (from afar, a wall's top seen in
    the cell beyond looks just so); the first frame after the camera moves does."""
    moving, T = _plate_view()
    off = moving + 0.0002  # this view reads the plate 0.2 mm low
    moved_by = {}
    for weight in (1.0, 0.1):
        f = HeightFusion((0.0, 0.0), extent_mm=40.0, still_weight=weight)
        for k in range(20):  # views from a moving camera, 1 mm apart
            step = T.copy()
            step[0, 3] += 0.001 * k
            f.add(moving, None, K, step, 0, roi_mm=(-5, 5, -5, 5, -5, 5))
        for _ in range(20):  # then the camera stops, at the last view
            f.add(off, None, K, step, 0, roi_mm=(-5, 5, -5, 5, -5, 5))
        moved_by[weight] = -float(np.nanmedian(f.layers()[0].height))
    assert moved_by[1.0] > 0.1 and moved_by[0.1] < moved_by[1.0] / 5
    bead, _ = _plate_view(2.0)
    f.add(bead, None, K, step, 0, roi_mm=(-5, 5, -5, 5, -5, 5))  # still, 2 mm higher
    assert np.nanmedian(f.layers()[0].height) < 0.1
    step[1, 3] += 0.001  # the camera moves on by a millimetre
    f.add(bead, None, K, step, 0, roi_mm=(-5, 5, -5, 5, -5, 5))
    assert np.nanmedian(f.layers()[0].height) == pytest.approx(2.0, abs=0.02)


def test_the_planned_surface_is_the_beads_on_their_layer_and_nan_on_the_bare_plate():
    traj = plan_job(_job())
    grid = LayerGrid.empty(-10.0, -10.0, 0.5, (150, 80))
    planned = planned_surfaces(traj, grid, [0])[0]
    xs, ys = grid.centres()
    i, j = int(np.argmin(abs(ys - 25.0))), int(np.argmin(abs(xs - 7.0)))
    assert planned[i, j] == pytest.approx(2.0, abs=0.02)
    assert np.isnan(planned[i, int(np.argmin(abs(xs - 3.5)))])  # the gap between beads


def test_a_groove_shows_as_an_underfilled_region_where_it_is():
    traj = plan_job(_job())
    grid = LayerGrid.empty(-10.0, -10.0, 0.5, (150, 80))
    grid.planned = planned_surfaces(traj, grid, [0])[0]
    grid.height = np.where(np.isfinite(grid.planned), grid.planned, 0.0)
    grid.count[:] = 10
    xs, ys = grid.centres()
    X, Y = np.meshgrid(xs, ys)
    groove = (np.abs(X - 5.5) <= 1.0) & (Y > 10.0) & (Y < 30.0)
    grid.height[groove] -= 0.8
    dev = deviation(grid, 0, tolerance_mm=0.3)
    assert isinstance(dev, LayerDeviation)
    under = [r for r in dev.regions if r.kind == "under"]
    assert len(under) == 1 and not [r for r in dev.regions if r.kind == "over"]
    assert under[0].x_mm == pytest.approx(5.5, abs=0.5) and under[0].y_mm == pytest.approx(20, abs=1)
    assert under[0].extreme_mm == pytest.approx(-0.8, abs=1e-6)
    assert dev.out_of_tolerance_mm2 == pytest.approx(under[0].area_mm2)


def test_no_plan_or_no_coverage_is_said_not_an_empty_result():
    grid = LayerGrid.empty(0.0, 0.0, 0.5, (10, 10))
    assert "no planned surface" in deviation(grid, 3, 0.3)
    grid.planned = np.ones((10, 10))
    assert "no frame saw" in deviation(grid, 3, 0.3)


def test_the_layer_file_round_trips_with_the_keys_the_issue_names(tmp_path):
    g = LayerGrid(1.5, -2.0, 0.5, np.arange(12.0).reshape(3, 4), np.ones((3, 4), np.int64),
                  np.full((3, 4), 2.0))
    path = g.save(tmp_path / "layer-0.npz")
    with np.load(path) as f:
        assert set(f.files) == {"height", "count", "planned", "x0_mm", "y0_mm", "cell_mm"}
    back = LayerGrid.load(path)
    assert (back.x0_mm, back.y0_mm, back.cell_mm) == (1.5, -2.0, 0.5)
    assert np.array_equal(back.height, g.height) and np.array_equal(back.planned, g.planned)


def test_the_store_keeps_each_layers_map(tmp_path):
    store = RunStore(tmp_path / "runs.sqlite", cell="t", settings={})
    g = LayerGrid(0.0, 0.0, 0.5, np.full((4, 5), 1.25), np.full((4, 5), 3, np.int64))
    store.add_layer_map(2, g)
    run = store.run_id
    store.finish()
    (blob,) = layer_map_blobs(tmp_path / "runs.sqlite", run).values()
    assert np.array_equal(LayerGrid.from_bytes(blob).height, g.height)


@pytest.mark.parametrize("through", ["shared ring", "pipe"])
def test_the_worker_process_fuses_what_the_loop_would(tmp_path, monkeypatch, through):
    if through == "pipe":  # a crop bigger than a slot of the shared ring is pickled instead
        monkeypatch.setattr(worker_module, "SLOT_BYTES", 16)
    hm = _scene(1)
    here = HeightFusion((0.0, 25.0), extent_mm=80.0)
    worker = FusionWorker(extent_mm=80.0)
    worker.start_grid((0.0, 25.0))
    try:
        for depth, T in _frames(hm, xs=(0.0,), step=10.0):
            here.add(depth, None, K, T, 0, roi_mm=ROI)
            while not worker.add(depth, None, K, T, 0, roi_mm=ROI):
                pass  # wait until it takes the frame: every frame, for the comparison
        maps = worker.layers()
    finally:
        worker.close()
    a, b = here.layers()[0], maps[0]
    assert a.shape == b.shape and np.array_equal(a.count, b.count)
    assert np.allclose(a.height, b.height, equal_nan=True)


def test_the_truth_is_what_was_painted_on_the_maps_grid():
    traj = plan_job(_job())
    laid = {}
    for k in range(3):
        rec = BeadRecord()
        rec.painted = np.array([[0.0, 50.0, 6.0, 2.0]])
        laid[k] = rec
    grid = LayerGrid.empty(-10.0, -10.0, 0.5, (150, 80))
    truth = truth_layers(traj, laid, {0: grid})[0]
    assert truth.shape == grid.shape
    plan = planned_surfaces(traj, grid, [0])[0]
    inside = np.isfinite(plan) & (truth.count >= 25)
    assert np.allclose(truth.height[inside], plan[inside], atol=0.05)
    grid.height, grid.count = truth.height + 0.1, np.ones(grid.shape, np.int64)
    row = map_vs_truth({0: grid}, {0: truth})[0]
    assert row["rms_mm"] == pytest.approx(0.1) and row["covered"] == 1.0


def test_a_cell_holding_a_wall_is_scored_apart_from_the_whole_ones():
    # one cell's true surface rises 2 mm within it (a bead's end cap on the layer below): its
    # mean is no height the map can hold; it is scored with the part cells, not the whole
    truth = LayerGrid.empty(0.0, 0.0, 0.5, (4, 4))
    truth.height[:], truth.count[:], truth.span = 1.0, 25, np.zeros((4, 4))
    truth.span[1, 1] = 2.0
    mapped = LayerGrid(0.0, 0.0, 0.5, truth.height + 0.1, np.ones((4, 4), np.int64))
    mapped.height[1, 1] += 1.9
    row = map_vs_truth({0: mapped}, {0: truth})[0]
    assert row["rms_mm"] == pytest.approx(0.1) and row["edge_rms_mm"] == pytest.approx(2.0)
    assert row["edge_share"] == pytest.approx(1 / 16)
    assert LayerGrid.from_bytes(truth.to_bytes()).span[1, 1] == 2.0  # truth/layer-N.npz keeps it


def test_cellctl_asbuilt_writes_the_files_or_says_why_not(tmp_path, capsys):
    db = tmp_path / "runs.sqlite"
    store = RunStore(db, cell="t", settings={})
    empty_run = store.run_id
    store.finish()
    assert main(["asbuilt", str(empty_run), "--db", str(db), "--out", str(tmp_path / "o")]) == 1
    assert "no as-built maps" in capsys.readouterr().err
    store = RunStore(db, cell="t", settings={})
    traj = plan_job(_job())
    g = LayerGrid.empty(-10.0, -10.0, 0.5, (150, 80))
    g.planned = planned_surfaces(traj, g, [0])[0]
    g.height = np.where(np.isfinite(g.planned), g.planned + 0.05, 0.0)
    g.count[:] = 5
    store.add_layer_map(0, g)
    run = store.run_id
    store.finish()
    out = tmp_path / "out"
    assert main(["asbuilt", str(run), "--db", str(db), "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "layer 0:" in text and "RMS 0.050 mm" in text
    for name in ("layer-0.npz", "layer-0-height.png", "layer-0-deviation.png",
                 "deviation.json", "part.ply"):
        assert (out / name).stat().st_size > 0
    assert main(["asbuilt", str(run), "--db", str(db), "--out", str(out), "--layer", "4"]) == 1
    assert "no map of layer 4" in capsys.readouterr().err


def test_the_report_links_the_maps_and_export_gives_the_deviation_per_layer(tmp_path, capsys):
    import json

    from cellctl.report import write_report

    db = tmp_path / "runs.sqlite"
    store = RunStore(db, cell="t", settings={})
    bare = store.run_id
    store.finish()
    store = RunStore(db, cell="t", settings={})
    g = LayerGrid.empty(-10.0, -10.0, 0.5, (150, 80))
    g.planned = planned_surfaces(plan_job(_job()), g, [0])[0]
    g.height = np.where(np.isfinite(g.planned), g.planned - 0.4, 0.0)  # 0.4 mm under
    g.count[:] = 5
    store.add_layer_map(0, g)
    run = store.run_id
    store.finish()
    index = write_report(db, run, tmp_path / "report")
    html = index.read_text(encoding="utf-8")
    assert "asbuilt/layer-0-deviation.png" in html and "asbuilt/layer-0-height.png" in html
    assert (tmp_path / "report" / "asbuilt" / "layer-0-deviation.png").exists()
    capsys.readouterr()
    assert main(["export", str(run), "--asbuilt", "--set", f"store.path={db}"]) == 0
    (row,) = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert row["layer"] == 0 and row["rms_mm"] == pytest.approx(0.4)
    assert row["regions"] and row["regions"][0]["kind"] == "under"
    assert main(["export", str(bare), "--asbuilt", "--set", f"store.path={db}"]) == 1
    assert "no as-built maps" in capsys.readouterr().err


def test_the_worker_says_when_it_has_started_and_not_after_it_stopped():
    worker = FusionWorker(extent_mm=80.0)
    try:
        assert worker.wait_ready(60.0)  # its imports done: the daemon waits for this
    finally:
        worker.close()
    assert not worker.wait_ready(0.0)
