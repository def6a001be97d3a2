"""Autonomy.step invariants that the closed-loop tests would only show indirectly."""

import json
import math

import numpy as np
import pytest

from autonomy.core import FIRST_WAYPOINT_SEQ, Autonomy, SetMission, VehicleState
from autonomy.planner import plan_global
from autonomy.scenario import builtin_scenario_path, load_scenario


@pytest.fixture(scope="module")
def autonomy_parts():
    s = load_scenario(builtin_scenario_path("dtu-paper"))
    return s, plan_global(s)


def test_no_mission_change_while_taking_off(autonomy_parts):
    """During NAV_TAKEOFF a mission change would set a later item current and skip the take-off:
    none on a clear climb-out (the runway's), with nothing met in the climb."""
    from sitl.truth import runway_heading_rad

    s, plan = autonomy_parts
    a = Autonomy(s, plan)
    h = runway_heading_rad(s)
    v = np.array([28.0 * np.cos(h), 28.0 * np.sin(h), 5.0])
    for t in np.arange(0.0, 20.0, 0.1):
        climbing = VehicleState(float(t), np.array([28.0 * t * np.cos(h), 28.0 * t * np.sin(h), min(5.0 * t, 150.0)]),
                                v, 28.0, 1)
        res = a.step(float(t), climbing)
        assert res.commands == () and res.decisions == ()


def test_a_climb_out_into_a_known_building_is_broken_off_above_30_m(autonomy_parts):
    """North from home on dtu-paper the climb meets building 0 (the take-off check refuses that
    heading before arming; were it flown, the take-off watch breaks it off at 30 m)."""
    s, plan = autonomy_parts
    a = Autonomy(s, plan)
    cmds = []
    for t in np.arange(0.0, 20.0, 0.1):
        climbing = VehicleState(float(t), np.array([0.0, 28.0 * t, min(5.0 * t, 150.0)]), np.array([0.0, 28.0, 5.0]), 28.0, 1)
        res = a.step(float(t), climbing)
        cmds += [(float(t), c) for c in res.commands]
    assert len(cmds) >= 1 and cmds[0][0] == pytest.approx(6.0, abs=0.05)  # 30 m reached at 6 s
    assert cmds[0][1].current_seq == FIRST_WAYPOINT_SEQ and "take-off broken off at 30 m" in cmds[0][1].reason


def test_initial_mission_and_rejection_keep_the_last_good_mission(autonomy_parts):
    s, plan = autonomy_parts
    a = Autonomy(s, plan)
    first = a.initial_mission()
    assert isinstance(first, SetMission) and first.current_seq == FIRST_WAYPOINT_SEQ
    # The plan's mission, then the hold circle the aircraft waits on when the tour is done.
    assert len(first.waypoints) == len(plan.mission_waypoints_m) + 1
    assert [w.role for w in first.waypoints[:-1]] == list(plan.mission_roles)
    assert first.waypoints[-1].role == "hold" and a.hold is not None
    before = a.mission
    vs = VehicleState(70.0, plan.mission_waypoints_m[1].copy(), np.array([30.0, 0.0, 0.0]), 30.0, FIRST_WAYPOINT_SEQ + 2)
    res = a.replan(70.0, vs, "operator replan")
    if res.commands:
        assert a.mission is not before
        a.mission_rejected()
    assert a.mission is before


class _Track:
    """A confirmed aircraft track (the attributes Autonomy reads of sensors.tracker.Track)."""

    def __init__(self, ident, pos, vel, radius):
        self.id, self.kind = ident, "sphere"
        self.pos_enu_m, self.vel_enu_mps = np.asarray(pos, float), np.asarray(vel, float)
        self.pos_cov = np.eye(3) * 1.0
        self.radius_m, self.height_m = float(radius), None
        self.confirmed, self.static = True, False


def _min_distance_to(track_pos, t_s, sphere_pos, sphere_vel, radius):
    centres = sphere_pos[None, :] + t_s[:, None] * sphere_vel[None, :]
    return float((np.linalg.norm(track_pos - centres, axis=1) - radius).min())


@pytest.mark.parametrize("arbiter", ["rules", "mdp"])
@pytest.mark.parametrize("seed", range(8))
def test_an_aircraft_on_collision_course_always_gets_a_mission_that_misses_it_by_more(autonomy_parts, seed, arbiter):
    """Seeded head-on and crossing encounters 50-85% of the aircraft horizon ahead on a survey leg
    (6-10 s with the rules' defaults): the autonomy must answer with a mission change whose
    predicted flight passes the intruder further away than the current mission does, within
    the horizon it judges aircraft over (the escape fan backs the paper's dodge up), never with
    nothing or only a speed change -- with either arbiter."""
    from dataclasses import replace

    s, plan = autonomy_parts
    rng = np.random.default_rng(seed)
    a = Autonomy(replace(s, arbiter=arbiter), plan)
    horizon = a.params.dynamic_horizon_s
    i = int(a.entry_seq - FIRST_WAYPOINT_SEQ) + 2
    p0, p1 = a.mission[i - 1].pos_enu_m, a.mission[i].pos_enu_m
    u = (p1 - p0) / np.linalg.norm(p1 - p0)
    vel = u * 30.0
    vs = VehicleState(80.0, p0.copy(), vel, 30.0, FIRST_WAYPOINT_SEQ + i, wind_enu_mps=s.wind.velocity_enu_mps)
    cur = a._predict(vs, a.mission[i:], p0)
    t_hit = float(rng.uniform(0.5, 0.85)) * horizon
    k = int(np.searchsorted(cur.t_s, t_hit))
    meet = cur.pos_m[min(k, len(cur.pos_m) - 1)]
    ang = float(rng.uniform(-0.6, 0.6)) + math.pi  # roughly head-on, from ahead
    c, sn = math.cos(ang), math.sin(ang)
    v_int = -15.0 * np.array([u[0] * c - u[1] * sn, u[0] * sn + u[1] * c, 0.0])
    start = meet - v_int * t_hit
    radius = float(rng.uniform(10.0, 25.0))
    seen = cur.t_s <= horizon
    before = _min_distance_to(cur.pos_m[seen], cur.t_s[seen], start, v_int, radius)
    assert before < s.planner.safety_clearance_m  # the encounter really is a conflict
    res = a.step(80.0, vs, [_Track("T1", start, v_int, radius)])
    missions = [c for c in res.commands if isinstance(c, SetMission)]
    assert missions, f"no mission change: {[d.reason for d in res.decisions]}"
    # The decision record carries the state it was made on (for the report and the events).
    sit = res.decisions[0].detail["situation"]
    assert sit["conflict"] is True and sit["obstacle_kind"] == "dynamic" and sit["miss_distance_m"] < 3.0
    json.dumps(res.decisions[0].detail)  # JSON-able as published
    new = missions[0]
    after_track = a._predict(vs, new.waypoints[new.current_seq - FIRST_WAYPOINT_SEQ:], None)
    seen = after_track.t_s <= horizon
    after = _min_distance_to(after_track.pos_m[seen], after_track.t_s[seen], start, v_int, radius)
    assert after >= min(before + 5.0, s.planner.safety_clearance_m), (before, after, res.decisions[0].reason)


