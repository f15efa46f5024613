"""The control socket: local only (mode 0660), one JSON line per request and answer, a bad or
oversize request never hurts the daemon, a stale socket file is replaced and a live daemon is
not; `cellctl status` prints what it answers, or exit 3 when nothing answers."""

from __future__ import annotations

import asyncio
import json
import os
import shutil
import socket
import stat
import tempfile
from collections.abc import AsyncIterator, Iterator
from pathlib import Path

import pytest

from cellctl.cli import main
from cellctl.service.control_socket import (
    MAX_REQUEST,
    ControlSocket,
    ControlSocketError,
    DaemonNotAnswering,
    ask,
)

SNAPSHOT = {
    "link": {"up": True, "robot": "192.168.125.1"},
    "camera": {"fps": 29.9, "frames_dropped": 4},
    "last_slice": {"bead": 3, "s_mm": 42.5, "width_mm": 6.01, "height_mm": 2.02,
                   "fill": "normal", "age_s": 0.2},
    "flow": {"setpoint": 0.0, "unit": "bar", "safe": True, "why": "CONTROL_STALE"},
    "faults": {"CONTROL_STALE": 2, "CAMERA_TIMEOUT": 1},
    "run": 7,
}


@pytest.fixture
def sock_path() -> Iterator[Path]:
    """A short path: AF_UNIX paths are limited to about 107 bytes, pytest's tmp_path is long."""
    d = tempfile.mkdtemp(prefix="cs", dir="/tmp")
    yield Path(d) / "c.sock"
    shutil.rmtree(d, ignore_errors=True)


@pytest.fixture
async def server(sock_path: Path) -> AsyncIterator[ControlSocket]:
    cs = ControlSocket(sock_path, lambda: SNAPSHOT, write_timeout_s=0.5)
    await cs.start()
    yield cs
    await cs.close()


async def roundtrip(path: Path, *lines: bytes) -> list[dict]:
    reader, writer = await asyncio.open_unix_connection(str(path), limit=1 << 20)
    answers = []
    for line in lines:
        writer.write(line)
        await writer.drain()
        answers.append(json.loads(await asyncio.wait_for(reader.readline(), 2.0)))
    writer.close()
    await writer.wait_closed()
    return answers


async def test_the_socket_is_mode_0660_whatever_the_umask(sock_path: Path) -> None:
    old = os.umask(0o000)
    try:
        async with ControlSocket(sock_path, dict):
            st = sock_path.stat()
            assert stat.S_ISSOCK(st.st_mode) and stat.S_IMODE(st.st_mode) == 0o660
    finally:
        os.umask(old)
    assert not sock_path.exists()  # close removes it


async def test_status_round_trips_several_requests_on_one_connection(server, sock_path) -> None:
    answers = await roundtrip(sock_path, b'{"cmd": "status"}\n', b'{"cmd": "status"}\n')
    assert answers == [{"ok": True, "status": SNAPSHOT}] * 2


@pytest.mark.parametrize("line", [b"not json\n", b'{"cmd": "reboot"}\n', b"[1, 2]\n",
                                  b'{"command": "status"}\n', b"\xff\xfe\n"])
async def test_a_bad_request_is_answered_and_the_connection_stays(server, sock_path, line) -> None:
    bad, good = await roundtrip(sock_path, line, b'{"cmd": "status"}\n')
    assert bad["ok"] is False and "allowed: status" in bad["error"]
    assert good["ok"] is True


async def test_a_failing_snapshot_is_an_error_answer(sock_path: Path) -> None:
    def broken() -> dict:
        raise RuntimeError("camera state locked")

    async with ControlSocket(sock_path, broken):
        (answer,) = await roundtrip(sock_path, b'{"cmd": "status"}\n')
    assert answer == {"ok": False, "error": "status failed: RuntimeError: camera state locked"}


async def test_an_oversize_request_drops_the_client_not_the_server(server, sock_path) -> None:
    reader, writer = await asyncio.open_unix_connection(str(sock_path))
    writer.write(b"x" * (MAX_REQUEST + 1024))
    await writer.drain()
    answer = await asyncio.wait_for(reader.readline(), 2.0)
    assert b"longer than" in answer
    assert await asyncio.wait_for(reader.read(), 2.0) == b""  # closed by the server
    writer.close()
    (good,) = await roundtrip(sock_path, b'{"cmd": "status"}\n')
    assert good["ok"] is True


