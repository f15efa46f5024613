"""A setpoint in one 16-bit holding register, over Modbus TCP or RTU (`actuator.driver:
modbus-tcp | modbus-rtu`): an analog output behind an I/O module, a regulator's own Modbus
port, a power source's robot interface.

counts = round(offset_counts + clamp(value) * counts_per_unit), written with function 06 and
read back with function 03; a signed register holds two's complement. The value <-> counts
helpers are pure so they can be tested without a device (docs/actuators.md).

Retries are ours, not pymodbus's (pymodbus gets retries=0), so that every failure reaches the
caller as one ActuatorError saying which device, what failed and what to check. A dropped TCP
connection fails the call in flight at once (not after the timeout) and the next call
reconnects: a controller that calls at its loop rate recovers by itself, and a failed call is
never silently turned into a late one.
"""

from __future__ import annotations

import asyncio
import logging
import math

from pymodbus.client import AsyncModbusSerialClient, AsyncModbusTcpClient
from pymodbus.exceptions import ConnectionException, ModbusIOException
from pymodbus.pdu import ModbusPDU

from cellctl.aio import cancel_and_wait
from cellctl.config.schema import ActuatorSection
from cellctl.log import get_logger
from devices.actuator import ActuatorError, ActuatorInfo, ActuatorTimeout

log = get_logger("devices.modbus")

# Exception codes worth a resend: the device said "not now", not "never".
TRANSIENT_CODES = frozenset({0x05, 0x06, 0x0A, 0x0B})

EXCEPTION_HINTS: dict[int, str] = {
    0x01: "ILLEGAL FUNCTION: the device does not take function 03/06 there; check the register "
          "is a holding register (not an input register or coil) in its manual",
    0x02: "ILLEGAL DATA ADDRESS: no such holding register on this unit; check `register` (0-based: "
          "a manual's 40001 is register 0) and unit_id",
    0x03: "ILLEGAL DATA VALUE: the device refused the value; check counts_per_unit, offset_counts "
          "and signed against the range in its manual",
    0x04: "SERVER DEVICE FAILURE: the device failed to act on it (a fault state, or its comms "
          "watchdog has tripped and holds the safe output); check its status and heartbeat",
    0x05: "ACKNOWLEDGE: the device accepted but is still busy with it",
    0x06: "SERVER DEVICE BUSY: the device is busy",
    0x0A: "GATEWAY PATH UNAVAILABLE: the gateway has no route to this unit_id",
    0x0B: "GATEWAY TARGET FAILED TO RESPOND: nothing answered behind the gateway; check unit_id "
          "and the serial side's wiring and settings",
}


# --- value <-> counts (pure) -------------------------------------------------------------------

def register_range(signed: bool) -> tuple[int, int]:
    return (-32768, 32767) if signed else (0, 65535)


def counts_to_value(counts: int, cfg: ActuatorSection) -> float:
    return (counts - cfg.offset_counts) / cfg.counts_per_unit


def value_to_counts(value: float, cfg: ActuatorSection) -> int:
    """The counts for `value`: clamped to [min, max] (NaN -> safe_value), rounded to the nearest
    count (ties to even), and stepped back inside [min, max] when the rounding crossed a bound,
    so the quantised value is never outside the configured range either."""
    if math.isnan(value):
        value = cfg.safe_value
    value = min(max(value, cfg.min), cfg.max)
    counts = round(cfg.offset_counts + value * cfg.counts_per_unit)
    inward = 1 if cfg.counts_per_unit > 0 else -1  # one count up in value
    if counts_to_value(counts, cfg) > cfg.max:
        counts -= inward
    elif counts_to_value(counts, cfg) < cfg.min:
        counts += inward
    lo, hi = register_range(cfg.signed)
    return min(max(counts, lo), hi)


def counts_to_raw(counts: int, signed: bool) -> int:
    """The 16-bit register word for `counts` (two's complement when signed)."""
    lo, hi = register_range(signed)
    if not lo <= counts <= hi:
        raise ValueError(f"{counts} counts do not fit a {'signed' if signed else 'unsigned'} "
                         f"16-bit register ({lo}..{hi})")
    return counts & 0xFFFF


def raw_to_counts(raw: int, signed: bool) -> int:
    return raw - 0x10000 if signed and raw >= 0x8000 else raw


# --- the driver --------------------------------------------------------------------------------

def quiet_pymodbus() -> None:
    """pymodbus logs its own copy of every failure (with frame dumps) to stderr; ours already
    says which device and what to check. Quietened unless someone set its level on purpose."""
    logger = logging.getLogger("pymodbus")
    if logger.level == logging.NOTSET:
        logger.setLevel(logging.CRITICAL)


