"""A fake valve that is a real pymodbus server: Modbus TCP (or RTU on a serial port), the
register map from the same `actuator:` section the driver reads (the setpoint register, the
heartbeat register), holding what was written.

It models an I/O module's comms watchdog: with `heartbeat_register` set, once the heartbeat
has changed at least once, a heartbeat that stops changing for 3 x heartbeat_s drops the
setpoint to safe_value and counts a trip; until the heartbeat changes again, setpoint writes
are refused with exception 04 (SERVER DEVICE FAILURE), so the host sees the trip rather than
believing its writes drive the output. Real modules differ here (some accept the write and
hold the safe output); check the module's manual.

Faults on demand (`inject`): "silent" (the request is lost: no answer, nothing applied),
"exception" (answer with a Modbus exception code), "drop" (close the connection without an
answer), "delay" (answer late), "hold" (answer only once `release` is called: a test orders
a late answer against other requests by cause, not by the wall clock), "ignore" (a write is
acknowledged but not applied, as by a device in local mode: only a read-back shows it). Unit
ids other than the configured one get exception 0x0B, as from a gateway with nothing behind it.
"""

from __future__ import annotations

import asyncio
import contextlib
import fcntl
import os
import struct
import termios
import time
import tty
from dataclasses import dataclass

from pymodbus.constants import ExcCodes
from pymodbus.server import ModbusSerialServer, ModbusTcpServer
from pymodbus.simulator import DataType, SimData, SimDevice

from cellctl.aio import cancel_and_wait
from cellctl.config.schema import ActuatorSection
from devices.modbus import counts_to_raw, quiet_pymodbus, raw_to_counts, value_to_counts

FAULTS = ("silent", "exception", "drop", "delay", "hold", "ignore")
WATCHDOG_PERIODS = 3  # heartbeat periods without a change before the watchdog trips


@dataclass
class Fault:
    kind: str  # one of FAULTS
    code: int = int(ExcCodes.DEVICE_FAILURE)  # "exception": the code answered
    delay_s: float = 0.0  # "delay": how late the answer comes
    after: int = 0  # requests answered normally before the fault strikes
    times: int | None = None  # requests it strikes; None: until cleared
    register: int | None = None  # only requests to this register; None: any


