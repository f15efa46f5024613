"""A print session on disk, so it can be processed again: what the capture pipeline was fed,
in the order it was fed.

A recording directory holds:
- `session.json`: the settings in force and the camera's stream (intrinsics, depth unit);
- `stream.jsonl`: one line per input, in processing order: `pose` (each pose sample as it went
  into the pose buffer: robot time, PC arrival time, position, quaternion, sequence), `event`
  (each robot event the pipeline was given, with its fields), `frame` (each time a frame was
  offered to the scheduler: its stamps, the PC time it was offered, and the file holding its
  depth if one was stored), `session` (the robot reconnected);
- `frames/NNNNNNNN.npz`: depth frames in the profiler's .npz format, deflate level 1;
  `T_world_camera` is the pose-based estimate at exposure before `camera.plane_correction`,
  so `cellctl profile` and `cellctl calibrate plane` apply the configured correction to it as
  to any frame (`has_pose` 0: no pose was known at its exposure, T is identity);
- `slices.jsonl`: what the live pipeline measured (slices and gaps).

Replay feeds the same inputs in the same order through fresh pose buffer, clock estimator and
pipeline, so it computes the same slices (tests/test_recording.py checks record for record).
By default only frames that yielded a slice are stored: the others' depth is never read, and
a recorder compressing 90 frames a second would not keep up on a small PC. `all_frames`
stores every one (for re-processing with other capture settings).

JSON floats are written with Python's repr, which reads back to the same double.
"""

from __future__ import annotations

import json
import queue
import threading
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

import numpy as np

from cellctl.config.schema import Settings
from cellctl.inputs import write_frame_npz
from cellctl.link.pose_buffer import PoseSample
from cellctl.link.protocol import Message
from cellctl.log import get_logger
from devices.camera import CameraFrame, CameraInfo

log = get_logger("cellctl.recording")
FORMAT = "cellctl-recording/1"
_WRITER_BACKLOG = 64  # frames waiting for compression before new ones are not stored


# what the capture service's sink adds to a record before it is recorded: the daemon's
# feedback (service/feedback.py) stamps the flow command in force when it was measured
SINK_KEYS = ("flow_cmd",)

class RecordingError(Exception):
    """A recording that cannot be read, with the file and what is wrong."""


def camera_info_dict(info: CameraInfo) -> dict[str, Any]:
    return {"model": info.model, "serial": info.serial, "width": info.width,
            "height": info.height, "fps": info.fps, "K": info.K.tolist(),
            "depth_scale_m": info.depth_scale_m, "timestamp_source": info.timestamp_source,
            "distortion": list(info.distortion)}


class RecordingWriter:
    """Writes a recording as the live pipeline runs. Frame files are compressed in a thread;
    when it falls `_WRITER_BACKLOG` frames behind, new frames are not stored (counted, and
    the stream line says so) rather than the loop waiting on the disk."""

    def __init__(self, directory: str | Path, settings: Settings, camera: CameraInfo, *,
                 all_frames: bool = False) -> None:
        self.dir = Path(directory)
        (self.dir / "frames").mkdir(parents=True, exist_ok=True)
        self.camera = camera
        self.all_frames = all_frames
        session = {"format": FORMAT, "settings": settings.model_dump(mode="json", by_alias=True),
                   "camera": camera_info_dict(camera), "all_frames": all_frames}
        (self.dir / "session.json").write_text(json.dumps(session, indent=2) + "\n")
        self._stream: IO[str] = (self.dir / "stream.jsonl").open("w", encoding="utf-8")
        self._slices: IO[str] = (self.dir / "slices.jsonl").open("w", encoding="utf-8")
        self._stored: set[int] = set()
        self._queue: queue.Queue[tuple[Path, CameraFrame, np.ndarray | None] | None] = queue.Queue()
        self._thread = threading.Thread(target=self._write_frames, name="recorder", daemon=True)
        self._thread.start()
        self.frames_stored = 0
        self.frames_not_stored = 0
        self.lines = 0

    # --- inputs ---------------------------------------------------------------------------

    def pose(self, s: PoseSample) -> None:
        self._line({"k": "pose", "robot_t": s.robot_t, "pc_t": s.pc_t,
                    "p": s.position.tolist(), "q": s.orientation.tolist(), "seq": s.seq})

    def new_session(self) -> None:
        self._line({"k": "session"})

    def event(self, msg: Message) -> None:
        self._line({"k": "event", "type": msg.NAME,
                    **{f.name: getattr(msg, f.name) for f in msg.FIELDS}})

    def frame(self, frame: CameraFrame, now_pc_t: float, used: bool,
              T_world_camera: np.ndarray | None) -> None:
        """A frame was offered at `now_pc_t`; `used`: it yielded a slice (store its depth)."""
        name = None
        if frame.counter in self._stored:
            name = self._name(frame.counter)
        elif used or self.all_frames:
            if self._queue.qsize() < _WRITER_BACKLOG:
                name = self._name(frame.counter)
                self._stored.add(frame.counter)
                self._queue.put((self.dir / name, frame, T_world_camera))
            else:
                self.frames_not_stored += 1
        self._line({"k": "frame", "pc_t": frame.pc_t, "arrival_pc_t": frame.arrival_pc_t,
                    "counter": frame.counter, "device_t": frame.device_t,
                    "depth_scale_m": frame.depth_scale_m, "now": now_pc_t, "file": name})

    # --- outputs --------------------------------------------------------------------------

    def result(self, record: dict[str, Any]) -> None:
        self._slices.write(json.dumps(record, allow_nan=False) + "\n")

    # --- plumbing -------------------------------------------------------------------------

    @staticmethod
    def _name(counter: int) -> str:
        return f"frames/{counter:08d}.npz"

    def _line(self, obj: dict[str, Any]) -> None:
        self._stream.write(json.dumps(obj) + "\n")
        self.lines += 1

    def _write_frames(self) -> None:
        while (item := self._queue.get()) is not None:
            path, frame, T = item
            try:  # a frame without a pose (the clock not ready yet) gets identity, flagged
                write_frame_npz(path, frame.depth, self.camera.K, np.eye(4) if T is None else T,
                                depth_scale=frame.depth_scale_m, timestamp=frame.pc_t,
                                extra={"counter": frame.counter,
                                       "arrival_pc_t": frame.arrival_pc_t,
                                       "has_pose": float(T is not None)},
                                compresslevel=1)
                self.frames_stored += 1
            except OSError as exc:
                log.error("frame_not_written", path=str(path), error=str(exc))
                self.frames_not_stored += 1

    def close(self) -> None:
        """Finish the frame files, flush and close everything."""
        self._queue.put(None)
        self._thread.join()
        self._stream.close()
        self._slices.close()


