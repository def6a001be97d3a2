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
