"""The OPC UA server (plant/opcua.py) against a real asyncua client: the Machinery model
(identification, MachineryItemState), the live values as the daemon publishes them, faults as
events, who may log in (anonymous on localhost only, users, Basic256Sha256 with trusted
client certificates), and the daemon's job seen change by change as the robot reports it.

Each server costs ~3 s of CPU to build (asyncua's base address space and the DI and
Machinery nodesets), so tests share one where they can. Waits are bounded only against a
hang: every assertion is on what arrived and in which order."""

from __future__ import annotations

import asyncio
import time
from pathlib import Path

import pytest
from asyncua import Client, ua
from asyncua.crypto import cert_gen, security_policies
from cryptography import x509
from cryptography.hazmat.primitives.serialization import Encoding
from cryptography.x509.oid import ExtendedKeyUsageOID
from ports import free_port

from cellctl.config import ConfigError, load_settings
from cellctl.faults import FaultLog
from cellctl.plant.opcua import (
    CELLCTL_URI,
    DI_URI,
    MACHINERY_URI,
    OpcUaServer,
    OpcUaSetupError,
    machine_state,
    view_of,
)
from cellctl.plant.opcua_users import UsersFileError, check_password, read_users, write_user

BOUND_S = 30.0  # a bound on a hang, never a timing the test depends on
CELL = "cell-7"


def settings(*extra: str, port: int | None = None):
    return load_settings(None, ["opcua.enabled=true", "cell.name=" + CELL,
                                f"opcua.endpoint=opc.tcp://127.0.0.1:{port or free_port()}/cellctl",
                                "opcua.serial_number=SN-0042", "opcua.year_of_construction=2026",
                                *extra])


@pytest.fixture(scope="module")
def server():
    srv = OpcUaServer(settings().opcua, CELL, software="9.9.9")
    asyncio.run(srv.start())
    yield srv
    asyncio.run(srv.close())


class Seen:
    """A subscription's handler: every data change and event, in arrival order."""

    def __init__(self) -> None:
        self.changes: list[tuple[str, object, object]] = []  # (name, value, source time)
        self.events: list = []

    def datachange_notification(self, node, val, data) -> None:
        name = str(node.nodeid.Identifier).rsplit(".", 1)[-1]
        self.changes.append((name, getattr(val, "Text", val),
                             data.monitored_item.Value.SourceTimestamp))

    def event_notification(self, event) -> None:
        self.events.append(event)

    def values(self, name: str) -> list:
        return [v for n, v, _ in self.changes if n == name]


async def until(predicate, what: str) -> None:
    deadline = time.monotonic() + BOUND_S
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError(f"not within {BOUND_S} s: {what}")
        await asyncio.sleep(0.02)


async def machine_of(client: Client):
    ns = await client.get_namespace_index(CELLCTL_URI)
    mns = await client.get_namespace_index(MACHINERY_URI)
    di = await client.get_namespace_index(DI_URI)
    machine = await client.nodes.objects.get_child([f"{mns}:Machines", f"{ns}:{CELL}"])
    return machine, ns, mns, di


async def test_the_machine_is_identified_after_opc_40001_1(server) -> None:
    async with Client(server.endpoint_url) as client:
        machine, ns, mns, di = await machine_of(client)
        ident = await machine.get_child([f"{di}:Identification"])
        assert (await ident.read_type_definition()) == ua.NodeId(1012, mns)  # MachineIdentificationType
        got = {}
        for name in ("Manufacturer", "Model", "SerialNumber", "ProductInstanceUri",
                     "SoftwareRevision"):
            got[name] = await (await ident.get_child([f"{di}:{name}"])).read_value()
        assert got["Manufacturer"].Text == "cellctl"
        assert got["SerialNumber"] == "SN-0042"
        assert got["ProductInstanceUri"] == "urn:cellctl:SN-0042"
        assert got["SoftwareRevision"] == "9.9.9"
        year = await ident.get_child([f"{mns}:YearOfConstruction"])
        assert await year.read_value() == 2026
        names = [(await c.read_browse_name()).Name for c in await ident.get_children()]
        assert not [n for n in names if n.startswith("<")]  # no placeholder left
        state = await machine.get_child([f"{di}:MachineryBuildingBlocks",
                                         f"{mns}:MachineryItemState"])
        assert (await state.read_type_definition()) == ua.NodeId(1002, mns)
        # the building blocks reach the identification too (HasAddIn)
        blocks = await machine.get_child([f"{di}:MachineryBuildingBlocks"])
        refs = await blocks.get_references(refs=ua.NodeId(ua.ObjectIds.HasAddIn))
        assert ident.nodeid in [r.NodeId for r in refs]


