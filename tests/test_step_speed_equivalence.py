"""Speed rewrites inside Autonomy.step give the numbers of the code they replaced, bit for bit."""

import numpy as np
import pytest

from autonomy.local import MovingObstacle, _sigma_h_m


def test_batched_sigma_equals_the_per_obstacle_sigma():
    rng = np.random.default_rng(7)
    t = np.concatenate([[-0.5, 0.0], np.sort(rng.uniform(0.0, 25.0, 240))])
    for n in (1, 3, 20):
        moving = []
        for k in range(n):
            a = rng.normal(size=(3, 3)) * rng.uniform(0.0, 3.0)
            cov = a @ a.T if k % 4 else np.zeros((3, 3))  # some tracks without a covariance
            if k % 5 == 1:
                cov[0, 1] += 0.3  # not quite symmetric, as a filter's covariance can be
            moving.append(MovingObstacle(rng.normal(size=3), rng.normal(size=3), 10.0, cov, k))
        want = np.stack([m.sigma_h_m(t) for m in moving], axis=1)
        assert np.array_equal(_sigma_h_m(moving, t), want)


def _plain_conflicts(t, pts, idx, static, moving, buffer_m, ids):
    """conflicts_on_track as it was before far obstacles were left out (the plain form)."""
    from autonomy.local import K_SIGMA, _collect

    out = []
    if static.count and len(t):
        d = static.signed_distance_each_m(pts)
        _collect(out, d, d, buffer_m, t, pts, idx, list(ids), "static")
    if moving and len(t):
        pos = np.array([m.pos_m for m in moving], float)
        vel = np.array([m.vel_mps for m in moving], float)
        rad = np.array([m.radius_m for m in moving], float)
        sig = np.stack([m.sigma_h_m(t) for m in moving], axis=1)
        centres = pos[None] + t[:, None, None] * vel[None]
        d = np.linalg.norm(pts[:, None, :] - centres, axis=-1) - rad
        _collect(out, d - K_SIGMA * sig, d, buffer_m, t, pts, idx, [m.id for m in moving], "dynamic")
    return tuple(sorted(out, key=lambda c: c.t_s))


