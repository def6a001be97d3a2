"""A building track about to be confirmed is answered ahead (Autonomy._speculate / _adopted).

The step that confirms the track sends the answer made at its first sighting when the
confirmed building lies inside the one answered (and nothing else changed); else it decides
anew.  Either way only confirmed tracks are acted on.  Milestones the answer gave up that the
building confirmed leaves safe are taken back by an amendment after the cooldown.
"""

import dataclasses
from types import SimpleNamespace

import numpy as np
import pytest

from autonomy.core import FIRST_WAYPOINT_SEQ, Autonomy, SetMission, VehicleState
from autonomy.planner import plan_global
from autonomy.scenario import builtin_scenario_path, load_scenario
from tests.test_core import _Track, _building_far_ahead


class _Building:
    """A building track as sensors.tracker.Track gives it: tentative or confirmed, its position
    sigma ``sigma_m`` per axis."""

    def __init__(self, xy, radius, confirmed, sigma_m=1.0, ident="B1", misses=0):
        self.id, self.kind = ident, "cylinder"
        self.pos_enu_m, self.vel_enu_mps = np.array([xy[0], xy[1], 0.0]), np.zeros(3)
        self.pos_cov = np.diag([sigma_m**2, sigma_m**2, 0.0])
        self.radius_m, self.height_m = float(radius), 400.0
        self.confirmed, self.static = confirmed, True
        self.misses = misses


@pytest.fixture(scope="module")
def parts():
    s = load_scenario(builtin_scenario_path("dtu-paper"))
    return s, plan_global(s)


def _counting_steps(monkeypatch):
    """Count the decisions made from scratch (Autonomy._step) by any Autonomy."""
    calls = []
    real = Autonomy._step

    def counted(self, *args):
        calls.append(self)
        return real(self, *args)

    monkeypatch.setattr(Autonomy, "_step", counted)
    return calls


def _missions(res):
    return [c for c in res.commands if isinstance(c, SetMission)]


def test_the_answer_made_at_first_sight_is_sent_at_confirmation_as_a_fresh_step_would_make_it(parts, monkeypatch):
    """Scan 1 (one hit): nothing is sent, the answer is made on a copy.  Scan 2: still tentative,
    nothing.  Scan 3 confirms it: that answer is sent without deciding again, stamped now, and it
    is the mission a fresh autonomy sends for the building as answered (the track's radius grown
    by 2 + 0.5 sigmas); the building in the world is the one confirmed."""
    s, plan = parts
    a = Autonomy(s, plan)
    vs, xy = _building_far_ahead(a, s)
    before = a.mission
    assert a.step(90.0, vs, [_Building(xy, 25.0, confirmed=False)]).commands == ()
    assert a._speculation is not None and a.mission is before and not a._found
    assert a.step(90.1, vs, [_Building(xy, 25.0, confirmed=False, sigma_m=0.8)]).commands == ()
    assert a._speculation is not None
    calls = _counting_steps(monkeypatch)
    res = a.step(90.2, vs, [_Building(xy, 25.0, confirmed=True, sigma_m=0.6)])
    assert calls == []  # sent as made
    (sent,) = _missions(res)
    assert res.decisions[0].t_s == 90.2 and "answered 0.20 s ahead" in res.decisions[0].reason
    assert a.mission is sent.waypoints and a._last_change_s == 90.2
    assert a._found["B1"].radius_m == pytest.approx(25.0 + 2.0 * 0.6)  # the world as confirmed

    b = Autonomy(s, plan)  # the building as answered: its radius 25 + 2 sigma' = 25 + (2 + 0.5) sigma
    sigma = (a.params.track_radius_margin_sigmas + a.params.speculation_margin_sigmas) / a.params.track_radius_margin_sigmas
    res_b = b.step(90.0, vs, [_Building(xy, 25.0, confirmed=True, sigma_m=sigma)])
    (fresh,) = _missions(res_b)
    assert (sent.current_seq, sent.replace_from_seq) == (fresh.current_seq, fresh.replace_from_seq)
    assert [(tuple(w.pos_enu_m), w.role, w.milestone) for w in sent.waypoints] == \
           [(tuple(w.pos_enu_m), w.role, w.milestone) for w in fresh.waypoints]
    assert a.unsafe == b.unsafe and a.replans == b.replans


