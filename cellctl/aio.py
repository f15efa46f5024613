"""Two asyncio waits that a shutdown can rely on.

On Python 3.11 `asyncio.wait_for` loses a cancellation that arrives in the same turn of the
loop as the thing it waits for (gh-86296, fixed by 3.12's rewrite on `asyncio.timeout`): it
returns the result and the task that was told to stop runs on. The simulated cell's robot
did just that once (CI, under load): cancelled while closing a lost session, it went back to
reconnecting, and the cell never finished. So cellctl and its fakes bound a wait with
`asyncio.timeout` (tests/test_aio.py keeps `asyncio.wait_for` out of them), and end tasks with
`cancel_and_wait`, which cancels again any task that went on after a cancellation: a
library's own `wait_for` can still lose one. `close_writer` is the bounded close of a stream
that the link, the control socket and the fake robot share.
"""

from __future__ import annotations

import asyncio
import contextlib

RETRY_S = 0.5  # how long a cancelled task has to end before it is cancelled again


async def wait_set(event: asyncio.Event, timeout_s: float) -> bool:
    """Wait for `event` at most `timeout_s` seconds; True if it is set."""
    with contextlib.suppress(TimeoutError):
        async with asyncio.timeout(max(timeout_s, 0.0)):
            await event.wait()
    return event.is_set()


async def close_writer(writer: asyncio.StreamWriter, timeout_s: float) -> None:
    """Close a stream and wait at most `timeout_s` for it to be closed; one already broken,
    or a peer that never answers, is left closed all the same."""
    with contextlib.suppress(OSError):  # ConnectionError and TimeoutError are OSErrors
        writer.close()
        async with asyncio.timeout(timeout_s):
            await writer.wait_closed()


async def cancel_and_wait(*tasks: asyncio.Future | None, retry_s: float = RETRY_S) -> None:
    """Cancel the tasks and return once every one has ended, cancelling again each
    `retry_s` any that lost its cancellation. Their results and errors are dropped (they are
    being stopped); a cancellation of the caller itself still propagates."""
    pending = {t for t in tasks if t is not None and not t.done()}
    while pending:
        for task in pending:
            task.cancel()
        _, pending = await asyncio.wait(pending, timeout=retry_s)
    for task in tasks:
        if task is not None and not task.cancelled():
            task.exception()  # retrieved: not logged as "never retrieved"
