"""The simulated cell's other machines in a process of their own: the fake IRC5, the fake
valve, the process that lays the beads, and the fake camera that sees them.

In a real cell the robot controller, the valve and the camera are other computers; the
daemon's process carries only the daemon. Run in the daemon's process, the simulation shared
its GIL and its two cores: the valve's answer to a write waited for the scene's painting, the
profiler was preempted by the process model, and the daemon's latency measured the
simulation (docs/service.md). So the cell runs here, spawned, and meets the daemon only where
a real cell does: TCP to the robot link, Modbus TCP to the valve, and finished depth frames
(devices/frame_ring.py; the frames are rendered in a further worker, devices/render_worker.py,
so the valve here answers at once).

`CellPeers` is the daemon's side: spawn it, `await start()` (the valve's port and the camera
are then known), `start_robot(port)` once the daemon listens, poll `robot_done`, and `finish`
for what was laid (the truth the run is scored against).
"""

from __future__ import annotations

import asyncio
import contextlib
import multiprocessing as mp
import os
import signal
import sys
import threading
import time
from dataclasses import dataclass
from multiprocessing.connection import Connection
from typing import Any

from cellctl.aio import cancel_and_wait
from cellctl.config.schema import Settings
from cellctl.link.motion import Trajectory
from cellctl.log import configure_logging, get_logger
from cellctl.physics.process import BeadRecord, ProcessSim
from devices.frame_ring import FrameRing, RingCamera, RingWriter

log = get_logger("cellctl.simulate")

START_TIMEOUT_S = 90.0  # to its first sign of life: a spawned interpreter importing numpy, OpenCV
# Once its loop runs it beats; the daemon's side waits as long as it does, within two limits
# that only a hung process reaches, however slow or busy the machine:
STALL_S = 30.0  # no beat for this long: the cell's loop is blocked
PHASE_LIMIT_S = 120.0  # one phase of its start or its finish, beating but going nowhere
BEAT_S = 0.05
# the process's time step: 0.1 mm of travel at 25 mm/s, finer than the 0.5 mm the score
# samples
PROCESS_STEP_S = 0.004


class CellProcessError(RuntimeError):
    """The simulated cell's process failed to start or to answer; the message says which, and
    what the process was doing then."""


class CellStatus:
    """What the cell's process shows the daemon's side without a message: how far the job
    is, a beat from its loop, and the phase it is in (a hang names it)."""

    def __init__(self, ctx) -> None:
        self.progress = ctx.Value("d", 0.0, lock=False)
        self.beat = ctx.Value("Q", 0, lock=False)
        self._phase = ctx.Array("c", 96, lock=False)

    @property
    def phase(self) -> str:
        return self._phase.value.decode(errors="replace") or "starting its interpreter"

    def enter(self, phase: str) -> None:
        self._phase.value = phase.encode()[:95]


@dataclass
class CellOutcome:
    """What the process laid, and how long the valve held the safe value while laying."""

    beads: dict[int, BeadRecord]
    safe_while_laying_s: float