@pytest.mark.parametrize("moved_m", [3.0, 6.0])
def test_a_building_confirmed_outside_the_one_answered_is_decided_anew(parts, monkeypatch, moved_m):
    """The estimate moved more than the answer's margin (0.5 sigma of the first sighting, plus
    what the shrinking sigma frees): the confirming step decides from scratch on the building
    confirmed."""
    s, plan = parts
    a = Autonomy(s, plan)
    vs, xy = _building_far_ahead(a, s)
    a.step(90.0, vs, [_Building(xy, 25.0, confirmed=False)])
    assert a._speculation is not None
    calls = _counting_steps(monkeypatch)
    moved = np.asarray(xy) + np.array([moved_m, 0.0])
    res = a.step(90.2, vs, [_Building(moved, 25.0, confirmed=True, sigma_m=0.6)])
    assert calls == [a]
    assert _missions(res) and "ahead" not in res.decisions[0].reason
    assert np.allclose(a._found["B1"].center_enu_m, moved)


def test_a_speculation_goes_stale_with_any_change_made_meanwhile(parts, monkeypatch):
    """A refused mission, an aircraft tracked, a second building confirmed, or an answer older
    than speculation_max_age_s: decided anew (items passed meanwhile: the test below)."""
    s, plan = parts
    base = Autonomy(s, plan)
    vs, xy = _building_far_ahead(base, s)
    confirmed = _Building(xy, 25.0, confirmed=True, sigma_m=0.6)
    far = _Track("A1", vs.pos_enu_m + np.array([0.0, 0.0, 2000.0]), np.zeros(3), 10.0)
    other = _Building(np.asarray(xy) + np.array([0.0, 900.0]), 10.0, confirmed=True, ident="B2")
    cases = {
        "too old": (90.0 + base.params.speculation_max_age_s + 0.1, vs, [confirmed]),
        "aircraft": (90.2, vs, [confirmed, far]),
        "second building": (90.2, vs, [confirmed, other]),
    }
    for name, (t, v, tracks) in cases.items():
        a = Autonomy(s, plan)
        a.step(90.0, vs, [_Building(xy, 25.0, confirmed=False)])
        assert a._speculation is not None, name
        calls = _counting_steps(monkeypatch)
        a.step(t, v, tracks)
        assert calls == [a], name
        monkeypatch.undo()

    a = Autonomy(s, plan)
    a.step(90.0, vs, [_Building(xy, 25.0, confirmed=False)])
    a.mission_rejected()
    assert a._speculation is None


def test_with_an_aircraft_tracked_the_answer_is_sent_if_its_flight_meets_nothing_closer(parts, monkeypatch):
    """An aircraft tracked at first sight and at confirmation, far from the flight: the answer is
    sent as made; the same aircraft closing on the answer's flight meanwhile: decided anew."""
    s, plan = parts
    a = Autonomy(s, plan)
    vs, xy = _building_far_ahead(a, s)
    far = _Track("A1", vs.pos_enu_m + np.array([0.0, 0.0, 2000.0]), np.zeros(3), 10.0)
    a.step(90.0, vs, [_Building(xy, 25.0, confirmed=False), far])
    assert a._speculation is not None and a._speculation.aircraft == {"A1"}
    calls = _counting_steps(monkeypatch)
    res = a.step(90.2, vs, [_Building(xy, 25.0, confirmed=True, sigma_m=0.6), far])
    assert calls == [] and _missions(res)
    monkeypatch.undo()

    b = Autonomy(s, plan)
    b.step(90.0, vs, [_Building(xy, 25.0, confirmed=False), far])
    shadow_mission = b._speculation.shadow.mission
    k = b._speculation.result.commands[0].current_seq - FIRST_WAYPOINT_SEQ
    ahead = shadow_mission[k].pos_enu_m  # the answer's next waypoint: the aircraft sits on it
    near = _Track("A1", ahead, np.zeros(3), 10.0)
    calls = _counting_steps(monkeypatch)
    b.step(90.2, vs, [_Building(xy, 25.0, confirmed=True, sigma_m=0.6), near])
    assert calls == [b]


