"""sensors.aio: a bounded wait that never loses a cancel, and a stop that outlasts a stubborn task."""

import asyncio
import pathlib

import pytest

from sensors.aio import cancel_and_wait, wait_for

ROOT = pathlib.Path(__file__).resolve().parents[1]


async def _status_like_loop(ev: asyncio.Event, wait, ticks: list) -> None:
    # The daemon's status loop: wait for "dirty" or a period, publish, again.
    while True:
        ev.clear()
        try:
            await wait(ev.wait(), 1.0)
        except asyncio.TimeoutError:
            pass
        ticks.append(1)


async def _set_then_cancel(wait) -> bool:
    """True if the loop stopped after an event set and a cancel in the same loop iteration."""
    ev, ticks = asyncio.Event(), []
    t = asyncio.create_task(_status_like_loop(ev, wait, ticks))
    await asyncio.sleep(0.02)
    ev.set()
    t.cancel()
    done, _ = await asyncio.wait([t], timeout=1.5)
    while not t.done():  # clean up whatever happened
        t.cancel()
        await asyncio.wait([t], timeout=0.1)
    return bool(done)


async def test_a_cancel_landing_with_the_awaited_event_stops_the_loop():
    assert await _set_then_cancel(wait_for)


async def test_the_race_is_real_for_the_standard_wait_for_on_this_python():
    # What the helper exists for: on 3.11 the standard wait_for drops this cancel (gh-86296).
    import sys

    stopped = await _set_then_cancel(asyncio.wait_for)
    if sys.version_info < (3, 12):
        assert not stopped
    else:
        assert stopped


async def test_wait_for_times_out_with_timeout_error_and_returns_results():
    assert await wait_for(asyncio.sleep(0.01, result=7), 1.0) == 7
    with pytest.raises(TimeoutError):
        await wait_for(asyncio.sleep(5.0), 0.05)
    assert await wait_for(asyncio.sleep(0, result="x"), None) == "x"


async def test_cancel_and_wait_ends_a_task_that_swallows_its_first_cancel(caplog):
    swallowed = []

    async def stubborn():
        try:
            await asyncio.sleep(10)
        except asyncio.CancelledError:
            swallowed.append(1)  # a library that eats the cancel and carries on
        await asyncio.sleep(10)

    async def obedient():
        await asyncio.sleep(10)

    async def failed():
        raise ValueError("boom")

    a = asyncio.create_task(stubborn(), name="stubborn")
    b = asyncio.create_task(obedient(), name="obedient")
    c = asyncio.create_task(failed(), name="failed")
    await asyncio.sleep(0.01)
    names = await wait_for(cancel_and_wait([a, b, c], recancel_every_s=0.05, what="test task"), 2.0)
    assert names == ["stubborn"] and swallowed == [1]
    assert a.cancelled() and b.cancelled() and isinstance(c.exception(), ValueError)
    assert "test task stubborn survived its cancel" in caplog.text


def test_no_io_module_uses_the_standard_wait_for():
    offenders = [f"{p.relative_to(ROOT)}:{i}" for d in ("daemon", "sensors", "sitl")
                 for p in sorted((ROOT / d).rglob("*.py")) if p.name != "aio.py"
                 for i, line in enumerate(p.read_text().splitlines(), 1) if "asyncio.wait_for(" in line]
    assert offenders == []
