"""asyncio helpers every I/O module uses in place of the standard ones that lose a cancellation.

Python 3.11's ``asyncio.wait_for`` returns the inner result and drops the caller's
cancellation when the awaited thing completes in the same loop iteration as the cancel
(CPython gh-86296, fixed in 3.12 by rebuilding ``wait_for`` on ``asyncio.timeout``).  A
long-lived loop such as ``while True: await wait_for(event.wait(), 1.0)`` then never stops:
that was the daemon's intermittent stop hang (its status loop waits on a "status dirty"
event that telemetry sets many times a second, so now and then the stop's cancel and a
telemetry update landed together and the TaskGroup waited for ever on an idle loop).
:func:`wait_for` has the same contract on every supported Python and never loses a cancel.
"""

from __future__ import annotations

import asyncio
import logging
from typing import Any, Awaitable, Iterable

log = logging.getLogger(__name__)


async def wait_for(aw: Awaitable[Any], timeout_s: float | None) -> Any:
    """``await aw`` bounded by ``timeout_s`` seconds (None: unbounded).

    Raises :class:`TimeoutError` (``asyncio.TimeoutError`` is the same class since 3.11) when
    the time is up; a cancellation of the caller always propagates, whatever ``aw`` did.
    """
    async with asyncio.timeout(timeout_s):
        return await aw


async def cancel_and_wait(tasks: Iterable[asyncio.Task], recancel_every_s: float = 0.25,
                          what: str = "task") -> list[str]:
    """Cancel ``tasks`` and wait until every one has ended, cancelling again any still running.

    A task can survive one cancel (a library that catches it, a ``wait_for`` of another
    module that swallows it); a stop must not depend on each one honouring the first.
    Returns the names of the tasks that needed more than one cancel (each also logged as a
    warning: it is a bug to fix).
    """
    tasks = list(tasks)
    pending = {t for t in tasks if not t.done()}
    for t in pending:
        t.cancel()
    stubborn: list[str] = []
    while pending:
        _, pending = await asyncio.wait(pending, timeout=recancel_every_s)
        for t in pending:
            name = t.get_name()
            if name not in stubborn:
                stubborn.append(name)
                log.warning("%s %s survived its cancel; cancelling it again", what, name)
            t.cancel()
    for t in tasks:  # retrieved, as gather(return_exceptions=True) would: no "never retrieved" noise
        if not t.cancelled():
            t.exception()
    return stubborn
