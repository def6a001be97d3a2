"""Zenoh detection feed -> asyncio, and a small JSON publisher.

Zenoh (1.x) has no asyncio API: a subscriber's callback runs on one of
Zenoh's own threads.  :class:`DetectionFeed` bridges it like this:

* the callback copies the payload and parses it **there** with
  :func:`sensors.messages.parse_detections` (never raises; the whole callback
  body is guarded as well), so junk never takes a queue slot and parsing does
  not run on the event loop the planner shares;
* a valid message goes into a bounded buffer owned by the feed; when the
  buffer is full the **oldest** message is dropped and counted under
  ``queue_overflow`` (a newer detection is worth more than an older one);
* the event loop is woken with ``loop.call_soon_threadsafe``, at most once
  per batch (a single pending wake-up, so a stalled loop cannot pile up an
  unbounded backlog of callbacks).

Counters (:class:`sensors.messages.DropCounters` plus the overflow) are
shared by the callback thread and the loop, so they sit behind one lock.

Shutdown undeclares the subscriber and closes the session in a worker
thread with a timeout (closing can block on a dead link), before the event
loop ends.
"""

from __future__ import annotations

import asyncio
import collections
import json
import logging
import threading
import time
from collections.abc import Callable, Mapping
from typing import Any

from .aio import wait_for
from .messages import DEFAULT_LIMITS, DetectionMessage, DropCounters, MessageLimits, parse_detections
from .zenoh_config import ZenohSettings, to_zenoh_config, vehicle_id_problem, zenoh_error_text

log = logging.getLogger(__name__)

DEFAULT_QUEUE_SIZE = 64
OPEN_TIMEOUT_S = 10.0
CLOSE_TIMEOUT_S = 5.0


class FeedError(RuntimeError):
    """The Zenoh session could not be opened or used (foreign errors translated)."""


class FeedClosed(Exception):
    """``get()`` on a feed that is closed and drained."""


def detections_key(vehicle_id: str) -> str:
    """The key expression detections for ``vehicle_id`` arrive on."""
    _check_vehicle_id(vehicle_id)
    return f"uav/{vehicle_id}/detections"


def _check_vehicle_id(vehicle_id: str) -> None:
    problem = vehicle_id_problem(vehicle_id)
    if problem:
        raise ValueError(problem)


async def open_session(settings: ZenohSettings, timeout_s: float = OPEN_TIMEOUT_S):
    """Open a Zenoh session in a worker thread (a client may block while connecting)."""
    import zenoh

    config = to_zenoh_config(settings)
    try:
        return await wait_for(asyncio.to_thread(zenoh.open, config), timeout_s)
    except asyncio.TimeoutError as e:
        raise FeedError(f"zenoh: session did not open within {timeout_s:g} s ({settings.connect or settings.listen})") from e
    except zenoh.ZError as e:
        raise FeedError(f"zenoh: cannot open session: {zenoh_error_text(e)}") from e


async def close_quietly(*entities: Any, session: Any = None, timeout_s: float = CLOSE_TIMEOUT_S) -> bool:
    """Undeclare ``entities`` then close ``session`` in a thread; False if it timed out or failed."""

    def work() -> None:
        for ent in entities:
            if ent is not None:
                try:
                    ent.undeclare()
                except Exception as e:  # noqa: BLE001 - shutdown goes on whatever the entity says
                    log.debug("zenoh undeclare failed: %s", e)
        if session is not None:
            session.close()

    try:
        await wait_for(asyncio.to_thread(work), timeout_s)
        return True
    except asyncio.TimeoutError:
        log.warning("zenoh: close did not finish within %.1f s; abandoning it", timeout_s)
    except Exception as e:  # noqa: BLE001
        log.warning("zenoh: close failed: %s", e)
    return False


