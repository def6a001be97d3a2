"""The daemon tells the operator when its predictions run in still air (no wind estimate); the status view's other flags."""

import types

import pytest

import daemon.service as service


def _daemon(monkeypatch):
    events = []
    snap = types.SimpleNamespace(wind_mono_s=None)
    d = types.SimpleNamespace(vehicle=types.SimpleNamespace(snapshot=snap), _linked_since_mono=None, _wind_warned=False,
                              event=lambda kind, message, **f: events.append((kind, message)))
    clock = {"t": 100.0}
    monkeypatch.setattr(service.time, "monotonic", lambda: clock["t"])
    return d, snap, clock, events


def test_no_wind_estimate_is_warned_once_then_its_arrival_is_told(monkeypatch):
    d, snap, clock, events = _daemon(monkeypatch)
    service.Daemon._check_wind(d)  # link up at 100 s
    clock["t"] = 100.0 + service.WIND_WAIT_S - 0.1
    service.Daemon._check_wind(d)
    assert events == []
    clock["t"] = 100.0 + service.WIND_WAIT_S
    service.Daemon._check_wind(d)
    service.Daemon._check_wind(d)
    assert len(events) == 1 and events[0][0] == "warning" and "still air" in events[0][1]
    snap.wind_mono_s = clock["t"]
    service.Daemon._check_wind(d)
    service.Daemon._check_wind(d)
    assert [k for k, _ in events] == ["warning", "info"]


def test_a_wind_estimate_in_time_raises_nothing(monkeypatch):
    d, snap, clock, events = _daemon(monkeypatch)
    service.Daemon._check_wind(d)
    snap.wind_mono_s = 101.0
    clock["t"] = 200.0
    service.Daemon._check_wind(d)
    assert events == []


def test_the_status_reports_the_wind_as_where_it_blows_from():
    import math

    from autonomy.scenario import Wind

    e, n, _ = Wind(4.0, 120.0).velocity_enu_mps  # blowing from the south-east
    snap = types.SimpleNamespace(wind_ned_mps=(n, e, 0.0), wind_mono_s=service.time.monotonic())
    w = service.wind_status(snap)
    assert w["from_deg"] == 120.0 and w["speed_mps"] == 4.0 and 0.0 <= w["age_s"] < 1.0
    assert service.wind_status(types.SimpleNamespace(wind_ned_mps=(0.0, 0.0, 0.0), wind_mono_s=None)) is None
    assert service.wind_status(None) is None
    assert math.isfinite(w["age_s"])


def test_the_status_view_shows_the_wind_or_its_absence():
    from rich.console import Console

    from daemon.status import _render

    base = {"vehicle_id": "uav1", "state": "flying", "position": {}, "mission": {}, "link": {}, "coverage_fraction": 0.5}
    for wind, want in (({"from_deg": 120.0, "speed_mps": 4.0, "age_s": 1.0}, "from 120 deg at 4.0 m/s"),
                       (None, "predicting in still air")):
        con = Console(record=True, width=160)
        con.print(_render(base | {"wind": wind}, [], None))
        assert want in con.export_text()


def test_the_status_view_flags_an_unverified_mission():
    from rich.console import Console

    from daemon.status import _render

    base = {"vehicle_id": "uav1", "state": "flying", "position": {}, "mission": {"current": 5, "total": 30},
            "link": {}, "coverage_fraction": 0.5}
    for verified, flagged in ((False, True), (True, False), (None, False)):
        con = Console(record=True, width=160)
        con.print(_render(base | ({} if verified is None else {"mission_verified": verified}), [], None))
        assert ("UNVERIFIED" in con.export_text()) is flagged


@pytest.mark.parametrize("field, value, shown", [("tick_errors", 4, "4 failed steps"), ("events_dropped", 7, "7 dropped")])
def test_the_status_view_flags_failed_autonomy_steps_and_dropped_events(field, value, shown):
    from rich.console import Console

    from daemon.status import _render

    base = {"vehicle_id": "uav1", "state": "flying", "position": {}, "mission": {}, "link": {}, "coverage_fraction": 0.5}
    for n, flagged in ((0, False), (value, True), (None, False)):
        con = Console(record=True, width=160)
        con.print(_render(base | ({} if n is None else {field: n}), [], None))
        assert (shown in con.export_text()) is flagged

