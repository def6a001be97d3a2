"""sitl.plane: point-mass model limits, L1 tracking in wind, ArduPlane-like mission execution."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from autonomy.scenario import GRAVITY_MPS2, Wind, load_scenario
from sitl.plane import (
    MAV_CMD_DO_CHANGE_SPEED,
    MAV_CMD_DO_JUMP,
    MAV_CMD_NAV_LOITER_TIME,
    MAV_CMD_NAV_LOITER_TURNS,
    MAV_CMD_NAV_LOITER_UNLIM,
    MAV_CMD_NAV_RETURN_TO_LAUNCH,
    MAV_CMD_NAV_TAKEOFF,
    MAV_CMD_NAV_WAYPOINT,
    AutoNavigator,
    ControlCommand,
    FlightMode,
    L1Controller,
    NavItem,
    PlaneModel,
    simulate_mission,
)

SCENARIO = Path(__file__).resolve().parents[1] / "scenarios" / "dtu-paper.toml"
DT = 0.02  # 50 Hz


@pytest.fixture(scope="module")
def limits():
    return load_scenario(SCENARIO).uav


def _fly(model, nav, state, duration_s):
    """Run the closed loop; return (states, events)."""
    states, events = [], []
    for s, ev in simulate_mission(model, nav, state, duration_s, DT):
        states.append(s)
        events.extend(ev)
    return states, events


def _envelope_ok(states, limits):
    roll = max(abs(s.roll_rad) for s in states)
    climb = max(s.vel_enu_mps[2] for s in states)
    sink = -min(s.vel_enu_mps[2] for s in states)
    fpa_up = max(s.flight_path_angle_rad for s in states)
    fpa_down = -min(s.flight_path_angle_rad for s in states)
    assert roll <= limits.max_roll_rad + 1e-9
    assert climb <= limits.max_climb_rate_mps + 1e-9
    assert sink <= limits.max_climb_rate_mps + 1e-9
    assert fpa_up <= min(limits.max_climb_angle_rad, math.radians(limits.max_pitch_deg)) + 1e-9
    assert fpa_down <= min(limits.max_climb_angle_rad, math.radians(-limits.min_pitch_deg)) + 1e-9


# ---------------------------------------------------------------------------
# Model
# ---------------------------------------------------------------------------


def test_model_respects_bank_roll_rate_and_climb_limits(limits):
    model = PlaneModel(limits, Wind(5.0, 0.0))
    s = model.state_in_flight((0.0, 0.0, 100.0), 0.0)
    states = [s]
    # Violent commands: full bank both ways, absurd climb then dive.
    for k in range(1500):
        roll = 3.0 if (k // 250) % 2 == 0 else -3.0
        climb = 50.0 if k < 750 else -50.0
        s = model.step(s, ControlCommand(roll, 30.0, climb), DT)
        states.append(s)
    _envelope_ok(states, limits)
    rates = [abs(b.roll_rad - a.roll_rad) / DT for a, b in zip(states, states[1:])]
    assert max(rates) <= model.max_roll_rate_rps + 1e-9
    # The limits are actually reached (the test would be empty otherwise).
    assert max(abs(x.roll_rad) for x in states) > limits.max_roll_rad - 1e-3
    assert max(x.vel_enu_mps[2] for x in states) > limits.max_climb_rate_mps - 0.05


def test_model_coordinated_turn_and_wind_drift(limits):
    wind = Wind(5.0, 0.0)  # from the north: blows toward -y
    model = PlaneModel(limits, wind)
    s = model.state_in_flight((0.0, 0.0, 100.0), 0.0)
    phi = math.radians(30.0)
    for _ in range(200):  # settle the bank
        s = model.step(s, ControlCommand(phi, 30.0, 0.0), DT)
    psi0 = s.heading_rad
    s2 = model.step(s, ControlCommand(phi, 30.0, 0.0), DT)
    yaw_rate = (s2.heading_rad - psi0) / DT
    assert yaw_rate == pytest.approx(-GRAVITY_MPS2 * math.tan(phi) / s.airspeed_mps, rel=1e-3)
    # Ground velocity = air velocity + wind.
    air = np.array([math.cos(s2.heading_rad), math.sin(s2.heading_rad)]) * s2.airspeed_mps * math.cos(s2.flight_path_angle_rad)
    np.testing.assert_allclose(s2.vel_enu_mps[:2], air + wind.velocity_enu_mps[:2], atol=1e-9)


def test_model_ground_roll_lift_off_and_disarmed(limits):
    model = PlaneModel(limits)
    s = model.state_on_ground((0.0, 0.0, 0.0), 0.0, armed=False)
    s = model.step(s, ControlCommand(0.0, 30.0, 0.0, 0.2), 1.0)
    assert s.on_ground and s.pos_enu_m[0] == 0.0 and s.t_s == 1.0
    s = model.state_on_ground((0.0, 0.0, 0.0), 0.0)
    lifted_at = None
    for _ in range(1500):
        s = model.step(s, ControlCommand(0.5, 30.0, 0.0, 0.2), DT)
        if not s.on_ground and lifted_at is None:
            lifted_at = s.airspeed_mps
        if s.on_ground:
            assert s.pos_enu_m[2] == 0.0 and s.roll_rad == 0.0
    assert lifted_at is not None and lifted_at >= model.rotation_speed_mps
    assert s.pos_enu_m[2] > 10.0


# ---------------------------------------------------------------------------
# L1 guidance
# ---------------------------------------------------------------------------


@settings(max_examples=200, deadline=None)
@given(
    offset_m=st.floats(-400.0, 400.0).filter(lambda d: abs(d) > 0.5),
    track_deg=st.floats(-180.0, 180.0),
    speed_mps=st.floats(10.0, 45.0),
)
def test_l1_turns_toward_the_track_and_is_bounded(offset_m, track_deg, speed_mps):
    """Flying parallel to the leg, off to one side: the demand turns toward the line, |a| <= K_L1 V^2 / L1 sin 45 deg."""
    l1 = L1Controller(15.0, 0.75, xtrack_i_gain=0.0)
    psi = math.radians(track_deg)
    d = np.array([math.cos(psi), math.sin(psi), 0.0])
    left = np.array([-d[1], d[0], 0.0])
    prev = np.zeros(3)
    nxt = prev + 5000.0 * d
    pos = prev + 1000.0 * d + offset_m * left
    a = l1.update_waypoint(pos, speed_mps * d, psi, prev, nxt, DT)
    # Left of the track (offset > 0) -> turn right (positive demand), and vice versa.
    assert math.copysign(1.0, a) == math.copysign(1.0, offset_m)
    k = 4.0 * 0.75**2
    assert abs(a) <= k * speed_mps**2 / l1.l1_dist_m * 0.7072 + 1e-9
    assert l1.l1_dist_m == pytest.approx(0.75 * 15.0 * speed_mps / math.pi, rel=1e-6)
    # Eq. 36 (a = 2 V^2 sin(eta) / L1) is the damping = 1/sqrt(2) case.
    l1b = L1Controller(15.0, 1.0 / math.sqrt(2.0), xtrack_i_gain=0.0)
    ab = l1b.update_waypoint(pos, speed_mps * d, psi, prev, nxt, DT)
    eta = math.asin(max(-0.7071, min(0.7071, offset_m / l1b.l1_dist_m)))
    assert ab == pytest.approx(2.0 * speed_mps**2 / l1b.l1_dist_m * math.sin(eta), rel=1e-6, abs=1e-9)


def test_turn_distance_like_arduplane():
    l1 = L1Controller(15.0, 0.75)
    l1.update_waypoint((0.0, 0.0, 0.0), (30.0, 0.0, 0.0), 0.0, (-100.0, 0.0, 0.0), (1000.0, 0.0, 0.0), DT)
    L = l1.l1_dist_m
    assert l1.turn_distance(90.0, 120.0) == pytest.approx(min(90.0, L))
    assert l1.turn_distance(90.0, -45.0) == pytest.approx(min(90.0, L) * 0.5)
    assert l1.turn_distance(500.0, 90.0) == pytest.approx(L)


@pytest.mark.parametrize("wind_from_deg", [0.0, 180.0])
def test_l1_straight_leg_crosstrack_in_5mps_crosswind(limits, wind_from_deg):
    """East-bound leg, wind 5 m/s across it; entered with a 60 deg intercept.

    Bound 1.0 m after 20 s on the leg: L1 steers the *ground* velocity, so a
    steady wind leaves no steady-state cross-track error; what remains is the
    crosstrack integrator (ArduPilot's default 0.02) winding a few tenths of a
    metre during the capture.
    """
    model = PlaneModel(limits, Wind(5.0, wind_from_deg))
    mission = [
        NavItem(MAV_CMD_NAV_WAYPOINT, (0.0, 0.0, 0.0)),
        NavItem(MAV_CMD_NAV_WAYPOINT, (0.0, 0.0, 100.0)),
        NavItem(MAV_CMD_NAV_WAYPOINT, (4000.0, 0.0, 100.0)),
    ]
    nav = AutoNavigator(limits, mission)
    nav.set_mode(FlightMode.AUTO)
    s = model.state_in_flight((-600.0, -200.0, 100.0), math.radians(60.0))
    states, events = _fly(model, nav, s, 110.0)
    t_leg = next(e.t_s for e in events if e.kind == "started" and e.index == 2)
    settled = [x for x in states if x.t_s > t_leg + 20.0]
    xtrack = max(abs(x.pos_enu_m[1]) for x in settled)
    assert len(settled) > 1000
    assert xtrack <= 1.0, xtrack
    _envelope_ok(states, limits)


@pytest.mark.parametrize(
    ("radius_m", "bound_out_m", "bound_in_m"),
    [
        # Feasible circle: 80 m > (Va + W)^2 / (g tan 65 deg) = 58.3 m.  The
        # PD + centripetal loiter law of AP_L1_Control keeps the radial error
        # within a few metres (measured -2.2 / +3.5 m); bound 5 m.
        (80.0, 5.0, 5.0),
        # The planner's 42.8 m (V^2 / (g tan phi_max) at 30 m/s airspeed) is
        # infeasible downwind in 5 m/s (needs 58.3 m at the bank limit): the
        # aircraft is carried out by up to about the radius deficit
        # (58.3 - 42.8 = 15.5 m) plus the lag of the bank loop; bound twice
        # the deficit (measured 23 m outside, never inside).
        (None, 31.0, 0.5),
    ],
)
def test_l1_loiter_radial_error_in_5mps_wind(limits, radius_m, bound_out_m, bound_in_m):
    r = limits.min_turn_radius_m if radius_m is None else radius_m
    model = PlaneModel(limits, Wind(5.0, 0.0))
    mission = [NavItem(MAV_CMD_NAV_WAYPOINT, (0.0, 0.0, 0.0)), NavItem(MAV_CMD_NAV_LOITER_UNLIM, (0.0, 0.0, 100.0), param3=r)]
    nav = AutoNavigator(limits, mission)
    nav.set_mode(FlightMode.AUTO)
    s = model.state_in_flight((0.0, -300.0, 100.0), 0.0)
    states, _ = _fly(model, nav, s, 160.0)
    err = np.array([math.hypot(x.pos_enu_m[0], x.pos_enu_m[1]) - r for x in states if x.t_s > 80.0])
    assert err.max() <= bound_out_m, err.max()
    assert -err.min() <= bound_in_m, err.min()
    assert nav.l1.wp_circle
    _envelope_ok(states, limits)
    # Clockwise (positive radius): the ENU angle around the centre decreases.
    ang = np.unwrap([math.atan2(x.pos_enu_m[1], x.pos_enu_m[0]) for x in states if x.t_s > 80.0])
    assert ang[-1] < ang[0] - 2 * math.pi


# ---------------------------------------------------------------------------
# Navigator
# ---------------------------------------------------------------------------


def _survey_mission():
    return [
        NavItem(MAV_CMD_NAV_WAYPOINT, (0.0, 0.0, 0.0)),  # 0 home
        NavItem(MAV_CMD_NAV_TAKEOFF, (0.0, 0.0, 60.0), param1=10.0),  # 1
        NavItem(MAV_CMD_NAV_WAYPOINT, (600.0, 0.0, 100.0)),  # 2
        NavItem(MAV_CMD_DO_CHANGE_SPEED, None, 0.0, 25.0, -1.0),  # 3
        NavItem(MAV_CMD_NAV_WAYPOINT, (600.0, 600.0, 120.0)),  # 4
        NavItem(MAV_CMD_NAV_WAYPOINT, (0.0, 600.0, 120.0)),  # 5
        NavItem(MAV_CMD_NAV_WAYPOINT, (-300.0, 300.0, 100.0)),  # 6
        NavItem(MAV_CMD_DO_JUMP, None, 2.0, 1.0),  # 7: back to 2, once
        NavItem(MAV_CMD_NAV_LOITER_TIME, (0.0, 0.0, 100.0), param1=30.0, param3=-80.0),  # 8 ccw
    ]


def test_mission_takeoff_waypoints_jump_loiter_then_rtl(limits):
    model = PlaneModel(limits, Wind(5.0, 90.0))
    nav = AutoNavigator(limits, _survey_mission(), rtl_altitude_m=100.0)
    nav.set_mode(FlightMode.AUTO)
    s = model.state_on_ground((0.0, 0.0, 0.0), 0.0)
    states, events = _fly(model, nav, s, 400.0)
    started = [e.index for e in events if e.kind == "started"]
    reached = [e.index for e in events if e.kind == "reached" and e.index not in (3,)]
    assert started == [1, 2, 4, 5, 6, 2, 4, 5, 6, 8]
    assert reached == [1, 2, 4, 5, 6, 2, 4, 5, 6, 8]
    # Every "reached N" comes after "started N" and before the next start.
    seq = [(e.kind, e.index) for e in events if e.kind in ("started", "reached") and e.index != 3]
    for (k1, i1), (k2, i2) in zip(seq[::2], seq[1::2]):
        assert (k1, k2, i1) == ("started", "reached", i2)
    assert any(e.kind == "do_started" and e.index == 3 for e in events)
    assert nav.new_airspeed_mps == 25.0
    # Mission end without RTL -> RTL mode, loitering over home at the RTL altitude.
    assert nav.mode == FlightMode.RTL
    assert ("mode", int(FlightMode.RTL)) in [(e.kind, e.index) for e in events]
    tail = [x for x in states if x.t_s > states[-1].t_s - 60.0]
    assert all(abs(math.hypot(x.pos_enu_m[0], x.pos_enu_m[1]) - nav.loiter_radius_m) < 8.0 for x in tail)
    assert all(abs(x.pos_enu_m[2] - 100.0) < 2.0 for x in tail)
    # Takeoff climbed out on the initial heading (east), wings level, until 60 m.
    t_to = next(e.t_s for e in events if e.kind == "reached" and e.index == 1)
    climb = [x for x in states if x.t_s <= t_to]
    assert max(abs(x.pos_enu_m[1]) for x in climb) < 1.0
    assert climb[-1].pos_enu_m[2] >= 60.0
    _envelope_ok(states, limits)
    # The loiter (item 8) was flown counter-clockwise: ENU angle around its centre increases.
    t8 = next(e.t_s for e in events if e.kind == "started" and e.index == 8)
    t8_end = next(e.t_s for e in events if e.kind == "reached" and e.index == 8)
    lo = [x for x in states if t8 + 15.0 < x.t_s < t8_end]
    ang = np.unwrap([math.atan2(x.pos_enu_m[1], x.pos_enu_m[0]) for x in lo])
    assert ang[-1] > ang[0]
    assert t8_end - t8 > 30.0


def test_waypoint_altitude_slopes_along_the_leg(limits):
    model = PlaneModel(limits)
    mission = [
        NavItem(MAV_CMD_NAV_WAYPOINT, (0.0, 0.0, 0.0)),
        NavItem(MAV_CMD_NAV_WAYPOINT, (0.0, 0.0, 100.0)),
        NavItem(MAV_CMD_NAV_WAYPOINT, (2000.0, 0.0, 160.0)),
    ]
    nav = AutoNavigator(limits, mission)
    nav.set_mode(FlightMode.AUTO)
    s = model.state_in_flight((-300.0, 0.0, 100.0), 0.0)
    seen = []
    for s, _ in simulate_mission(model, nav, s, 60.0, DT):
        if nav.current_index == 2 and 200.0 < s.pos_enu_m[0] < 1800.0:
            seen.append((s.pos_enu_m[0], nav.target_alt_m, s.pos_enu_m[2]))
    assert seen
    for x, target, z in seen:
        # ArduPlane: target = next.alt - offset * (1 - proportion) along the leg from WP1.
        assert target == pytest.approx(160.0 - 60.0 * (1.0 - x / 2000.0), abs=1.5)
        assert abs(z - target) < 5.0


def test_set_mission_keeps_active_target_until_set_current(limits):
    model = PlaneModel(limits)
    old = [
        NavItem(MAV_CMD_NAV_WAYPOINT, (0.0, 0.0, 0.0)),
        NavItem(MAV_CMD_NAV_WAYPOINT, (800.0, 0.0, 100.0)),
        NavItem(MAV_CMD_NAV_WAYPOINT, (800.0, 800.0, 100.0)),
        NavItem(MAV_CMD_NAV_WAYPOINT, (0.0, 800.0, 100.0)),
    ]
    new = [
        NavItem(MAV_CMD_NAV_WAYPOINT, (0.0, 0.0, 0.0)),
        NavItem(MAV_CMD_NAV_WAYPOINT, (-800.0, 0.0, 100.0)),
        NavItem(MAV_CMD_NAV_WAYPOINT, (-800.0, -800.0, 120.0)),
        NavItem(MAV_CMD_NAV_WAYPOINT, (0.0, -800.0, 120.0)),
    ]
    nav = AutoNavigator(limits, old)
    nav.set_mode(FlightMode.AUTO)
    s = model.state_in_flight((0.0, 0.0, 100.0), 0.0)
    for s, _ in simulate_mission(model, nav, s, 5.0, DT):
        pass
    assert nav.current_index == 1
    nav.set_mission(new)
    states, events = _fly(model, nav, s, 15.0)
    # Still flying to the *old* item 1 (800, 0), index unchanged.
    assert nav.current_index == 1
    np.testing.assert_allclose(nav.target_enu_m, (800.0, 0.0, 100.0))
    assert np.all(np.diff([x.pos_enu_m[0] for x in states]) > 0)
    # When the old target completes, the sequence continues in the *new* list.
    states, events = _fly(model, nav, states[-1], 30.0)
    assert [e.index for e in events if e.kind == "started"][0] == 2
    np.testing.assert_allclose(nav.target_enu_m, (-800.0, -800.0, 120.0))
    # set_current restarts the item at that index of the stored (new) mission.
    nav.set_current(1)
    assert nav.current_index == 1
    states, events = _fly(model, nav, states[-1], 1.0)
    assert ("started", 1) in [(e.kind, e.index) for e in events]
    np.testing.assert_allclose(nav.target_enu_m, (-800.0, 0.0, 100.0))


def test_set_current_on_replaced_mission_goes_to_new_item_at_once(limits):
    model = PlaneModel(limits)
    nav = AutoNavigator(limits, [NavItem(16, (0.0, 0.0, 0.0)), NavItem(16, (2000.0, 0.0, 100.0))])
    nav.set_mode(FlightMode.AUTO)
    s = model.state_in_flight((0.0, 0.0, 100.0), 0.0)
    states, _ = _fly(model, nav, s, 2.0)
    nav.set_mission([NavItem(16, (0.0, 0.0, 0.0)), NavItem(16, (0.0, 2000.0, 100.0))])
    np.testing.assert_allclose(nav.target_enu_m, (2000.0, 0.0, 100.0))
    nav.set_current(1)
    states, events = _fly(model, nav, states[-1], 40.0)
    np.testing.assert_allclose(nav.target_enu_m, (0.0, 2000.0, 100.0))
    assert states[-1].pos_enu_m[1] > 500.0
    assert nav.target_bearing_deg == pytest.approx(
        math.degrees(math.atan2(0.0 - states[-1].pos_enu_m[0], 2000.0 - states[-1].pos_enu_m[1])) % 360.0, abs=2.0
    )


def test_rtl_item_and_loiter_turns(limits):
    model = PlaneModel(limits)
    mission = [
        NavItem(MAV_CMD_NAV_WAYPOINT, (0.0, 0.0, 0.0)),
        NavItem(MAV_CMD_NAV_LOITER_TURNS, (600.0, 0.0, 120.0), param1=2.0, param3=100.0),
        NavItem(MAV_CMD_NAV_RETURN_TO_LAUNCH),
        NavItem(MAV_CMD_NAV_WAYPOINT, (5000.0, 5000.0, 100.0)),  # never flown: RTL leaves AUTO
    ]
    nav = AutoNavigator(limits, mission, rtl_altitude_m=80.0)
    nav.set_mode(FlightMode.AUTO)
    s = model.state_in_flight((0.0, 0.0, 100.0), 0.0)
    states, events = _fly(model, nav, s, 300.0)
    t1 = next(e.t_s for e in events if e.kind == "started" and e.index == 1)
    t1r = next(e.t_s for e in events if e.kind == "reached" and e.index == 1)
    # Two full turns of 100 m radius at ~30 m/s take at least 2 * 2 pi 100 / 30 = 42 s.
    assert t1r - t1 > 42.0
    assert [e.index for e in events if e.kind == "started"] == [1, 2]
    assert nav.mode == FlightMode.RTL
    last = states[-1]
    assert math.hypot(last.pos_enu_m[0], last.pos_enu_m[1]) == pytest.approx(nav.loiter_radius_m, abs=8.0)
    assert last.pos_enu_m[2] == pytest.approx(80.0, abs=2.0)


def test_guided_reposition_loiter_and_fbwa_hold(limits):
    model = PlaneModel(limits)
    nav = AutoNavigator(limits, [NavItem(16, (0.0, 0.0, 0.0))], loiter_radius_m=-70.0)
    s = model.state_in_flight((0.0, 0.0, 100.0), 0.0)
    nav.reposition((500.0, 500.0, 130.0))
    states, events = _fly(model, nav, s, 150.0)
    assert nav.mode == FlightMode.GUIDED
    assert ("reached", 0) in [(e.kind, e.index) for e in events]
    tail = [x for x in states if x.t_s > 110.0]
    assert all(abs(math.hypot(x.pos_enu_m[0] - 500.0, x.pos_enu_m[1] - 500.0) - 70.0) < 5.0 for x in tail)
    assert tail[-1].pos_enu_m[2] == pytest.approx(130.0, abs=2.0)
    # FBWA: wings level, altitude of mode entry held.
    nav.set_mode(FlightMode.FBWA)
    states, _ = _fly(model, nav, states[-1], 30.0)
    z0 = states[0].pos_enu_m[2]
    assert abs(states[-1].roll_rad) < math.radians(1.0)
    assert all(abs(x.pos_enu_m[2] - z0) < 3.0 for x in states)
    # LOITER: circles where it was when the mode was entered.
    nav.set_mode(FlightMode.LOITER)
    here = states[-1].pos_enu_m.copy()
    states, _ = _fly(model, nav, states[-1], 120.0)
    tail = [x for x in states if x.t_s > states[-1].t_s - 30.0]
    assert all(abs(math.hypot(*(x.pos_enu_m[:2] - here[:2])) - 70.0) < 8.0 for x in tail)


def test_mode_change_out_of_auto_and_resume(limits):
    model = PlaneModel(limits)
    mission = [NavItem(16, (0.0, 0.0, 0.0)), NavItem(16, (1500.0, 0.0, 100.0)), NavItem(MAV_CMD_NAV_LOITER_UNLIM, (1500.0, 800.0, 100.0))]
    nav = AutoNavigator(limits, mission)
    nav.set_mode(FlightMode.AUTO)
    s = model.state_in_flight((0.0, 0.0, 100.0), 0.0)
    states, _ = _fly(model, nav, s, 5.0)
    nav.set_mode(FlightMode.LOITER)
    states, _ = _fly(model, nav, states[-1], 20.0)
    assert nav.current_index == 1
    nav.set_mode(FlightMode.AUTO)
    states, events = _fly(model, nav, states[-1], 80.0)
    # Resuming restarts the interrupted item 1, then goes on to 2.
    assert [e.index for e in events if e.kind == "started"] == [1, 2]
    with pytest.raises(ValueError):
        nav.set_current(7)


def test_empty_mission_goes_home(limits):
    model = PlaneModel(limits)
    nav = AutoNavigator(limits, [NavItem(16, (0.0, 0.0, 0.0))], rtl_altitude_m=120.0)
    nav.set_mode(FlightMode.AUTO)
    states, events = _fly(model, nav, model.state_in_flight((800.0, 0.0, 100.0), 0.0), 5.0)
    assert nav.mode == FlightMode.RTL
    np.testing.assert_allclose(nav.target_enu_m, (0.0, 0.0, 120.0))
    out = nav.nav_output
    assert out.wp_dist_m == pytest.approx(nav.wp_dist_m)
    assert 0.0 <= out.target_bearing_deg < 360.0
