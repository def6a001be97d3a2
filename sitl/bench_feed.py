"""Benchmark: Zenoh publish -> DetectionFeed (asyncio) latency on loopback.

Two Zenoh sessions in one process (one listens on tcp/127.0.0.1:<free port>,
the other connects; multicast scouting off).  A publisher thread puts a
realistic detection message (two buildings and one aircraft) every
``interval_s``; the latency of a message is from just before ``put`` to the
moment ``await feed.get()`` returns it on the event loop -- Zenoh transport,
the callback's parse and the call_soon_threadsafe wake-up included.  Both
timestamps come from ``time.perf_counter`` in the same process.
"""

from __future__ import annotations

import asyncio
import socket
import threading
import time

import numpy as np

from sensors.feed import DetectionFeed, ZenohPublisher, detections_key
from sensors.messages import Detection, DetectionMessage, encode_detections
from sensors.zenoh_config import ZenohSettings


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _payload(seq: int) -> bytes:
    dets = (
        Detection("cylinder", 28.7536640, 77.1160412, None, 25.0, 400.0, None, 1.0, "cylinder-0"),
        Detection("cylinder", 28.7522719, 77.1180367, None, 35.0, 400.0, None, 1.0, "cylinder-1"),
        Detection("sphere", 28.7530, 77.1170, 180.0, 30.0, None, (-15.0, 0.1, 0.0), 1.0, "sphere-5"),
    )
    return encode_detections(DetectionMessage(1, time.time(), f"bench-{seq}", dets))


async def _run(messages: int, interval_s: float, warmup: int) -> dict:
    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    key = detections_key("bench")
    total = messages + warmup
    sent = np.full(total, np.nan)
    got = np.full(total, np.nan)
    async with DetectionFeed(ZenohSettings.listening_on(endpoint), "bench", queue_size=total) as feed:
        async with ZenohPublisher(ZenohSettings.connecting_to(endpoint), key) as pub:
            if not await pub.wait_matching(10.0):
                raise RuntimeError("bench_feed: the publisher never matched the subscriber")

            def produce() -> None:
                for i in range(total):
                    data = _payload(i)
                    sent[i] = time.perf_counter()
                    pub.put(data)
                    time.sleep(interval_s)

            producer = threading.Thread(target=produce, name="bench-publisher", daemon=True)
            producer.start()
            received = 0
            while received < total:
                try:
                    msg = await feed.get(timeout_s=5.0)
                except asyncio.TimeoutError:
                    break
                got[int(msg.sensor.split("-")[1])] = time.perf_counter()
                received += 1
            producer.join(10.0)
        stats = feed.stats()
    lat_ms = (got[warmup:] - sent[warmup:]) * 1e3
    ok = lat_ms[np.isfinite(lat_ms)]
    return {
        "messages": int(messages),
        "received": int(ok.size),
        "lost": int(messages - ok.size),
        "payload_bytes": len(_payload(0)),
        "interval_ms": interval_s * 1e3,
        "p50_ms": float(np.percentile(ok, 50)) if ok.size else float("nan"),
        "p90_ms": float(np.percentile(ok, 90)) if ok.size else float("nan"),
        "p99_ms": float(np.percentile(ok, 99)) if ok.size else float("nan"),
        "max_ms": float(ok.max()) if ok.size else float("nan"),
        "queue_overflow": int(stats["queue_overflow"]),
        "callback_errors": int(stats["callback_errors"]),
    }


def bench_feed_latency(messages: int = 2000, interval_s: float = 0.002, warmup: int = 50) -> dict:
    """Publish-to-asyncio-queue latency [ms] (p50, p90, p99, max) over ``messages`` loopback messages."""
    if messages < 1:
        raise ValueError("messages must be >= 1")
    return asyncio.run(_run(messages, interval_s, warmup))


if __name__ == "__main__":  # pragma: no cover
    import json

    print(json.dumps(bench_feed_latency(), indent=2))
