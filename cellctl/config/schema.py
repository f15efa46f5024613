"""The typed shape of a cell configuration file.

Unknown keys are errors (a typo must never be silently ignored on a machine that moves).
"""

from __future__ import annotations

import ipaddress
import re
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from cellctl.config.explain import KeyedError
from cellctl.profiler.params import ProfilerParams

Matrix4 = list[list[float]]
IDENTITY4: Matrix4 = [[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0],
                      [0.0, 0.0, 0.0, 1.0]]


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, strict=True)


class CellSection(_Section):
    name: str = Field("sim-cell", min_length=1, max_length=64, description="shown in logs and reports")


class LoggingSection(_Section):
    format: Literal["auto", "console", "json"] = Field(
        "auto", description="'auto' is console on a terminal, JSON lines otherwise"
    )
    level: Literal["debug", "info", "warning", "error"] = "info"


class MountSection(_Section):
    """Where the camera sits on the tool: T_tool_camera, the thesis's equation 3.1.

    The tool frame is the robot's TCP frame as the pose stream reports it (origin at the nozzle
    tip, z along the nozzle pointing out of it: down when the tool points down). The camera
    frame is the depth stream's: x along image columns, y along rows, z the optical axis. The
    rotation is extrinsic x, then y, then z, in degrees (scipy's "xyz"). The thesis's mount,
    101 mm beside the nozzle and 199 mm above its tip, looking straight down, is
    translation_mm [0, 101, -199] with rotation_deg [0, 0, 180] in this convention (its
    R_x(180) is between a world-aligned frame and the camera; a tool-down TCP frame is already
    turned over). `cellctl calibrate plane` then corrects what calipers cannot measure."""

    translation_mm: list[float] = Field(
        [0.0, 0.0, -95.0], min_length=3, max_length=3,
        description="camera origin in the tool frame, mm (the simulated mount: 95 mm above "
        "the nozzle tip, on its axis; why 95: docs/capture.md)")
    rotation_deg: list[float] = Field(
        [0.0, 0.0, 90.0], min_length=3, max_length=3,
        description="camera axes in the tool frame: extrinsic rotations about x, y, z, degrees "
        "(the simulated mount: 90, the stereo baseline along the simulated job's beads; why: "
        "docs/capture.md)")


class FakeCameraSection(_Section):
    """The simulated camera (`camera.driver: fake`): what it adds to the exact render."""

    noise_mm_at_100mm: float | None = Field(
        None, ge=0.0, le=10.0, description="depth noise RMS at 100 mm range, growing with range "
        "squared; null: the model's preset")
    edge_blur_px: float | None = Field(None, ge=0.0, le=10.0,
                                       description="smoothing across depth edges, px; null: preset")
    shadow_side: Literal["left", "right", "none"] | None = Field(
        None, description="side of a step the second viewpoint cannot see; null: preset")
    dropout: float | None = Field(None, ge=0.0, le=0.5,
                                  description="fraction of pixels with no depth; null: preset")
    drop_frames: float = Field(0.0, ge=0.0, le=0.9,
                               description="fraction of frames lost on the way (fault injection)")
    timestamp_jitter_ms: float = Field(0.1, ge=0.0, le=50.0,
                                       description="error of the frame's exposure stamp, RMS")
    realtime: bool = Field(True, description="pace frames at fps; false: as fast as rendered "
                           "(tests)")
    raster_mm: float = Field(0.1, gt=0.0, le=2.0, description="height-map cell of the scene")
    mount_error_mm: list[float] = Field(
        [0.0, 0.0, 0.0], min_length=3, max_length=3,
        description="where the simulated camera really sits, relative to camera.mount (a "
        "mount the calipers got wrong: what `cellctl calibrate plane` finds)")
    mount_error_deg: list[float] = Field(
        [0.0, 0.0, 0.0], min_length=3, max_length=3,
        description="and how it is really turned, extrinsic x, y, z in the camera frame")
    seed: int = Field(0, ge=0, description="noise seed: equal seeds give equal frames")
    render_process: bool = Field(False, description="render in a worker process (shared "
                                 "memory), so the simulation's ~7 ms a frame stays out of the "
                                 "daemon's process, as with a real camera; `cellctl simulate` "
                                 "turns it on")
    render_priority: Literal["normal", "idle"] = Field(
        "normal", description="the render worker's CPU priority: normal shares the CPU fairly "
        "(the camera keeps its frame rate on a busy machine); idle (SCHED_IDLE) renders only "
        "on time nothing else wants, so a benchmark that gives the daemon the machine measures "
        "the daemon and not the rendering (benchmarks/daemon_latency.py)")
    sensor: Literal["model", "stereo"] = Field(
        "model", description="model: the exact render through the sensor model (~3 ms a "
        "frame); stereo: both IR views rendered and matched by OpenCV's StereoSGBM (~13x the "
        "cost: benchmarks/stereo_camera.py); D405 only")
    stereo_block: Literal[5, 7] = Field(5, description="stereo: the matcher's block, px")
    stereo_near_m: float = Field(0.07, ge=0.07, le=1.0, description="stereo: the nearest depth "
                                 "the matcher searches (D405 min-Z 7 cm)")
    stereo_far_m: float = Field(0.20, gt=0.07, le=2.0, description="stereo: the farthest depth "
                                "the matcher searches (a wider range costs search time)")
    stereo_texture_mm: float = Field(0.4, ge=0.05, le=5.0, description="stereo: the surface "
                                     "texture's feature size (what the matcher matches)")
    stereo_ir_noise: float = Field(2.0, ge=0.0, le=50.0, description="stereo: IR image noise, "
                                   "grey levels RMS (of 255)")
    stereo_subpixel: Literal["refined", "sgbm"] = Field(
        "refined", description="stereo: the disparity below a pixel. refined: one "
        "Lucas-Kanade step on the matcher's block (0.05-0.08 px RMS on a plate, the D4xx's "
        "quoted sub-pixel figure); sgbm: the matcher's own parabola, which locks towards whole "
        "pixels (up to 0.2 px off, a different offset on every surface)")

    @model_validator(mode="after")
    def _stereo_range(self) -> FakeCameraSection:
        if not self.stereo_far_m > self.stereo_near_m:
            raise KeyedError(("camera", "fake", "stereo_far_m"), (
                f"stereo_far_m ({self.stereo_far_m:g}) must be above stereo_near_m "
                f"({self.stereo_near_m:g})"))
        return self


