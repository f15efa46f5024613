"""Arc-length marks along the path the nozzle really took (cellctl.capture.track)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from cellctl.capture.track import BeadInfo, BeadTrack

INFO = BeadInfo(bead_id=7, layer=1, target_width_mm=6.0, target_height_mm=2.0)


def feed(track: BeadTrack, t: np.ndarray, pos: np.ndarray) -> list:
    marks = []
    for ti, pi in zip(t, pos, strict=True):
        track.add_pose(float(ti), pi)
        marks += track.new_marks()
    return marks


def line(speed: float, seconds: float, rate: float = 250.0, t0: float = 100.0):
    t = t0 + np.arange(int(seconds * rate) + 1) / rate
    pos = np.column_stack([np.zeros_like(t), speed * (t - t0), np.full_like(t, 2.0)])
    return t, pos


def test_marks_every_spacing_on_a_straight_line_at_their_true_place_and_time() -> None:
    track = BeadTrack(INFO, 100.0, 2.5)
    t, pos = line(speed=20.0, seconds=1.0)  # 20 mm
    marks = feed(track, t, pos)
    track.end(t[-1])
    marks += track.new_marks()
    assert [m.index for m in marks] == list(range(9))  # 0, 2.5, ... 20
    for m in marks:
        assert m.s_mm == pytest.approx(2.5 * m.index)
        np.testing.assert_allclose(m.position_mm, [0.0, m.s_mm, 2.0], atol=1e-9)
        assert m.robot_t == pytest.approx(100.0 + m.s_mm / 20.0)
        np.testing.assert_allclose(m.direction, [0, 1, 0], atol=1e-9)
        assert (m.bead_id, m.layer) == (7, 1)
    assert track.marks_total() == 9


def test_a_mark_is_final_only_once_the_nozzle_is_past_it() -> None:
    track = BeadTrack(INFO, 100.0, 2.5, tangent_mm=1.0, corner_reach_mm=1.0)
    t, pos = line(speed=10.0, seconds=0.3)  # 3 mm: mark 2.5 needs the nozzle at 3.5
    assert [m.index for m in feed(track, t, pos)] == [0]
    t2, pos2 = line(speed=10.0, seconds=0.36)
    assert [m.index for m in feed(track, t2[t2 > t[-1]], pos2[t2 > t[-1]])] == [1]
    assert track.new_marks() == []  # each mark once


def test_standing_still_with_noise_adds_no_length_and_no_marks() -> None:
    rng = np.random.default_rng(1)
    track = BeadTrack(INFO, 0.0, 2.5)
    t = np.arange(2500) / 250.0  # 10 s at rest
    pos = np.array([5.0, 5.0, 2.0]) + rng.normal(0, 0.003, (len(t), 3))
    marks = feed(track, t, pos)
    assert [m.index for m in marks] == []  # mark 0 waits for the nozzle to move 1 mm
    assert track.length_mm < 0.1
    track.end(t[-1])
    assert [m.index for m in track.new_marks()] == [0]


def test_a_stop_in_the_middle_does_not_duplicate_marks() -> None:
    track = BeadTrack(INFO, 0.0, 2.5)
    t1, p1 = line(10.0, 0.5, t0=0.0)  # 5 mm
    t_stop = t1[-1] + np.arange(1, 500) / 250.0  # 2 s still
    p_stop = np.repeat(p1[-1:], len(t_stop), axis=0)
    t3 = t_stop[-1] + np.arange(1, 126) / 250.0  # 5 mm more
    p3 = p1[-1] + np.column_stack([np.zeros_like(t3), 10.0 * (t3 - t_stop[-1]), np.zeros_like(t3)])
    marks = feed(track, np.concatenate([t1, t_stop, t3]), np.vstack([p1, p_stop, p3]))
    track.end(t3[-1])
    marks += track.new_marks()
    assert [m.s_mm for m in marks] == pytest.approx([0.0, 2.5, 5.0, 7.5, 10.0])
    assert 0.49 <= marks[2].robot_t <= t_stop[-1] + 0.01  # the mark the tool stood on
    assert marks[3].robot_t == pytest.approx(t_stop[-1] + 0.25, abs=0.01)


def test_direction_follows_a_curve() -> None:
    radius, speed = 20.0, 25.0
    t = np.arange(0, (math.pi * radius / speed) * 250) / 250.0
    a = speed * t / radius
    pos = np.column_stack([radius * np.sin(a), radius * (1 - np.cos(a)), np.zeros_like(t)])
    track = BeadTrack(INFO, 0.0, 2.5)
    marks = feed(track, t, pos)
    assert len(marks) >= 20
    for m in marks[1:]:
        angle = m.s_mm / radius
        np.testing.assert_allclose(m.position_mm[:2], [radius * math.sin(angle),
                                                       radius * (1 - math.cos(angle))], atol=2e-3)
        np.testing.assert_allclose(m.direction[:2], [math.cos(angle), math.sin(angle)], atol=2e-3)


def test_poses_outside_the_bead_are_ignored() -> None:
    track = BeadTrack(INFO, 1.0, 2.5)
    track.add_pose(0.5, np.array([0.0, -50.0, 0.0]))  # before BEAD_START
    t, pos = line(10.0, 1.0, t0=1.0)
    feed(track, t, pos)
    track.end(t[-1])
    track.add_pose(t[-1] + 0.1, np.array([0.0, 500.0, 0.0]))  # after BEAD_END: travel
    assert track.length_mm == pytest.approx(10.0)
    assert track.s_at(0.9) is None and track.s_at(1.5) == pytest.approx(5.0)
    assert track.s_at(t[-1] + 5) == pytest.approx(10.0)


def test_the_last_mark_of_a_bead_whose_samples_cut_a_corner_is_kept() -> None:
    """True length 10.0 (a corner at 5 mm); samples straddling the corner cut 0.03 mm."""
    pts = [np.array([0.0, y, 0.0]) for y in np.arange(0.0, 4.95, 0.1)]
    pts += [np.array([0.05, 5.0, 0.0])]  # the corner's sample, cut
    pts += [np.array([x, 5.0, 0.0]) for x in np.arange(0.15, 5.0001, 0.1)]
    track = BeadTrack(INFO, 0.0, 2.5)
    marks = feed(track, np.arange(len(pts)) * 0.004, np.array(pts))
    track.end((len(pts) - 1) * 0.004)
    marks += track.new_marks()
    assert track.length_mm < 10.0
    assert [m.s_mm for m in marks] == [0.0, 2.5, 5.0, 7.5, 10.0]


def test_marks_near_a_corner_say_how_much_the_path_turns_there() -> None:
    pts = [np.array([0.0, y, 0.0]) for y in np.arange(0.0, 20.0, 0.1)]
    pts += [np.array([x, 20.0, 0.0]) for x in np.arange(0.0, 20.01, 0.1)]
    track = BeadTrack(INFO, 0.0, 2.5)  # reach: (6 + 2.5) / 2 = 4.25 mm
    marks = feed(track, np.arange(len(pts)) * 0.004, np.array(pts))
    track.end((len(pts) - 1) * 0.004)
    marks += track.new_marks()
    turn = {m.s_mm: m.turn_deg for m in marks}
    assert turn[20.0] == pytest.approx(90.0, abs=2.0)
    assert turn[17.5] > 20.0 and turn[22.5] > 20.0  # within reach of the corner
    assert turn[15.0] == pytest.approx(0.0, abs=1e-6) and turn[25.0] == pytest.approx(0.0, abs=1e-6)
    assert turn[0.0] == 0.0 and turn[40.0] == 0.0  # the ends


def test_a_pose_stall_across_the_end_still_counts_the_last_marks() -> None:
    """The robot's pose ticks stalled for the last 80 ms of the bead (a busy controller or
    PC): its last pose before the end lies 2 mm short, the next is stamped past the end. At
    its last speed the nozzle went on 2 mm, so the marks to 50 mm are made (they were lost:
    neither a slice nor a gap), placed at the path's end for the scheduler to count."""
    track = BeadTrack(INFO, 100.0, 2.5)
    t, pos = line(speed=25.0, seconds=1.92)  # to 48 mm; the end is at 2.0 s, 50 mm
    marks = feed(track, t, pos)
    track.end(102.0)
    marks += track.new_marks()
    assert [m.index for m in marks] == list(range(20))  # to 47.5: the path stops at 48
    assert track.reckon_end() == pytest.approx(2.0)
    marks += track.new_marks()
    assert [m.index for m in marks] == list(range(21)) and track.marks_total() == 21
    np.testing.assert_allclose(marks[-1].position_mm, [0.0, 48.0, 2.0], atol=1e-6)
    # the same path ended on time adds nothing: a bead 48 mm long has marks to 47.5
    short = BeadTrack(INFO, 100.0, 2.5)
    marks = feed(short, t, pos)
    short.end(float(t[-1]) + 0.004)
    assert short.reckon_end() == 0.0
    marks += short.new_marks()
    assert [m.index for m in marks] == list(range(20)) and short.marks_total() == 20


