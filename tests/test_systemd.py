"""The systemd service: the unit's hardening rating and syntax (systemd-analyze), what the unit
must say, the sd_notify client against a real datagram socket, and install.sh's dry run."""

from __future__ import annotations

import contextlib
import logging
import os
import re
import shutil
import socket
import subprocess
import sys
import textwrap
import uuid
from collections.abc import Iterator
from pathlib import Path

import pytest
import structlog
import structlog.testing

from cellctl.config import load_settings
from cellctl.service.notify import SystemdNotifier

ROOT = Path(__file__).resolve().parent.parent
UNIT = ROOT / "systemd" / "cellctl.service"
INSTALL = ROOT / "scripts" / "install.sh"
MAX_EXPOSURE = 2.0  # systemd-analyze's "OK" band

ANALYZE = shutil.which("systemd-analyze")
needs_analyze = pytest.mark.skipif(ANALYZE is None, reason="systemd-analyze is not installed "
                                   "(apt-get install systemd) ; the unit is not checked")


@contextlib.contextmanager
def every_log():
    """structlog's capture_logs, whatever level an earlier test in this worker configured:
    capture_logs swaps the processors but keeps the level filter, so after a test that ran
    with logging.level=error a warning never reached it (stress-ci: which tests shared a
    worker decided whether test_a_full_queue_never_blocks saw its notify_send_failed)."""
    old = structlog.get_config()
    structlog.configure(wrapper_class=structlog.make_filtering_bound_logger(logging.DEBUG))
    try:
        with structlog.testing.capture_logs() as logs:
            yield logs
    finally:
        structlog.configure(**old)



def unit_entries(text: str) -> dict[str, list[tuple[str, str]]]:
    """A unit file as {section: [(key, value), ...]}: keys repeat (DeviceAllow=), lines
    continue with a trailing backslash, comments are dropped."""
    sections: dict[str, list[tuple[str, str]]] = {}
    current = None
    pending = ""
    for raw in text.splitlines():
        line = raw.strip()
        if not pending and (not line or line.startswith(("#", ";"))):
            continue
        if line.startswith("[") and line.endswith("]") and not pending:
            current = sections.setdefault(line[1:-1], [])
            continue
        if line.endswith("\\"):
            pending += line[:-1] + " "
            continue
        line, pending = pending + line, ""
        assert current is not None, f"entry outside a section: {line!r}"
        key, _, value = line.partition("=")
        current.append((key.strip(), " ".join(value.split())))
    return sections


def values(section: list[tuple[str, str]], key: str) -> list[str]:
    return [v for k, v in section if k == key]


SERVICE = unit_entries(UNIT.read_text())["Service"]


# ---- (a), (b) systemd-analyze ------------------------------------------------------------------

@needs_analyze
def test_security_exposure_is_ok() -> None:
    proc = subprocess.run([ANALYZE, "security", "--offline=true", "--no-pager", str(UNIT)],
                          capture_output=True, text=True, timeout=60)
    out = proc.stdout + proc.stderr
    match = re.search(r"Overall exposure level for \S+: (\d+(?:\.\d+)?)", out)
    assert match, f"no overall exposure in systemd-analyze's output:\n{out}"
    exposure = float(match.group(1))
    assert exposure <= MAX_EXPOSURE, f"exposure {exposure} > {MAX_EXPOSURE}:\n{out}"
    # The offline parser reports unit-file problems on stderr; none are allowed.
    assert "Unknown" not in proc.stderr and "ignoring" not in proc.stderr, proc.stderr


def verify(unit_text: str, tmp_path: Path, name: str = "cellctl.service") -> tuple[int, list[str]]:
    """systemd-analyze verify on a copy of the unit; returns (rc, the lines about that unit).
    Lines about other units on this machine (pulled in as dependencies) are not ours to fix."""
    path = tmp_path / name
    path.write_text(unit_text)
    proc = subprocess.run([ANALYZE, "verify", "--man=no", str(path)], capture_output=True,
                          text=True, timeout=60)
    lines = [ln for ln in (proc.stdout + proc.stderr).splitlines() if name in ln or str(path) in ln]
    return proc.returncode, lines