class ModbusActuator:
    """FlowActuator over Modbus. Not connected until `await connect()`."""

    def __init__(self, cfg: ActuatorSection) -> None:
        if cfg.driver not in ("modbus-tcp", "modbus-rtu"):
            raise ActuatorError(f"ModbusActuator needs actuator.driver modbus-tcp or modbus-rtu, "
                                f"not {cfg.driver}")
        if cfg.heartbeat_register == cfg.register_:
            raise ActuatorError(f"actuator.heartbeat_register ({cfg.heartbeat_register}) is the "
                                f"setpoint register: the heartbeat counter would drive the output")
        self.cfg = cfg
        if cfg.heartbeat_register is not None and \
                3 * cfg.heartbeat_s <= (1 + cfg.retries) * cfg.timeout_s:
            log.warning("actuator heartbeat can stall past the watchdog", heartbeat_s=cfg.heartbeat_s,
                        timeout_s=cfg.timeout_s, retries=cfg.retries,
                        why="a request that times out holds the link, and the heartbeat behind it, "
                        "for (1 + retries) x timeout_s: longer than the device's watchdog "
                        "(3 x heartbeat_s), so one unanswered write trips it")
        where = (f"{cfg.host}:{cfg.port}" if cfg.driver == "modbus-tcp" else
                 f"{cfg.device} {cfg.baudrate} 8{cfg.parity}{cfg.stopbits}")
        self._info = ActuatorInfo(cfg.driver, f"{where} unit {cfg.unit_id} register {cfg.register_}",
                                  cfg.unit, cfg.min, cfg.max, cfg.safe_value, True,
                                  1.0 / abs(cfg.counts_per_unit))
        self._client: AsyncModbusTcpClient | AsyncModbusSerialClient | None = None
        self._open = False
        self._dropped = False  # the link went down since the last (re)connect
        self._in_flight = 0
        self._heartbeat: asyncio.Task | None = None
        self.heartbeats = 0  # heartbeat writes answered (for tests and status)

    @property
    def info(self) -> ActuatorInfo:
        return self._info

    def _name(self) -> str:
        return f"{self.cfg.driver} {self._info.address}"

    # --- link --------------------------------------------------------------------------------

    def _new_client(self) -> AsyncModbusTcpClient | AsyncModbusSerialClient:
        c = self.cfg
        common = {"timeout": c.timeout_s, "retries": 0, "reconnect_delay": 0,
                  "trace_connect": self._on_link}
        if c.driver == "modbus-tcp":
            client = AsyncModbusTcpClient(c.host, port=c.port, **common)
        else:
            client = AsyncModbusSerialClient(c.device, baudrate=c.baudrate, bytesize=8,
                                             parity=c.parity, stopbits=c.stopbits, **common)
        client.set_max_no_responses(1 << 30)  # we decide when a silent link is dead, not pymodbus
        return client

    def _on_link(self, up: bool) -> None:
        """pymodbus's connect/disconnect callback: a drop fails the request in flight now."""
        if up or self._client is None:
            return
        self._dropped = True
        future = getattr(self._client.ctx, "response_future", None)
        if self._in_flight and future is not None and not future.done():
            future.set_exception(ConnectionException("connection lost"))

    async def _link(self) -> AsyncModbusTcpClient | AsyncModbusSerialClient:
        if not self._open or self._client is None:
            raise ActuatorError(f"{self._name()}: not connected (connect() first, or it was closed)")
        if self._client.connected:
            return self._client
        reconnecting = self._dropped
        if not await self._client.connect():
            what = "the link dropped earlier and reconnecting failed" if reconnecting else \
                "cannot connect"
            raise ActuatorError(f"{self._name()}: {what}; {self._connect_hint()}")
        self._dropped = False
        if reconnecting:
            log.warning("actuator reconnected", device=self._name())
        return self._client

    def _connect_hint(self) -> str:
        if self.cfg.driver == "modbus-tcp":
            return ("check the device is powered and reachable (ping it), actuator.host and "
                    "actuator.port (502 on most devices), and that it has a free Modbus TCP "
                    "connection (many I/O modules allow only a few)")
        return ("check actuator.device exists, this user may open it (the dialout group), and no "
                "other program holds it")

    def _silence_hint(self) -> str:
        c = self.cfg
        if c.driver == "modbus-tcp":
            return (f"the TCP link is up, so check unit_id {c.unit_id} (a gateway drops requests "
                    f"for a unit that is not there), that the device is in its Modbus/remote mode, "
                    f"and timeout_s")
        return (f"check the wiring (A/B swapped?), termination, baudrate {c.baudrate}, parity "
                f"{c.parity}, stopbits {c.stopbits} and unit_id {c.unit_id} against the device")

    async def connect(self) -> None:
        quiet_pymodbus()
        if self._client is None:
            self._client = self._new_client()
        self._open = True
        try:
            await self._link()
        except ActuatorError:
            self._open = False
            raise
        if self.cfg.heartbeat_register is not None and self._heartbeat is None:
            self._heartbeat = asyncio.create_task(self._beat(), name="actuator heartbeat")

    async def close(self) -> None:
        self._open = False
        task, self._heartbeat = self._heartbeat, None
        if task is not None:
            await cancel_and_wait(task)
        client, self._client = self._client, None
        if client is not None:
            client.close()

    # --- requests ----------------------------------------------------------------------------

    async def _request(self, what: str, function: int, call) -> ModbusPDU:
        """`call(client)` (a request with this function code) with cfg.retries resends after a
        timeout or a transient refusal."""
        cfg = self.cfg
        attempts = 1 + cfg.retries
        response: ModbusPDU | None = None
        for _attempt in range(attempts):
            client = await self._link()
            self._in_flight += 1
            try:
                response = await call(client)
            except ConnectionException:
                raise ActuatorError(
                    f"{self._name()}: the connection dropped during the {what} (the device closed "
                    f"it, or the network failed); the next call reconnects") from None
            except ModbusIOException:
                if self._dropped:
                    raise ActuatorError(
                        f"{self._name()}: the connection dropped during the {what} (noticed at "
                        f"the timeout); the next call reconnects") from None
                response = None
                continue
            finally:
                self._in_flight -= 1
            got = response.function_code & 0x7F
            if got != function:  # RTU has no transaction id to catch a late answer by
                raise ActuatorError(f"{self._name()}: a reply to function {got:02d} came for the "
                                    f"{what} (function {function:02d}): a late answer or another "
                                    f"master on the line; check timeout_s")
            if not response.isError():
                return response
            if response.exception_code not in TRANSIENT_CODES:
                break
        if response is None:
            raise ActuatorTimeout(
                f"{self._name()}: no answer to the {what} within timeout_s = {cfg.timeout_s:g} s "
                f"({attempts} attempt{'s' if attempts > 1 else ''}); {self._silence_hint()}")
        code = response.exception_code
        hint = EXCEPTION_HINTS.get(code, "not a standard Modbus exception code; see the device's manual")
        raise ActuatorError(f"{self._name()}: the device refused the {what} with Modbus exception "
                            f"code {code:#04x} ({hint})")

    async def _write_counts(self, register: int, counts: int, what: str) -> None:
        raw = counts_to_raw(counts, self.cfg.signed) if register == self.cfg.register_ else counts
        unit = self.cfg.unit_id
        r = await self._request(f"{what} of {counts} counts to register {register}", 6,
                                lambda c: c.write_register(register, raw, device_id=unit))
        if r.address != register or r.registers[:1] != [raw]:
            raise ActuatorError(f"{self._name()}: the device echoed register {r.address} = "
                                f"{r.registers[:1]} for a write of {raw} to register {register}; "
                                f"check nothing else (a gateway, another master) is on this unit")

    async def write(self, value: float) -> float:
        counts = value_to_counts(value, self.cfg)
        await self._write_counts(self.cfg.register_, counts, "setpoint write")
        return counts_to_value(counts, self.cfg)

    async def read(self) -> float:
        reg, unit = self.cfg.register_, self.cfg.unit_id
        r = await self._request(f"read of register {reg}", 3,
                                lambda c: c.read_holding_registers(reg, count=1, device_id=unit))
        if len(r.registers) != 1:
            raise ActuatorError(f"{self._name()}: asked for 1 register, got {len(r.registers)}")
        return counts_to_value(raw_to_counts(r.registers[0], self.cfg.signed), self.cfg)

    async def go_safe(self) -> None:
        await self.write(self.cfg.safe_value)

    # --- heartbeat ---------------------------------------------------------------------------

    async def _beat(self) -> None:
        """Write 1, 2, 3... (mod 65536) to heartbeat_register every heartbeat_s, on a fixed
        schedule; the device's watchdog drops to its safe output when the counter stops. A
        failed beat is logged, never raised: the next one tries again (and reconnects)."""
        reg, period = self.cfg.heartbeat_register, self.cfg.heartbeat_s
        assert reg is not None
        loop = asyncio.get_running_loop()
        due, counter = loop.time(), 0
        while True:
            counter = (counter + 1) & 0xFFFF
            try:
                await self._write_counts(reg, counter, "heartbeat write")
                self.heartbeats += 1
            except ActuatorError as exc:
                log.warning("actuator heartbeat failed", device=self._name(), error=str(exc))
            due = max(due + period, loop.time())  # after a long failure, do not burst to catch up
            await asyncio.sleep(due - loop.time())
