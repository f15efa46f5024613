"""The leak checker (tests/leaks.py) can fail a test: run it on inner tests that leak, in a
subprocess pytest (the inner run's conftest imports the checker just as tests/conftest.py does)."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest

TESTS = Path(__file__).resolve().parent

CONFTEST = f"""
import sys
sys.path.insert(0, {str(TESTS)!r})
from leaks import _leak_check, pytest_configure, pytest_fixture_setup, pytest_runtest_makereport  # noqa
"""

INNER = '''
import asyncio, os, socket, threading, time
import pytest

KEEP = []  # the leaked things stay referenced: the GC must not tidy up after the test


def test_leaks_a_thread():
    stop = threading.Event()
    KEEP.append(stop)
    threading.Thread(target=stop.wait, name="leaky-thread", daemon=True).start()


def test_leaks_a_socket():
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    s.listen()
    KEEP.append(s)


def test_leaks_a_pty():
    KEEP.append(os.openpty())


def test_leaks_a_pipe():
    KEEP.append(os.pipe())


def test_leaks_an_event_loop():
    KEEP.append(asyncio.new_event_loop())  # never closed: its epoll fd and self-pipe socketpair


async def test_leaks_a_task():
    async def forever():
        await asyncio.sleep(3600)

    KEEP.append(asyncio.create_task(forever(), name="leaky-task"))


async def test_leaks_a_server():
    KEEP.append(await asyncio.start_server(lambda r, w: None, "127.0.0.1", 0))


def test_clean():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
    master, slave = os.openpty()
    os.close(master)
    os.close(slave)
    worker = threading.Thread(target=time.sleep, args=(0.05,))
    worker.start()  # not joined, but it ends within the grace period


async def test_clean_async():
    server = await asyncio.start_server(lambda r, w: w.close(), "127.0.0.1", 0)
    reader, writer = await asyncio.open_connection(*server.sockets[0].getsockname()[:2])
    writer.close()
    await writer.wait_closed()
    server.close()
    await server.wait_closed()
    task = asyncio.create_task(asyncio.sleep(10))
    await asyncio.sleep(0)
    task.cancel()  # cancelled, not awaited: it ends in the loop's next turn


def test_garbage_is_collected_before_counting():
    socket.socket()  # dropped at once; CPython closes it when the last reference goes
    class Cycle:
        pass
    c = Cycle()
    c.me, c.sock = c, socket.socket()  # only gc.collect() closes this one


@pytest.mark.allow_leaks("the inner test of the opt-out", kinds=("thread",))
def test_allowed_thread():
    stop = threading.Event()
    KEEP.append(stop)
    threading.Thread(target=stop.wait, name="allowed-thread", daemon=True).start()


@pytest.mark.allow_leaks("only threads may leak here", kinds=("thread",))
def test_allowed_thread_but_not_socket():
    KEEP.append(socket.socket())


def test_fails_and_leaks():
    KEEP.append(socket.socket())
    assert False, "the test's own failure"
'''


@pytest.fixture(scope="module")
def outcomes(tmp_path_factory: pytest.TempPathFactory) -> dict[str, tuple[str, str]]:
    """test name -> (outcome, message) of the inner run."""
    base = tmp_path_factory.mktemp("leaks")
    (base / "conftest.py").write_text(CONFTEST)
    (base / "test_inner.py").write_text(textwrap.dedent(INNER))
    (base / "pytest.ini").write_text("[pytest]\nasyncio_mode = auto\n"
                                     "asyncio_default_fixture_loop_scope = function\n")
    junit = base / "junit.xml"
    env = {k: v for k, v in os.environ.items() if not k.startswith("LEAKS_")}  # LEAKS_CHECK=0 &c.
    env["LEAKS_GRACE_S"] = "1"  # its leaks stay for good: no need to wait a busy machine's grace
    proc = subprocess.run([sys.executable, "-m", "pytest", "-p", "no:cacheprovider", "-p", "no:randomly",
                           "-q", f"--junitxml={junit}", "test_inner.py"],
                          cwd=base, env=env, capture_output=True, text=True, timeout=300)
    assert junit.exists(), proc.stdout + proc.stderr
    result: dict[str, tuple[str, str]] = {}
    for case in ET.parse(junit).getroot().iter("testcase"):
        outcome, message = "passed", ""
        for child in case:  # a teardown error comes after a passed call: the worst one wins
            if child.tag in ("failure", "error"):
                outcome = "failed" if child.tag == "failure" or outcome == "failed" else "error"
                message += (child.get("message") or "") + (child.text or "")
        result[case.get("name")] = (outcome, message)
    return result


@pytest.mark.parametrize(("test", "names"), [
    ("test_leaks_a_thread", ["thread 'leaky-thread'", "daemon", "target=Event.wait"]),
    ("test_leaks_a_socket", ["socket fd", "socket:[", "tcp 127.0.0.1:", "LISTEN", "socket.socket fd="]),
    ("test_leaks_a_pty", ["/dev/ptmx (pty master)", "/dev/pts/"]),
    ("test_leaks_a_task", ["task 'leaky-task'", "test_leaks_a_task.<locals>.forever",
                           "suspended at test_inner.py:"]),
    ("test_leaks_a_server", ["tcp 127.0.0.1:", "LISTEN"]),
    ("test_leaks_a_pipe", ["pipe fd", "pipe:["]),
    ("test_leaks_an_event_loop", ["epoll fd", "anon_inode:[eventpoll]", "unix (unnamed)"]),
    ("test_allowed_thread_but_not_socket", ["socket fd"]),
])
def test_a_leak_fails_the_test_and_names_what_leaked(outcomes, test: str, names: list[str]) -> None:
    outcome, message = outcomes[test]
    assert outcome == "error", (outcome, message)
    assert f"test_inner.py::{test} left behind:" in message
    for name in names:
        assert name in message, message


@pytest.mark.parametrize("test", ["test_clean", "test_clean_async",
                                  "test_garbage_is_collected_before_counting", "test_allowed_thread"])
def test_a_clean_test_passes(outcomes, test: str) -> None:
    assert outcomes[test] == ("passed", "")


def test_a_failed_test_is_not_failed_again_for_its_leaks(outcomes) -> None:
    outcome, message = outcomes["test_fails_and_leaks"]
    assert outcome == "failed" and "the test's own failure" in message
    assert "left behind" not in message


def test_the_checker_is_on_in_this_suite(request: pytest.FixtureRequest) -> None:
    assert "_leak_check" in request.fixturenames