def runnable_unit() -> str:
    """The unit with ExecStart pointing at a binary that exists here (verify checks it): this
    venv's cellctl, else /bin/true. Everything else is verified as shipped."""
    here = Path(sys.executable).parent / "cellctl"
    exe = here if here.is_file() and os.access(here, os.X_OK) else Path("/bin/true")
    text = UNIT.read_text()
    assert "/opt/cellctl/.venv/bin/cellctl" in text
    return text.replace("/opt/cellctl/.venv/bin/cellctl", str(exe.absolute()))


@needs_analyze
def test_verify_is_clean(tmp_path: Path) -> None:
    rc, lines = verify(runnable_unit(), tmp_path)
    assert rc == 0 and not lines, "\n".join(lines)


@needs_analyze
def test_verify_catches_an_unknown_key(tmp_path: Path) -> None:
    """The check above would notice a typo'd key (verify still exits 0 for those)."""
    text = runnable_unit().replace("NoNewPrivileges=yes", "NoNewPrivilege=yes")
    _, lines = verify(text, tmp_path)
    assert any("Unknown key" in ln and "NoNewPrivilege" in ln for ln in lines), lines


# ---- (c) what the unit must say ----------------------------------------------------------------

def test_unit_essentials() -> None:
    def one(key: str) -> str:
        found = values(SERVICE, key)
        assert len(found) == 1, f"{key}= appears {len(found)} times"
        return found[0]

    assert one("Type") == "notify"
    assert one("NotifyAccess") == "main"
    assert one("WatchdogSec")
    assert one("Restart") == "on-failure"
    assert one("RestartSec")
    assert one("TimeoutStopSec")
    assert one("User") == "cellctl"
    assert not values(SERVICE, "DynamicUser")
    assert {"dialout", "plugdev"} <= set(one("SupplementaryGroups").split())
    assert one("StateDirectory") == "cellctl"
    assert one("LogsDirectory") == "cellctl"
    assert one("RuntimeDirectory") == "cellctl"
    assert one("WorkingDirectory") == "/var/lib/cellctl"
    # PrivateDevices=yes would hide the camera and the serial ports (the comment says why).
    assert all(v.lower() in ("no", "false", "0") for v in values(SERVICE, "PrivateDevices"))
    assert one("DevicePolicy") == "closed"
    allowed = set(values(SERVICE, "DeviceAllow"))
    assert {"char-usb_device rw", "char-ttyUSB rw", "char-ttyS rw", "char-ttyACM rw",
            "char-video4linux rw"} <= allowed
    assert set(one("RestrictAddressFamilies").split()) == {"AF_UNIX", "AF_INET", "AF_INET6",
                                                           "AF_NETLINK"}
    assert one("IPAddressDeny") == "any"
    assert one("CapabilityBoundingSet") == ""


def test_execstart_settings_are_valid_config() -> None:
    """Every --set in ExecStart is a real key with a valid value (a typo would stop the
    service at start), and the paths land in the directories systemd creates."""
    exec_start = values(SERVICE, "ExecStart")[0].split()
    assert exec_start[:2] == ["/opt/cellctl/.venv/bin/cellctl", "run"]
    assert exec_start[exec_start.index("--config") + 1] == "/etc/cellctl/cell.yaml"
    overrides = [exec_start[i + 1] for i, arg in enumerate(exec_start) if arg == "--set"]
    settings = load_settings(ROOT / "config" / "sim.yaml", overrides)
    assert settings.logging.format == "json"
    assert str(settings.service.control_socket) == "/run/cellctl/cellctl.sock"
    assert str(settings.store.path) == "/var/lib/cellctl/runs.sqlite"


# ---- (d) SystemdNotifier against a real socket -----------------------------------------------

@pytest.fixture
def clean_env(monkeypatch: pytest.MonkeyPatch) -> pytest.MonkeyPatch:
    """No notify/watchdog variables from whatever runs the tests (itself maybe a unit)."""
    for name in ("NOTIFY_SOCKET", "WATCHDOG_USEC", "WATCHDOG_PID"):
        monkeypatch.delenv(name, raising=False)
    return monkeypatch


@pytest.fixture
def receiver(tmp_path: Path, clean_env: pytest.MonkeyPatch) -> Iterator[tuple[socket.socket, Path]]:
    """systemd's side: a datagram socket bound in tmp_path, named in $NOTIFY_SOCKET."""
    path = tmp_path / "notify.sock"
    if len(os.fsencode(path)) > 100:  # sun_path holds 108 bytes
        pytest.skip(f"tmp_path too long for an AF_UNIX address: {path}")
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(str(path))
    sock.settimeout(2.0)
    clean_env.setenv("NOTIFY_SOCKET", str(path))
    yield sock, path
    sock.close()


