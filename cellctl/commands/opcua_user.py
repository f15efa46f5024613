"""`cellctl opcua-user NAME --file USERS`: add a user to the OPC UA server's users file
(`opcua.users_file`), or give one a new password. The password is read from the terminal
(twice) or, when standard input is not a terminal, from its first line; the file keeps only
a salted PBKDF2-SHA256 hash (cellctl/plant/opcua_users.py). The daemon reads the file when it
starts: restart it to take a change."""

from __future__ import annotations

import argparse
import getpass
import sys

from cellctl.config import Settings


def register(sub: argparse._SubParsersAction, parent: argparse.ArgumentParser) -> None:
    p = sub.add_parser("opcua-user", parents=[parent], help="add a user to the OPC UA users "
                       "file", description=__doc__)
    p.add_argument("name", help="the user name (1-64 of A-Z a-z 0-9 _ . @ -)")
    p.add_argument("--file", metavar="USERS", default=None,
                   help="the users file (default: opcua.users_file)")
    p.set_defaults(handler=run)


def run(args: argparse.Namespace, settings: Settings) -> int:
    from cellctl.plant.opcua_users import UsersFileError, write_user

    path = args.file or settings.opcua.users_file
    if path is None:
        print("cellctl: no users file given: --file USERS or opcua.users_file", file=sys.stderr)
        return 2
    if sys.stdin.isatty():
        password = getpass.getpass(f"password for {args.name}: ")
        if getpass.getpass("again: ") != password:
            print("cellctl: the two passwords differ; nothing written", file=sys.stderr)
            return 2
    else:
        password = sys.stdin.readline().rstrip("\n")
    try:
        write_user(path, args.name, password)
    except (UsersFileError, OSError) as exc:
        print(f"cellctl: {exc}; nothing written", file=sys.stderr)
        return 2
    print(f"{args.name}: written to {path}")
    return 0
