"""A simulated run's truth in the run database: what the process laid, every 0.5 mm of each
bead from s = 0 to its end, on the bead's own layer. The records are made by hand (no
real-time cell): the process's own ProcessSim lays two beads on two layers."""

from __future__ import annotations

import numpy as np
import pytest

from cellctl.link.jobs import Bead
from cellctl.physics.process import BeadRecord, ProcessSim
from cellctl.sim.laid import STEP_MM, laid_samples, store_laid
from cellctl.store import RunStore, laid_rows


def job_bead(bead_id: int, layer: int) -> Bead:
    return Bead(bead_id, layer, np.array([[0.0, 0.0, 2.0], [0.0, 50.0, 2.0]]), 25.0, 6.0, 2.0,
                2.0)


def lay(sim: ProcessSim, bead_id: int, length_mm: float, speed: float = 25.0) -> None:
    """The tool along a bead at `speed`, the valve at a constant setpoint, 1 ms steps."""
    t0 = max((r.t[-1] for r in sim.beads.values()), default=0.0) + 1.0
    for k in range(int(length_mm / speed / 1e-3) + 1):
        t = t0 + 1e-3 * k
        sim.step(t, 1e-3, 2.0, speed, bead_id, min(speed * 1e-3 * k, length_mm))


@pytest.fixture
def laid() -> dict[int, BeadRecord]:
    sim = ProcessSim(gain=100.0, lag_s=0.05, dead_time_s=0.02, aspect=3.0)
    lay(sim, 10, 50.0)
    lay(sim, 20, 12.3)  # a bead cut short, its end off the 0.5 mm grid
    return sim.beads


def test_rows_every_half_mm_from_the_start_to_the_end_on_each_layer(tmp_path, laid) -> None:
    db = tmp_path / "runs.sqlite"
    store = RunStore(db, cell="sim", settings={}, note="cellctl simulate nominal")
    store.finish()  # the daemon has closed its store by the time the process reports
    beads = [job_bead(10, 0), job_bead(20, 1), job_bead(30, 1)]  # 30: never laid
    assert store_laid(db, store.run_id, beads, laid) == 101 + 26
    rows = laid_rows(db, store.run_id)
    assert {r["run_id"] for r in rows} == {store.run_id}
    by_bead = {b: [r for r in rows if r["bead_id"] == b] for b in (10, 20, 30)}
    assert by_bead[30] == []
    assert {r["layer"] for r in by_bead[10]} == {0} and {r["layer"] for r in by_bead[20]} == {1}
    s10 = [r["s_mm"] for r in by_bead[10]]
    assert s10 == pytest.approx(np.arange(0.0, 50.0 + 1e-9, STEP_MM))
    s20 = [r["s_mm"] for r in by_bead[20]]  # 0 .. 12.0 every 0.5 mm, then the end itself
    assert s20 == pytest.approx([*np.arange(0.0, 12.01, 0.5), 12.3])
    assert s20[-1] == pytest.approx(laid[20].s[-1])
    # the values are the process's own, at those arc lengths
    for bead_id, got in ((10, by_bead[10]), (20, by_bead[20])):
        rec = laid[bead_id]
        s = np.array([r["s_mm"] for r in got])
        assert [r["width_mm"] for r in got] == pytest.approx(rec.width_at(s))
        assert [r["height_mm"] for r in got] == pytest.approx(rec.height_at(s))
        assert [r["area_mm2"] for r in got] == pytest.approx(np.interp(s, rec.s, rec.area))
    # a steady bead: after the valve's lag and dead time, the section the gain gives
    mid = [r for r in by_bead[10] if 20.0 <= r["s_mm"] <= 40.0]
    assert all(r["area_mm2"] == pytest.approx(100.0 * 2.0 / 25.0) for r in mid)
    assert all(r["width_mm"] / r["height_mm"] == pytest.approx(3.0) for r in mid)


def test_a_bead_not_in_the_job_or_a_bad_step_is_refused(laid) -> None:
    with pytest.raises(ValueError, match=r"laid beads \[20\] are not in the job"):
        laid_samples([job_bead(10, 0)], laid)
    with pytest.raises(ValueError, match="step_mm 0"):
        laid_samples([job_bead(10, 0), job_bead(20, 1)], laid, step_mm=0)


def test_a_bead_with_nothing_laid_has_no_rows() -> None:
    assert laid_samples([job_bead(10, 0)], {10: BeadRecord()}) == []


def test_the_laid_width_is_what_the_painted_pieces_cover_a_start_blobs_cap_included() -> None:
    """CI's end slices: a 6.9 mm reading at s = 2.5 mm where the process's section was 6.0
    mm. The scene paints a bead in pieces, each a capsule with rounded caps, so the blob at a
    bead's start (8.5 mm: the flow came up while the tool waited) reaches over its first mm
    with its cap. `footprint` gives what the painted surface covers: here checked against
    the very raster deposit_bead paints."""
    from cellctl.physics.heightmap import HeightMap, deposit_bead
    from cellctl.physics.process import footprint

    pieces = np.array([[0.0, 0.2, 8.5, 2.4], [0.2, 0.5, 6.6, 2.1]]
                      + [[s, s + 0.3, 6.0, 2.0] for s in np.arange(0.5, 20.0, 0.3)])
    hm = HeightMap.empty((-10.0, 10.0), (-10.0, 25.0), 0.05)
    path = np.array([[0.0, 0.0], [0.0, 30.0]])
    for s0, s1, w, h in pieces:
        deposit_bead(hm, path, s0, s1, 0.0, w, h, "parabolic")
    x = hm.origin_mm[0] + hm.resolution_mm * np.arange(hm.shape[1])
    for s in (0.0, 1.0, 2.5, 3.5, 5.0, 10.0):
        row = hm.heights_mm[int(round((s - hm.origin_mm[1]) / hm.resolution_mm))]
        covered = x[row > 1e-6]
        width, crest = footprint(pieces, np.array([s]))
        assert width[0] == pytest.approx(covered[-1] - covered[0], abs=0.15), s
        assert crest[0] == pytest.approx(row.max(), abs=0.02), s
    width, _ = footprint(pieces, np.array([2.5, 10.0]))
    assert width[0] > 6.5 and width[1] == pytest.approx(6.0)  # the cap, then the section


def test_the_table_takes_the_painted_footprint_and_the_processs_area(laid) -> None:
    rec = laid[10]
    n = len(rec.s)
    rec.painted = np.array([[0.0, 0.3, 8.0, 2.5]] + [
        [s, s + 0.3, 6.0, 2.0] for s in np.arange(0.3, rec.s[n - 1], 0.3)])
    rows = {r["s_mm"]: r for r in laid_samples([job_bead(10, 0)], {10: rec})}
    assert rows[2.0]["width_mm"] > 6.5  # the blob's cap reaches here
    assert rows[10.0]["width_mm"] == pytest.approx(6.0)
    assert rows[10.0]["area_mm2"] == pytest.approx(float(np.interp(10.0, rec.s, rec.area)))