class DetectionFeed:
    """Detection messages from ``uav/<vehicle_id>/detections`` as an async iterator.

    ::

        async with DetectionFeed(settings, "uav1") as feed:
            async for msg in feed:      # DetectionMessage, oldest first
                ...

    ``queue_size`` bounds the messages waiting for the consumer (drop-oldest,
    counted).  ``now`` gives unix time [s] for the staleness checks of
    :func:`parse_detections` (pass ``None`` to skip them).  ``session`` lets
    the caller share an already open Zenoh session (then the feed neither
    opens nor closes it).
    """

    def __init__(
        self,
        config: ZenohSettings,
        vehicle_id: str,
        queue_size: int = DEFAULT_QUEUE_SIZE,
        now: Callable[[], float] | None = time.time,
        *,
        limits: MessageLimits = DEFAULT_LIMITS,
        session: Any = None,
        key_expr: str | None = None,
        open_timeout_s: float = OPEN_TIMEOUT_S,
        close_timeout_s: float = CLOSE_TIMEOUT_S,
    ):
        if queue_size < 1:
            raise ValueError("queue_size must be >= 1")
        self.settings = config
        self.vehicle_id = vehicle_id
        self.key_expr = key_expr or detections_key(vehicle_id)
        self.queue_size = int(queue_size)
        self._now = now
        self._limits = limits
        self._external_session = session
        self._session: Any = session
        self._subscriber: Any = None
        self._open_timeout_s = open_timeout_s
        self._close_timeout_s = close_timeout_s
        self._lock = threading.Lock()
        self._buffer: collections.deque[DetectionMessage] = collections.deque()
        self._counters = DropCounters()
        self._callback_errors = 0
        self._received = 0
        self._last_valid_s: float | None = None  # monotonic time of the last message that validated
        self._wake_pending = False
        self._loop: asyncio.AbstractEventLoop | None = None
        self._event: asyncio.Event | None = None
        self._closed = False

    # -- lifecycle ---------------------------------------------------------
    async def __aenter__(self) -> "DetectionFeed":
        self._loop = asyncio.get_running_loop()
        self._event = asyncio.Event()
        if self._session is None:
            self._session = await open_session(self.settings, self._open_timeout_s)
        try:
            self._subscriber = self._session.declare_subscriber(self.key_expr, self._on_sample)
        except Exception as e:
            if self._external_session is None:
                await close_quietly(session=self._session, timeout_s=self._close_timeout_s)
            raise FeedError(f"zenoh: cannot subscribe to {self.key_expr}: {e}") from e
        log.info("detection feed subscribed to %s", self.key_expr)
        return self

    async def __aexit__(self, *exc: Any) -> None:
        await self.aclose()

    async def aclose(self) -> None:
        """Undeclare the subscriber and close the session (if the feed opened it); idempotent."""
        if self._closed:
            return
        self._closed = True
        session = None if self._external_session is not None else self._session
        sub, self._subscriber = self._subscriber, None
        await close_quietly(sub, session=session, timeout_s=self._close_timeout_s)
        self._session = None
        if self._event is not None:
            self._event.set()  # wake a waiting get() so it sees the close

    @property
    def closed(self) -> bool:
        return self._closed

    # -- Zenoh thread --------------------------------------------------------
    def _on_sample(self, sample: Any) -> None:
        """Zenoh callback (Zenoh thread): parse, buffer, wake the loop; never raises."""
        try:
            payload = sample.payload.to_bytes()
            now_s = self._now() if self._now is not None else None
            result = parse_detections(payload, now_s=now_s, limits=self._limits)
            with self._lock:
                self._received += 1
                self._counters.record(result)
                if result.message is None:
                    return
                # Only a message that validates shows a live sensor: garbage on the key (another
                # publisher, a broken sensor) must not hold off the feed-loss failsafe.
                self._last_valid_s = time.monotonic()
                if len(self._buffer) >= self.queue_size:
                    self._buffer.popleft()
                    self._counters.count("queue_overflow")
                self._buffer.append(result.message)
                if self._wake_pending or self._closed:
                    return
                self._wake_pending = True
            loop = self._loop
            if loop is not None:
                loop.call_soon_threadsafe(self._wake)
        except RuntimeError:
            # The loop is closed (shutdown race): nothing to wake.
            with self._lock:
                self._wake_pending = False
        except Exception:  # noqa: BLE001 - an exception must never reach Zenoh's thread
            with self._lock:
                self._callback_errors += 1

    def _wake(self) -> None:  # event-loop thread
        with self._lock:
            self._wake_pending = False
        if self._event is not None:
            self._event.set()

    # -- consumer (event loop) -----------------------------------------------
    def get_nowait(self) -> DetectionMessage | None:
        """The oldest waiting message, or None."""
        with self._lock:
            return self._buffer.popleft() if self._buffer else None

    def drain(self) -> list[DetectionMessage]:
        """Every waiting message, oldest first."""
        with self._lock:
            out = list(self._buffer)
            self._buffer.clear()
        return out

    async def get(self, timeout_s: float | None = None) -> DetectionMessage:
        """Wait for the next message; raises ``asyncio.TimeoutError`` or :class:`FeedClosed`."""
        if self._event is None:
            raise FeedError("DetectionFeed used outside 'async with'")

        async def wait() -> DetectionMessage:
            assert self._event is not None
            while True:
                msg = self.get_nowait()
                if msg is not None:
                    return msg
                if self._closed:
                    raise FeedClosed(self.key_expr)
                self._event.clear()
                # Re-check after clear: a message may have landed in between.
                msg = self.get_nowait()
                if msg is not None:
                    return msg
                await self._event.wait()

        if timeout_s is None:
            return await wait()
        return await wait_for(wait(), timeout_s)

    def __aiter__(self) -> "DetectionFeed":
        return self

    async def __anext__(self) -> DetectionMessage:
        try:
            return await self.get()
        except FeedClosed:
            raise StopAsyncIteration from None

    # -- status --------------------------------------------------------------
    @property
    def pending(self) -> int:
        with self._lock:
            return len(self._buffer)

    def seconds_since_last_valid_message(self) -> float | None:
        """Monotonic seconds since the last message that parsed and validated arrived (a dropped
        one does not count: it tells nothing of the sensor), None before any."""
        with self._lock:
            t = self._last_valid_s
        return None if t is None else time.monotonic() - t

    def stats(self) -> dict[str, Any]:
        """JSON-ready counters: DropCounters' snapshot (``by_reason`` includes
        ``queue_overflow``; ``messages_ok`` counts messages that validated,
        some of which may later have been dropped by the queue), plus
        ``received``, ``pending`` and ``callback_errors`` (tests require 0)."""
        with self._lock:
            snap = self._counters.snapshot()
            snap["queue_overflow"] = self._counters.by_reason.get("queue_overflow", 0)
            snap["received"] = self._received
            snap["pending"] = len(self._buffer)
            snap["callback_errors"] = self._callback_errors
        return snap