# --- reading ------------------------------------------------------------------------------


@dataclass(frozen=True)
class Recording:
    dir: Path
    settings: dict[str, Any]
    camera: CameraInfo
    all_frames: bool

    def lines(self) -> Iterator[dict[str, Any]]:
        path = self.dir / "stream.jsonl"
        with path.open(encoding="utf-8") as fh:
            for number, text in enumerate(fh, 1):
                try:
                    yield json.loads(text)
                except json.JSONDecodeError as exc:
                    if text.endswith("\n"):
                        raise RecordingError(f"{path}:{number}: not JSON ({exc.msg})") from None
                    log.warning("recording_truncated", file=str(path), line=number)
                    return  # the last line of a recording cut off by a crash

    def live_results(self) -> list[dict[str, Any]]:
        """The records as the live run wrote them, with what its sink added (SINK_KEYS)."""
        path = self.dir / "slices.jsonl"
        if not path.exists():
            return []
        return [json.loads(t) for t in path.read_text(encoding="utf-8").splitlines() if t]

    def live_measurements(self) -> list[dict[str, Any]]:
        """The live records as the pipeline made them, without SINK_KEYS: what a replay,
        which has no controller, computes again."""
        return [{k: v for k, v in r.items() if k not in SINK_KEYS} for r in self.live_results()]

    def frame(self, line: dict[str, Any], info: CameraInfo) -> CameraFrame:
        """The CameraFrame a `frame` line stands for; its depth from the file, or an empty
        image when none was stored (the pipeline never reads it then)."""
        if line.get("file"):
            path = self.dir / line["file"]
            try:
                with np.load(path, allow_pickle=False) as data:
                    depth = data["depth"]
            except (OSError, ValueError, KeyError) as exc:
                raise RecordingError(f"{path}: cannot read the frame's depth ({exc})") from None
        else:
            depth = np.zeros((0, 0), np.uint16)
        return CameraFrame(depth, float(line["depth_scale_m"]), float(line["pc_t"]),
                           int(line["counter"]), float(line["arrival_pc_t"]),
                           line.get("device_t"))


def open_recording(directory: str | Path) -> Recording:
    d = Path(directory)
    path = d / "session.json"
    if not path.is_file():
        raise RecordingError(f"{d}: not a recording (no session.json; make one with "
                             f"`cellctl record --out {d}`)")
    try:
        session = json.loads(path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as exc:
        raise RecordingError(f"{path}: not JSON ({exc.msg})") from None
    if session.get("format") != FORMAT:
        raise RecordingError(f"{path}: format {session.get('format')!r}; this cellctl reads "
                             f"{FORMAT!r}")
    if not (d / "stream.jsonl").is_file():
        raise RecordingError(f"{d}: no stream.jsonl: the recording holds no inputs")
    cam = session["camera"]
    info = CameraInfo(cam["model"], cam["serial"], cam["width"], cam["height"], cam["fps"],
                      np.asarray(cam["K"]), cam["depth_scale_m"], cam["timestamp_source"],
                      tuple(cam.get("distortion", ())))
    return Recording(d, session["settings"], info, bool(session.get("all_frames")))