def pending(sock: socket.socket) -> list[bytes]:
    """Every datagram queued on the receiver, without waiting."""
    out = []
    sock.setblocking(False)
    try:
        while True:
            out.append(sock.recv(4096))
    except BlockingIOError:
        pass
    finally:
        sock.settimeout(2.0)
    return out


def test_ready_and_status_arrive_exactly(receiver: tuple[socket.socket, Path]) -> None:
    sock, _ = receiver
    with SystemdNotifier() as n:
        assert n.enabled
        assert n.ready()
        assert sock.recv(4096) == b"READY=1"
        assert n.ready("robot port 5115, camera d405")
        assert sock.recv(4096) == b"READY=1\nSTATUS=robot port 5115, camera d405"
        assert n.status("laying layer 3")
        assert sock.recv(4096) == b"STATUS=laying layer 3"
        assert n.status("two\nlines\nREADY=1")  # a newline cannot smuggle in an assignment
        assert sock.recv(4096) == b"STATUS=two lines READY=1"
        assert n.watchdog()
        assert sock.recv(4096) == b"WATCHDOG=1"
        assert n.stopping()
        assert sock.recv(4096) == b"STOPPING=1"
        assert n.stopping("writing the safe output")
        assert sock.recv(4096) == b"STOPPING=1\nSTATUS=writing the safe output"
        assert n.reloading()
        assert re.fullmatch(rb"RELOADING=1\nMONOTONIC_USEC=\d+", sock.recv(4096))
        assert n.extend_timeout(1.5)
        assert sock.recv(4096) == b"EXTEND_TIMEOUT_USEC=1500000"
    assert not n.enabled
    assert not n.ready()  # closed: a no-op
    assert pending(sock) == []


def test_watchdog_interval_and_rate_limit(receiver: tuple[socket.socket, Path],
                                          clean_env: pytest.MonkeyPatch) -> None:
    sock, _ = receiver
    clean_env.setenv("WATCHDOG_USEC", "4000000")
    with SystemdNotifier() as n:
        assert n.watchdog_interval_s == 4.0
        # A 10 Hz control loop over 10 s of its clock: one ping per 2 s (half the interval).
        pinged = [i / 10 for i in range(100) if n.watchdog_if_due(1000.0 + i / 10)]
        assert pinged == [0.0, 2.0, 4.0, 6.0, 8.0]
        assert pending(sock) == [b"WATCHDOG=1"] * 5
        assert not n.watchdog_due(1009.9)
        assert n.watchdog_due(1010.0)


def test_watchdog_pid(receiver: tuple[socket.socket, Path], clean_env: pytest.MonkeyPatch) -> None:
    sock, _ = receiver
    clean_env.setenv("WATCHDOG_USEC", "4000000")
    clean_env.setenv("WATCHDOG_PID", str(os.getpid()))
    assert SystemdNotifier().watchdog_interval_s == 4.0
    clean_env.setenv("WATCHDOG_PID", str(os.getpid() + 1))  # meant for another process
    with SystemdNotifier() as n:
        assert n.enabled  # still notifies READY/STATUS
        assert n.watchdog_interval_s is None
        assert not n.watchdog_due(0.0)
        assert not n.watchdog_if_due(0.0)
    assert pending(sock) == []


def test_no_watchdog_configured(receiver: tuple[socket.socket, Path],
                                clean_env: pytest.MonkeyPatch) -> None:
    assert SystemdNotifier().watchdog_interval_s is None
    clean_env.setenv("WATCHDOG_USEC", "0")
    assert SystemdNotifier().watchdog_interval_s is None
    clean_env.setenv("WATCHDOG_USEC", "garbage")
    assert SystemdNotifier().watchdog_interval_s is None


def test_abstract_namespace(clean_env: pytest.MonkeyPatch) -> None:
    name = f"cellctl-test-{uuid.uuid4().hex}"
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind("\0" + name)
    sock.settimeout(2.0)
    clean_env.setenv("NOTIFY_SOCKET", "@" + name)
    try:
        with SystemdNotifier() as n:
            assert n.ready("abstract")
            assert sock.recv(4096) == b"READY=1\nSTATUS=abstract"
    finally:
        sock.close()


