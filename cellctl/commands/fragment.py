"""A configuration fragment written by a calibration (`--out`): loaded first as the
configuration it is meant to be, then written whole or not at all."""

from __future__ import annotations

import os
import sys
from pathlib import Path

import yaml

from cellctl.config import ConfigError
from cellctl.config.loader import settings_from_data


def write_fragment(out: str | Path, text: str, command: str) -> int:
    """0 with `out` written (a .tmp beside it, then renamed over it), or 2 with the reason
    on stderr and nothing written. `command` names the caller in the message."""
    try:
        settings_from_data(yaml.safe_load(text), source=str(out))
    except ConfigError as exc:
        print(f"cellctl: {command}: {exc}; nothing written", file=sys.stderr)
        return 2
    out = Path(out)
    tmp = out.with_name(out.name + ".tmp")
    try:
        tmp.write_text(text, encoding="utf-8")
        os.replace(tmp, out)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        print(f"cellctl: {command}: cannot write {out}: {exc.strerror}", file=sys.stderr)
        return 2
    print(f"# wrote {out}")
    return 0