class RealSenseSection(_Section):
    """`camera.driver: realsense` only (docs/realsense.md)."""

    serial: str | None = Field(None, description="which camera, when several are connected")
    visual_preset: str | None = Field(None, description="e.g. high_accuracy, default")
    exposure_us: float | None = Field(None, gt=0.0, le=200000.0,
                                      description="manual exposure; null: auto exposure")
    laser_power: float | None = Field(None, ge=0.0, le=360.0,
                                      description="projector power (not on a D405: it has none)")
    emitter_enabled: bool | None = Field(None, description="projector on/off (not on a D405); "
                                         "null: the firmware's")
    global_time: bool = Field(True, description="stamp frames on the host clock (D400 series)")


class CameraSection(_Section):
    driver: Literal["fake", "realsense"] = Field(
        "fake", description="fake: the simulated camera; realsense: needs "
        "`pip install 'cellctl[realsense]'`")
    model: Literal["d405", "sr300"] = Field(
        "d405", description="the camera: its intrinsics (fake) or the product line expected "
        "(realsense)")
    width: int = Field(848, ge=16, le=4096, description="depth stream width, px")
    height: int = Field(480, ge=16, le=4096, description="depth stream height, px")
    fps: float = Field(90.0, gt=0.0, le=1000.0, description="depth frames per second")
    depth_units_m: float = Field(1e-4, gt=0.0, le=0.01,
                                 description="metres per depth unit (D405 default 0.1 mm)")
    read_timeout_s: float = Field(1.0, gt=0.0, le=30.0,
                                  description="no frame for this long is a camera fault")
    mount: MountSection = MountSection()
    fake: FakeCameraSection = FakeCameraSection()
    realsense: RealSenseSection = RealSenseSection()
    plane_correction: Matrix4 = Field(
        IDENTITY4,
        json_schema_extra={"allowed": "a 4x4 matrix: 4 lists of 4 numbers"},
        description="rigid 4x4 applied after T_world_camera so z=0 is the substrate "
        "(printed by `cellctl calibrate plane`)",
    )
    plate_tolerance_mm: float = Field(
        0.02, ge=0.0, le=5.0,
        description="layer 0's slices see the plate beside each bead; when their median is "
        "further than this from the plate the robot's path implies, CAMERA_PLATE_OFFSET says "
        "to run `cellctl calibrate plane` (the layer-to-layer correction reads every layer "
        "that much off). 0: not checked")

    @model_validator(mode="after")
    def _stereo_is_a_d405(self) -> CameraSection:
        if self.fake.sensor == "stereo" and self.model != "d405":
            raise KeyedError(("camera", "fake", "sensor"), (
                f"sensor: stereo models a passive stereo camera (the D405); camera.model "
                f"{self.model} is not one (the SR300 is coded light). Allowed: sensor: model "
                f"with camera.model {self.model}, or camera.model: d405"))
        return self

    @field_validator("plane_correction")
    @classmethod
    def _rigid(cls, value: Matrix4) -> Matrix4:
        if len(value) != 4 or any(len(row) != 4 for row in value):
            raise ValueError("must be 4 rows of 4 numbers")
        m = np.asarray(value, dtype=float)
        rot = m[:3, :3]
        if not np.allclose(m[3], [0, 0, 0, 1], atol=1e-6):
            raise ValueError("last row must be [0, 0, 0, 1]")
        if not np.allclose(rot @ rot.T, np.eye(3), atol=1e-4) or np.linalg.det(rot) < 0:
            raise ValueError("upper-left 3x3 must be a rotation (orthonormal, det +1)")
        return value


