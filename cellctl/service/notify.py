"""A dependency-free sd_notify(3) client: how the daemon tells systemd it is ready, what it is
doing, that its control loop is still alive (the watchdog) and that it is stopping.

The protocol is one datagram of newline-separated ``KEY=VALUE`` assignments sent to the
AF_UNIX socket named by ``$NOTIFY_SOCKET`` (a leading ``@`` names the abstract namespace).
Outside systemd the variable is unset and every method is a cheap no-op, so the daemon runs
the same from a terminal, in tests and under the service manager.

A failed send (systemd restarted, the socket gone, its queue full) is logged once and never
raised: the cell must keep writing its outputs even if the service manager went away.
"""

from __future__ import annotations

import os
import socket
import time
from collections.abc import Mapping
from types import TracebackType

from cellctl.log import get_logger

log = get_logger("cellctl.service.notify")


class SystemdNotifier:
    """Talks to systemd through ``$NOTIFY_SOCKET``; see the module docstring.

    ``environ`` defaults to ``os.environ`` read once, here: systemd sets the variables before
    exec and they do not change afterwards. The socket is opened once (not per message) so a
    watchdog ping from the control loop costs one non-blocking ``sendto``.
    """

    def __init__(self, environ: Mapping[str, str] | None = None) -> None:
        env = os.environ if environ is None else environ
        self._address: str | None = None
        self._sock: socket.socket | None = None
        self._failing = False  # a send failed and was logged; cleared by the next success
        self._last_ping: float | None = None
        self._watchdog_s: float | None = None

        raw = env.get("NOTIFY_SOCKET", "")
        if not raw:
            return
        if raw.startswith("@"):
            address = "\0" + raw[1:]  # the abstract namespace: no file on disk
        elif raw.startswith("/"):
            address = raw
        else:
            # e.g. "vsock:CID:PORT" (systemd 254+, for VMs): not a cell PC's case.
            log.warning("notify_socket_unsupported", notify_socket=raw,
                        detail="only AF_UNIX paths and @abstract names are supported; not notifying")
            return
        try:
            sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
        except OSError as exc:
            log.warning("notify_socket_failed", notify_socket=raw, error=str(exc))
            return
        # Never block the control loop: if systemd's queue is full, drop the message (logged).
        sock.setblocking(False)
        self._sock = sock
        self._address = address
        self._watchdog_s = _watchdog_interval(env)

    # -- state -------------------------------------------------------------------------

    @property
    def enabled(self) -> bool:
        """True when running under systemd with a notify socket (and not closed)."""
        return self._sock is not None

    @property
    def watchdog_interval_s(self) -> float | None:
        """systemd's ``WatchdogSec=`` for this process in seconds, or None when there is no
        watchdog to feed (no ``$WATCHDOG_USEC``, ``$WATCHDOG_PID`` naming another process, or
        no notify socket). Ping at half of it: :meth:`watchdog_due`."""
        return self._watchdog_s if self._sock is not None else None

    def watchdog_due(self, now: float) -> bool:
        """Whether a ping is due at ``now`` (seconds on the caller's monotonic clock, the same
        clock on every call): the first call, then every ``watchdog_interval_s / 2``. Half the
        interval leaves a full half-period of slack for one slow loop iteration."""
        interval = self.watchdog_interval_s
        if interval is None:
            return False
        last = self._last_ping
        # A clock that went backwards (a different clock passed in): ping rather than starve.
        return last is None or now < last or now - last >= interval / 2.0

    def watchdog_if_due(self, now: float) -> bool:
        """Call from every control-loop iteration: pings when :meth:`watchdog_due`, so a stuck
        loop stops the pings and systemd restarts the service. Returns whether it pinged."""
        if not self.watchdog_due(now):
            return False
        self.watchdog(now)
        return True

    # -- messages ----------------------------------------------------------------------

    def notify(self, *assignments: str) -> bool:
        """Send ``KEY=VALUE`` assignments as one datagram. Returns True if it was sent; False
        when disabled or the send failed (logged once per run of failures, never raised)."""
        sock = self._sock
        if sock is None or self._address is None:
            return False
        try:
            sock.sendto("\n".join(assignments).encode("utf-8"), self._address)
        except OSError as exc:
            if not self._failing:
                self._failing = True
                log.warning("notify_send_failed", notify_socket=_printable(self._address),
                            error=str(exc), detail="systemd's notify socket is unreachable; "
                            "the daemon carries on (further failures are not logged)")
            return False
        if self._failing:
            self._failing = False
            log.info("notify_send_recovered", notify_socket=_printable(self._address))
        return True

    def ready(self, status: str | None = None) -> bool:
        """READY=1: start-up is over (devices up, robot port listening). With Type=notify,
        ``systemctl start`` and units ordered after cellctl wait for this, not for exec."""
        if status is None:
            return self.notify("READY=1")
        return self.notify("READY=1", "STATUS=" + _one_line(status))

    def status(self, text: str) -> bool:
        """STATUS=: the one line ``systemctl status cellctl`` shows (e.g. "laying layer 3")."""
        return self.notify("STATUS=" + _one_line(text))

    def watchdog(self, now: float | None = None) -> bool:
        """WATCHDOG=1, unconditionally; ``now`` (default: time.monotonic()) starts the next
        rate-limit period. Prefer :meth:`watchdog_if_due` from the control loop."""
        self._last_ping = time.monotonic() if now is None else now
        return self.notify("WATCHDOG=1")

    def stopping(self, status: str | None = None) -> bool:
        """STOPPING=1: shutdown has begun (safe output being written, store flushing), so
        systemd shows "deactivating" and stops expecting watchdog pings from now on."""
        if status is None:
            return self.notify("STOPPING=1")
        return self.notify("STOPPING=1", "STATUS=" + _one_line(status))

    def reloading(self) -> bool:
        """RELOADING=1 (send :meth:`ready` when the reload is done). MONOTONIC_USEC is what
        Type=notify-reload (systemd 253+) requires; older systemd ignores it."""
        usec = time.clock_gettime_ns(time.CLOCK_MONOTONIC) // 1000
        return self.notify("RELOADING=1", f"MONOTONIC_USEC={usec}")

    def extend_timeout(self, seconds: float) -> bool:
        """EXTEND_TIMEOUT_USEC=: a slow start (a camera's firmware handshake) or stop asks
        for this much more time instead of being killed at TimeoutStartSec/TimeoutStopSec."""
        return self.notify(f"EXTEND_TIMEOUT_USEC={max(0, int(seconds * 1_000_000))}")

    # -- lifetime ----------------------------------------------------------------------

    def close(self) -> None:
        """Close the socket; every method is a no-op afterwards. Idempotent."""
        sock, self._sock = self._sock, None
        if sock is not None:
            sock.close()

    def __enter__(self) -> SystemdNotifier:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    def __repr__(self) -> str:
        where = _printable(self._address) if self.enabled and self._address else "disabled"
        return f"SystemdNotifier({where}, watchdog_interval_s={self.watchdog_interval_s})"


def _watchdog_interval(env: Mapping[str, str]) -> float | None:
    """WATCHDOG_USEC in seconds if it is meant for this process (sd_watchdog_enabled(3))."""
    pid = env.get("WATCHDOG_PID", "")
    if pid:
        try:
            if int(pid) != os.getpid():
                return None  # set for another process (we were forked or exec'd by it)
        except ValueError:
            return None
    try:
        usec = int(env.get("WATCHDOG_USEC", ""))
    except ValueError:
        return None
    return usec / 1_000_000 if usec > 0 else None


def _one_line(text: str) -> str:
    """A newline in STATUS= would start a new assignment (e.g. a stray READY=1): flatten it."""
    return " ".join(text.splitlines())


def _printable(address: str | None) -> str | None:
    return "@" + address[1:] if address and address.startswith("\0") else address
