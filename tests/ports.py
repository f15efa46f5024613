"""A loopback TCP port that is free now: for a server a test starts there, or, since nothing
listens on it, for a connection that must be refused."""

from __future__ import annotations

import socket


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])