class CellPeers:
    """The simulated cell's process, seen from the daemon's. See the module docstring."""

    def __init__(self, settings: Settings, scenario: str, *, time_scale: float = 1.0,
                 cpus: set[int] | None = None) -> None:
        """`cpus`: the CPUs the cell's processes may use (None: any), so that a benchmark
        can leave the daemon a core of its own, as a cell PC does (the robot, the valve and
        the camera are other machines there)."""
        if cpus is not None and not (cpus and cpus <= set(range(os.cpu_count() or 1))):
            raise ValueError(f"cpus {sorted(cpus)}: allowed a non-empty set of this machine's "
                             f"CPUs 0..{(os.cpu_count() or 1) - 1}")
        cam = settings.camera
        self._ring = FrameRing((cam.height, cam.width))
        ctx = mp.get_context("spawn")  # not fork: the daemon's process has threads
        self._ctl, ctl_child = ctx.Pipe()
        self._frames, frames_child = ctx.Pipe()
        self.status = CellStatus(ctx)
        spec = {"settings": settings.model_dump(mode="json", by_alias=True),
                "scenario": scenario, "time_scale": time_scale, "ring": self._ring.name,
                "cpus": None if cpus is None else sorted(cpus)}
        # not a daemonic process: it starts the camera's render worker; `close` ends it
        self._proc = ctx.Process(target=_serve, args=(ctl_child, frames_child, self.status, spec),
                                 name="sim-cell")
        self._proc.start()
        ctl_child.close()
        frames_child.close()
        self.valve_port: int | None = None
        self.camera: RingCamera | None = None
        self._robot_done = False
        self.exitcode: int | None = None  # the process's, once closed

    async def start(self) -> None:
        """Wait for the valve to listen and the camera to be ready."""
        reply = await self._receive("start")
        _, self.valve_port, info = reply
        self.camera = RingCamera(info, self._ring, self._frames)

    def start_robot(self, port: int, egm_port: int | None = None) -> None:
        """The robot starts the job, calling the daemon's link on `port` (and streaming EGM
        to `egm_port`, when the daemon listens for it: robot.egm.enabled)."""
        self._ctl.send(("robot", port, egm_port))

    @property
    def progress(self) -> float:
        """How far through the job the program is, 0..1."""
        return float(self.status.progress.value)

    def robot_done(self) -> bool:
        """True once the robot has run the job through."""
        if not self._robot_done:
            self._take("run the job")  # the cell sends nothing else while the job runs
        return self._robot_done

    async def finish(self) -> CellOutcome:
        """Stop the peers (the valve last: the daemon has written its safe value by now) and
        return what was laid."""
        with contextlib.suppress(OSError):  # a dead process: said by _receive, with its phase
            self._ctl.send(("stop",))
        while True:
            reply = await self._receive("finish")
            if reply[0] == "result":
                return CellOutcome(reply[1], reply[2])

    async def _receive(self, what: str) -> tuple:
        """The next message, waited for as long as the process shows life (see STALL_S and
        PHASE_LIMIT_S); a message already waiting is taken whatever the clock says."""
        status = self.status
        beat, phase = status.beat.value, status.phase
        beat_at = phase_at = time.monotonic()
        while True:
            message = self._take(what)
            if message is not None:
                return message
            now = time.monotonic()
            if status.beat.value != beat:
                beat, beat_at = status.beat.value, now
            if status.phase != phase:
                phase, phase_at = status.phase, now
            silent = START_TIMEOUT_S if beat == 0 else STALL_S
            if now - beat_at > silent:
                self._hung(what, f"no sign of life from it for {silent:g} s")
            if now - phase_at > PHASE_LIMIT_S:
                self._hung(what, f"it has been at that for {PHASE_LIMIT_S:g} s")
            await asyncio.sleep(0.01)

    def _hung(self, what: str, why: str) -> None:
        """Raise for a process that stopped answering, after it wrote its threads' stacks."""
        with contextlib.suppress(OSError, ValueError):
            os.kill(self._proc.pid, signal.SIGUSR1)  # _write_stacks, registered in _serve
            time.sleep(0.2)
        raise CellProcessError(f"the simulated cell's process did not {what}: it was "
                               f"{self.status.phase} and {why} (its threads' stacks are on "
                               f"stderr)")

    def _take(self, what: str) -> tuple | None:
        """The next message waiting, if any. A "robot_done" is noted and passed over; an
        error, or the process gone, raises naming `what` it was doing."""
        try:
            while self._ctl.poll(0):
                message = self._ctl.recv()
                if message[0] == "error":
                    raise CellProcessError(f"the simulated cell failed to {what}: {message[1]}")
                if message[0] != "robot_done":
                    return message
                self._robot_done = True
        except (EOFError, OSError):
            pass  # it closed its end, or died (a reset pipe): gone, said below
        if not self._proc.is_alive():
            raise CellProcessError(f"the simulated cell's process died before it could {what}, "
                                   f"while {self.status.phase} (exit code {self._proc.exitcode}; "
                                   f"its error is on stderr)")
        return None

    def close(self) -> None:
        """End the process (killed if it will not stop) and free the pipes and the ring."""
        if self._proc.is_alive():
            with contextlib.suppress(OSError):
                self._ctl.send(("stop",))
            self._proc.join(10.0)
            if self._proc.is_alive():
                self._proc.kill()
                self._proc.join(5.0)
        self.exitcode = self._proc.exitcode
        self._proc.close()
        self._ctl.close()
        self._frames.close()
        self._ring.close()


# --- the cell's side -------------------------------------------------------------------------

def _write_stacks(signum: int, frame: Any) -> None:
    """Every thread's stack on stderr: the daemon's side asks on a hang (SIGUSR1). A Python
    handler, run by the main thread between bytecodes (a blocking call returns EINTR for it),
    not faulthandler's: its C handler walks the other threads' frames while they run, and
    took the process down with a SIGSEGV once (CI, test_a_cell_that_hangs_says_...)."""
    import traceback

    names = {t.ident: t.name for t in threading.enumerate()}
    out = ["the simulated cell's threads, each stack most recent call last:"]
    for ident, top in sys._current_frames().items():
        out.append(f"thread {names.get(ident, ident)}:")
        out.extend(line.rstrip("\n") for line in traceback.format_stack(top))
    # a hang in the loop shows its thread idle in select: what each task awaits is the news.
    # The handler runs in the loop's own thread, between bytecodes, so the loop is running.
    try:
        tasks = asyncio.all_tasks()
    except RuntimeError:  # before the loop starts, or after it ends
        tasks = set()
    out.append(f"the cell's asyncio tasks ({len(tasks)}), each where it waits:")
    for task in sorted(tasks, key=lambda t: t.get_name()):
        out.append(f"task {task.get_name()}:")
        for frame in task.get_stack():
            out.extend(line.rstrip("\n") for line in traceback.format_stack(frame, limit=1))
    print("\n".join(out), file=sys.stderr, flush=True)


