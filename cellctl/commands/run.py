"""`cellctl run`: the cell daemon (cellctl/service/daemon.py). It serves the robot link,
measures every slice with the configured camera, corrects the flow through the configured
actuator, and keeps everything in the run database; `cellctl status` asks it over its control
socket. With `camera.driver: fake` there is nothing to measure (the simulated camera renders
the simulated cell, which `cellctl simulate` runs): the daemon serves and records the robot
link only.

Start-up checks every device and stops at the first that fails, with a fault that says what
to do (exit status 1; under systemd it is started again). SIGINT or SIGTERM: the safe flow is
written first, then the store is flushed, then the links are closed.
"""

from __future__ import annotations

import argparse
import asyncio
import gc
import json
import sys
from pathlib import Path
from typing import IO

from cellctl.config import Settings
from cellctl.faults import FaultLog
from cellctl.link.codec import Frame
from cellctl.log import get_logger

log = get_logger("cellctl.run")


def register(sub: argparse._SubParsersAction, parent: argparse.ArgumentParser) -> None:
    p = sub.add_parser("run", parents=[parent], help="run the cell daemon",
                       description=__doc__)
    p.add_argument("--for-s", type=float, default=None, metavar="SECONDS",
                   help="stop after this long (default: until SIGINT/SIGTERM)")
    p.set_defaults(handler=run)


def run(args: argparse.Namespace, settings: Settings) -> int:
    return asyncio.run(serve(settings, args.for_s))


class Recorder:
    """Every robot message as one JSON line: PC time read, sequence, type, fields."""

    def __init__(self, path: Path) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        self._f: IO[str] = path.open("a", encoding="utf-8")
        self.count = 0

    def __call__(self, t_read: float, frame: Frame) -> None:
        msg = frame.message
        fields = {s.name: getattr(msg, s.name) for s in msg.FIELDS}
        self._f.write(json.dumps({"pc_t": round(t_read, 6), "seq": frame.seq, "type": msg.NAME,
                                  **fields}) + "\n")
        self.count += 1
        if self.count % 250 == 0:
            self._f.flush()

    def close(self) -> None:
        self._f.flush()
        self._f.close()


async def serve(settings: Settings, for_s: float | None = None) -> int:
    """The daemon until SIGINT/SIGTERM (or `for_s`); the exit status."""
    from cellctl.config.errors import ConfigError
    from cellctl.service.daemon import CellDaemon, StartupError, planned_job
    from cellctl.service.notify import SystemdNotifier
    from cellctl.service.signals import stop_on_signals
    from cellctl.store import RunStore, StoreError
    from devices.camera import CameraError
    from devices.factory import make_actuator, make_camera

    try:  # control.plan_job: read before anything starts, so a bad file costs nothing
        plan = planned_job(settings.control.plan_job)
    except ConfigError as exc:
        print(f"cellctl: {exc}", file=sys.stderr)
        return 2
    faults = FaultLog()
    measuring = settings.camera.driver != "fake"
    if not measuring:
        log.info("no_camera", detail="camera.driver is fake: the simulated camera renders the "
                 "simulated cell, which `cellctl simulate` runs; this daemon serves and records "
                 "the robot link and measures nothing")
    try:
        camera = make_camera(settings.camera) if measuring else None
    except CameraError as exc:
        faults.raise_fault("CAMERA_UNAVAILABLE", str(exc), "the daemon stops")
        return 1
    try:
        store = RunStore(settings.store.path, cell=settings.cell.name,
                         settings=settings.model_dump(mode="json", by_alias=True),
                         durable=settings.store.durable, note="cellctl run")
    except StoreError as exc:
        print(f"cellctl: {exc}", file=sys.stderr)
        return 1
    recorder = Recorder(Path(settings.robot.record)) if settings.robot.record else None
    notifier = SystemdNotifier()
    daemon = CellDaemon(settings, camera=camera,
                        actuator=make_actuator(settings.actuator) if measuring else None,
                        store=store, faults=faults, notifier=notifier,
                        control_socket=settings.service.control_socket, on_frame=recorder,
                        plan=plan)
    stop = asyncio.Event()
    try:
        with stop_on_signals(stop):
            try:
                await daemon.start()
            except StartupError:
                return 1
            # What start-up allocated lives as long as the daemon: freeze it, so the
            # collector's full passes skip it and stop showing up as millisecond stalls in
            # the pose path.
            gc.collect()
            gc.freeze()
            if for_s:
                asyncio.get_running_loop().call_later(for_s, stop.set)
            try:
                await daemon.run(stop)
            finally:
                await daemon.shutdown()
    finally:
        if recorder is not None:
            recorder.close()
        notifier.close()
    return 0
