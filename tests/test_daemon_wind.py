"""The daemon tells the operator when its predictions run in still air (no wind estimate)."""

import types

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
