"""`cellctl run` (recording what the robot sends) and `cellctl fake robot`, end to end."""

from __future__ import annotations

import asyncio
import json

from ports import free_port

from cellctl.cli import main
from cellctl.commands.run import serve
from cellctl.config import load_settings
from cellctl.link.jobs import load_job
from cellctl.link.motion import plan_job
from devices.fake_irc5 import FakeIRC5, FakeRobotConfig


def _state_in(directory) -> list[str]:
    """The daemon's run database and control socket in the test's directory."""
    return [f"store.path={directory / 'runs.sqlite'}",
            f"service.control_socket={directory / 'c.sock'}"]


async def test_run_records_every_robot_message(tmp_path):
    port, record = free_port(), tmp_path / "robot.jsonl"
    settings = load_settings(None, [f"robot.listen_port={port}", f"robot.record={record}",
                                    *_state_in(tmp_path)])
    daemon = asyncio.create_task(serve(settings, for_s=3.0))
    await asyncio.sleep(0.2)
    traj = plan_job(load_job("config/jobs/corners_and_curve.yaml"), rate_hz=250)
    report = await FakeIRC5(traj, FakeRobotConfig(port=port, time_scale=25.0, linger_s=0.05)).run()
    assert await daemon == 0  # stops after 6 s, flushing the recording
    rows = [json.loads(line) for line in record.read_text().splitlines()]
    assert rows[0]["type"] == "HELLO" and rows[0]["controller"] == "FAKE-IRC5"
    assert sum(r["type"] == "POSE" for r in rows) == report.poses
    assert [r["type"] for r in rows if r["type"].startswith(("JOB", "LAYER", "BEAD"))][0] == "JOB_START"
    assert all({"pc_t", "seq"} <= r.keys() for r in rows)


def test_fake_robot_refuses_a_bad_address(capsys):
    assert main(["fake", "robot", "--connect", "nowhere", "--job", "config/jobs/corners_and_curve.yaml"]) == 2
    assert "HOST:PORT" in capsys.readouterr().err


def test_fake_robot_names_a_bad_job_file(tmp_path, capsys):
    bad = tmp_path / "job.yaml"
    bad.write_text("name: x\nlayers: 3\n")
    assert main(["fake", "robot", "--job", str(bad)]) == 2
    err = capsys.readouterr().err
    assert str(bad) in err and "layers" in err


def test_fake_robot_against_a_daemon(capsys, tmp_path):
    port = free_port()

    async def both() -> None:
        daemon = asyncio.create_task(serve(load_settings(None, [f"robot.listen_port={port}",
                                                                *_state_in(tmp_path)]),
                                           for_s=4.0))
        await asyncio.sleep(0.2)
        code = await asyncio.to_thread(main, [
            "fake", "robot", "--connect", f"127.0.0.1:{port}", "--job",
            "config/jobs/corners_and_curve.yaml", "--time-scale", "25", "--json"])
        assert code == 0
        assert await daemon == 0

    asyncio.run(both())
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["sessions"] == 1 and summary["poses"] > 100 and summary["events"] == 7
