"""The live capture path in the daemon's loop: robot link events and camera frames into the
capture pipeline, every input optionally recorded.

One asyncio loop owns the state (ARCHITECTURE.md): the link calls `on_robot_event` and
`on_pose` from its reader, frames come through the latest-frame slot from the camera thread.
A frame whose exposure the pose stream does not cover yet is offered again every
millisecond until it is covered or `capture.pose_wait_s` has passed. Profiling runs in the
loop: about 1 ms per frame with slices (benchmarks/profiler_speed.py), well inside the 11 ms
between frames at 90 fps; the link's own work per pose is 0.1 ms.
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Awaitable, Callable
from typing import Any

import numpy as np

from cellctl.asbuilt.grid import LayerGrid
from cellctl.asbuilt.live import LiveFusion
from cellctl.asbuilt.worker import START_TIMEOUT_S
from cellctl.capture.pipeline import CapturePipeline
from cellctl.capture.plate_level import PlateLevel, PlateOffset
from cellctl.capture.pump import CameraPump
from cellctl.capture.recording import RecordingWriter
from cellctl.capture.scheduler import FrameVerdict
from cellctl.capture.slot import LatestFrameSlot, SlotClosed
from cellctl.capture.surface import SurfaceMemory
from cellctl.config.schema import Settings
from cellctl.faults import FaultLog
from cellctl.link.motion import Trajectory
from cellctl.link.pose_buffer import PoseBuffer, PoseSample
from cellctl.link.protocol import JobStart, Message
from cellctl.log import get_logger
from cellctl.store import RunStore
from devices.camera import CameraError, CameraFrame, DepthCamera

log = get_logger("cellctl.capture")
RETRY_S = 0.001
# How long the capture path lets a control step it kicked finish before doing the frame's
# other work (end slices, the store's commit, the as-built fusion): each of those holds the
# loop for 1-10 ms, and the valve's answer would wait behind it. Bounded, because a valve that
# stops answering holds its step for the write timeout and frames keep coming (11 ms apart at
# 90 fps); the loop serves poses meanwhile.
STEP_WAIT_S = 0.008


class CaptureService:
    """Wire `on_robot_event`, `on_pose` and `on_session` into the RobotLink, then `run`."""

    def __init__(self, settings: Settings, buffer: PoseBuffer, camera: DepthCamera,
                 faults: FaultLog, *, sink: Callable[[dict[str, Any]], None] | None = None,
                 record_to: str | None = None, record_all_frames: bool = False,
                 store: RunStore | None = None, keep_results: bool = True,
                 after_frame: Callable[[], Awaitable[asyncio.Task | None]] | None = None,
                 surfaces: SurfaceMemory | None = None) -> None:
        self.settings = settings
        self.buffer = buffer
        self.camera = camera
        self.faults = faults
        self.failed = False  # the camera failed for good (CAMERA_FAILED): no more slices
        self._sink = sink
        self._record_to = record_to
        self._record_all = record_all_frames
        self.recorder: RecordingWriter | None = None
        self.pipeline: CapturePipeline | None = None
        self.pump: CameraPump | None = None
        # every record, for a run that scores itself (simulate, record); the daemon runs for
        # days and keeps its records in the store only
        self.results: list[dict[str, Any]] = []
        self._keep = keep_results
        # awaited after each frame's slices: the control step it started, if any
        self.after_frame = after_frame
        self.store = store  # every slice and gap committed before the next is taken
        self.surfaces = surfaces  # shared with the fill correction (control/geometry.py)
        # the as-built map: every frame fused after its control step (asbuilt/live.py)
        self.fusion = LiveFusion(settings.asbuilt, buffer) if settings.asbuilt.enabled else None
        self.design: Trajectory | None = None  # the part as designed: the maps' planned surface
        self.maps: dict[int, LayerGrid] = {}  # the as-built maps, once closed
        # the plate as layer 0's slices see it, against the path (CAMERA_PLATE_OFFSET)
        self.plate = PlateLevel() if settings.camera.plate_tolerance_mm > 0 else None
        self.plate_offset: PlateOffset | None = None  # this job's, once measured

    # --- link callbacks (the link's reader calls these, in the loop) -----------------------

    def on_robot_event(self, msg: Message) -> None:
        if self.recorder is not None:
            self.recorder.event(msg)
        if self.plate is not None and isinstance(msg, JobStart):
            self.plate.reset()
            self.plate_offset = None
        if self.fusion is not None:
            self.fusion.on_event(msg)
        if self.pipeline is not None:
            self.pipeline.on_robot_event(msg)

    def on_pose(self, sample: PoseSample) -> None:
        if self.recorder is not None:
            self.recorder.pose(sample)

    def on_session(self) -> None:
        if self.recorder is not None:
            self.recorder.new_session()

    # --- lifecycle ------------------------------------------------------------------------

    async def start(self) -> None:
        """Start the camera (in a thread: an SDK can take seconds) and the pipeline. Raises
        CameraError naming what failed."""
        slot: LatestFrameSlot[CameraFrame] = LatestFrameSlot()
        self.slot = slot
        pump = CameraPump(self.camera, slot, self.settings.camera.read_timeout_s)
        pump.on_timeout = lambda message: self.faults.raise_fault(
            "CAMERA_TIMEOUT", message, "waiting for frames; unmeasured marks become gaps")
        await asyncio.to_thread(pump.camera.start)
        pump.start_reading()
        self.pump = pump
        info = self.camera.info
        if self._record_to:
            self.recorder = RecordingWriter(self._record_to, self.settings, info,
                                            all_frames=self._record_all)
        self.pipeline = CapturePipeline(self.settings, self.buffer, info, self._emit,
                                        surfaces=self.surfaces)
        log.info("camera_started", model=info.model, serial=info.serial,
                 stream=f"{info.width}x{info.height}@{info.fps:g}",
                 timestamps=info.timestamp_source)

    def _emit(self, record: dict[str, Any]) -> None:
        if self._sink is not None:  # first: it may add what it knows (the flow command)
            self._sink(record)
        if self._keep:
            self.results.append(record)
        if self.store is not None:  # a slice is committed after the step it caused (run)
            self.store.add_record(record, defer=True)
        if self.recorder is not None:
            self.recorder.result(record)
        if record["type"] == "gap":
            self.faults.raise_fault("CAPTURE_GAP", f"bead {record['bead_id']}: "
                                    f"{record['marks']} mark(s) from s = {record['s_from_mm']} mm "
                                    f"not measured ({record['reason']})", "recorded as a gap")
        elif self.plate is not None and (level := self.plate.observe(record)) is not None:
            self._plate_measured(level)

    def _plate_measured(self, level: PlateOffset) -> None:
        self.plate_offset = level
        tolerance = self.settings.camera.plate_tolerance_mm
        log.info("plate_level", offset_mm=level.offset_mm, scatter_mm=level.scatter_mm,
                 slices=level.slices, tolerance_mm=tolerance)
        if not level.beyond(tolerance):
            return
        c = self.settings.control
        effect = (f", and the layer-to-layer correction lays the next with "
                  f"{level.next_layer_section():.3f}x the section for it"
                  if c.enabled and c.layer_to_layer else "")
        self.faults.raise_fault(
            "CAMERA_PLATE_OFFSET",
            f"layer 0's slices see the plate {level.offset_mm:+.3f} mm from the path's (median "
            f"of {level.slices}, scatter {level.scatter_mm:.3f} mm; allowed +-{tolerance:g} "
            f"mm): each layer reads {abs(level.offset_mm):.3f} mm "
            f"{'low' if level.offset_mm < 0 else 'high'}{effect}",
            "measuring and control go on; the offset is in the log as plate_level")

    async def run(self, stop: asyncio.Event) -> None:
        """Take frames until `stop` is set or the camera fails."""
        assert self.pipeline is not None, "start() first"
        getter: asyncio.Task | None = None
        stopper = asyncio.create_task(stop.wait())
        try:
            while not stop.is_set():
                getter = asyncio.create_task(self.slot.get())
                done, _ = await asyncio.wait({getter, stopper}, return_when=asyncio.FIRST_COMPLETED)
                if getter not in done:
                    break
                try:
                    frame = getter.result()
                except SlotClosed as exc:
                    self.failed = True
                    self.faults.raise_fault("CAMERA_FAILED", str(exc), "no more slices measured")
                    return
                await self._process(frame)
                step = await self.after_frame() if self.after_frame is not None else None
                if step is not None:  # the frame's slices kicked a control step: its write
                    await asyncio.wait({step}, timeout=STEP_WAIT_S)  # goes out, answered
                self.pipeline.measure_deferred()  # the frame's end slices (no control use)
                if self.store is not None:  # the slices, after the step they caused
                    self.store.commit_pending()
                if self.fusion is not None:  # after the valve's write: it never waits
                    self.fusion.on_frame(frame.depth, frame.depth_scale_m,
                                         self.camera.info.K,
                                         self.pipeline.scheduler.last_T_world_camera)
        finally:
            for task in (getter, stopper):
                if task is not None and not task.done():
                    task.cancel()

    async def _process(self, frame: CameraFrame) -> None:
        pipeline = self.pipeline
        assert pipeline is not None
        while True:
            now = time.monotonic()
            verdict, measured = pipeline.on_frame(frame, now)
            if self.recorder is not None:
                T = pipeline.scheduler.last_T_world_camera
                if T is not None:  # stored as measured, before camera.plane_correction
                    T = np.linalg.solve(pipeline.scheduler.mount.correction, T)
                self.recorder.frame(frame, now, measured > 0, T)
            if verdict is not FrameVerdict.WAIT:
                return
            await asyncio.sleep(RETRY_S)

    async def fusion_ready(self) -> None:
        """Wait for the as-built fusion's worker to start (the daemon, before it says it is
        ready); a worker that does not is logged, and its frames are skipped meanwhile."""
        if self.fusion is not None and not await asyncio.to_thread(self.fusion.wait_ready):
            log.warning("asbuilt_worker_not_ready", waited_s=START_TIMEOUT_S,
                        effect="frames are skipped until it reads them")

    async def close(self) -> None:
        """Stop the camera thread and the device; flush the recording; store the as-built
        maps."""
        if self.pipeline is not None:
            self.pipeline.finish()
        if self.store is not None:
            self.store.commit_pending()
        if self.fusion is not None:  # the worker's maps and their planned surfaces: seconds
            self.maps = await asyncio.to_thread(self.fusion.maps, self.design)
            if self.store is not None:
                for layer, grid in self.maps.items():
                    self.store.add_layer_map(layer, grid)
        if self.pump is not None:
            await asyncio.to_thread(self.pump.stop)
        if self.recorder is not None:
            await asyncio.to_thread(self.recorder.close)

    def snapshot(self) -> dict[str, Any]:
        p = self.pipeline
        c = p.scheduler.counters if p else None
        return {"failed": self.failed, "frames_read": self.pump.frames if self.pump else 0,
                "frames_dropped_in_slot": self.slot.dropped if self.pump else 0,
                "frames_used": c.frames if c else 0,
                "frames_without_pose": c.frames_without_pose if c else 0,
                "marks": c.marks if c else 0, "slices": c.captures if c else 0,
                "gap_marks": c.gap_marks if c else 0,
                "recorded_frames": self.recorder.frames_stored if self.recorder else 0,
                "frames_not_recorded": self.recorder.frames_not_stored if self.recorder else 0}


__all__ = ["CameraError", "CaptureService"]
