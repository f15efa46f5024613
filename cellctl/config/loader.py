"""Read YAML, apply `--set` overrides, validate, and explain every problem precisely."""

from __future__ import annotations

import copy
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import yaml
from pydantic import BaseModel, ValidationError

from cellctl.config.errors import _MISSING, ConfigError, ConfigProblem
from cellctl.config.explain import keys_of, problems, read_yaml
from cellctl.config.schema import Settings

_DEFAULTS_DIR = Path(__file__).resolve().parent.parent / "defaults"


def default_config_path() -> Path:
    """The embedded default configuration: the simulated cell (`config/sim.yaml`)."""
    return _DEFAULTS_DIR / "sim.yaml"


def default_job_path() -> Path:
    """The simulated cell's embedded job (`config/jobs/corners_and_curve.yaml`)."""
    return _DEFAULTS_DIR / "job.yaml"


def parse_override(text: str) -> tuple[str, Any]:
    """Split `dotted.key=value`; the value is read as a YAML scalar or flow collection."""
    key, sep, raw = text.partition("=")
    key = key.strip()
    if not sep or not key or any(not part for part in key.split(".")):
        raise ConfigError(
            [ConfigProblem(f"--set {text}", key or "(none)", _MISSING, "expected --set dotted.key=value")]
        )
    try:
        value = yaml.safe_load(raw) if raw.strip() else ""
    except yaml.YAMLError as exc:
        raise ConfigError(
            [ConfigProblem(f"--set {text}", key, raw, f"value is not valid YAML ({exc.problem})")]
        ) from exc
    return key, value


def load_settings(
    path: str | Path | Sequence[str | Path] | None = None, overrides: Sequence[str] = (), *,
    use_default: bool = True
) -> Settings:
    """Load a configuration file (or the embedded default), apply overrides, validate.

    Several files (`--config cell.yaml --config CAL.yaml`) are merged in order, key by key:
    a later file's keys replace the earlier's, so a fragment such as the `profiler.*` of
    `cellctl calibrate beads` applies over the cell's configuration. Raises ConfigError naming
    the file and line, the dotted key, the value and what is allowed.
    """
    paths = [path] if isinstance(path, str | Path) else list(path or [])
    if not paths and use_default:
        paths = [default_config_path()]
    data: dict[str, Any] = {}
    lines: dict[str, int] = {}
    origin: dict[str, str] = {}
    source = "(defaults)"
    for i, one in enumerate(paths):
        one = Path(one)
        more, more_lines = read_yaml(one)
        if i == 0:
            source, data, lines = str(one), more, more_lines
            continue
        _merge(data, more)
        origin.update({k: f"{one}:{n}" for k, n in more_lines.items()})
    return settings_from_data(data, overrides, source, lines, origin)


def _merge(into: dict[str, Any], more: dict[str, Any]) -> None:
    """`more` over `into`, section by section (a value, or a list, replaces wholesale)."""
    for key, value in more.items():
        if isinstance(value, dict) and isinstance(into.get(key), dict):
            _merge(into[key], value)
        else:
            into[key] = copy.deepcopy(value)


def settings_from_data(data: dict[str, Any], overrides: Sequence[str] = (),
                       source: str = "(settings)", lines: dict[str, int] | None = None,
                       origin: dict[str, str] | None = None) -> Settings:
    """Validate settings given as data (a recording's session.json), with overrides.
    `origin` names where a key came from when not `source` (a later file, a --set)."""
    data = copy.deepcopy(data)
    lines = lines or {}
    origin = dict(origin or {})
    for text in overrides:
        key, value = parse_override(text)
        _set_dotted(data, key, value, f"--set {text}")
        origin[key] = f"--set {key}"
    _empty_sections_to_mappings(data, Settings)
    try:
        return Settings.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(problems(exc, Settings, data, source, lines, origin)) from None


def _empty_sections_to_mappings(data: dict[str, Any], model: type[BaseModel]) -> None:
    """`camera:` with nothing under it (YAML null) means an empty section, all defaults."""
    for name, field in keys_of(model).items():
        sub = field.annotation
        if not (isinstance(sub, type) and issubclass(sub, BaseModel)) or name not in data:
            continue
        if data[name] is None:
            data[name] = {}
        if isinstance(data[name], dict):
            _empty_sections_to_mappings(data[name], sub)


def _set_dotted(data: dict[str, Any], key: str, value: Any, source: str) -> None:
    parts = key.split(".")
    cursor = data
    for i, part in enumerate(parts[:-1]):
        if cursor.get(part) is None:
            cursor[part] = {}  # an empty section in the file
        nxt = cursor[part]
        if not isinstance(nxt, dict):
            where = ".".join(parts[: i + 1])
            raise ConfigError(
                [ConfigProblem(source, key, value, f"'{where}' is a value, not a section")]
            )
        cursor = nxt
    cursor[parts[-1]] = value