class ZenohPublisher:
    """Publish JSON (or raw bytes) on one key expression.

    ::

        async with ZenohPublisher(settings, "uav/uav1/detections") as pub:
            pub.put(encode_detections(msg))

    ``put`` does not block (congestion control DROP: under back-pressure
    Zenoh drops, and a sensor stream prefers that to stalling).  ``session``
    shares an open session (then it is neither opened nor closed here).
    """

    def __init__(
        self,
        config: ZenohSettings,
        key_expr: str,
        *,
        session: Any = None,
        open_timeout_s: float = OPEN_TIMEOUT_S,
        close_timeout_s: float = CLOSE_TIMEOUT_S,
    ):
        self.settings = config
        self.key_expr = key_expr
        self._external_session = session
        self._session: Any = session
        self._publisher: Any = None
        self._open_timeout_s = open_timeout_s
        self._close_timeout_s = close_timeout_s
        self.published = 0
        self.errors = 0

    async def __aenter__(self) -> "ZenohPublisher":
        import zenoh

        if self._session is None:
            self._session = await open_session(self.settings, self._open_timeout_s)
        try:
            self._publisher = self._session.declare_publisher(
                self.key_expr, encoding=zenoh.Encoding.APPLICATION_JSON, congestion_control=zenoh.CongestionControl.DROP
            )
        except Exception as e:
            if self._external_session is None:
                await close_quietly(session=self._session, timeout_s=self._close_timeout_s)
            raise FeedError(f"zenoh: cannot declare a publisher on {self.key_expr}: {e}") from e
        return self

    async def __aexit__(self, *exc: Any) -> None:
        await self.aclose()

    async def aclose(self) -> None:
        pub, self._publisher = self._publisher, None
        if pub is None:
            return
        session = None if self._external_session is not None else self._session
        await close_quietly(pub, session=session, timeout_s=self._close_timeout_s)
        self._session = None

    def put(self, payload: bytes | str | Mapping[str, Any] | list) -> bool:
        """Publish one payload (a mapping or list is JSON-encoded); False (counted) on failure."""
        if self._publisher is None:
            raise FeedError("ZenohPublisher used outside 'async with'")
        if isinstance(payload, (Mapping, list)):
            payload = json.dumps(payload, separators=(",", ":"), allow_nan=False)
        if isinstance(payload, str):
            payload = payload.encode("utf-8")
        try:
            self._publisher.put(payload)
        except Exception as e:  # noqa: BLE001 - a failed put is counted, the stream goes on
            self.errors += 1
            log.debug("zenoh put on %s failed: %s", self.key_expr, e)
            return False
        self.published += 1
        return True

    @property
    def matching(self) -> bool:
        """Whether a subscriber currently matches this publisher's key."""
        try:
            if self._publisher is None:
                return False
            # The 1.x stub says bool; the binding returns a MatchingStatus.
            status = self._publisher.matching_status
            return bool(getattr(status, "matching", status))
        except Exception:  # noqa: BLE001
            return False

    async def wait_matching(self, timeout_s: float = 5.0, poll_s: float = 0.01) -> bool:
        """Wait until a subscriber matches (messages put before that are lost); False on timeout."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.matching:
                return True
            await asyncio.sleep(poll_s)
        return self.matching
