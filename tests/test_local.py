"""Local planner: conflict detection, static and dynamic dodge points.

Shared invariant (static): the polyline start -> dodge points -> target passes
autonomy.validate.check_path against a world holding every obstacle, and an
independent brute-force sampling of its segments and fillet arcs at R_min
keeps >= d_buff.  Dynamic: a point mass flying the points at 30 m/s, turning
at R_min, against the obstacle at constant velocity, keeps >= d_buff.
"""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from autonomy.errors import InfeasibleDodgeError
from autonomy.local import (
    Conflict,
    MovingObstacle,
    detect_conflicts,
    dodge,
    plan_dynamic_dodge,
    plan_static_dodge,
    tangent_points_m,
)
from autonomy.scenario import Cylinder, Fence, builtin_scenario_path, load_scenario
from autonomy.validate import check_path, fillet_arcs_m
from autonomy.world import ObstacleSet, World

UAV = load_scenario(builtin_scenario_path("dtu-paper")).uav  # R_min 42.8 m at 30 m/s
D_BUFF = 3.0
BIG = 5000.0
FENCE = Fence(np.array([[-BIG, -BIG], [BIG, -BIG], [BIG, BIG], [-BIG, BIG]]), (), 60.0, 300.0)


def world_of(*cylinders) -> World:
    return World(FENCE, ObstacleSet.from_obstacles(cylinders))


def assert_dodge_valid(start, result, target, world, d_buff=D_BUFF):
    poly = np.vstack([start, result.points_m, target])
    v = check_path(poly, world, UAV, d_buff)
    assert not v, "; ".join(map(str, v))
    # Independent brute force: dense samples of every segment and of every fillet arc.
    samples = []
    for a, b in zip(poly[:-1], poly[1:]):
        t = np.linspace(0.0, 1.0, max(2, int(np.linalg.norm(b - a) / 0.5) + 1))[:, None]
        samples.append(a + t * (b - a))
    for _, arc, _ in fillet_arcs_m(poly, UAV.min_turn_radius_m, max_step_rad=0.01):
        samples.append(arc)
    s = np.vstack(samples)
    assert world.clearance_m(s).min() >= d_buff - 0.02
    assert world.inside(s).all()


# -- tangent geometry -----------------------------------------------------------------------


@settings(max_examples=200, deadline=None)
@given(
    px=st.floats(-500, 500), py=st.floats(-500, 500),
    cx=st.floats(-500, 500), cy=st.floats(-500, 500), r=st.floats(1.0, 200.0),
)
def test_tangent_points_on_circle_perpendicular_both_sides(px, py, cx, cy, r):
    p, c = np.array([px, py]), np.array([cx, cy])
    assume(np.linalg.norm(p - c) > r * 1.001)
    t = tangent_points_m(p, c, r)
    assert t.shape == (2, 2)
    for k in range(2):
        assert np.linalg.norm(t[k] - c) == pytest.approx(r, rel=1e-9, abs=1e-7)
        # The tangent segment is perpendicular to the radius at the tangent point.
        u, v = t[k] - p, t[k] - c
        assert abs(u @ v) <= 1e-7 * max(1.0, np.linalg.norm(u) * np.linalg.norm(v))
    # Row 0 left of the ray p -> c, row 1 right (two distinct sides).
    ray = c - p
    cross = [ray[0] * (t[k] - p)[1] - ray[1] * (t[k] - p)[0] for k in range(2)]
    assert cross[0] > 0 > cross[1]


def test_tangent_points_vertical_line_and_on_circle():
    # p straight south of c: the paper's slopes are infinite / 0 here.
    t = tangent_points_m(np.array([0.0, -100.0]), np.array([0.0, 0.0]), 50.0)
    assert np.allclose(np.abs(t[:, 0]), 50.0 * math.sqrt(3) / 2)
    assert t[0, 0] < 0 < t[1, 0]  # ray points north: left is west
    # A point on the circle is its own double tangent point.
    t = tangent_points_m(np.array([50.0, 0.0]), np.array([0.0, 0.0]), 50.0)
    assert np.allclose(t, [[50.0, 0.0], [50.0, 0.0]])


