"""The daemon's lifecycle (cellctl/service/daemon.py, `cellctl run`): start-up checks every
device and names the one that failed; shutdown writes the safe value before anything else;
systemd hears READY only when the devices are up and the watchdog only while the control loop
runs and the valve answers; `cellctl status` asks a running daemon over its socket."""

from __future__ import annotations

import asyncio
import json
import os
import signal
import socket
import sqlite3
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest
from ports import free_port

from cellctl.config import load_settings
from cellctl.faults import FaultLog
from cellctl.link.motion import plan_job
from cellctl.physics.scene import TrajectoryScene
from cellctl.service.daemon import CellDaemon, StartupError
from cellctl.service.notify import SystemdNotifier
from cellctl.sim.scenarios import cell_job
from cellctl.store import RunStore, runs
from devices.fake_actuator import FakeActuator
from devices.fake_camera import FakeDepthCamera, footprint_margin_mm
from devices.modbus import ModbusActuator


def _settings(tmp: Path, *extra: str):
    # a slow camera: these tests are about the lifecycle, not the measuring
    return load_settings(None, ["logging.level=error", "camera.fps=10",
                                f"store.path={tmp / 'runs.sqlite'}", *extra])


def _camera(settings) -> FakeDepthCamera:
    traj = plan_job(cell_job())
    scene = TrajectoryScene(traj, raster_mm=0.2, margin_mm=footprint_margin_mm(settings.camera))
    t0 = float(traj.t[0])
    return FakeDepthCamera(settings.camera, scene, lambda _now: t0)


def _store(settings) -> RunStore:
    return RunStore(settings.store.path, cell="test", settings={})


async def test_a_valve_that_cannot_be_reached_stops_the_start_and_says_which(tmp_path):
    port = free_port()
    settings = _settings(tmp_path, "actuator.driver=modbus-tcp", f"actuator.port={port}",
                         "actuator.timeout_s=0.2", "actuator.retries=0")
    faults = FaultLog()
    daemon = CellDaemon(settings, camera=_camera(settings),
                        actuator=ModbusActuator(settings.actuator), store=_store(settings),
                        faults=faults, robot_port=0)
    with pytest.raises(StartupError) as err:
        await daemon.start()
    assert err.value.code == "ACTUATOR_UNAVAILABLE"
    assert f"127.0.0.1:{port}" in str(err.value)
    # the fault is in the store, the run closed, the robot port free again
    (run,) = runs(settings.store.path)
    assert run["state"] == "finished" and run["faults"] == 1
    assert faults.counts == {"ACTUATOR_UNAVAILABLE": 1}
    assert not daemon.link.serving


async def test_shutdown_writes_the_safe_value_before_the_store_and_the_links(tmp_path):
    settings = _settings(tmp_path)
    order: list[str] = []
    actuator = FakeActuator(settings.actuator)
    store = _store(settings)
    daemon = CellDaemon(settings, camera=_camera(settings), actuator=actuator, store=store,
                        robot_port=0)
    await daemon.start()
    stop = asyncio.Event()
    running = asyncio.create_task(daemon.run(stop))
    await asyncio.sleep(0.3)
    actuator.setpoint = 3.0  # as if it were laying

    def spy(obj, name: str, label: str) -> None:
        inner = getattr(obj, name)
        if asyncio.iscoroutinefunction(inner):
            async def wrapped(*a, **k):
                order.append(label)
                return await inner(*a, **k)
        else:
            def wrapped(*a, **k):
                order.append(label)
                return inner(*a, **k)
        setattr(obj, name, wrapped)

    spy(actuator, "go_safe", "safe")
    spy(store, "finish", "store")
    spy(daemon.link, "close", "link")
    spy(actuator, "close", "actuator closed")
    stop.set()
    await running
    await daemon.shutdown()
    assert order[0] == "safe" and actuator.setpoint == settings.actuator.safe_value
    assert order.index("store") > order.index("safe")
    assert order.index("link") > order.index("safe")
    assert order.index("actuator closed") > order.index("safe")
    await daemon.shutdown()  # twice is harmless


class _NotifySocket:
    """systemd's side of sd_notify: a datagram socket that collects what the daemon says."""

    def __init__(self) -> None:
        self.dir = tempfile.mkdtemp(dir="/tmp")
        self.path = os.path.join(self.dir, "notify")
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(self.path)
        self.sock.setblocking(False)
        self.messages: list[tuple[float, str]] = []

    def drain(self) -> list[tuple[float, str]]:
        """What arrived since the last drain (all of it stays in `messages`)."""
        new = []
        while True:
            try:
                new.append((time.monotonic(), self.sock.recv(4096).decode()))
            except BlockingIOError:
                self.messages += new
                return new

    def close(self) -> None:
        self.sock.close()
        os.unlink(self.path)
        os.rmdir(self.dir)


@pytest.fixture
def notify_socket():
    s = _NotifySocket()
    yield s
    s.close()


