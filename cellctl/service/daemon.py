"""The cell daemon: robot link, camera and capture, profiler, flow control and actuator in one
asyncio loop, with the run store and the fault log (ARCHITECTURE.md, "Data flow").

`cellctl run` builds it from config (devices from the factory); `cellctl simulate` builds the
same daemon on fake devices that speak the real protocols. What differs between them is only
which devices are passed in.

Start-up brings the OPC UA server up first (if on: its address space takes seconds of CPU,
which must not compete with a live pose stream), then checks every device in turn and stops
at the first that fails, with a fault that names it and what to do (`StartupError`); the
actuator, if it came up, is left at its safe value. READY=1 goes to systemd only once
everything is up. The watchdog is fed by the control loop's steps while the actuator takes
its writes (a stuck loop, or a valve that stopped answering for longer than `WatchdogSec`,
gets the daemon restarted; the device's own watchdog holds the safe output meanwhile).
Without a camera (link only) the link's supervisor feeds it.

Shutdown: the safe value first, then the store flushed (pending fault repeats, the run
marked finished), then the camera, the link and the actuator closed.
"""

from __future__ import annotations

import asyncio
import contextlib
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from cellctl.aio import wait_set
from cellctl.asbuilt.live import LiveFusion
from cellctl.asbuilt.next_layer import LayerScales
from cellctl.capture.service import CaptureService
from cellctl.config.errors import ConfigError
from cellctl.config.schema import Settings
from cellctl.control.flow import ControllerParams, FlowController
from cellctl.control.slices import controller_params
from cellctl.control.speed_plan import SpeedPlan
from cellctl.faults import FaultLog, store_listener
from cellctl.link.codec import Frame
from cellctl.link.egm import EgmReceiver
from cellctl.link.jobs import JobError, load_job
from cellctl.link.motion import Trajectory, plan_job
from cellctl.link.protocol import BeadEnd, BeadStart, JobEnd, JobStart, LayerStart, Message
from cellctl.link.server import RobotLink, pose_state, recent_latency
from cellctl.log import get_logger
from cellctl.plant.mqtt import MqttPublisher, MqttSetupError
from cellctl.plant.opcua import OpcUaServer, OpcUaSetupError, view_of
from cellctl.service.control_loop import ControlLoop, PlannedSpeed, PoseSpeed, StartGate
from cellctl.service.feedback import Feedback
from cellctl.service.notify import SystemdNotifier
from cellctl.store import RunStore
from devices.actuator import ActuatorError, FlowActuator
from devices.camera import CameraError, DepthCamera

log = get_logger("cellctl.daemon")

START_TIMEOUT_S = 10.0  # a device that takes longer to come up is reported as failed


class StartupError(Exception):
    """A device did not come up: the fault code, which device, what failed and what to do."""

    def __init__(self, code: str, device: str, detail: str) -> None:
        super().__init__(f"{device}: {detail}")
        self.code = code
        self.device = device


def planned_job(path: str | None, key: str = "control.plan_job") -> Trajectory | None:
    """A job file setting (`control.plan_job`, `asbuilt.design_job`) read and planned (None:
    not set). A file that is missing or not a valid job stops the start-up, naming the key
    and what is wrong."""
    if path is None:
        return None
    try:
        return plan_job(load_job(path))
    except (JobError, OSError, ValueError) as exc:
        raise ConfigError(f"{key} = {path!r}: {exc}") from None


