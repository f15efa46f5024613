"""cellctl/aio.py: waits that keep a cancellation, and the rule that keeps asyncio.wait_for out
of the daemon and its fakes (on Python 3.11 it loses a cancellation that arrives in the turn
its awaitable completes, gh-86296: the simulated cell's robot once reconnected forever after
being told to stop)."""

from __future__ import annotations

import asyncio
import re
from pathlib import Path

import pytest

from cellctl.aio import cancel_and_wait, close_writer, wait_set

ROOT = Path(__file__).resolve().parent.parent


async def test_wait_set_says_whether_the_event_came() -> None:
    event = asyncio.Event()
    assert await wait_set(event, 0.0) is False  # not set: the bound ends it
    asyncio.get_running_loop().call_soon(event.set)
    assert await wait_set(event, 60.0) is True  # a bound on a hang, not a timing


async def test_a_cancellation_that_comes_with_the_event_is_kept() -> None:
    """The race 3.11's wait_for loses: the event is set and the waiter cancelled in one turn."""
    event = asyncio.Event()
    waiter = asyncio.create_task(wait_set(event, 60.0))
    await asyncio.sleep(0)  # the waiter is waiting now
    event.set()
    waiter.cancel()
    with pytest.raises(asyncio.CancelledError):
        await waiter


async def test_cancel_and_wait_cancels_again_a_task_that_went_on() -> None:
    went_on = asyncio.Event()

    async def loses_one_cancellation() -> None:
        try:
            await asyncio.Event().wait()
        except asyncio.CancelledError:
            went_on.set()  # as a library that swallowed it would
        await asyncio.Event().wait()  # never set: only a second cancellation ends it

    task = asyncio.create_task(loses_one_cancellation())
    await asyncio.sleep(0)
    await cancel_and_wait(task, None, retry_s=0.01)
    assert went_on.is_set() and task.cancelled()


async def test_cancel_and_wait_drops_the_errors_of_what_it_stops() -> None:
    async def fails() -> None:
        raise OSError("already broken")

    task = asyncio.create_task(fails())
    await asyncio.sleep(0)
    await cancel_and_wait(task)  # no raise, no "exception was never retrieved"
    assert isinstance(task.exception(), OSError)


async def test_close_writer_closes_the_stream_the_peer_sees_and_a_broken_one_quietly() -> None:
    got: asyncio.Queue[bytes] = asyncio.Queue()

    async def peer(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        await got.put(await reader.read())  # everything until the close
        writer.close()

    server = await asyncio.start_server(peer, "127.0.0.1", 0)
    port = server.sockets[0].getsockname()[1]
    try:
        _, writer = await asyncio.open_connection("127.0.0.1", port)
        writer.write(b"last words")
        await close_writer(writer, 60.0)  # a bound on a hang, not a timing
        assert writer.is_closing() and await got.get() == b"last words"
        await close_writer(writer, 60.0)  # closed already: nothing raised
    finally:
        server.close()
        await server.wait_closed()


def test_the_daemon_and_its_fakes_do_not_use_asyncio_wait_for() -> None:
    found = [f"{path.relative_to(ROOT)}:{n}" for folder in ("cellctl", "devices")
             for path in sorted((ROOT / folder).rglob("*.py"))
             for n, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1)
             if re.search(r"\basyncio\.wait_for\(|\bfrom asyncio import .*\bwait_for\b", line)]
    assert not found, ("asyncio.wait_for loses cancellations on Python 3.11 (gh-86296); use "
                       f"`async with asyncio.timeout(...)` or cellctl.aio.wait_set: {found}")