class CaptureSection(_Section):
    """Slices in world space: one at every mark of arc length along each bead, measured in a
    frame that sees it inside the window behind the nozzle (docs/capture.md)."""

    spacing_mm: float = Field(2.5, gt=0.0, le=100.0,
                              description="arc length between slice marks along a bead")
    behind_min_mm: float = Field(
        8.0, ge=0.0, le=500.0, description="a mark is measured once the nozzle is this far past "
        "it (clear of the nozzle, the bead settled)")
    behind_max_mm: float = Field(
        25.0, gt=0.0, le=1000.0, description="a mark the nozzle is further past than this, "
        "unmeasured, is a gap")
    end_clearance_mm: float = Field(
        4.0, ge=0.0, le=500.0, description="after a bead ends, its last marks (closer than "
        "behind_min_mm to the end) are measured once the nozzle tip is this far from them, "
        "lifting counts")
    max_tool_speed_mm_s: float = Field(
        100.0, gt=0.0, le=2000.0, description="fastest bead speed the cell prints at; the window "
        "must hold a frame period of travel at it")
    pose_wait_s: float = Field(
        0.05, gt=0.0, le=1.0, description="how long a frame waits for the pose stream to cover "
        "its exposure before it is dropped")

    @model_validator(mode="after")
    def _window(self) -> CaptureSection:
        if self.behind_max_mm <= self.behind_min_mm:
            raise ValueError(f"behind_max_mm ({self.behind_max_mm:g}) must be above "
                             f"behind_min_mm ({self.behind_min_mm:g})")
        return self


class _ListenerSection(_Section):
    """A section that listens on `listen_host` for callers in `allow` (the robot link, EGM)."""

    @field_validator("listen_host", check_fields=False)
    @classmethod
    def _host(cls, value: str) -> str:
        ipaddress.ip_address(value)  # raises ValueError naming the problem
        return value

    @field_validator("allow", check_fields=False)
    @classmethod
    def _networks(cls, value: list[str]) -> list[str]:
        for entry in value:
            ipaddress.ip_network(entry, strict=False)
        return value


class EgmSection(_ListenerSection):
    """`robot.egm`: the controller's measured pose by ABB EGM position streaming (option
    689-1), UDP, instead of the socket link's poses (rapid/README.md). Off by default."""

    enabled: bool = Field(False, description="listen for EGM datagrams (EgmRobot) from the "
                          "controller; the socket link stays for job events, holds and faults")
    listen_host: str = Field("127.0.0.1", description="address the daemon listens on for EGM "
                             "(the cell PC's robot-side interface; 0.0.0.0 for all)")
    port: int = Field(6510, ge=0, le=65535, description="UDP port: the UdpUc transmission "
                      "protocol's remote port on the controller (0: any free port, for tests)")
    allow: list[str] = Field(
        ["127.0.0.1"], min_length=1, description="controller addresses or networks (CIDR) "
        "whose datagrams are used; any other sender's are counted, dropped and faulted")
    stale_s: float = Field(0.1, gt=0.0, le=10.0, description="no EGM pose for this long: the "
                           "stream is stale (a fault) and the socket link's poses are used")