class CellDaemon:
    """One cell's daemon. `await start()`, then `await run(stop)` until the stop event, then
    `await shutdown()`; or all three with `serve(stop)`."""

    def __init__(self, settings: Settings, *, camera: DepthCamera | None,
                 actuator: FlowActuator | None, store: RunStore | None,
                 faults: FaultLog | None = None, notifier: SystemdNotifier | None = None,
                 robot_port: int | None = None,
                 control_socket: str | Path | None = None, keep_results: bool = False,
                 on_frame: Callable[[float, Frame], None] | None = None,
                 plan: Trajectory | None = None, design: Trajectory | None = None,
                 record_to: str | Path | None = None, record_all_frames: bool = False) -> None:
        self.settings = settings
        # the job the robot runs, planned: the feedforward reads its speed ahead (None: the
        # file at control.plan_job, if any)
        self.plan = plan if plan is not None else planned_job(settings.control.plan_job)
        # the part as designed, for the as-built maps' planned surface (docs/asbuilt.md)
        self.design = (design if design is not None
                       else planned_job(settings.asbuilt.design_job, "asbuilt.design_job")
                       or self.plan)
        self.faults = faults or FaultLog()
        self.store = store
        self.notifier = notifier
        self.actuator = actuator
        self.control_socket_path = control_socket
        self.clock, self.buffer = pose_state(settings.robot)
        self.feedback = Feedback(settings, self.clock, self.buffer, store)
        robot_cfg = settings.robot if robot_port is None else settings.robot.model_copy(
            update={"listen_port": robot_port,  # 0 (any free port) takes EGM's along
                    **({"egm": settings.robot.egm.model_copy(update={"port": 0})}
                       if robot_port == 0 else {})})
        self.capture: CaptureService | None = None
        if camera is not None:
            self.capture = CaptureService(settings, self.buffer, camera, self.faults,
                                          sink=self.feedback.on_record, store=store,
                                          keep_results=keep_results,
                                          surfaces=self.feedback.geometry.surface,
                                          record_to=None if record_to is None else str(record_to),
                                          record_all_frames=record_all_frames)
            self.capture.design = self.design
            if (self.capture.fusion is not None and settings.control.layer_to_layer
                    and settings.control.layer_from_map):
                self._next_layer_from_map(self.capture.fusion)
        self.link = RobotLink(robot_cfg, self.faults, buffer=self.buffer, clock=self.clock,
                              on_event=self._on_event, on_frame=on_frame,
                              on_pose=self.capture.on_pose if self.capture else None,
                              on_session=self.capture.on_session if self.capture else None)
        self.egm: EgmReceiver | None = None
        if robot_cfg.egm.enabled:  # the controller's own pose stream (link/egm.py)
            self.egm = EgmReceiver(robot_cfg.egm, self.faults, self.buffer, self.clock,
                                   on_pose=self.capture.on_pose if self.capture else None)
            self.link.poses_elsewhere = self.egm.live
        self.control: ControlLoop | None = None
        if self.capture is not None and actuator is not None:
            self.control = self._control_loop(actuator)
            self.capture.after_frame = self.feedback.after_frame
        self._socket: Any | None = None
        self._started_t = time.monotonic()
        self._last_flush = 0.0
        self._fps_mark: tuple[float, int] = (self._started_t, 0)
        self._fps = 0.0
        self._started: list[str] = []  # what start() brought up, for an orderly shutdown
        self._shut = False
        if store is not None:
            self.faults.subscribe(store_listener(store))
        # where the job is, as the robot said (status, the plant's outputs)
        self.job: dict[str, Any] = {"name": None, "active": False, "layer": None,
                                    "bead_id": None, "laying": False}
        self.mqtt: MqttPublisher | None = None
        self._layers_done: list[int] = []  # ended layers whose summary is not out yet
        if settings.mqtt.enabled:  # the plant's dashboards (plant/mqtt.py)
            self.mqtt = MqttPublisher(settings.mqtt, settings.cell.name, self.faults,
                                      state=self.status)
            self.faults.subscribe(self.mqtt.put_fault)
            if store is not None:
                store.on_commit = self.mqtt.put_slices
        self.opcua: OpcUaServer | None = None
        self._last_view = -float("inf")
        if settings.opcua.enabled:  # the plant's MES and SCADA (plant/opcua.py)
            self.opcua = OpcUaServer(settings.opcua, settings.cell.name)
            self.faults.subscribe(self.opcua.put_fault)

    def _next_layer_from_map(self, fusion: LiveFusion) -> None:
        """Each layer's factors from the map of the one below (asbuilt/next_layer.py), into
        the geometry correction; a layer without them is faulted and keeps the slices'."""
        geometry = self.feedback.geometry
        p = geometry.params
        fusion.scale_params = {"gain": p.learning_gain, "min_scale": p.min_scale,
                               "max_scale": p.max_scale,
                               "under_weight": self.settings.control.map_under_weight}

        def on_scales(layer: int, answer: LayerScales | str) -> None:
            if isinstance(answer, str):
                self.faults.raise_fault("CONTROL_NO_MAP", f"layer {layer}: {answer}",
                                        "the layer is corrected from the slices' crests")
                return
            geometry.use_map(answer.layer, answer.bead_id, answer.xy, answer.k)
            log.info("layer_from_map", layer=answer.layer, beads=len(set(answer.bead_id)),
                     median=round(float(np.median(answer.k)), 3))

        fusion.on_scales = on_scales
        fusion.plans(self.design, self.plan)

    def _planned_speed(self, p: ControllerParams) -> PlannedSpeed | None:
        """The loop's look at the plan: the speed planned where the newest pose is, a dead
        time and the led lag ahead (what the feedforward aims for: docs/control.md)."""
        if self.plan is None or not self.settings.control.plan_ahead:
            return None
        plan = SpeedPlan.from_trajectory(self.plan)
        lead = p.dead_time_s + p.lag_s / max(p.advance, 1.0)

        told: set[int] = set()  # beads whose being off the plan was faulted

        def planned(bead_id: int | None, speed_mm_s: float) -> float | None:
            pose = self.buffer.latest()
            if pose is None:
                return None
            ahead = plan.ahead(bead_id, pose.position, speed_mm_s, lead)
            if bead_id is not None and bead_id not in told and plan.off_plan(bead_id):
                told.add(bead_id)
                where = np.round(pose.position, 1).tolist()
                self.faults.raise_fault(
                    "CONTROL_OFF_PLAN", f"bead {bead_id}: the tool at {where} mm is not on "
                    f"{'its planned path' if bead_id in plan.beads else 'any bead of the plan'} "
                    f"(control.plan_job = {self.settings.control.plan_job!r})",
                    "no look-ahead on this bead: feedforward on the measured speed")
            return ahead

        return planned

    def _control_loop(self, actuator: FlowActuator) -> ControlLoop:
        c = self.settings.control
        pose_speed = PoseSpeed(self.buffer)

        def speed() -> tuple[float, float] | None:
            return pose_speed() if self.clock.ready else None

        params = controller_params(self.settings)
        loop = ControlLoop(FlowController(params), actuator,
                           self.faults, speed, rate_hz=c.rate_hz,
                           spacing_mm=self.settings.capture.spacing_mm,
                           stale_slices=c.stale_slices, min_stale_s=c.stale_min_s,
                           link_up=lambda: self.link.connected,
                           go=self.link.bead_go if c.start_wait else None,
                           start_gate=StartGate(c.start_ready, c.start_max_wait_s,
                                                c.start_go_lead_s),
                           retract=(c.retract_level, c.retract_s),
                           planned=self._planned_speed(params))
        self.link.gates_bead_starts = c.start_wait  # the loop answers BEAD_GO
        self.feedback.attach(loop)
        step_done = loop.after_step

        def after_step(t_done: float, wrote: bool) -> None:
            if step_done is not None:
                step_done(t_done, wrote)
            if loop.safe_reason != "actuator":  # healthy: the loop runs, the valve answers
                self._feed_watchdog(t_done)
            self._flush_faults(t_done)

        loop.after_step = after_step
        return loop

    # --- wiring ----------------------------------------------------------------------------------

    def _on_event(self, msg: Message) -> None:
        if self.egm is not None and isinstance(msg, JobStart | JobEnd):
            self.egm.job_active = isinstance(msg, JobStart)  # EGM streams with the job
        if self.capture is not None:
            self.capture.on_robot_event(msg)
        self.feedback.on_event(msg)
        self._follow_job(msg)

    def _follow_job(self, msg: Message) -> None:
        """The job's place for status and the plant; a layer's summary when it is done."""
        job, done = self.job, None
        if isinstance(msg, JobStart):
            job.update(name=msg.name, active=True, layer=None, bead_id=None, laying=False)
        elif isinstance(msg, LayerStart):
            done, job["layer"] = job["layer"], msg.layer
        elif isinstance(msg, BeadStart):
            job.update(layer=msg.layer, bead_id=msg.bead_id, laying=True)
        elif isinstance(msg, BeadEnd):
            job["laying"] = False
        elif isinstance(msg, JobEnd):
            done = job["layer"]
            job.update(active=False, laying=False)
        else:
            return
        if self.mqtt is not None:
            if done is not None:
                self._layers_done.append(done)
            self.mqtt.state_changed()
        self._publish_view()

    def _publish_view(self, *, up: bool = True) -> None:
        """The OPC UA server's view of the daemon (a job event, every opcua.update_s)."""
        if self.opcua is not None:
            self._last_view = time.monotonic()
            self.opcua.publish(view_of(self.status(), up=up), time.time())

    def _publish_done_layers(self, *, all_: bool = False) -> None:
        """Each ended layer's summary, once the capture has closed its last bead (its last
        marks are measured after the robot has moved on): from the control's tick, and at
        shutdown (`all_`) after the capture's last commit."""
        if self.mqtt is None or self.store is None or not self._layers_done:
            return
        p = self.capture.pipeline if self.capture is not None else None
        still = set() if all_ or p is None else p.scheduler.open_layers()
        for layer in [n for n in self._layers_done if n not in still]:
            self._layers_done.remove(layer)
            self.mqtt.put_layer(self.store.layer_summary(layer))

    def _flush_faults(self, now: float) -> None:
        """Once a second: the counts of faults folded as repeats reach the journal and the
        store when their window ends, not only at shutdown; the ended layers' summaries.
        Every opcua.update_s: the OPC UA server's view."""
        if self.opcua is not None and now - self._last_view >= self.settings.opcua.update_s:
            self._publish_view()
        if now - self._last_flush >= 1.0:
            self._last_flush = now
            self.faults.flush(due_only=True)
            self._publish_done_layers()

    def _feed_watchdog(self, now: float) -> None:
        if self.notifier is not None:
            self.notifier.watchdog_if_due(now)

    # --- lifecycle -------------------------------------------------------------------------------

    async def start(self) -> None:
        """Bring every device up, in the order the cell needs them; raise StartupError at the
        first that fails (what did come up is shut down again, the actuator left safe)."""
        try:
            await self._start()
        except StartupError as exc:
            action = "the daemon stops (systemd starts it again after RestartSec)"
            self.faults.raise_fault(exc.code, str(exc), action)
            await self.shutdown()
            raise

    async def _start(self) -> None:
        r = self.settings.robot
        if self.opcua is not None:  # first: its address space takes seconds of CPU to build,
            try:  # which must not hold up a link that already takes the robot's poses
                await self.opcua.start()
                self._started.append("opcua")
            except OpcUaSetupError as exc:
                raise StartupError("OPCUA_SETUP", "OPC UA server", str(exc)) from None
            self._publish_view()
        try:
            await self.link.start()
            self._started.append("link")
        except OSError as exc:
            raise StartupError("LINK_LISTEN_FAILED", f"robot link {r.listen_host}:"
                               f"{r.listen_port}", f"cannot listen ({exc}); is another daemon "
                               f"listening there? set robot.listen_port") from None
        if self.egm is not None:
            try:
                await self.egm.start()
                self._started.append("egm")
            except OSError as exc:
                e = r.egm
                raise StartupError("LINK_LISTEN_FAILED", f"EGM {e.listen_host}:{e.port}",
                                   f"cannot listen for UDP ({exc}); is another program "
                                   f"bound there? set robot.egm.port") from None
        if self.mqtt is not None:
            try:
                await self.mqtt.start()  # it connects by itself: the broker may come later
                self._started.append("mqtt")
            except MqttSetupError as exc:
                raise StartupError("MQTT_SETUP", "MQTT publisher", str(exc)) from None
        if self.actuator is not None and self.control is not None:
            a = self.actuator
            try:
                async with asyncio.timeout(START_TIMEOUT_S):
                    await a.connect()
                self._started.append("actuator")
                async with asyncio.timeout(START_TIMEOUT_S):
                    await a.go_safe()
            except (ActuatorError, OSError, TimeoutError) as exc:
                detail = str(exc) if isinstance(exc, ActuatorError) else (
                    f"{a.info.address}: {type(exc).__name__} {exc}".strip())
                raise StartupError("ACTUATOR_UNAVAILABLE", "flow actuator", detail) from None
        if self.capture is not None:
            try:
                async with asyncio.timeout(START_TIMEOUT_S):
                    await self.capture.start()
                self._started.append("camera")
            except (CameraError, TimeoutError) as exc:
                raise StartupError("CAMERA_UNAVAILABLE", "depth camera",
                                   str(exc) or "did not start in time") from None
            await self.capture.fusion_ready()
        if self.control_socket_path is not None:
            from cellctl.service.control_socket import ControlSocket, ControlSocketError

            self._socket = ControlSocket(self.control_socket_path, self.status)
            try:
                await self._socket.start()
            except ControlSocketError as exc:
                self._socket = None
                raise StartupError("CONTROL_SOCKET_FAILED", "control socket", str(exc)) from None
            except OSError as exc:
                self._socket = None
                raise StartupError("CONTROL_SOCKET_FAILED",
                                   f"control socket {self.control_socket_path}",
                                   f"{exc}; set service.control_socket to a path the daemon's "
                                   f"user may create") from None
        if self.notifier is not None:
            self.notifier.ready(self._status_line())
        log.info("daemon_started", cell=self.settings.cell.name, port=self.link.port,
                 measuring=self.capture is not None, controlling=self.control is not None,
                 closed_loop=self.settings.control.enabled,
                 run_id=self.store.run_id if self.store else None)

    async def run(self, stop: asyncio.Event) -> None:
        """Measure and control until `stop` is set (or the camera fails for good, which
        leaves the link served and the flow safe)."""
        tasks = []
        if self.capture is not None:
            tasks.append(asyncio.create_task(self.capture.run(stop), name="capture"))
        if self.control is not None:
            tasks.append(asyncio.create_task(self.control.run(stop), name="control"))
        else:
            tasks.append(asyncio.create_task(self._supervise(stop), name="supervisor"))
        try:
            await stop.wait()
        finally:
            stop.set()
            for task in tasks:  # the control loop writes the safe value as it ends
                with contextlib.suppress(asyncio.CancelledError):
                    await task

    async def _supervise(self, stop: asyncio.Event) -> None:
        """Without a control loop: the watchdog is fed while the robot link serves."""
        while not stop.is_set():
            if self.link.serving:
                self._feed_watchdog(time.monotonic())
            self._flush_faults(time.monotonic())
            await wait_set(stop, 0.5 if self.opcua is None
                           else min(0.5, self.settings.opcua.update_s))

    async def shutdown(self) -> None:
        """The safe value, then the store, then the devices. Safe to call twice."""
        if self._shut:
            return
        self._shut = True
        if self.notifier is not None:
            self.notifier.stopping()
        if self.control is not None and "actuator" in self._started:
            await self.feedback.settle()
            await self.control.go_safe("stop")
            self.feedback.after_step(time.monotonic(), True)  # the last corrections
        if self.store is not None:
            self.faults.flush()  # folded repeats reach the store too
        if self._socket is not None:
            await self._socket.close()
        if self.capture is not None:
            await self.capture.close()
        if self.mqtt is not None and "mqtt" in self._started:
            self._publish_done_layers(all_=True)
            await self.mqtt.close()  # after the capture's last commit: every slice goes out
        if self.opcua is not None and "opcua" in self._started:
            self._publish_view(up=False)  # NotAvailable, then the server goes
            await self.opcua.close()
        if self.egm is not None and "egm" in self._started:
            await self.egm.close()
        if "link" in self._started:
            await self.link.close()
        if self.actuator is not None and "actuator" in self._started:
            with contextlib.suppress(ActuatorError, OSError, TimeoutError):
                async with asyncio.timeout(2.0):
                    await self.actuator.close()
        if self.store is not None:
            self.store.finish()
        log.info("daemon_stopped", **self.link.metrics.snapshot())

    async def serve(self, stop: asyncio.Event) -> None:
        await self.start()
        try:
            await self.run(stop)
        finally:
            await self.shutdown()

    # --- what `cellctl status` shows -------------------------------------------------------------

    def status(self) -> dict[str, Any]:
        now = time.monotonic()
        m = self.link.metrics
        out: dict[str, Any] = {
            "cell": self.settings.cell.name, "uptime_s": round(now - self._started_t, 1),
            "run_id": self.store.run_id if self.store else None,
            "link": {"connected": self.link.connected, "peer": m.peer, "sessions": m.sessions,
                     "poses": m.poses, "pose_rate_hz": round(m.pose_rate_hz, 1),
                     "seq_gaps": m.seq_gaps, "lost": m.lost_frames,
                     "age_s": None if m.last_frame_pc is None else round(now - m.last_frame_pc, 4),
                     **recent_latency(m.latency_ms)},
            "pose_source": "egm" if self.egm is not None and self.egm.live() else "socket",
            "job": dict(self.job),
        }
        if self.egm is not None:
            e = self.egm.metrics.snapshot(now)
            out["egm"] = {k: e.get(k) for k in (
                "live", "peer", "datagrams", "poses", "rate_hz", "seq_gaps", "lost",
                "duplicates", "refused", "bad", "unmapped", "clock_jumps", "stale_events",
                "age_s", "latency_p50_ms", "latency_p99_ms")}
            out["egm"]["rate_hz"] = round(e["rate_hz"], 1)
        if self.capture is not None:
            snap = self.capture.snapshot()
            t0, n0 = self._fps_mark
            if now - t0 >= 1.0:
                self._fps = (snap["frames_read"] - n0) / (now - t0)
                self._fps_mark = (now, snap["frames_read"])
            info = self.capture.camera.info if self.capture.pump is not None else None
            out["camera"] = {"model": info.model if info else None,
                             "fps": round(self._fps, 1), **snap}
            if self.capture.fusion is not None:
                out["asbuilt"] = self.capture.fusion.snapshot()
        fb = self.feedback
        if fb.last_slice is not None:
            s = fb.last_slice
            out["last_slice"] = {k: s.get(k) for k in (
                "bead_id", "layer", "s_mm", "width_mm", "height_mm", "area_mm2", "fill",
                "ok", "reason")} | {"age_s": round(now - s["t"], 2)}
        out["slices"] = fb.slices
        out["gap_marks"] = fb.gap_marks
        p99 = fb.latency_p99_ms()
        out["latency_p99_ms"] = None if p99 is None else round(p99, 3)
        if self.control is not None:
            c, a = self.control, self.control.actuator.info
            out["flow"] = {"setpoint": c.controller.last_command, "unit": a.unit,
                           "actuator": a.address, "safe": c.safe_reason is not None,
                           "safe_reason": c.safe_reason, "laying": c.laying,
                           "closed_loop": fb.closed_loop,
                           "gain": round(c.controller.gain, 4),
                           "area_scale": round(c.controller.area_scale, 4),
                           **c.counters.__dict__}
        if self.mqtt is not None:
            out["mqtt"] = self.mqtt.snapshot()
        if self.opcua is not None:
            out["opcua"] = self.opcua.snapshot()
        out["faults"] = self.faults.counts_snapshot()
        return out

    def _status_line(self) -> str:
        parts = [f"robot port {self.link.port}"]
        if self.capture is not None:
            parts.append(f"camera {self.capture.camera.info.model}")
        if self.control is not None:
            parts.append(f"actuator {self.control.actuator.info.address}")
        return "up: " + ", ".join(parts)