@pytest.mark.parametrize("seed", range(10))
def test_the_predicted_flight_of_a_mission_change_is_what_the_autopilot_flies(autonomy_parts, seed):
    """A dodge point spliced in mid-leg (the aircraft perhaps still turning), set current: the
    autonomy's prediction of that mission (ArduPlane's set_next_WP keeps cross-tracking from the
    old target; the prediction starts in the bank the aircraft is in) against the navigator the
    simulator and the emulator fly, at their 50 Hz.  Measured over 6 s on 40 seeds: worst error
    p50 3.7 m, p90 7.6 m, max 8.5 m; starting the leg from the aircraft, wings level (as before):
    p50 24.6 m, p90 66.7 m, max 84 m."""
    from autonomy.core import MissionWaypoint
    from sitl.plane import AutoNavigator, FlightMode, PlaneModel
    from sitl.simulate import nav_items

    s, plan = autonomy_parts
    rng = np.random.default_rng(seed)
    a = Autonomy(s, plan)
    i = int(a.entry_seq - FIRST_WAYPOINT_SEQ) + 1 + int(rng.integers(0, 8))
    p0, p1 = a.mission[i - 1].pos_enu_m, a.mission[i].pos_enu_m
    model = PlaneModel(s.uav, s.wind)
    state = model.state_in_flight(p0.copy(), math.atan2(p1[1] - p0[1], p1[0] - p0[0]))
    nav = AutoNavigator(s.uav, nav_items(s, a.mission, a.hold_loiter_param_m), wp_radius_m=s.uav.wp_radius_m,
                        mode=FlightMode.AUTO)
    nav.resume_leg(FIRST_WAYPOINT_SEQ + i, p0)
    dt = 0.02
    for _ in range(int(float(rng.uniform(1.0, 4.0)) / dt)):
        state = model.step(state, nav.update(state, dt), dt)
    k = nav.current_index - FIRST_WAYPOINT_SEQ
    course = state.course_rad + float(rng.choice([-1, 1])) * math.radians(float(rng.uniform(20.0, 120.0)))
    dodge = state.pos_enu_m + 180.0 * np.array([math.cos(course), math.sin(course), 0.0])
    dodge[2] += float(rng.uniform(-20.0, 20.0))
    new = a.mission[:k] + (MissionWaypoint(dodge, "dodge"),) + a.mission[k:]
    vs = VehicleState(10.0, state.pos_enu_m.copy(), state.vel_enu_mps.copy(), state.airspeed_mps,
                      nav.current_index, wind_enu_mps=s.wind.velocity_enu_mps, roll_rad=state.roll_rad)
    pred = a._predict(vs, new[k:], a._set_current_origin(vs, k, new), horizon_s=6.0)
    nav.set_mission(nav_items(s, new, a.hold_loiter_param_m))
    nav.set_current(FIRST_WAYPOINT_SEQ + k)
    flown = {}
    for n in range(1, int(6.0 / dt) + 1):
        state = model.step(state, nav.update(state, dt), dt)
        if n % 50 == 0:
            flown[round(n * dt, 6)] = state.pos_enu_m.copy()
    for t, p in flown.items():
        q = pred.pos_m[int(np.argmin(np.abs(pred.t_s - t)))]
        assert float(np.linalg.norm(q - p)) < 10.0, (t, q, p)


class _BuildingTrack:
    """A confirmed building track (the attributes Autonomy reads of sensors.tracker.Track)."""

    def __init__(self, ident, xy, radius):
        self.id, self.kind = ident, "cylinder"
        self.pos_enu_m, self.vel_enu_mps = np.array([xy[0], xy[1], 0.0]), np.zeros(3)
        self.pos_cov = np.diag([1.0, 1.0, 0.0])
        self.radius_m, self.height_m = float(radius), 400.0
        self.confirmed, self.static = True, True


def _legs_with_a_routing_start(a, first: int):
    """(q, i): mission[q] is a routing point ('path' / 'turn') starting a leg >= 120 m long, the
    aircraft flies toward mission[i], only routing points in between (a dodge may start earlier)."""
    out = []
    for q in range(first + 1, len(a.mission) - 2):
        w0, w1 = a.mission[q], a.mission[q + 1]
        if w0.role not in ("path", "turn") or np.linalg.norm(w1.pos_enu_m - w0.pos_enu_m) < 120.0:
            continue
        i = q
        while i > first and a.mission[i - 1].role in ("path", "turn"):
            i -= 1
        out.append((q, i))
    return out


def _flying_toward(a, s, i) -> VehicleState:
    """The aircraft a fifth of the way along the leg to mission[i], at cruise speed."""
    p_prev = a.mission[i - 1].pos_enu_m
    v = a.mission[i].pos_enu_m - p_prev
    return VehicleState(90.0, p_prev + 0.2 * v, 30.0 * v / np.linalg.norm(v), 30.0, FIRST_WAYPOINT_SEQ + i,
                        wind_enu_mps=s.wind.velocity_enu_mps)


def _answered_locally_and_clear(a, s, q, i, offset_m, radius=25.0):
    """A building of ``radius`` found ``offset_m`` past mission[q] on the leg after it, the aircraft
    flying toward mission[i]: it is a real conflict on the current mission's predicted flight; the
    step answers with a local mission change that keeps every milestone and whose predicted
    flight keeps the clearance.  Returns the decision."""
    w0, w1 = a.mission[q].pos_enu_m, a.mission[q + 1].pos_enu_m
    xy = (w0 + offset_m * (w1 - w0) / np.linalg.norm(w1 - w0))[:2]
    vs = _flying_toward(a, s, i)
    grown = radius + 2.0  # the track's radius grows by 2 position sigmas
    wall_m = lambda pos: (np.hypot(*(pos[:, :2] - xy).T) - grown).min()  # noqa: E731
    cur = a._predict(vs, a.mission[i:], a.mission[i - 1].pos_enu_m, horizon_s=40.0)
    assert wall_m(cur.pos_m) < s.planner.safety_clearance_m  # a real conflict
    milestones = [w.milestone for w in a.mission[i:] if w.milestone is not None]
    res = a.step(90.0, vs, [_BuildingTrack("B1", xy, radius)])
    missions = [c for c in res.commands if isinstance(c, SetMission)]
    assert missions and res.decisions[0].kind == "local", [d.reason for d in res.decisions]
    new = missions[0]
    assert [w.milestone for w in new.waypoints[i:] if w.milestone is not None] == milestones
    tr = a._predict(vs, new.waypoints[new.current_seq - FIRST_WAYPOINT_SEQ:], None, horizon_s=40.0)
    assert wall_m(tr.pos_m) >= s.planner.safety_clearance_m, res.decisions[0].reason
    return res.decisions[0]


@pytest.mark.parametrize("offset_m", [20.0, 30.0, 40.0])
def test_a_building_found_just_past_a_routing_waypoint_is_dodged_locally(autonomy_parts, offset_m):
    """A 25 m building found 20-40 m beyond a routing waypoint, on the leg after it: from that
    waypoint no dodge fits the turn radius (42.8 m) and the rules amended the global path;
    the dodge now starts from an earlier routing waypoint or from the aircraft (dropping only
    routing points): a local answer whose predicted flight keeps the clearance and every
    milestone."""
    from dataclasses import replace

    s, plan = autonomy_parts
    a = Autonomy(replace(s, arbiter="rules"), plan)
    legs = [(q, i) for q, i in _legs_with_a_routing_start(a, int(a.entry_seq - FIRST_WAYPOINT_SEQ) + 1) if q - i >= 3]
    assert legs  # dtu-paper's tour has one: a leg of 136 m after five routing points
    q, i = legs[0]
    _answered_locally_and_clear(a, s, q, i, offset_m)


@pytest.mark.parametrize("offset_m", [20.0, 30.0, 40.0])
def test_a_building_found_just_past_a_milestone_is_dodged_by_a_detour(autonomy_parts, offset_m):
    """A 25 m building found 20-40 m past a milestone on the (150 m) leg after it, the aircraft
    flying toward that milestone: the paper's dodge from the milestone has no room for the
    42.8 m turn and no routing point may be dropped before it, so the rules amended the global
    path (roadmap search, 100-300 ms); a detour beside the building where the predicted flight
    meets it answers locally, keeping the clearance on the predicted flight and every milestone."""
    from dataclasses import replace

    s, plan = autonomy_parts
    a = Autonomy(replace(s, arbiter="rules"), plan)
    first = int(a.entry_seq - FIRST_WAYPOINT_SEQ) + 1
    legs = [q for q in range(first + 1, len(a.mission) - 2) if a.mission[q].milestone is not None
            and np.linalg.norm(a.mission[q + 1].pos_enu_m - a.mission[q].pos_enu_m) >= 140.0
            and a.mission[q + 1].milestone is not None]
    assert legs  # dtu-paper: milestone 0 -> milestone 1, 151 m
    q = legs[0]
    assert "detour" in _answered_locally_and_clear(a, s, q, q, offset_m).reason