class FakeValve:
    """`await start()`, then point a ModbusActuator at `port`; `await close()` when done."""

    def __init__(self, cfg: ActuatorSection, *, host: str = "127.0.0.1", port: int | None = None,
                 serial: str | None = None) -> None:
        if cfg.heartbeat_register == cfg.register_:
            raise ValueError("heartbeat_register must differ from the setpoint register")
        self.cfg = cfg
        self.host, self._port, self.serial = host, cfg.port if port is None else port, serial
        safe = counts_to_raw(value_to_counts(cfg.safe_value, cfg), cfg.signed)
        self.holding: dict[int, int] = {cfg.register_: safe}  # register -> raw 16-bit word
        if cfg.heartbeat_register is not None:
            self.holding[cfg.heartbeat_register] = 0
        self.safe_raw = safe
        self.writes: list[tuple[int, int]] = []  # (register, raw) of every write applied
        self.requests = 0  # requests received for the configured unit, answered or not
        self.watchdog_trips = 0
        self.tripped = False
        self.faults: list[Fault] = []
        self._last_beat: float | None = None
        self._swallow = 0  # responses to throw away (silent / drop)
        self._echo_written = False  # an ignored write still echoes what was sent
        self._sleeping: set[asyncio.Task] = set()  # requests held by a "delay" or "hold" fault
        self._held: list[asyncio.Event] = []  # "hold": one per request held, in arrival order
        self.held = 0  # requests being held by a "hold" fault now
        self._server: ModbusTcpServer | ModbusSerialServer | None = None
        self._watchdog: asyncio.Task | None = None

    # --- what tests look at ------------------------------------------------------------------

    @property
    def setpoint_counts(self) -> int:
        return raw_to_counts(self.holding[self.cfg.register_], self.cfg.signed)

    @property
    def setpoint(self) -> float:
        return (self.setpoint_counts - self.cfg.offset_counts) / self.cfg.counts_per_unit

    @property
    def port(self) -> int:
        """The TCP port listened on (the real one when started with port 0)."""
        if self._server is not None and self.serial is None and self._server.transport:
            return self._server.transport.sockets[0].getsockname()[1]
        return self._port

    # --- faults ------------------------------------------------------------------------------

    def inject(self, kind: str, **kwargs) -> Fault:
        """Add a fault (see `Fault`); several can be active, the first that strikes applies
        (a "delay" or a "hold" then lets the next one apply as well)."""
        if kind not in FAULTS:
            raise ValueError(f"unknown fault {kind!r}; allowed: {', '.join(FAULTS)}")
        return self.add_fault(Fault(kind, **kwargs))

    def add_fault(self, fault: Fault) -> Fault:
        self.faults.append(fault)
        return fault

    def clear_faults(self) -> None:
        self.faults.clear()

    def release(self, n: int | None = None) -> None:
        """Let the first `n` requests held by a "hold" fault answer (None: all), in the order
        they came."""
        take = self._held if n is None else self._held[:n]
        for event in take:
            event.set()
        del self._held[:len(take)]

    def drop_connections(self) -> None:
        """Close every client connection now (a cable pulled, a module rebooted)."""
        if self._server is not None:
            for handler in list(self._server.active_connections.values()):
                if handler.transport:
                    handler.transport.abort()

    # --- server ------------------------------------------------------------------------------

    async def start(self) -> None:
        quiet_pymodbus()
        regs = sorted(self.holding)
        device = SimDevice(self.cfg.unit_id, action=self._action, simdata=[
            SimData(r, values=self.holding[r], datatype=DataType.REGISTERS) for r in regs])
        devices = [device]
        if self.cfg.unit_id != 0:  # id 0 answers every other unit id
            devices.append(SimDevice(0, action=_no_such_unit, simdata=[
                SimData(0, count=65536, datatype=DataType.REGISTERS)]))
        trace = {"trace_packet": self._trace_packet}
        if self.serial is None:
            self._server = ModbusTcpServer(devices, address=(self.host, self._port), **trace)
        else:
            self._server = ModbusSerialServer(devices, port=self.serial, baudrate=self.cfg.baudrate,
                                              parity=self.cfg.parity, stopbits=self.cfg.stopbits,
                                              **trace)
        await self._server.serve_forever(background=True)
        if self.cfg.heartbeat_register is not None:
            self._watchdog = asyncio.create_task(self._watch(), name="fake valve watchdog")

    async def close(self) -> None:
        tasks = [t for t in (self._watchdog, *self._sleeping) if t is not None]
        self._watchdog = None
        await cancel_and_wait(*tasks)
        server, self._server = self._server, None
        if server is not None:
            await server.shutdown()

    async def __aenter__(self) -> FakeValve:
        await self.start()
        return self

    async def __aexit__(self, *exc) -> None:
        await self.close()

    async def serve_until(self, stop: asyncio.Event) -> None:
        await self.start()
        try:
            await stop.wait()
        finally:
            await self.close()

    # --- the device --------------------------------------------------------------------------

    def _trace_packet(self, sending: bool, packet: bytes) -> bytes:
        if sending and self._swallow:
            self._swallow -= 1
            return b""
        return packet

    def _strike(self, register: int) -> list[Fault]:
        """The faults that apply to this request, their counters advanced."""
        hits = []
        for f in self.faults:
            if f.register is not None and f.register != register:
                continue
            if f.after > 0:
                f.after -= 1
                continue
            if f.times is not None:
                if f.times <= 0:
                    continue
                f.times -= 1
            hits.append(f)
            if f.kind not in ("delay", "hold"):
                break
        return hits

    async def _action(self, fc: int, start: int, address: int, count: int, registers: list[int],
                      values: list[int] | None) -> ExcCodes | None:
        """pymodbus calls this on every access to the configured unit: a write (06) calls it
        twice (with the values, then to read the echo), a read (03) once."""
        offset, lost = address - start, False
        if not (fc == 6 and values is None):  # a new request (not a write's echo)
            self.requests += 1
            for fault in self._strike(address):
                if fault.kind == "delay":
                    await self._delay(fault.delay_s)
                elif fault.kind == "hold":
                    await self._hold()
                elif fault.kind == "ignore":
                    lost = values is not None
                    self._echo_written = lost
                elif fault.kind == "exception":
                    return ExcCodes(fault.code)
                else:  # silent, drop: the request is lost, nothing is applied
                    if values is not None:
                        values[:] = [self.holding.get(address + i, 0) for i in range(count)]
                    lost = True
                    self._swallow += 1
                    if fault.kind == "drop":
                        asyncio.get_running_loop().call_soon(self.drop_connections)
                    break
        if values is None:  # a read, or a write's echo: serve what the device holds
            if fc == 6 and self._echo_written:
                self._echo_written = False
                return None
            for i in range(count):
                registers[offset + i] = self.holding.get(address + i, 0)
            return None
        if lost:
            return None
        for i, raw in enumerate(values):
            reg = address + i
            if reg == self.cfg.register_ and self.tripped:
                return ExcCodes.DEVICE_FAILURE
            if reg == self.cfg.heartbeat_register and raw != self.holding[reg]:
                self._last_beat, self.tripped = time.monotonic(), False
            self.holding[reg] = raw
            self.writes.append((reg, raw))
        return None

    async def _hold(self) -> None:
        released = asyncio.Event()
        self._held.append(released)
        self.held += 1
        task = asyncio.current_task()
        assert task is not None
        self._sleeping.add(task)
        try:
            await released.wait()
        finally:
            self.held -= 1
            self._sleeping.discard(task)

    async def _delay(self, seconds: float) -> None:
        task = asyncio.current_task()
        assert task is not None
        self._sleeping.add(task)
        try:
            await asyncio.sleep(seconds)
        finally:
            self._sleeping.discard(task)

    async def _watch(self) -> None:
        period = self.cfg.heartbeat_s
        while True:
            await asyncio.sleep(period / 4)
            if self._last_beat is None or self.tripped:
                continue
            if time.monotonic() - self._last_beat > WATCHDOG_PERIODS * period:
                self.holding[self.cfg.register_] = self.safe_raw
                self.tripped = True
                self.watchdog_trips += 1


