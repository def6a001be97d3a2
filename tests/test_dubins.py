"""Tests of autonomy.dubins: 2D Dubins words and 3D Dubins-airplane paths.

Geometry is checked from the samples themselves (chord lengths, heading
changes, climb per arc length), and lengths against OMPL (a test-only
dependency: those tests are skipped when ``import ompl`` fails).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from autonomy.dubins import (
    DubinsAirplanePath,
    DubinsPath,
    dubins_airplane,
    dubins_all,
    dubins_length_batch_m,
    dubins_shortest,
    wrap_angle_rad,
)

coord = st.floats(-60.0, 60.0, allow_nan=False)
yaw = st.floats(-7.0, 7.0, allow_nan=False)
alt = st.floats(-80.0, 80.0, allow_nan=False)
radius = st.floats(3.0, 30.0)
gamma = st.floats(0.05, 0.6)
config2 = st.tuples(coord, coord, yaw)
config4 = st.tuples(coord, coord, alt, yaw)
SETTINGS = settings(max_examples=120, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def _angle_diff(a, b):
    return np.abs(wrap_angle_rad(np.asarray(a) - np.asarray(b)))


def _check_chain_geometry(xy_yaw: np.ndarray, ds_h: np.ndarray, radius_m: float):
    """Samples (N, 3) at horizontal arc-length steps ``ds_h`` (N-1,): honest arc lengths,
    curvature radius >= radius_m, heading tangent to the motion."""
    d = np.diff(xy_yaw[:, :2], axis=0)
    chord = np.hypot(d[:, 0], d[:, 1])
    dyaw = _angle_diff(xy_yaw[1:, 2], xy_yaw[:-1, 2])
    # a curve of curvature <= 1/r covering ds has chord in [2r sin(ds/2r), ds]
    assert np.all(chord <= ds_h + 1e-9)
    assert np.all(chord >= 2 * radius_m * np.sin(np.minimum(ds_h / (2 * radius_m), np.pi / 2)) - 1e-7)
    # 1e-8 m: a goal 1e-10 rad off the start's heading at the same point gives a 2e-9 m arc sampled
    # as 1e-9 m (hypothesis, 2026-12-25): float noise a nanometre long, not a tighter turn.
    assert np.all(dyaw * radius_m <= ds_h + 1e-8)
    # the tangent turns by at most ds / r, and the chord direction lies among the tangents; a
    # chord's direction is known only to (position error) / chord: with the 1e-9 m of the checks
    # above, on a 10 um path 1e-4 rad (the solver's feasibility tolerance reaches ends 1e-10 m off)
    moving = chord > 1e-6
    motion = np.arctan2(d[:, 1], d[:, 0])
    assert np.all(_angle_diff(motion[moving], xy_yaw[:-1, 2][moving])
                  <= ds_h[moving] / radius_m + 1e-6 + 1e-9 / chord[moving])


# ---------------------------------------------------------------------------
# 2D
# ---------------------------------------------------------------------------


@pytest.mark.parametrize("bad", [0.0, -1.0, float("nan"), float("inf")])
def test_bad_radius_raises(bad):
    with pytest.raises(ValueError):
        dubins_shortest((0, 0, 0), (10, 0, 0), bad)
    with pytest.raises(ValueError):
        dubins_all((0, 0, 0), (10, 0, 0), bad)
    with pytest.raises(ValueError):
        dubins_airplane((0, 0, 0, 0), (10, 0, 0, 0), bad, 0.2)


def test_non_finite_config_raises():
    with pytest.raises(ValueError):
        dubins_shortest((0, float("nan"), 0), (10, 0, 0), 1.0)
    with pytest.raises(ValueError):
        dubins_airplane((0, 0, 0, 0), (10, 0, 0), 1.0, 0.2)


def test_coincident_same_heading_is_zero_length():
    p = dubins_shortest((3.0, -2.0, 1.0), (3.0, -2.0, 1.0 + 2 * math.pi), 5.0)
    assert p.length_m == pytest.approx(0.0, abs=1e-9)
    s = p.sample(1.0)
    assert s.shape == (2, 3)
    np.testing.assert_allclose(s[:, :2], [[3.0, -2.0], [3.0, -2.0]], atol=1e-12)


@pytest.mark.parametrize("dyaw", [0.3, math.pi / 2, math.pi, -2.0, 1e-6])
def test_coincident_different_heading_is_a_loop(dyaw):
    r = 4.0
    p = dubins_shortest((0.0, 0.0, 0.5), (0.0, 0.0, 0.5 + dyaw), r)
    assert p.length_m > 0.0
    # never worse than turning on the spot's circle the short way then a full
    # circle: a loop can always be closed within 2 pi r + the heading change
    assert p.length_m <= r * (2 * math.pi + abs(dyaw)) + 1e-9
    end = p.point_at(p.length_m - 1e-9)
    assert math.hypot(end[0], end[1]) < 1e-6
    assert _angle_diff(end[2], 0.5 + dyaw) < 1e-6


def test_goal_on_start_turning_circle_is_a_pure_arc():
    r, a = 7.0, 1.1
    goal = (r * math.sin(a), r * (1 - math.cos(a)), a)  # on the left circle, tangent
    p = dubins_shortest((0.0, 0.0, 0.0), goal, r)
    assert p.word == "LSL"
    np.testing.assert_allclose(p.segment_lengths_m, (r * a, 0.0, 0.0), atol=1e-9)
    assert p.length_m == pytest.approx(r * a, rel=1e-12)


def test_straight_ahead_is_the_segment():
    p = dubins_shortest((1.0, 2.0, math.pi / 2), (1.0, 52.0, math.pi / 2), 10.0)
    assert p.length_m == pytest.approx(50.0, rel=1e-12)
    assert p.segment_lengths_m[1] == pytest.approx(50.0)
    np.testing.assert_allclose(p.point_at(25.0), (1.0, 27.0, math.pi / 2), atol=1e-12)


def test_known_u_turn():
    # turn back onto a parallel lane 2r to the left: a half circle, length pi r
    r = 5.0
    p = dubins_shortest((0.0, 0.0, 0.0), (0.0, 2 * r, math.pi), r)
    assert p.length_m == pytest.approx(math.pi * r, rel=1e-12)
    assert p.word[0] == "L"


def test_point_at_clips_to_the_path():
    p = dubins_shortest((0.0, 0.0, 0.0), (30.0, 10.0, 1.0), 6.0)
    np.testing.assert_allclose(p.point_at(-5.0), (0.0, 0.0, 0.0), atol=1e-12)
    np.testing.assert_allclose(p.point_at(p.length_m + 5.0), (30.0, 10.0, 1.0), atol=1e-12)


@SETTINGS
@given(config2, config2, radius)
def test_dubins_2d_invariants(start, goal, r):
    p = dubins_shortest(start, goal, r)
    assert isinstance(p, DubinsPath) and p.word in ("LSL", "RSR", "LSR", "RSL", "RLR", "LRL")
    assert all(seg >= 0.0 for seg in p.segment_lengths_m)
    assert p.length_m >= math.hypot(goal[0] - start[0], goal[1] - start[1]) - 1e-9
    # the geometry reaches the goal (approached from inside, not the exact override)
    end = p.point_at(max(p.length_m - 1e-9, 0.0))
    assert math.hypot(end[0] - goal[0], end[1] - goal[1]) < 1e-6
    assert _angle_diff(end[2], goal[2]) < 1e-6
    step = 0.37 * r
    s = p.sample(step)
    np.testing.assert_allclose(s[0], (start[0], start[1], wrap_angle_rad(start[2])), atol=1e-12)
    np.testing.assert_allclose(s[-1, :2], goal[:2], atol=1e-12)
    assert _angle_diff(s[-1, 2], goal[2]) < 1e-9
    ds = np.full(len(s) - 1, p.length_m / (len(s) - 1))
    assert np.all(ds <= step + 1e-12)
    _check_chain_geometry(s, ds, r)
    # every feasible word joins the same configurations; the first is the shortest
    alts = dubins_all(start, goal, r)
    assert alts[0].length_m == pytest.approx(p.length_m, rel=1e-12, abs=1e-12)
    assert [a.length_m for a in alts] == sorted(a.length_m for a in alts)
    for a in alts:
        e = a.point_at(max(a.length_m - 1e-9, 0.0))
        assert math.hypot(e[0] - goal[0], e[1] - goal[1]) < 1e-6
        assert _angle_diff(e[2], goal[2]) < 1e-6


def test_batch_matches_scalar():
    rng = np.random.default_rng(3)
    starts = np.column_stack([rng.uniform(-40, 40, (500, 2)), rng.uniform(-4, 4, 500)])
    goals = np.column_stack([rng.uniform(-40, 40, (500, 2)), rng.uniform(-4, 4, 500)])
    goals[:50] = starts[:50]  # coincident
    batch = dubins_length_batch_m(starts, goals, 8.0)
    scalar = [dubins_shortest(s, g, 8.0).length_m for s, g in zip(starts, goals)]
    np.testing.assert_allclose(batch, scalar, rtol=1e-12, atol=1e-9)


# ---------------------------------------------------------------------------
# 3D Dubins airplane
# ---------------------------------------------------------------------------


@pytest.mark.parametrize("bad", [0.0, -0.1, math.pi / 2, 2.0, float("nan")])
def test_bad_climb_angle_raises(bad):
    with pytest.raises(ValueError):
        dubins_airplane((0, 0, 0, 0), (100, 0, 10, 0), 10.0, bad)
    with pytest.raises(ValueError):
        dubins_airplane((0, 0, 0, 0), (100, 0, -10, 0), 10.0, 0.2, bad if bad != -0.1 else 0.0)


def _climb_ok(p: DubinsAirplanePath, tan_max: float):
    assert abs(math.tan(p.flight_path_angle_rad)) <= tan_max * (1 + 1e-12) + 1e-12


def test_categories():
    r, g = 20.0, math.radians(10.0)
    low = dubins_airplane((0, 0, 50, 0), (500, 0, 60, 0), r, g)
    assert low.category == "low"
    assert low.length_2d_m == pytest.approx(500.0)
    assert low.length_m == pytest.approx(math.hypot(500.0, 10.0))
    # L = 100 m: 100 tan(10 deg) = 17.6 m < dz = 30 m < (100 + 2 pi 20) tan(10 deg) = 39.8 m
    med = dubins_airplane((0, 0, 50, 0), (100, 0, 80, 0), r, g)
    assert med.category == "medium" and med.extra_turn_rad != 0.0 and med.helix_turns == 0
    assert med.flight_path_angle_rad == pytest.approx(g, rel=1e-9)
    high = dubins_airplane((0, 0, 50, 0), (100, 0, 250, 0), r, g)
    assert high.category == "high" and high.helix_turns >= 1
    assert high.flight_path_angle_rad == pytest.approx(g, rel=1e-9)
    assert high.horizontal.radius_m >= r
    # medium and high fly exactly at the limit: 3D length = |dz| / sin(gamma_max)
    assert med.length_m == pytest.approx(30.0 / math.sin(g), rel=1e-9)
    assert high.length_m == pytest.approx(200.0 / math.sin(g), rel=1e-9)


def test_descent_limit_and_symmetry():
    r = 15.0
    a, b = (0.0, 0.0, 200.0, 0.3), (120.0, 40.0, 60.0, 2.0)
    climb_limit, descent_limit = math.radians(12.0), math.radians(6.0)
    p = dubins_airplane(a, b, r, climb_limit, descent_limit)
    assert p.flight_path_angle_rad < 0
    _climb_ok(p, math.tan(descent_limit))
    assert p.flight_path_angle_rad == pytest.approx(-descent_limit, rel=1e-9)
    # the descent is the climb flown backwards (headings reversed)
    back = dubins_airplane((b[0], b[1], b[2], b[3] + math.pi), (a[0], a[1], a[2], a[3] + math.pi), r, descent_limit)
    assert back.length_m == pytest.approx(p.length_m, rel=1e-9)
    assert back.category == p.category
    # a steeper descent limit shortens the path
    steep = dubins_airplane(a, b, r, climb_limit)
    assert steep.length_m < p.length_m


def test_vertical_climb_is_a_helix():
    r, g = 10.0, math.radians(15.0)
    p = dubins_airplane((0, 0, 0, 0), (0, 0, 300, 0), r, g)
    assert p.category == "high"
    assert p.length_m == pytest.approx(300 / math.sin(g), rel=1e-9)
    s = p.sample(2.0)
    assert np.all(np.hypot(s[:, 0], s[:, 1]) <= 2 * p.horizontal.radius_m + 1e-9)


@SETTINGS
@given(config4, config4, radius, gamma, st.one_of(st.none(), gamma))
# Found by hypothesis in a full run: a 10 um path whose goal lies 1e-10 m off the start's heading line.
@example(start=(-1e-05, 0.0, 0.0, -1e-05), goal=(0.0, 0.0, 0.0, -1e-05), r=4.0, gmax=0.5, gdesc=None)
# ... and (2026-12-25) a goal at the start, its heading 1e-10 rad off.
@example(start=(0.0, 0.0, 0.0, 0.0), goal=(0.0, 0.0, 0.0, 1e-10), r=20.0, gmax=0.5, gdesc=None)
def test_dubins_airplane_invariants(start, goal, r, gmax, gdesc):
    p = dubins_airplane(start, goal, r, gmax, gdesc)
    dz = goal[2] - start[2]
    tan_max = math.tan(gmax if dz > 0 or gdesc is None else gdesc)
    assert p.category in ("low", "medium", "high")
    _climb_ok(p, tan_max)
    l2d = dubins_shortest((start[0], start[1], start[3]), (goal[0], goal[1], goal[3]), r).length_m
    assert p.length_2d_m >= l2d - 1e-9
    assert p.length_m >= math.dist(start[:3], goal[:3]) - 1e-9
    assert p.horizontal.radius_m >= r
    if p.category == "low":
        assert p.length_2d_m == pytest.approx(l2d, rel=1e-12, abs=1e-12)
    else:
        assert abs(dz) > l2d * tan_max
    # geometry reaches the goal from inside
    end = p.point_at(max(p.length_m - 1e-9, 0.0))
    assert math.dist(end[:3], goal[:3]) < 1e-6
    assert _angle_diff(end[3], goal[3]) < 1e-6
    step = 0.41 * r
    s = p.sample(step)
    assert s.shape[1] == 4
    np.testing.assert_allclose(s[0, :3], start[:3], atol=1e-12)
    np.testing.assert_allclose(s[-1, :3], goal[:3], atol=1e-12)
    assert _angle_diff(s[0, 3], start[3]) < 1e-9 and _angle_diff(s[-1, 3], goal[3]) < 1e-9
    ds3 = p.length_m / (len(s) - 1)
    assert ds3 <= step + 1e-12
    ds_h = np.full(len(s) - 1, ds3 * math.cos(p.flight_path_angle_rad))
    _check_chain_geometry(s[:, [0, 1, 3]], ds_h, r)
    # climb per horizontal arc length, with the arc length bounded by the chord check above
    assert np.all(np.abs(np.diff(s[:, 2])) <= tan_max * ds_h + 1e-9)


# ---------------------------------------------------------------------------
# Validation against OMPL (test-only dependency)
# ---------------------------------------------------------------------------


def _ompl_base():
    try:
        from ompl import base as ob
    except ImportError:  # pragma: no cover - depends on the environment
        pytest.skip("ompl is not installed (pip install ompl): OMPL cross-validation skipped")
    return ob


def test_2d_length_matches_ompl():
    ob = _ompl_base()
    rng = np.random.default_rng(11)
    n, r = 1500, 9.0
    starts = np.column_stack([rng.uniform(-50, 50, (n, 2)), rng.uniform(-7, 7, n)])
    goals = np.column_stack([rng.uniform(-50, 50, (n, 2)), rng.uniform(-7, 7, n)])
    goals[:100, :2] = starts[:100, :2] + rng.uniform(-2 * r, 2 * r, (100, 2)) * 0.1  # close pairs (CCC)
    space = ob.DubinsStateSpace(r)
    a, b = space.allocState(), space.allocState()
    for s, g in zip(starts, goals):
        a.setX(s[0]), a.setY(s[1]), a.setYaw(s[2])
        b.setX(g[0]), b.setY(g[1]), b.setYaw(g[2])
        ref = space.distance(a, b)
        assert dubins_shortest(s, g, r).length_m == pytest.approx(ref, rel=1e-6, abs=1e-9)


def test_3d_length_vs_ompl_owen():
    """Compare with OMPL's OwenStateSpace (the same Owen/Beard/McLain formulation).

    Low altitude: identical (hypot of the 2D Dubins length and dz).  Medium and
    high: both fly at the limit, so both lengths are |dz| / sin(gamma_max) up to
    OMPL's root-finder tolerance (~1e-6 relative; it brackets to 20 bits).
    Legitimate differences, not asserted: OMPL returns no path where its root
    finder fails at a discontinuity of the Dubins length (we still return a
    feasible one), and where the Dubins length jumps over the needed length we
    may fly below the limit (longer than |dz| / sin(gamma_max)).  OMPL puts the
    extra turn / loops at the start also when descending; we put them at the
    end (same length).
    """
    ob = _ompl_base()
    rng = np.random.default_rng(5)
    n, r, gmax = 900, 10.0, 0.25
    starts = np.column_stack([rng.uniform(-50, 50, (n, 2)), rng.uniform(-30, 30, n), rng.uniform(-4, 4, n)])
    goals = np.column_stack([rng.uniform(-50, 50, (n, 2)), rng.uniform(-30, 30, n), rng.uniform(-4, 4, n)])
    starts[: n // 3, 2] *= 8  # more medium/high cases
    space = ob.OwenStateSpace(r, gmax)
    a, b = space.allocState(), space.allocState()
    ratios: dict[str, list[float]] = {"low": [], "medium": [], "high": []}
    no_ompl_path = 0
    for s, g in zip(starts, goals):
        for state, c in ((a, s), (b, g)):
            state[0], state[1], state[2] = c[0], c[1], c[2]
            state.setYaw(c[3])
        ours = dubins_airplane(s, g, r, gmax)
        ref = space.getPath(a, b)
        if ref is None:
            no_ompl_path += 1
            continue
        cat = {"LOW_ALTITUDE": "low", "MEDIUM_ALTITUDE": "medium", "HIGH_ALTITUDE": "high"}.get(ref.category().name)
        assert cat == ours.category
        ratio = ours.length_m / ref.length()
        ratios[cat].append(ratio)
        if cat == "low":
            assert ratio == pytest.approx(1.0, abs=1e-9)
        else:
            tight = abs(math.tan(ours.flight_path_angle_rad)) >= math.tan(gmax) * (1 - 1e-9)
            if tight:
                assert ratio == pytest.approx(1.0, abs=1e-5)
    for cat, rs in ratios.items():
        assert rs, f"no {cat} case in the sample"
        print(f"owen {cat}: n={len(rs)} mean={np.mean(rs):.9f} min={np.min(rs):.9f} max={np.max(rs):.9f}")
    print(f"OMPL found no path in {no_ompl_path} of {n} cases")
    assert no_ompl_path < n // 5


@pytest.mark.parametrize(
    "goal",
    [
        (0.0, 3.846226782926822e-07, -1.0),  # tiny lateral offset (once mistaken for concentric circles)
        (-3.8e-7, 0.0, -1.0),  # tiny offset behind
        (1e-9, -1e-9, -1.0 + 1e-9),
    ],
)
def test_tiny_offsets_reach_the_goal(goal):
    # the textbook expanded p^2 and acos(1 - D^2/8) lose half the digits
    # near these configurations; the geometry must still end at the goal
    for p in dubins_all((0.0, 0.0, -1.0), goal, 19.0):
        end = p.point_at(p.length_m - 1e-12)
        assert math.hypot(end[0] - goal[0], end[1] - goal[1]) < 1e-9
        assert _angle_diff(end[2], goal[2]) < 1e-9
        assert p.length_m >= math.hypot(goal[0], goal[1]) - 1e-12