def test_paper_appendix_slopes_are_not_tangent():
    """The paper's quadratic (appendix) has the wrong sign: its roots are not tangent slopes; ours are."""
    p, c, r = np.array([-80.0, -120.0]), np.array([10.0, 5.0]), 40.0
    X, Y = p - c
    root = r * math.sqrt(X * X + Y * Y - r * r)
    paper = [(X * Y + s * root) / (r * r - X * X) for s in (+1, -1)]
    correct = [(X * Y + s * root) / (X * X - r * r) for s in (+1, -1)]

    def line_distance(m):  # distance from c to the line of slope m through p
        return abs(m * X - Y) / math.sqrt(1 + m * m)

    assert all(line_distance(m) == pytest.approx(r) for m in correct)
    assert not any(line_distance(m) == pytest.approx(r, rel=1e-3) for m in paper)
    ours = tangent_points_m(p, c, r)
    slopes = sorted((t[1] - p[1]) / (t[0] - p[0]) for t in ours)
    assert np.allclose(slopes, sorted(correct))


# -- static dodge ---------------------------------------------------------------------------

START = np.array([0.0, 0.0, 180.0])


def test_static_dodge_north_south_aligned():
    cyl = Cylinder(np.array([0.0, 250.0]), 30.0, 400.0)
    target = np.array([0.0, 500.0, 180.0])
    r = plan_static_dodge(START, math.pi / 2, target, cyl, d_buff_m=D_BUFF, uav=UAV, world=world_of(cyl))
    assert r.status == "ok" and r.kind == "yaw" and len(r.points_m) >= 1
    assert np.all(np.isfinite(r.points_m))
    assert_dodge_valid(START, r, target, world_of(cyl))
    # Symmetric geometry: the dodge passes abeam at the obstacle's latitude.
    assert r.points_m[0, 1] == pytest.approx(250.0, abs=1e-6)


@settings(max_examples=60, deadline=None)
@given(
    ox=st.floats(-60, 60), oy=st.floats(150, 350), r_obst=st.floats(5.0, 60.0),
    tx=st.floats(-200, 200), ty=st.floats(450, 800), tz=st.floats(150, 210), head=st.floats(-0.5, 0.5),
)
def test_static_dodge_invariant_random(ox, oy, r_obst, tx, ty, tz, head):
    cyl = Cylinder(np.array([ox, oy]), r_obst, 400.0)
    target = np.array([tx, ty, tz])
    w = world_of(cyl)
    try:
        r = plan_static_dodge(START, math.pi / 2 + head, target, cyl, d_buff_m=D_BUFF, uav=UAV, world=w)
    except InfeasibleDodgeError:
        return
    assert_dodge_valid(START, r, target, w)


def test_static_dodge_start_on_tangent_circle():
    # Start exactly R_buff (raised to R_min) east of the centre, target on the far side.
    cyl = Cylinder(np.array([0.0, 0.0]), 30.0, 400.0)
    rb = max(30.0 + D_BUFF, UAV.min_turn_radius_m)
    start = np.array([rb, 0.0, 180.0]) + np.array([0.0, -1e-9, 0.0])
    target = np.array([-rb - 300.0, 10.0, 180.0])
    w = world_of(cyl)
    r = plan_static_dodge(start, math.pi / 2, target, cyl, d_buff_m=D_BUFF, uav=UAV, world=w)
    assert len(r.points_m) >= 1
    assert_dodge_valid(start, r, target, w)


def test_static_dodge_target_inside_buffer_is_typed_error():
    cyl = Cylinder(np.array([0.0, 250.0]), 30.0, 400.0)
    target = np.array([0.0, 250.0 - 31.0, 180.0])  # 1 m off the wall, inside the 3 m buffer
    with pytest.raises(InfeasibleDodgeError, match="inside"):
        plan_static_dodge(START, math.pi / 2, target, cyl, d_buff_m=D_BUFF, uav=UAV, world=world_of(cyl))


def test_static_dodge_clear_line_needs_no_points():
    cyl = Cylinder(np.array([200.0, 250.0]), 30.0, 400.0)
    r = plan_static_dodge(START, math.pi / 2, np.array([0.0, 500.0, 180.0]), cyl, d_buff_m=D_BUFF, uav=UAV)
    assert r.kind == "none" and r.points_m.shape == (0, 3)


def test_static_dodge_two_overlapping_obstacles():
    a = Cylinder(np.array([0.0, 250.0]), 30.0, 400.0)
    b = Cylinder(np.array([-45.0, 265.0]), 30.0, 400.0)  # overlaps a; the west dodge around a alone runs into b
    c = Cylinder(np.array([45.0, 235.0]), 25.0, 400.0)  # and the east one into c
    w = world_of(a, b, c)
    target = np.array([0.0, 600.0, 180.0])
    r = plan_static_dodge(START, math.pi / 2, target, a, d_buff_m=D_BUFF, uav=UAV, world=w)
    assert_dodge_valid(START, r, target, w)
    assert np.abs(r.points_m[:, 0]).max() > 80.0  # it went around the whole cluster


