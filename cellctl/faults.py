"""Operator faults: a stable code, what happened and what to do, the detail, the action taken.

Every fault the daemon can raise is in CATALOGUE (docs/faults.md is generated from it and a
test keeps them equal). A FaultLog writes each fault to the journal through structlog (JSON)
and keeps the recent ones; a fault that repeats within `repeat_s` is counted, not re-logged
(a flapping robot link must not flood the journal).
"""

from __future__ import annotations

import contextlib
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Literal, Protocol

from cellctl.log import get_logger

Severity = Literal["info", "warning", "error", "critical"]


@dataclass(frozen=True)
class FaultSpec:
    severity: Severity
    message: str  # one line for the operator: what happened and what to do
    cause: str  # docs: why it happens
    fix: str  # docs: how to fix it


CATALOGUE: dict[str, FaultSpec] = {
    "LINK_REFUSED": FaultSpec(
        "warning", "A computer that is not the robot tried to connect; it was refused.",
        "A TCP connection came from an address not in robot.allow.",
        "If it is the robot, add its address to robot.allow; otherwise find what is calling "
        "the cell PC on the robot port."),
    "LINK_HANDSHAKE_TIMEOUT": FaultSpec(
        "warning", "The robot connected but never said hello; the connection was closed.",
        "No HELLO frame within robot.hello_timeout_s of the connection.",
        "Check that the controller runs the shipped CellctlLink module (rapid/README.md)."),
    "LINK_BAD_VERSION": FaultSpec(
        "error", "The robot runs another version of the cellctl RAPID modules; it was refused.",
        "The HELLO frame's protocol version is not the daemon's.",
        "Load the RAPID modules shipped with this cellctl version onto the controller."),
    "LINK_BAD_FRAME": FaultSpec(
        "error", "The robot sent a malformed message; the link was closed and will reconnect.",
        "A frame with a bad length, an unknown type, a truncated body or an invalid field.",
        "Reload the shipped RAPID modules; if it persists, record the link (robot.record) "
        "and report it with the detail."),
    "LINK_FLOOD": FaultSpec(
        "error", "The robot sent far more messages than it should; the link was closed.",
        "More than robot.max_frame_rate_hz frames per second.",
        "Check the pose period in CellctlLink.sys (WaitTime)."),
    "LINK_STALLED": FaultSpec(
        "warning", "The robot stopped talking; the link was closed and will reconnect.",
        "No frame for robot.receive_timeout_s (the robot program stopped, or the network).",
        "Check the robot program is running and the network cable; it reconnects by itself."),
    "LINK_LOST": FaultSpec(
        "warning", "The robot closed the link; waiting for it to connect again.",
        "The robot's socket closed (program stopped, controller restarted, cable).",
        "None if the program was stopped on purpose; otherwise check the controller."),
    "LINK_SEQUENCE_GAP": FaultSpec(
        "warning", "Messages from the robot were lost; the measurements around them are uncertain.",
        "The robot's sequence numbers skipped (or went back: duplicates, reordering).",
        "Check the network between robot and cell PC; repeated gaps point at load on the "
        "controller's background task."),
    "LINK_CLOCK_JUMP": FaultSpec(
        "info", "The robot's clock jumped; timing is re-learnt over the next seconds.",
        "The robot timestamps went backwards or leapt (program restart, ClkReset).",
        "None: expected after a program restart."),
    "EGM_REFUSED": FaultSpec(
        "warning", "EGM datagrams came from a computer that is not the robot; they were dropped.",
        "A UDP datagram on robot.egm.port from an address not in robot.egm.allow.",
        "If it is the controller, add its address to robot.egm.allow; otherwise find what "
        "sends to the cell PC's EGM port."),
    "EGM_BAD_DATAGRAM": FaultSpec(
        "warning", "The robot's EGM stream sent a message that is not a usable pose; it was "
        "dropped.",
        "A datagram that is not an EgmRobot protobuf message, has the wrong header type, no "
        "cartesian feedback, or a non-finite field.",
        "Check that the controller streams with EGMActPose and EGMStreamStart "
        "(rapid/CellctlEgm.sys) and that nothing else sends to robot.egm.port."),
    "EGM_SEQUENCE_GAP": FaultSpec(
        "warning", "EGM datagrams from the robot were lost; poses around the gap are "
        "interpolated.",
        "The EgmRobot header's sequence numbers skipped.",
        "Check the network between the controller and the cell PC (UDP is not resent)."),
    "EGM_CLOCK_JUMP": FaultSpec(
        "info", "The robot's EGM clock jumped; its timing is re-learnt.",
        "The EgmRobot feedback time went backwards or leapt (controller restart, time set).",
        "None: expected after a controller restart."),
    "EGM_STALE": FaultSpec(
        "warning", "The robot's EGM pose stream stopped; poses come from the socket link "
        "until it is back.",
        "No EGM pose for robot.egm.stale_s.",
        "Check that the job's RAPID starts EGM streaming (rapid/CellctlEgm.sys), the UdpUc "
        "transmission protocol's address and port, and the network."),
    "LINK_SUPERSEDED": FaultSpec(
        "info", "The robot connected again; the previous link was closed.",
        "A new session arrived while one was open (the robot restarted its link).",
        "None."),
    "CAMERA_UNAVAILABLE": FaultSpec(
        "critical", "The depth camera could not be started; nothing is measured.",
        "The camera driver failed to start: its SDK is not installed (camera.driver: "
        "realsense needs the realsense extra), no camera is connected, or the configured "
        "stream is not one it offers.",
        "Follow the detail: install the extra (pip install 'cellctl[realsense]'), plug the "
        "camera into a USB 3 port, or pick a stream the error lists; camera.driver: fake runs "
        "the simulated camera."),
    "CAMERA_FAILED": FaultSpec(
        "critical", "The depth camera stopped delivering frames; measuring has stopped.",
        "No frame within camera.read_timeout_s (cable, USB bus reset, camera overheated), or "
        "the stream failed.",
        "Check the camera's USB cable and port; restart the daemon once it is back."),
    "LINK_LISTEN_FAILED": FaultSpec(
        "critical", "The daemon cannot open the robot's port; it stops.",
        "robot.listen_host:listen_port is taken (another daemon, a second `cellctl run`) or "
        "the address is not on this PC.",
        "Stop the other daemon (`systemctl status cellctl`), or set robot.listen_port / "
        "robot.listen_host; the detail names the address and the error."),
    "ACTUATOR_UNAVAILABLE": FaultSpec(
        "critical", "The flow actuator did not answer at start-up; the daemon stops.",
        "The valve, dispenser or power source could not be reached or did not take the safe "
        "value: cable, power, address (actuator.host/port/device/unit_id), or it is busy with "
        "another client.",
        "Check it with `cellctl valve get --config FILE`; the detail names the device and the "
        "error. The daemon is started again by systemd and goes on once it answers."),
    "CONTROL_SOCKET_FAILED": FaultSpec(
        "critical", "The daemon cannot open its control socket; it stops.",
        "service.control_socket is in a directory the daemon may not write, or another daemon "
        "answers there.",
        "Stop the other daemon, or set service.control_socket (the unit uses "
        "/run/cellctl/cellctl.sock, its RuntimeDirectory)."),
    "CONTROL_STALE": FaultSpec(
        "error", "No bead measurement for too long: flow set to its safe value.",
        "While a bead was laid, no usable slice came for the configured number of marks "
        "(the camera stopped, the profiler fails on every slice, or the bead left the view).",
        "Check the camera and the recent CAPTURE_GAP and slice faults; flow control resumes "
        "by itself with the next usable slice or bead."),
    "CONTROL_OFF_PLAN": FaultSpec(
        "warning", "The robot is off the path of the job the daemon was given: no look-ahead.",
        "The tool stayed more than 5 mm from the bead's planned path (or the bead is not in "
        "the job at control.plan_job): another job runs than the one planned, or the poses "
        "are in another work object than the job's points.",
        "Set control.plan_job to the job file the robot runs, in the work object its poses "
        "use; the flow is controlled on the measured speed meanwhile."),
    "CONTROL_NO_MAP": FaultSpec(
        "warning", "A layer is corrected from its slices only: the as-built map could not "
        "give it factors.",
        "control.layer_from_map is on, but at the layer's first bead there was no map of the "
        "layer below (no frame of it was fused), or the job the robot runs is not planned "
        "(control.plan_job), or it has no bead in that layer.",
        "Check that asbuilt.enabled is on and the camera saw the layer below, and that "
        "control.plan_job names the job the robot runs; the layer is corrected from the "
        "slices' crests meanwhile (docs/asbuilt.md, the next layer)."),
    "CONTROL_START_LATE": FaultSpec(
        "warning", "A bead started before its flow was up at the nozzle.",
        "After BEAD_START the valve model did not reach control.start_ready of the bead's "
        "flow within control.start_max_wait_s: the slew limit (control.slew_per_s) or the "
        "actuator's maximum is too low for the bead, or actuator.lag_s / dead_time_s are "
        "longer than the wait allows. BEAD_GO was sent anyway.",
        "Check the bead's first slices; raise control.slew_per_s or control.start_max_wait_s, "
        "or check the valve's lag and dead time (docs/control.md, the start)."),
    "CONTROL_LINK_LOST": FaultSpec(
        "error", "The robot link is down: flow set to its safe value.",
        "The robot's session ended while the daemon was controlling flow.",
        "Check the robot program and the network; control resumes when the robot calls in."),
    "ACTUATOR_FAILED": FaultSpec(
        "critical", "The flow actuator did not take a setpoint; the safe value was tried.",
        "A write to the valve, dispenser or power source failed or timed out.",
        "Check the actuator's cable, address and power (`cellctl valve get`); the detail names "
        "the device and the error."),
    "CAMERA_TIMEOUT": FaultSpec(
        "warning", "The depth camera sent no frame for a while; waiting for it.",
        "No frame within camera.read_timeout_s: a USB stall, the camera busy, a loose cable.",
        "If it repeats, check the camera's cable and USB port; measuring resumes by itself "
        "when frames come (the marks in between are recorded as gaps)."),
    "CAMERA_PLATE_OFFSET": FaultSpec(
        "warning", "The camera sees the plate off where the path puts it; later layers will "
        "be laid off.",
        "Layer 0's slices measure the plate beside each bead, and their median is more than "
        "camera.plate_tolerance_mm from the plate the path implies (the nozzle's z less the "
        "bead's target height). The layer-to-layer correction compares each layer's measured "
        "top with the path, so it reads every layer that much off. Causes: the camera's depth "
        "bias at its stand-off, an error in z of camera.mount, a camera.plane_correction made "
        "for another mount or plate, or a work object taught high or low.",
        "Take a frame of the bare plate from the print pose (`cellctl record`) and run "
        "`cellctl calibrate plane FRAME.npz --out PLANE.yaml`, then start with --config "
        "PLANE.yaml. If the camera is right and the plate is not where the work object says, "
        "teach the work object again instead."),
    "CAPTURE_GAP": FaultSpec(
        "warning", "Part of a bead was not measured; the gap is recorded with its length.",
        "No frame saw the slice marks while they were in the capture window: frames dropped, "
        "the window too short for the tool speed, the slice outside the image, or no pose at "
        "the frame's exposure.",
        "Check the reason in the detail: no_frame (camera fps, USB load, capture.behind_max_mm), "
        "out_of_view (camera.mount, the window), no_pose (the robot link), bead_end (the tool "
        "left before the bead's end was seen: capture.end_clearance_mm)."),
    "OPCUA_SETUP": FaultSpec(
        "critical", "The OPC UA server cannot start; the daemon stops.",
        "opcua.enabled is on, but a file the settings name (opcua.users_file, certificate, "
        "private_key, trusted_clients) is missing or unreadable, or the endpoint's port is in "
        "use by another program.",
        "Fix what the detail names (another server on the port: set opcua.endpoint), or set "
        "opcua.enabled: false."),
    "MQTT_SETUP": FaultSpec(
        "critical", "The MQTT settings cannot be used; the daemon stops.",
        "mqtt.enabled is on, but a file the settings name (mqtt.password_file, tls_ca, "
        "tls_cert, tls_key) is missing or cannot be read.",
        "Fix the path named in the detail (the daemon's user must read it), or set "
        "mqtt.enabled: false."),
    "MQTT_DOWN": FaultSpec(
        "warning", "The MQTT broker cannot be reached; messages are kept and sent when it "
        "answers again.",
        "mqtt.enabled is on but the connection to mqtt.host:mqtt.port failed or was lost "
        "(the broker stopped, the network, wrong credentials or TLS settings).",
        "Check the broker and the detail; the cell goes on printing and measuring, and the "
        "publisher reconnects by itself (up to mqtt.buffer messages are kept meanwhile)."),
    "MQTT_DROPPED": FaultSpec(
        "warning", "MQTT messages were dropped: the broker was away longer than the buffer "
        "holds.",
        "More than mqtt.buffer messages waited for the broker; the oldest went first. The run "
        "database still holds every slice.",
        "Bring the broker back; `cellctl export` gives what a dashboard missed. Raise "
        "mqtt.buffer for longer outages."),
}


