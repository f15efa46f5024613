"""SIGINT and SIGTERM (Ctrl-C, systemd's stop) as an asyncio event, for every long-running
command: one place, so each stops the same orderly way (the stop event, then its shutdown)."""

from __future__ import annotations

import asyncio
import contextlib
import signal
from collections.abc import Iterator

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


@contextlib.contextmanager
def stop_on_signals(stop: asyncio.Event) -> Iterator[None]:
    """Inside, the stop signals set `stop`; leaving takes the handlers off again. Where the
    loop cannot take signals (not the main thread, another platform) nothing is installed."""
    loop = asyncio.get_running_loop()
    for sig in STOP_SIGNALS:
        with contextlib.suppress(NotImplementedError, RuntimeError):
            loop.add_signal_handler(sig, stop.set)
    try:
        yield
    finally:
        for sig in STOP_SIGNALS:
            with contextlib.suppress(NotImplementedError, RuntimeError):
                loop.remove_signal_handler(sig)
