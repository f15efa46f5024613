"""`cellctl record --out DIR`: the daemon measuring without control, keeping everything its
capture path was fed.

With `camera.driver: fake` (the embedded default) this is the simulated cell: a fake IRC5
streams `--job` over TCP to the daemon's robot link, and the fake camera renders the part it
lays; with a real camera and robot it records what they send. Either way DIR holds the
settings, the pose stream and job events, the frames that yielded slices (all of them with
--all-frames) and the slices measured live, which also go into the cell's run database
(`store.path`); `cellctl replay DIR` computes them again. Stops at the job's end (simulated
cell), after --for-s, or on SIGINT/SIGTERM.

It is the daemon (`CellDaemon`) with recording on and no actuator, not a wiring of its own:
the same link, capture path, fault log and store as `cellctl run`, so what is recorded is what
the daemon sees. The simulated robot is told the daemon's port once its link listens (any
free port: a daemon running beside it keeps its own).
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import dataclasses
import json
import sys
from pathlib import Path

from cellctl.config import ConfigError, Settings
from cellctl.config.loader import default_job_path
from cellctl.faults import FaultLog
from cellctl.log import get_logger
from cellctl.service.daemon import CellDaemon, StartupError
from cellctl.service.signals import stop_on_signals
from cellctl.store import RunStore, StoreError
from devices.camera import CameraError

log = get_logger("cellctl.record")
LINGER_S = 0.5  # after the simulated job ends: the last frames and the bead's end marks


def register(sub: argparse._SubParsersAction, parent: argparse.ArgumentParser) -> None:
    p = sub.add_parser("record", parents=[parent], help="run the capture path and record it",
                       description=__doc__)
    p.add_argument("--out", metavar="DIR", required=True, help="recording directory (created)")
    p.add_argument("--job", metavar="FILE", default=None,
                   help="job the simulated cell prints (camera.driver: fake); default: "
                   "config/jobs/corners_and_curve.yaml")
    p.add_argument("--for-s", type=float, default=None, metavar="SECONDS",
                   help="stop after this long (default: the simulated job's end, or SIGINT)")
    p.add_argument("--all-frames", action="store_true",
                   help="store every frame, not only those that yielded a slice")
    p.add_argument("--time-scale", type=float, default=1.0,
                   help="simulated cell: run the job this many times faster (default 1)")
    p.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    p.set_defaults(handler=run)


def run(args: argparse.Namespace, settings: Settings) -> int:
    if args.for_s is not None and not args.for_s > 0:
        print("cellctl: --for-s must be > 0", file=sys.stderr)
        return 2
    if not 0.05 <= args.time_scale <= 20:
        print(f"cellctl: --time-scale {args.time_scale:g}: allowed 0.05 to 20", file=sys.stderr)
        return 2
    out = Path(args.out)
    if out.exists() and any(out.iterdir()):
        print(f"cellctl: --out {out}: not empty; give a new directory", file=sys.stderr)
        return 2
    try:
        summary = asyncio.run(record(settings, out, args.job, args.for_s, args.all_frames,
                                     args.time_scale))
    except (CameraError, ConfigError, OSError, StoreError, StartupError) as exc:
        print(f"cellctl: {exc}", file=sys.stderr)
        return 1
    print(json.dumps(summary) if args.json else
          "\n".join(f"{k:22} {v}" for k, v in summary.items()))
    return 0


async def record(settings: Settings, out: Path, job_file: str | None, for_s: float | None,
                 all_frames: bool, time_scale: float = 1.0) -> dict:
    """The daemon, measuring and recording to `out`, until the simulated job ends, `for_s`
    passes or SIGINT/SIGTERM; its summary. A device that does not start raises StartupError
    (its fault already logged)."""
    from devices.factory import make_camera

    robot = None
    if settings.camera.driver == "fake":
        robot, scene = _simulated_cell(settings, job_file, time_scale)
        camera = make_camera(settings.camera, scene=scene, scene_clock=robot.program_time)
    else:
        camera = make_camera(settings.camera)
    faults = FaultLog()
    store = RunStore(settings.store.path, cell=settings.cell.name,
                     settings=settings.model_dump(mode="json", by_alias=True),
                     durable=settings.store.durable, note=f"cellctl record --out {out}")
    daemon = CellDaemon(settings, camera=camera, actuator=None, store=store, faults=faults,
                        robot_port=0 if robot is not None else None,
                        record_to=out, record_all_frames=all_frames)
    await daemon.start()  # StartupError: what came up is shut down again
    stop = asyncio.Event()
    daemon_run = asyncio.create_task(daemon.run(stop), name="daemon")
    robot_task: asyncio.Task | None = None
    try:
        with stop_on_signals(stop):
            waits = [asyncio.create_task(stop.wait()), daemon_run]
            if robot is not None:
                robot.cfg = dataclasses.replace(robot.cfg, port=daemon.link.port)
                robot_task = asyncio.create_task(robot.run(), name="fake-robot")
                waits.append(robot_task)
            done, _ = await asyncio.wait(waits, timeout=for_s, return_when=asyncio.FIRST_COMPLETED)
            if robot_task in done:
                await asyncio.sleep(LINGER_S)
            stop.set()
            with contextlib.suppress(asyncio.CancelledError):
                await daemon_run
            waits[0].cancel()
    finally:
        stop.set()
        if robot_task is not None and not robot_task.done():
            robot_task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await robot_task
        await daemon.shutdown()
    assert daemon.capture is not None
    m = daemon.link.metrics
    return {"recording": str(out), "run_db": str(store.path), "run_id": store.run_id,
            **daemon.capture.snapshot(), "poses": m.poses, "events": m.events,
            "faults": dict(faults.counts)}


def _simulated_cell(settings: Settings, job_file: str | None, time_scale: float):
    """The fake IRC5 running the job, and the scene the fake camera renders; the robot's port
    is the daemon's, set once its link listens."""
    from cellctl.link.jobs import load_job
    from cellctl.link.motion import plan_job
    from cellctl.physics.scene import TrajectoryScene
    from devices.fake_camera import footprint_margin_mm
    from devices.fake_irc5 import FakeIRC5, FakeRobotConfig

    job = load_job(job_file or default_job_path())
    traj = plan_job(job)
    robot = FakeIRC5(traj, FakeRobotConfig(host=settings.robot.listen_host, port=0,
                                           time_scale=time_scale))
    scene = TrajectoryScene(traj, raster_mm=settings.camera.fake.raster_mm,
                            margin_mm=footprint_margin_mm(settings.camera, job.travel_lift_mm))
    return robot, scene