@dataclass(frozen=True)
class Fault:
    code: str
    severity: Severity
    message: str
    detail: str
    action: str
    time: float  # wall clock (s since the epoch): what an operator reads
    repeats: int = 0  # how many identical faults were folded into this one
    monotonic: float = 0.0  # time.monotonic(): the clock every other record in the store uses
    summary: bool = False  # True: a flush() summary of folded repeats, not an occurrence itself


FaultListener = Callable[[Fault], None]


class FaultSink(Protocol):
    """What store_listener needs: cellctl.store.RunStore.add_fault."""

    def add_fault(self, t: float, code: str, severity: str, message: str, detail: str,
                  action: str, repeats: int = 0) -> None: ...


def store_listener(store: FaultSink) -> FaultListener:
    """A FaultLog listener that writes every logged fault to the run store, on the store's
    monotonic timeline (so faults line up with slices and events)."""

    def write(f: Fault) -> None:
        store.add_fault(f.monotonic, f.code, f.severity, f.message, f.detail, f.action, f.repeats)

    return write


@dataclass
class _Pending:
    """Per (code, action): when it was last logged and what was folded since."""

    logged_mono: float
    repeats: int = 0
    detail: str = ""  # the last folded fault's detail
    folded_mono: float = 0.0  # and when it came


