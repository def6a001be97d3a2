"""Risk grid (paper Eq. 10-12) against hand-computed cells.

Test world: a 100 m x 100 m square fence, altitude band 10-40 m, cells of
10 m, so the grid is 10 x 10 x 3 with cell centres at 5, 15, ..., 95 m
horizontally and 15, 25, 35 m vertically.  One building: a cylinder on
(50, 50) of radius 12 m and height 22 m, so the top layer (30-40 m) passes
over it.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from autonomy.risk import build_risk_grid, grid_layout
from autonomy.scenario import Cylinder, Fence
from autonomy.world import ObstacleSet, World

SQUARE = np.array([[0.0, 0.0], [100.0, 0.0], [100.0, 100.0], [0.0, 100.0]])
TRIANGLE = np.array([[0.0, 0.0], [100.0, 0.0], [0.0, 100.0]])
BUILDING = Cylinder(np.array([50.0, 50.0]), 12.0, 22.0)
TOWER = Cylinder(np.array([90.0, 10.0]), 5.0, 100.0)


def make_world(poly=SQUARE, cylinders=(BUILDING,), min_alt_m=10.0, max_alt_m=40.0) -> World:
    return World(Fence(poly, (), min_alt_m, max_alt_m), ObstacleSet.from_obstacles(list(cylinders)))


def hand_distance_to_building_m(c) -> float:
    """Distance from a point outside BUILDING to its surface, from its geometry."""
    radial = math.hypot(c[0] - 50.0, c[1] - 50.0) - 12.0
    above = c[2] - 22.0
    return math.hypot(max(radial, 0.0), max(above, 0.0))


def hand_global(grid, index) -> float:
    """Eq. 10 for the square world with BUILDING, from the cell's geometry (no library calls)."""
    c = grid.cell_center_m(index)
    x, y, z = c
    if not (0 <= x <= 100 and 0 <= y <= 100 and 10 <= z <= 40):
        return 1.0
    # Overlap: the closest point of the cell's square to the axis is within the radius, and the cell starts below the top.
    qx = min(max(50.0, x - 5.0), x + 5.0)
    qy = min(max(50.0, y - 5.0), y + 5.0)
    if math.hypot(qx - 50.0, qy - 50.0) < 12.0 and z - 5.0 < 22.0:
        return 1.0
    return min(1.0, 1.0 / hand_distance_to_building_m(c))


@pytest.fixture(scope="module")
def grid():
    return build_risk_grid(make_world(), 10.0)


def test_layout_of_the_test_grid(grid):
    assert grid.shape == (10, 10, 3)
    np.testing.assert_allclose(grid.origin_m, [5.0, 5.0, 15.0])
    np.testing.assert_allclose(grid.cell_center_m((9, 9, 2)), [95.0, 95.0, 35.0])


def test_cell_containing_the_axis_scores_one(grid):
    assert grid.global_score[5, 5, 0] == 1.0  # centre (55, 55, 15), 7.1 m from the axis
    assert grid.risk[5, 5, 0] == 1.0


def test_cell_overlapping_the_cylinder_with_its_centre_outside_scores_one(grid):
    # Cell [40, 50] x [60, 70]: its corner (50, 60) is 10 m from the axis (< 12 m radius),
    # its centre (45, 65) is 15.8 m from it (outside).
    assert grid.global_score[4, 6, 0] == 1.0
    assert grid.global_score[4, 6, 1] == 1.0  # z from 20 m to 30 m: starts below the 22 m top


def test_cell_beside_the_cylinder_scores_inverse_distance(grid):
    # Cell [30, 40] x [60, 70]: its nearest point (40, 60) is 14.1 m from the axis: no overlap.
    # Centre (35, 65): d = sqrt(15^2 + 15^2) - 12 = 9.2132 m.
    assert grid.global_score[3, 6, 0] == pytest.approx(1.0 / (math.sqrt(450.0) - 12.0), rel=1e-9)
    assert grid.global_score[3, 6, 0] == pytest.approx(0.108539, abs=1e-6)


