"""The MQTT publisher (plant/mqtt.py) against a real mosquitto broker and a real subscriber
(tests/mosquitto.py): everything in order, nothing lost when the broker restarts, a bounded
queue that drops the oldest and says so, the retained state and the last will."""

from __future__ import annotations

import asyncio
import os
import shutil
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
from mosquitto import Broker, Subscriber

from cellctl.config import load_settings
from cellctl.faults import FaultLog
from cellctl.plant.mqtt import MqttPublisher, MqttSetupError

pytestmark = pytest.mark.skipif(
    shutil.which("mosquitto") is None and not Path("/usr/sbin/mosquitto").exists(),
    reason="mosquitto is not installed (scripts/system-deps.sh installs it)")

PREFIX = "plant/test/cell"
BOUND_S = 20.0  # a bound on a hang, never a timing the test depends on


@pytest.fixture
def broker(tmp_path: Path):
    b = Broker(tmp_path)
    b.start()
    yield b
    b.stop()


@pytest.fixture
def subscriber(broker: Broker):
    s = Subscriber(broker.port, f"{PREFIX}/#")
    yield s
    s.close()


def publisher(broker: Broker, faults: FaultLog | None = None, *sets: str,
              state=None) -> MqttPublisher:
    settings = load_settings(None, ["mqtt.enabled=true", f"mqtt.port={broker.port}",
                                    "mqtt.host=127.0.0.1", f"mqtt.prefix={PREFIX}",
                                    "mqtt.reconnect_s=0.05", *sets])
    return MqttPublisher(settings.mqtt, "test", faults or FaultLog(), state=state)


def row(i: int) -> dict:
    return {"run_id": 1, "bead_id": 10 + i // 20, "idx": i % 20, "s_mm": 2.5 * (i % 20),
            "width_mm": 6.0 + 0.001 * i, "ok": 1, "fill": "normal", "height_mm": float("nan")}


async def until(predicate, what: str) -> None:
    """Poll the event loop until `predicate()` holds (bounded: a hang fails, naming `what`)."""
    deadline = asyncio.get_running_loop().time() + BOUND_S
    while not predicate():
        if asyncio.get_running_loop().time() > deadline:
            raise AssertionError(f"not within {BOUND_S} s: {what}")
        await asyncio.sleep(0.01)


def test_slices_go_out_in_order_with_the_state_retained_and_offline_at_the_end(
        broker, subscriber) -> None:
    async def main() -> MqttPublisher:
        pub = publisher(broker, state=lambda: {"job": {"layer": 3}})
        await pub.start()
        pub.put_slices([row(i) for i in range(50)])
        await until(lambda: pub.counters.published == 50, "50 slices acknowledged")
        pub.put_layer({"layer": 0, "slices": 50})
        await pub.close()
        return pub

    pub = asyncio.run(main())
    got = subscriber.wait_for("/slices", 50)
    assert [(m["bead_id"], m["idx"]) for m in got] == [(r["bead_id"], r["idx"]) for r in
                                                       map(row, range(50))]
    assert got[0]["height_mm"] is None  # NaN is not JSON: null
    assert subscriber.wait_for("/layers", 1) == [{"layer": 0, "slices": 50}]
    states = subscriber.wait_for("/state", 2)
    assert states[0]["status"] == "online" and states[0]["job"] == {"layer": 3}
    assert subscriber.wait_for("/state", 2)[-1] == {"status": "offline"}
    assert pub.counters.dropped == 0 and pub.counters.resent == 0


def test_nothing_is_lost_when_the_broker_restarts_mid_stream(broker, subscriber) -> None:
    faults = FaultLog()

    async def main() -> MqttPublisher:
        pub = publisher(broker, faults)
        await pub.start()
        pub.put_slices([row(i) for i in range(30)])
        await until(lambda: pub.counters.published == 30, "the first 30 acknowledged")
        await asyncio.to_thread(broker.stop)
        pub.put_slices([row(i) for i in range(30, 60)])  # queued while the broker is away
        await until(lambda: "MQTT_DOWN" in faults.counts, "the loss noticed and faulted")
        await asyncio.to_thread(broker.start)
        pub.put_slices([row(i) for i in range(60, 90)])
        await until(lambda: pub.counters.published >= 90, "all 90 acknowledged")
        await pub.close()
        return pub

    pub = asyncio.run(main())
    got = subscriber.wait_for("/slices", 90, key=lambda m: (m["bead_id"], m["idx"]))
    keys = [(m["bead_id"], m["idx"]) for m in got]
    want = [(r["bead_id"], r["idx"]) for r in map(row, range(90))]
    # at least once, in order: a message in flight on either leg when the broker went (the
    # publisher's, or the broker's to this persistent session) may come again after it
    deduped = [k for i, k in enumerate(keys) if k not in keys[:i]]
    assert deduped == want
    assert pub.counters.connections == 2 and pub.counters.dropped == 0


