"""`cellctl check-config FILE`: validate a configuration and print the effective settings."""

from __future__ import annotations

import argparse

import yaml

from cellctl.config import ConfigError, Settings, load_settings


def register(sub: argparse._SubParsersAction, parent: argparse.ArgumentParser) -> None:
    p = sub.add_parser("check-config", parents=[parent], help="validate a configuration file",
                       description="Validate FILE (with any --set overrides) and print the "
                       "effective settings, defaults filled in. Exit 2 on any problem.")
    p.add_argument("file", metavar="FILE", help="configuration to check")
    p.set_defaults(handler=run)


def run(args: argparse.Namespace, _settings: Settings) -> int:
    try:
        settings = load_settings(args.file, args.overrides)
    except ConfigError as exc:
        print(f"cellctl: {exc}")
        return 2
    print(f"# {args.file}: valid")
    print(yaml.safe_dump(settings.model_dump(mode="json"), sort_keys=False, default_flow_style=None))
    return 0
