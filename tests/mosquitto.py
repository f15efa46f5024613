"""A real MQTT broker for the tests: mosquitto (Debian's package, installed by
scripts/system-deps.sh) on a free loopback port, with persistence on, so a subscriber's
session (its subscriptions and the QoS 1 messages queued for it) outlives a restart as it
would on a plant's broker. `restart()` stops it (SIGTERM: it saves its sessions) and starts it
again on the same port. And a subscriber, paho's client in its own thread, with a persistent
session."""

from __future__ import annotations

import getpass
import json
import shutil
import socket
import subprocess
import threading
import time
from collections.abc import Callable, Hashable
from pathlib import Path

import paho.mqtt.client as paho
from ports import free_port

START_S = 10.0  # a bound on a broker that does not come up, not a timing


class Broker:
    def __init__(self, workdir: Path) -> None:
        self.exe = shutil.which("mosquitto") or "/usr/sbin/mosquitto"
        self.dir = workdir
        self.port = free_port()
        self.conf = workdir / "mosquitto.conf"
        self.conf.write_text(
            # `user`: as root mosquitto would drop to its own user, which cannot write here
            f"user {getpass.getuser()}\n"
            f"listener {self.port} 127.0.0.1\nallow_anonymous true\npersistence true\n"
            f"persistence_location {workdir}/\nlog_dest file {workdir}/mosquitto.log\n")
        self.proc: subprocess.Popen | None = None

    def start(self) -> None:
        self.proc = subprocess.Popen([self.exe, "-c", str(self.conf)], stdin=subprocess.DEVNULL,
                                     stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        deadline = time.monotonic() + START_S
        while True:
            try:
                socket.create_connection(("127.0.0.1", self.port), 0.2).close()
                return
            except OSError:
                if self.proc.poll() is not None or time.monotonic() > deadline:
                    raise RuntimeError(f"mosquitto did not start: {self.log()}") from None
                time.sleep(0.02)

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(10.0)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self.proc = None

    def restart(self) -> None:
        self.stop()
        self.start()

    def log(self) -> str:
        path = self.dir / "mosquitto.log"
        return path.read_text(errors="replace")[-2000:] if path.exists() else ""


class Subscriber:
    """Every message on `topic` (a filter), in arrival order, from a persistent QoS 1 session
    that reconnects by itself."""

    def __init__(self, port: int, topic: str, client_id: str = "test-subscriber") -> None:
        self.messages: list[tuple[str, bytes, bool]] = []  # (topic, payload, retained)
        self.subscribed = threading.Event()
        self._lock = threading.Lock()
        c = paho.Client(paho.CallbackAPIVersion.VERSION2, client_id=client_id,
                        clean_session=False)
        c.reconnect_delay_set(0.05, 0.2)

        def on_connect(client, userdata, flags, reason, properties) -> None:
            client.subscribe(topic, qos=1)

        def on_subscribe(client, userdata, mid, reasons, properties) -> None:
            self.subscribed.set()

        def on_message(client, userdata, msg) -> None:
            with self._lock:
                self.messages.append((msg.topic, msg.payload, bool(msg.retain)))

        c.on_connect, c.on_subscribe, c.on_message = on_connect, on_subscribe, on_message
        c.connect("127.0.0.1", port, keepalive=10)
        c.loop_start()
        self.client = c
        if not self.subscribed.wait(START_S):
            raise RuntimeError("the subscriber could not subscribe")

    def on(self, suffix: str) -> list[dict]:
        """The JSON payloads of the messages whose topic ends with `suffix`."""
        with self._lock:
            return [json.loads(p) for t, p, _ in self.messages if t.endswith(suffix)]

    def wait_for(self, suffix: str, count: int, timeout_s: float = 20.0,
                 key: Callable[[dict], Hashable] | None = None) -> list[dict]:
        """At least `count` messages on `suffix` (a bound on a hang, not a timing); with `key`,
        at least `count` distinct keys, so a redelivery (QoS 1 is at least once) does not end
        the wait before the last messages have come."""
        deadline = time.monotonic() + timeout_s

        def seen(got: list[dict]) -> int:
            return len(got) if key is None else len({key(m) for m in got})

        while seen(got := self.on(suffix)) < count and time.monotonic() < deadline:
            time.sleep(0.02)
        return got

    def close(self) -> None:
        self.client.disconnect()
        self.client.loop_stop()
        # paho closes the socket pair that wakes its thread only when the client is collected
        # (Client.__del__): close it now, or the suite's leak check sees two sockets left
        self.client._reset_sockets()