def _serve(ctl: Connection, frames: Connection, status: CellStatus, spec: dict[str, Any]) -> None:
    signal.signal(signal.SIGUSR1, _write_stacks)
    status.enter("loading the settings")
    if spec["cpus"]:  # before any thread: they, and the render worker, inherit it
        os.sched_setaffinity(0, spec["cpus"])
    settings = Settings.model_validate(spec["settings"])
    configure_logging(settings.logging.format, settings.logging.level)
    ring = FrameRing((settings.camera.height, settings.camera.width), name=spec["ring"])
    try:
        asyncio.run(_cell(ctl, frames, status, settings, spec["scenario"],
                          spec["time_scale"], ring))
    except (EOFError, BrokenPipeError, KeyboardInterrupt):
        pass  # the daemon's side went away
    except Exception as exc:
        with contextlib.suppress(OSError):
            ctl.send(("error", f"{type(exc).__name__}: {exc}"))
        raise
    finally:
        ring.close()
        ctl.close()
        frames.close()


@dataclass
class ValveWatch:
    """How long the valve held its safe value while the tool was laying a bead."""

    safe_value: float
    safe_while_laying_s: float = 0.0


async def _beat(status: CellStatus) -> None:
    while True:
        status.beat.value += 1
        await asyncio.sleep(BEAT_S)


async def _cell(ctl: Connection, frames: Connection, status: CellStatus, settings: Settings,
                scenario: str, time_scale: float, ring: FrameRing) -> None:
    beat = asyncio.create_task(_beat(status), name="beat")
    try:
        await _run(ctl, frames, status, settings, scenario, time_scale, ring)
    finally:
        beat.cancel()


async def _run(ctl: Connection, frames: Connection, status: CellStatus, settings: Settings,
               scenario: str, time_scale: float, ring: FrameRing) -> None:
    status.enter("importing the simulation")
    from cellctl.physics.scene import TrajectoryScene
    from cellctl.sim.scenarios import scenario_process, scenario_trajectory
    from devices.fake_camera import FakeDepthCamera, footprint_margin_mm
    from devices.fake_egm import FakeEgmConfig
    from devices.fake_irc5 import FakeIRC5, FakeRobotConfig
    from devices.fake_valve import FakeValve

    status.enter("planning the job and starting the valve's Modbus server")
    traj = scenario_trajectory(scenario)
    t0, t1 = float(traj.t[0]), float(traj.t[-1])
    valve = FakeValve(settings.actuator, port=0)
    await valve.start()
    process = scenario_process(settings, scenario, traj)
    scene = TrajectoryScene(traj, raster_mm=settings.camera.fake.raster_mm,
                            margin_mm=footprint_margin_mm(settings.camera),
                            bead_size=process.bead_size)
    robot: FakeIRC5 | None = None
    camera = FakeDepthCamera(settings.camera, scene,
                             lambda now: robot.program_time(now) if robot else t0)
    streamer = _FrameStreamer(camera, RingWriter(ring, frames), settings.camera.read_timeout_s)
    try:
        status.enter("starting the camera (its render worker)")
        await asyncio.to_thread(camera.start)
        status.enter("waiting for the daemon to start (idle)")  # before "ready": in this order
        ctl.send(("ready", valve.port, camera.info))
        streamer.start()
        message = await asyncio.to_thread(ctl.recv)
        if message[0] != "robot":  # stopped before a job (the daemon did not start)
            ctl.send(("result", process.beads, 0.0))
            return
        robot = FakeIRC5(traj, FakeRobotConfig(
            host="127.0.0.1", port=message[1],
            faults=("drop",) if scenario == "robot-disconnect" else (),
            fault_at=(fault_time(traj) - t0) / (t1 - t0), time_scale=time_scale,
            stay_connected=True,
            egm=None if message[2] is None else FakeEgmConfig(port=message[2])))
        stop = asyncio.Event()
        watch = ValveWatch(settings.actuator.safe_value)
        robot_run = asyncio.create_task(robot.run(), name="fake robot")
        status.enter("running the job")
        peers = [asyncio.create_task(_process(process, traj, robot, valve, stop, watch,
                                              status.progress), name="process"),
                 asyncio.create_task(_inject(scenario, camera, valve, robot, traj, stop,
                                             time_scale), name="inject")]
        told = asyncio.ensure_future(asyncio.to_thread(ctl.recv))
        job_done = asyncio.create_task(robot.job_done.wait(), name="job done")
        done, _ = await asyncio.wait({job_done, robot_run, told},
                                     return_when=asyncio.FIRST_COMPLETED)
        if robot_run in done:
            robot_run.result()  # the robot's task failed: raised, and told to the daemon
        if told not in done:
            ctl.send(("robot_done",))
        status.enter("waiting for the daemon to shut down (the job is done)")
        await told  # ("stop",): the daemon has shut down
        status.enter("stopping the robot and the process")
        stop.set()
        await cancel_and_wait(robot_run, job_done)
        await asyncio.gather(*peers, return_exceptions=True)  # they end on `stop`
        status.enter("sending what was laid")
        for bead_id, pieces in scene.painted().items():  # what the camera saw laid
            if bead_id in process.beads:
                process.beads[bead_id].painted = pieces
        ctl.send(("result", process.beads, watch.safe_while_laying_s))
    finally:
        status.enter("stopping the camera's stream")
        streamer.stop()
        status.enter("stopping the camera (its render worker)")
        await asyncio.to_thread(camera.stop)
        status.enter("closing the valve's Modbus server")
        await valve.close()
        status.enter("done")