def accelerating(t0: float, seconds: float, accel: float = 1000.0, speed: float = 40.0,
                 rate: float = 250.0):
    """From rest at y = 0 at t0: up to `speed` at `accel`, then on (what the fake IRC5 plans)."""
    t = t0 + np.arange(int(seconds * rate) + 1) / rate
    u = t - t0
    ramp = speed / accel
    y = np.where(u < ramp, 0.5 * accel * u**2, 0.5 * speed * ramp + speed * (u - ramp))
    return t, np.column_stack([np.zeros_like(t), y, np.full_like(t, 2.0)])


def test_a_pose_stall_across_the_start_neither_shortens_the_bead_nor_moves_its_marks() -> None:
    """CI (stop 19): the pose ticks stalled for the first 60 ms of a 40 mm bead, the tool
    already 1.6 mm along at the next one; the path started there, so the bead was 38.4 mm and
    its last mark was neither a slice nor a gap. BEAD_START now says where the tool stood
    (protocol 2): the path starts there, the marks sit where the bead does."""
    t, pos = accelerating(100.0, 1.02)  # 40 mm by t = 101.02 s
    stalled = t >= 100.06
    track = BeadTrack(INFO, 100.0, 2.5, start_position_mm=np.array([0.0, 0.0, 2.0]))
    marks = feed(track, t[stalled], pos[stalled])
    track.end(float(t[-1]))
    marks += track.new_marks()
    assert [m.index for m in marks] == list(range(17)) and track.marks_total() == 17
    for m in marks:
        np.testing.assert_allclose(m.position_mm, [0.0, m.s_mm, 2.0], atol=1e-6)
    # without the event's position the same poses lose the last mark: what CI saw
    blind = BeadTrack(INFO, 100.0, 2.5)
    feed(blind, t[stalled], pos[stalled])
    blind.end(float(t[-1]))
    assert blind.marks_total() == 16


