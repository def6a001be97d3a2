"""The daemon's autonomy worker (daemon.service.AutonomyWorker) and the tracks publisher's subscriber check."""

from __future__ import annotations

import asyncio
import json
import threading

import pytest

from daemon.service import AutonomyWorker, WorkerBusy


def test_results_exceptions_and_order():
    async def main():
        w = AutonomyWorker()
        seen = []
        assert await w.submit(lambda a, b: a + b, 2, 3) == 5
        with pytest.raises(ValueError, match="bad"):
            await w.submit(lambda: (_ for _ in ()).throw(ValueError("bad")))
        futs = [w.submit(seen.append, k) for k in range(3)]
        await asyncio.gather(*futs)
        assert seen == [0, 1, 2]
        names = await asyncio.gather(w.submit(lambda: threading.current_thread().name),
                                     w.submit(lambda: threading.current_thread().name))
        assert names == ["autonomy", "autonomy"]  # one long-lived thread, not the loop's
        w.close()
        with pytest.raises(WorkerBusy):
            w.submit(lambda: None)

    asyncio.run(main())


def test_one_call_at_a_time_even_when_the_caller_is_cancelled():
    async def main():
        w = AutonomyWorker(max_pending=2)
        gate = threading.Event()
        running = []
        overlap = []

        def slow(tag):
            running.append(tag)
            if len(running) > 1:
                overlap.append(tuple(running))
            gate.wait(10.0)
            running.remove(tag)
            return tag

        first = w.submit(slow, "a")
        task = asyncio.ensure_future(first)
        while running != ["a"]:  # the worker has taken the first call
            await asyncio.sleep(0.01)
        task.cancel()  # the awaiting task gives up; the call goes on in the worker
        later = [w.submit(slow, "b"), w.submit(slow, "c")]  # wait behind it instead of running beside it
        with pytest.raises(WorkerBusy):
            w.submit(slow, "d")  # bounded: a third waiting call is refused
        gate.set()
        assert await asyncio.wait_for(asyncio.gather(*later), 10.0) == ["b", "c"]
        assert overlap == []
        w.close()

    asyncio.run(main())


def test_tracks_wanted_only_while_subscribed(tmp_path):
    import socket
    import time

    import zenoh

    from daemon.status import StatusBus

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]

    def cfg(mode, key, ep):
        c = zenoh.Config()
        c.insert_json5("mode", json.dumps(mode))
        c.insert_json5("scouting/multicast/enabled", "false")
        c.insert_json5(key, json.dumps([ep]))
        return c

    async def main():
        daemon_side = zenoh.open(cfg("peer", "listen/endpoints", f"tcp/127.0.0.1:{port}"))
        ground = zenoh.open(cfg("client", "connect/endpoints", f"tcp/127.0.0.1:{port}"))
        try:
            async def on_command(name):
                return True, ""

            with StatusBus(daemon_side, "w1", on_command) as bus:
                assert bus.wanted("tracks") is False
                sub = ground.declare_subscriber("uav/w1/tracks", lambda s: None)
                t_end = time.monotonic() + 10.0
                while not bus.wanted("tracks") and time.monotonic() < t_end:
                    await asyncio.sleep(0.05)
                assert bus.wanted("tracks") is True
                sub.undeclare()
                assert bus.wanted("no-such-publisher") is True  # cannot say: publish
        finally:
            ground.close()
            daemon_side.close()

    asyncio.run(main())