async def test_the_watchdog_is_fed_by_the_control_loop_while_the_valve_answers(
        tmp_path, notify_socket):
    settings = _settings(tmp_path)
    notifier = SystemdNotifier({"NOTIFY_SOCKET": notify_socket.path,
                                "WATCHDOG_USEC": "200000", "WATCHDOG_PID": str(os.getpid())})
    actuator = FakeActuator(settings.actuator)
    daemon = CellDaemon(settings, camera=_camera(settings), actuator=actuator,
                        store=_store(settings), notifier=notifier, robot_port=0)
    await daemon.start()
    assert [m for _, m in notify_socket.drain()][0].startswith("READY=1")
    stop = asyncio.Event()
    running = asyncio.create_task(daemon.run(stop))

    def pings() -> int:
        return sum("WATCHDOG=1" in m for _, m in notify_socket.drain())

    healthy, deadline = 0, time.monotonic() + 20.0  # pings every 0.1 s, however slow it runs
    while healthy < 5 and time.monotonic() < deadline:
        await asyncio.sleep(0.05)
        healthy += pings()
    assert healthy >= 5
    actuator.connected = False  # every write fails from now on
    while not daemon.faults.counts.get("ACTUATOR_FAILED", 0):  # the loop has seen it fail
        assert time.monotonic() < deadline + 20.0
        await asyncio.sleep(0.05)
    pings()
    await asyncio.sleep(1.0)
    assert pings() == 0, "a loop whose valve does not answer must let the watchdog bite"
    actuator.connected = True
    await asyncio.sleep(1.0)
    assert pings() >= 5  # control resumed, and with it the watchdog
    stop.set()
    await running
    await daemon.shutdown()
    notify_socket.drain()
    assert any(m.startswith("STOPPING=1") for _, m in notify_socket.messages)
    notifier.close()


def test_cellctl_run_is_ready_answers_status_and_stops_on_sigterm(tmp_path, notify_socket):
    sock_dir = tempfile.mkdtemp(dir="/tmp")
    control = os.path.join(sock_dir, "c.sock")
    env = {**os.environ, "NOTIFY_SOCKET": notify_socket.path}
    proc = subprocess.Popen(
        [sys.executable, "-m", "cellctl", "run", "--set", "robot.listen_port=0", "--set",
         f"store.path={tmp_path / 'runs.sqlite'}", "--set", f"service.control_socket={control}",
         "--set", "logging.format=json"], env=env, stdout=subprocess.PIPE,
        stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 30
        while not any(m.startswith("READY=1") for _, m in notify_socket.messages):
            notify_socket.drain()
            assert proc.poll() is None, proc.communicate()
            assert time.monotonic() < deadline, "no READY=1"
            time.sleep(0.05)
        status = subprocess.run([sys.executable, "-m", "cellctl", "status", "--json",
                                 "--socket", control], capture_output=True, text=True,
                                timeout=30)
        assert status.returncode == 0, status.stderr
        snap = json.loads(status.stdout)
        snap = snap.get("status", snap)
        assert snap["link"]["connected"] is False and snap["cell"] == "sim-cell"
        assert snap["run_id"] == 1
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=30)
        assert proc.returncode == 0, err
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    notify_socket.drain()
    assert any(m.startswith("STOPPING=1") for _, m in notify_socket.messages)
    assert not os.path.exists(control)
    (run,) = runs(tmp_path / "runs.sqlite")
    assert run["state"] == "finished"
    os.rmdir(sock_dir)
    # with no daemon, status says so
    gone = subprocess.run([sys.executable, "-m", "cellctl", "status", "--socket", control],
                          capture_output=True, text=True, timeout=30)
    assert gone.returncode == 3 and "no cellctl daemon" in gone.stderr


def test_a_killed_daemon_leaves_a_sound_store_and_the_next_marks_its_run_interrupted(
        tmp_path, notify_socket):
    db = tmp_path / "runs.sqlite"
    args = [sys.executable, "-m", "cellctl", "run", "--set", "robot.listen_port=0", "--set",
            f"store.path={db}", "--set", f"service.control_socket={tmp_path / 'c.sock'}"]
    env = {**os.environ, "NOTIFY_SOCKET": notify_socket.path}
    proc = subprocess.Popen(args, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 30
    while not any(m.startswith("READY=1") for _, m in notify_socket.messages):
        notify_socket.drain()
        assert time.monotonic() < deadline and proc.poll() is None
        time.sleep(0.05)
    proc.kill()  # SIGKILL: no shutdown at all
    proc.wait(timeout=10)
    con = sqlite3.connect(db)
    assert con.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
    con.close()
    again = subprocess.run([*args, "--for-s", "0.5"], env={**os.environ}, capture_output=True,
                           text=True, timeout=60)
    assert again.returncode == 0, again.stderr
    states = {r["id"]: r["state"] for r in runs(db)}
    assert states == {1: "interrupted", 2: "finished"}


async def test_with_the_map_on_the_daemon_is_started_only_once_its_fusion_worker_is(tmp_path):
    settings = _settings(tmp_path, "asbuilt.enabled=true")
    daemon = CellDaemon(settings, camera=_camera(settings),
                        actuator=FakeActuator(settings.actuator), store=_store(settings),
                        robot_port=0)
    worker = daemon.capture.fusion._worker
    try:
        await daemon.start()
        # its imports (1-2 s of a core) were done before a job could start: in the middle of
        # the first bead they took the fake valve's core (frame-to-valve 11-16 ms)
        assert worker._ready.is_set()
    finally:
        await daemon.shutdown()