def test_static_dodge_pitch_over_low_building():
    cyl = Cylinder(np.array([0.0, 300.0]), 30.0, 185.0)
    target = np.array([0.0, 600.0, 180.0])
    w = world_of(cyl)
    r = plan_static_dodge(START, math.pi / 2, target, cyl, d_buff_m=D_BUFF, uav=UAV, world=w)
    assert r.kind == "pitch"
    assert np.allclose(r.points_m[:, 2], 185.0 + D_BUFF)
    assert r.delta_angle_rad <= UAV.max_flight_path_angle_rad
    assert_dodge_valid(START, r, target, w)


def test_static_dodge_pitch_blocked_by_ceiling_goes_around():
    cyl = Cylinder(np.array([0.0, 300.0]), 30.0, 298.0)  # top + buffer above the 300 m ceiling
    target = np.array([0.0, 600.0, 180.0])
    w = world_of(cyl)
    r = plan_static_dodge(START, math.pi / 2, target, cyl, d_buff_m=D_BUFF, uav=UAV, world=w)
    assert r.kind == "yaw"
    assert_dodge_valid(START, r, target, w)


def test_static_dodge_infeasible_when_walled_in():
    # Target just behind a huge building, start close in front: no turn at R_min gets round it.
    cyl = Cylinder(np.array([0.0, 100.0]), 400.0, 400.0)
    w = World(Fence(np.array([[-300.0, -600.0], [300.0, -600.0], [300.0, 900.0], [-300.0, 900.0]]), (), 60, 300),
              ObstacleSet.from_obstacles([cyl]))
    with pytest.raises(InfeasibleDodgeError):
        plan_static_dodge(np.array([0.0, -320.0, 180.0]), math.pi / 2, np.array([0.0, 520.0, 180.0]), cyl,
                          d_buff_m=D_BUFF, uav=UAV, world=w)


# -- conflict detection ---------------------------------------------------------------------


def test_detect_static_conflict_ahead_not_behind():
    path = np.array([[0.0, 300.0, 180.0], [300.0, 300.0, 180.0]])
    ahead = Cylinder(np.array([150.0, 300.0]), 20.0, 400.0)  # on the second segment
    behind = Cylinder(np.array([0.0, -100.0]), 20.0, 400.0)
    s = ObstacleSet.from_obstacles([behind, ahead])
    c = detect_conflicts(START, np.array([0.0, 30.0, 0.0]), path, 30.0, s, (), D_BUFF, 30.0)
    assert [x.obstacle_id for x in c] == [1]
    assert c[0].kind == "static" and c[0].path_index == 1
    assert c[0].miss_distance_m < 0  # straight through it
    # First violation where the track comes within 23 m of the axis: 300 m + 127 m flown.
    assert c[0].t_s == pytest.approx((300 + 150 - 23) / 30.0, abs=0.3)


def test_detect_dynamic_head_on_and_sorting():
    path = np.array([[0.0, 1000.0, 180.0]])
    head_on = MovingObstacle(np.array([0.0, 105.0, 180.0]), np.array([0.0, -15.0, 0.0]), 30.0, np.eye(3), id="h")
    later = MovingObstacle(np.array([0.0, 400.0, 180.0]), np.zeros(3), 10.0, np.eye(3), id="l")
    away = MovingObstacle(np.array([0.0, -100.0, 180.0]), np.array([0.0, -20.0, 0.0]), 30.0, np.eye(3), id="a")
    c = detect_conflicts(START, np.array([0.0, 30.0, 0.0]), path, 30.0, ObstacleSet(), [later, head_on, away], D_BUFF, 20.0)
    assert [x.obstacle_id for x in c] == ["h", "l"]
    assert all(isinstance(x, Conflict) and x.kind == "dynamic" for x in c)
    assert c[0].t_closest_s == pytest.approx(105.0 / 45.0, abs=0.25)