def test_cell_over_the_top_of_a_low_building(grid):
    # Centre (55, 55, 35) is above the roof (22 m) over its disc: d = 35 - 22 = 13 m.
    assert grid.global_score[5, 5, 2] == pytest.approx(1.0 / 13.0, rel=1e-9)
    # Centre (45, 65, 35): beyond the rim and above the roof: d = hypot(15.811 - 12, 13).
    d = math.hypot(math.hypot(5.0, 15.0) - 12.0, 13.0)
    assert grid.global_score[4, 6, 2] == pytest.approx(1.0 / d, rel=1e-9)


def test_every_global_score_matches_the_hand_formula(grid):
    for index in np.ndindex(grid.shape):
        assert grid.global_score[index] == pytest.approx(hand_global(grid, index), rel=1e-9, abs=1e-12), index


def test_global_score_is_the_mean_over_obstacles():
    g = build_risk_grid(make_world(cylinders=(BUILDING, TOWER)), 10.0)
    # Centre (15, 15, 15): d1 = sqrt(35^2 + 35^2) - 12, d2 = hypot(75, 5) - 5 (the tower is on (90, 10)).
    d1 = math.sqrt(2 * 35.0**2) - 12.0
    d2 = math.hypot(75.0, 5.0) - 5.0
    assert g.global_score[1, 1, 0] == pytest.approx(0.5 * (1.0 / d1 + 1.0 / d2), rel=1e-9)
    assert g.global_score[1, 1, 0] == pytest.approx(0.5 * (1.0 / 37.49747 + 1.0 / 70.16653), rel=1e-5)


def test_no_obstacles_gives_zero_global_score_inside():
    g = build_risk_grid(make_world(cylinders=()), 10.0)
    assert np.all(g.global_score == 0.0)
    # Interior cells of the middle layer see only in-grid zeros.
    assert np.all(g.local_score[1:-1, 1:-1, 1] == pytest.approx(0.0, abs=1e-12))


def test_cell_outside_the_polygon_scores_one():
    g = build_risk_grid(make_world(poly=TRIANGLE, cylinders=()), 10.0)
    # Centre (85, 85): x + y = 170 > 100, outside the triangle.
    assert g.global_score[8, 8, 1] == 1.0
    assert g.risk[8, 8, 1] == 1.0
    # Centre (15, 15) is inside; with no obstacles its score is 0.
    assert g.global_score[1, 1, 1] == 0.0
    # Centre (45, 45): x + y = 90 < 100, inside; (55, 55): 110, outside.
    assert g.global_score[4, 4, 0] == 0.0
    assert g.global_score[5, 5, 0] == 1.0


def test_local_score_at_a_corner_counts_outside_neighbours_as_one(grid):
    # Cell (0, 0, 0): of its 27 neighbours only ix, iy, iz in {0, 1} are in the grid (8 cells),
    # the other 19 count as 1.
    inside = [hand_global(grid, (i, j, k)) for i in (0, 1) for j in (0, 1) for k in (0, 1)]
    expected = (19.0 + sum(inside)) / 27.0
    assert grid.local_score[0, 0, 0] == pytest.approx(expected, rel=1e-9)
    # Those 8 cells are far from the building (centres >= 46 m away): small, non-zero scores.
    assert 0.0 < sum(inside) < 8 * 0.03
    assert grid.local_score[0, 0, 0] == pytest.approx(19.0 / 27.0, abs=0.01)


def test_local_score_at_an_edge_cell(grid):
    # Cell (0, 4, 1): ix = -1 is outside the grid (9 neighbours), the other 18 are in.
    inside = [hand_global(grid, (i, j, k)) for i in (0, 1) for j in (3, 4, 5) for k in (0, 1, 2)]
    assert grid.local_score[0, 4, 1] == pytest.approx((9.0 + sum(inside)) / 27.0, rel=1e-9)


def test_local_score_at_an_interior_cell_is_the_27_cell_mean(grid):
    # Cell (3, 5, 1): neighbours ix 2-4, iy 4-6, iz 0-2, all in the grid; several overlap the building.
    nbrs = [hand_global(grid, (i, j, k)) for i in (2, 3, 4) for j in (4, 5, 6) for k in (0, 1, 2)]
    assert sum(v == 1.0 for v in nbrs) >= 4  # the check exercises the overlap cells too
    assert grid.local_score[3, 5, 1] == pytest.approx(sum(nbrs) / 27.0, rel=1e-9)