def test_escape_candidates_are_ranked_by_their_cheap_miss_before_the_prediction(autonomy_parts):
    """Only escape_validate_clear + escape_validate_best candidates reach the predicted flight:
    first those whose turn-then-straight path clears the intruder, smallest deviation first
    (the fan's own order), then the best of the others by that cheap miss."""
    from autonomy.local import Conflict, MovingObstacle

    s, plan = autonomy_parts
    a = Autonomy(s, plan)
    i = int(a.entry_seq - FIRST_WAYPOINT_SEQ) + 2
    p0, p1 = a.mission[i - 1].pos_enu_m, a.mission[i].pos_enu_m
    u = (p1 - p0) / np.linalg.norm(p1 - p0)
    vs = VehicleState(80.0, p0.copy(), 30.0 * u, 30.0, FIRST_WAYPOINT_SEQ + i)
    intruder = MovingObstacle(p0 + 150.0 * u, -15.0 * u, 20.0, np.eye(3), "T1")
    c = Conflict("T1", "dynamic", 2.5, 3.3, -20.0, 0, p0 + 100.0 * u)
    cands = [(math.radians(off), "yaw", sd, vs.course_rad + sd * math.radians(off), 0.0)
             for off in (10.0, 20.0, 35.0, 50.0, 70.0, 90.0, 120.0) for sd in (-1, 1)]
    ranked = a._escape_ranked(vs, c, cands, 30.0, [intruder])
    pp = a.params
    assert 0 < len(ranked) <= pp.escape_validate_clear + pp.escape_validate_best
    assert all(r in cands for r in ranked)
    # The 10 deg turns cannot clear a 20 m intruder 3.3 s ahead: never ranked first.
    assert ranked[0][0] > math.radians(10.0)
    devs = [r[0] for r in ranked[: pp.escape_validate_clear]]
    clear_part = [d for d in devs if d >= math.radians(20.0)]
    assert clear_part == sorted(clear_part)


class _AlwaysAmend:
    """An arbiter that amends the global path whenever there is a conflict (the MDP may)."""

    name = "always-amend"

    def decide(self, s):
        from autonomy.arbiter import Action

        return (Action.GLOBAL_REPLAN, "amend") if s.conflict else (Action.CONTINUE, "no conflict")


def _no_route(monkeypatch, message: str) -> list:
    """Every route search of an amendment fails with PlanningError(message); the returned list
    grows by one per search."""
    import autonomy.core as core
    from autonomy.errors import PlanningError

    searches = []

    def no_route(*a, **kw):
        searches.append(1)
        raise PlanningError(message)

    monkeypatch.setattr(core, "replan_route", no_route)
    return searches


def test_a_failed_amendment_falls_back_to_the_feasible_dodge_and_is_not_retried_at_once(autonomy_parts, monkeypatch):
    """The arbiter wants a global amendment, the roadmap finds none: the feasible dodge is flown
    in the same step (not a cooldown later with the aircraft still heading for the building),
    and a failed amendment is not searched again before the cooldown is over."""
    s, plan = autonomy_parts
    calls = _no_route(monkeypatch, "no route (test)")
    a = Autonomy(s, plan, arbiter=_AlwaysAmend())
    legs = [(q, i) for q, i in _legs_with_a_routing_start(a, int(a.entry_seq - FIRST_WAYPOINT_SEQ) + 1) if q - i >= 3]
    q, i = legs[0]
    w0, w1 = a.mission[q].pos_enu_m, a.mission[q + 1].pos_enu_m
    u = (w1 - w0) / np.linalg.norm(w1 - w0)
    xy = (w0 + 60.0 * u)[:2]
    vs = _flying_toward(a, s, i)
    res = a.step(90.0, vs, [_BuildingTrack("B1", xy, 25.0)])
    assert calls, "the arbiter's amendment was tried"
    missions = [c for c in res.commands if isinstance(c, SetMission)]
    assert missions, [d.reason for d in res.decisions]
    last = res.decisions[-1]
    assert last.kind == "local" and "the amendment failed" in last.reason
    # With no dodge either, the failed amendment is not searched again before the cooldown is
    # over (100-300 ms each).
    b = Autonomy(s, plan, arbiter=_AlwaysAmend())
    monkeypatch.setattr(b, "_try_dodge", lambda *args: "no dodge (test)")
    calls.clear()
    for t in (90.0, 90.1, 90.2):
        assert b.step(t, vs, [_BuildingTrack("B1", xy, 25.0)]).commands == ()
    assert len(calls) == 1
    b.step(90.0 + b.params.cooldown_s + 0.05, vs, [_BuildingTrack("B1", xy, 25.0)])
    assert len(calls) == 2


def _building_far_ahead(a, s):
    """(vehicle state, building xy): a 25 m building on a leg the aircraft reaches in more than
    ``urgent_s`` but within the horizon, its predicted flight into the building's buffer."""
    for q, i in _legs_with_a_routing_start(a, int(a.entry_seq - FIRST_WAYPOINT_SEQ) + 1):
        if i < 1:
            continue
        vs = _flying_toward(a, s, i - 1) if i - 1 > a.entry_seq - FIRST_WAYPOINT_SEQ else None
        if vs is None:
            continue
        w0, w1 = a.mission[q].pos_enu_m, a.mission[q + 1].pos_enu_m
        xy = (w0 + 60.0 * (w1 - w0) / np.linalg.norm(w1 - w0))[:2]
        cur = a._predict(vs, a.mission[i - 1:], a.mission[i - 2].pos_enu_m, horizon_s=a.params.horizon_s)
        inside = np.hypot(*(cur.pos_m[:, :2] - xy).T) - 27.0 < s.planner.safety_clearance_m
        if inside.any() and a.params.urgent_s + 2.0 < cur.t_s[np.argmax(inside)] < a.params.horizon_s - 5.0:
            return vs, xy
    raise AssertionError("no leg of the tour fits")


def test_a_building_first_found_within_the_cooldown_is_answered_at_once(autonomy_parts):
    """The cooldown after a mission change holds second thoughts on the same picture, not news:
    a building first found 0.2 s after a change, in the way 7+ s ahead (not urgent), is answered
    in the step that finds it; a building already known when the change was made waits out the
    cooldown like any other non-urgent conflict."""
    s, plan = autonomy_parts
    a = Autonomy(s, plan)
    vs, xy = _building_far_ahead(a, s)
    a._last_change_s = 89.8  # a mission change 0.2 s ago (cooldown_s 1.0)
    res = a.step(90.0, vs, [_BuildingTrack("B1", xy, 25.0)])
    assert [c for c in res.commands if isinstance(c, SetMission)], [d.reason for d in res.decisions]

    b = Autonomy(s, plan)
    assert b._ingest(89.7, [_BuildingTrack("B1", xy, 25.0)])  # found (as a step at 89.7 does) ...
    b._found_at_s = 89.7
    b._last_change_s = 89.8  # ... then a change for something else
    assert b.step(90.0, vs, [_BuildingTrack("B1", xy, 25.0)]).commands == ()  # cooling: no news
    res = b.step(89.8 + b.params.cooldown_s + 0.05, vs, [_BuildingTrack("B1", xy, 25.0)])
    assert [c for c in res.commands if isinstance(c, SetMission)], [d.reason for d in res.decisions]