def test_unset_is_a_no_op(clean_env: pytest.MonkeyPatch) -> None:
    clean_env.setenv("WATCHDOG_USEC", "4000000")  # without a socket there is nothing to feed
    with SystemdNotifier() as n:
        assert not n.enabled
        assert n.watchdog_interval_s is None
        assert not n.watchdog_due(0.0)
        assert not n.watchdog_if_due(0.0)
        for call in (n.ready, n.stopping, n.reloading, n.watchdog):
            assert call() is False
        assert n.status("x") is False
    n.close()  # idempotent


def test_environ_can_be_passed(tmp_path: Path, clean_env: pytest.MonkeyPatch) -> None:
    n = SystemdNotifier({"WATCHDOG_USEC": "4000000"})
    assert not n.enabled
    with SystemdNotifier({"NOTIFY_SOCKET": "vsock:2:1234"}) as unsupported:
        assert not unsupported.enabled


def test_socket_gone_mid_run_never_raises(receiver: tuple[socket.socket, Path]) -> None:
    sock, path = receiver
    with every_log() as logs, SystemdNotifier() as n:
        assert n.ready()
        assert sock.recv(4096) == b"READY=1"
        sock.close()
        path.unlink()  # systemd went away
        assert n.status("still running") is False
        assert n.watchdog() is False
        assert n.stopping() is False
        failures = [e for e in logs if e["event"] == "notify_send_failed"]
        assert len(failures) == 1, logs  # logged once, not per message
        # systemd back (re-executed): the same path works again, and that is logged.
        again = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        again.bind(str(path))
        again.settimeout(2.0)
        try:
            assert n.status("back")
            assert again.recv(4096) == b"STATUS=back"
        finally:
            again.close()
        assert [e["event"] for e in logs].count("notify_send_recovered") == 1


def test_a_full_queue_never_blocks(receiver: tuple[socket.socket, Path]) -> None:
    """systemd not reading (busy): the control loop's ping is dropped, not waited for."""
    sock, _ = receiver
    with every_log() as logs, SystemdNotifier() as n:
        results = [n.watchdog() for _ in range(5000)]
    assert results[0] and not all(results)
    assert len(pending(sock)) == results.count(True)
    assert [e["event"] for e in logs].count("notify_send_failed") >= 1


# ---- (e) install.sh --dry-run --------------------------------------------------------------

BASH = shutil.which("bash")
needs_bash = pytest.mark.skipif(BASH is None, reason="bash is not installed")


def dry_run(*args: str) -> str:
    proc = subprocess.run([BASH, str(INSTALL), "--dry-run", *args], capture_output=True,
                          text=True, timeout=60)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    return proc.stdout + proc.stderr


def tree(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in root.rglob("*") if p.is_file()}


@needs_bash
def test_install_dry_run_keeps_existing_config(tmp_path: Path) -> None:
    root = tmp_path / "root"
    config = root / "etc" / "cellctl" / "cell.yaml"
    config.parent.mkdir(parents=True)
    config.write_text("cell:\n  name: operator-edited\n")
    before = tree(root)
    out = dry_run("--root", str(root))
    assert "useradd" in out and "--system" in out and "/usr/sbin/nologin" in out
    assert f"{root}/etc/systemd/system/cellctl.service" in out
    assert "exists: keeping it" in out
    assert "sim.yaml" not in out  # nothing would be copied over it
    assert "systemctl enable --now cellctl" in out
    assert tree(root) == before  # a dry run changes nothing


@needs_bash
def test_install_dry_run_new_config(tmp_path: Path) -> None:
    root = tmp_path / "root"
    root.mkdir()
    out = dry_run("--root", str(root), "--prefix", "/srv/cellctl")
    assert re.search(rf"install -m 0640 .*config/sim\.yaml {re.escape(str(root))}/etc/cellctl/"
                     r"cell\.yaml", out), out
    assert "EDIT" in out and "SIMULATED" in out
    assert "s#/opt/cellctl/#/srv/cellctl/#g" in out  # the unit follows --prefix
    assert tree(root) == {}


@needs_bash
def test_install_dry_run_builds_the_venv() -> None:
    out = dry_run("--no-system-deps")
    assert "python3 -m venv /opt/cellctl/.venv" in out
    assert re.search(r"/opt/cellctl/\.venv/bin/python -m pip install .*--upgrade \S+\\\[realsense\\\]",
                     out), out
    assert "-e " not in out and "--editable" not in out
    assert "/etc/systemd/system/cellctl.service" in out