@dataclass
class FaultLog:
    """Logs faults (journal, `recent`, listeners), folding repeats within `repeat_s`.

    A fault whose (code, action) was logged less than `repeat_s` ago is counted, not logged;
    the next one logged after the window carries that count in `repeats`, and flush() logs a
    summary for counts that no later fault has carried yet (call it periodically and at
    shutdown, or the last burst of a flapping fault is known only to `counts`).
    """

    repeat_s: float = 5.0
    recent: deque[Fault] = field(default_factory=lambda: deque(maxlen=200))
    counts: dict[str, int] = field(default_factory=dict)
    _last: dict[tuple[str, str], _Pending] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self._log = get_logger("cellctl.faults")
        self._listeners: list[FaultListener] = []
        # the link (asyncio), the camera thread and the control loop all raise faults
        self._lock = threading.Lock()

    def subscribe(self, listener: FaultListener) -> Callable[[], None]:
        """Pass every logged fault (not the folded repeats) to `listener`, e.g.
        store_listener(store). Returns the function that unsubscribes it."""
        with self._lock:
            self._listeners.append(listener)

        def unsubscribe() -> None:
            with self._lock, contextlib.suppress(ValueError):
                self._listeners.remove(listener)

        return unsubscribe

    def counts_snapshot(self) -> dict[str, int]:
        """A copy of `counts` safe to take while other threads raise faults (for status)."""
        with self._lock:
            return dict(self.counts)

    def raise_fault(self, code: str, detail: str, action: str) -> Fault:
        spec = CATALOGUE[code]
        now, mono = time.time(), time.monotonic()
        key = (code, action)
        with self._lock:
            self.counts[code] = self.counts.get(code, 0) + 1
            last = self._last.get(key)
            # the window is on the monotonic clock: a wall-clock step must not unfold or
            # fold faults
            if last is not None and mono - last.logged_mono < self.repeat_s:
                last.repeats += 1
                last.detail, last.folded_mono = detail, mono
                return Fault(code, spec.severity, spec.message, detail, action, now,
                             last.repeats, mono)
            repeats = last.repeats if last else 0
            self._last[key] = _Pending(mono)
            fault = Fault(code, spec.severity, spec.message, detail, action, now, repeats, mono)
            self.recent.append(fault)
        self._emit(fault)
        return fault

    def flush(self, *, due_only: bool = False) -> list[Fault]:
        """Log one summary Fault per (code, action) with repeats folded since it was last
        logged (`repeats` = that count, `summary` = True, the last folded detail and time);
        its window restarts. `due_only`: only keys whose window has passed (a periodic
        flush that does not shorten the window)."""
        mono = time.monotonic()
        out: list[Fault] = []
        with self._lock:
            for (code, action), p in self._last.items():
                if not p.repeats or (due_only and mono - p.logged_mono < self.repeat_s):
                    continue
                spec = CATALOGUE[code]
                detail = f"{p.repeats} repeats folded since it was last logged; last: {p.detail}"
                out.append(Fault(code, spec.severity, spec.message, detail, action,
                                 time.time() - (mono - p.folded_mono), p.repeats, p.folded_mono,
                                 summary=True))
                self._last[(code, action)] = _Pending(mono)
            self.recent.extend(out)
        for fault in out:
            self._emit(fault)
        return out

    def _emit(self, fault: Fault) -> None:
        """Journal first, then the listeners; a listener that fails (a full disk, a closed
        store) is logged and skipped: it must not stop fault handling."""
        log = getattr(self._log, "warning" if fault.severity == "warning" else
                      "error" if fault.severity in ("error", "critical") else "info")
        log("fault", code=fault.code, severity=fault.severity, message=fault.message,
            detail=fault.detail, action=fault.action,
            **({"suppressed_repeats": fault.repeats} if fault.repeats else {}),
            **({"summary": True} if fault.summary else {}))
        with self._lock:
            listeners = list(self._listeners)
        for listener in listeners:
            try:
                listener(fault)
            except Exception as exc:  # any failure of a listener is contained
                self._log.error("fault listener failed", code=fault.code,
                                listener=getattr(listener, "__qualname__", repr(listener)),
                                error=f"{type(exc).__name__}: {exc}", exc_info=True)


def catalogue_markdown() -> str:
    """docs/faults.md, generated: every code with its severity, message, cause and fix."""
    lines = ["# Operator faults", "",
             "Generated from `cellctl/faults.py` (`python scripts/gen_faults_doc.py`); a test keeps "
             "them equal.", "",
             "Each fault is written to the journal as one JSON line (`event: fault`) with its code, "
             "severity, the operator message, the technical detail and the action the daemon took. "
             "A fault that repeats within a few seconds is counted, not logged again: the next one "
             "logged carries the count (`suppressed_repeats`), and a summary (`summary: true`) "
             "is logged for a count no later fault carried. The daemon also writes every logged "
             "fault to the run store's `faults` table (`cellctl faults`).", ""]
    for code, spec in CATALOGUE.items():
        lines += [f"## {code}", "", f"- severity: {spec.severity}", f"- operator message: {spec.message}",
                  f"- cause: {spec.cause}", f"- fix: {spec.fix}", ""]
    return "\n".join(lines)
