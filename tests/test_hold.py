"""The hold at the end of the tour: where it is, that ArduPlane's loiter flown there stays clear,
that its mission items are what ArduPilot expects, and that the autonomy still protects an
aircraft that circles it."""

import math

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from autonomy.core import FIRST_WAYPOINT_SEQ, Autonomy, SetMission, VehicleState
from autonomy.errors import PlanningError
from autonomy.flight import MAV_CMD_NAV_LOITER_UNLIM, FlightMode, PlaneModel
from autonomy.hold import FENCE_MARGIN_M, Hold, hold_is_clear, plan_hold
from autonomy.mission import MAV_CMD_NAV_RETURN_TO_LAUNCH, mission_items, waypoints_geodetic
from autonomy.planner import plan_global
from autonomy.scenario import builtin_scenario_path, load_scenario
from autonomy.world import World
from sitl.simulate import events_end_s, nav_items
from sitl.plane import AutoNavigator


@pytest.fixture(scope="module", params=["dtu-paper", "wide-834x577"])
def parts(request):
    s = load_scenario(builtin_scenario_path(request.param))
    return s, plan_global(s)


def _circle(hold: Hold, n: int = 72) -> np.ndarray:
    a = np.linspace(0.0, 2.0 * math.pi, n, endpoint=False)
    c = hold.center_enu_m
    return np.column_stack([c[0] + hold.radius_m * np.cos(a), c[1] + hold.radius_m * np.sin(a), np.full(n, c[2])])


def test_the_hold_circle_is_inside_the_fence_and_clear_of_the_buildings(parts):
    s, plan = parts
    a = Autonomy(s, plan)
    hold = a.hold
    assert hold is not None and a.mission[-1].role == "hold"
    assert hold_is_clear(s, a.map_world, hold)
    ring = _circle(hold)
    assert np.all(s.fence.contains(ring))
    assert float(s.fence.distance_to_edge_m(ring[:, :2]).min()) >= FENCE_MARGIN_M - 1e-6
    assert float(a.map_world.clearance_m(ring).min()) >= s.planner.safety_clearance_m
    # Near the return point: the tangent circle touches it, a fallback is never far.
    ret = plan.mission_waypoints_m[-1]
    assert np.linalg.norm(hold.center_enu_m[:2] - ret[:2]) <= hold.radius_m + 1e-6 or hold_is_clear(s, a.map_world, hold)


def test_the_loiter_flown_after_the_tour_stays_in_the_fence_and_clear(parts):
    """ArduPlane's guidance (autonomy.flight) flying the mission's last legs into the hold, then
    two minutes of circling in the scenario's wind: inside the fence, clear of every building."""
    s, plan = parts
    a = Autonomy(s, plan)
    wps = a.mission
    start = max(0, len(wps) - 4)
    p0, p1 = wps[start].pos_enu_m, wps[start + 1].pos_enu_m
    model = PlaneModel(s.uav, s.wind)
    state = model.state_in_flight(p0.copy(), math.atan2(p1[1] - p0[1], p1[0] - p0[0]))
    nav = AutoNavigator(s.uav, nav_items(s, wps, a.hold_loiter_param_m), wp_radius_m=s.uav.wp_radius_m,
                        mode=FlightMode.AUTO)
    nav.set_current(FIRST_WAYPOINT_SEQ + start + 1)
    dt = 0.05
    pts = []
    for _ in range(int(200.0 / dt)):
        state = model.step(state, nav.update(state, dt), dt)
        pts.append(state.pos_enu_m.copy())
    pts = np.array(pts)
    assert nav.mode == FlightMode.AUTO and nav.current_index == a.hold_seq == a.last_waypoint_seq + 1  # circling the hold
    assert nav.active_item.command == MAV_CMD_NAV_LOITER_UNLIM
    assert np.all(s.fence.contains(pts))
    assert float(a.map_world.clearance_m(pts).min()) >= s.planner.safety_clearance_m
    late = np.linalg.norm(pts[-int(60 / dt):, :2] - a.hold.center_enu_m[:2], axis=1)
    assert abs(late.mean() - a.hold.radius_m) < 5.0


def test_mission_items_end_with_an_unlimited_loiter_and_no_rtl(parts):
    s, plan = parts
    a = Autonomy(s, plan)
    geo = waypoints_geodetic(s, np.array([w.pos_enu_m for w in a.mission]), [w.role for w in a.mission])
    items = mission_items(s, geo, loiter_radius_m=a.hold_loiter_param_m)
    assert items[-1].command == MAV_CMD_NAV_LOITER_UNLIM
    assert items[-1].param3 == pytest.approx(a.hold_loiter_param_m)
    assert all(it.command != MAV_CMD_NAV_RETURN_TO_LAUNCH for it in items)
    assert len(items) == 2 + len(a.mission)  # home, take-off, one item per waypoint
    # The plan's own export (no hold) still ends with RTL.
    plain = mission_items(s, waypoints_geodetic(s, plan.mission_waypoints_m, plan.mission_roles))
    assert plain[-1].command == MAV_CMD_NAV_RETURN_TO_LAUNCH


