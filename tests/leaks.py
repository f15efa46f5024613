"""Fail any test that leaves threads, sockets, ptys, pipes, epoll fds or asyncio tasks behind.

A pytest plugin (the ophyd-async habit). ``tests/conftest.py`` imports the hooks and the autouse
fixture below by name; a throw-away test directory can do the same (see tests/test_leaks.py).

How it works
------------
* ``_leak_check`` (autouse, function scope, so it is set up before -- and torn down after -- every
  other function-scoped fixture, pytest-asyncio's loop runner included) snapshots the live threads
  and this process's fds by kind (``readlink /proc/self/fd/N``: ``socket:[inode]``, ``/dev/ptmx``,
  ``/dev/pts/N``, ``pipe:[inode]``, ``anon_inode:[eventpoll]``). At teardown it compares: new
  threads still alive get up to ``THREAD_GRACE_S`` in total to finish (joined, polling); new fds
  get a ``gc.collect()`` and up to ``FD_GRACE_S`` to go away. Only when something is left does it
  parse ``/proc/net/{tcp,tcp6,udp,udp6,unix}`` (to name a socket's addresses) and walk the heap
  (to find the Python socket object), so the per-test cost is one ``listdir`` + a few ``readlink``.
* Tasks: pytest-asyncio >= 1.0 has no ``event_loop`` fixture; each async test runs in an
  ``asyncio.Runner`` held by the private fixture ``_function_scoped_runner``, and
  ``Runner.close()`` *silently cancels* whatever is still pending. So ``pytest_fixture_setup``
  (a hook wrapper) adds a finalizer to that fixture right after it is set up: fixture finalizers
  run last-in first-out, so ours runs after every async fixture of the test has been torn down
  (pytest-asyncio registers those on the runner later) and before the runner closes the loop. It
  lets the loop turn a few times (a task cancelled but not awaited finishes then), and records
  what is still pending -- name, coroutine, where it is suspended -- then cancels it. The report
  is raised by ``_leak_check``'s teardown with everything else. (Older pytest-asyncio: the same
  for the ``event_loop`` fixture.)
* A test that already failed is not failed again for leaks (they are usually the failure's
  consequence: a close() never reached); its leftovers become the next test's baseline.
* Opt out with ``@pytest.mark.allow_leaks("why", kinds=("thread",))`` -- narrowly: ``kinds`` is any
  of thread, socket, pty, pipe, epoll, task (default: all).
* ``LEAKS_LOG`` / ``LEAKS_ALL_FDS`` / ``LEAKS_CHECK=0``: audit aids and the off switch, below.
* Not covered: tasks left in a loop the test runs itself (``asyncio.run`` in a sync test cancels
  them silently, as pytest-asyncio's runner does) and in module/session-scoped loops (none here).
"""

from __future__ import annotations

import asyncio
import gc
import os
import socket
import sys
import threading
import time
import traceback
from dataclasses import dataclass, field

import pytest

# Generous grace for a busy machine (issue 12): the wait ends as soon as what a test started is
# gone, so only a real leak ever waits it out; 1 s and 0.5 s failed tests under a CPU hog.
# LEAKS_GRACE_S sets both (tests/test_leaks.py's inner runs, whose leaks are meant to stay).
THREAD_GRACE_S = float(os.environ.get("LEAKS_GRACE_S", 10.0))
FD_GRACE_S = float(os.environ.get("LEAKS_GRACE_S", 5.0))
LOOP_TURNS = 5  # loop iterations granted to pending tasks before they count as leaked

KINDS = ("thread", "socket", "pty", "pipe", "epoll", "task", "other")  # other: with LEAKS_ALL_FDS

# Threads that may legitimately outlive the test that started them. Keep this narrow; say why.
# (None needed so far: asyncio's default-executor threads are joined by Runner.close() /
# asyncio.run(); the camera, recorder, fake-ultimus and ultimus executor threads are all stopped
# by their owners' close().)
ALLOWED_THREAD_PREFIXES: tuple[str, ...] = ()

# Audit aids (off by default):
#   LEAKS_LOG=path    append the near misses -- what was still there at teardown but went away
#                     within the grace period or only with gc.collect() -- and the leaks of tests
#                     that failed anyway.
#   LEAKS_ALL_FDS=1   check every fd, regular files too (sqlite, npz, parquet left to the GC).
#   LEAKS_CHECK=0     switch the checker off (to time the suite without it, or to bisect).
_LOG = os.environ.get("LEAKS_LOG")
_ON = os.environ.get("LEAKS_CHECK", "1") != "0"
_ALL_FDS = bool(os.environ.get("LEAKS_ALL_FDS"))


def _log(nodeid: str, text: str) -> None:
    if _LOG:
        with open(_LOG, "a") as f:
            f.write(f"{nodeid}: {text}\n")


@dataclass
class _State:
    nodeid: str
    threads: set[threading.Thread]
    fds: dict[int, str]
    task_leaks: list[str] = field(default_factory=list)