async def test_live_values_follow_the_published_view_and_only_changes_are_written(server) -> None:
    async with Client(server.endpoint_url) as client:
        machine, ns, mns, di = await machine_of(client)
        layer = await machine.get_child([f"{ns}:CellState", f"{ns}:Job", f"{ns}:Layer"])
        width = await machine.get_child([f"{ns}:CellState", f"{ns}:LastSlice", f"{ns}:WidthMm"])
        current = await machine.get_child([f"{di}:MachineryBuildingBlocks",
                                           f"{mns}:MachineryItemState", "0:CurrentState"])
        state_id = await current.get_child(["0:Id"])
        seen = Seen()
        sub = await client.create_subscription(50, seen)
        await sub.subscribe_data_change([layer, width, current])
        await until(lambda: len(seen.changes) >= 3, "the initial values")
        status = {"link": {"connected": True}, "job": {"name": "wall", "active": True,
                                                       "layer": 0, "bead_id": 3, "laying": True},
                  "last_slice": {"width_mm": 6.02, "fill": "normal", "ok": 1}}
        t_event = 1_900_000_000.25
        server.publish(view_of(status), t_event)
        await until(lambda: 0 in seen.values("Layer"), "layer 0")
        writes = server.counters.writes
        server.publish(view_of(status), t_event + 1)  # nothing changed: nothing written
        status["job"]["layer"] = 1
        server.publish(view_of(status), t_event + 2)
        await until(lambda: 1 in seen.values("Layer"), "layer 1")
        assert server.counters.writes == writes + 1
        assert seen.values("Layer")[-2:] == [0, 1]
        assert seen.values("WidthMm")[-1] == pytest.approx(6.02)
        assert seen.values("CurrentState")[-1] == "Executing"
        stamp = [t for n, v, t in seen.changes if n == "Layer" and v == 1][0]
        assert stamp.timestamp() == pytest.approx(t_event + 2)  # when the daemon saw it
        assert (await state_id.read_value()).Identifier == 5006  # Machinery's Executing
        # a value the daemon does not have is Bad_WaitingForInitialData, not a number
        height = await machine.get_child([f"{ns}:CellState", f"{ns}:LastSlice",
                                          f"{ns}:HeightMm"])
        dv = await height.read_data_value(raise_on_bad_status=False)
        assert dv.StatusCode_.value == ua.StatusCodes.BadWaitingForInitialData
        # a client may read, not write
        with pytest.raises(ua.UaStatusCodeError):
            await layer.write_value(ua.Variant(7, ua.VariantType.Int32))


async def test_faults_arrive_as_events_with_the_code_and_the_operators_line(server) -> None:
    async with Client(server.endpoint_url) as client:
        machine, ns, mns, di = await machine_of(client)
        etype = await client.nodes.base_event_type.get_child([f"{ns}:CellFaultEventType"])
        seen, at_server = Seen(), Seen()
        sub = await client.create_subscription(50, seen)
        await sub.subscribe_events(machine, etype)
        sub_server = await client.create_subscription(50, at_server)
        await sub_server.subscribe_events(client.nodes.server, etype)
        log = FaultLog()
        log.subscribe(server.put_fault)
        log.raise_fault("CAMERA_TIMEOUT", "no frame for 0.6 s", "waiting for frames")
        log.raise_fault("CAMERA_FAILED", "the camera left the bus", "no more slices measured")
        await until(lambda: len(seen.events) >= 2, "two fault events")
        await until(lambda: len(at_server.events) >= 2, "the two at Server too")
        assert [e.FaultCode for e in at_server.events] == ["CAMERA_TIMEOUT", "CAMERA_FAILED"]
        first, second = seen.events
        assert (first.FaultCode, second.FaultCode) == ("CAMERA_TIMEOUT", "CAMERA_FAILED")
        assert first.Action == "waiting for frames" and first.Detail == "no frame for 0.6 s"
        # the Message is the code and the operator's line, as the journal has it
        assert first.Message.Text == f"CAMERA_TIMEOUT: {log.recent[0].message}"
        assert first.Severity < second.Severity  # a warning, then an error or worse