def test_no_speculation_for_a_building_clear_of_the_flight(parts):
    s, plan = parts
    a = Autonomy(s, plan)
    vs, xy = _building_far_ahead(a, s)
    side = np.array([-vs.vel_enu_mps[1], vs.vel_enu_mps[0]]) / 30.0
    for d in (300.0, -300.0, 200.0, -200.0):
        aside = np.asarray(xy) + d * side
        if s.fence.contains_xy(aside[None, :])[0]:
            break
    else:
        pytest.skip("no point of the fence beside the building")
    a.step(90.0, vs, [_Building(aside, 10.0, confirmed=False)])
    assert a._speculation is None and a._speculated == {}


def test_an_answer_no_longer_clear_from_the_state_now_is_decided_anew(parts, monkeypatch):
    """The answer's mission is predicted again from the aircraft's state at confirmation; a
    building met there more than speculation_slack_m closer than on its own flight when it was
    made (here: forced) sends nothing made ahead."""
    s, plan = parts
    a = Autonomy(s, plan)
    vs, xy = _building_far_ahead(a, s)
    a.step(90.0, vs, [_Building(xy, 25.0, confirmed=False)])
    assert a._speculation is not None
    real = Autonomy._flight_conflicts
    forced = [SimpleNamespace(kind="static", obstacle_id="track-B1", miss_distance_m=-30.0, t_s=5.0)]

    def once_closer(self, *args, **kw):  # the re-check at confirmation meets the building closer
        bad, beyond = real(self, *args, **kw)
        extra = tuple(forced)
        forced.clear()
        return extra + bad, beyond

    monkeypatch.setattr(Autonomy, "_flight_conflicts", once_closer)
    calls = _counting_steps(monkeypatch)
    a.step(90.2, vs, [_Building(xy, 25.0, confirmed=True, sigma_m=0.6)])
    assert calls == [a]


def test_a_tentative_track_alone_changes_nothing_on_the_autonomy(parts):
    """Speculating leaves the autonomy itself as it was: mission, world, log, timers."""
    s, plan = parts
    a = Autonomy(s, plan)
    vs, xy = _building_far_ahead(a, s)
    mission, log = a.mission, list(a.decisions)
    for k in range(4):
        assert a.step(90.0 + 0.1 * k, vs, [_Building(xy, 25.0, confirmed=False)]).commands == ()
    assert a.mission is mission and a.decisions == log and not a._found
    assert a._last_change_s == -np.inf and a.replans == {"speed": 0, "local": 0, "global": 0}
    assert a._speculation is not None and a._speculation.shadow is not a
    assert a._speculation.shadow.plan is a.plan and a._speculation.shadow.scenario is a.scenario


def test_items_passed_meanwhile_are_kept_only_when_the_answer_leaves_them_as_they_were(parts, monkeypatch):
    """The aircraft passed items between the first sighting and the confirmation: the answer is
    sent, made current from the item flown to now, when it keeps every item passed as it was.
    With the autopilot flying an item before the one the answer was made at, it is decided anew."""
    from autonomy.core import _same_waypoint

    s, plan = parts
    a0 = Autonomy(s, plan)
    vs, xy = _building_far_ahead(a0, s)
    a0.step(90.0, vs, [_Building(xy, 25.0, confirmed=False)])
    (cmd,) = a0._speculation.result.commands
    i0 = vs.mission_seq - FIRST_WAYPOINT_SEQ
    j0 = next(j for j in range(i0, len(cmd.waypoints)) if not _same_waypoint(cmd.waypoints, a0.mission, j))

    def flown_to(seq):
        return VehicleState(vs.t_s, vs.pos_enu_m, vs.vel_enu_mps, vs.airspeed_mps, seq, wind_enu_mps=vs.wind_enu_mps)

    confirmed = [_Building(xy, 25.0, confirmed=True, sigma_m=0.6)]
    if j0 > i0:  # items kept before the change: passing them keeps the answer
        a = Autonomy(s, plan)
        a.step(90.0, vs, [_Building(xy, 25.0, confirmed=False)])
        (made,) = a._speculation.result.commands
        (sent,) = _missions(a.step(90.2, flown_to(FIRST_WAYPOINT_SEQ + j0), confirmed))
        assert sent.current_seq == max(made.current_seq, FIRST_WAYPOINT_SEQ + j0) > made.current_seq
        assert sent.waypoints is made.waypoints and a.mission is made.waypoints
    b = Autonomy(s, plan)
    b.step(90.0, vs, [_Building(xy, 25.0, confirmed=False)])
    assert b._adopted(b._speculation, 90.2, flown_to(vs.mission_seq - 1), confirmed)[2] == \
        "stale: the answer changes an item passed since"  # the autopilot flies an item before it


