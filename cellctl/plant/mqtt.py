"""The cell's state, slices, faults and layer summaries to an MQTT broker (issue 17;
docs/plant.md), for the plant's historians and dashboards.

Topics, under `mqtt.prefix` (default `cellctl/<cell.name>`):
- `state`: retained, QoS 1: the daemon's status (`cellctl status`) with `"status": "online"`,
  on every job event and at least every `mqtt.state_every_s`; the last will, and the last
  message of an orderly stop, is `{"status": "offline"}`;
- `slices`: QoS 1, one JSON object per slice as the store committed it, with the `slices`
  table's keys (`run_id`, `bead_id`, `idx`, `s_mm`, `width_mm`, ...). What leaves the cell is
  what the cell's database holds, in the order it was committed;
- `faults`: QoS 1, each logged fault (code, severity, message, detail, action, time);
- `layers`: QoS 1, a summary at each layer's end (`RunStore.layer_summary`).

It never blocks the daemon: the daemon's callbacks only append to a bounded queue, and one
task of the daemon's loop sends from it, one message in flight at a time (aiomqtt's publish
waits for the broker's PUBACK). A message leaves the queue only when the broker has
acknowledged it, so when the broker goes away the message being sent is sent again after
the reconnection: every message arrives, in order, at least once (a subscriber that must not
count one twice keys slices on run_id, bead_id, idx). While the broker is away the queue
keeps up to `mqtt.buffer` messages; beyond that the oldest is dropped, counted and faulted
(MQTT_DROPPED). The connection's loss is MQTT_DOWN; the publisher reconnects every
`mqtt.reconnect_s` by itself.
"""

from __future__ import annotations

import asyncio
import json
import math
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import aiomqtt

from cellctl.aio import cancel_and_wait, wait_set
from cellctl.config.schema import MqttSection
from cellctl.faults import Fault, FaultLog
from cellctl.log import get_logger

log = get_logger("cellctl.mqtt")
SEND_TIMEOUT_S = 10.0  # a broker that takes a message but never acknowledges it: reconnect
FLUSH_S = 3.0  # at the daemon's stop: this long at most to send what is queued
OFFLINE = json.dumps({"status": "offline"})


class MqttSetupError(Exception):
    """The `mqtt.*` settings cannot be used (a password file that cannot be read)."""


@dataclass(frozen=True, slots=True)
class Outgoing:
    topic: str
    payload: str


@dataclass
class MqttCounters:
    queued: int = 0  # messages handed to the publisher
    published: int = 0  # acknowledged by the broker
    dropped: int = 0  # the oldest, when the queue was full
    resent: int = 0  # sent again after a connection was lost while it was in flight
    connections: int = 0  # successful connections (1 + reconnections)