_STATE = pytest.StashKey[_State]()
_REPORTS = pytest.StashKey[dict[str, pytest.TestReport]]()


# --- snapshots ---------------------------------------------------------------------------------------

def _kind(target: str) -> str | None:
    if target.startswith("socket:["):
        return "socket"
    if target == "/dev/ptmx" or target.startswith("/dev/pts/"):
        return "pty"
    if target.startswith("pipe:["):
        return "pipe"
    if target == "anon_inode:[eventpoll]":
        return "epoll"
    if _ALL_FDS and not target.startswith(("/proc/", "/dev/null")):
        return "other"
    return None


def fd_snapshot() -> dict[int, str]:
    """fd -> readlink target, for the kinds we track."""
    fds: dict[int, str] = {}
    for name in os.listdir("/proc/self/fd"):
        try:
            target = os.readlink(f"/proc/self/fd/{name}")
        except OSError:  # closed meanwhile (the listdir's own fd, among others)
            continue
        if _kind(target):
            fds[int(name)] = target
    return fds


def _new_fds(before: dict[int, str]) -> dict[int, str]:
    return {fd: t for fd, t in fd_snapshot().items() if before.get(fd) != t}


# --- naming what leaked ------------------------------------------------------------------------------

def _hex_addr(text: str) -> str:
    addr, port = text.split(":")
    raw = bytes.fromhex(addr)
    if len(raw) == 4:
        host = socket.inet_ntop(socket.AF_INET, raw[::-1])
    else:  # IPv6: four 32-bit words, each little-endian
        host = "[" + socket.inet_ntop(socket.AF_INET6,
                                      b"".join(raw[i:i + 4][::-1] for i in range(0, 16, 4))) + "]"
    return f"{host}:{int(port, 16)}"


_TCP_STATES = {"01": "ESTABLISHED", "02": "SYN_SENT", "03": "SYN_RECV", "04": "FIN_WAIT1",
               "05": "FIN_WAIT2", "06": "TIME_WAIT", "07": "CLOSE", "08": "CLOSE_WAIT",
               "09": "LAST_ACK", "0A": "LISTEN", "0B": "CLOSING"}


def _socket_table() -> dict[str, str]:
    """inode -> 'tcp 127.0.0.1:5000 -> 127.0.0.1:40000 ESTABLISHED' (parsed only on a leak)."""
    table: dict[str, str] = {}
    for proto in ("tcp", "tcp6", "udp", "udp6"):
        try:
            with open(f"/proc/net/{proto}") as f:
                rows = f.read().splitlines()[1:]
        except OSError:
            continue
        for row in rows:
            cols = row.split()
            if len(cols) < 10:
                continue
            state = _TCP_STATES.get(cols[3], cols[3]) if proto.startswith("tcp") else ""
            table[cols[9]] = f"{proto} {_hex_addr(cols[1])} -> {_hex_addr(cols[2])} {state}".rstrip()
    try:
        with open("/proc/net/unix") as f:
            rows = f.read().splitlines()[1:]
    except OSError:
        rows = []
    for row in rows:
        cols = row.split()
        if len(cols) >= 7:
            table[cols[6]] = "unix " + (cols[7] if len(cols) > 7 else "(unnamed)")
    return table


def _python_sockets() -> dict[int, str]:
    """fd -> repr of the Python socket object holding it (heap walk; only on a leak)."""
    found: dict[int, str] = {}
    for obj in gc.get_objects():
        if isinstance(obj, socket.socket):
            try:
                fd = obj.fileno()
            except OSError:
                continue
            if fd >= 0:
                found[fd] = repr(obj)
    return found


def _describe_fds(fds: dict[int, str]) -> list[str]:
    table = _socket_table() if any(_kind(t) == "socket" for t in fds.values()) else {}
    objects = _python_sockets() if table else {}
    lines = []
    for fd, target in sorted(fds.items()):
        kind = _kind(target)
        text = f"{kind} fd {fd} -> {target}"
        if kind == "socket":
            text += f" [{table.get(target[8:-1], 'not in /proc/net: unbound?')}]"
            if fd in objects:
                text += f" held by {objects[fd]}"
        elif target == "/dev/ptmx":
            text += " (pty master)"
        lines.append(text)
    return lines


def _short(path: str) -> str:
    rel = os.path.relpath(path)
    return path if rel.startswith("..") else rel


def _where(frame, depth: int = 3) -> str:
    stack = traceback.extract_stack(frame)
    stack = [s for s in stack if s.filename != threading.__file__] or stack[-1:]  # not its plumbing
    stack = stack[-depth:]
    return " <- ".join(f"{_short(s.filename)}:{s.lineno} in {s.name}" for s in reversed(stack))