def test_the_item_state_follows_the_daemon() -> None:
    def status(connected=True, active=False, camera_failed=False, safe_reason=None):
        return {"link": {"connected": connected}, "job": {"active": active},
                "camera": {"failed": camera_failed}, "flow": {"safe_reason": safe_reason}}

    assert machine_state(status(), up=False) == "NotAvailable"
    assert machine_state(status(connected=False), up=True) == "NotAvailable"
    assert machine_state(status(), up=True) == "NotExecuting"
    assert machine_state(status(active=True), up=True) == "Executing"
    assert machine_state(status(active=True, camera_failed=True), up=True) == "OutOfService"
    assert machine_state(status(active=True, safe_reason="actuator"), up=True) == "OutOfService"
    assert machine_state(status(active=True, safe_reason="link"), up=True) == "Executing"


# --- who may log in ------------------------------------------------------------------------


def _certificate(tmp: Path, name: str, uri: str, server: bool) -> tuple[Path, Path]:
    key = cert_gen.generate_private_key()
    usage = ExtendedKeyUsageOID.SERVER_AUTH if server else ExtendedKeyUsageOID.CLIENT_AUTH
    cert = cert_gen.generate_self_signed_app_certificate(
        key, name, {}, [x509.UniformResourceIdentifier(uri), x509.DNSName("localhost")],
        extended=[usage])
    cert_path, key_path = tmp / f"{name}.der", tmp / f"{name}.pem"
    cert_path.write_bytes(cert.public_bytes(Encoding.DER))
    key_path.write_bytes(cert_gen.dump_private_key_as_pem(key))
    return cert_path, key_path


@pytest.fixture(scope="module")
def secure(tmp_path_factory):
    """A server with users and a certificate, trusting one client's certificate."""
    tmp = tmp_path_factory.mktemp("opcua")
    users = tmp / "users"
    write_user(users, "operator", "s3cret-pass")
    cert, key = _certificate(tmp, "server", f"urn:cellctl:{CELL}", server=True)
    trusted = tmp / "trusted"
    trusted.mkdir()
    good = _certificate(tmp, "scada", "urn:test:scada", server=False)
    (trusted / "scada.der").write_bytes(good[0].read_bytes())
    bad = _certificate(tmp, "intruder", "urn:test:intruder", server=False)
    s = settings(f"opcua.users_file={users}", f"opcua.certificate={cert}",
                 f"opcua.private_key={key}", f"opcua.trusted_clients={trusted}")
    srv = OpcUaServer(s.opcua, CELL)
    asyncio.run(srv.start())
    yield srv, good, bad
    asyncio.run(srv.close())


async def _connect(url: str, *, user: str | None = None, password: str | None = None,
                   cert: tuple[Path, Path] | None = None, uri: str = "") -> str:
    client = Client(url, timeout=10)
    if user is not None:
        client.set_user(user)
        client.set_password(password or "")
    if cert is not None:
        client.application_uri = uri
        await client.set_security(security_policies.SecurityPolicyBasic256Sha256,
                                  str(cert[0]), str(cert[1]),
                                  mode=ua.MessageSecurityMode.SignAndEncrypt)
    try:
        async with client:
            machine, *_ = await machine_of(client)
            return (await machine.read_browse_name()).Name
    except (ua.UaError, OSError, TimeoutError) as exc:
        return f"refused: {type(exc).__name__}"


async def test_a_trusted_client_with_a_password_gets_in_over_basic256sha256(secure) -> None:
    srv, good, _ = secure
    assert await _connect(srv.endpoint_url, user="operator", password="s3cret-pass",
                          cert=good, uri="urn:test:scada") == CELL


async def test_anonymous_a_wrong_password_and_an_untrusted_certificate_are_refused(
        secure) -> None:
    srv, good, bad = secure
    assert (await _connect(srv.endpoint_url)).startswith("refused")
    assert (await _connect(srv.endpoint_url, user="operator", password="wrong-pass",
                           cert=good, uri="urn:test:scada")).startswith("refused")
    assert (await _connect(srv.endpoint_url, user="operator", password="s3cret-pass",
                           cert=bad, uri="urn:test:intruder")).startswith("refused")