class RobotSection(_ListenerSection):
    """The robot link: the IRC5 calls in over TCP (the daemon is the server)."""

    listen_host: str = Field(
        "127.0.0.1", description="address the daemon listens on for the robot (the cell PC's "
        "robot-side interface; 0.0.0.0 for all)")
    listen_port: int = Field(5115, ge=0, le=65535,
                             description="TCP port the robot connects to (0: any free port, for tests)")
    allow: list[str] = Field(
        ["127.0.0.1"], min_length=1,
        description="robot addresses or networks (CIDR) allowed to connect; any other caller "
        "is refused and logged as a fault")
    hello_timeout_s: float = Field(2.0, gt=0.0, le=60.0,
                                   description="time a new connection has to say HELLO")
    receive_timeout_s: float = Field(
        1.5, gt=0.0, le=60.0, description="no frame for this long and the session is dropped "
        "as stalled (the robot reconnects)")
    heartbeat_s: float = Field(0.25, ge=0.1, le=10.0,
                               description="period of the daemon's heartbeat to the robot")
    max_frame_rate_hz: float = Field(
        5000.0, gt=0.0, le=1e6, description="a robot sending faster than this is flooding: fault, "
        "session closed")
    gap_s: float = Field(0.05, gt=0.0, le=10.0,
                         description="a pause in the pose stream longer than this counts as a gap")
    history_s: float = Field(30.0, gt=0.0, le=3600.0,
                             description="pose history kept for lookups by exposure time")
    record: str | None = Field(
        None, description="`cellctl run` appends every message from the robot to this "
        "JSON-lines file")
    egm: EgmSection = EgmSection()


class ActuatorSection(_Section):
    """The flow actuator: a valve's pressure regulator, a dispenser, a CMT power source's wire
    feed. The setpoint goes out as counts = offset_counts + value * counts_per_unit in one
    16-bit holding register (Modbus), or as the dispenser's own command (Ultimus)."""

    # `register` is the key; the attribute is register_ (BaseModel's ABC has a `register`)
    model_config = ConfigDict(extra="forbid", frozen=True, strict=True, populate_by_name=True)

    driver: Literal["fake", "modbus-tcp", "modbus-rtu", "ultimus"] = Field(
        "fake", description="fake: the simulated valve in-process; modbus-tcp / modbus-rtu: an "
        "analog output behind a Modbus I/O module or power source; ultimus: Nordson EFD RS-232")
    host: str = Field("127.0.0.1", description="modbus-tcp: the device's address")
    port: int = Field(5020, ge=1, le=65535, description="modbus-tcp: TCP port (502 on most "
                      "devices; 5020 is what `cellctl fake valve` listens on by default)")
    device: str = Field("/dev/ttyUSB0", description="modbus-rtu / ultimus: the serial port")
    baudrate: int = Field(19200, ge=300, le=921600, description="modbus-rtu / ultimus: baud "
                          "(the Ultimus's factory setting is 115200)")
    parity: Literal["N", "E", "O"] = Field("E", description="modbus-rtu: parity (Modbus: even)")
    stopbits: Literal[1, 2] = Field(1, description="modbus-rtu: stop bits")
    unit_id: int = Field(1, ge=0, le=247, description="Modbus device (slave) id")
    register_: int = Field(0, ge=0, le=65535, alias="register",
                           description="0-based holding register of the setpoint")
    counts_per_unit: float = Field(
        1000.0, description="register counts per unit of the setpoint (e.g. 0-10 bar on "
        "0-10000 counts: 1000)")
    offset_counts: float = Field(0.0, description="register counts at a setpoint of 0")
    signed: bool = Field(False, description="the register holds a signed 16-bit value")
    min: float = Field(0.0, description="lowest setpoint ever written, in `unit`")
    max: float = Field(6.0, description="highest setpoint ever written, in `unit`")
    safe_value: float = Field(0.0, description="written on a fault, a stale measurement, a lost "
                              "robot link or a stop")
    unit: str = Field("bar", min_length=1, max_length=16, description="engineering unit (bar, "
                      "psi, m/min...)")
    timeout_s: float = Field(0.5, gt=0.0, le=10.0, description="one request's answer time")
    retries: int = Field(1, ge=0, le=5, description="resends after a timeout or a refused reply")
    heartbeat_register: int | None = Field(
        None, ge=0, le=65535, description="Modbus: a register written with a counter every "
        "heartbeat_s; the device's watchdog drops to its safe output when it stops changing")
    heartbeat_s: float = Field(0.2, gt=0.0, le=10.0, description="period of the heartbeat write")
    lag_s: float = Field(0.15, ge=0.0, le=10.0, description="the actuator's first-order time "
                         "constant (valve and hose), for the controller's lag compensation")
    dead_time_s: float = Field(0.05, ge=0.0, le=10.0, description="flow's transport delay from "
                               "the valve to the nozzle")