def test_a_full_queue_drops_the_oldest_counts_them_and_faults(broker, subscriber) -> None:
    faults = FaultLog()

    async def main() -> MqttPublisher:
        await asyncio.to_thread(broker.stop)
        pub = publisher(broker, faults, "mqtt.buffer=20")
        await pub.start()
        pub.put_slices([row(i) for i in range(25)])  # returns at once: the broker is away
        assert pub.counters.dropped == 5 and pub.snapshot()["queue"] == 20
        await asyncio.to_thread(broker.start)
        await until(lambda: pub.counters.published == 20, "the 20 kept acknowledged")
        await pub.close()
        return pub

    asyncio.run(main())
    got = subscriber.wait_for("/slices", 20)
    assert [m["idx"] for m in got] == list(range(5, 20)) + list(range(0, 5))  # rows 5..24
    assert faults.counts["MQTT_DROPPED"] >= 1
    assert not subscriber.on("/faults")  # its own faults are not queued behind the drops


def test_faults_are_published_with_their_code_and_the_operators_line(broker, subscriber
                                                                     ) -> None:
    faults = FaultLog()

    async def main() -> None:
        pub = publisher(broker, faults)
        faults.subscribe(pub.put_fault)
        await pub.start()
        faults.raise_fault("CAMERA_TIMEOUT", "no frame for 0.5 s", "waiting")
        await until(lambda: pub.counters.published == 1, "the fault acknowledged")
        await pub.close()

    asyncio.run(main())
    (fault,) = subscriber.wait_for("/faults", 1)
    assert fault["code"] == "CAMERA_TIMEOUT" and fault["action"] == "waiting"
    assert fault["message"].startswith("The depth camera sent no frame")


def test_a_publisher_that_dies_leaves_its_last_will(broker, subscriber, tmp_path) -> None:
    """A process killed (kill -9) cannot say goodbye: the broker publishes the will."""
    script = tmp_path / "pub.py"
    script.write_text(textwrap.dedent(f"""
        import asyncio, sys
        from cellctl.config import load_settings
        from cellctl.faults import FaultLog
        from cellctl.plant.mqtt import MqttPublisher
        s = load_settings(None, ["mqtt.enabled=true", "mqtt.port={broker.port}",
                                 "mqtt.host=127.0.0.1", "mqtt.prefix={PREFIX}"])
        async def main():
            pub = MqttPublisher(s.mqtt, "test", FaultLog(), state=lambda: {{}})
            await pub.start()
            while not pub.counters.connections:
                await asyncio.sleep(0.01)
            print("up", flush=True)
            await asyncio.sleep(600)
        asyncio.run(main())
        """))
    proc = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE, text=True,
                            env={**os.environ, "PYTHONPATH": str(Path(__file__).parents[1])})
    try:
        assert proc.stdout.readline().strip() == "up"
        assert subscriber.wait_for("/state", 1)[0]["status"] == "online"
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        proc.stdout.close()
    states = subscriber.wait_for("/state", 2)
    assert states[-1] == {"status": "offline"}


def test_an_unreadable_password_file_is_refused_at_start(broker, tmp_path) -> None:
    pub = publisher(broker, None, "mqtt.username=cell",
                    f"mqtt.password_file={tmp_path / 'missing'}")
    with pytest.raises(MqttSetupError, match="password_file .*missing.*cannot read"):
        pub.prepare()


JOB = """
name: short
speed_mm_s: 40
width_mm: 6.0
layers:
  - height_mm: 2.0
    beads:
      - id: 1
        points: [[0, 0], [40, 0]]
  - height_mm: 2.0
    beads:
      - id: 2
        points: [[40, 0], [0, 0]]
"""


@pytest.mark.xdist_group("cell")
def test_the_daemon_publishes_every_slice_it_stores_and_each_layer(broker, subscriber,
                                                                    tmp_path) -> None:
    """`cellctl record` (the daemon, measuring) with mqtt on: the slices table's rows, each
    once and in the store's order, a summary per layer, the job in the state."""
    import sqlite3

    from cellctl.commands.record import record

    job = tmp_path / "job.yaml"
    job.write_text(JOB)
    db = tmp_path / "cell.sqlite"
    settings = load_settings(None, [
        "robot.listen_port=0", "camera.fps=60", "logging.level=warning", f"store.path={db}",
        "mqtt.enabled=true", "mqtt.host=127.0.0.1", f"mqtt.port={broker.port}",
        f"mqtt.prefix={PREFIX}"])
    summary = asyncio.run(record(settings, tmp_path / "run", str(job), None, False, 2.0))
    con = sqlite3.connect(db)
    con.row_factory = sqlite3.Row
    stored = [dict(r) for r in con.execute("SELECT * FROM slices ORDER BY rowid")]
    con.close()
    assert len(stored) == summary["slices"] > 20
    got = subscriber.wait_for("/slices", len(stored))
    assert [(m["bead_id"], m["idx"]) for m in got] == [(r["bead_id"], r["idx"]) for r in stored]
    assert got[5]["width_mm"] == pytest.approx(stored[5]["width_mm"])
    assert set(got[0]) == set(stored[0])  # the slices table's keys
    layers = subscriber.wait_for("/layers", 2)
    assert [x["layer"] for x in layers] == [0, 1]
    assert sum(x["slices"] for x in layers) == len(stored)
    states = subscriber.wait_for("/state", 2)
    assert any(s.get("job", {}).get("layer") == 1 for s in states)
    assert states[-1] == {"status": "offline"}