def test_a_building_whose_amendment_failed_with_no_dodge_is_dodged_once_a_dodge_is_valid(autonomy_parts, monkeypatch):
    """A building just found: the amendment fails and no dodge of it is valid from here.  The
    amendment waits out the cooldown, but the dodge is looked for again at every step meanwhile
    and flown the first step it is valid (the latency bench: the aircraft flew on at the building
    for the whole cooldown, 1.35 s at 1x, before that dodge).  Only the dodge: no amendment is
    tried before the cooldown is over, and with no dodge valid the window passes as before."""
    s, plan = autonomy_parts
    searches = _no_route(monkeypatch, "no flyable path (test)")
    real_dodge = Autonomy._try_dodge
    valid_from = {"t": math.inf}

    def dodge_valid_later(self, vehicle, *rest):
        return real_dodge(self, vehicle, *rest) if vehicle.t_s >= valid_from["t"] else "no valid dodge (test)"

    monkeypatch.setattr(Autonomy, "_try_dodge", dodge_valid_later)
    for later_s in (0.3, math.inf):
        a = Autonomy(s, plan)
        vs, xy = _building_far_ahead(a, s)
        searches.clear()
        valid_from["t"] = 90.0 + later_s

        def at(t):
            return VehicleState(t, vs.pos_enu_m, vs.vel_enu_mps, vs.airspeed_mps, vs.mission_seq, wind_enu_mps=vs.wind_enu_mps)

        first = a.step(90.0, at(90.0), [_BuildingTrack("B1", xy, 25.0)])
        assert first.commands == () and any("amendment_failed" in d.detail for d in first.decisions)
        assert searches and a._redodge == ("track-B1", 90.0 + a.params.cooldown_s)
        n = len(searches)
        sent = None
        for k in range(1, int(a.params.cooldown_s / 0.1)):
            res = a.step(90.0 + 0.1 * k, at(90.0 + 0.1 * k), [_BuildingTrack("B1", xy, 25.0)])
            assert len(searches) == n  # the amendment waits out the cooldown
            if res.commands:
                sent = (90.0 + 0.1 * k, res)
                break
            assert res.decisions == ()
        if later_s == math.inf:
            assert sent is None
            res = a.step(90.0 + a.params.cooldown_s + 0.05, at(90.0 + a.params.cooldown_s + 0.05),
                         [_BuildingTrack("B1", xy, 25.0)])
            assert len(searches) > n  # the cooldown over: the amendment is tried again
        else:
            t, res = sent
            assert t == pytest.approx(90.3)
            (cmd,) = [c for c in res.commands if isinstance(c, SetMission)]
            assert res.decisions[0].action in ("dodge_yaw", "dodge_pitch")
            assert "the amendment failed" in res.decisions[0].reason and "a dodge valid now" in res.decisions[0].reason
            assert a._redodge is None and a._last_change_s == t


def _heading_out_of_the_fence(a, s, edge: int, inside_m: float):
    """The aircraft ``inside_m`` inside the middle of fence edge ``edge``, flying straight out of the
    fence, its current waypoint 250 m back inside (a mission it cannot turn onto in time)."""
    from autonomy.core import MissionWaypoint

    poly = s.fence.polygon_enu_m
    p0, p1 = poly[edge], poly[(edge + 1) % len(poly)]
    mid = 0.5 * (p0 + p1)
    along = (p1 - p0) / np.linalg.norm(p1 - p0)
    inward = np.array([-along[1], along[0]])  # the polygon is counter-clockwise
    i = int(a.entry_seq - FIRST_WAYPOINT_SEQ) + 2
    a.mission = a.mission[:i] + (MissionWaypoint(np.array([*(mid + 250.0 * inward), 180.0]), "path"),) + a.mission[i:]
    a._track_cache = None
    return VehicleState(90.0, np.array([*(mid + inside_m * inward), 180.0]), np.array([*(-30.0 * inward), 0.0]), 30.0,
                        FIRST_WAYPOINT_SEQ + i, wind_enu_mps=s.wind.velocity_enu_mps), i


def test_a_predicted_fence_breach_is_answered_by_an_amendment_and_not_retried_at_once(autonomy_parts, monkeypatch):
    """No obstacle in the way, but the current mission's predicted flight leaves the fence: the step
    tries to amend the tour (here nothing can turn in time: it fails, keeps the mission, and waits
    out the cooldown before searching again); flying inside the fence, nothing happens."""
    import autonomy.core as core
    from autonomy.planner import edge_breaches_m

    s, plan = autonomy_parts
    a = Autonomy(s, plan)
    vs, i = _heading_out_of_the_fence(a, s, edge=0, inside_m=40.0)
    assert edge_breaches_m(s.fence.polygon_enu_m, a._predict(vs, a.mission[i:], None).pos_m).max() > 20.0
    calls = []
    real = core.replan_route
    monkeypatch.setattr(core, "replan_route", lambda *args, **kw: calls.append(1) or real(*args, **kw))
    before = a.mission
    res = a.step(90.0, vs, [])
    assert calls and res.commands == () and a.mission is before
    (d,) = res.decisions
    assert d.action == "global_replan" and d.kind is None
    assert d.reason.startswith("predicted flight leaves the fence by ") and "amendment failed" in d.reason
    searched = len(calls)  # route searches of that amendment (one per attempt)
    assert a.step(90.5, vs, []).decisions == () and len(calls) == searched  # within the cooldown
    # Failing again on the same mission, it backs off: after 1x, then 2x, 4x the cooldown.
    cd = a.params.cooldown_s
    tries = []
    for t in np.arange(90.0 + cd + 0.05, 90.0 + 8.0 * cd + 0.1, 0.1):
        n = len(calls)
        a.step(float(t), vs, [])
        if len(calls) > n:
            tries.append(round(float(t) - 90.0, 2))
    assert a.mission is before
    gaps = [b - a_ for a_, b in zip([0.0] + tries, tries)]
    assert len(gaps) == 3 and all(k * cd - 1e-6 <= g <= k * cd + 0.11 for k, g in zip((1, 2, 4), gaps)), (cd, tries)
    # The same aircraft on its planned leg, inside the fence: no decision at all.
    b = Autonomy(s, plan)
    first = int(b.entry_seq - FIRST_WAYPOINT_SEQ) + 2
    assert b.step(90.0, _flying_toward(b, s, first), []).decisions == ()


def test_a_shallow_breach_close_ahead_may_cost_a_milestone_and_ends_the_backoff(autonomy_parts, monkeypatch):
    """A predicted breach within the prediction's error keeps every milestone while it is far
    ahead; within fence_watch_trust_s it is trusted (validation seed 5059 breached by 2.2 m after
    refusing, from 20 s out on, every amendment that dropped a milestone): the amendment may then
    drop one, and the backoff of the failed keeping searches does not delay that search."""
    import autonomy.core as core

    s, plan = autonomy_parts
    a = Autonomy(s, plan)
    p = a.params
    assert a._fence_watch_keeps_milestones(p.fence_margin_m - 1.0, p.fence_watch_trust_s + 1.0)
    assert not a._fence_watch_keeps_milestones(p.fence_margin_m - 1.0, p.fence_watch_trust_s - 1.0)
    assert not a._fence_watch_keeps_milestones(p.fence_margin_m + 1.0, p.fence_watch_trust_s + 1.0)
    vs, i = _heading_out_of_the_fence(a, s, edge=0, inside_m=40.0)
    seen = []
    monkeypatch.setattr(core.Autonomy, "_global", lambda self, *args, **kw: seen.append(kw["keep_milestones"]) or core.StepResult())
    # The same mission's keeping search failed 0.1 s ago: a keeping search waits, a dropping one does not.
    a._fence_watch_failed = (a.mission, 3, 95.0, True)
    monkeypatch.setattr(core.Autonomy, "_fence_watch_keeps_milestones", lambda self, b, t: True)
    a.step(90.0, vs, [])
    assert seen == []
    monkeypatch.setattr(core.Autonomy, "_fence_watch_keeps_milestones", lambda self, b, t: False)
    a.step(90.1, vs, [])
    assert seen == [False]
    mission, fails, not_before, kept = a._fence_watch_failed
    assert mission is a.mission and fails == 1 and not kept and not_before == pytest.approx(90.1 + p.cooldown_s)
    a.step(90.2, vs, [])  # that search failed too: now it backs off
    assert seen == [False]


@pytest.mark.slow
def test_the_fence_watch_keeps_a_random_scenario_inside_the_fence():
    """Monte Carlo seed 1037: after pitch and yaw dodges around an aircraft and a detour around a
    building, the tour's later corners are met at another heading and its predicted flight leaves
    the fence by 1.6-2.6 m.  The fence watch amends the tour in time (the searches at 80.7, 82.1
    and 84.9 s fail, the one at 90.4 s, 11.2 s ahead, succeeds): no breach.  Without it, the same
    flight breaches twice.  (Seed 1016 showed this until its hold was chosen for a clear capture:
    its flight then never heads out of the fence.)"""
    import dataclasses

    from autonomy.mdp import configure
    from sitl.scenario_gen import random_scenario
    from sitl.simulate import SimConfig, run_simulation

    sc = random_scenario(1037)
    r = run_simulation(sc, config=SimConfig(seed=1037))
    assert r.report["fence_breaches"] == 0 and r.report["collisions"] == 0 and r.report["completed"]
    watched = [d for d in r.autonomy.decisions if d.reason.startswith("predicted flight leaves the fence")]
    assert any(d.kind == "global" for d in watched)
    tuned_sc, arbiter, tuned = configure(sc, tune_planner=True)
    off = run_simulation(tuned_sc, config=SimConfig(seed=1037), arbiter=arbiter,
                         params=dataclasses.replace(tuned, fence_watch_m=math.inf))
    assert off.report["fence_breaches"] >= 1