class StoreSection(_Section):
    """The run database (docs/store.md)."""

    path: str = Field("cellctl-runs.sqlite", min_length=1, description="the cell's SQLite "
                      "database; relative paths are from the daemon's working directory (the "
                      "service's state directory)")
    durable: bool = Field(False, description="fsync every slice (synchronous=FULL): a power "
                          "cut loses nothing either, at a few ms per slice")


class ControlSection(_Section):
    """Flow control in the daemon (docs/control.md). The controller's plant model (valve lag,
    transport delay) is in `actuator`; this is what it does with it."""

    enabled: bool = Field(True, description="false: feedforward only, the measurements are "
                          "kept but do not correct the flow (open loop)")
    nominal_speed_mm_s: float = Field(
        25.0, gt=0.0, le=1000.0, description="the tool speed the print program's nominal_flow "
        "(BEAD_START) is meant for; with the target area it gives the process gain the "
        "feedforward starts from, which the feedback then learns")
    rate_hz: float = Field(100.0, ge=10.0, le=1000.0, description="controller ticks per second "
                           "(a usable slice also ticks it at once)")
    stale_slices: int = Field(8, ge=2, le=1000, description="no usable slice for this many "
                              "marks of travel while laying: CONTROL_STALE, the safe value")
    stale_min_s: float = Field(1.0, gt=0.0, le=60.0, description="never stale sooner than "
                               "this, however slow the tool")
    slew_per_s: float = Field(50.0, gt=0.0, description="the largest setpoint change per "
                              "second, in the actuator's unit: what the valve is asked to "
                              "follow")
    start_wait: bool = Field(True, description="hold the robot at each bead's start "
                             "(it waits for BEAD_GO after BEAD_START) until the valve model "
                             "says the flow is up at the nozzle; false: BEAD_GO at once")
    start_ready: float = Field(0.9, ge=0.1, le=1.0, description="the share of the bead's "
                               "flow at the nozzle (valve model) at which BEAD_GO goes")
    start_max_wait_s: float = Field(0.5, gt=0.0, le=0.9, description="BEAD_GO goes this long "
                                    "after BEAD_START at the latest (CONTROL_START_LATE); "
                                    "below the robot's own 1 s (GO_WAIT_S)")
    start_go_lead_s: float = Field(0.01, ge=0.0, le=0.1, description="the robot's reaction "
                                   "to BEAD_GO (a link cycle, its WaitUntil poll): the flow "
                                   "is judged this far ahead")
    retract_s: float = Field(0.0, ge=0.0, le=5.0, description="after each BEAD_END, hold "
                             "control.retract_level this long, then the safe value: a "
                             "suck-back for devices that have one (0: off)")
    retract_level: float = Field(0.0, description="the setpoint of the retract, in the "
                                 "actuator's unit, within actuator.min..max")
    plan_ahead: bool = Field(True, description="with the job's plan (control.plan_job, or "
                             "the simulated cell's own job), the feedforward reads the speed "
                             "planned ahead of the tool; false: the measured speed's trend")
    plan_job: str | None = Field(None, description="the job file the robot's program runs "
                                 "(config/jobs/*.yaml): the feedforward then reads the speed "
                                 "planned a dead time and a lag ahead of the tool (corners) "
                                 "instead of the measured speed's trend (control/speed_plan.py); "
                                 "null: the trend")
    layer_to_layer: bool = Field(True, description="iterative learning on height: a low "
                                 "spot in layer n raises the flow over it in layer n+1")
    layer_from_map: bool = Field(True, description="with the as-built map on "
                                 "(asbuilt.enabled) and a planned job (control.plan_job), "
                                 "read the layer-to-layer factor from the map of the layer "
                                 "below, across each bead's lane, instead of from the slices' "
                                 "crests (docs/asbuilt.md, the next layer)")
    map_under_weight: float = Field(1.0, ge=1.0, le=10.0, description="in the next layer's "
                                    "factor from the map, how much more a millimetre below "
                                    "the design counts than one above it: 1 makes the layer's "
                                    "top nearest the design; a part printed with stock to "
                                    "machine off (overfill is cut, underfill is scrap) wants "
                                    "2-4, which fills grooves at the cost of overfill")
    own_area: bool = Field(True, description="beside a neighbour, learn from the bead's own "
                           "section (the surface after it minus the previous bead's "
                           "measurement of the surface before) instead of the profiler's area, "
                           "which counts the neighbour's flank (docs/control.md, fill)")
    fill_correction: bool = Field(True, description="beside the bead laid before, change "
                                  "the section where the bead being laid lies further from it "
                                  "than planned (a gap) or closer (crowding), by the strip of "
                                  "layer that differs (docs/control.md, fill)")
    fill_pitch_mm: float | None = Field(None, gt=0.0, le=1000.0, description="the planned "
                                        "distance between neighbouring beads; null: learned "
                                        "from the first beads laid beside a neighbour")
    fill_max_scale: float = Field(1.6, ge=1.0, le=3.0, description="the most the fill "
                                  "correction widens a bead's section (a wider gap closes over "
                                  "the layers above, not in one bead)")


