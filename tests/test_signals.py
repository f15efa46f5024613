"""`stop_on_signals`: SIGTERM (systemd's stop) and SIGINT set the stop event inside, and
leaving takes the handlers off again (a second run in the same process starts clean)."""

from __future__ import annotations

import asyncio
import os
import signal

import pytest

from cellctl.service.signals import stop_on_signals


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_a_stop_signal_sets_the_event_and_the_handler_goes_on_leaving(sig) -> None:
    async def main() -> tuple[bool, bool]:
        stop = asyncio.Event()
        with stop_on_signals(stop):
            os.kill(os.getpid(), sig)
            await asyncio.wait_for(stop.wait(), 5.0)  # a bound on a hang, not a timing
        # nothing left to remove: remove_signal_handler says whether one was there
        return stop.is_set(), asyncio.get_running_loop().remove_signal_handler(sig)

    assert asyncio.run(main()) == (True, False)