def _answer_changing_the_item_flown(s, plan, ahead_m=250.0, frac=0.3):
    """(autonomy with its answer made ahead, the vehicle then, the building's xy, i): a building
    ``ahead_m`` along the tour from an aircraft ``frac`` of the way along the leg to mission[i],
    whose answer changes mission[i] itself (the first such leg of the tour)."""
    a0 = Autonomy(s, plan)
    pts_all = np.array([w.pos_enu_m for w in a0.mission])
    for i in range(a0.entry_seq - FIRST_WAYPOINT_SEQ + 2, len(a0.mission) - 4):
        if a0.mission[i].milestone is not None:
            continue
        d = pts_all[i] - pts_all[i - 1]
        pos = pts_all[i - 1] + frac * d
        pts = np.vstack([pos, pts_all[i:]])
        seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
        cum = np.concatenate([[0.0], np.cumsum(seg)])
        k = int(np.searchsorted(cum, ahead_m))
        xy = (pts[k - 1] + (ahead_m - cum[k - 1]) * (pts[k] - pts[k - 1]) / seg[k - 1])[:2]
        vs = VehicleState(90.0, pos, 30.0 * d / np.linalg.norm(d), 30.0, FIRST_WAYPOINT_SEQ + i,
                          wind_enu_mps=s.wind.velocity_enu_mps)
        a = Autonomy(s, plan)
        a.step(90.0, vs, [_Building(xy, 25.0, confirmed=False)])
        if a._speculation is None or not a._speculation.result.commands:
            continue
        (cmd,) = a._speculation.result.commands
        if cmd.current_seq == vs.mission_seq and cmd.waypoints[i].pos_enu_m.tolist() != a.mission[i].pos_enu_m.tolist():
            return a, vs, xy, i
    raise AssertionError("no leg of the tour fits")


def test_an_answer_that_changed_items_passed_since_is_set_current_at_its_first_item_ahead(parts):
    """The answer (made 250 m short of the building) changed the item the aircraft flew to, and
    the aircraft has passed that item since (a turn polygon's points lie 20-30 m apart): it is
    sent as made, set current at its first item ahead of the aircraft, its predicted flight
    judged from the leg ArduPlane flies then (from the item flown to).  With the aircraft beyond
    every item up to the answer's dodge point or first milestone, it is decided anew (it would
    turn the aircraft round); so it is when a milestone was passed, or one of the answer's items
    before the item flown would count visited."""
    s, plan = parts
    a, vs, xy, i = _answer_changing_the_item_flown(s, plan)
    confirmed = [_Building(xy, 25.0, confirmed=True, sigma_m=0.6)]
    (made,) = a._speculation.result.commands
    w0, w1 = a.mission[i].pos_enu_m, a.mission[i + 1].pos_enu_m
    u = (w1 - w0) / np.linalg.norm(w1 - w0)

    def at(seq, pos, vel=30.0 * u):
        return VehicleState(90.2, np.asarray(pos, float), vel, 30.0, seq, wind_enu_mps=vs.wind_enu_mps)

    now = at(FIRST_WAYPOINT_SEQ + i + 1, w0 + 3.0 * u)  # just past the item flown then
    res = a.step(90.2, now, confirmed)
    (sent,) = _missions(res)
    assert sent.waypoints is made.waypoints and a.mission is made.waypoints
    k = sent.current_seq - FIRST_WAYPOINT_SEQ
    ahead = [(w.pos_enu_m[:2] - now.pos_enu_m[:2]) @ now.vel_enu_mps[:2] > 0 for w in made.waypoints]
    assert k >= i and ahead[k] and not any(ahead[i:k])  # its first item ahead, from the one changed
    assert all(w.milestone is None and w.role != "dodge" for w in made.waypoints[i:k])
    assert "passed since: set current at its first item ahead" in res.decisions[0].reason
    origin = a._origin[1]  # ArduPlane's leg: from the item it flew to, or from here once past the new one
    assert a._origin[0] == sent.current_seq
    assert np.allclose(origin, w1) or np.allclose(origin, now.pos_enu_m)

    # Beyond every item up to its dodge point or first milestone: decided anew.
    b, vs_b, _, _ = _answer_changing_the_item_flown(s, plan)
    stop = next(j for j, w in enumerate(made.waypoints) if j >= i and (w.milestone is not None or w.role == "dodge"))
    on = made.waypoints[stop].pos_enu_m - made.waypoints[i].pos_enu_m
    on = on / np.linalg.norm(on) if stop > i else u  # on along the answer, 60 m past that item
    beyond = at(FIRST_WAYPOINT_SEQ + i + 1, made.waypoints[stop].pos_enu_m + 60.0 * on, 30.0 * on)
    why = b._adopted(b._speculation, 90.2, beyond, confirmed)[2]
    role = "milestone" if made.waypoints[stop].milestone is not None else made.waypoints[stop].role
    assert why == f"stale: the answer changes an item passed since (its {role} item {stop} is not ahead)"

    # Milestones: one passed among the items the answer changed; one of the answer's own items
    # before the item flown.
    c = Autonomy(s, plan)
    m_old = next(j for j in range(i, len(c.mission)) if c.mission[j].milestone is not None)
    assert c._rebase(at(FIRST_WAYPOINT_SEQ + m_old + 1, now.pos_enu_m), made, i) == "a milestone passed"
    m_new = next(j for j in range(k, len(made.waypoints)) if made.waypoints[j].milestone is not None)
    c.mission = tuple(dataclasses.replace(w, milestone=None) for w in c.mission)  # none passed
    assert c._rebase(at(FIRST_WAYPOINT_SEQ + m_new + 1, now.pos_enu_m), made, i) == "a milestone before the item flown"


