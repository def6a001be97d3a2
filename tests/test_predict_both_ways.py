"""A target straight behind: which way ArduPlane's L1 turns is a coin toss, so mission changes
are judged on both (autonomy.predict's both_ways, L1Controller.behind_turn_sign)."""

import math

import numpy as np
import pytest

from autonomy.core import FIRST_WAYPOINT_SEQ, Autonomy, MissionWaypoint, VehicleState
from autonomy.flight import AutoNavigator, FlightMode, PlaneModel, _waypoint_items
from autonomy.planner import plan_global
from autonomy.predict import predict_track
from autonomy.world import ObstacleSet, World
from autonomy.scenario import Wind, builtin_scenario_path, load_scenario

UAV = load_scenario(builtin_scenario_path("dtu-paper")).uav


def _north(behind_m: float, east_m: float = 0.0, **kw):
    """Flying north at cruise from the origin to a waypoint behind (and ``east_m`` to the side)."""
    v = UAV.cruise_speed_mps
    return predict_track(UAV, np.zeros(3), (0.0, 0.0, 100.0), (0.0, v, 0.0), v,
                         [(east_m, -behind_m, 100.0)], horizon_s=25.0, dt_s=0.1, **kw)


def _side(tr) -> float:
    """Mean east offset [m] over the first 8 s: > 0 the turn went right, < 0 left."""
    return float(tr.pos_m[tr.t_s <= 8.0, 0].mean())


def test_a_target_straight_behind_is_predicted_turning_either_way():
    tr = _north(400.0, both_ways=True)
    assert tr.other_way is not None and len(tr.both_ways()) == 2
    a, b = _side(tr), _side(tr.other_way)
    assert abs(a) > 30.0 and abs(b) > 30.0 and a * b < 0.0  # one right, one left
    # No wind, target on the axis: the two flights mirror each other across it.
    n = min(len(tr.t_s), len(tr.other_way.t_s))
    np.testing.assert_allclose(tr.pos_m[:n, 0], -tr.other_way.pos_m[:n, 0], atol=1.0)
    np.testing.assert_allclose(tr.pos_m[:n, 1], tr.other_way.pos_m[:n, 1], atol=1.0)
    # The nominal flight is what predict_track returns without both_ways.
    plain = _north(400.0)
    assert plain.other_way is None
    np.testing.assert_array_equal(plain.pos_m, tr.pos_m)


@pytest.mark.parametrize("east_m", [-200.0, 150.0, 400.0])
def test_a_target_off_the_tail_has_one_prediction(east_m):
    """Outside ArduPilot's +-18 deg indecision cone the law's side is not in doubt."""
    tr = _north(300.0, east_m, both_ways=True)
    assert tr.other_way is None
    assert _side(tr) * east_m > 0.0  # turned toward the side the target is on


@pytest.mark.parametrize("sign", [1, -1])
def test_a_forced_side_is_the_same_fused_and_step_by_step(sign):
    """fly_auto_waypoints (the fused loop predict_track flies) and navigator.update + model.step
    apply behind_turn_sign identically, to the last bit."""
    v = UAV.cruise_speed_mps
    items = _waypoint_items(np.array([(0.0, 0.0, 0.0), (0.0, -300.0, 100.0), (0.0, 300.0, 100.0), (40.0, -300.0, 100.0)]))
    wind = Wind(4.0, 80.0)
    tracks = []
    for fused in (False, True):
        model = PlaneModel(UAV, wind, max_substep_s=0.1)
        nav = AutoNavigator(UAV, items, wp_radius_m=UAV.wp_radius_m, mode=FlightMode.AUTO)
        nav.l1.behind_turn_sign = sign
        nav.resume_leg(2, (0.0, -300.0, 100.0))
        state = model.state_in_flight((0.0, 0.0, 100.0), math.pi / 2, airspeed_mps=v)
        out = []
        k = 0
        while k < 400:
            if fused:
                from autonomy.flight import fly_auto_waypoints

                track, seq = [], []
                state, m = fly_auto_waypoints(model, nav, state, 0.1, 400 - k, track, seq)
                out += track
                k += m
                if m:
                    continue
            state = model.step(state, nav.update(state, 0.1), 0.1)
            out.append(tuple(state.pos_enu_m.tolist()))
            k += 1
        tracks.append((np.array(out), nav.l1.behind_turn_seen))
    (plain, seen_plain), (fused_track, seen_fused) = tracks
    np.testing.assert_array_equal(plain, fused_track)
    assert seen_plain == seen_fused == sign  # the forced side is the side taken
    # Forced once, then the law: both flights reach the far waypoint behind (the last item).
    assert np.hypot(plain[:, 0] - 40.0, plain[:, 1] + 300.0).min() < UAV.wp_radius_m + 1.0