async def test_a_client_that_does_not_read_does_not_stall_the_others(sock_path: Path) -> None:
    big = {"blob": "y" * 200_000}
    async with ControlSocket(sock_path, lambda: big, write_timeout_s=0.3) as cs:
        _, stuck = await asyncio.open_unix_connection(str(sock_path))
        stuck.write(b'{"cmd": "status"}\n' * 50)  # and never reads an answer
        await stuck.drain()
        (answer,) = await asyncio.wait_for(roundtrip(sock_path, b'{"cmd": "status"}\n'), 2.0)
        assert answer["ok"] is True
        await asyncio.sleep(1.0)  # past the write timeout and the close wait: dropped
        assert not cs._clients
        stuck.close()


async def test_a_stale_socket_file_is_replaced(sock_path: Path) -> None:
    dead = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    dead.bind(str(sock_path))  # what a kill -9 leaves: the file, nobody listening
    dead.close()
    assert sock_path.exists()
    async with ControlSocket(sock_path, lambda: SNAPSHOT):
        (answer,) = await roundtrip(sock_path, b'{"cmd": "status"}\n')
    assert answer["ok"] is True


async def test_a_live_daemon_is_not_taken_over(server, sock_path) -> None:
    with pytest.raises(ControlSocketError, match=f"another cellctl daemon is running at {sock_path}"):
        await ControlSocket(sock_path, dict).start()
    (answer,) = await roundtrip(sock_path, b'{"cmd": "status"}\n')  # the first one still serves
    assert answer["ok"] is True


async def test_a_file_that_is_not_a_socket_is_left_alone(sock_path: Path) -> None:
    sock_path.write_text("precious")
    with pytest.raises(ControlSocketError, match="not a socket"):
        await ControlSocket(sock_path, dict).start()
    assert sock_path.read_text() == "precious"


async def test_ask_is_the_blocking_client(server, sock_path) -> None:
    assert await asyncio.to_thread(ask, sock_path) == {"ok": True, "status": SNAPSHOT}


def test_ask_without_a_daemon(sock_path: Path) -> None:
    with pytest.raises(DaemonNotAnswering, match="no cellctl daemon is answering"):
        ask(sock_path)


async def test_cellctl_status_prints_the_snapshot(server, sock_path, capsys) -> None:
    assert await asyncio.to_thread(main, ["status", "--socket", str(sock_path)]) == 0
    out = capsys.readouterr().out
    lines = out.splitlines()
    assert lines[0].split() == ["link:", "up", "robot", "192.168.125.1"]
    assert "29.9 fps, 4 frames dropped" in out
    assert "bead 3 at s 42.5 mm: width 6.01 mm, height 2.02 mm, fill normal, 0.2 s ago" in out
    assert "0.00 bar  held at the safe value: CONTROL_STALE" in out
    assert "CONTROL_STALE × 2, CAMERA_TIMEOUT × 1" in out
    assert lines[-1].split() == ["run:", "7"]
    assert all(line[12] == " " != line[13] for line in lines)  # the values in one column


async def test_cellctl_status_json_and_the_configured_socket(server, sock_path, capsys) -> None:
    argv = ["status", "--json", "--set", f"service.control_socket={sock_path}"]
    assert await asyncio.to_thread(main, argv) == 0
    assert json.loads(capsys.readouterr().out) == SNAPSHOT


def test_cellctl_status_is_exit_3_when_no_daemon_answers(sock_path: Path, capsys) -> None:
    assert main(["status", "--socket", str(sock_path)]) == 3  # no file
    assert f"no cellctl daemon is answering at {sock_path}" in capsys.readouterr().err
    dead = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    dead.bind(str(sock_path))  # a file, nobody listening: connection refused
    dead.close()
    assert main(["status", "--socket", str(sock_path)]) == 3
    assert "systemctl status cellctl" in capsys.readouterr().err


def test_the_printer_never_crashes_on_a_strange_snapshot() -> None:
    from cellctl.commands.status import render

    text = render({"link": None, "camera": "off", "last_slice": {}, "flow": {"unit": 3},
                   "faults": [{"code": "LINK_LOST"}, "CAPTURE_GAP"], "extra": {"a": [1]}})
    assert "link:" in text and "LINK_LOST × 1, CAPTURE_GAP × 1" in text
    assert 'extra:       {"a":[1]}' in text
