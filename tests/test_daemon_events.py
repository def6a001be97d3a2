"""daemon.status.StatusBus: a blocked event publisher never holds the event loop."""

from __future__ import annotations

import json
import threading
import time
import types

import daemon.status as status
from daemon.status import StatusBus, event_message


class _Publisher:
    def __init__(self, gate: threading.Event | None = None):
        self.gate, self.sent = gate, []

    def put(self, payload):
        if self.gate is not None:
            self.gate.wait()  # Zenoh's BLOCK congestion control on a stalled link
        self.sent.append(json.loads(payload))

    def undeclare(self):
        pass


def _session(gate):
    pubs = {}

    def declare_publisher(key, **kw):
        pubs[key.rsplit("/", 1)[1]] = p = _Publisher(gate if key.endswith("/events") else None)
        return p

    return types.SimpleNamespace(declare_publisher=declare_publisher,
                                 declare_queryable=lambda key, cb: _Publisher()), pubs


async def _no_command(name):
    return True, ""


async def test_events_wait_for_a_stalled_network_off_the_loop_in_order_and_a_full_queue_drops_the_oldest(monkeypatch):
    monkeypatch.setattr(status, "EVENT_QUEUE", 5)
    gate = threading.Event()
    session, pubs = _session(gate)
    with StatusBus(session, "e1", _no_command) as bus:
        t0 = time.monotonic()
        bus.publish_event(event_message("e1", "info", "event 0"))
        while bus._events and time.monotonic() - t0 < 2.0:
            time.sleep(0.005)  # the pump has taken it into the put that blocks
        for k in range(1, 8):
            bus.publish_event(event_message("e1", "info", f"event {k}"))
        assert time.monotonic() - t0 < 0.5  # the loop was not held by the blocked put
        bus.publish_status({"state": "flying"})  # status (DROP) goes out meanwhile
        assert pubs["status"].sent == [{"state": "flying"}] and pubs["events"].sent == []
        gate.set()
        deadline = time.monotonic() + 5.0
        while len(pubs["events"].sent) < 6 and time.monotonic() < deadline:
            time.sleep(0.01)
    # The first went to the blocked put; of the 7 queued behind it the 2 oldest were dropped.
    assert [e["message"] for e in pubs["events"].sent] == ["event 0"] + [f"event {k}" for k in range(3, 8)]
    assert bus.dropped["events"] == 2 and bus.published["events"] == 6


async def test_the_stop_sends_the_last_events_and_does_not_wait_for_ever_on_a_blocked_one(monkeypatch):
    monkeypatch.setattr(status, "EVENT_DRAIN_S", 0.3)
    session, pubs = _session(None)
    with StatusBus(session, "e1", _no_command) as bus:
        bus.publish_event(event_message("e1", "state", "flying -> stopped"))
    assert [e["message"] for e in pubs["events"].sent] == ["flying -> stopped"]  # drained at the close
    gate = threading.Event()
    session, pubs = _session(gate)
    t0 = time.monotonic()
    with StatusBus(session, "e1", _no_command) as bus:
        bus.publish_event(event_message("e1", "info", "stuck"))
    assert time.monotonic() - t0 < 1.5 and pubs["events"].sent == []  # abandoned after the drain time
    gate.set()


def test_an_event_with_an_infinite_or_nan_field_is_published_with_null():
    """allow_nan=False alone raised ValueError in the tick that published such an event."""
    ev = event_message("uav1", "warning", "w", lag_s=float("inf"), seen=[float("nan"), 2.0])
    payload = json.loads(status._dumps(ev), parse_constant=lambda c: (_ for _ in ()).throw(ValueError(c)))
    assert payload["lag_s"] is None and payload["seen"] == [None, 2.0]