def _describe_thread(thread: threading.Thread, after_s: float = THREAD_GRACE_S) -> str:
    target = getattr(thread, "_target", None)
    text = (f"thread {thread.name!r} ({'daemon' if thread.daemon else 'non-daemon'}"
            f"{', target=' + getattr(target, '__qualname__', repr(target)) if target else ''})"
            f" still alive after {after_s:g} s")
    frame = sys._current_frames().get(thread.ident)
    if frame is not None:
        text += f"; now at {_where(frame)}"
    return text


def _describe_task(task: asyncio.Task) -> str:
    text = f"task {task.get_name()!r} {task.get_coro()!r}"
    stack = task.get_stack(limit=1)
    if stack:
        text += f" suspended at {_where(stack[-1], depth=1)}"
    return text


# --- tasks: check the test's loop before pytest-asyncio's runner cancels what is left --------------

def _check_tasks(loop_of, state_of) -> None:
    loop, state = loop_of(), state_of()
    if loop is None or loop.is_closed() or state is None:
        return
    pending = {t for t in asyncio.all_tasks(loop) if not t.done()}
    if pending:
        _log(state.nodeid, "tasks pending at teardown: " + "; ".join(map(_describe_task, pending)))
    for _ in range(LOOP_TURNS):  # a task cancelled but not awaited ends in the next turn
        if not pending:
            break
        loop.run_until_complete(asyncio.sleep(0))
        pending = {t for t in pending if not t.done()}
    for task in sorted(pending, key=lambda t: t.get_name()):
        state.task_leaks.append(_describe_task(task))
        task.cancel()  # the runner would do it anyway, silently


@pytest.hookimpl(wrapper=True)
def pytest_fixture_setup(fixturedef, request):
    result = yield
    if fixturedef.argname in ("_function_scoped_runner", "event_loop"):  # pytest-asyncio >=1 / <1
        node = request.node
        loop_of = result.get_loop if fixturedef.argname == "_function_scoped_runner" else lambda: result
        fixturedef.addfinalizer(lambda: _check_tasks(loop_of, lambda: node.stash.get(_STATE, None)))
    return result


# --- the fixture ---------------------------------------------------------------------------------------

def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line(
        "markers", "allow_leaks(reason, kinds=None): this test may leave threads/fds/tasks behind "
                   f"(kinds: any of {', '.join(KINDS)}; default all). Say why.")


@pytest.hookimpl(wrapper=True, tryfirst=True)
def pytest_runtest_makereport(item: pytest.Item, call):
    report = yield
    item.stash.setdefault(_REPORTS, {})[report.when] = report
    return report


def _allowed(item: pytest.Item) -> set[str]:
    marker = item.get_closest_marker("allow_leaks")
    if marker is None:
        return set()
    if not (marker.args or marker.kwargs.get("reason")):
        pytest.fail(f"{item.nodeid}: @pytest.mark.allow_leaks needs a reason", pytrace=False)
    kinds = marker.kwargs.get("kinds") or KINDS
    if unknown := set(kinds) - set(KINDS):
        pytest.fail(f"{item.nodeid}: allow_leaks kinds {sorted(unknown)} not in {KINDS}", pytrace=False)
    return set(kinds)


def _leftover_threads(state: _State) -> list[threading.Thread]:
    deadline = time.monotonic() + THREAD_GRACE_S
    left = []
    for thread in threading.enumerate():
        if thread in state.threads or thread.name.startswith(ALLOWED_THREAD_PREFIXES):
            continue
        if _LOG:
            _log(state.nodeid, f"at teardown {_describe_thread(thread, 0)}")
        thread.join(max(0.0, deadline - time.monotonic()))
        if thread.is_alive():
            left.append(thread)
    return left


def _leftover_fds(state: _State) -> dict[int, str]:
    new = _new_fds(state.fds)
    if not new:
        return new
    if _LOG:
        _log(state.nodeid, f"fds open at teardown: {_describe_fds(new)}")
    gc.collect()  # unreferenced sockets, loops, files close in __del__
    deadline = time.monotonic() + FD_GRACE_S
    while (new := _new_fds(state.fds)) and time.monotonic() < deadline:
        time.sleep(0.02)
    return new


@pytest.fixture(autouse=True)
def _leak_check(request: pytest.FixtureRequest):
    item = request.node
    if not _ON:
        yield
        return
    allowed = _allowed(item)
    state = item.stash[_STATE] = _State(item.nodeid, set(threading.enumerate()), fd_snapshot())
    yield
    problems = list(state.task_leaks) if "task" not in allowed else []
    if "thread" not in allowed:
        problems += [_describe_thread(t) for t in _leftover_threads(state)]
    fds = {fd: t for fd, t in _leftover_fds(state).items() if _kind(t) not in allowed}
    problems += _describe_fds(fds) if fds else []
    if not problems:
        return
    if any(r.failed for r in item.stash.get(_REPORTS, {}).values()):
        _log(item.nodeid, "failed test, leaks not reported: " + " | ".join(problems))
        return  # already red; the leak is most likely the failure's consequence
    pytest.fail(f"{item.nodeid} left behind:\n" + "\n".join(f"  {p}" for p in problems),
                pytrace=False)
