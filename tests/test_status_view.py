"""`uav-survey status` with nobody there and with a status gone old: what the operator is told."""

from __future__ import annotations


def test_the_status_view_says_when_its_status_is_old_and_when_no_peer_is_reached():
    """A daemon that stopped (or a ground link that went down) leaves its last status on the
    screen: older than STATUS_STALE_S it is flagged, and with no Zenoh peer reached the view
    says so instead of only waiting."""
    from rich.console import Console

    from daemon.status import STATUS_STALE_S, _render

    base = {"vehicle_id": "uav1", "state": "flying", "position": {}, "mission": {}, "link": {"autopilot": True},
            "coverage_fraction": 0.5}

    def text(*args, **kw):
        con = Console(record=True, width=200)
        con.print(_render(*args, **kw))
        return con.export_text()

    fresh = text(base, [], None, status_age_s=0.4, peers=1, endpoint="tcp/127.0.0.1:7447")
    assert "STALE" not in fresh and "no Zenoh peer" not in fresh
    old = text(base, [], None, status_age_s=STATUS_STALE_S + 9.6, peers=0, endpoint="tcp/127.0.0.1:7447")
    assert "STALE" in old and "no status for 13 s" in old
    assert "no Zenoh peer or router reached at tcp/127.0.0.1:7447" in old
    waiting = text(None, [], None, vehicle_id="uav1", peers=0, endpoint="tcp/127.0.0.1:7447")
    assert "waiting for uav/uav1/status" in waiting and "no Zenoh peer or router reached" in waiting


def test_the_peer_count_of_a_real_session_and_the_once_query_with_nobody_there(capsys):
    """A loopback session connecting to a port nobody listens on reaches no peer; ``--once`` then
    says so in one line on stderr and exits 1."""
    import socket

    import zenoh

    from daemon.status import peer_count, run_status_view
    from sensors.zenoh_config import ZenohSettings, to_zenoh_config

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    endpoint = f"tcp/127.0.0.1:{port}"
    session = zenoh.open(to_zenoh_config(ZenohSettings.connecting_to(endpoint)))
    try:
        assert peer_count(session) == 0
    finally:
        session.close()
    # And one that does reach a listening peer counts it.
    import time

    listener = zenoh.open(to_zenoh_config(ZenohSettings.listening_on(endpoint)))
    try:
        session = zenoh.open(to_zenoh_config(ZenohSettings.connecting_to(endpoint)))
        try:
            deadline = time.monotonic() + 10.0
            while peer_count(session) == 0 and time.monotonic() < deadline:
                time.sleep(0.05)
            assert peer_count(session) == 1
        finally:
            session.close()
    finally:
        listener.close()
    assert run_status_view("uav1", endpoint, once=True) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"uav-survey: status: no answer from uav/uav1/status; no Zenoh peer or router reached at {endpoint}"]


def test_a_command_with_nobody_there_says_no_peer_was_reached(capsys):
    import json
    import socket

    from daemon.cli import main

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    assert main(["status", "--vehicle", "uav1", "--zenoh", f"tcp/127.0.0.1:{port}", "--command", "pause"]) == 1
    reply = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert reply == {"ok": False, "error": f"no reply: no Zenoh peer or router reached at tcp/127.0.0.1:{port}"}


import hypothesis.strategies as st  # noqa: E402
from hypothesis import given, settings  # noqa: E402

_json = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats(allow_nan=False, allow_infinity=False)
    | st.text(alphabet=st.sampled_from("ab[]/ =\\\n"), max_size=12),
    lambda kids: st.lists(kids, max_size=3) | st.dictionaries(st.text(max_size=6), kids, max_size=3),
    max_leaves=12)
_STATUS_KEYS = ("vehicle_id", "state", "mode", "position", "mission", "coverage_fraction", "wind", "link",
                "tick_errors", "events_dropped", "last_decision", "tracks", "mission_verified")


@settings(max_examples=300, deadline=None)
@given(status=st.dictionaries(st.sampled_from(_STATUS_KEYS), _json, max_size=len(_STATUS_KEYS)),
       nested=st.dictionaries(st.sampled_from(("position", "mission", "link", "last_decision", "wind")),
                              st.dictionaries(st.sampled_from(("lat", "lon", "alt_m", "current", "total", "action",
                                                               "reason", "autopilot", "from_deg", "age_s")),
                                              _json, max_size=4), max_size=5),
       tracks=_json, events=st.lists(_json, max_size=4), age=st.none() | st.floats(0.0, 1e6))
def test_the_status_view_renders_whatever_a_message_holds(status, nested, tracks, events, age):
    """The view's messages come off the network (another publisher on the key, another version):
    a field of any JSON type, rich markup in text, renders -- never a traceback."""
    from rich.console import Console

    from daemon.status import _render

    con = Console(record=True, width=120)
    con.print(_render(status | nested, events, tracks, vehicle_id="uav[/]1", status_age_s=age, peers=0,
                      endpoint="tcp/127.0.0.1:1", dropped=2))
    con.print(_render(None, events, tracks, vehicle_id="uav[/]1", peers=None))
    assert "uav-survey status" in con.export_text()


def test_garbage_on_the_vehicles_keys_is_dropped_and_counted_by_a_real_view(capsys):
    """A foreign peer on loopback publishes non-objects on uav/<id>/status and answers the status
    and command queries with garbage: the live view runs its time and exits 0, ``--once`` says
    there is no status in one line, a command reports a malformed reply."""
    import socket
    import threading
    import time

    import zenoh

    from daemon.status import run_status_view, send_command
    from sensors.zenoh_config import ZenohSettings, to_zenoh_config

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    endpoint = f"tcp/127.0.0.1:{port}"
    foreign = zenoh.open(to_zenoh_config(ZenohSettings.listening_on(endpoint)))
    stop = threading.Event()
    try:
        answer = lambda q: q.reply(q.key_expr, b"[1, 2")  # noqa: E731 - not JSON
        qs = [foreign.declare_queryable("uav/g1/status", answer), foreign.declare_queryable("uav/g1/command", answer)]

        def spam():
            while not stop.is_set():
                for payload in (b"[]", b"nope", b"3", b'"x"'):
                    foreign.put("uav/g1/status", payload)
                    foreign.put("uav/g1/events", payload)
                stop.wait(0.05)

        th = threading.Thread(target=spam, daemon=True)
        th.start()
        assert run_status_view("g1", endpoint, duration_s=1.5) == 0
        assert run_status_view("g1", endpoint, once=True) == 1
        assert capsys.readouterr().err.strip().splitlines()[-1] == "uav-survey: status: no answer from uav/g1/status"
        client = zenoh.open(to_zenoh_config(ZenohSettings.connecting_to(endpoint)))
        try:
            deadline = time.monotonic() + 5.0
            reply = send_command(client, "g1", "pause", timeout_s=2.0)
            while reply["error"] == "no reply" and time.monotonic() < deadline:
                reply = send_command(client, "g1", "pause", timeout_s=2.0)
            assert reply == {"ok": False, "error": 'a malformed reply (not {"ok", "error"})'}
        finally:
            client.close()
        for q in qs:
            q.undeclare()
    finally:
        stop.set()
        foreign.close()