def test_an_answer_that_gives_up_milestones_the_confirmed_building_leaves_is_sent_and_they_are_kept(parts):
    """Answered for the larger building, milestones were given up: one within its node clearance,
    one far from it (a route search that dropped it, as in Monte Carlo 1008, where the decision
    anew kept it: 2.9 points of coverage).  The building confirmed a sigma smaller leaves both
    safe.  Deciding anew would cost a global amendment while the aircraft flies on at the
    building; it is sent at once, both kept to be taken back after the cooldown, not counted
    unsafe.  One unsafe for another building found stays given up."""
    import dataclasses

    from autonomy.planner import node_clearance_m

    s, plan = parts
    need = node_clearance_m(s)
    a = Autonomy(s, plan)
    vs, xy = _building_far_ahead(a, s)
    confirmed = [_Building(xy, 25.0, confirmed=True, sigma_m=0.6)]
    grown = 25.0 + a.params.track_radius_margin_sigmas * 0.6  # the building confirmed, as the world holds it
    dist = {m: float(np.hypot(*(plan.all_milestones_m[m, :2] - xy))) for m in a.milestone_ids}
    a.step(90.0, vs, [_Building(xy, 25.0, confirmed=False)])
    spec = a._speculation
    left = sorted((m for m in a.milestone_ids if m not in spec.shadow.unsafe), key=dist.get)
    near = next(m for m in left if dist[m] >= grown + need + 2.0)
    far, other = left[-1], left[-2]
    # The building answered this much larger: the near milestone 1 m inside its node clearance.
    big = dataclasses.replace(spec.cylinder, radius_m=dist[near] - need + 1.0)
    a._speculation = spec = dataclasses.replace(spec, cylinder=big)
    spec.shadow._found["B1"] = big
    # Another building found on a milestone: unsafe whatever this one is.
    spec.shadow._found["B2"] = dataclasses.replace(big, center_enu_m=plan.all_milestones_m[other, :2].copy(),
                                                    radius_m=20.0, name="track-B2")
    spec.shadow.unsafe.update({near, far, other})  # as if the answer had given them up
    res = a.step(90.2, vs, confirmed)
    (sent,) = _missions(res)
    assert sent.waypoints is spec.shadow.mission and a.mission is sent.waypoints
    assert a._recoverable == {near, far} and not {near, far} & a.unsafe and other in a.unsafe
    assert (f"milestones {sorted([near, far])}, given up for the building answered, are safe for the one confirmed"
            in res.decisions[0].reason)


