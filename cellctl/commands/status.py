"""`cellctl status`: what the running daemon is doing, asked over its local control socket
(service.control_socket): the robot link, the camera, the last slice, the flow setpoint and
whether it is held at its safe value, and the open faults.

Exit 0 with the status; 3 when no daemon answers; 1 when the daemon answers with an error;
2 when the socket cannot be used (permissions, a foreign answer).
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable, Mapping
from typing import Any

from cellctl.config import Settings
from cellctl.service.control_socket import ControlSocketError, DaemonNotAnswering, ask

TIMEOUT_S = 2.0
LABEL = 12  # width of the label column


def register(sub: argparse._SubParsersAction, parent: argparse.ArgumentParser) -> None:
    p = sub.add_parser("status", parents=[parent], help="ask the running daemon what it is doing",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--json", action="store_true", help="print the daemon's status as one JSON object")
    p.add_argument("--socket", metavar="PATH", default=None,
                   help="the daemon's control socket; default: service.control_socket")
    p.set_defaults(handler=run_status)


def run_status(args: argparse.Namespace, settings: Settings) -> int:
    path = args.socket or settings.service.control_socket
    try:
        reply = ask(path, "status", timeout_s=TIMEOUT_S)
    except DaemonNotAnswering as exc:
        print(f"cellctl: {exc}", file=sys.stderr)
        return 3
    except ControlSocketError as exc:
        print(f"cellctl: {exc}", file=sys.stderr)
        return 2
    if not reply.get("ok"):
        print(f"cellctl: the daemon at {path} answered an error: {reply.get('error', reply)}",
              file=sys.stderr)
        return 1
    status = reply.get("status")
    if args.json:
        print(json.dumps(status, default=str))
    else:
        print(render(status if isinstance(status, Mapping) else {"status": status}))
    return 0


# --- the human printer: known sections nicely, anything else as key: value, never a crash ---


def _num(value: Any, decimals: int = 2) -> str:
    if isinstance(value, bool) or not isinstance(value, int | float):
        return "?" if value is None else str(value)
    return f"{value:.{decimals}f}" if isinstance(value, float) else str(value)


def _pick(section: Mapping[str, Any], *names: str) -> Any:
    """The first of `names` present (integrators spell keys differently)."""
    return next((section[n] for n in names if n in section), None)


def _rest(section: Mapping[str, Any], used: set[str]) -> str:
    extra = [f"{k}={_value(v)}" for k, v in section.items() if k not in used and v is not None]
    return ("  " + " ".join(extra)) if extra else ""


def _value(value: Any) -> str:
    if isinstance(value, Mapping | list | tuple):
        return json.dumps(value, default=str, separators=(",", ":"))
    return str(round(value, 3)) if isinstance(value, float) else str(value)


LINK_KEYS = {"up", "connected", "robot", "peer", "address", "host"}


def _link(s: Mapping[str, Any]) -> str:
    up = _pick(s, "up", "connected")
    robot = _pick(s, "robot", "peer", "address", "host")
    text = "?" if up is None else ("up" if up else "down")
    return text + (f"  robot {robot}" if robot else "") + _rest(s, LINK_KEYS)


EGM_KEYS = {"live", "peer", "rate_hz", "poses", "age_s"}


def _egm(s: Mapping[str, Any]) -> str:
    """The EGM pose source (robot.egm): live or not, its rate, and what it dropped."""
    live = s.get("live")
    text = "?" if live is None else ("live: gives the poses" if live else "not live")
    return (text + f"  {_num(s.get('rate_hz'), 1)} Hz, {_num(s.get('poses'), 0)} poses, "
            f"age {_num(s.get('age_s'), 3)} s" + _rest(s, EGM_KEYS))


CAMERA_KEYS = {"fps", "frames_dropped", "frames_dropped_in_slot", "dropped"}


def _camera(s: Mapping[str, Any]) -> str:
    dropped = _pick(s, "frames_dropped", "frames_dropped_in_slot", "dropped")
    return (f"{_num(s.get('fps'), 1)} fps, {_num(dropped, 0)} frames dropped"
            + _rest(s, CAMERA_KEYS))


ASBUILT_KEYS = {"layer", "frames", "skipped", "ms_p50", "ms_p99", "next_layer"}


def _asbuilt(s: Mapping[str, Any]) -> str:
    """The as-built map (asbuilt.enabled): what it fuses, what it skipped, and the next
    layer's factors read from it."""
    text = (f"layer {_num(s.get('layer'), 0)}: {_num(s.get('frames'), 0)} frames fused, "
            f"{_num(s.get('skipped'), 0)} skipped (busy), {_num(s.get('ms_p50'))} / "
            f"{_num(s.get('ms_p99'))} ms p50 / p99")
    factors = s.get("next_layer") or {}
    if isinstance(factors, Mapping) and factors:
        text += "; next layer from the map: " + ", ".join(
            f"layer {k} x{_num(v, 3)}" if isinstance(v, int | float) else f"layer {k} none ({v})"
            for k, v in factors.items())
    return text + _rest(s, ASBUILT_KEYS)


