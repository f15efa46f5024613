"""`cellctl fake robot --connect HOST:PORT --job FILE`: the fake IRC5 against any daemon.

Useful beyond the tests: it checks a cell PC (firewall, robot.allow, port) before the robot is
wired. It runs the job once, reconnecting if the link breaks, and prints what it sent.

`cellctl fake valve --listen HOST:PORT`: a Modbus TCP valve with the `actuator:` section's
register map and comms watchdog (devices/fake_valve.py), until Ctrl-C.

`cellctl fake dispenser --pty`: a Nordson EFD Ultimus V on a pseudo-terminal, answering with
the dispenser's RS-232 framing (devices/fake_ultimus.py); it prints the pty's path.

`cellctl fake reference-beads --out DIR`: reference beads through the simulated camera, with
their sizes as laid, for `cellctl calibrate beads` (commands/fake_reference.py).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import sys

from cellctl.commands.fake_dispenser import register_dispenser
from cellctl.commands.fake_reference import register_reference
from cellctl.config import ConfigError, Settings
from cellctl.link.jobs import load_job
from cellctl.link.motion import plan_job
from cellctl.link.protocol import DEFAULT_PORT


def register(sub: argparse._SubParsersAction, parent: argparse.ArgumentParser) -> None:
    p = sub.add_parser("fake", help="fake devices that speak the real protocols",
                       description="Fake devices that speak the real bytes.")
    kinds = p.add_subparsers(dest="device", metavar="DEVICE", required=True)
    from devices.fake_egm import EGM_FAULTS
    from devices.fake_irc5 import FAULTS

    r = kinds.add_parser("robot", parents=[parent], help="a fake IRC5 that calls the daemon",
                         description=__doc__)
    r.add_argument("--connect", metavar="HOST:PORT", default=f"127.0.0.1:{DEFAULT_PORT}",
                   help=f"the daemon's robot port (default 127.0.0.1:{DEFAULT_PORT})")
    r.add_argument("--job", metavar="FILE", required=True, help="job file (config/jobs/*.yaml)")
    r.add_argument("--rate", type=float, default=250.0, metavar="HZ", help="pose rate (default 250)")
    r.add_argument("--jitter-ms", type=float, default=0.0,
                   help="each frame leaves up to this long after it was stamped")
    r.add_argument("--time-scale", type=float, default=1.0,
                   help="run the job this many times faster than real time")
    r.add_argument("--fault", action="append", default=[], choices=FAULTS,
                   help="inject a fault part-way through the job (repeatable)")
    r.add_argument("--egm", metavar="HOST:PORT", default=None,
                   help="also stream the pose by EGM (EgmRobot over UDP) to the daemon's "
                   "robot.egm port, as a controller with option 689-1 does")
    r.add_argument("--egm-rate", type=float, default=250.0, metavar="HZ",
                   help="EGM datagrams per second (default 250: EGM's 4 ms)")
    r.add_argument("--egm-jitter-ms", type=float, default=0.0,
                   help="each EGM datagram leaves up to this long after it was stamped")
    r.add_argument("--egm-fault", action="append", default=[], choices=EGM_FAULTS,
                   help="inject an EGM fault half-way through the job (repeatable)")
    r.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    r.set_defaults(handler=run_robot)

    v = kinds.add_parser("valve", parents=[parent], help="a fake Modbus TCP valve (the actuator's "
                         "register map and watchdog)", description=VALVE_DESCRIPTION)
    v.add_argument("--listen", metavar="HOST:PORT", default=None,
                   help="where to listen (default 127.0.0.1:actuator.port; port 0: any free port)")
    v.add_argument("--fault", action="append", default=[], metavar="KIND[:KEY=VALUE,...]",
                   help="inject a fault (repeatable): silent | exception | drop | delay | ignore, with "
                   "code=N, delay_s=S, after=N requests, times=N, register=R; e.g. "
                   "exception:code=2,after=10 or delay:delay_s=0.05")
    v.set_defaults(handler=run_valve)
    register_dispenser(kinds, parent)
    register_reference(kinds, parent)


VALVE_DESCRIPTION = ("A fake valve that is a real Modbus TCP server, with the register map of the "
                     "configuration's actuator: section (use the same --config as the daemon) and "
                     "its comms watchdog. Runs until Ctrl-C; prints what it saw.")


def run_robot(args: argparse.Namespace, settings: Settings) -> int:
    from devices.fake_egm import FakeEgmConfig
    from devices.fake_irc5 import FakeIRC5, FakeRobotConfig

    address = _host_port("--connect", args.connect, DEFAULT_PORT)
    egm_address = None if args.egm is None else _host_port("--egm", args.egm, 6510)
    if address is None or (args.egm is not None and egm_address is None):
        return 2
    host, port = address
    for name, value, lo, hi in (("--rate", args.rate, 1.0, 2000.0),
                                ("--jitter-ms", args.jitter_ms, 0.0, 1000.0),
                                ("--time-scale", args.time_scale, 0.01, 1000.0),
                                ("--egm-rate", args.egm_rate, 1.0, 2000.0),
                                ("--egm-jitter-ms", args.egm_jitter_ms, 0.0, 1000.0)):
        if not lo <= value <= hi:
            print(f"cellctl: {name} {value:g}: allowed {lo:g} to {hi:g}", file=sys.stderr)
            return 2
    try:
        job = load_job(args.job)
    except ConfigError as exc:
        print(f"cellctl: {exc}", file=sys.stderr)
        return 2
    trajectory = plan_job(job, rate_hz=max(args.rate, 50.0))
    egm = None if egm_address is None else FakeEgmConfig(
        host=egm_address[0], port=egm_address[1], rate_hz=args.egm_rate,
        jitter_s=args.egm_jitter_ms / 1000.0, faults=tuple(args.egm_fault))
    if args.egm_fault and egm is None:
        print("cellctl: --egm-fault needs --egm HOST:PORT", file=sys.stderr)
        return 2
    cfg = FakeRobotConfig(host=host, port=port, rate_hz=args.rate,
                          jitter_s=args.jitter_ms / 1000.0, time_scale=args.time_scale,
                          faults=tuple(args.fault), egm=egm)
    robot = FakeIRC5(trajectory, cfg)
    report = asyncio.run(robot.run())
    summary = {"poses": report.poses, "events": report.events, "sessions": report.sessions,
               "reconnect_ms": [round(v, 2) for v in report.reconnect_ms],
               "rejected": report.rejected, "holds": report.holds,
               "job_s": round(trajectory.duration_s, 2)}
    if robot.egm is not None:
        summary["egm_sent"] = robot.egm.report.sent
        summary["egm_faults"] = robot.egm.report.faults
    print(json.dumps(summary) if args.json else
          "\n".join(f"{k:13} {v}" for k, v in summary.items()))
    return 0


def _host_port(option: str, text: str, example_port: int) -> tuple[str, int] | None:
    """HOST:PORT of a command-line option, or None after saying what was wrong."""
    host, sep, port = text.rpartition(":")
    if not sep or not port.isdigit() or not 0 < int(port) < 65536:
        print(f"cellctl: {option} {text!r}: expected HOST:PORT, e.g. 127.0.0.1:{example_port}",
              file=sys.stderr)
        return None
    return host or "127.0.0.1", int(port)


def run_valve(args: argparse.Namespace, settings: Settings) -> int:
    from cellctl.service.signals import stop_on_signals
    from devices.fake_valve import FakeValve, parse_fault

    cfg = settings.actuator
    listen = args.listen or f"127.0.0.1:{cfg.port}"
    host, sep, port = listen.rpartition(":")
    if not sep or not port.isdigit() or not 0 <= int(port) < 65536:
        print(f"cellctl: --listen {listen!r}: expected HOST:PORT, e.g. 127.0.0.1:{cfg.port}",
              file=sys.stderr)
        return 2
    try:
        faults = [parse_fault(text) for text in args.fault]
        valve = FakeValve(cfg, host=host or "127.0.0.1", port=int(port))
    except ValueError as exc:
        print(f"cellctl: {exc}", file=sys.stderr)
        return 2
    for fault in faults:
        valve.add_fault(fault)

    async def serve() -> int:
        stop = asyncio.Event()
        try:
            await valve.start()
        except (OSError, RuntimeError) as exc:
            print(f"cellctl: fake valve cannot listen on {listen}: {exc}", file=sys.stderr)
            return 1
        hb = cfg.heartbeat_register
        print(f"fake valve listening on {valve.host}:{valve.port}: unit {cfg.unit_id}, setpoint "
              f"register {cfg.register_} ({cfg.counts_per_unit:g} counts/{cfg.unit}, "
              f"{'signed' if cfg.signed else 'unsigned'}), "
              + (f"heartbeat register {hb}, watchdog {3 * cfg.heartbeat_s:g} s" if hb is not None
                 else "no heartbeat watchdog")
              + (f"; faults: {', '.join(args.fault)}" if args.fault else ""), flush=True)
        try:
            with stop_on_signals(stop):
                await stop.wait()
        finally:
            await valve.close()
        print(f"requests {valve.requests}, setpoint writes "
              f"{sum(1 for r, _ in valve.writes if r == cfg.register_)}, watchdog trips "
              f"{valve.watchdog_trips}, setpoint {valve.setpoint:g} {cfg.unit} "
              f"({valve.setpoint_counts} counts)")
        return 0

    return asyncio.run(serve())