@pytest.mark.slow
def test_an_amendment_whose_hold_capture_leaves_the_fence_moves_the_hold(monkeypatch):
    """Validation scenario 5060: from 100 s the fence watch predicts the aircraft out of the fence
    5.6-7.0 m where it captures the hold, chosen for the tour's original end; every amendment of
    the route ended in the same capture and failed, and the flight breached by 8.8 m.  Now the
    amendment whose only breach is the hold's capture is judged again with other holds for its
    end (Autonomy._holds_for), and one is flown: no breach.  With no other hold to try, the fence
    watch's point off the course answers it (Autonomy._fence_escape); with neither, the same
    flight still breaches."""
    import dataclasses

    from autonomy.mdp import configure
    from sitl.scenario_gen import random_scenario
    from sitl.simulate import SimConfig, run_simulation

    sc = random_scenario(5060)
    r = run_simulation(sc, config=SimConfig(seed=5060))
    assert r.report["fence_breaches"] == 0 and r.report["collisions"] == 0 and r.report["completed"]
    moved = [d for d in r.autonomy.decisions if "the hold moved for the amended tour's end" in d.reason]
    assert moved and moved[0].kind == "global"
    tuned_sc, arbiter, tuned = configure(sc, tune_planner=True)
    no_hold = dataclasses.replace(tuned, amend_hold_candidates=0)
    escaped = run_simulation(tuned_sc, config=SimConfig(seed=5060), arbiter=arbiter, params=no_hold)
    assert escaped.report["fence_breaches"] == 0
    assert any(d.reason.endswith("inside the fence)") for d in escaped.autonomy.decisions)
    monkeypatch.setattr(Autonomy, "_fence_escape", lambda self, *a, **k: "disabled")
    off = run_simulation(tuned_sc, config=SimConfig(seed=5060), arbiter=arbiter, params=no_hold)
    assert off.report["fence_breaches"] >= 1


@pytest.mark.slow
def test_a_breach_no_amendment_answers_is_escaped_by_a_point_off_the_course(monkeypatch):
    """Validation 5080 at 128.8 s: returning to the entry, the mission's predicted flight leaves the
    fence by 5.5 m in 7.6 s and neither of the fence watch's two amendments finds a route ("no
    flyable path from the aircraft back to the entry"); the aircraft flew on and left the fence by
    5.9 m.  Now the fence watch, its amendment failed and the breach within fence_watch_trust_s,
    inserts one point off the course whose predicted flight keeps inside (Autonomy._fence_escape):
    no breach.  Without that point the same flight still breaches."""
    from sitl.scenario_gen import random_scenario
    from sitl.simulate import SimConfig, run_simulation

    sc = random_scenario(5080)
    r = run_simulation(sc, config=SimConfig(seed=5080))
    assert r.report["fence_breaches"] == 0 and r.report["collisions"] == 0 and r.report["completed"]
    escaped = [d for d in r.autonomy.decisions if d.reason.endswith("inside the fence)")]
    assert escaped and escaped[0].kind == "local" and "the amendment failed: escaping" in escaped[0].reason
    monkeypatch.setattr(Autonomy, "_fence_escape", lambda self, *a, **k: "disabled")
    off = run_simulation(sc, config=SimConfig(seed=5080))
    assert off.report["fence_breaches"] >= 1


def test_a_building_on_the_run_in_outside_the_fence_is_dodged_there():
    """Monte Carlo seed 1004 at 31.9 s: the aircraft, 800 m outside the fence, flies its run-in
    toward the approach point straight at a mapped building (predicted -6 m, 21 s ahead).  The run-in
    lies outside the fence by design: the dodge is planned and judged there in the altitude band
    (the fence from the entry on).  Before, every dodge and amendment failed on the fence (an
    amendment was judged to "leave the fence by 632 m"), and the aircraft flew on for 17 s."""
    from autonomy.planner import edge_breaches_m
    from sitl.scenario_gen import random_scenario

    from autonomy.mdp import configure

    s, arbiter, params = configure(random_scenario(1004))  # as simulate flies it (the policy's threshold)
    a = Autonomy(s, plan_global(s), arbiter, params)
    assert a.mission[0].role == "approach" and a.mission[1].role == "entry"
    vs = VehicleState(31.9, np.array([-672.7, 285.6, 183.1]), np.array([19.5, -22.2, -0.8]), 30.0, FIRST_WAYPOINT_SEQ,
                      wind_enu_mps=s.wind.velocity_enu_mps, roll_rad=-0.615)
    assert not s.fence.contains_xy(vs.pos_enu_m[:2])
    cur = a._predict(vs, a.mission, None)
    assert any(c.obstacle_id == "map-2" and c.miss_distance_m < 0.0 for c in a._conflicts((cur.t_s, cur.pos_m, cur.index), a.world(), []))
    before = a.mission
    res = a.step(31.9, vs, [])
    (d,) = res.decisions
    assert d.kind == "local" and d.action.startswith("dodge"), d.reason
    (cmd,) = [c for c in res.commands if isinstance(c, SetMission)]
    roles = [w.role for w in cmd.waypoints]
    e = roles.index("entry")
    assert "dodge" in roles[:e] and roles[e:] == [w.role for w in before[1:]]  # the entry and the tour kept
    new = a._predict(vs, cmd.waypoints, None)
    assert not a._conflicts((new.t_s, new.pos_m, new.index), a.world(), [])
    after_entry = new.pos_m[new.index > e]
    assert edge_breaches_m(s.fence.polygon_enu_m, after_entry).max() <= 0.0


def test_milestones_flown_over_count_visited_within_the_footprint_and_the_waypoint_radius(autonomy_parts):
    """Flight no mission item of the autonomy's accounts for (someone else's mission): a milestone
    counts visited when the aircraft is over it, within the camera footprint's radius at its
    height and the autopilot's waypoint radius -- and only then, once, and never an unsafe one."""
    s, plan = autonomy_parts
    a = Autonomy(s, plan)
    m, other = plan.tour_milestones[0], plan.tour_milestones[1]
    p = plan.all_milestones_m[m].copy()
    reach = min(float(s.camera.footprint_radius_m(np.array([p[2]]))[0]), s.uav.wp_radius_m)
    away = np.array([1.0, 0.0, 0.0])
    assert m not in a.overflown(p + away * (reach + 1.0)) and m not in a.visited  # (neighbours may be in reach)
    assert m in a.overflown(p + away * (reach - 1.0)) and m in a.visited
    assert m not in a.overflown(p)  # counted once
    c = Autonomy(s, plan)
    c.unsafe.add(other)
    assert other not in c.overflown(plan.all_milestones_m[other]) and other not in c.visited
    # Higher up the footprint grows, but never beyond the waypoint radius.
    high = p + away * (s.uav.wp_radius_m + 1.0)
    high[2] = 5000.0
    b = Autonomy(s, plan)
    assert m not in b.overflown(high)


def test_a_restored_mission_brings_its_moved_hold_back(autonomy_parts):
    """A restarted daemon re-attaching to a mission whose hold an amendment moved: the hold is the
    mission's last circle as the vehicle flies it, not the plan's, and later changes keep it."""
    from autonomy.core import MissionWaypoint

    s, plan = autonomy_parts
    a = Autonomy(s, plan)
    planned = a.hold
    moved_c = np.asarray(planned.center_enu_m, float) + np.array([30.0, -20.0, 0.0])
    mission = a.mission[:-1] + (MissionWaypoint(moved_c, "hold"),)
    a.restore(mission, hold_loiter_param_m=-0.8 * planned.radius_m)
    assert np.allclose(a.hold.center_enu_m, moved_c) and a.hold.direction == -1
    assert a.hold.radius_m == pytest.approx(0.8 * planned.radius_m) and a.hold_loiter_param_m < 0
    assert a._with_hold(a.mission[:-1])[-1].pos_enu_m == pytest.approx(moved_c)
    b = Autonomy(s, plan)
    b.restore(mission)  # no param known: the plan's radius and direction at the mission's centre
    assert np.allclose(b.hold.center_enu_m, moved_c) and b.hold.loiter_param_m == planned.loiter_param_m
    c = Autonomy(s, plan)
    c.restore(mission, hold_loiter_param_m=float("nan"))  # a vehicle's garbage param3: the plan's too
    assert np.allclose(c.hold.center_enu_m, moved_c) and c.hold.loiter_param_m == planned.loiter_param_m


