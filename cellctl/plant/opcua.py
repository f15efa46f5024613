"""The cell as an OPC UA server (issue 17; docs/plant.md, "OPC UA"), after OPC UA for
Machinery's basics (OPC 40001-1), for the plant's MES and SCADA.

The address space: the DI and Machinery nodesets (cellctl/plant/nodesets/, the OPC
Foundation's, MIT licensed), and under `Objects/Machines` one machine named after
`cell.name` with
- `Identification` (MachineIdentificationType): manufacturer, model, serial number,
  product-instance URI, software revision, from `opcua.*` and the package;
- `MachineryBuildingBlocks/MachineryItemState` (MachineryItemState_StateMachineType), whose
  `CurrentState` is NotAvailable (the daemon starting or stopping, or no robot on the link),
  OutOfService (the camera failed for good, or the valve stopped answering), NotExecuting
  (up, no job) or Executing (a job running);
- `CellState`, in cellctl's namespace: the link, the job (name, active, layer, bead, laying),
  the last slice (width, height, area, fill, ...) and the flow (setpoint, unit, safe);
- every fault as an event of `CellFaultEventType` (a BaseEventType with FaultCode, Action,
  Detail and Repeats; Message is the operator's line), emitted by the machine and by Server.

It runs in a thread of its own with its own event loop: building the address space takes a
few seconds of CPU, and a client's browse or subscription is served there, never in the
daemon's loop, where the capture path and the control run. The daemon hands over a flat view
of its state (`publish`, on every job event and every `opcua.update_s`) and its faults
(`put_fault`); both only queue and wake the server's loop. Only values that changed are
written, each with the source timestamp of the view that changed it, so a client sees when
the daemon saw a change, not when the server got to it.

Access: anonymous only on a loopback endpoint without `opcua.users_file` (the configuration
refuses anything else: config/schema.py `_opcua_access`); username/password from the users
file (plant/opcua_users.py); Basic256Sha256 Sign and SignAndEncrypt with `opcua.certificate`,
the clients' certificates checked against `opcua.trusted_clients`.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import threading
from collections import deque
from dataclasses import dataclass
from datetime import UTC, datetime
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from typing import Any

from asyncua import Node, Server, ua
from asyncua.crypto.truststore import TrustStore
from asyncua.crypto.validator import CertificateValidator, CertificateValidatorOptions

from cellctl.config.schema import OpcUaSection, is_loopback, opcua_host
from cellctl.faults import Fault
from cellctl.log import get_logger
from cellctl.plant.opcua_users import UsersFile, UsersFileError, read_users

log = get_logger("cellctl.opcua")

NODESETS = Path(__file__).parent / "nodesets"
DI_URI = "http://opcfoundation.org/UA/DI/"
MACHINERY_URI = "http://opcfoundation.org/UA/Machinery/"
CELLCTL_URI = "urn:cellctl:ua"
MACHINES_FOLDER = 1001  # Machinery's Objects/Machines
MACHINE_IDENTIFICATION_TYPE = 1012
ITEM_STATE_TYPE = 1002  # MachineryItemState_StateMachineType
STATES = ("NotAvailable", "OutOfService", "NotExecuting", "Executing")
SEVERITY = {"info": 100, "warning": 500, "error": 700, "critical": 900}  # OPC UA's 1..1000
FAULTS_KEPT = 1000  # faults waiting for the server's loop; beyond, the oldest go

V = ua.VariantType
# CellState's variables: the view's key -> (folder, name, type)
LIVE: dict[str, tuple[str, str, ua.VariantType]] = {
    "link.connected": ("Link", "Connected", V.Boolean),
    "job.name": ("Job", "Name", V.String),
    "job.active": ("Job", "Active", V.Boolean),
    "job.layer": ("Job", "Layer", V.Int32),
    "job.bead_id": ("Job", "BeadId", V.Int32),
    "job.laying": ("Job", "Laying", V.Boolean),
    "run.run_id": ("Run", "RunId", V.Int64),
    "run.slices": ("Run", "Slices", V.Int64),
    "slice.bead_id": ("LastSlice", "BeadId", V.Int32),
    "slice.layer": ("LastSlice", "Layer", V.Int32),
    "slice.s_mm": ("LastSlice", "SMm", V.Double),
    "slice.width_mm": ("LastSlice", "WidthMm", V.Double),
    "slice.height_mm": ("LastSlice", "HeightMm", V.Double),
    "slice.area_mm2": ("LastSlice", "AreaMm2", V.Double),
    "slice.fill": ("LastSlice", "Fill", V.String),
    "slice.ok": ("LastSlice", "Ok", V.Boolean),
    "flow.setpoint": ("Flow", "Setpoint", V.Double),
    "flow.unit": ("Flow", "Unit", V.String),
    "flow.safe": ("Flow", "Safe", V.Boolean),
    "flow.safe_reason": ("Flow", "SafeReason", V.String),
}

ZERO = {V.Boolean: False, V.String: "", V.Int32: 0, V.Int64: 0, V.Double: 0.0}


class OpcUaSetupError(Exception):
    """The server cannot start: a file the settings name, or the endpoint (in use)."""


def machine_state(status: dict[str, Any], *, up: bool) -> str:
    """MachineryItemState from the daemon's status (`CellDaemon.status`)."""
    flow = status.get("flow") or {}
    if not up:
        return "NotAvailable"
    if (status.get("camera") or {}).get("failed") or flow.get("safe_reason") == "actuator":
        return "OutOfService"
    if not status["link"]["connected"]:
        return "NotAvailable"
    return "Executing" if status["job"]["active"] else "NotExecuting"