class _FrameStreamer:
    """The camera's thread in the cell: once the daemon's side says start, every frame goes
    into the ring; a dead stream is told, a stall just sends nothing."""

    def __init__(self, camera, writer: RingWriter, read_timeout_s: float) -> None:
        self.camera, self.writer = camera, writer
        self.read_timeout_s = read_timeout_s
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="sim-camera", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def _run(self) -> None:
        from devices.camera import CameraError, CameraTimeout

        conn = self.writer.conn
        streaming = False
        try:
            while not self._stop.is_set():
                if conn.poll(0 if streaming else 0.05):  # "start" or "stop"
                    streaming = conn.recv()[0] == "start"
                    continue
                if not streaming:
                    continue
                try:
                    self.writer.put(self.camera.read(self.read_timeout_s))
                except CameraTimeout:
                    continue
                except CameraError as exc:
                    self.writer.dead(str(exc))
                    return
        except (EOFError, OSError):
            pass  # the daemon's side closed

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(5.0)


async def _process(process: ProcessSim, traj: Trajectory, robot, valve, stop: asyncio.Event,
                   watch: ValveWatch, progress) -> None:
    """The deposition from the valve's real setpoint: the valve and the hose on the job's
    clock, which runs on while the robot waits for BEAD_GO; the tool where the program is."""
    t0, t1 = float(traj.t[0]), float(traj.t[-1])
    last = None
    while not stop.is_set():
        now = time.monotonic()
        t, tau = robot.job_time(now), robot.program_time(now)
        progress.value = min(max((tau - t0) / (t1 - t0), 0.0), 1.0)
        if last is not None and t > last:
            u = valve.setpoint
            process.step_along(traj, tau, t - last, u, clock_t=t)
            if abs(u - watch.safe_value) < 1e-9 and traj.bead_at(tau)[0] is not None:
                watch.safe_while_laying_s += t - last
        last = t
        await asyncio.sleep(PROCESS_STEP_S)


def fault_time(traj: Trajectory) -> float:
    """When a scenario's fault strikes, in the job's time: a little under half way through,
    half a second into the bead laid then. A fault must fall on a bead: a camera stall
    across a bead's start would be hidden by it (a new bead is a fresh chance to be seen), a
    link lost during travel costs no flow."""
    t0, t1 = float(traj.t[0]), float(traj.t[-1])
    starts = [float(traj.bead_samples(i)[0][0]) for i in range(len(traj.beads))]
    at = t0 + 0.45 * (t1 - t0)
    later = [t for t in starts if t >= at]
    return later[0] + 0.5 if later else at  # a one-bead job: just under half way along it


async def _inject(scenario: str, camera, valve, robot, traj: Trajectory, stop: asyncio.Event,
                  time_scale: float) -> None:
    """The camera's or the valve's fault, at `fault_time`."""
    if scenario not in ("camera-dropout", "modbus-timeout"):
        return
    at = fault_time(traj)
    while not stop.is_set() and robot.program_time(time.monotonic()) < at:
        await asyncio.sleep(0.05)
    if stop.is_set():
        return
    if scenario == "camera-dropout":
        camera.inject("stall", 1.5 / time_scale)  # 1.5 s of the job
    else:
        valve.inject("silent", times=20)
    log.info("scenario_fault", scenario=scenario)
