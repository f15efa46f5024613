"""Read YAML, apply `--set` overrides, validate, and explain every problem precisely."""

from __future__ import annotations

import difflib
import types
import typing
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any, Literal, get_args, get_origin

import annotated_types as at
import yaml
from pydantic import BaseModel, ValidationError
from pydantic.fields import FieldInfo

from cellctl.config.errors import _MISSING, ConfigError, ConfigProblem
from cellctl.config.schema import Settings

_DEFAULTS_DIR = Path(__file__).resolve().parent.parent / "defaults"


def default_config_path() -> Path:
    """The embedded default configuration: the simulated cell (`config/sim.yaml`)."""
    return _DEFAULTS_DIR / "sim.yaml"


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
    path: str | Path | None = None, overrides: Sequence[str] = (), *, use_default: bool = True
) -> Settings:
    """Load a configuration file (or the embedded default), apply overrides, validate.

    Raises ConfigError naming the file and line, the dotted key, the value and what is allowed.
    """
    if path is None and use_default:
        path = default_config_path()
    data: dict[str, Any] = {}
    lines: dict[str, int] = {}
    source = "(defaults)"
    if path is not None:
        path = Path(path)
        source = str(path)
        data, lines = _read_yaml(path)
    origin: dict[str, str] = {}
    for text in overrides:
        key, value = parse_override(text)
        _set_dotted(data, key, value, f"--set {text}")
        origin[key] = f"--set {key}"
    _empty_sections_to_mappings(data, Settings)
    try:
        return Settings.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(_problems(exc, data, source, lines, origin)) from None


def _empty_sections_to_mappings(data: dict[str, Any], model: type[BaseModel]) -> None:
    """`camera:` with nothing under it (YAML null) means an empty section, all defaults."""
    for name, field in model.model_fields.items():
        sub = field.annotation
        if not (isinstance(sub, type) and issubclass(sub, BaseModel)) or name not in data:
            continue
        if data[name] is None:
            data[name] = {}
        if isinstance(data[name], dict):
            _empty_sections_to_mappings(data[name], sub)


def _read_yaml(path: Path) -> tuple[dict[str, Any], dict[str, int]]:
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError(f"cannot read configuration {path}: {exc.strerror}") from None
    try:
        node = yaml.compose(text, Loader=yaml.SafeLoader)
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f"{path}:{mark.line + 1}" if mark is not None else str(path)
        raise ConfigError(f"{where}: not valid YAML: {getattr(exc, 'problem', exc)}") from None
    if data is None:
        return {}, {}
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: the top level must be a mapping of sections, got {type(data).__name__}")
    lines: dict[str, int] = {}
    _index_lines(node, "", lines)
    return data, lines


def _index_lines(node: yaml.Node, prefix: str, out: dict[str, int]) -> None:
    if isinstance(node, yaml.MappingNode):
        for key_node, value_node in node.value:
            key = f"{prefix}.{key_node.value}" if prefix else str(key_node.value)
            out[key] = key_node.start_mark.line + 1
            _index_lines(value_node, key, out)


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


def _problems(
    exc: ValidationError,
    data: dict[str, Any],
    source: str,
    lines: dict[str, int],
    origin: dict[str, str],
) -> list[ConfigProblem]:
    problems = []
    for err in exc.errors(include_url=False):
        loc = [str(p) for p in err["loc"]]
        key = ".".join(loc) if loc else "(top level)"
        value = _lookup(data, loc)
        where = _where(key, source, lines, origin)
        problems.append(ConfigProblem(where, key, value, _explain(err, loc)))
    return problems


def _where(key: str, source: str, lines: dict[str, int], origin: dict[str, str]) -> str:
    # An override inside a failing section (a rule across its keys) is the likely cause.
    inside = [o for k, o in origin.items() if k.startswith(key + ".")]
    if inside:
        return ", ".join(inside)
    probe = key
    while probe:
        if probe in origin:
            return origin[probe]
        if probe in lines:
            return f"{source}:{lines[probe]}"
        probe = probe.rpartition(".")[0]
    return source