def test_anonymous_access_is_served_only_on_localhost() -> None:
    for endpoint in ("opc.tcp://0.0.0.0:4840/cellctl", "opc.tcp://10.0.0.5:4840/x"):
        with pytest.raises(ConfigError, match="anonymous access is served only on localhost"):
            load_settings(None, [f"opcua.endpoint={endpoint}"])
    with pytest.raises(ConfigError, match="trusted_clients"):
        load_settings(None, ["opcua.endpoint=opc.tcp://0.0.0.0:4840/x",
                             "opcua.certificate=c.der", "opcua.private_key=k.pem"])
    load_settings(None, ["opcua.endpoint=opc.tcp://0.0.0.0:4840/x", "opcua.certificate=c.der",
                         "opcua.private_key=k.pem", "opcua.users_file=u"])
    load_settings(None, ["opcua.endpoint=opc.tcp://localhost:4841/x"])
    with pytest.raises(ConfigError, match="certificate and private_key go together"):
        load_settings(None, ["opcua.certificate=c.der"])
    with pytest.raises(ConfigError, match="opc.tcp://HOST:PORT/PATH"):
        load_settings(None, ["opcua.endpoint=http://127.0.0.1:4840"])


def test_the_users_file_keeps_hashes_and_names_a_bad_line(tmp_path) -> None:
    users = tmp_path / "users"
    write_user(users, "operator", "first-pass")
    write_user(users, "operator", "second-pass")  # replaced, not added
    write_user(users, "maint", "third-pass")
    text = users.read_text()
    assert "pass" not in text and text.count("operator:") == 1
    assert users.stat().st_mode & 0o777 == 0o600
    read = read_users(users)
    assert check_password("second-pass", read["operator"])
    assert not check_password("first-pass", read["operator"])
    users.write_text(text + "guest:plain-password\n")
    with pytest.raises(UsersFileError, match="line 3"):
        read_users(users)
    with pytest.raises(UsersFileError, match="at least 8"):
        write_user(users, "x", "short")


async def test_what_cannot_be_served_stops_the_start_naming_it(tmp_path, server) -> None:
    missing = tmp_path / "nope"
    srv = OpcUaServer(settings(f"opcua.users_file={missing}").opcua, CELL)
    with pytest.raises(OpcUaSetupError, match=f"users_file {missing}: cannot read"):
        await srv.start()
    port = int(server.endpoint_url.rsplit(":", 1)[1].split("/")[0])
    busy = OpcUaServer(settings(port=port).opcua, CELL)  # the module's server holds it
    with pytest.raises(OpcUaSetupError, match=f"127.0.0.1:{port}.*another server"):
        await busy.start()


# --- the daemon ----------------------------------------------------------------------------


async def test_a_client_sees_the_daemons_job_change_by_change(tmp_path) -> None:
    """The daemon (link only) with opcua on, and a robot that sends a job's events one at a
    time: each is seen by the subscribed client before the next is sent; at the stop the
    machine goes NotAvailable before the server closes."""
    from cellctl.link.codec import encode
    from cellctl.link.protocol import (
        PROTOCOL_VERSION,
        BeadEnd,
        BeadStart,
        Hello,
        JobEnd,
        JobStart,
        LayerStart,
    )
    from cellctl.service.daemon import CellDaemon

    s = settings("logging.level=error")
    daemon = CellDaemon(s, camera=None, actuator=None, store=None, robot_port=0)
    await daemon.start()
    stop = asyncio.Event()
    running = asyncio.create_task(daemon.run(stop))
    async with Client(s.opcua.endpoint) as client:
        machine, ns, mns, di = await machine_of(client)
        job = [await machine.get_child([f"{ns}:CellState", f"{ns}:Job", f"{ns}:{n}"])
               for n in ("Layer", "BeadId", "Active")]
        current = await machine.get_child([f"{di}:MachineryBuildingBlocks",
                                           f"{mns}:MachineryItemState", "0:CurrentState"])
        seen = Seen()
        sub = await client.create_subscription(100, seen)
        await sub.subscribe_data_change([*job, current])
        await until(lambda: len(seen.changes) >= 4, "the initial values")
        assert seen.values("CurrentState") == ["NotAvailable"]  # no robot yet
        _, writer = await asyncio.open_connection("127.0.0.1", daemon.link.port)
        seq = iter(range(1000))
        writer.write(encode(Hello(PROTOCOL_VERSION, 0, "c", "r", "T_ROB1"), next(seq)))
        await until(lambda: "NotExecuting" in seen.values("CurrentState"), "the robot's hello")
        steps = [
            (JobStart(1, 0, 1, "wall"), "CurrentState", "Executing"),
            (LayerStart(1, 1, 2, 0), "Layer", 0),
            (BeadStart(1, 2, 3, 10, 6.0, 2.0, 0, 1.0, 25.0, 0.0, 0.0, 2.0), "BeadId", 10),
            (BeadEnd(2, 0, 4, 10, 40.0, 0.0, 2.0), None, None),
            (LayerStart(2, 1, 5, 1), "Layer", 1),
            (BeadStart(2, 2, 6, 20, 6.0, 2.0, 1, 1.0, 25.0, 40.0, 0.0, 4.0), "BeadId", 20),
            (BeadEnd(3, 0, 7, 20, 0.0, 0.0, 4.0), None, None),
            (JobEnd(3, 1, 8), "CurrentState", "NotExecuting"),
        ]
        for msg, name, value in steps:
            writer.write(encode(msg, next(seq)))
            await writer.drain()
            if name is not None:
                await until(lambda n=name, v=value: seen.values(n)[-1:] == [v], f"{name} = {value}")
        assert [v for v in seen.values("BeadId") if v is not None] == [10, 20]
        assert [v for v in seen.values("Layer") if v is not None] == [0, 1]
        assert seen.values("CurrentState") == ["NotAvailable", "NotExecuting", "Executing",
                                               "NotExecuting"]
        # the stop: the server closes only once the client has seen NotAvailable, which
        # the daemon must therefore have published before closing it
        close = daemon.opcua.close

        async def close_once_seen() -> None:
            await until(lambda: seen.values("CurrentState")[-1] == "NotAvailable", "the stop")
            await close()

        daemon.opcua.close = close_once_seen
        writer.close()
        stop.set()
        await running
        await daemon.shutdown()
    assert daemon.status()["opcua"]["errors"] == 0


