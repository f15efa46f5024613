"""Recording the live capture path and replaying it (cellctl record / cellctl replay): the
simulated cell over real TCP and a real camera thread, then the same results again offline."""

from __future__ import annotations

import asyncio
import json
from pathlib import Path

import pytest

from cellctl.capture.recording import RecordingError, open_recording
from cellctl.cli import main
from cellctl.commands.record import record
from cellctl.config import load_settings

JOB = """
name: short
speed_mm_s: 40
acceleration_mm_s2: 1000
width_mm: 6.0
travel_lift_mm: 8.0
layers:
  - height_mm: 2.0
    beads:
      - id: 1
        points: [[0, 0], [40, 0], [40, 20]]
      - id: 2
        points: [[0, 30], [40, 30]]
"""


BEAD_WIDTH_MM = 6.0
LENGTH_MM = {1: 59.56, 2: 40.0}  # bead 1's corner blended off 0.44 mm


@pytest.fixture(scope="module")
def recorded(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:
    """One live run of the simulated cell (~4 s of job at twice real time), recorded."""
    base = tmp_path_factory.mktemp("rec")
    job = base / "job.yaml"
    job.write_text(JOB)
    settings = load_settings(None, ["robot.listen_port=0", "camera.fps=60",
                                    "logging.level=warning",
                                    f"store.path={base / 'cell.sqlite'}"])
    summary = asyncio.run(record(settings, base / "run", str(job), None, False, 2.0))
    return base / "run", summary


def test_the_live_run_measures_every_mark_and_records_what_it_was_fed(recorded) -> None:
    out, summary = recorded
    live = open_recording(out).live_measurements()
    slices = [r for r in live if r["type"] == "slice"]
    gaps = [r for r in live if r["type"] == "gap"]
    # bead 1: 60 mm (a corner blended off 0.4 mm) -> marks 0..57.5; bead 2: 40 mm -> 0..40
    expected = {1: 24, 2: 17}
    for bead, marks in expected.items():
        got = sorted(r["index"] for r in slices if r["bead_id"] == bead)
        missed = sum(g["marks"] for g in gaps if g["bead_id"] == bead)
        counted = len(got) + missed
        if any(g["bead_id"] == bead and g["reason"] == "pose_gap" for g in gaps):
            # the pose stream stalled across the corner: the path inside the hole is reckoned,
            # not seen, within -0.3..+0.5 mm of it at this corner (test_capture_track), and
            # bead 1 is 59.56 mm, 0.44 mm short of its 25th mark at 60: it may count that
            # mark too (a mark of no known place, recorded), never one fewer
            assert counted in (marks, marks + 1), (bead, counted, gaps)
        else:
            assert counted == marks, (bead, sorted(set(range(marks)) - set(got)), gaps)
        assert len(got) == len(set(got))
    # How many marks go unmeasured depends on how busy the machine is (a host that stalls the
    # fake robot 0.12 s makes the link re-learn its clock and forget the poses before: a CI
    # run lost 4 of 41 that way). What does not depend on it: every unmeasured mark is
    # accounted above, for a cause a stall explains (no frame in the window, no pose for a
    # frame, a pose hole, the bead closed before its last frames were read), never because
    # the slice box missed the image
    for g in gaps:
        assert g["reason"] in {"no_frame", "no_pose", "pose_gap", "bead_end"}, g
        if g["reason"] == "bead_end":  # only marks the camera had not yet passed
            assert g["s_from_mm"] >= LENGTH_MM[g["bead_id"]] - 25.0, g
    assert slices, gaps  # the replay tests below need something to reprocess
    ok = [r for r in slices if r["ok"]]
    # a slice fails only for a cause: within a bead width of an end, where the caps and the
    # blobs are (capture/bead_ends.py), and it says so
    for r in slices:
        if not r["ok"]:
            s = 2.5 * r["index"]
            assert r["reason"].startswith(("bead start:", "bead end:")), r
            assert s <= BEAD_WIDTH_MM or s >= LENGTH_MM[r["bead_id"]] - BEAD_WIDTH_MM, r
    # the slices at the corner are flagged as turning (as before this session: at most 4; a
    # stricter "only within a bead width of the corner" failed under stress-ng, where a pose
    # hole smears the reckoned corner 10 mm along the path)
    straight = [r for r in ok if r["turn_deg"] < 10.0]
    assert len(straight) >= len(ok) - 4
    for r in straight:  # the fake camera's bead through the real profiler
        s = 2.5 * r["index"]
        if BEAD_WIDTH_MM <= s <= LENGTH_MM[r["bead_id"]] - BEAD_WIDTH_MM:
            assert abs(r["width_mm"] - 6.0) < 0.4 and abs(r["height_mm"] - 2.0) < 0.3, r
        else:
            # within a bead width of an end the laid bead is not the target: the start's
            # overshoot lays 6.3-6.6 mm 2-4 mm in (docs/control.md; stress-ci's fifth run read
            # 6.42 at s = 2.5). What this guards against is the end cap read as the bead
            # (+1.86 mm mean, +16 at worst, issue 14): never more than a millimetre wide
            assert -0.4 < r["width_mm"] - 6.0 < 1.0 and abs(r["height_mm"] - 2.0) < 0.5, r
        assert 8.0 <= r["behind_mm"] <= 25.0
    assert summary["recorded_frames"] == len({r["frame"] for r in slices})
    from cellctl.store import slice_rows  # the same slices, committed to the run database

    stored = list(slice_rows(summary["run_db"], summary["run_id"]))
    assert [(r["bead_id"], r["idx"]) for r in stored] == sorted(
        (r["bead_id"], r["index"]) for r in slices)
    assert summary["frames_not_recorded"] == 0
    lines = (out / "stream.jsonl").read_text().splitlines()
    kinds = {json.loads(t)["k"] for t in lines}
    assert {"pose", "event", "frame", "session"} <= kinds


def test_replay_gives_the_live_results_record_for_record(recorded, capsys) -> None:
    out, _ = recorded
    assert main(["replay", str(out), "--json"]) == 0
    result = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert result["matches_live"] is True
    assert result["slices"] == result["live_slices"] > 0
    live = open_recording(out).live_measurements()
    again = [json.loads(t) for t in (out / "replay.jsonl").read_text().splitlines()]
    assert again == live
    # the recording keeps what the daemon added (the flow command in force: none here, since
    # `cellctl record` measures without control), the replay leaves it out
    written = open_recording(out).live_results()
    assert all(r["flow_cmd"] is None for r in written if r["type"] == "slice")
    assert not any("flow_cmd" in r for r in again)


def test_replay_with_other_settings_reprocesses_and_says_it_differs(recorded, tmp_path,
                                                                   capsys) -> None:
    out, _ = recorded
    other = tmp_path / "gradient.jsonl"
    code = main(["replay", str(out), "--set", "profiler.method=gradient", "--out", str(other),
                 "--json"])
    result = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert code == 0  # settings were changed on purpose: a difference is the point
    assert result["matches_live"] is False and result["slices"] == result["live_slices"]
    methods = {json.loads(t).get("reason") or "ok" for t in other.read_text().splitlines()}
    assert methods


def test_a_recording_frame_is_a_profiler_frame(recorded) -> None:
    """`cellctl profile` reads the stored frames (the profiler's .npz format)."""
    from cellctl.inputs import load_frame

    out, _ = recorded
    frame = load_frame(next((out / "frames").iterdir()))
    assert frame.depth_m.shape == (480, 848) and frame.timestamp is not None


def test_bad_recordings_say_what_is_wrong(tmp_path: Path, recorded) -> None:
    with pytest.raises(RecordingError, match="no session.json"):
        open_recording(tmp_path)
    (tmp_path / "session.json").write_text("{not json")
    with pytest.raises(RecordingError, match="session.json: not JSON"):
        open_recording(tmp_path)
    (tmp_path / "session.json").write_text(json.dumps({"format": "other/9"}))
    with pytest.raises(RecordingError, match="format 'other/9'"):
        open_recording(tmp_path)
    # a stream cut off mid-line by a crash is read up to the cut; garbage mid-file is an error
    out, _ = recorded
    copy = tmp_path / "copy"
    copy.mkdir()
    (copy / "session.json").write_text((out / "session.json").read_text())
    lines = (out / "stream.jsonl").read_text().splitlines()
    (copy / "stream.jsonl").write_text("\n".join(lines[:50]) + "\n" + lines[50][:10])
    assert len(list(open_recording(copy).lines())) == 50
    (copy / "stream.jsonl").write_text("\n".join(lines[:50] + ["garbage"] + lines[50:60]) + "\n")
    with pytest.raises(RecordingError, match=r"stream.jsonl:51: not JSON"):
        list(open_recording(copy).lines())


def test_record_refuses_a_directory_that_is_not_empty(tmp_path: Path, capsys) -> None:
    (tmp_path / "x").write_text("")
    assert main(["record", "--out", str(tmp_path)]) == 2
    assert "not empty" in capsys.readouterr().err


def test_record_with_a_realsense_but_no_sdk_or_camera_explains(tmp_path: Path, capsys,
                                                               monkeypatch) -> None:
    import sys

    monkeypatch.setitem(sys.modules, "pyrealsense2", None)  # as without the extra
    code = main(["record", "--out", str(tmp_path / "r"), "--set", "camera.driver=realsense",
                 "--set", f"store.path={tmp_path / 'cell.sqlite'}",
                 "--set", "robot.listen_port=0", "--set", "logging.level=error"])
    err = capsys.readouterr().err
    assert code == 1
    assert "pip install 'cellctl[realsense]'" in err and "camera.driver: fake" in err


def test_the_daemon_starts_without_the_camera_extra_and_says_what_to_do(tmp_path: Path) -> None:
    """`cellctl run` with camera.driver: realsense but no pyrealsense2: a CAMERA_UNAVAILABLE
    fault naming the extra, and the daemon stops (exit 1; systemd starts it again) rather
    than claim to run a cell it cannot see."""
    import os
    import subprocess
    import sys

    (tmp_path / "pyrealsense2.py").write_text("raise ImportError('not installed (test)')\n")
    env = {**os.environ, "PYTHONPATH": f"{tmp_path}{os.pathsep}{os.environ.get('PYTHONPATH', '')}"}
    proc = subprocess.run(
        [sys.executable, "-m", "cellctl", "run", "--for-s", "0.5", "--set",
         "camera.driver=realsense", "--set", "robot.listen_port=0", "--set",
         "logging.format=json", "--set", f"store.path={tmp_path / 'runs.sqlite'}", "--set",
         f"service.control_socket={tmp_path / 'c.sock'}"], capture_output=True, text=True,
        env=env, timeout=60)
    assert proc.returncode == 1, proc.stderr
    lines = [json.loads(t) for t in proc.stderr.splitlines() if t.startswith("{")]
    fault = next(x for x in lines if x.get("code") == "CAMERA_UNAVAILABLE")
    assert "pip install 'cellctl[realsense]'" in fault["detail"]
    assert fault["action"].startswith("the daemon stops")
    assert not any(x.get("event") == "daemon_started" for x in lines)
    # the actuator came up first and was left at its safe value; the run is in the store
    assert any(x.get("event") == "daemon_stopped" for x in lines)


def test_plane_calibration_on_a_recorded_frame_finds_the_mount_error(tmp_path: Path,
                                                                    capsys) -> None:
    """The simulated camera sits 2 mm lower and 1 degree turned against camera.mount;
    `cellctl calibrate plane` on a recorded frame of bare substrate finds both, and with its
    correction pasted the same frame calibrates to nothing."""
    import yaml

    job = tmp_path / "job.yaml"
    job.write_text(JOB)
    sets = ["robot.listen_port=0", "logging.level=warning", "camera.fps=30",
            f"store.path={tmp_path / 'cell.sqlite'}",
            "camera.fake.mount_error_mm=[0.0, 0.0, 2.0]",
            "camera.fake.mount_error_deg=[1.0, 0.0, 0.0]"]
    asyncio.run(record(load_settings(None, sets), tmp_path / "run", str(job), 0.6, True, 1.0))
    import numpy as np

    first = next(f for f in sorted((tmp_path / "run" / "frames").iterdir())
                 if np.load(f)["has_pose"] == 1)  # the first with a pose: before the bead
    assert main(["calibrate", "plane", str(first)]) == 0
    out = capsys.readouterr().out
    tilt = float(out.split("tilt ")[1].split(" deg")[0])
    offset = float(out.split("offset ")[1].split(" mm")[0])
    assert tilt == pytest.approx(1.0, abs=0.05)
    assert offset == pytest.approx(2.0, abs=0.3)  # the substrate seen 2 mm high
    config = tmp_path / "cell.yaml"
    config.write_text(out.split("(replaces the current value):\n")[1])
    assert main(["calibrate", "plane", str(first), "--config", str(config)]) == 0
    again = capsys.readouterr().out
    assert float(again.split("tilt ")[1].split(" deg")[0]) < 0.02
    assert abs(float(again.split("offset ")[1].split(" mm")[0])) < 0.05
    assert yaml.safe_load(config.read_text())["camera"]["plane_correction"]


def test_a_recording_from_before_protocol_2_says_so() -> None:
    from cellctl.capture.replay import message_from

    old = {"k": "event", "type": "BEAD_END", "t_s": 1, "t_us": 0, "event": 3, "bead_id": 7}
    with pytest.raises(RecordingError, match=r"BEAD_END event .* lacks x, y, z: .*older robot "
                                             r"protocol"):
        message_from(old)
    assert message_from({**old, "x": 1.0, "y": 2.0, "z": 3.0}).position_mm == (1.0, 2.0, 3.0)