def test_detect_dynamic_covariance_inflates():
    # A near miss by 11 m after 3 s: no conflict when well tracked (process noise only), one with a 5 m std.
    path = np.array([[0.0, 1000.0, 180.0]])
    pos = np.array([41.0, 90.0, 180.0])  # 41 m abeam after 3 s - 30 m radius = 11 m surface distance
    tight = MovingObstacle(pos, np.zeros(3), 30.0, np.zeros((3, 3)), id=0)
    loose = MovingObstacle(pos, np.zeros(3), 30.0, np.eye(3) * 25.0, id=0)
    args = (START, np.array([0.0, 30.0, 0.0]), path, 30.0, ObstacleSet())
    assert detect_conflicts(*args, [tight], D_BUFF, 20.0) == ()
    (c,) = detect_conflicts(*args, [loose], D_BUFF, 20.0)
    assert c.miss_distance_m == pytest.approx(11.0, abs=0.01)


# -- dynamic dodge --------------------------------------------------------------------------


def simulate_closest_m(start, heading, speed, points, target, m: MovingObstacle, dt=0.01, t_max=40.0):
    """Closest surface distance of a point mass pursuing the points (turn rate V / R_min) to the moving sphere."""
    p, psi = np.asarray(start, float).copy(), heading
    goals = list(points) + [np.asarray(target, float)]
    k, t, best = 0, 0.0, np.inf
    rate = speed / UAV.min_turn_radius_m
    while t < t_max and k < len(goals):
        d = goals[k] - p
        if np.linalg.norm(d) < 1.0:
            k += 1
            continue
        err = (math.atan2(d[1], d[0]) - psi + math.pi) % (2 * math.pi) - math.pi
        psi += float(np.clip(err, -rate * dt, rate * dt))
        g = float(np.clip(math.atan2(d[2], np.linalg.norm(d[:2])), -UAV.max_descent_angle_rad, UAV.max_flight_path_angle_rad))
        p = p + speed * dt * np.array([math.cos(g) * math.cos(psi), math.cos(g) * math.sin(psi), math.sin(g)])
        t += dt
        best = min(best, float(np.linalg.norm(p - (m.pos_m + m.vel_mps * t))) - m.radius_m)
    assert k == len(goals), "the point mass did not reach the target"
    return best


CASES = {
    # the paper's case: UAV 30 m/s, sphere r 30 m at 15 m/s straight at it from 105 m
    "head_on": (MovingObstacle(np.array([0.0, 105.0, 180.0]), np.array([0.0, -15.0, 0.0]), 30.0, np.eye(3), id="h"),
                np.array([0.0, 700.0, 180.0])),
    "crossing": (MovingObstacle(np.array([-150.0, 150.0, 180.0]), np.array([30.0, 0.0, 0.0]), 25.0, np.eye(3), id="c"),
                 np.array([0.0, 700.0, 180.0])),
    "overtaking": (MovingObstacle(np.array([0.0, 60.0, 180.0]), np.array([0.0, 10.0, 0.0]), 20.0, np.eye(3), id="o"),
                   np.array([0.0, 900.0, 180.0])),
}


@pytest.mark.parametrize("name", sorted(CASES))
def test_dynamic_dodge_clears_in_simulation(name):
    m, target = CASES[name]
    r = plan_dynamic_dodge(START, math.pi / 2, 30.0, target, m, d_buff_m=D_BUFF, uav=UAV, world=world_of(), horizon_s=25.0)
    assert r.status == "ok" and r.kind in ("yaw", "pitch") and len(r.points_m) >= 1
    # Without the dodge the aircraft would hit it; with it, it keeps the buffer.
    assert simulate_closest_m(START, math.pi / 2, 30.0, [], target, m) < D_BUFF
    assert simulate_closest_m(START, math.pi / 2, 30.0, r.points_m, target, m) >= D_BUFF


def test_dynamic_head_on_turns_right_and_keeps_side():
    m, target = CASES["head_on"]
    r = plan_dynamic_dodge(START, math.pi / 2, 30.0, target, m, d_buff_m=D_BUFF, uav=UAV, horizon_s=25.0)
    assert r.kind == "yaw" and r.side == -1 and r.points_m[0, 0] > 0  # right of a north heading is east
    left = plan_dynamic_dodge(START, math.pi / 2, 30.0, target, m, d_buff_m=D_BUFF, uav=UAV, horizon_s=25.0, prefer_side=+1)
    assert left.side == +1 and left.points_m[0, 0] < 0
    assert simulate_closest_m(START, math.pi / 2, 30.0, left.points_m, target, m) >= D_BUFF


def test_dynamic_clear_course_needs_no_points():
    m = MovingObstacle(np.array([300.0, 300.0, 180.0]), np.array([10.0, 0.0, 0.0]), 20.0, np.eye(3))
    r = plan_dynamic_dodge(START, math.pi / 2, 30.0, np.array([0.0, 600.0, 180.0]), m, d_buff_m=D_BUFF, uav=UAV)
    assert r.kind == "none" and len(r.points_m) == 0