def view_of(status: dict[str, Any], *, up: bool = True) -> dict[str, Any]:
    """The flat view the server shows (LIVE's keys and `state`) from the daemon's status."""
    job, flow = status["job"], status.get("flow") or {}
    last = status.get("last_slice") or {}
    view: dict[str, Any] = {
        "state": machine_state(status, up=up),
        "link.connected": status["link"]["connected"],
        "run.run_id": status.get("run_id"), "run.slices": status.get("slices"),
        **{f"job.{k}": job.get(k) for k in ("name", "active", "layer", "bead_id", "laying")},
        **{f"slice.{k}": last.get(k) for k in ("bead_id", "layer", "s_mm", "width_mm",
                                               "height_mm", "area_mm2", "fill", "ok")},
        **{f"flow.{k}": flow.get(k) for k in ("setpoint", "unit", "safe", "safe_reason")},
    }
    return view


@dataclass
class OpcUaCounters:
    views: int = 0  # views applied
    writes: int = 0  # values written (changed ones only)
    events: int = 0  # fault events emitted
    faults_dropped: int = 0  # faults beyond FAULTS_KEPT before the server took them
    errors: int = 0  # updates that failed (logged)


class OpcUaServer:
    """See the module docstring. `start`/`close` from the daemon's loop; `publish` and
    `put_fault` from any thread."""

    def __init__(self, cfg: OpcUaSection, cell_name: str, *, software: str | None = None) -> None:
        self.cfg = cfg
        self.cell_name = cell_name
        self.software = software or _package_version()
        self.counters = OpcUaCounters()
        self._view: tuple[dict[str, Any], datetime] | None = None
        self._faults: deque[Fault] = deque(maxlen=FAULTS_KEPT)
        self._lock = threading.Lock()
        self._thread: threading.Thread | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._wake: asyncio.Event | None = None
        self._stop: asyncio.Event | None = None
        self._ready = threading.Event()
        self._error: BaseException | None = None
        self._shown: dict[str, Any] = {}
        self._nodes: dict[str, ua.NodeId] = {}
        self._server: Server | None = None

    @property
    def endpoint_url(self) -> str:
        return self.cfg.endpoint

    # --- what the daemon hands over (never blocks) ------------------------------------------

    def publish(self, view: dict[str, Any], when: float | None = None) -> None:
        """The daemon's state now (`view_of`); `when` (wall clock, s) is the source time."""
        ts = datetime.fromtimestamp(when, UTC) if when is not None else datetime.now(UTC)
        with self._lock:
            self._view = (view, ts)
        self._kick()

    def put_fault(self, fault: Fault) -> None:
        """A logged fault (FaultLog.subscribe): emitted as an event."""
        with self._lock:
            if len(self._faults) == self._faults.maxlen:
                self.counters.faults_dropped += 1
            self._faults.append(fault)
        self._kick()

    def _kick(self) -> None:
        loop, wake = self._loop, self._wake
        if loop is not None and wake is not None and not loop.is_closed():
            with contextlib.suppress(RuntimeError):  # the loop closed meanwhile
                loop.call_soon_threadsafe(wake.set)

    # --- lifecycle (the daemon's loop) ------------------------------------------------------

    async def start(self) -> None:
        """The server's thread; returns once it serves. OpcUaSetupError if it cannot."""
        users = self._read_users()
        self._thread = threading.Thread(target=self._thread_main, args=(users,),
                                        name="opcua", daemon=True)
        self._thread.start()
        ready = await asyncio.to_thread(self._ready.wait, self.cfg.start_timeout_s)
        if self._error is not None or not ready:
            await self.close()
            why = (f"did not start within opcua.start_timeout_s ({self.cfg.start_timeout_s:g} s)"
                   if self._error is None else _describe(self._error))
            raise OpcUaSetupError(f"{self.cfg.endpoint}: {why}")

    async def close(self) -> None:
        """Stop serving (the state NotAvailable first, if the daemon published it)."""
        loop, stop = self._loop, self._stop
        if loop is not None and stop is not None and not loop.is_closed():
            with contextlib.suppress(RuntimeError):
                loop.call_soon_threadsafe(stop.set)
        if self._thread is not None:
            await asyncio.to_thread(self._thread.join, 10.0)
            self._thread = None

    def snapshot(self) -> dict[str, Any]:
        return {"endpoint": self.endpoint_url, "serving": self._ready.is_set() and
                self._error is None, **self.counters.__dict__}

    def _read_users(self) -> UsersFile | None:
        """The users file read, and the files the settings name checked, before the thread."""
        for key in ("certificate", "private_key"):
            name = getattr(self.cfg, key)
            if name is not None and not Path(name).is_file():
                raise OpcUaSetupError(f"opcua.{key} {name}: no such file")
        if self.cfg.trusted_clients is not None and not Path(self.cfg.trusted_clients).is_dir():
            raise OpcUaSetupError(f"opcua.trusted_clients {self.cfg.trusted_clients}: not a "
                                  f"directory (of the client certificates it accepts)")
        if self.cfg.users_file is None:
            return None
        try:
            return UsersFile(read_users(self.cfg.users_file))
        except UsersFileError as exc:
            raise OpcUaSetupError(str(exc)) from None

    # --- the server's thread ----------------------------------------------------------------

    def _thread_main(self, users: UsersFile | None) -> None:
        try:
            asyncio.run(self._serve(users))
        except BaseException as exc:  # noqa: BLE001  (told to start(), or logged after)
            if not self._ready.is_set():
                self._error = exc
                self._ready.set()
            else:
                log.error("opcua_failed", error=repr(exc))

    async def _serve(self, users: UsersFile | None) -> None:
        self._loop = asyncio.get_running_loop()
        self._wake, self._stop = asyncio.Event(), asyncio.Event()
        server = await self._build(users)
        async with server:
            self._ready.set()
            log.info("opcua_serving", endpoint=self.endpoint_url,
                     anonymous=users is None, secure=self.cfg.certificate is not None)
            while not self._stop.is_set():
                await self._apply_logged()
                self._wake.clear()
                if self._stop.is_set():
                    break
                await self._wait_for_work()
            await self._apply_logged()  # the last view (NotAvailable) and faults go out first
            await asyncio.sleep(0.3)  # a 100 ms subscriber gets them before the server goes

    async def _wait_for_work(self) -> None:
        assert self._wake is not None and self._stop is not None
        stop = asyncio.ensure_future(self._stop.wait())
        wake = asyncio.ensure_future(self._wake.wait())
        try:
            await asyncio.wait({stop, wake}, return_when=asyncio.FIRST_COMPLETED)
        finally:
            for fut in (stop, wake):
                fut.cancel()

    async def _build(self, users: UsersFile | None) -> Server:
        cfg = self.cfg
        server = self._server = Server(user_manager=users)
        await server.init()
        server.set_endpoint(cfg.endpoint)
        server.set_server_name(f"cellctl {self.cell_name}")
        await server.set_application_uri(f"urn:cellctl:{self.cell_name}")
        policies = [ua.SecurityPolicyType.NoSecurity] if is_loopback(opcua_host(cfg.endpoint)) \
            else []
        if cfg.certificate is not None:
            assert cfg.private_key is not None  # the configuration holds them in pairs
            await server.load_certificate(cfg.certificate)
            await server.load_private_key(cfg.private_key)
            policies += [ua.SecurityPolicyType.Basic256Sha256_SignAndEncrypt,
                         ua.SecurityPolicyType.Basic256Sha256_Sign]
            if cfg.trusted_clients is not None:
                store = TrustStore([Path(cfg.trusted_clients)], [])
                await store.load()
                server.set_certificate_validator(CertificateValidator(
                    CertificateValidatorOptions.TRUSTED_VALIDATION
                    | CertificateValidatorOptions.PEER_CLIENT, store))
        server.set_security_policy(policies)
        server.set_identity_tokens([ua.UserNameIdentityToken] if users is not None
                                  else [ua.AnonymousIdentityToken])
        # DI's structures make asyncua's importer warn that it cannot tell one is a struct:
        # harmless (cellctl uses none of them), and not for the operator's journal
        logging.getLogger("asyncua.common.xmlimporter").setLevel(logging.ERROR)
        for name in ("Opc.Ua.Di.NodeSet2.xml", "Opc.Ua.Machinery.NodeSet2.xml"):
            await server.import_xml(NODESETS / name)
        await self._model(server)
        return server

    async def _model(self, server: Server) -> None:
        """The machine under Machines: identification, item state, live state, fault events."""
        di = await server.get_namespace_index(DI_URI)
        mns = await server.get_namespace_index(MACHINERY_URI)
        ns = await server.register_namespace(CELLCTL_URI)
        machines = server.get_node(ua.NodeId(MACHINES_FOLDER, mns))
        machine = await machines.add_object(ua.NodeId(self.cell_name, ns),
                                            ua.QualifiedName(self.cell_name, ns))
        ident = await machine.add_object(ua.NodeId(f"{self.cell_name}.Identification", ns),
                                         ua.QualifiedName("Identification", di),
                                         objecttype=ua.NodeId(MACHINE_IDENTIFICATION_TYPE, mns))
        cfg = self.cfg
        for name, value in (
                ("Manufacturer", ua.LocalizedText(cfg.manufacturer)),
                ("Model", ua.LocalizedText(cfg.model)),
                ("SerialNumber", cfg.serial_number or self.cell_name),
                ("ProductInstanceUri", _urn(cfg.manufacturer, cfg.serial_number or self.cell_name)),
                ("SoftwareRevision", self.software),
                ("YearOfConstruction", None if cfg.year_of_construction is None
                 else ua.Variant(cfg.year_of_construction, V.UInt16))):
            if value is not None:
                await _set_child(ident, di, mns, name, value)
        for child in await ident.get_children():  # the type's optional placeholders
            if (await child.read_browse_name()).Name.startswith("<"):
                await child.delete()
        blocks = await machine.add_folder(ua.NodeId(f"{self.cell_name}.MachineryBuildingBlocks",
                                                    ns),
                                          ua.QualifiedName("MachineryBuildingBlocks", di))
        await blocks.add_reference(ident.nodeid, ua.NodeId(ua.ObjectIds.HasAddIn))
        state = await blocks.add_object(ua.NodeId(f"{self.cell_name}.MachineryItemState", ns),
                                        ua.QualifiedName("MachineryItemState", mns),
                                        objecttype=ua.NodeId(ITEM_STATE_TYPE, mns))
        current = await state.get_child(["0:CurrentState"])
        self._nodes["state"] = current.nodeid
        self._nodes["state.id"] = (await current.get_child(["0:Id"])).nodeid
        item_type = server.get_node(ua.NodeId(ITEM_STATE_TYPE, mns))
        self._state_ids = {s: (await item_type.get_child([f"{mns}:{s}"])).nodeid for s in STATES}
        live = await machine.add_object(ua.NodeId(f"{self.cell_name}.CellState", ns),
                                        ua.QualifiedName("CellState", ns))
        folders: dict[str, Node] = {}
        for key, (folder, name, vtype) in LIVE.items():
            if folder not in folders:
                folders[folder] = await live.add_object(
                    ua.NodeId(f"{self.cell_name}.CellState.{folder}", ns),
                    ua.QualifiedName(folder, ns))
            var = await folders[folder].add_variable(
                ua.NodeId(f"{self.cell_name}.CellState.{folder}.{name}", ns),
                ua.QualifiedName(name, ns), ua.Variant(ZERO[vtype], vtype), varianttype=vtype)
            await server.write_attribute_value(var.nodeid, _no_data())
            self._nodes[key] = var.nodeid
        etype = await server.create_custom_event_type(
            ns, "CellFaultEventType", ua.ObjectIds.BaseEventType,
            [("FaultCode", V.String), ("Action", V.String), ("Detail", V.String),
             ("Repeats", V.Int32)])
        # emitted by the machine, and by Server too: where a SCADA's alarm list looks by default
        self._events = [await server.get_event_generator(etype, machine),
                        await server.get_event_generator(etype, server.nodes.server)]
        await server.nodes.server.add_reference(machine.nodeid, ua.NodeId(ua.ObjectIds.HasNotifier))
        self._machine = machine.nodeid
        await self._write_state("NotAvailable", datetime.now(UTC))

    async def _apply_logged(self) -> None:
        """A value or event that cannot be written is logged; the server goes on serving."""
        try:
            await self._apply()
        except Exception as exc:  # noqa: BLE001
            self.counters.errors += 1
            log.error("opcua_update_failed", error=repr(exc))

    async def _apply(self) -> None:
        with self._lock:
            pending, self._view = self._view, None
            faults = list(self._faults)
            self._faults.clear()
        if pending is not None:
            view, ts = pending
            self.counters.views += 1
            for key, value in view.items():
                if key in self._shown and self._shown[key] == value:
                    continue
                self._shown[key] = value
                if key == "state":
                    await self._write_state(value, ts)
                elif key in self._nodes:
                    await self._write(self._nodes[key], LIVE[key][2], value, ts)
        for fault in faults:
            await self._emit(fault)

    async def _write(self, node: ua.NodeId, vtype: ua.VariantType, value: Any,
                     ts: datetime) -> None:
        assert self._server is not None
        if value is None:
            dv = _no_data(ts)
        else:
            value = float(value) if vtype is V.Double else value
            dv = ua.DataValue(ua.Variant(value, vtype), SourceTimestamp=ts,
                              ServerTimestamp=datetime.now(UTC))
        await self._server.write_attribute_value(node, dv)
        self.counters.writes += 1

    async def _write_state(self, state: str, ts: datetime) -> None:
        await self._write(self._nodes["state"], V.LocalizedText, ua.LocalizedText(state), ts)
        await self._write(self._nodes["state.id"], V.NodeId, self._state_ids[state], ts)

    async def _emit(self, fault: Fault) -> None:
        for generator in self._events:
            ev = generator.event
            ev.Message = ua.LocalizedText(f"{fault.code}: {fault.message}")
            ev.Severity = SEVERITY.get(fault.severity, 500)
            ev.FaultCode, ev.Action, ev.Detail = fault.code, fault.action, fault.detail
            ev.Repeats = fault.repeats
            await generator.trigger(time_attr=datetime.fromtimestamp(fault.time, UTC))
        self.counters.events += 1


