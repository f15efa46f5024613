"""The `cellctl` command line. Each subcommand lives in cellctl/commands/<name>.py and
exposes `register(subparsers)`; every command accepts --config FILE and --set key=value."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from cellctl import __version__
from cellctl.commands import (
    asbuilt,
    calibrate,
    check_config,
    demo,
    fake,
    faults,
    opcua_user,
    profile,
    record,
    replay,
    report,
    run,
    runs,
    simulate,
    status,
    sync,
    valve,
)
from cellctl.config import ConfigError, load_settings
from cellctl.log import configure_logging

COMMANDS = (run, simulate, record, replay, runs, report, asbuilt, faults, status, sync,
            opcua_user, profile, check_config, calibrate, fake, demo, valve)


def common_options() -> argparse.ArgumentParser:
    """Options every subcommand takes (a parent parser)."""
    parent = argparse.ArgumentParser(add_help=False)
    parent.add_argument("--config", metavar="FILE", default=None, action="append",
                        help="cell configuration (YAML); default: the embedded simulated cell. "
                        "Repeatable: later files apply over earlier ones (e.g. --config "
                        "cell.yaml --config CAL.yaml)")
    parent.add_argument("--set", metavar="KEY=VALUE", action="append", default=[],
                        dest="overrides", help="override one setting, e.g. profiler.method=gradient "
                        "(repeatable)")
    return parent


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="cellctl", description=__doc__.splitlines()[0])
    parser.add_argument("--version", action="version", version=f"cellctl {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    parent = common_options()
    for module in COMMANDS:
        module.register(sub, parent)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    # A command that validates a configuration named on its own command line (check-config)
    # applies the --set overrides to that file, not to --config.
    source = getattr(args, "config_from", None)
    path = getattr(args, source) if source else args.config
    try:
        settings = load_settings(path, args.overrides)
    except ConfigError as exc:
        print(f"cellctl: {exc}", file=sys.stderr)
        return 2
    configure_logging(settings.logging.format, settings.logging.level)
    try:
        return int(args.handler(args, settings) or 0)
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:
        return 0
