"""The daemon's local control socket: `cellctl status` asks it what the cell is doing.

Why a Unix socket: nothing on the network can reach it, and its file mode (0660, set after
bind so the umask does not matter) decides who may ask: the daemon's user and group.

Protocol: one JSON object per line each way, several requests per connection.
`{"cmd": "status"}` answers `{"ok": true, "status": {...}}`; anything else answers
`{"ok": false, "error": "... allowed: status"}`. A request line longer than 64 KiB drops the
client; so does a client that does not read its answers (every write has a timeout), so a
slow or stuck client never stalls the daemon's loop.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import socket
import stat
from collections.abc import Callable
from pathlib import Path
from typing import Any

from cellctl.aio import cancel_and_wait, close_writer
from cellctl.log import get_logger

MAX_REQUEST = 64 * 1024  # bytes in one request line
SOCKET_MODE = 0o660


class ControlSocketError(RuntimeError):
    """The control socket cannot be served or asked: the message names the path and why."""


class DaemonNotAnswering(ControlSocketError):
    """No daemon listens at the path (no socket file, or nothing accepts on it)."""


class ControlSocket:
    """Serves `snapshot()` (cheap, called in the loop) to local clients."""

    def __init__(self, path: str | Path, snapshot: Callable[[], dict[str, Any]], *,
                 write_timeout_s: float = 2.0, idle_timeout_s: float = 300.0) -> None:
        self.path = Path(path)
        self._commands: dict[str, Callable[[], dict[str, Any]]] = {
            "status": lambda: {"ok": True, "status": snapshot()}}
        self.write_timeout_s = write_timeout_s
        self.idle_timeout_s = idle_timeout_s
        self._server: asyncio.Server | None = None
        self._clients: set[asyncio.Task[None]] = set()
        self._inode: int | None = None
        self._log = get_logger("cellctl.control_socket")

    async def start(self) -> None:
        """Bind, after removing a stale socket file a killed daemon left (only if nothing
        answers on it)."""
        await self._clear_stale()
        self._server = await asyncio.start_unix_server(self._client, path=str(self.path),
                                                       limit=MAX_REQUEST)
        os.chmod(self.path, SOCKET_MODE)
        self._inode = self.path.stat().st_ino
        self._log.info("control socket listening", path=str(self.path))

    async def close(self) -> None:
        """Stop serving, drop the clients, remove the socket file (if it is still ours)."""
        if self._server is None:
            return
        self._server.close()
        await cancel_and_wait(*self._clients)
        await self._server.wait_closed()
        self._server = None
        with contextlib.suppress(FileNotFoundError):
            if self.path.stat().st_ino == self._inode:
                self.path.unlink()

    async def __aenter__(self) -> ControlSocket:
        await self.start()
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.close()

    async def _clear_stale(self) -> None:
        try:
            mode = self.path.lstat().st_mode
        except FileNotFoundError:
            return
        if not stat.S_ISSOCK(mode):
            raise ControlSocketError(f"{self.path} exists and is not a socket; move it away or "
                                     f"set service.control_socket to another path")
        try:
            async with asyncio.timeout(1.0):
                _, writer = await asyncio.open_unix_connection(str(self.path))
        except (ConnectionRefusedError, FileNotFoundError):
            self._log.info("removing a stale control socket", path=str(self.path))
            with contextlib.suppress(FileNotFoundError):
                self.path.unlink()
            return
        except (TimeoutError, OSError) as exc:
            # something holds the socket but does not accept at once: never take it over
            raise ControlSocketError(f"another cellctl daemon is running at {self.path} (it "
                                     f"does not accept connections: {exc!r})") from None
        writer.close()
        with contextlib.suppress(OSError):
            await writer.wait_closed()
        raise ControlSocketError(f"another cellctl daemon is running at {self.path}; stop it "
                                 f"(`systemctl stop cellctl`) or set service.control_socket")

    async def _client(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        task = asyncio.current_task()
        assert task is not None
        self._clients.add(task)
        try:
            await self._serve(reader, writer)
        except (TimeoutError, ConnectionError, asyncio.IncompleteReadError):
            pass  # the client left, stopped reading, or idled out: drop it
        finally:
            await close_writer(writer, self.write_timeout_s)
            self._clients.discard(task)  # only now: close() waits for this task to end

    async def _serve(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        while True:
            try:
                async with asyncio.timeout(self.idle_timeout_s):
                    line = await reader.readuntil(b"\n")
            except asyncio.LimitOverrunError:
                await self._send(writer, {"ok": False, "error": f"request longer than "
                                          f"{MAX_REQUEST} bytes without a newline; dropped"})
                return
            except asyncio.IncompleteReadError as exc:
                if exc.partial.strip():
                    await self._send(writer, self.answer(exc.partial))
                return
            await self._send(writer, self.answer(line))

    async def _send(self, writer: asyncio.StreamWriter, answer: dict[str, Any]) -> None:
        writer.write(json.dumps(answer, default=str).encode() + b"\n")
        async with asyncio.timeout(self.write_timeout_s):
            await writer.drain()

    def answer(self, line: bytes) -> dict[str, Any]:
        """One request line's answer (never raises: every failure is an ok false answer)."""
        allowed = ", ".join(self._commands)
        try:
            request = json.loads(line)
        except (ValueError, UnicodeDecodeError) as exc:
            return {"ok": False, "error": f"not a JSON request ({exc}); send one JSON object per "
                    f"line, e.g. {{\"cmd\": \"status\"}}; allowed: {allowed}"}
        cmd = request.get("cmd") if isinstance(request, dict) else None
        handler = self._commands.get(cmd) if isinstance(cmd, str) else None
        if handler is None:
            return {"ok": False, "error": f"unknown cmd {cmd!r}; allowed: {allowed}"}
        try:
            result = handler()
            json.dumps(result, default=str)  # an unserialisable snapshot is this request's error
        except Exception as exc:
            self._log.error("control socket command failed", cmd=cmd,
                            error=f"{type(exc).__name__}: {exc}")
            return {"ok": False, "error": f"{cmd} failed: {type(exc).__name__}: {exc}"}
        return result