class _Sphere:
    def __init__(self, pos, vel, radius):
        self.id, self.kind = "S1", "sphere"
        self.pos_enu_m, self.vel_enu_mps = np.asarray(pos, float), np.asarray(vel, float)
        self.pos_cov = np.eye(3)
        self.radius_m, self.height_m = float(radius), None
        self.confirmed, self.static = True, False


def test_an_aircraft_circling_the_hold_is_still_protected(parts):
    """Every milestone done, the aircraft on its hold circle: an intruder flying at it gets a
    mission change (a local dodge) whose predicted flight misses it by more."""
    s, plan = parts
    a = Autonomy(s, plan)
    a.visited.update(a.milestone_ids)
    h = a.hold
    seq = a.hold_seq
    # On the circle, flying along it (clockwise: the centre to the right).
    ang = 0.3
    pos = h.center_enu_m + h.radius_m * np.array([math.cos(ang), math.sin(ang), 0.0])
    tangent = -h.direction * np.array([-math.sin(ang), math.cos(ang), 0.0])
    vel = 30.0 * tangent
    vs = VehicleState(200.0, pos, vel, 30.0, seq, wind_enu_mps=s.wind.velocity_enu_mps)
    quiet = a.step(200.0, vs, ())
    assert not quiet.commands and "holding" in quiet.decisions[0].reason
    cur = a._predict(vs, a.mission[-1:], None)
    k = int(np.searchsorted(cur.t_s, 6.0))
    meet = cur.pos_m[k]
    v_int = -15.0 * tangent
    start = meet - v_int * cur.t_s[k]
    res = a.step(200.1, vs, [_Sphere(start, v_int, 20.0)])
    cmds = [c for c in res.commands if isinstance(c, SetMission)]
    assert cmds, [d.reason for d in res.decisions]
    assert res.decisions[-1].kind == "local"
    new = cmds[0]
    assert new.waypoints[-1].role == "hold"  # the dodge leads back to the hold
    after = a._predict(vs, new.waypoints[new.current_seq - FIRST_WAYPOINT_SEQ:], None)

    def miss(tr):
        sel = tr.t_s <= a.params.dynamic_horizon_s
        c = start[None, :] + tr.t_s[sel, None] * v_int[None, :]
        return float((np.linalg.norm(tr.pos_m[sel] - c, axis=1) - 20.0).min())

    assert miss(after) > miss(cur) + 1.0


def test_events_end_covers_every_scheduled_event():
    s = load_scenario(builtin_scenario_path("dtu-paper"))
    assert events_end_s(s) == pytest.approx(150.0)  # the head-on encounter; the pop-up is at 60 s


@settings(max_examples=40, deadline=None)
@given(w=st.floats(250.0, 900.0), h=st.floats(250.0, 900.0), ex=st.floats(0.05, 0.95), ey=st.floats(0.05, 0.95),
       heading=st.floats(-math.pi, math.pi))
def test_plan_hold_returns_a_clear_circle_or_says_none_fits(w, h, ex, ey, heading):
    from dataclasses import replace

    s = load_scenario(builtin_scenario_path("dtu-paper"))
    poly = np.array([[0.0, 0.0], [w, 0.0], [w, h], [0.0, h]]) - np.array([ex * w, ey * h])
    fence = replace(s.fence, polygon_enu_m=poly)
    s2 = replace(s, fence=fence)
    world = World(fence, World.known_from(s).obstacles)
    back = 200.0 * np.array([math.cos(heading), math.sin(heading), 0.0])
    approach = np.array([[0.0, 0.0, 180.0]]) - np.array([2.0, 1.0, 0.0])[:, None] * back  # the last leg
    for kw in ({}, {"approach_m": np.vstack([approach, [0.0, 0.0, 180.0]])}):
        try:
            hold = plan_hold(s2, world, np.array([0.0, 0.0, 180.0]), arrival_heading_rad=heading, **kw)
        except PlanningError as exc:
            assert "no hold circle" in str(exc)
            return
        assert hold_is_clear(s2, world, hold)
        assert hold.radius_m >= 1.2 * s.uav.min_turn_radius_m - 1e-9