def _without_milestone(s, plan):
    """(autonomy, vehicle state, milestone): the aircraft on the survey, a milestone ahead taken out
    of its mission and kept to be taken back, as an answer sent at confirmation leaves it."""
    a = Autonomy(s, plan)
    vs, _ = _building_far_ahead(a, s)
    i = vs.mission_seq - FIRST_WAYPOINT_SEQ
    ahead = [j for j in range(i + 2, len(a.mission) - 2) if a.mission[j].milestone is not None]
    j = ahead[len(ahead) // 2]
    m = a.mission[j].milestone
    a.mission = a.mission[:j] + a.mission[j + 1:]
    a._recoverable = {m}
    return a, vs, m


def test_a_milestone_kept_to_be_taken_back_is_amended_back_into_the_tour_after_the_cooldown(parts):
    """Within the cooldown after the answer nothing happens, nor while a building is being
    sighted; after it, with no conflict predicted, one global amendment takes the milestone back
    into the tour, keeping every other milestone."""
    s, plan = parts
    a, vs, m = _without_milestone(s, plan)
    a._last_change_s = 89.5
    assert a.step(90.0, vs, []).commands == () and a._recoverable == {m}
    before = {w.milestone for w in a.mission[vs.mission_seq - FIRST_WAYPOINT_SEQ:] if w.milestone is not None}
    later = VehicleState(91.0, vs.pos_enu_m, vs.vel_enu_mps, vs.airspeed_mps, vs.mission_seq, wind_enu_mps=vs.wind_enu_mps)
    # A building being sighted far off (a tentative track) is news: the search waits for it.
    off = _Building(vs.pos_enu_m[:2] + np.array([2000.0, 2000.0]), 20.0, confirmed=False, ident="far")
    assert a.step(90.9, later, [off]).decisions == () and a._recoverable == {m}
    res = a.step(91.0, later, [])
    (cmd,) = _missions(res)
    d = res.decisions[0]
    assert d.kind == "global" and f"milestones [{m}]" in d.reason and "take them back" in d.reason
    after = {w.milestone for w in cmd.waypoints[cmd.current_seq - FIRST_WAYPOINT_SEQ:] if w.milestone is not None}
    assert after == before | {m}
    assert not a._recoverable and m not in a.unsafe


def test_a_milestone_that_cannot_be_taken_back_is_tried_again_then_counts_unsafe(parts, monkeypatch):
    """The amendment fails (no route): the current mission stays, and the next conflict does not
    wait out a cooldown for it (it answered none).  It is tried again 2 and 4 cooldowns later (beside
    the building the aircraft often reaches no roadmap node at first), not in between; after the
    third failure the milestone counts unsafe (the tour can complete), as the answer counted it.
    Waiting for a real amendment's failure it is not tried; once the tour returns it counts unsafe."""
    import autonomy.core as core
    from autonomy.errors import PlanningError

    s, plan = parts
    a, vs, m = _without_milestone(s, plan)
    tries = []

    def no_route(*args, **kwargs):
        tries.append(args)
        raise PlanningError("no route (test)")

    monkeypatch.setattr(core, "replan_route", no_route)
    mission = a.mission

    def at(t):
        return VehicleState(t, vs.pos_enu_m, vs.vel_enu_mps, vs.airspeed_mps, vs.mission_seq, wind_enu_mps=vs.wind_enu_mps)

    res = a.step(90.0, at(90.0), [])
    assert _missions(res) == [] and a.mission is mission and tries
    assert "amendment failed (no route (test))" in res.decisions[0].reason
    assert m not in a.unsafe and a._recoverable == {m}
    assert (a._amend_retry_s, a._amend_failures_in_row, a._last_change_s) == (-np.inf, 0, -np.inf)
    n = len(tries)
    wait = a.params.cooldown_s
    t2, t3 = 90.0 + 2 * wait, 90.0 + 6 * wait  # 2 and 4 cooldowns after the failures
    assert a.step(t2 - 0.1, at(t2 - 0.1), []).decisions == () and len(tries) == n
    assert "amendment failed" in a.step(t2, at(t2), []).decisions[0].reason and len(tries) > n
    assert a.step(t3 - 0.1, at(t3 - 0.1), []).decisions == () and m not in a.unsafe
    res = a.step(t3, at(t3), [])
    assert m in a.unsafe and not a._recoverable
    assert "not taken back (3 amendments failed), counted unsafe" in res.decisions[-1].reason
    assert a.step(t3 + 5.0, at(t3 + 5.0), []).decisions == ()

    b, vs, m = _without_milestone(s, plan)
    b._amend_retry_s = 90.5  # a real amendment failed moments ago
    n = len(tries)
    assert b.step(90.0, vs, []).decisions == () and len(tries) == n and b._recoverable == {m}
    b.returning = True
    res = b.step(90.6, at(90.6), [])
    assert m in b.unsafe and "not taken back (the tour is returning)" in res.decisions[0].reason and len(tries) == n


def test_an_answer_gone_stale_while_the_track_is_tentative_is_made_again(parts):
    """An item the answer changes passed before the track is confirmed is found at once (not only
    at confirmation), and an answer gone stale while the track is still tentative is made again
    from the state of that step (here: grown too old)."""
    from autonomy.core import _same_waypoint

    s, plan = parts
    a = Autonomy(s, plan)
    vs, xy = _building_far_ahead(a, s)
    tentative = [_Building(xy, 25.0, confirmed=False)]
    a.step(90.0, vs, tentative)
    (cmd,) = a._speculation.result.commands
    i0 = vs.mission_seq - FIRST_WAYPOINT_SEQ
    j0 = next(j for j in range(i0, len(cmd.waypoints)) if not _same_waypoint(cmd.waypoints, a.mission, j))
    later = VehicleState(vs.t_s, vs.pos_enu_m, vs.vel_enu_mps, vs.airspeed_mps, FIRST_WAYPOINT_SEQ + j0 + 1,
                         wind_enu_mps=vs.wind_enu_mps)
    assert a._adopted(a._speculation, 90.1, later, tentative)[:2] == (None, False)

    t_old = 90.0 + a.params.speculation_max_age_s + 0.1
    assert a.step(t_old, vs, tentative).commands == ()
    assert a._speculation is not None and a._speculation.made_s == t_old


def test_a_building_found_before_and_coasting_now_is_no_news(parts, monkeypatch):
    """A building found earlier, out of view now: its track coasts and its sigma grows (the
    constant-velocity model's velocity uncertainty; a building has none).  That is no news: the
    world keeps the cylinder of its last update, and the answer made ahead for a new building is
    sent at its confirmation (bench daemon at 1x: 16 of 50 answers decided anew as "another
    building found", the last sample's building coasting).  Seen again, larger, it is news."""
    s, plan = parts
    a = Autonomy(s, plan)
    vs, xy = _building_far_ahead(a, s)
    old_xy = np.asarray(xy) + np.array([0.0, 900.0])
    a._ingest(85.0, [_Building(old_xy, 10.0, confirmed=True, sigma_m=0.6, ident="B0")])
    found = a._found["B0"]
    coasting = [_Building(old_xy, 10.0, confirmed=True, sigma_m=s_m, ident="B0", misses=m)
                for s_m, m in ((2.2, 10), (3.2, 15), (4.1, 20))]
    a.step(90.0, vs, [coasting[0], _Building(xy, 25.0, confirmed=False)])
    a.step(90.1, vs, [coasting[1], _Building(xy, 25.0, confirmed=False, sigma_m=0.8)])
    calls = _counting_steps(monkeypatch)
    res = a.step(90.2, vs, [coasting[2], _Building(xy, 25.0, confirmed=True, sigma_m=0.6)])
    assert calls == [] and "ahead" in res.decisions[0].reason  # sent as made
    assert a._found["B0"].radius_m == found.radius_m == pytest.approx(10.0 + 2.0 * 0.6)
    seen_again = _Building(old_xy, 12.0, confirmed=True, sigma_m=0.6, ident="B0")
    assert a._building_news([seen_again]) and a._ingest(95.0, [seen_again])
    assert a._found["B0"].radius_m == pytest.approx(12.0 + 2.0 * 0.6)


def test_an_answer_dropped_by_a_change_of_state_is_made_again_for_its_tentative_track(parts):
    """A refused mission (or any command or decision of the step) drops the answer made ahead; the
    track, still tentative with the same estimate, is answered again at the next step, not left
    to be decided only at its confirmation."""
    s, plan = parts
    a = Autonomy(s, plan)
    vs, xy = _building_far_ahead(a, s)
    a.step(90.0, vs, [_Building(xy, 25.0, confirmed=False)])
    first = a._speculation
    assert first is not None
    a.mission_rejected()
    assert a._speculation is None and "B1" not in a._speculated
    a.step(90.1, vs, [_Building(xy, 25.0, confirmed=False)])
    assert a._speculation is not None and a._speculation is not first