SLICE_KEYS = {"bead", "bead_id", "s", "s_mm", "width", "width_mm", "height", "height_mm", "fill",
              "age", "age_s"}


def _last_slice(s: Mapping[str, Any]) -> str:
    return (f"bead {_num(_pick(s, 'bead', 'bead_id'), 0)} at s {_num(_pick(s, 's_mm', 's'), 1)} mm: "
            f"width {_num(_pick(s, 'width_mm', 'width'))} mm, "
            f"height {_num(_pick(s, 'height_mm', 'height'))} mm, fill {_num(s.get('fill'))}, "
            f"{_num(_pick(s, 'age_s', 'age'), 1)} s ago" + _rest(s, SLICE_KEYS))


FLOW_KEYS = {"setpoint", "value", "unit", "safe", "why", "safe_reason", "reason", "closed_loop"}


def _flow(s: Mapping[str, Any]) -> str:
    text = f"{_num(_pick(s, 'setpoint', 'value'))} {s.get('unit') or ''}".rstrip()
    safe = s.get("safe")
    why = _pick(s, "why", "safe_reason", "reason")
    if safe is True:
        text += "  held at the safe value" + (f": {why}" if why else "")
    elif safe is False:
        mode = {True: "closed loop", False: "open loop (feedforward only)"}.get(
            s.get("closed_loop"), "controlling")
        text += f"  {mode}" + (f" ({why})" if why else "")
    elif why:
        text += f"  ({why})"
    return text + _rest(s, FLOW_KEYS)


def _faults(value: Any) -> str:
    """{code: count}, [{code, count}], or [code, ...]."""
    if isinstance(value, Mapping):
        items = [(str(k), v) for k, v in value.items()]
    elif isinstance(value, list | tuple):
        items = [(str(_pick(f, "code") or f), _pick(f, "count", "repeats") or 1)
                 if isinstance(f, Mapping) else (str(f), 1) for f in value]
    else:
        return _value(value)
    return ", ".join(f"{code} × {_num(n, 0)}" for code, n in items) or "none"


SECTIONS: dict[str, tuple[str, Callable[[Any], str]]] = {
    "link": ("link", _link),
    "egm": ("egm", _egm),
    "camera": ("camera", _camera),
    "asbuilt": ("as-built map", _asbuilt),
    "last_slice": ("last slice", _last_slice),
    "flow": ("flow", _flow),
    "faults": ("open faults", _faults),
}


def render(status: Mapping[str, Any]) -> str:
    """A few aligned lines: the known sections first, then every other key as key: value."""
    lines = []
    for key, (label, fmt) in SECTIONS.items():
        if key not in status:
            continue
        value = status[key]
        try:
            text = fmt(value) if (isinstance(value, Mapping) or key == "faults") else _value(value)
        except Exception:  # a shape this printer does not know: show it raw, never crash
            text = _value(value)
        if value is None:
            text = "none" if key in ("last_slice", "faults") else "?"
        lines.append(f"{label + ':':<{LABEL}} {text}")
    for key, value in status.items():
        if key not in SECTIONS:
            lines.append(f"{key + ':':<{LABEL}} {_value(value)}")
    return "\n".join(lines) if lines else "(the daemon reported an empty status)"
