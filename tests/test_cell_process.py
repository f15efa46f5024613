"""The simulated cell's other machines in a process of their own (cellctl/sim/cell_process.py):
the daemon's side reaches them only as a real cell's devices: the valve over Modbus TCP, the
camera's finished frames, and (in the scenario tests) the robot over TCP. A cell that fails
to start says why; nothing is left running."""

from __future__ import annotations

import asyncio
import os
import signal

import numpy as np
import pytest

from cellctl.config import load_settings
from cellctl.sim import cell_process
from cellctl.sim.cell_process import CellPeers, CellProcessError
from devices.modbus import ModbusActuator

pytestmark = pytest.mark.xdist_group("cell")


def _settings():
    s = load_settings(None, ["logging.level=error", "actuator.driver=modbus-tcp",
                             "actuator.host=127.0.0.1", "camera.fake.render_process=true"])
    return s


@pytest.mark.timeout(120)
async def test_the_valve_answers_modbus_and_the_camera_streams_from_the_cell_process() -> None:
    settings = _settings()
    peers = CellPeers(settings, "nominal", cpus={0})
    try:
        await peers.start()
        assert peers.valve_port and peers.camera is not None
        valve = ModbusActuator(settings.actuator.model_copy(update={"port": peers.valve_port}))
        await valve.connect()
        try:
            assert await valve.write(1.5) == pytest.approx(1.5, abs=0.01)
            assert await valve.read() == pytest.approx(1.5, abs=0.01)  # the device holds it
        finally:
            await valve.close()
        cam = peers.camera
        assert (cam.info.width, cam.info.height) == (settings.camera.width, settings.camera.height)
        await asyncio.to_thread(cam.start)
        frames = [await asyncio.to_thread(cam.read, 10.0) for _ in range(3)]
        cam.stop()
        counters = [f.counter for f in frames]
        assert counters == sorted(counters) and len(set(counters)) == 3
        assert frames[-1].depth.shape == (settings.camera.height, settings.camera.width)
        assert (frames[-1].depth > 0).mean() > 0.5  # the substrate, seen
        assert np.all(np.diff([f.pc_t for f in frames]) > 0)
        outcome = await peers.finish()  # stopped before any job: nothing laid
        assert outcome.beads == {} and outcome.safe_while_laying_s == 0.0
    finally:
        peers.close()
    assert peers.exitcode == 0  # it stopped when told, not killed


@pytest.mark.timeout(120)
async def test_a_cell_that_cannot_start_says_why() -> None:
    peers = CellPeers(_settings(), "no-such-scenario")
    try:
        with pytest.raises(CellProcessError, match="unknown scenario 'no-such-scenario'"):
            await peers.start()
    finally:
        peers.close()


def test_the_cells_cpus_must_be_this_machines() -> None:
    with pytest.raises(ValueError, match="allowed a non-empty set"):
        CellPeers(_settings(), "nominal", cpus={4096})
    with pytest.raises(ValueError, match="allowed a non-empty set"):
        CellPeers(_settings(), "nominal", cpus=set())


@pytest.mark.timeout(120)
async def test_a_cell_that_hangs_says_what_it_was_doing(monkeypatch, capfd) -> None:
    """A cell whose process stops (SIGSTOP: no beat, no answer) is reported once it has shown
    no life for STALL_S, naming its phase; a slow one that still beats is waited for."""
    monkeypatch.setattr(cell_process, "STALL_S", 1.0)
    peers = CellPeers(_settings(), "nominal")
    try:
        await peers.start()
        assert "waiting for the daemon to start" in peers.status.phase  # set before "ready"
        os.kill(peers._proc.pid, signal.SIGSTOP)
        try:
            with pytest.raises(CellProcessError, match=r"did not finish: it was waiting for the "
                               r"daemon to start \(idle\) and no sign of life from it for 1 s"):
                await peers.finish()
        finally:
            os.kill(peers._proc.pid, signal.SIGCONT)
        # continued, it shows where it was (its threads' stacks) and still finishes when told
        outcome = await peers.finish()
        assert outcome.beads == {}
    finally:
        peers.close()
    err = capfd.readouterr().err  # on its stderr: the threads' stacks, and the loop's tasks
    assert "the simulated cell's threads, each stack" in err and "task beat:" in err


@pytest.mark.timeout(120)
async def test_a_cell_that_dies_says_what_it_was_doing() -> None:
    peers = CellPeers(_settings(), "nominal")
    try:
        await peers.start()
        peers._proc.kill()
        with pytest.raises(CellProcessError, match=r"died before it could finish, while waiting "
                           r"for the daemon to start \(idle\) \(exit code -9"):
            await peers.finish()
    finally:
        peers.close()