def test_edge_distances_of_a_square():
    from autonomy.scenario import Fence

    square = Fence(np.array([[0.0, 0.0], [100.0, 0.0], [100.0, 100.0], [0.0, 100.0]]), ((0.0, 0.0),) * 4, 0.0, 500.0)
    np.testing.assert_allclose(square.distance_to_each_edge_m([30.0, 10.0]), [10.0, 70.0, 90.0, 30.0])
    # Beyond an edge's ends the nearest point is its end vertex.
    np.testing.assert_allclose(square.distance_to_each_edge_m([130.0, -40.0]), [50.0, 50.0, math.hypot(30.0, 140.0), math.hypot(130.0, 40.0)])
    assert square.distance_to_edge_m([30.0, 10.0]) == pytest.approx(10.0)


def test_an_amendment_never_insets_the_fence_past_the_aircraft():
    """Monte Carlo 1009: at 69.0 s the fence watch's amendment was retried inside a fence inset by
    its predicted breach + 5 m, past the aircraft (24 m from that edge): the route would have had
    to start outside its own fence, and every try failed with "the aircraft's position connects to
    no roadmap node".  Now no edge is inset closer than 2 m to where the route starts."""
    from sitl.scenario_gen import random_scenario
    from sitl.simulate import SimConfig, run_simulation

    r = run_simulation(random_scenario(1009), config=SimConfig(seed=1009))
    isolated = [(round(d["t_s"], 1), d["reason"][:120]) for d in r.report["decisions"]
                if "connects to no roadmap node" in d["reason"]]
    assert not isolated
    assert r.report["collisions"] == 0 and r.report["fence_breaches"] == 0


def _slowed_on_a_leg(autonomy_parts, slow_mps: float = 22.5):
    """An autonomy (rules) whose aircraft flies the start of the first survey leg of >= 150 m at
    ``slow_mps`` after a slow-down (told to the autopilot: speed_target_mps), nothing in its way."""
    from dataclasses import replace

    s, plan = autonomy_parts
    a = Autonomy(replace(s, arbiter="rules"), plan)
    first = int(a.entry_seq - FIRST_WAYPOINT_SEQ) + 1
    i = next(q for q in range(first, len(a.mission) - 1)
             if np.linalg.norm(a.mission[q].pos_enu_m - a.mission[q - 1].pos_enu_m) >= 150.0)
    p0, p1 = a.mission[i - 1].pos_enu_m, a.mission[i].pos_enu_m
    u = (p1 - p0) / np.linalg.norm(p1 - p0)
    a.speed_target_mps = slow_mps
    vs = VehicleState(80.0, p0.copy(), u * slow_mps, slow_mps, FIRST_WAYPOINT_SEQ + i,
                      wind_enu_mps=s.wind.velocity_enu_mps)
    return a, s, i, p0, u, vs


def _flown_at(a, vs, i, p0, airspeed_mps):
    """The current mission's predicted flight with the autopilot told ``airspeed_mps``."""
    told = a.speed_target_mps
    a.speed_target_mps = airspeed_mps
    try:
        return a._predict(vs, a.mission[i:], p0)
    finally:
        a.speed_target_mps = told


def test_back_to_cruise_speed_waits_while_the_cruise_flight_would_meet_an_aircraft(autonomy_parts):
    """Monte Carlo 1051 (sensor seeds 0, 1052, 1053) and 1004 (sensor seed 1006) collided: a
    slow-down cleared the conflict with an aircraft, and the next step, seeing no conflict at the
    slow speed, went back to cruise speed, which brought the meeting back (or swung a turn into a
    building).  An aircraft crossing the leg where the cruise-speed flight meets it and the
    slow flight passes behind it: no speed change, one decision saying why, not repeated."""
    a, s, i, p0, u, vs = _slowed_on_a_leg(autonomy_parts)
    cruise = _flown_at(a, vs, i, p0, s.uav.cruise_speed_mps)
    slow = a._predict(vs, a.mission[i:], p0)
    t_hit = 5.0
    meet = cruise.pos_m[int(np.searchsorted(cruise.t_s, t_hit))]
    v_int = 30.0 * np.array([-u[1], u[0], 0.0])  # crossing the leg square on
    start, radius = meet - v_int * t_hit, 5.0
    horizon = a.params.dynamic_horizon_s
    seen_c, seen_s = cruise.t_s <= horizon, slow.t_s <= horizon
    assert _min_distance_to(cruise.pos_m[seen_c], cruise.t_s[seen_c], start, v_int, radius) < 0.0
    # ... and the slow flight clear of the step's conflict buffer (clearance + tracking margin).
    assert _min_distance_to(slow.pos_m[seen_s], slow.t_s[seen_s], start, v_int, radius) > s.planner.planning_clearance_m + 3.0
    track = [_Track("T1", start, v_int, radius)]
    res = a.step(80.0, vs, track)
    assert not res.commands, [d.reason for d in res.decisions]
    assert len(res.decisions) == 1 and res.decisions[0].reason.startswith("keeping 22.5 m/s: at 30.0 m/s the flight"), \
        res.decisions[0].reason
    assert "dynamic obstacle T1" in res.decisions[0].reason
    assert a.speed_target_mps == 22.5
    later = VehicleState(80.1, vs.pos_enu_m + 0.1 * vs.vel_enu_mps, vs.vel_enu_mps, vs.airspeed_mps, vs.mission_seq,
                         wind_enu_mps=vs.wind_enu_mps)
    again = a.step(80.1, later, [_Track("T1", start + 0.1 * v_int, v_int, radius)])
    assert not again.commands and not again.decisions  # said once, still held


def test_back_to_cruise_speed_once_the_cruise_flight_is_clear(autonomy_parts):
    """The same slowed aircraft with the crossing aircraft gone (the control of the test above):
    back to cruise speed, as before."""
    from autonomy.core import SetSpeed

    a, s, i, p0, u, vs = _slowed_on_a_leg(autonomy_parts)
    res = a.step(80.0, vs, [])
    speeds = [c for c in res.commands if isinstance(c, SetSpeed)]
    assert speeds and speeds[0].airspeed_mps == s.uav.cruise_speed_mps, [d.reason for d in res.decisions]
    assert a.speed_target_mps == s.uav.cruise_speed_mps


def test_back_to_cruise_speed_keeps_a_margin_beyond_the_safety_clearance(autonomy_parts):
    """Unseen draw 1051 / sensor seed 1054: slowed for an aircraft, the step went back to cruise
    when the flight at cruise was predicted 3.16 m from a building (the safety clearance 3 m),
    and flew 2.52 m from it: a clearance violation for a change no conflict asked for.  Now the
    flight at cruise must keep speed_return_margin_m more; a building that the slow flight passes
    well clear and the cruise flight passes between the clearance and the clearance + margin
    holds the slow speed, and with no margin the same step goes back to cruise."""
    from dataclasses import replace

    from autonomy.core import SetSpeed

    def slowed():
        return _slowed_on_a_leg(autonomy_parts, slow_mps=18.0)

    a, s, i, p0, u, vs = slowed()
    cruise = _flown_at(a, vs, i, p0, s.uav.cruise_speed_mps).pos_m
    slow = a._predict(vs, a.mission[i:], p0).pos_m
    gap = np.array([np.hypot(*(slow[:, :2] - p[:2]).T).min() for p in cruise])
    k = int(np.argmax(gap))
    near = slow[int(np.argmin(np.hypot(*(slow[:, :2] - cruise[k, :2]).T))), :2]
    away = (cruise[k, :2] - near) / np.linalg.norm(cruise[k, :2] - near)
    radius, clear, margin = 5.0, s.planner.safety_clearance_m, a.params.speed_return_margin_m
    assert margin > 0.0
    _, grown, _ = a._track_cylinder(_BuildingTrack("B1", cruise[k, :2], radius))  # the track's cylinder grows
    xy = cruise[k, :2] + away * (grown + clear + 0.5 * margin)
    miss_cruise = np.hypot(*(cruise[:, :2] - xy).T).min() - grown
    miss_slow = np.hypot(*(slow[:, :2] - xy).T).min() - grown
    assert clear < miss_cruise < clear + margin, miss_cruise
    assert miss_slow > clear + 10.0, miss_slow
    res = a.step(80.0, vs, [_BuildingTrack("B1", xy, radius)])
    assert not any(isinstance(c, SetSpeed) for c in res.commands), [d.reason for d in res.decisions]
    assert a.speed_target_mps == 18.0
    assert any(d.reason.startswith("keeping 18.0 m/s: at 30.0 m/s the flight would pass") and "track-B1" in d.reason
               for d in res.decisions), [d.reason for d in res.decisions]

    b, *_ = slowed()
    b.params = replace(b.params, speed_return_margin_m=0.0)
    res = b.step(80.0, vs, [_BuildingTrack("B1", xy, radius)])
    speeds = [c for c in res.commands if isinstance(c, SetSpeed)]
    assert speeds and speeds[0].airspeed_mps == s.uav.cruise_speed_mps, [d.reason for d in res.decisions]


