"""The OPC UA server's users (`opcua.users_file`): one `name:hash` line each, the password
kept only as a salted PBKDF2-SHA256 hash, so the file can sit beside the configuration
without giving the passwords away. `cellctl opcua-user NAME --file F` adds or replaces one.

The server asks `UsersFile.get_user` at every session's activation (asyncua's user-manager
interface); a wrong name or password is refused, and anonymous access is off whenever a users
file is set (docs/plant.md, "OPC UA").
"""

from __future__ import annotations

import hashlib
import hmac
import os
import re
from pathlib import Path
from typing import Any

from asyncua.crypto.permission_rules import User, UserRole

ITERATIONS = 200_000  # ~0.1 s a check on this machine: a session's login, not a hot path
SCHEME = "pbkdf2_sha256"
NAME = re.compile(r"[A-Za-z0-9_.@-]{1,64}")


class UsersFileError(Exception):
    """The users file cannot be used: which file, which line, what is wrong."""


def hash_password(password: str, *, salt: bytes | None = None,
                  iterations: int = ITERATIONS) -> str:
    salt = os.urandom(16) if salt is None else salt
    digest = hashlib.pbkdf2_hmac("sha256", password.encode(), salt, iterations)
    return f"{SCHEME}${iterations}${salt.hex()}${digest.hex()}"


def check_password(password: str, stored: str) -> bool:
    scheme, iterations, salt, digest = stored.split("$")
    got = hashlib.pbkdf2_hmac("sha256", password.encode(), bytes.fromhex(salt), int(iterations))
    return scheme == SCHEME and hmac.compare_digest(got.hex(), digest)


def read_users(path: str | Path) -> dict[str, str]:
    """name -> stored hash; UsersFileError naming the line that is not `name:hash`."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise UsersFileError(f"opcua.users_file {path}: cannot read it ({exc.strerror})") from None
    users: dict[str, str] = {}
    for n, line in enumerate(text.splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        name, _, stored = line.partition(":")
        parts = stored.split("$")
        if (not NAME.fullmatch(name) or len(parts) != 4 or parts[0] != SCHEME
                or not parts[1].isdigit()):
            raise UsersFileError(f"opcua.users_file {path} line {n}: not name:{SCHEME}$... "
                                 f"(make lines with `cellctl opcua-user NAME --file {path}`)")
        users[name] = stored
    if not users:
        raise UsersFileError(f"opcua.users_file {path}: no users in it; add one with "
                             f"`cellctl opcua-user NAME --file {path}`")
    return users


def write_user(path: str | Path, name: str, password: str) -> None:
    """Add or replace one user's line (the file created 0600 if new)."""
    if not NAME.fullmatch(name):
        raise UsersFileError(f"user name {name!r}: 1-64 of A-Z a-z 0-9 _ . @ -")
    if len(password) < 8:
        raise UsersFileError("a password of at least 8 characters")
    path = Path(path)
    lines = path.read_text(encoding="utf-8").splitlines() if path.exists() else []
    lines = [ln for ln in lines if ln.partition(":")[0].strip() != name]
    lines.append(f"{name}:{hash_password(password)}")
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w", encoding="utf-8") as f:
        f.write("\n".join(lines) + "\n")


class UsersFile:
    """asyncua's user manager over a users file: a known name with its password is a User;
    anything else (anonymous, a wrong password) is refused."""

    def __init__(self, users: dict[str, str]) -> None:
        self.users = users

    def get_user(self, iserver: Any, username: str | None = None, password: str | None = None,
                 certificate: Any = None) -> User | None:
        stored = self.users.get(username or "")
        if stored is None or password is None or not check_password(password, stored):
            return None
        return User(role=UserRole.User, name=username)