async def _no_such_unit(*_args) -> ExcCodes:
    return ExcCodes.GATEWAY_NO_RESPONSE


# --- a serial line for RTU tests ---------------------------------------------------------------

class PtyPair:
    """Two pseudo-terminals joined back to back in this event loop: the fake valve opens one
    path, the driver the other, and bytes cross as on a null-modem cable. (Some kernels refuse
    parity on a pty: use parity N there.)"""

    def __init__(self) -> None:
        self._fds: list[int] = []
        ends = []
        for _ in range(2):
            master, slave = os.openpty()
            tty.setraw(slave)
            self._fds += [master, slave]
            ends.append((master, os.ttyname(slave)))
        (self._a, self.path_a), (self._b, self.path_b) = ends
        self._slave_b = self._fds[3]
        self._loop: asyncio.AbstractEventLoop | None = None
        self.crossed_to_b = 0  # bytes carried from path_a's side to path_b's

    def unread_at_b(self) -> int:
        """Bytes that reached path_b's end and nobody there has read yet: 0 once the program
        on path_b has taken everything sent to it (a test orders what it sends next by that)."""
        return struct.unpack("i", fcntl.ioctl(self._slave_b, termios.FIONREAD, b"\0" * 4))[0]

    def start(self) -> None:
        self._loop = asyncio.get_running_loop()
        self._loop.add_reader(self._a, self._pump, self._a, self._b)
        self._loop.add_reader(self._b, self._pump, self._b, self._a)

    def _pump(self, src: int, dst: int) -> None:
        # We hold both slave ends open, so a read does not fail with EIO when a side closes.
        with contextlib.suppress(OSError):  # a full buffer: the bytes are lost, as on a cable
            n = os.write(dst, os.read(src, 4096))
            if dst == self._b:
                self.crossed_to_b += n

    def close(self) -> None:
        if self._loop is not None:
            self._loop.remove_reader(self._a)
            self._loop.remove_reader(self._b)
            self._loop = None
        for fd in self._fds:
            os.close(fd)
        self._fds = []


def parse_fault(text: str) -> Fault:
    """`KIND[:key=value,...]` with Fault's fields, e.g. `exception:code=2,after=10`,
    `delay:delay_s=0.05`, `silent:after=100,times=3`, `drop:register=0` (the CLI's --fault)."""
    kind, _, rest = text.partition(":")
    given = tuple(k for k in FAULTS if k != "hold")  # nothing on a command line can release it
    if kind not in given:
        raise ValueError(f"unknown fault {kind!r}; allowed: {', '.join(given)}")
    fields: dict[str, float | int] = {}
    allowed = {"code": int, "delay_s": float, "after": int, "times": int, "register": int}
    for item in filter(None, rest.split(",")):
        key, sep, value = item.partition("=")
        if not sep or key not in allowed:
            raise ValueError(f"fault {text!r}: expected key=value with key one of "
                             f"{', '.join(allowed)}")
        try:
            fields[key] = allowed[key](value)
        except ValueError:
            raise ValueError(f"fault {text!r}: {key} must be a number, not {value!r}") from None
    if "code" in fields and fields["code"] not in {int(c) for c in ExcCodes}:
        raise ValueError(f"fault {text!r}: code must be a Modbus exception code "
                         f"({', '.join(str(int(c)) for c in ExcCodes)})")
    if not 0.0 <= fields.get("delay_s", 0.0) <= 60.0:
        raise ValueError(f"fault {text!r}: delay_s allowed 0 to 60")
    if min(fields.get("after", 0), fields.get("times", 0)) < 0:
        raise ValueError(f"fault {text!r}: after and times must not be negative")
    return Fault(kind, **fields)
