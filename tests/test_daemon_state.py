"""The vehicle state the daemon hands Autonomy.step: the position carried forward from its sample."""

import types

import numpy as np
import pytest

import daemon.service as service
from autonomy.scenario import builtin_scenario_path, load_scenario
from daemon.vehicle import VehicleSnapshot


def _daemon(snapshot, clock_scale=1.0):
    s = load_scenario(builtin_scenario_path("dtu-paper"))
    d = types.SimpleNamespace(scenario=s, vehicle=types.SimpleNamespace(snapshot=snapshot), _bank_sample=None,
                              cfg=types.SimpleNamespace(clock_scale=clock_scale))
    d._bank_from_turn_rate = lambda vn, ve: 0.0
    return d, s


@pytest.mark.parametrize("clock_scale", [1.0, 5.0])
def test_the_position_is_carried_forward_along_the_velocity_to_now(monkeypatch, clock_scale):
    """GLOBAL_POSITION_INT arrives at 2-5 Hz: a sample 0.15 s old at 30 m/s is 4.5 m behind the
    aircraft.  The state carries it forward by the sample's age in the aircraft's time (clock_scale
    times the wall age with a sped-up emulator)."""
    s = load_scenario(builtin_scenario_path("dtu-paper"))
    snap = VehicleSnapshot(connected=True, position_valid=True, lat_deg=s.frame.origin_lat_deg, lon_deg=s.frame.origin_lon_deg,
                           rel_alt_m=150.0, vel_ned_mps=(30.0, 0.0, -1.0), airspeed_mps=30.0, position_mono_s=10.0)
    d, _ = _daemon(snap, clock_scale)
    monkeypatch.setattr(service.time, "monotonic", lambda: 10.0 + 0.15 / clock_scale)
    vs = service.Daemon.vehicle_state(d, 0.0)
    here = np.asarray(s.frame.point_to_enu(snap.lat_deg, snap.lon_deg, snap.rel_alt_m), float)
    assert vs.pos_enu_m - here == pytest.approx([0.0, 4.5, 0.15], abs=1e-6)  # east, north, up


def test_a_stale_sample_is_not_carried_beyond_the_limit(monkeypatch):
    s = load_scenario(builtin_scenario_path("dtu-paper"))
    snap = VehicleSnapshot(connected=True, position_valid=True, lat_deg=s.frame.origin_lat_deg, lon_deg=s.frame.origin_lon_deg,
                           rel_alt_m=150.0, vel_ned_mps=(0.0, 20.0, 0.0), airspeed_mps=20.0, position_mono_s=10.0)
    d, _ = _daemon(snap)
    monkeypatch.setattr(service.time, "monotonic", lambda: 30.0)  # 20 s of silence
    vs = service.Daemon.vehicle_state(d, 0.0)
    here = np.asarray(s.frame.point_to_enu(snap.lat_deg, snap.lon_deg, snap.rel_alt_m), float)
    assert vs.pos_enu_m - here == pytest.approx([20.0 * service.DEAD_RECKON_MAX_S, 0.0, 0.0], abs=1e-6)


def test_a_damaged_progress_file_is_ignored_not_fatal(tmp_path, caplog):
    """The re-attach reads the progress file; a damaged one must not fail it (a restarted daemon
    would fail the same way every time while the aircraft flies unprotected)."""
    import json

    s = load_scenario(builtin_scenario_path("dtu-paper"))
    from tests.conftest_emulator import state_daemon

    d = state_daemon(tmp_path, s, "v")
    ok = {"schema": 1, "scenario": s.name, "vehicle_id": "v", "visited": [1, 2], "unsafe": [], "replans": {"local": 2},
          "entered": True, "mission": [[0.0, 1.0, 180.0, "path", None], [5.0, 6.0, 180.0, "milestone", 3]]}
    path = tmp_path / service.PROGRESS_FILE
    path.write_text(json.dumps(ok))
    assert service.Daemon._load_progress(d) == ok
    for bad in ([], {**ok, "visited": "12"}, {**ok, "mission": [["a", 1, 2, "path", None]]},
                {**ok, "mission": [[0.0, 1.0]]}, {**ok, "replans": {"local": "x"}}, {**ok, "unsafe": None}):
        path.write_text(json.dumps(bad))
        assert service.Daemon._load_progress(d) is None, bad
    assert "not a progress record" in caplog.text