class ServiceSection(_Section):
    """The daemon as a service (systemd/cellctl.service, docs/service.md)."""

    control_socket: str = Field(
        "cellctl.sock", min_length=1, description="the local control socket `cellctl status` "
        "asks (a Unix socket, mode 0660: no network exposure); relative paths are from the "
        "daemon's working directory")


class AsbuiltSection(_Section):
    """`asbuilt`: every depth frame fused into a height map per layer (docs/asbuilt.md)."""

    enabled: bool = Field(False, description="fuse every frame into the layer's height map "
                          "(a worker process); the maps go to the run store at the end")
    cell_mm: float = Field(0.5, ge=0.05, le=5.0, description="grid cell, mm")
    extent_mm: float = Field(500.0, ge=10.0, le=5000.0,
                             description="the grid's side, mm, centred where the job began")
    stride: int = Field(1, ge=1, le=8, description="every stride-th pixel of a frame (2 "
                        "aliases on a 0.5 mm grid: benchmarks/asbuilt_map.py)")
    average_frames: int = Field(20, ge=1, le=1000, description="a cell averages its last "
                                "this many looks (a bead laid on it replaces what was below)")
    edge_slope: float | None = Field(2.0, gt=0.0, le=20.0, description="a pixel whose depth "
                                     "differs from both neighbours of a row or a column by "
                                     "more than this x its footprint hangs across a drop the "
                                     "camera blurs, and weighs edge_weight (null: every pixel "
                                     "weighs 1)")
    edge_weight: float = Field(0.05, ge=0.0, le=1.0, description="the weight of a pixel that "
                               "hangs off its neighbours (0: left out; a cell only such "
                               "pixels see then stays unseen)")
    still_mm: float = Field(0.3, ge=0.0, le=50.0, description="a camera that has moved less "
                            "than this (and turned less than still_deg) since the last frame "
                            "that did sends the same view: its frame weighs still_weight")
    still_deg: float = Field(0.5, ge=0.0, le=30.0, description="see still_mm, degrees")
    still_weight: float = Field(0.1, ge=0.0, le=1.0, description="the weight of a frame from "
                                "a still camera (the robot waiting at a bead's end, between "
                                "layers): 1 lets one view fill the average")
    margin_mm: float = Field(15.0, ge=0.0, le=500.0, description="frames are fused within "
                             "this of the paths laid so far (not the whole plate)")
    tolerance_mm: float = Field(0.3, gt=0.0, le=20.0, description="as built minus planned "
                                "beyond this is out of tolerance")
    design_job: str | None = Field(None, description="the job file of the part as designed, "
                                   "for the planned surface (default: control.plan_job)")
    worker: bool = Field(True, description="fuse in a worker process (the daemon's loop only "
                         "crops and sends); false: in the loop, after the control step")
    worker_cpus: list[int] | None = Field(None, description="CPUs the worker runs on (null: "
                                          "the daemon's); give it a core of its own")


class MqttSection(_Section):
    """`mqtt`: the cell's state, slices, faults and layer summaries published to a broker
    (docs/plant.md). Off by default; it never holds up the capture path or the control."""

    enabled: bool = Field(False, description="publish to the broker at host:port")
    host: str = Field("localhost", min_length=1, description="the broker's host name or address")
    port: int = Field(1883, ge=1, le=65535, description="the broker's port (8883 with TLS)")
    prefix: str | None = Field(None, min_length=1, description="the topics' prefix (default "
                               "cellctl/<cell.name>); no wildcards (+, #)")
    client_id: str | None = Field(None, min_length=1, max_length=64, description="the MQTT "
                                  "client id (default cellctl-<cell.name>)")
    username: str | None = Field(None, min_length=1, description="broker user (with password)")
    password_file: str | None = Field(None, min_length=1, description="a file holding the "
                                      "password (kept out of the configuration)")
    tls_ca: str | None = Field(None, min_length=1, description="CA certificate file: TLS on; "
                               "the broker's certificate is checked against it")
    tls_cert: str | None = Field(None, min_length=1, description="client certificate file "
                                 "(with tls_key): the broker may authenticate the cell by it")
    tls_key: str | None = Field(None, min_length=1, description="the client certificate's key")
    keepalive_s: int = Field(30, ge=5, le=3600, description="MQTT keep-alive interval")
    buffer: int = Field(20000, ge=10, le=10_000_000, description="messages kept while the "
                        "broker is away; beyond it the oldest are dropped (MQTT_DROPPED)")
    state_every_s: float = Field(1.0, ge=0.1, le=3600.0, description="the retained state is "
                                 "published on every job event and at least this often")
    reconnect_s: float = Field(1.0, ge=0.05, le=60.0, description="wait between reconnection "
                               "attempts")

    @field_validator("prefix")
    @classmethod
    def _no_wildcards(cls, v: str | None) -> str | None:
        if v is not None and (set(v) & {"+", "#"} or v.startswith("/") or v.endswith("/")):
            raise ValueError(f"prefix {v!r}: no + or # and no leading or trailing /; e.g. "
                             f"plant/hall2/cellctl")
        return v