def test_cellctl_opcua_user_writes_a_hash_and_refuses_a_short_password(tmp_path) -> None:
    import subprocess
    import sys

    users = tmp_path / "users"
    cmd = [sys.executable, "-m", "cellctl", "opcua-user", "maint", "--file", str(users)]
    ok = subprocess.run(cmd, input="long-enough-pw\n", capture_output=True, text=True, timeout=60)
    assert ok.returncode == 0, ok.stderr
    assert check_password("long-enough-pw", read_users(users)["maint"])
    short = subprocess.run(cmd, input="short\n", capture_output=True, text=True, timeout=60)
    assert short.returncode == 2 and "at least 8 characters; nothing written" in short.stderr
    assert check_password("long-enough-pw", read_users(users)["maint"])  # still the old one


async def test_a_camera_that_fails_for_good_puts_the_machine_out_of_service() -> None:
    """CAMERA_FAILED: the daemon measures no more, and the plant sees OutOfService (before
    any robot is on the link: a cell that cannot measure is out of service either way), and
    the fault as an event."""
    from cellctl.link.motion import plan_job
    from cellctl.physics.scene import TrajectoryScene
    from cellctl.service.daemon import CellDaemon
    from cellctl.sim.scenarios import cell_job
    from devices.camera import CameraError
    from devices.fake_camera import FakeDepthCamera, footprint_margin_mm

    class DyingCamera(FakeDepthCamera):
        def read(self, timeout_s: float):
            raise CameraError("usb: the device went away")

    s = settings("logging.level=error", "camera.fps=10")
    traj = plan_job(cell_job())
    scene = TrajectoryScene(traj, raster_mm=0.5, margin_mm=footprint_margin_mm(s.camera))
    t0 = float(traj.t[0])
    daemon = CellDaemon(s, camera=DyingCamera(s.camera, scene, lambda _now: t0), actuator=None,
                        store=None, robot_port=0)
    await daemon.start()
    stop = asyncio.Event()
    async with Client(s.opcua.endpoint) as client:
        machine, ns, mns, di = await machine_of(client)
        current = await machine.get_child([f"{di}:MachineryBuildingBlocks",
                                           f"{mns}:MachineryItemState", "0:CurrentState"])
        etype = await client.nodes.base_event_type.get_child([f"{ns}:CellFaultEventType"])
        seen = Seen()
        sub = await client.create_subscription(100, seen)
        await sub.subscribe_data_change([current])
        await sub.subscribe_events(machine, etype)
        running = asyncio.create_task(daemon.run(stop))
        await until(lambda: seen.values("CurrentState")[-1:] == ["OutOfService"],
                    "OutOfService")
        await until(lambda: any(e.FaultCode == "CAMERA_FAILED" for e in seen.events),
                    "the CAMERA_FAILED event")
        stop.set()
        await running
        await daemon.shutdown()