def _lookup(data: Any, loc: list[str]) -> object:
    cursor = data
    for part in loc:
        if isinstance(cursor, dict) and part in cursor:
            cursor = cursor[part]
        elif isinstance(cursor, list | tuple) and part.isdigit() and int(part) < len(cursor):
            cursor = cursor[int(part)]
        else:
            return _MISSING
    return cursor


def _explain(err: dict[str, Any], loc: list[str]) -> str:
    kind = err["type"]
    if kind == "extra_forbidden":
        parent = _model_at(Settings, loc[:-1])
        allowed = sorted(parent.model_fields) if parent else []
        hint = difflib.get_close_matches(loc[-1], allowed, n=1)
        msg = "unknown key"
        if hint:
            msg += f"; did you mean '{hint[0]}'?"
        return msg + f" (allowed here: {', '.join(allowed)})"
    allowed = describe_allowed(loc)
    reason = err["msg"]
    if kind.startswith("value_error"):
        reason = reason.removeprefix("Value error, ")
    return f"{reason}" + (f" (allowed: {allowed})" if allowed else "")


def _model_at(model: type[BaseModel], loc: Iterable[str]) -> type[BaseModel] | None:
    current: Any = model
    for part in loc:
        if not (isinstance(current, type) and issubclass(current, BaseModel)):
            return None
        field = current.model_fields.get(part)
        if field is None:
            return None
        current = field.annotation
    return current if isinstance(current, type) and issubclass(current, BaseModel) else None


def describe_allowed(loc: Sequence[str]) -> str:
    """Human description of what a key accepts, read from the schema itself."""
    current: Any = Settings
    field = None
    for part in loc:
        if isinstance(current, type) and issubclass(current, BaseModel) and part in current.model_fields:
            field = current.model_fields[part]
            current = field.annotation
        else:
            break
    if field is None:
        return ""
    if isinstance(current, type) and issubclass(current, BaseModel):
        return f"a section with keys {', '.join(sorted(current.model_fields))}"
    extra = field.json_schema_extra if isinstance(field.json_schema_extra, dict) else {}
    text = str(extra["allowed"]) if "allowed" in extra else _type_text(current)
    bounds = bounds_text(field)
    if bounds:
        text += " " + " and ".join(bounds)
    if field.description:
        text += f"; {field.description}"
    return text


def bounds_text(field: FieldInfo) -> list[str]:
    """The numeric bounds and length limits of a field, as short phrases (">= 0.0")."""
    out = []
    for meta in field.metadata:
        for cls, attr, sym in ((at.Ge, "ge", ">="), (at.Gt, "gt", ">"), (at.Le, "le", "<="),
                               (at.Lt, "lt", "<")):
            if isinstance(meta, cls):
                out.append(f"{sym} {getattr(meta, attr)}")
        if isinstance(meta, at.MinLen):
            out.append(f"at least {meta.min_length} characters")
        if isinstance(meta, at.MaxLen):
            out.append(f"at most {meta.max_length} characters")
    return out


def _type_text(annotation: Any) -> str:
    origin = get_origin(annotation)
    if origin is Literal:
        return "one of " + ", ".join(repr(a) for a in get_args(annotation))
    if origin in (typing.Union, types.UnionType):
        return " or ".join(_type_text(a) for a in get_args(annotation))
    if origin is list:
        args = get_args(annotation)
        return f"a list of ({_type_text(args[0])})" if args else "a list"
    if origin is tuple:
        args = get_args(annotation)
        return f"a list of {len(args)} ({_type_text(args[0])})" if args else "a list"
    names = {bool: "true or false", int: "an integer", float: "a number", str: "a string"}
    return names.get(annotation, getattr(annotation, "__name__", str(annotation)))