class FleetSection(_Section):
    """`fleet`: the fleet's PostgreSQL that `cellctl sync` pushes this cell's runs to
    (docs/plant.md)."""

    postgres: str | None = Field(None, min_length=1, description="libpq connection string "
                                 "or URI, e.g. postgresql://cellctl@fleet-db/fleet (the "
                                 "password in ~/.pgpass or PGPASSFILE, not here)")
    every_s: float = Field(5.0, ge=0.5, le=3600.0, description="`cellctl sync --follow`: "
                           "between syncs")


class OpcUaSection(_Section):
    """`opcua`: an OPC UA server in the daemon after OPC UA for Machinery's basics (OPC
    40001-1): identification, MachineryItemState, the live state, faults as events
    (docs/plant.md). Off by default; it runs in its own thread and never holds up the capture
    path or the control."""

    enabled: bool = Field(False, description="serve OPC UA at endpoint")
    endpoint: str = Field("opc.tcp://127.0.0.1:4840/cellctl", description="opc.tcp://HOST:PORT"
                          "/PATH; anonymous access is served only on a loopback host")
    users_file: str | None = Field(None, min_length=1, description="user:hash lines made by "
                                   "`cellctl opcua-user`: username/password login, no anonymous")
    certificate: str | None = Field(None, min_length=1, description="the server's certificate "
                                    "(DER or PEM): Basic256Sha256 Sign and SignAndEncrypt on")
    private_key: str | None = Field(None, min_length=1, description="the certificate's key")
    trusted_clients: str | None = Field(None, min_length=1, description="a directory of the "
                                        "client certificates that may open a secure channel")
    manufacturer: str = Field("cellctl", min_length=1, description="MachineIdentification's "
                              "Manufacturer")
    model: str = Field("cellctl additive manufacturing cell", min_length=1,
                       description="MachineIdentification's Model")
    serial_number: str | None = Field(None, min_length=1, description="MachineIdentification's "
                                      "SerialNumber (default cell.name)")
    year_of_construction: int | None = Field(None, ge=1950, le=2200,
                                             description="MachineIdentification's")
    update_s: float = Field(0.1, ge=0.02, le=5.0, description="the live values are refreshed "
                            "this often (job events at once)")
    start_timeout_s: float = Field(30.0, ge=1.0, le=300.0, description="the server's start-up "
                                   "(its address space takes a few seconds to build)")

    @field_validator("endpoint")
    @classmethod
    def _opc_tcp(cls, v: str) -> str:
        opcua_host(v)
        return v


def opcua_host(endpoint: str) -> str:
    """The host of an opc.tcp:// endpoint; ValueError naming what is wrong otherwise."""
    m = re.fullmatch(r"opc\.tcp://(\[[0-9A-Fa-f:.]+\]|[A-Za-z0-9_.-]+):(\d{1,5})(/[^\s]*)?",
                     endpoint)
    if m is None or not 1 <= int(m.group(2)) <= 65535:
        raise ValueError(f"endpoint {endpoint!r}: give opc.tcp://HOST:PORT/PATH, e.g. "
                         f"opc.tcp://127.0.0.1:4840/cellctl")
    return m.group(1).strip("[]")


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