class MqttPublisher:
    """See the module docstring. `state` gives the daemon's status for the `state` topic.
    The put methods may be called from any thread; `start`, `close` from the daemon's loop."""

    def __init__(self, cfg: MqttSection, cell_name: str, faults: FaultLog, *,
                 state: Callable[[], dict[str, Any]] | None = None) -> None:
        self.cfg = cfg
        self.prefix = cfg.prefix or f"cellctl/{cell_name}"
        self.client_id = cfg.client_id or f"cellctl-{cell_name}"[:64]
        self.faults = faults
        self.counters = MqttCounters()
        self.connected = False
        self._state = state
        self._password: str | None = None
        self._queue: deque[Outgoing] = deque()
        self._lock = threading.Lock()  # the queue's bound: a put from a device thread too
        self._loop: asyncio.AbstractEventLoop | None = None
        self._wake = asyncio.Event()
        self._closing = asyncio.Event()
        self._task: asyncio.Task | None = None
        self._state_due = True

    def topic(self, name: str) -> str:
        return f"{self.prefix}/{name}"

    # --- what the daemon hands over (never blocks) ------------------------------------------

    def put_slices(self, rows: list[dict[str, Any]]) -> None:
        """The slice rows the store has just committed (RunStore.on_commit)."""
        for row in rows:
            self._put(Outgoing(self.topic("slices"), _dumps(row)))

    def put_fault(self, fault: Fault) -> None:
        """A logged fault (FaultLog.subscribe). The publisher's own faults go to the state's
        counters instead: a full queue would only drop another message for them."""
        if fault.code.startswith("MQTT_"):
            return
        self._put(Outgoing(self.topic("faults"), _dumps(
            {k: v for k, v in asdict(fault).items() if k != "monotonic"})))

    def put_layer(self, summary: dict[str, Any]) -> None:
        self._put(Outgoing(self.topic("layers"), _dumps(summary)))

    def state_changed(self) -> None:
        """A job event: the retained state goes out before the next queued message."""
        self._state_due = True
        self._kick()

    def _put(self, msg: Outgoing) -> None:
        with self._lock:
            dropped = len(self._queue) >= self.cfg.buffer
            if dropped:
                self._queue.popleft()
                self.counters.dropped += 1
            self._queue.append(msg)
            self.counters.queued += 1
        if dropped:
            self.faults.raise_fault(
                "MQTT_DROPPED", f"{self.counters.dropped} messages dropped so far: the broker "
                f"{self.cfg.host}:{self.cfg.port} is away and mqtt.buffer ({self.cfg.buffer}) "
                f"is full", "the oldest queued message was dropped")
        self._kick()

    def _kick(self) -> None:
        loop = self._loop
        if loop is None or loop.is_closed():
            return
        try:
            running = asyncio.get_running_loop()
        except RuntimeError:
            running = None
        if running is loop:
            self._wake.set()
        else:
            loop.call_soon_threadsafe(self._wake.set)

    # --- the sending task -------------------------------------------------------------------

    def prepare(self) -> None:
        """Read what the settings point at (the password file); MqttSetupError if it cannot."""
        if self.cfg.password_file is not None:
            path = Path(self.cfg.password_file)
            try:
                self._password = path.read_text(encoding="utf-8").strip()
            except OSError as exc:
                raise MqttSetupError(f"mqtt.password_file {path}: cannot read it "
                                     f"({exc.strerror}); give a readable file holding the "
                                     f"broker password") from None
        for key in ("tls_ca", "tls_cert", "tls_key"):
            name = getattr(self.cfg, key)
            if name is not None and not Path(name).is_file():
                raise MqttSetupError(f"mqtt.{key} {name}: no such file")

    async def start(self) -> None:
        """The sending task, in the running loop. It connects by itself (and again after a
        loss); start does not wait for the broker."""
        self.prepare()
        self._loop = asyncio.get_running_loop()
        self._task = asyncio.create_task(self._run(), name="mqtt")

    async def close(self) -> None:
        """Send what is queued (at most FLUSH_S), then the offline state, and disconnect."""
        if self._task is None:
            return
        self._closing.set()
        self._wake.set()
        try:
            async with asyncio.timeout(FLUSH_S + 2.0):
                await asyncio.shield(self._task)
        except TimeoutError:
            await cancel_and_wait(self._task)
        self._task = None
        if self._queue:
            log.warning("mqtt_unsent", messages=len(self._queue), **asdict(self.counters))

    def snapshot(self) -> dict[str, Any]:
        return {"connected": self.connected, "queue": len(self._queue), **asdict(self.counters)}

    def _client(self) -> aiomqtt.Client:
        c = self.cfg
        tls = (aiomqtt.TLSParameters(ca_certs=c.tls_ca, certfile=c.tls_cert, keyfile=c.tls_key)
               if c.tls_ca is not None else None)
        return aiomqtt.Client(
            c.host, c.port, identifier=self.client_id, username=c.username,
            password=self._password, keepalive=c.keepalive_s, tls_params=tls,
            timeout=SEND_TIMEOUT_S,
            will=aiomqtt.Will(self.topic("state"), OFFLINE, qos=1, retain=True))

    async def _run(self) -> None:
        down_since: float | None = None
        while True:
            try:
                async with self._client() as client:
                    self.connected = True
                    self.counters.connections += 1
                    if down_since is not None:
                        log.info("mqtt_reconnected", after_s=round(time.monotonic() - down_since, 2))
                    down_since = None
                    self._state_due = True
                    await self._send(client)
                    await client.publish(self.topic("state"), OFFLINE, qos=1, retain=True,
                                         timeout=SEND_TIMEOUT_S)
                    self.connected = False
                    return
            except (aiomqtt.MqttError, OSError) as exc:
                self.connected = False
                if down_since is None:
                    down_since = time.monotonic()
                    self.faults.raise_fault(
                        "MQTT_DOWN", f"{self.cfg.host}:{self.cfg.port}: {exc}; "
                        f"{len(self._queue)} messages queued",
                        f"reconnecting every {self.cfg.reconnect_s:g} s")
                if self._closing.is_set():
                    return  # stopping with no broker: the will says offline
                await wait_set(self._closing, self.cfg.reconnect_s)

    async def _send(self, client: aiomqtt.Client) -> None:
        """The queue, in order, until closing (then what is left, within FLUSH_S)."""
        last_state = -math.inf
        flush_until: float | None = None
        while True:
            now = time.monotonic()
            if self._closing.is_set() and flush_until is None:
                flush_until = now + FLUSH_S
            if flush_until is not None and (not self._queue or now > flush_until):
                return
            if self._state is not None and flush_until is None and (
                    self._state_due or now - last_state >= self.cfg.state_every_s):
                self._state_due = False
                last_state = now
                await client.publish(self.topic("state"), self._state_payload(), qos=1,
                                     retain=True, timeout=SEND_TIMEOUT_S)
            if self._queue:
                msg = self._queue[0]
                try:
                    await client.publish(msg.topic, msg.payload, qos=1,
                                         timeout=SEND_TIMEOUT_S)
                except aiomqtt.MqttError:
                    self.counters.resent += 1  # it stays first: sent again after reconnecting
                    raise
                with self._lock:
                    if self._queue and self._queue[0] is msg:  # not dropped meanwhile
                        self._queue.popleft()
                self.counters.published += 1
                continue
            self._wake.clear()
            if self._queue or self._closing.is_set():
                continue
            wait = self.cfg.state_every_s - (time.monotonic() - last_state)
            await wait_set(self._wake, max(wait, 0.01))

    def _state_payload(self) -> str:
        try:
            state = self._state() if self._state is not None else {}
        except Exception as exc:  # noqa: BLE001  (a status bug must not stop the publisher)
            log.warning("mqtt_state_failed", error=repr(exc))
            state = {}
        return _dumps({**state, "status": "online", "mqtt": self.snapshot()})


def _dumps(obj: Any) -> str:
    """JSON with NaN and infinities as null (a broker's consumers read strict JSON)."""
    return json.dumps(_finite(obj), separators=(",", ":"), default=str)


def _finite(obj: Any) -> Any:
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_finite(v) for v in obj]
    return obj