def test_a_hold_whose_capture_leaves_the_fence_is_moved_or_turned_where_the_capture_is_clear():
    """Random scenario 1027 at threshold 0.60: no circle tangent to the last leg fits, and the
    nearest clear circle, 25 m from the return point and flown clockwise, was captured 27 m out
    of the fence (ArduPlane moves on to the hold a waypoint radius, 107 m, before the return
    point).  With the mission's last leg known the hold is the first candidate whose capture is
    predicted inside the fence and clear; the one chosen without it is not."""
    from autonomy.hold import capture_is_clear
    from autonomy.scenario import with_planner
    from sitl.scenario_gen import random_scenario

    s = with_planner(random_scenario(1027), collision_risk_threshold=0.6)
    a = Autonomy(s, plan_global(s))
    world = World.known_from(s)
    tour = [w for w in a.mission if w.role != "hold"]
    approach = np.array([w.pos_enu_m for w in tour[-3:]])
    d = approach[-1] - approach[-2]
    blind = plan_hold(s, world, approach[-1], arrival_heading_rad=math.atan2(d[1], d[0]))
    assert not capture_is_clear(s, world, blind, approach)
    assert hold_is_clear(s, world, a.hold) and capture_is_clear(s, world, a.hold, approach)
    assert a.hold.direction != blind.direction or not np.allclose(a.hold.center_enu_m, blind.center_enu_m)


def test_the_daemon_uploads_the_hold_as_an_unlimited_loiter_and_reattaches_to_it(parts):
    from daemon.vehicle import raw_items, waypoints_from_items

    s, plan = parts
    a = Autonomy(s, plan)
    pts = np.array([w.pos_enu_m for w in a.mission])
    items = raw_items(s, pts, roles=[w.role for w in a.mission], loiter_radius_m=a.hold_loiter_param_m)
    assert items[-1].command == MAV_CMD_NAV_LOITER_UNLIM and items[-1].param3 == pytest.approx(a.hold_loiter_param_m)
    assert all(it.command != MAV_CMD_NAV_RETURN_TO_LAUNCH for it in items)
    assert len(items) == 2 + len(a.mission)
    back = waypoints_from_items(s, items)
    assert back.shape == pts.shape and np.allclose(back, pts, atol=0.05)
    # Without roles (a plain waypoint list), the old layout: waypoints, then RTL.
    assert raw_items(s, pts)[-1].command == MAV_CMD_NAV_RETURN_TO_LAUNCH


def test_a_milestone_no_longer_in_the_mission_is_accounted_when_the_hold_is_reached(parts):
    """The hold is the last item, so the mission never "ends": reaching it must still count a
    milestone that slipped out of the mission as unsafe, or the tour never completes (two sweep
    runs flew 830 s circling before this)."""
    s, plan = parts
    a = Autonomy(s, plan)
    lost = next(w.milestone for w in a.mission if w.milestone is not None)
    a.mission = tuple(w for w in a.mission if w.milestone != lost)
    a.visited.update(m for m in a.milestone_ids if m != lost)
    h = a.hold
    vs = VehicleState(300.0, h.center_enu_m + np.array([h.radius_m, 0.0, 0.0]), np.array([0.0, -30.0, 0.0]), 30.0,
                      a.hold_seq, wind_enu_mps=s.wind.velocity_enu_mps)
    a.observe(300.0, vs)
    assert lost in a.unsafe and a.all_done and a.returned(vs.mission_seq)


def test_a_prediction_capped_on_the_hold_is_the_uncapped_one_cut_short(parts):
    """loiter_max_s stops a whole-mission prediction that long after the hold became current
    (an amendment's check needs its capture and first circles, not a minute of circling);
    up to there it is the same flight, step for step."""
    from autonomy.predict import predict_track

    s, plan = parts
    a = Autonomy(s, plan)
    wps = np.array([w.pos_enu_m for w in a.mission[-6:]])
    start = wps[0]
    u = (wps[1] - wps[0]) / np.linalg.norm(wps[1] - wps[0])
    args = (s.uav, s.wind.velocity_enu_mps, start, 30.0 * u, 30.0, wps[1:])
    kw = dict(leg_origin_m=start, horizon_s=200.0, loiter_last_radius_m=a.hold_loiter_param_m)
    full = predict_track(*args, **kw)
    cut = predict_track(*args, loiter_max_s=25.0, **kw)
    n = len(cut.t_s)
    assert n < len(full.t_s)
    np.testing.assert_array_equal(cut.pos_m, full.pos_m[:n])
    on_hold = np.nonzero(full.index == len(wps) - 2)[0]
    assert on_hold.size and full.t_s[on_hold[0]] > 5.0
    assert abs(cut.t_s[-1] - (full.t_s[on_hold[0]] + 25.0)) <= 0.5  # the step the hold became current