def test_dynamic_infeasible_raises():
    # A huge sphere already almost touching the aircraft: nothing within the limits clears it.
    m = MovingObstacle(np.array([0.0, 210.0, 180.0]), np.array([0.0, -25.0, 0.0]), 200.0, np.eye(3))
    w = World(Fence(np.array([[-60.0, -600.0], [60.0, -600.0], [60.0, 900.0], [-60.0, 900.0]]), (), 170, 190),
              ObstacleSet())
    with pytest.raises(InfeasibleDodgeError):
        plan_dynamic_dodge(START, math.pi / 2, 30.0, np.array([0.0, 600.0, 180.0]), m, d_buff_m=D_BUFF, uav=UAV, world=w)


def test_dynamic_pitch_when_yaw_is_fenced():
    # A narrow corridor rules out the turn; a tall band allows climbing over a small slow aircraft.
    m = MovingObstacle(np.array([0.0, 250.0, 180.0]), np.array([0.0, -5.0, 0.0]), 8.0, np.eye(3))
    w = World(Fence(np.array([[-15.0, -600.0], [15.0, -600.0], [15.0, 900.0], [-15.0, 900.0]]), (), 60, 300),
              ObstacleSet())
    target = np.array([0.0, 700.0, 180.0])
    r = plan_dynamic_dodge(START, math.pi / 2, 30.0, target, m, d_buff_m=D_BUFF, uav=UAV, world=w, horizon_s=25.0)
    assert r.kind == "pitch"
    assert simulate_closest_m(START, math.pi / 2, 30.0, r.points_m, target, m) >= D_BUFF


def test_dodge_dispatcher():
    m, target = CASES["head_on"]
    path = target[None]
    cyl = Cylinder(np.array([0.0, 400.0]), 30.0, 400.0)
    static = ObstacleSet.from_obstacles([cyl])
    conflicts = detect_conflicts(START, np.array([0.0, 30.0, 0.0]), path, 30.0, static, [m], D_BUFF, 25.0)
    assert [c.kind for c in conflicts] == ["dynamic", "static"]
    for c in conflicts:
        r = dodge(c, START, math.pi / 2, 30.0, target, static=static, moving=[m], d_buff_m=D_BUFF, uav=UAV, horizon_s=25.0)
        assert r.status == "ok" and len(r.points_m) >= 1
    r = dodge(conflicts[1], START, math.pi / 2, 30.0, target, static=static, moving=[m], d_buff_m=D_BUFF, uav=UAV)
    assert_dodge_valid(START, r, target, world_of(cyl))


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**32 - 1))
def test_deep_inside_points_are_inside_and_that_far_from_the_boundary(seed):
    """World.deep_inside_xy (the amendments' shortcut past segment_inside) says True only for points
    inside the polygon farther than the margin from its boundary, concave polygons included."""
    rng = np.random.default_rng(seed)
    k = int(rng.integers(3, 9))
    ang = np.sort(rng.uniform(0, 2 * math.pi, k))
    rad = rng.uniform(100.0, 600.0, k)  # a star-shaped polygon, often concave
    poly = np.column_stack([rad * np.cos(ang), rad * np.sin(ang)])
    w = World(Fence(poly, (), 60, 300), ObstacleSet.from_obstacles([]))
    xy = rng.uniform(-650.0, 650.0, (400, 2))
    margin = rng.uniform(0.0, 80.0, 400)
    deep = w.deep_inside_xy(xy, margin)
    assert np.all(w.fence.contains_xy(xy[deep]))
    assert np.all(w.fence.distance_to_edge_m(xy[deep]) > margin[deep])


def test_segment_inside_a_degenerate_segment_is_inside_without_an_overflow_warning():
    # A segment of 1e-307 m against a 1.5 km edge: t = u = inf, not a crossing (as the
    # hypothesis dodge test found it); inside, and no RuntimeWarning.
    w = World(Fence(np.array([[-300.0, -600.0], [300.0, -600.0], [300.0, 900.0], [-300.0, 900.0]]), (), 60, 300),
              ObstacleSet.from_obstacles([]))
    a = np.array([[0.0, 20.0, 100.0]])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert w.segment_inside(a, a + np.array([[1e-307, 0.0, 0.0]])).tolist() == [True]
        assert w.segment_inside(a, a + np.array([[400.0, 0.0, 0.0]])).tolist() == [False]