def test_local_score_is_a_mean_not_a_sum(grid):
    assert grid.local_score.max() <= 1.0 + 1e-12
    assert grid.local_score.min() >= 0.0


def test_risk_is_the_maximum_of_global_and_local(grid):
    np.testing.assert_array_equal(grid.risk, np.maximum(grid.global_score, grid.local_score))
    # A free cell next to the building: the neighbourhood dominates.
    assert grid.local_score[3, 6, 0] > grid.global_score[3, 6, 0]
    assert grid.risk[3, 6, 0] == grid.local_score[3, 6, 0]
    # An overlapping cell: the global score (1) dominates.
    assert grid.risk[4, 6, 0] == grid.global_score[4, 6, 0] == 1.0


def test_risk_at_looks_up_the_containing_cell(grid):
    pts = np.array([[35.0, 65.0, 15.0], [30.1, 60.1, 10.1], [39.9, 69.9, 19.9], [55.0, 55.0, 36.0]])
    np.testing.assert_allclose(grid.risk_at(pts), [grid.risk[3, 6, 0]] * 3 + [grid.risk[5, 5, 2]])
    assert grid.risk_at(np.array([55.0, 55.0, 36.0])).shape == ()


def test_risk_at_is_one_outside_the_grid(grid):
    pts = np.array([[-0.1, 50.0, 25.0], [50.0, 100.1, 25.0], [50.0, 50.0, 9.9], [50.0, 50.0, 40.1], [1e6, -1e6, 1e6]])
    np.testing.assert_array_equal(grid.risk_at(pts), np.ones(5))
    # A free cell really has a risk below 1, so "1" above is the outside-grid answer, not a coincidence.
    assert grid.risk[3, 6, 0] < 1.0


def test_cell_of_reports_inside_flags(grid):
    idx, inside = grid.cell_of(np.array([[5.0, 5.0, 15.0], [-1.0, 5.0, 15.0]]))
    np.testing.assert_array_equal(idx[0], [0, 0, 0])
    np.testing.assert_array_equal(inside, [True, False])


def test_grid_layout_centres_the_band_when_cells_stick_out():
    # 100 m / 40 m -> 3 cells (120 m), 30 m band / 40 m -> 1 cell: 10 m overhang each side
    # horizontally, 5 m above and below the band.
    origin, shape = grid_layout(make_world(), 40.0)
    assert shape == (3, 3, 1)
    np.testing.assert_allclose(origin, [10.0, 10.0, 25.0])


@settings(max_examples=60, deadline=None)
@given(
    resolution_m=st.floats(1.0, 150.0),
    width_m=st.floats(20.0, 500.0),
    min_alt_m=st.floats(0.0, 100.0),
    band_m=st.floats(5.0, 300.0),
)
def test_grid_layout_covers_the_fence_box_minimally_and_centred(resolution_m, width_m, min_alt_m, band_m):
    poly = np.array([[-7.0, 3.0], [width_m, 3.0], [width_m, 0.5 * width_m], [-7.0, 0.5 * width_m]])
    world = make_world(poly=poly, cylinders=(), min_alt_m=min_alt_m, max_alt_m=min_alt_m + band_m)
    origin, shape = grid_layout(world, resolution_m)
    lo = origin - 0.5 * resolution_m
    hi = lo + np.array(shape) * resolution_m
    box_lo = np.array([-7.0, 3.0, min_alt_m])
    box_hi = np.array([width_m, 0.5 * width_m, min_alt_m + band_m])
    tol = 1e-6 * (1.0 + np.abs(box_hi))
    assert np.all(lo <= box_lo + tol) and np.all(hi >= box_hi - tol)  # covers
    np.testing.assert_allclose(lo + hi, box_lo + box_hi, atol=1e-6)  # centred (equal overhang)
    assert np.all(hi - lo - (box_hi - box_lo) < resolution_m + 1e-6)  # one cell fewer would not cover


def test_grid_layout_rejects_bad_resolution():
    with pytest.raises(ValueError):
        grid_layout(make_world(), 0.0)
    with pytest.raises(ValueError):
        grid_layout(make_world(), float("nan"))
