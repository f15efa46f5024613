"""Run a recording through the capture pipeline again (`cellctl replay`).

Fresh pose buffer, clock estimator and pipeline, built as the daemon builds them, are fed the
recorded inputs in their recorded order, and a frame is offered at the PC time it was offered
live: the same arithmetic on the same numbers, so the same slices come out. A pose that moved
the clock estimate by a jump is handled as the link does (the history before it forgotten).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from cellctl.capture.pipeline import CapturePipeline
from cellctl.capture.recording import Recording, RecordingError
from cellctl.config.schema import Settings
from cellctl.link.clock import ClockEvent
from cellctl.link.pose_buffer import PoseSample
from cellctl.link.protocol import MESSAGES, Message, ProtocolError
from cellctl.link.server import pose_state
from devices.camera import CameraFrame

MESSAGE_BY_NAME = {cls.NAME: cls for cls in MESSAGES.values()}


def message_from(line: dict[str, Any]) -> Message:
    cls = MESSAGE_BY_NAME.get(line.get("type", ""))
    if cls is None or not cls.EVENT:
        raise RecordingError(f"event line of unknown type {line.get('type')!r}")
    missing = [f.name for f in cls.FIELDS if f.name not in line]
    if missing:
        raise RecordingError(
            f"{cls.NAME} event in the recording lacks {', '.join(missing)}: it was recorded with "
            f"an older robot protocol (protocol 2's BEAD_START and BEAD_END carry the tool's x, "
            f"y, z); record it again with this cellctl")
    try:
        return cls(**{f.name: line[f.name] for f in cls.FIELDS})
    except (KeyError, TypeError, ProtocolError) as exc:
        raise RecordingError(f"bad {cls.NAME} event in the recording: {exc}") from None


@dataclass
class ReplaySummary:
    poses: int = 0
    events: int = 0
    offers: int = 0
    slices: int = 0
    gaps: int = 0


def replay(recording: Recording, settings: Settings,
           sink: Callable[[dict[str, Any]], None]) -> ReplaySummary:
    clock, buffer = pose_state(settings.robot)
    summary = ReplaySummary()

    def counted(record: dict[str, Any]) -> None:
        if record["type"] == "slice":
            summary.slices += 1
        else:
            summary.gaps += 1
        sink(record)

    pipeline = CapturePipeline(settings, buffer, recording.camera, counted)
    frames: dict[int, CameraFrame] = {}
    for line in recording.lines():
        kind = line.get("k")
        if kind == "pose":
            s = PoseSample(line["robot_t"], line["pc_t"], np.asarray(line["p"], dtype=float),
                           np.asarray(line["q"], dtype=float), line["seq"])
            buffer.append(s)
            if clock.update(s.robot_t, s.pc_t) is ClockEvent.JUMP and clock.last_jump:
                buffer.forget_before(clock.last_jump.pc_t)
            summary.poses += 1
        elif kind == "event":
            pipeline.on_robot_event(message_from(line))
            summary.events += 1
        elif kind == "session":
            buffer.new_session()
        elif kind == "frame":
            counter = int(line["counter"])
            frame = frames.get(counter)
            if frame is None or (line.get("file") and frame.depth.size == 0):
                frame = recording.frame(line, recording.camera)
                frames = {counter: frame}  # a frame is offered again only while it waits
            pipeline.on_frame(frame, float(line["now"]))
            pipeline.measure_deferred()  # the end slices, as live after its control step
            summary.offers += 1
        else:
            raise RecordingError(f"unknown line kind {kind!r} in {recording.dir}/stream.jsonl")
    pipeline.finish()
    return summary