def test_a_pose_stall_across_the_end_with_the_end_position_keeps_every_mark_in_place() -> None:
    """BEAD_END says where the tool stood: the path runs on from the last pose to it, so the
    marks past the stall are made at their place (no reckoning from the last speed, no gap),
    and poses the reader took past the end are not the bead's."""
    t, pos = line(speed=25.0, seconds=2.4)  # the tool goes on past 50 mm (a lift, a travel)
    before = t <= 101.92  # the last pose before the stall: 48 mm
    after = t >= 102.1
    track = BeadTrack(INFO, 100.0, 2.5, start_position_mm=pos[0])
    marks = feed(track, t[before], pos[before])
    early = feed(track, t[after], pos[after])  # stamped past the end, taken before BEAD_END
    track.end(102.0, np.array([0.0, 50.0, 2.0]))
    assert [m.index for m in early] == list(range(18, 23))  # to 55 mm: 52.5 and 55 are not
    # the bead's (the scheduler drops them, _withdraw_past_end)
    marks += [m for m in early if m.index < track.marks_total()] + track.new_marks()
    assert track.length_mm == pytest.approx(50.0) and track.reckon_end() == 0.0
    assert [m.index for m in marks] == list(range(21)) and track.marks_total() == 21
    np.testing.assert_allclose(marks[-1].position_mm, [0.0, 50.0, 2.0], atol=1e-6)
    assert marks[-1].robot_t == pytest.approx(102.0)


def corner(speed: float = 40.0, leg_mm: float = 30.0, rate: float = 250.0, t0: float = 100.0):
    """Along y for `leg_mm`, a 90-degree turn, along x for `leg_mm`, at a constant speed."""
    t = t0 + np.arange(int(2 * leg_mm / speed * rate) + 1) / rate
    u = speed * (t - t0)
    pos = np.column_stack([np.clip(u - leg_mm, 0.0, None), np.minimum(u, leg_mm),
                           np.full_like(t, 2.0)])
    return t, pos


def test_a_pose_hole_across_a_corner_keeps_the_bead_whole_and_leaves_its_inside_unplaced() -> None:
    """CI under stress-ng: the pose ticks stalled for a stretch that spanned a corner. The
    chord across it cut the corner, the bead came out short and its last two marks were never
    made, neither a slice nor a gap. Across the hole the track now reckons the nozzle's travel
    from its speed either side: the bead keeps its length and its marks, the marks inside the
    hole say they have no known place, and those after it sit where the bead does."""
    t, pos = corner()  # 60 mm at 40 mm/s
    hole = (t > 100.6) & (t < 100.9)  # 12 mm of path, 6 mm either side of the corner
    track = BeadTrack(INFO, 100.0, 2.5, start_position_mm=pos[0])
    marks = feed(track, t[~hole], pos[~hole])
    track.end(float(t[-1]), pos[-1])
    marks += track.new_marks()
    assert track.length_mm == pytest.approx(60.0, abs=0.15)  # the chord alone: 56.5 mm
    assert [m.index for m in marks] == list(range(25)) and track.marks_total() == 25
    inside = [m.s_mm for m in marks if m.in_pose_hole]
    assert inside == [25.0, 27.5, 30.0, 32.5, 35.0]  # 24.0 < s < 36.0
    for m in marks:  # the rest lie on the path at their arc length
        if not m.in_pose_hole:
            truth = [0.0, m.s_mm, 2.0] if m.s_mm <= 30.0 else [m.s_mm - 30.0, 30.0, 2.0]
            np.testing.assert_allclose(m.position_mm, truth, atol=0.15)