async def _set_child(parent: Node, di: int, mns: int, name: str, value: Any) -> None:
    """Write an identification property, DI's or Machinery's browse name, adding it if the
    type left it out (an optional one that was not instantiated)."""
    for ns in (di, mns):
        with contextlib.suppress(ua.UaError):
            child = await parent.get_child([f"{ns}:{name}"])
            await child.write_value(value if isinstance(value, ua.Variant) else ua.Variant(value))
            return
    await parent.add_property(ua.NodeId(f"{parent.nodeid.Identifier}.{name}",
                                        parent.nodeid.NamespaceIndex),
                              ua.QualifiedName(name, di), value)


def _no_data(ts: datetime | None = None) -> ua.DataValue:
    """A value the daemon does not have (no job yet, no slice yet): Bad_WaitingForInitialData
    rather than a made-up number."""
    return ua.DataValue(ua.Variant(None), StatusCode_=ua.StatusCode(
        ua.StatusCodes.BadWaitingForInitialData), SourceTimestamp=ts or datetime.now(UTC),
        ServerTimestamp=datetime.now(UTC))


def _urn(manufacturer: str, serial: str) -> str:
    """ProductInstanceUri: unique per manufacturer and serial number (RFC 8141 characters)."""
    def clean(text: str) -> str:
        return "".join(c if c.isalnum() or c in "-._" else "-" for c in text)
    return f"urn:{clean(manufacturer)}:{clean(serial)}"


def _describe(exc: BaseException) -> str:
    if isinstance(exc, OSError):
        return (f"cannot serve ({exc.strerror or exc}); is another server on that port? set "
                f"opcua.endpoint")
    return f"{type(exc).__name__}: {exc}"


def _package_version() -> str:
    try:
        return version("cellctl")
    except PackageNotFoundError:
        return "unknown"


__all__ = ["OpcUaServer", "OpcUaSetupError", "machine_state", "view_of"]