def test_a_speed_change_is_predicted_anew(autonomy_parts):
    """The current mission's prediction is cached for repredict_s; a speed told to the autopilot
    makes another flight (wider turns, other meeting times) and is predicted at once."""
    a, s, i, p0, u, vs = _slowed_on_a_leg(autonomy_parts)
    t_slow = a._predicted(80.0, vs, i)
    a.speed_target_mps = s.uav.cruise_speed_mps
    t_cruise = a._predicted(80.0, vs, i)
    k = int(np.searchsorted(t_slow[0], 5.0))
    ahead = lambda tr: float(np.dot(tr[1][k, :2] - vs.pos_enu_m[:2], u[:2]))  # noqa: E731
    assert ahead(t_cruise) > ahead(t_slow) + 20.0  # 5 s at 30 m/s is > 30 m beyond 5 s at 22.5 m/s


def test_a_speed_change_that_would_swing_a_turn_into_a_building_is_refused(autonomy_parts):
    """A speed-up is the arbiter's answer to an aircraft; the faster flight turns wider at the
    next corner.  A building (known to the step as a track) just outside where the slow flight
    turns and on the fast flight: the faster speed is refused (the static check the speed-up and
    the slow-down get), the current one is judged clear."""
    a, s, i, p0, u, vs = _slowed_on_a_leg(autonomy_parts, slow_mps=18.0)
    fast_mps = s.uav.cruise_speed_mps * 1.15
    horizon = a.params.horizon_s
    fast = _flown_at(a, vs, i, p0, fast_mps)
    slow = a._predict(vs, a.mission[i:], p0)
    f, sl = fast.pos_m[fast.t_s <= horizon], slow.pos_m[slow.t_s <= horizon]
    gap = np.array([np.hypot(*(sl[:, :2] - p[:2]).T).min() for p in f])
    k = int(np.argmax(gap))
    radius, clear = 5.0, s.planner.safety_clearance_m
    assert gap[k] > 2 * (radius + 2.0) + clear + 5.0, gap[k]  # the two flights part by enough at the corner
    # The building's centre beyond the fast flight's point, away from the slow flight.
    near = sl[int(np.argmin(np.hypot(*(sl[:, :2] - f[k, :2]).T))), :2]
    away = (f[k, :2] - near) / np.linalg.norm(f[k, :2] - near)
    xy = f[k, :2] + away * (radius + 2.0 - 1.0)  # the track grows by 2 sigmas: the wall 1 m past the fast point
    world = a.world()
    a._ingest(80.0, [_BuildingTrack("B1", xy, radius)])
    world = a.world()
    assert a._speed_change_problem(80.0, vs, i, world, [], vs.airspeed_mps, static_only=True) is None
    why = a._speed_change_problem(80.0, vs, i, world, [], fast_mps, static_only=True)
    assert why is not None and "static obstacle" in why, why


def test_a_refused_speed_change_leaves_the_predictions_at_the_speed_flown(autonomy_parts):
    """The daemon tells the autonomy when the vehicle refuses a SetSpeed (DO_CHANGE_SPEED NACKed):
    the speed told before is what the autopilot flies, and what the predictions must fly."""
    from autonomy.core import SetSpeed

    a, s, i, p0, u, vs = _slowed_on_a_leg(autonomy_parts)
    res = a.step(80.0, vs, [])
    assert any(isinstance(c, SetSpeed) for c in res.commands)
    assert a.speed_target_mps == s.uav.cruise_speed_mps
    a.speed_rejected()
    assert a.speed_target_mps == 22.5


@pytest.mark.parametrize("leg_from_end", [2, 4, 6])
def test_a_building_found_on_the_hold_circle_before_the_hold_moves_the_hold_alone(autonomy_parts, leg_from_end):
    """A building found on the hold circle while the aircraft still flies the tour: one mission
    change moves the hold clear of it and keeps every other waypoint and the current item (before,
    the prediction's circles of the hold met the building, no dodge applied, and the amendments
    grew the building until "no flyable path from the aircraft back to the entry": the mission
    held, the step's search 50-100 ms each time).  The new hold's circle is clear of the building."""
    from autonomy.hold import hold_is_clear

    s, plan = autonomy_parts
    a = Autonomy(s, plan)
    i = len(a.mission) - leg_from_end
    vs = _flying_toward(a, s, i)
    c = np.asarray(a.hold.center_enu_m, float)
    xy = c[:2] + a.hold.radius_m * np.array([0.0, 1.0])  # on the circle, north of its centre
    track = _BuildingTrack("B1", xy, 15.0)
    res = a.step(90.0, vs, [track])
    missions = [m for m in res.commands if isinstance(m, SetMission)]
    assert len(missions) == 1, [d.reason for d in res.decisions]
    new = missions[0]
    assert new.current_seq == vs.mission_seq
    assert "hold circle moved" in res.decisions[0].reason
    assert len(new.waypoints) == len(a._previous_mission)
    for w_old, w_new in zip(a._previous_mission[:-1], new.waypoints[:-1]):
        assert np.allclose(w_old.pos_enu_m, w_new.pos_enu_m) and w_old.role == w_new.role
    assert new.waypoints[-1].role == "hold" and not np.allclose(new.waypoints[-1].pos_enu_m, c)
    assert hold_is_clear(s, a.world(), a.hold)
    assert np.allclose(a.hold.center_enu_m, new.waypoints[-1].pos_enu_m)
    later = VehicleState(90.1, vs.pos_enu_m + 0.1 * vs.vel_enu_mps, vs.vel_enu_mps, vs.airspeed_mps, vs.mission_seq,
                         wind_enu_mps=vs.wind_enu_mps)
    assert not [m for m in a.step(90.1, later, [track]).commands if isinstance(m, SetMission)]  # done: no second change


def test_a_conflict_before_the_hold_is_answered_before_the_hold_moves(autonomy_parts):
    """Two buildings found at once, one on the leg ahead and one on the hold circle: the step
    answers the one ahead (a local dodge, the hold kept); the hold moves at a later step."""
    s, plan = autonomy_parts
    a = Autonomy(s, plan)
    q, i = _legs_with_a_routing_start(a, int(a.entry_seq - FIRST_WAYPOINT_SEQ))[0]
    w0, w1 = a.mission[q].pos_enu_m, a.mission[q + 1].pos_enu_m
    ahead = (w0 + 30.0 * (w1 - w0) / np.linalg.norm(w1 - w0))[:2]
    c = np.asarray(a.hold.center_enu_m, float)
    on_hold = c[:2] + a.hold.radius_m * np.array([0.0, 1.0])
    vs = _flying_toward(a, s, i)
    hold_before = a.hold
    res = a.step(90.0, vs, [_BuildingTrack("B1", ahead, 25.0), _BuildingTrack("B2", on_hold, 15.0)])
    assert res.commands and res.decisions[0].kind == "local", [d.reason for d in res.decisions]
    assert a.hold is hold_before and a._hold_unclear()
    assert np.allclose(res.commands[0].waypoints[-1].pos_enu_m, c)


