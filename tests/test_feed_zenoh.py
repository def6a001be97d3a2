"""sensors.feed over two real Zenoh sessions on loopback (explicit 127.0.0.1 endpoints, no multicast)."""

from __future__ import annotations

import asyncio
import json
import socket
import time

import pytest

from sensors.feed import DetectionFeed, FeedClosed, ZenohPublisher, detections_key
from sensors.messages import Detection, DetectionMessage, encode_detections
from sensors.zenoh_config import ZenohSettings, ZenohSettingsError, config_items, to_zenoh_config

VEHICLE = "t1"
KEY = detections_key(VEHICLE)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def endpoint(port: int) -> str:
    return f"tcp/127.0.0.1:{port}"


def message(seq: int, stamp_s: float | None = None) -> bytes:
    det = Detection("cylinder", 28.75, 77.11, None, 20.0, 100.0, None, 1.0, "c0")
    return encode_detections(DetectionMessage(1, time.time() if stamp_s is None else stamp_s, f"seq-{seq}", (det,)))


def seq_of(msg: DetectionMessage) -> int:
    return int(msg.sensor.split("-")[1])


async def until(pred, timeout_s: float = 5.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not pred():
        if time.monotonic() > deadline:
            raise AssertionError("condition not met in time")
        await asyncio.sleep(0.01)


async def publish(pub: ZenohPublisher, seqs) -> None:
    for i in seqs:
        assert pub.put(message(i))
        if i % 20 == 0:
            await asyncio.sleep(0)  # let the loop breathe; the order must hold regardless


async def receive(feed: DetectionFeed, n: int, timeout_s: float = 5.0) -> list[int]:
    return [seq_of(await feed.get(timeout_s=timeout_s)) for _ in range(n)]


# -- settings -------------------------------------------------------------------


def test_settings_keep_traffic_where_asked():
    items = config_items(ZenohSettings.connecting_to("tcp/127.0.0.1:7447"))
    assert items["scouting/multicast/enabled"] is False
    assert items["listen/endpoints"] == []  # not Zenoh's default tcp/[::]:0 on every interface
    assert items["connect/endpoints"] == ["tcp/127.0.0.1:7447"]
    cfg = to_zenoh_config(ZenohSettings.listening_on("tcp/127.0.0.1:7447", username="u", password="p"))
    assert json.loads(cfg.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7447"]
    assert json.loads(cfg.get_json("scouting/multicast/enabled")) is False
    assert json.loads(cfg.get_json("transport/auth/usrpwd/user")) == "u"
    tls = config_items(ZenohSettings.connecting_to("tls/localhost:7447", tls_root_ca="ca.pem", tls_cert="c.pem", tls_key="k.pem"))
    assert tls["transport/link/tls/root_ca_certificate"] == "ca.pem"
    assert tls["transport/link/tls/connect_private_key"] == "k.pem" and tls["transport/link/tls/enable_mtls"] is True


@pytest.mark.parametrize(
    "kw",
    [
        {"mode": "router"},
        {"mode": "client"},  # a client needs an endpoint
        {"connect": ("127.0.0.1:7447",)},  # no protocol
        {"listen": ("carrier-pigeon/x",)},
        {"connect": ("tcp/127.0.0.1:1",), "username": "u"},  # password missing
        {"connect": ("tcp/127.0.0.1:1",), "tls_cert": "c.pem"},  # key missing
    ],
)
def test_bad_settings_are_refused(kw):
    with pytest.raises(ZenohSettingsError):
        ZenohSettings(**kw)


def test_settings_from_mapping():
    s = ZenohSettings.from_mapping({"mode": "peer", "connect": ["tcp/127.0.0.1:7447"]})
    assert s.connect == ("tcp/127.0.0.1:7447",)
    with pytest.raises(ZenohSettingsError, match="conect"):
        ZenohSettings.from_mapping({"conect": []})


def test_vehicle_id_must_be_one_key_chunk():
    for bad in ("", "a/b", "a*", "x$y"):
        with pytest.raises(ValueError):
            detections_key(bad)


# -- loopback -------------------------------------------------------------------


async def test_messages_arrive_in_order():
    port = free_port()
    async with DetectionFeed(ZenohSettings.listening_on(endpoint(port)), VEHICLE, queue_size=1000) as feed:
        async with ZenohPublisher(ZenohSettings.connecting_to(endpoint(port)), KEY) as pub:
            assert await pub.wait_matching(5.0)
            await publish(pub, range(300))
            assert await receive(feed, 300) == list(range(300))
        stats = feed.stats()
        assert stats["messages_ok"] == 300 and stats["messages_dropped"] == 0 and stats["callback_errors"] == 0


async def test_publisher_side_restart():
    port = free_port()
    async with DetectionFeed(ZenohSettings.listening_on(endpoint(port)), VEHICLE) as feed:
        for session in range(3):  # the publisher's session is closed and reopened twice
            async with ZenohPublisher(ZenohSettings.connecting_to(endpoint(port)), KEY) as pub:
                assert await pub.wait_matching(5.0)
                seqs = range(session * 10, session * 10 + 10)
                await publish(pub, seqs)
                assert await receive(feed, 10) == list(seqs)
        assert feed.stats()["messages_ok"] == 30


async def test_subscriber_side_restart():
    port = free_port()
    listen = ZenohSettings.listening_on(endpoint(port))
    async with ZenohPublisher(ZenohSettings.connecting_to(endpoint(port), retry_period_max_ms=200), KEY) as pub:
        for run in range(2):  # the daemon side goes away and comes back on the same endpoint
            async with DetectionFeed(listen, VEHICLE) as feed:
                assert await pub.wait_matching(10.0)  # the publisher reconnected by itself
                seqs = range(run * 10, run * 10 + 10)
                await publish(pub, seqs)
                assert await receive(feed, 10) == list(seqs)
            assert feed.closed
            await until(lambda: not pub.matching)


async def test_queue_overflow_drops_oldest_and_counts():
    port = free_port()
    async with DetectionFeed(ZenohSettings.listening_on(endpoint(port)), VEHICLE, queue_size=5) as feed:
        async with ZenohPublisher(ZenohSettings.connecting_to(endpoint(port)), KEY) as pub:
            assert await pub.wait_matching(5.0)
            for i in range(20):
                pub.put(message(i))
            await until(lambda: feed.stats()["received"] == 20)
        stats = feed.stats()
        assert stats["queue_overflow"] == 15 and stats["by_reason"]["queue_overflow"] == 15
        assert [seq_of(m) for m in feed.drain()] == list(range(15, 20))  # the newest five survive


async def test_malformed_payloads_are_counted_not_raised():
    port = free_port()
    junk = [
        b"\xff\xfe\x00garbage",
        b"{not json",
        b"[" * 10000 + b"]" * 10000,
        json.dumps({"schema": 2, "stamp": time.time(), "sensor": "s", "detections": []}).encode(),
        json.dumps([1, 2, 3]).encode(),
        message(0, stamp_s=time.time() - 3600.0),  # stale
        json.dumps({"schema": 1, "stamp": time.time(), "sensor": "s", "detections": [{"kind": "blob"}]}).encode(),
    ]
    async with DetectionFeed(ZenohSettings.listening_on(endpoint(port)), VEHICLE) as feed:
        async with ZenohPublisher(ZenohSettings.connecting_to(endpoint(port)), KEY) as pub:
            assert await pub.wait_matching(5.0)
            for j in junk:
                pub.put(j)
            pub.put(message(7))
            first = await feed.get(timeout_s=5.0)
        # The message with one bad detection is kept (empty); the valid one follows.
        assert first.sensor == "s" and first.detections == ()
        assert seq_of(await feed.get(timeout_s=5.0)) == 7
        stats = feed.stats()
    assert stats["callback_errors"] == 0
    assert stats["received"] == len(junk) + 1
    assert stats["messages_dropped"] == 6
    assert stats["by_reason"] == {
        "not_utf8": 1, "not_json": 1, "too_deep": 1, "bad_schema": 1, "not_object": 1, "stale": 1,
        "detection_bad_kind": 1,
    }



async def test_only_a_message_that_validates_shows_the_sensor_alive():
    """Garbage on the detections key (another publisher, a broken sensor) is dropped and counted,
    and does not make a silent sensor look alive: the feed-loss failsafe reads this age."""
    port = free_port()
    async with DetectionFeed(ZenohSettings.listening_on(endpoint(port)), VEHICLE) as feed:
        async with ZenohPublisher(ZenohSettings.connecting_to(endpoint(port)), KEY) as pub:
            assert await pub.wait_matching(5.0)
            pub.put(b"not json at all")
            await until(lambda: feed.stats()["received"] == 1)
            assert feed.seconds_since_last_valid_message() is None  # nothing valid yet
            pub.put(message(1))
            await feed.get(timeout_s=5.0)
            await asyncio.sleep(0.3)
            for _ in range(5):
                pub.put(b"not json at all")
            await until(lambda: feed.stats()["received"] == 7)
            assert feed.seconds_since_last_valid_message() >= 0.3  # the garbage refreshed nothing
            pub.put(message(2))
            await feed.get(timeout_s=5.0)
            assert feed.seconds_since_last_valid_message() < 0.3
        assert feed.stats()["messages_dropped"] == 6

async def test_iteration_ends_when_the_feed_closes():
    port = free_port()
    async with DetectionFeed(ZenohSettings.listening_on(endpoint(port)), VEHICLE) as feed:
        async with ZenohPublisher(ZenohSettings.connecting_to(endpoint(port)), KEY) as pub:
            assert await pub.wait_matching(5.0)
            pub.put(message(1))
            await until(lambda: feed.pending == 1)

        async def consume():
            return [seq_of(m) async for m in feed]

        task = asyncio.create_task(consume())
        await asyncio.sleep(0.05)
        await feed.aclose()
        assert await asyncio.wait_for(task, 5.0) == [1]
    with pytest.raises(FeedClosed):
        await feed.get()
