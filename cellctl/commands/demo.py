"""`cellctl demo` (being written)."""

from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction, parent: argparse.ArgumentParser) -> None:
    p = sub.add_parser("demo", parents=[parent], help="(being written)")
    p.set_defaults(handler=lambda args, settings: 1)