def test_a_pose_hole_on_a_straight_is_its_chord_and_a_stop_inside_one_invents_no_length() -> None:
    t, pos = line(speed=25.0, seconds=2.0)  # 50 mm
    hole = (t > 100.8) & (t < 101.2)
    track = BeadTrack(INFO, 100.0, 2.5, start_position_mm=pos[0])
    marks = feed(track, t[~hole], pos[~hole])
    track.end(float(t[-1]), pos[-1])
    marks += track.new_marks()
    assert track.length_mm == pytest.approx(50.0, abs=1e-6)
    assert len(marks) == 21 and not any(m.in_pose_hole for m in marks)  # all measurable
    # the robot stood for 1 s (a hold) and the poses stalled from its stop to past its
    # restart: across the 1.6 mm stretch at most its 41 % is added, never 25 mm/s x 1 s
    t2 = np.concatenate([t[t <= 101.0], t[t > 101.0] + 1.0])
    stop = (t2 > 100.99) & (t2 < 102.05)
    track = BeadTrack(INFO, 100.0, 2.5, start_position_mm=pos[0])
    feed(track, t2[~stop], pos[~stop])
    track.end(float(t2[-1]), pos[-1])
    assert 50.0 <= track.length_mm < 50.7 and track.marks_total() == 21


def test_across_a_pose_hole_at_a_blended_corner_the_length_is_within_half_a_millimetre() -> None:
    """What the reckoning costs: the fake IRC5's 90-degree corner blended off 0.4 mm (the
    recording test's bead, 59.56 mm), its speed dipping to 32 of 40 mm/s there; holes of
    0.05-0.45 s anywhere over the corner. The chord alone lost up to 3.6 mm (whole marks);
    the slower speed either side times the hole overshoots by the corner's slow-down."""
    from cellctl.link.jobs import Job
    from cellctl.link.motion import plan_job

    traj = plan_job(Job.model_validate({
        "name": "short", "speed_mm_s": 40, "acceleration_mm_s2": 1000, "width_mm": 6.0,
        "layers": [{"height_mm": 2.0, "beads": [{"id": 1, "points": [[0, 0], [40, 0],
                                                                     [40, 20]]}]}]}))
    times, s = traj.bead_samples(0)
    t0, t1 = float(times[0]), float(times[-1])
    t = np.arange(t0, t1, 0.004)
    pos = np.array([traj.position_at(ti) for ti in t])
    corner = float(np.interp(40.0, s, times))
    errors, chord_errors = [], []
    for hole_s in (0.05, 0.1, 0.2, 0.3, 0.45):
        for before in np.linspace(0.1, 0.9, 5) * hole_s:
            keep = (t < corner - before) | (t > corner - before + hole_s)
            track = BeadTrack(INFO, t0, 2.5, start_position_mm=pos[0])
            feed(track, t[keep], pos[keep])
            track.end(t1, traj.position_at(t1))
            errors.append(track.length_mm - float(s[-1]))
            chord = float(np.sum(np.linalg.norm(np.diff(pos[keep][:, :2], axis=0), axis=1)))
            chord_errors.append(chord - float(s[-1]))
    assert -0.3 < min(errors) and max(errors) < 0.5, (min(errors), max(errors))
    assert min(chord_errors) < -3.0  # what the chord alone gave


def test_a_bead_end_placed_where_the_last_pose_stood_is_a_zero_length_step_not_a_crash() -> None:
    # the tool stood at the end: BEAD_END's position is the last pose's, so the placed vertex
    # adds a segment of no length (a scenario run divided by it at the bead's last mark)
    track = BeadTrack(INFO, 100.0, 2.5)
    t, pos = line(speed=20.0, seconds=0.5)  # 10 mm
    marks = feed(track, t, pos)
    track.end(float(t[-1]) + 0.1, position_mm=pos[-1].copy())
    marks += track.new_marks()
    assert [m.index for m in marks] == list(range(5))  # 0, 2.5, ... 10
    np.testing.assert_allclose(marks[-1].position_mm, [0.0, 10.0, 2.0], atol=1e-9)
    assert track.point_at(10.0)[0][1] == pytest.approx(10.0)