@pytest.mark.parametrize("ahead_s", [12.0, 18.0])
def test_a_building_hit_far_ahead_is_escaped_gently_once_amendments_keep_failing(autonomy_parts, monkeypatch, ahead_s):
    """Validation 5002: the run-in's turn was predicted through a known building 21 s ahead, no
    dodge fit and ten amendments in a row failed; the escape fan was tried only once the building
    was 8 s ahead (static_escape_within_s).  Now a building the flight is predicted to hit, the
    amendment failed in this step and the one before (one failure is often followed by a route a
    step later), gets the escape fan at once -- a clear escape, at most 50 deg off course."""
    import autonomy.core as core
    from autonomy.errors import PlanningError

    s, plan = autonomy_parts
    monkeypatch.setattr(core, "replan_route", lambda *a, **k: (_ for _ in ()).throw(PlanningError("no route (test)")))
    a = Autonomy(s, plan, arbiter=_AlwaysAmend())
    monkeypatch.setattr(a, "_try_dodge", lambda *args: "no dodge (test)")
    first = int(a.entry_seq - FIRST_WAYPOINT_SEQ) + 2
    vs = _flying_toward(a, s, first)
    cur = a._predict(vs, a.mission[first:], a.mission[first - 1].pos_enu_m, horizon_s=a.params.horizon_s)
    xy = cur.pos_m[int(np.searchsorted(cur.t_s, ahead_s)), :2]
    b = _BuildingTrack("B1", xy, 20.0)
    res = a.step(90.0, vs, [b])
    assert not res.commands and "amendment failed" in res.decisions[-1].reason  # the first failure: no escape
    res = a.step(90.0 + a.params.cooldown_s + 0.05, vs, [b])  # (the same position: the test's aircraft stands still)
    reasons = [d.reason for d in res.decisions]
    assert any("amendment failed" in r for r in reasons), reasons
    cmds = [c for c in res.commands if isinstance(c, SetMission)]
    assert cmds, reasons
    assert "the amendment failed: escaping (escape " in reasons[-1], reasons
    if "escape yaw dodge " in reasons[-1]:
        assert int(reasons[-1].split("escape yaw dodge ")[1].split(" deg")[0]) <= a.params.far_escape_max_deg
    # The escaped mission's predicted flight keeps the planning clearance of the building.
    new = cmds[-1]
    k = new.current_seq - FIRST_WAYPOINT_SEQ
    flown = a._predict(vs, new.waypoints[k:], a._set_current_origin(vs, k, new.waypoints), horizon_s=a.params.horizon_s)
    miss = np.hypot(*(flown.pos_m[:, :2] - xy).T).min() - 20.0
    assert miss >= s.planner.planning_clearance_m, miss


def test_an_amendment_no_deeper_out_of_the_fence_than_flying_on_is_taken_but_not_by_the_fence_watch():
    """From mid-leg on wide-834x577 (rules' tour, leg 11, three quarters along), every try of an
    amendment passes the buildings but is predicted 2.4 m out of the fence, and the amendment
    failed: the mission it was to change kept flying, though flown on it leaves the fence
    deeper.  Now the shallowest try is taken when it is no deeper than flying on; an amendment
    that answers a predicted breach (the fence watch) still takes none that leaves the fence."""
    from autonomy.arbiter import Action

    s = load_scenario(builtin_scenario_path("wide-834x577"))
    plan = plan_global(s)

    def flying(i=11, frac=0.75):
        a = Autonomy(s, plan)
        p0, p1 = a.mission[i - 1].pos_enu_m, a.mission[i].pos_enu_m
        v = p1 - p0
        a.visited.update(w.milestone for w in a.mission[:i] if w.milestone is not None)
        vs = VehicleState(90.0, p0 + frac * v, 30.0 * v / np.linalg.norm(v), 30.0, FIRST_WAYPOINT_SEQ + i,
                          wind_enu_mps=s.wind.velocity_enu_mps)
        a._vehicle = vs
        return a, vs, i

    a, vs, i = flying()
    res = a._global(90.0, vs, i, a.world(), Action.GLOBAL_REPLAN, "test")
    assert res.commands, [d.reason for d in res.decisions]
    reason = res.decisions[-1].reason
    assert "no deeper than the current mission's" in reason, reason
    told, now = [float(x.split(" m")[0]) for x in reason.split("leaves the fence by ")[1].split("current mission's (")]
    assert 0.0 < told <= now
    # The new mission's own predicted flight, judged apart: no deeper out than the old one flown on.
    hold_s = a.params.amend_hold_circles * 2.0 * np.pi * a.hold.radius_m / s.uav.cruise_speed_mps
    old_mission = a._previous_mission
    b, _, _ = flying()
    assert [w.pos_enu_m.tolist() for w in b.mission] == [w.pos_enu_m.tolist() for w in old_mission]
    flown_on = b._flown_on_breach_m(vs, i, b.world(), hold_s, False)
    _, beyond, _ = b._amendment_flight(vs, i, res.commands[0].waypoints, b.world(), hold_s, False)
    assert float(beyond.max()) <= flown_on + 1e-6 and flown_on == pytest.approx(now, abs=0.05)
    # The fence watch's amendment (made for the breach) takes no try that leaves the fence.
    c, _, _ = flying()
    res = c._global(90.0, vs, i, c.world(), Action.GLOBAL_REPLAN, "test", fence_answer=True)
    assert not res.commands and "amendment failed" in res.decisions[-1].reason


def test_an_amendment_whose_growth_closed_every_route_backs_off_halfway():
    """Recorded in the latency bench (dtu-paper, six buildings found on one flight, the fence
    watch amending for a breach predicted 70.6 m deep in 3.7 s): the first try's flight passed
    two buildings; grown by their shortfall + 10 m (one 35 -> 74.9 m) they left no route back to
    the entry, and the amendment failed (the mission held for the cooldown, the aircraft flying
    on out of the fence).  Now a try that routes nothing after a growth or an inset is made
    once more halfway back, and the amendment goes through; its flight keeps clear and inside."""
    import json
    from pathlib import Path

    from autonomy.arbiter import Action
    from autonomy.core import MissionWaypoint
    from autonomy.mdp import configure

    d = json.loads((Path(__file__).parent / "data" / "amendment_backoff_case.json").read_text())
    s, arb, params = configure(load_scenario(builtin_scenario_path("dtu-paper")), tune_planner=True)
    a = Autonomy(s, plan_global(s), arbiter=arb, params=params)
    a.restore([MissionWaypoint(np.array(p), r, m) for p, r, m in d["mission"]], d["visited"], d["unsafe"],
              hold_loiter_param_m=d["hold"][3])
    # Tracked radii as the bench's daemon held them (2 m more than the track's own, its uncertainty).
    a._ingest(d["now_s"] - 5.0, [_BuildingTrack(f"T{k + 1}", xy, r - 2.0) for k, (xy, r, _) in enumerate(d["found"])])
    assert np.allclose(a.world().obstacles.cyl_radius_m[-len(d["found"]):], [r for _, r, _ in d["found"]], atol=0.01)
    v = d["vehicle"]
    vs = VehicleState(v["t_s"], np.array(v["pos_enu_m"]), np.array(v["vel_enu_mps"]), v["airspeed_mps"],
                      v["mission_seq"], mode=d["mode"], wind_enu_mps=np.array(v["wind_enu_mps"]), roll_rad=d["roll_rad"])
    a._origin = (d["origin"][0], np.array(d["origin"][1]))
    a._vehicle = vs
    i = d["i"]
    res = a._global(d["now_s"], vs, i, a.world(), Action.GLOBAL_REPLAN, d["reason"], fence_answer=True)
    assert res.commands, res.decisions[-1].reason
    new = res.commands[0].waypoints
    hold_s = a.params.amend_hold_circles * 2.0 * np.pi * a.hold.radius_m / s.uav.cruise_speed_mps
    b = Autonomy(s, a.plan, arbiter=arb, params=params)  # judged by an autonomy that did not plan it
    b.restore(a._previous_mission, d["visited"], d["unsafe"], hold_loiter_param_m=d["hold"][3])
    b._ingest(d["now_s"] - 5.0, [_BuildingTrack(f"T{k + 1}", xy, r - 2.0) for k, (xy, r, _) in enumerate(d["found"])])
    b._origin, b._vehicle, b.hold = a._origin, vs, a.hold
    bad, beyond, _ = b._amendment_flight(vs, i, new, b.world(), hold_s, False)
    assert not bad and float(beyond.max()) <= 0.0
