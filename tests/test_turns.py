"""Turn polygons with per-corner radii (autonomy.turns): what the missions are flown with."""

import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from autonomy.turns import DEFAULT_MAX_TURN_RAD, corner_radii_m, densify_corners, turn_angles_rad

R_MIN = 42.8
R_MAX = 53.7
MAX_TURN = math.radians(45.0)


def _fits(points, radii) -> bool:
    """Every segment holds the fillet tangents of its two corners at the given radii."""
    ang = turn_angles_rad(points)
    t = np.asarray(radii) * np.tan(np.minimum(ang, math.pi - 1e-6) / 2.0)
    seg = np.linalg.norm(np.diff(points[:, :2], axis=0), axis=1)
    return bool(np.all(t[:-1] + t[1:] <= seg + 1e-6))


def _flyable_polyline(draw_xy, draw_len):
    pts = [np.array([0.0, 0.0, 150.0])]
    heading = 0.0
    for turn, length in zip(draw_xy, draw_len):
        heading += turn
        pts.append(pts[-1] + np.array([length * math.cos(heading), length * math.sin(heading), 0.0]))
    return np.array(pts)


@settings(max_examples=200, deadline=None)
@given(
    st.lists(st.floats(-2.8, 2.8), min_size=2, max_size=7),
    st.lists(st.floats(5.0, 400.0), min_size=2, max_size=7),
)
def test_radii_stay_in_range_and_fit_when_r_min_fits(turns, lengths):
    n = min(len(turns), len(lengths))
    pts = _flyable_polyline(turns[:n], lengths[:n])
    radii = corner_radii_m(pts, R_MIN, R_MAX, MAX_TURN)
    assert np.all(radii >= R_MIN - 1e-9) and np.all(radii <= R_MAX + 1e-9)
    if _fits(pts, np.full(len(pts), R_MIN)):
        # A polyline flyable at R_min stays flyable with the larger radii.
        assert _fits(pts, radii)


def test_long_segments_get_the_full_radius_and_short_ones_share():
    # A 90 deg corner between two long legs: the whole L1 radius fits.
    pts = np.array([[0.0, 0.0, 100.0], [500.0, 0.0, 100.0], [500.0, 500.0, 100.0]])
    assert corner_radii_m(pts, R_MIN, R_MAX, MAX_TURN)[1] == R_MAX
    # Two 90 deg corners 90 m apart: 2 x 53.7 m of tangent does not fit, 2 x 42.8 m does;
    # the segment is shared equally (45 m each).
    pts = np.array([[0.0, 0.0, 100.0], [500.0, 0.0, 100.0], [500.0, 90.0, 100.0], [0.0, 90.0, 100.0]])
    r = corner_radii_m(pts, R_MIN, R_MAX, MAX_TURN)
    assert r[1] == r[2] and R_MIN <= r[1] < R_MAX
    assert math.isclose(r[1] * math.tan(math.pi / 4), 45.0, rel_tol=1e-9)


def test_corners_before_first_and_gentle_corners_keep_r_min():
    pts = np.array([[0.0, 0.0, 100.0], [300.0, 0.0, 100.0], [600.0, 50.0, 100.0], [600.0, 600.0, 100.0]])
    r = corner_radii_m(pts, R_MIN, R_MAX, MAX_TURN, first=2)
    assert r[1] == R_MIN  # before ``first``: already flown, left as it is
    assert r[2] == R_MAX
    r = corner_radii_m(pts, R_MIN, R_MAX, MAX_TURN)
    assert r[1] == R_MIN  # turns 9.5 deg: stays a plain corner


@settings(max_examples=100, deadline=None)
@given(st.floats(0.9, 2.4), st.floats(R_MIN, 90.0))  # tangents up to 231 m fit the 400 m legs
def test_per_corner_polygon_vertices_lie_on_the_circumscribed_radius(turn, radius):
    pts = np.array([[0.0, 0.0, 100.0], [400.0, 0.0, 100.0],
                    [400.0 + 400.0 * math.cos(turn), 400.0 * math.sin(turn), 100.0]])
    out, origin, middle = densify_corners(pts, np.array([R_MIN, radius, R_MIN]), DEFAULT_MAX_TURN_RAD)
    assert len(out) > 3 and 1 in middle
    # Every polygon corner turns at most the maximum, and the polygon starts R tan(turn / 2) before the corner.
    assert np.all(turn_angles_rad(out) <= DEFAULT_MAX_TURN_RAD + 1e-9)
    k = int(math.ceil(turn / DEFAULT_MAX_TURN_RAD - 1e-9))
    first_vertex = out[1]
    t = radius * math.tan(turn / 2.0)
    d = turn / k
    expected_x = 400.0 - t + radius * math.tan(d / 2.0)
    assert math.isclose(first_vertex[0], expected_x, abs_tol=1e-6) and abs(first_vertex[1]) < 1e-6


def test_plain_corner_keeps_its_r_min_tangent_next_to_a_replaced_one():
    # A 30 deg corner (left as it is) 60 m before a 90 deg corner: the plain corner needs
    # 42.8 tan(15 deg) = 11.5 m, the replaced one gets the remaining 48.5 m, not a share
    # that would leave the plain one short (the defect seen on random scenario 1000).
    c30 = math.radians(30.0)
    p1 = np.array([300.0, 0.0, 100.0])
    p2 = p1 + 60.0 * np.array([math.cos(c30), math.sin(c30), 0.0])
    h = c30 + math.pi / 2
    pts = np.array([[0.0, 0.0, 100.0], p1, p2, p2 + 400.0 * np.array([math.cos(h), math.sin(h), 0.0])])
    r = corner_radii_m(pts, R_MIN, R_MAX, MAX_TURN)
    assert r[1] == R_MIN
    assert _fits(pts, r)
    assert math.isclose(r[2], 60.0 - R_MIN * math.tan(c30 / 2), rel_tol=1e-9)  # tan(45 deg) = 1


def test_a_near_reversal_whose_fillet_does_not_fit_stays_a_corner():
    """175 deg at R = 42.8 m needs a 981 m tangent: the polygon would lie kilometres away (the
    defect a 120 deg escape dodge rejoining its mission once produced)."""
    back = math.radians(175.0)
    pts = np.array([[0.0, 0.0, 150.0], [300.0, 0.0, 150.0],
                    [300.0 + 300.0 * math.cos(back), 300.0 * math.sin(back), 150.0]])
    out, origin, middle = densify_corners(pts, R_MIN, DEFAULT_MAX_TURN_RAD)
    assert len(out) == 3 and np.allclose(out, pts) and not middle
    assert np.abs(out[:, :2]).max() <= 600.0