def ask(path: str | Path, cmd: str = "status", *, timeout_s: float = 2.0) -> dict[str, Any]:
    """One request to the daemon at `path`, its answer (blocking, for the CLI)."""
    path = Path(path)
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as sock:
        sock.settimeout(timeout_s)
        try:
            sock.connect(str(path))
        except (FileNotFoundError, ConnectionRefusedError) as exc:
            raise DaemonNotAnswering(f"no cellctl daemon is answering at {path} (is it running? "
                                     f"`systemctl status cellctl`)") from exc
        except PermissionError:
            raise ControlSocketError(f"{path}: permission denied; the socket is mode 0660, so "
                                     f"run as the daemon's user or a member of its group") from None
        except TimeoutError:
            raise DaemonNotAnswering(f"the cellctl daemon at {path} did not accept within "
                                     f"{timeout_s:g} s") from None
        try:
            sock.sendall(json.dumps({"cmd": cmd}).encode() + b"\n")
            answer = _read_line(sock)
        except TimeoutError:
            raise DaemonNotAnswering(f"the cellctl daemon at {path} did not answer within "
                                     f"{timeout_s:g} s") from None
        except OSError as exc:
            raise DaemonNotAnswering(f"the cellctl daemon at {path} closed the connection "
                                     f"({exc})") from None
    try:
        reply = json.loads(answer)
    except ValueError as exc:
        raise ControlSocketError(f"{path}: the answer is not JSON ({exc}): {answer[:200]!r}") from None
    if not isinstance(reply, dict):
        raise ControlSocketError(f"{path}: the answer is not a JSON object: {answer[:200]!r}")
    return reply


def _read_line(sock: socket.socket) -> bytes:
    chunks: list[bytes] = []
    while True:
        chunk = sock.recv(65536)
        if not chunk:
            raise ConnectionResetError("closed before a full answer")
        chunks.append(chunk)
        if b"\n" in chunk:
            return b"".join(chunks).split(b"\n", 1)[0]