class Settings(_Section):
    cell: CellSection = CellSection()
    logging: LoggingSection = LoggingSection()
    profiler: ProfilerParams = ProfilerParams()
    camera: CameraSection = CameraSection()
    capture: CaptureSection = CaptureSection()
    robot: RobotSection = RobotSection()
    actuator: ActuatorSection = ActuatorSection()
    store: StoreSection = StoreSection()
    control: ControlSection = ControlSection()
    service: ServiceSection = ServiceSection()
    asbuilt: AsbuiltSection = AsbuiltSection()
    mqtt: MqttSection = MqttSection()
    fleet: FleetSection = FleetSection()
    opcua: OpcUaSection = OpcUaSection()

    @model_validator(mode="after")
    def _actuator_bounds(self) -> Settings:
        """The setpoint range must fit the register, and the safe value lie inside it."""
        a = self.actuator
        if not a.min < a.max:
            raise KeyedError(("actuator", "max"), f"max ({a.max:g}) must be above min "
                             f"({a.min:g})")
        if not a.min <= a.safe_value <= a.max:
            raise KeyedError(("actuator", "safe_value"), f"safe_value ({a.safe_value:g}) must "
                             f"lie within min..max ({a.min:g}..{a.max:g})")
        r = self.control.retract_level
        if self.control.retract_s > 0 and not a.min <= r <= a.max:
            raise KeyedError(("control", "retract_level"), f"retract_level ({r:g}) must lie "
                             f"within actuator.min..max ({a.min:g}..{a.max:g})")
        if a.counts_per_unit == 0:
            raise KeyedError(("actuator", "counts_per_unit"), "counts_per_unit must not be 0")
        if a.driver in ("modbus-tcp", "modbus-rtu"):
            lo, hi = (-32768, 32767) if a.signed else (0, 65535)
            for name, value in (("min", a.min), ("max", a.max)):
                counts = a.offset_counts + value * a.counts_per_unit
                if not lo <= counts <= hi:
                    raise KeyedError(("actuator", name), (
                        f"{name} = {value:g} {a.unit} is {counts:g} counts, outside the "
                        f"register's {lo}..{hi}: check counts_per_unit and offset_counts"))
        return self

    @model_validator(mode="after")
    def _mqtt_pairs(self) -> Settings:
        """Credentials and a client certificate come in pairs; a certificate needs TLS."""
        m = self.mqtt
        if (m.username is None) != (m.password_file is None):
            raise KeyedError(("mqtt", "password_file"), "username and password_file go "
                             "together; give both, or neither for a broker without passwords")
        if (m.tls_cert is None) != (m.tls_key is None):
            raise KeyedError(("mqtt", "tls_key"), "tls_cert and tls_key go together")
        if m.tls_cert is not None and m.tls_ca is None:
            raise KeyedError(("mqtt", "tls_ca"), "a client certificate needs TLS: give tls_ca")
        return self

    @model_validator(mode="after")
    def _opcua_access(self) -> Settings:
        """Anonymous access only on localhost: a remote endpoint needs users or certificates,
        and a password never crosses the network in the clear."""
        o = self.opcua
        if (o.certificate is None) != (o.private_key is None):
            raise KeyedError(("opcua", "private_key"), "certificate and private_key go together")
        if o.trusted_clients is not None and o.certificate is None:
            raise KeyedError(("opcua", "trusted_clients"), "trusted client certificates need "
                             "the server's own: give certificate and private_key")
        if is_loopback(opcua_host(o.endpoint)):
            return self
        if o.certificate is None:
            raise KeyedError(("opcua", "endpoint"), (
                f"{o.endpoint} is not a loopback address: anonymous access is served only on "
                f"localhost, and a password would cross the network in the clear; give "
                f"certificate and private_key (with users_file or trusted_clients), or serve "
                f"on opc.tcp://127.0.0.1:PORT"))
        if o.users_file is None and o.trusted_clients is None:
            raise KeyedError(("opcua", "trusted_clients"), (
                f"{o.endpoint} is not a loopback address: without users_file, give the client "
                f"certificates it accepts (trusted_clients)"))
        return self

    @model_validator(mode="after")
    def _window_holds_a_frame(self) -> Settings:
        """Every mark must fall inside the window in at least one frame at top speed."""
        cap, cam = self.capture, self.camera
        window = cap.behind_max_mm - cap.behind_min_mm
        per_frame = cap.max_tool_speed_mm_s / cam.fps
        if window < per_frame:
            raise KeyedError(
                ("capture", "behind_max_mm"),
                f"the capture window {cap.behind_min_mm:g}..{cap.behind_max_mm:g} mm "
                f"({window:g} mm) is shorter than one frame period of travel at top speed "
                f"({cap.max_tool_speed_mm_s:g} mm/s / {cam.fps:g} fps = {per_frame:.2f} mm): "
                f"marks would be missed. Allowed: behind_max_mm - behind_min_mm >= "
                f"{per_frame:.2f}; lengthen the window, raise camera.fps or lower "
                f"capture.max_tool_speed_mm_s")
        return self