def test_conflicts_with_far_obstacles_left_out_equal_the_plain_form():
    from autonomy.local import conflicts_on_track
    from autonomy.world import ObstacleSet

    rng = np.random.default_rng(11)
    for case in range(200):
        n = int(rng.integers(2, 250))
        t = np.arange(n) * 0.1
        heading = rng.uniform(-np.pi, np.pi)
        turn = rng.uniform(-0.3, 0.3)
        psi = heading + turn * t
        step = 30.0 * 0.1 * np.column_stack([np.cos(psi), np.sin(psi), rng.uniform(-0.1, 0.1, n)])
        pts = np.cumsum(step, axis=0) + np.array([0.0, 0.0, 150.0])
        idx = (np.arange(n) // 40).astype(int)
        spread = float(rng.choice([100.0, 400.0, 1500.0]))
        nc, ns = int(rng.integers(0, 12)), int(rng.integers(0, 3))
        static = ObstacleSet(rng.uniform(-spread, spread, (nc, 2)), rng.uniform(5.0, 60.0, nc),
                             rng.uniform(50.0, 400.0, nc), rng.uniform(-spread, spread, (ns, 3)) + [0, 0, 150],
                             rng.uniform(5.0, 40.0, ns))
        ids = [f"s{k}" for k in range(nc + ns)]
        moving = []
        for k in range(int(rng.integers(0, 12))):
            a = rng.normal(size=(3, 3)) * rng.uniform(0.0, 4.0)
            moving.append(MovingObstacle(rng.uniform(-spread, spread, 3) + [0, 0, 150], rng.normal(0, 12, 3),
                                         float(rng.uniform(5.0, 30.0)), a @ a.T if k % 3 else np.zeros((3, 3)), f"m{k}"))
        buf = float(rng.uniform(0.0, 20.0))
        got = conflicts_on_track(t, pts, idx, static, moving, buf, static_ids=ids)
        want = _plain_conflicts(t, pts, idx, static, moving, buf, ids)
        assert len(got) == len(want), case
        for g, w in zip(got, want):
            assert g.obstacle_id == w.obstacle_id and g.kind == w.kind and g.path_index == w.path_index
            assert (g.t_s, g.t_closest_s, g.miss_distance_m) == (w.t_s, w.t_closest_s, w.miss_distance_m)
            assert np.array_equal(g.point_m, w.point_m)


def _plain_bridge(world, scenario, start_m, heading_rad, goal_m, *, run_in_m):
    """dubins_bridge_m as it was before its candidates were checked shortest first (the plain form)."""
    import math

    from autonomy.planner import _BRIDGE_GOAL_HEADINGS, _local_turns_ok, dubins_polyline_m
    from autonomy.prm import max_edge_angle_rad

    r_arc = scenario.uav.min_turn_radius_m * 1.05
    best, best_len = None, math.inf
    for j in range(_BRIDGE_GOAL_HEADINGS):
        h = 2.0 * math.pi * j / _BRIDGE_GOAL_HEADINGS
        pre = goal_m[:2] - run_in_m * np.array([math.cos(h), math.sin(h)])
        mid = dubins_polyline_m((float(start_m[0]), float(start_m[1]), heading_rad), (float(pre[0]), float(pre[1]), h), r_arc)
        xy = np.vstack([start_m[:2], mid, [pre] if run_in_m > 1e-6 else np.zeros((0, 2)), goal_m[:2]])
        xy = xy[np.concatenate([[True], np.linalg.norm(np.diff(xy, axis=0), axis=1) > 1e-6])]
        if len(xy) < 2:
            continue
        seg = np.linalg.norm(np.diff(xy, axis=0), axis=1)
        length = float(seg.sum())
        if length >= best_len:
            continue
        s = np.concatenate([[0.0], np.cumsum(seg)]) / max(length, 1e-9)
        pts = np.column_stack([xy, start_m[2] + s * (goal_m[2] - start_m[2])])
        if abs(goal_m[2] - start_m[2]) / max(length, 1e-9) > math.tan(max_edge_angle_rad(scenario.uav)):
            continue
        a, b = pts[:-1], pts[1:]
        if not np.all(world.segment_inside(a, b)):
            continue
        if np.min(world.segment_clearance_m(a, b)) < scenario.planner.planning_clearance_m:
            continue
        if not all(_local_turns_ok(pts, i, i + 1, world, scenario) for i in range(1, len(pts) - 1)):
            continue
        best, best_len = pts[1:], length
    return best


def test_bridge_checked_shortest_first_equals_the_plain_bridge():
    """The bridge's candidates checked shortest first, containment in one call, give the bridge the
    plain loop over all arrival headings gave, bit for bit: found ones and missing ones alike."""
    import math

    from autonomy.planner import dubins_bridge_m
    from autonomy.scenario import builtin_scenario_path, load_scenario
    from autonomy.world import World

    rng = np.random.default_rng(11)
    found = missing = 0
    for name in ("dtu-paper", "wide-834x577"):
        s = load_scenario(builtin_scenario_path(name))
        world = World.known_from(s)
        poly = s.fence.polygon_enu_m
        lo, hi = poly.min(axis=0), poly.max(axis=0)
        for _ in range(150):
            a = np.append(rng.uniform(lo, hi), rng.uniform(s.fence.min_alt_m, s.fence.max_alt_m))
            b = np.append(rng.uniform(lo, hi), a[2] + rng.uniform(-20.0, 20.0))
            heading = rng.uniform(-math.pi, math.pi)
            run_in = float(rng.choice([0.0, s.uav.min_turn_radius_m]))
            got = dubins_bridge_m(world, s, a, heading, b, run_in_m=run_in)
            want = _plain_bridge(world, s, a, heading, b, run_in_m=run_in)
            assert (got is None) == (want is None)
            if want is not None:
                assert np.array_equal(got, want)
                found += 1
            else:
                missing += 1
    assert found >= 30 and missing >= 30, (found, missing)  # both outcomes exercised


@pytest.mark.parametrize("k, f, xy, tries_flights", [
    (6, 0.2, (104.00751256793245, 155.72176040963384), (5, 3)),
    (6, 0.8, (114.36854155126534, 144.42086418251105), (3, 2)),
])
def test_an_amendment_predicts_a_repeated_try_once_and_decides_the_same(k, f, xy, tries_flights):
    """A try whose growth or inset changed nothing in the route flies the same: its predicted flight
    is taken from the try before (core._amendment_flights).  The latency replica's dtu-paper case
    (leg 6 at 20% and 80%, a 15 m building 250 m ahead) make 5 tries with 3 distinct missions (and
    fail) and 3 with 2; the step's decisions (the reason why included) and commands equal those of
    a step that predicts every try.
    The 160 Monte Carlo and validation flights are the same either way (measured)."""
    import autonomy.core as core
    from autonomy.core import FIRST_WAYPOINT_SEQ, Autonomy, VehicleState
    from autonomy.mdp import configure
    from autonomy.scenario import builtin_scenario_path, load_scenario
    from sensors.tracker import Track
    from sitl.simulate import plan_for

    s, arbiter, params = configure(load_scenario(builtin_scenario_path("dtu-paper")), tune_planner=True)
    plan = plan_for(s)

    def step(monkey=None):
        au = Autonomy(s, plan, arbiter, params=params)
        mission = au.mission
        au.visited.update(w.milestone for w in mission[:k] if w.milestone is not None)
        a, b = mission[k - 1].pos_enu_m, mission[k].pos_enu_m
        d = b - a
        hd = d[:2] / np.linalg.norm(d[:2])
        vel = np.array([hd[0], hd[1], 0.0]) * s.uav.cruise_speed_mps
        v = VehicleState(t_s=100.0, pos_enu_m=a + f * d, vel_enu_mps=vel, airspeed_mps=s.uav.cruise_speed_mps,
                         mission_seq=FIRST_WAYPOINT_SEQ + k)
        trk = Track("b1", "cylinder", np.array([xy[0], xy[1], 0.0]), np.zeros(3), np.eye(3) / 3.0, 15.0, 400.0,
                    age_s=0.2, last_update_s=100.0, hits=3, misses=0, confirmed=True, static=True, stamp_s=100.0,
                    vel_cov=np.zeros((3, 3)))
        calls, tries = [], []
        real_flight, real_route = Autonomy._amendment_flight, core.replan_route

        def counted_flight(self, *args, **kw):
            calls.append(1)
            return real_flight(self, *args, **kw)

        def counted_route(*args, **kw):
            tries.append(1)
            return real_route(*args, **kw)

        Autonomy._amendment_flight, core.replan_route = counted_flight, counted_route
        saved = core._amendment_flights
        if monkey is not None:
            core._amendment_flights = monkey
        try:
            r = au.step(100.0, v, [trk])
        finally:
            Autonomy._amendment_flight, core.replan_route, core._amendment_flights = real_flight, real_route, saved
        return r, len(tries), len(calls)

    def every_try(autonomy, vehicle, i, world, hold_s, both_ways):
        return lambda new, hold=None: autonomy._amendment_flight(vehicle, i, new, world, hold_s, both_ways, hold)

    once, tries, flights = step()
    each, tries2, flights2 = step(every_try)
    assert (tries, flights) == tries_flights and (tries2, flights2) == (tries, tries)
    assert [(d.action, d.reason, d.kind) for d in once.decisions] == [(d.action, d.reason, d.kind) for d in each.decisions]
    assert once.decisions[0].detail.get("amendment_failed") == each.decisions[0].detail.get("amendment_failed")
    assert len(once.commands) == len(each.commands)
    for a, b in zip(once.commands, each.commands):
        assert (a.current_seq, a.replace_from_seq) == (b.current_seq, b.replace_from_seq)
        assert [(w.pos_enu_m.tolist(), w.role, w.milestone) for w in a.waypoints] == \
               [(w.pos_enu_m.tolist(), w.role, w.milestone) for w in b.waypoints]


def test_the_amendment_flight_memo_tells_missions_apart_by_every_point_and_the_hold():
    """core._amendment_flights predicts again for a mission that differs from one before in any
    waypoint's position or role from the current index on, or in the hold flown, and only then."""
    import autonomy.core as core
    from autonomy.core import MissionWaypoint

    calls = []

    class Stub:
        def _amendment_flight(self, vehicle, i, new, world, hold_s, both_ways, hold=None):
            calls.append(new)
            return len(calls)

    def mission(*xs, roles=None):
        roles = roles or ["path"] * len(xs)
        return tuple(MissionWaypoint(np.array([x, 0.0, 180.0]), r, None) for x, r in zip(xs, roles))

    class Hold:
        def __init__(self, p):
            self.loiter_param_m = p

    flight = core._amendment_flights(Stub(), None, 1, None, None, False)
    a = flight(mission(0.0, 10.0, 20.0))
    assert flight(mission(0.0, 10.0, 20.0)) == a  # equal values, other objects: once
    assert flight(mission(5.0, 10.0, 20.0)) == a  # before the current index: not flown
    assert flight(mission(0.0, 10.0, 20.0 + 1e-9)) != a
    assert flight(mission(0.0, 10.0, 20.0, roles=["path", "path", "hold"])) != a
    assert flight(mission(0.0, 10.0, 20.0, 30.0)) != a
    h = flight(mission(0.0, 10.0, 20.0), Hold(60.0))
    assert h != a and flight(mission(0.0, 10.0, 20.0), Hold(-60.0)) != h and flight(mission(0.0, 10.0, 20.0), Hold(60.0)) == h
    assert len(calls) == 6