def test_a_mission_change_is_judged_on_the_turn_the_prediction_did_not_take():
    """Beside the fence, a new target straight behind: the prediction turns away from the fence,
    the other way leaves it; only the both-ways check sees the breach (no buildings here)."""
    s = load_scenario(builtin_scenario_path("dtu-paper"))
    a = Autonomy(s, plan_global(s))
    empty = World(s.fence, ObstacleSet())
    poly = s.fence.polygon_enu_m
    edges = [(poly[k], poly[(k + 1) % len(poly)]) for k in range(len(poly))]
    p, q = max(edges, key=lambda e: float(np.linalg.norm(e[1] - e[0])))
    along = (q - p) / np.linalg.norm(q - p)
    inward = np.array([-along[1], along[0]])  # counter-clockwise polygon: the inside is on the left
    v = s.uav.cruise_speed_mps
    for direction in (along, -along):
        start = np.r_[0.5 * (p + q) + 60.0 * inward, 150.0]
        # 250 m behind, 12 m to the inside (3 deg off the tail): the law turns inside, toward it.
        target = np.r_[start[:2] - 250.0 * direction + 12.0 * inward, 150.0]
        mission = (MissionWaypoint(target, "path"), MissionWaypoint(np.r_[target[:2] + 80.0 * inward, 150.0], "path"))
        a.mission = mission  # set again: the leg starts from the aircraft (Autonomy._set_current_origin)
        vs = VehicleState(0.0, start, np.r_[v * direction, 0.0], v, FIRST_WAYPOINT_SEQ)
        _, beyond_one = a._flight_conflicts(vs, 0, mission, empty, ())
        _, beyond_both = a._flight_conflicts(vs, 0, mission, empty, (), both_ways=True)
        assert beyond_one == 0.0 and a._flies_clear(vs, 0, mission, empty, ()) is None
        assert beyond_both > 10.0, beyond_both
        assert "leaves the fence" in a._flies_clear(vs, 0, mission, empty, (), both_ways=True)


def test_the_fence_watch_amends_when_only_the_other_way_leaves_the_fence():
    """The current mission's next waypoint straight behind, the fence on the side the prediction
    does not turn to: the fence watch amends the tour (judging the amendment both ways too)."""
    s = load_scenario(builtin_scenario_path("dtu-paper"))
    a = Autonomy(s, plan_global(s))
    poly = s.fence.polygon_enu_m
    k = max(range(len(poly)), key=lambda j: float(np.linalg.norm(poly[(j + 1) % len(poly)] - poly[j])))
    p, q = poly[k], poly[(k + 1) % len(poly)]
    along = (q - p) / np.linalg.norm(q - p)
    inward = np.array([-along[1], along[0]])
    start = np.r_[0.5 * (p + q) + 60.0 * inward, 180.0]
    target = np.r_[start[:2] + 250.0 * along + 12.0 * inward, 180.0]  # flying -along: it is behind
    i = int(a.entry_seq - FIRST_WAYPOINT_SEQ) + 2
    # The leg to the target starts where the aircraft is (the waypoint before it, just reached).
    a.mission = a.mission[:i] + (MissionWaypoint(start, "path"), MissionWaypoint(target, "path")) + a.mission[i:]
    i += 1
    a._track_cache = None
    v = s.uav.cruise_speed_mps
    vs = VehicleState(90.0, start, np.r_[-v * along, 0.0], v, FIRST_WAYPOINT_SEQ + i, wind_enu_mps=np.zeros(3))
    tr = a._predict(vs, a.mission[i:], None, both_ways=True)
    assert tr.other_way is not None
    res = a.step(90.0, vs, [])
    (d,) = res.decisions
    assert d.action == "global_replan", d
    assert d.reason.startswith("predicted flight turning the other way at a target behind leaves the fence by "), d.reason