@needs_bash
def test_install_rejects_unknown_options() -> None:
    proc = subprocess.run([BASH, str(INSTALL), "--frobnicate"], capture_output=True, text=True,
                          timeout=30)
    assert proc.returncode == 2 and "unknown option" in proc.stderr


# ---- MemoryDenyWriteExecute=yes: the dependencies need no W+X memory --------------------------

MDWE = textwrap.dedent('''
    """Install the seccomp filter MemoryDenyWriteExecute=yes installs, then exec argv[1:]."""
    import ctypes, os, sys
    lib = ctypes.CDLL("libseccomp.so.2", use_errno=True)
    class Cmp(ctypes.Structure):
        _fields_ = [("arg", ctypes.c_uint), ("op", ctypes.c_int),
                    ("a", ctypes.c_uint64), ("b", ctypes.c_uint64)]
    lib.seccomp_init.restype = ctypes.c_void_p
    lib.seccomp_syscall_resolve_name.argtypes = [ctypes.c_char_p]
    lib.seccomp_rule_add_exact_array.argtypes = [ctypes.c_void_p, ctypes.c_uint32, ctypes.c_int,
                                                 ctypes.c_uint, ctypes.POINTER(Cmp)]
    lib.seccomp_load.argtypes = [ctypes.c_void_p]
    ctx = lib.seccomp_init(0x7fff0000)  # allow everything else
    EPERM, MASKED_EQ, W, X, SHM_EXEC = 0x00050001, 7, 2, 4, 0o100000
    for name, mask, val in (("mmap", W | X, W | X), ("mprotect", X, X),
                            ("pkey_mprotect", X, X), ("shmat", SHM_EXEC, SHM_EXEC)):
        nr = lib.seccomp_syscall_resolve_name(name.encode())
        rule = (Cmp * 1)(Cmp(2, MASKED_EQ, mask, val))  # the third argument: prot / shmflg
        assert lib.seccomp_rule_add_exact_array(ctx, EPERM, nr, 1, rule) == 0
    assert ctypes.CDLL(None).prctl(38, 1, 0, 0, 0) == 0  # PR_SET_NO_NEW_PRIVS
    assert lib.seccomp_load(ctx) == 0
    os.execv(sys.argv[1], sys.argv[1:])
''')

WORKLOAD = textwrap.dedent('''
    import mmap
    try:
        mmap.mmap(-1, 4096, prot=mmap.PROT_READ | mmap.PROT_WRITE | mmap.PROT_EXEC)
        raise SystemExit("the filter is not active")
    except OSError:
        pass
    import ctypes
    import numpy as np, scipy.optimize, scipy.signal, cv2, open3d, serial, pymodbus, yaml, pydantic
    a = np.random.default_rng(0).random((300, 300))
    np.linalg.svd(a)
    pc = open3d.geometry.PointCloud(open3d.utility.Vector3dVector(a[:, :3]))
    pc.segment_plane(0.01, 3, 50)
    cv2.GaussianBlur(a.astype(np.float32), (5, 5), 0)
    assert ctypes.CFUNCTYPE(ctypes.c_int, ctypes.c_int)(lambda x: x + 1)(1) == 2
    try:
        import pyrealsense2
        pyrealsense2.context().query_devices()
    except ImportError:
        pass
    print("ok")
''')


def test_dependencies_run_without_write_execute_memory(tmp_path: Path) -> None:
    """The unit sets MemoryDenyWriteExecute=yes: importing and using numpy, SciPy, OpenCV,
    Open3D, pyrealsense2 and ctypes callbacks under the same filter must work (a dependency
    with a JIT would fail here first, not on the cell PC)."""
    try:
        import ctypes
        ctypes.CDLL("libseccomp.so.2")
    except OSError:
        pytest.skip("libseccomp.so.2 not installed: cannot emulate MemoryDenyWriteExecute")
    (tmp_path / "mdwe.py").write_text(MDWE)
    proc = subprocess.run([sys.executable, str(tmp_path / "mdwe.py"), sys.executable, "-c", WORKLOAD],
                          capture_output=True, text=True, timeout=110)
    if proc.returncode != 0 and "seccomp_load" in proc.stderr:
        pytest.skip(f"seccomp not available here: {proc.stderr.strip()[-200:]}")
    assert proc.returncode == 0 and proc.stdout.strip().endswith("ok"), proc.stdout + proc.stderr
