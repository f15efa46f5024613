"""Cell configuration: YAML in, typed and validated settings out.

`load_settings` is the one entry point: every command calls it with `--config` and `--set`.
"""

from cellctl.config.errors import ConfigError
from cellctl.config.loader import default_config_path, load_settings, parse_override
from cellctl.config.schema import Settings

__all__ = ["ConfigError", "Settings", "default_config_path", "load_settings", "parse_override"]
