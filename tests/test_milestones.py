"""Safe samples, milestone count (Eq. 14), K-medoids (Eq. 13), Voronoi cells and tour order."""

from __future__ import annotations

import itertools
import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import assume, example, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from autonomy.errors import NoSafeSamplesError
from autonomy.milestones import (
    cluster_milestones,
    draw_safe_samples,
    milestone_count_heuristic,
    objective,
    order_tour,
    voronoi_labels,
    voronoi_polygons,
)
from autonomy.risk import build_risk_grid
from autonomy.scenario import Cylinder, Fence, load_scenario, points_in_polygon, polygon_area_m2
from autonomy.world import ObstacleSet, World

SCENARIOS = Path(__file__).resolve().parents[1] / "scenarios"

# A 400 m x 300 m fence, band 50-200 m, cells of 50 m (8 x 6 x 3), two buildings
# (one low enough to fly over in the top layer).
FENCE = Fence(np.array([[0.0, 0.0], [400.0, 0.0], [400.0, 300.0], [0.0, 300.0]]), (), 50.0, 200.0)
BUILDINGS = (Cylinder(np.array([120.0, 150.0]), 30.0, 400.0), Cylinder(np.array([280.0, 120.0]), 25.0, 140.0))
WORLD = World(FENCE, ObstacleSet.from_obstacles(BUILDINGS))
GRID = build_risk_grid(WORLD, 50.0)
SURVEY_ALT_M = 125.0


def draw(**kw):
    args = dict(threshold=0.5, n_samples=400, survey_alt_m=SURVEY_ALT_M, min_clearance_m=5.0, seed=3)
    args.update(kw)
    return draw_safe_samples(GRID, WORLD, **args)


# ---------------------------------------------------------------------------
# Safe samples
# ---------------------------------------------------------------------------


def test_samples_are_valid_and_in_safe_cells():
    s = draw()
    assert len(s) == 400 and s.n_requested == 400
    assert s.points_m.shape == (400, 3) and s.risk.shape == (400,) and s.is_survey.dtype == bool
    assert np.all(WORLD.inside(s.points_m))
    assert np.all(WORLD.clearance_m(s.points_m) >= 5.0)
    assert np.all(s.risk < 0.5)
    np.testing.assert_array_equal(s.risk, GRID.risk_at(s.points_m))
    idx, inside = GRID.cell_of(s.points_m)
    assert inside.all()
    assert np.all(GRID.risk[idx[:, 0], idx[:, 1], idx[:, 2]] < 0.5)


def test_survey_samples_are_at_survey_altitude_and_the_rest_spread_in_3d():
    s = draw()
    assert s.is_survey.sum() == 200
    assert np.all(s.points_m[s.is_survey, 2] == SURVEY_ALT_M)
    z_free = s.points_m[~s.is_survey, 2]
    assert np.unique(z_free).size == z_free.size  # continuous, not a fixed layer
    layers = np.unique(GRID.cell_of(s.points_m[~s.is_survey])[0][:, 2])
    assert len(layers) >= 2  # more than the survey layer is safe in this world
    np.testing.assert_array_equal(s.survey_points_m, s.points_m[s.is_survey])


def test_survey_samples_cover_every_safe_cell_of_the_survey_layer():
    s = draw(n_samples=2000)
    iz = GRID.cell_of(np.array([0.0, 0.0, SURVEY_ALT_M]))[0][2]
    safe = {tuple(c) for c in np.argwhere(GRID.risk[:, :, iz] < 0.5)}
    hit = {tuple(c) for c in GRID.cell_of(s.survey_points_m)[0][:, :2]}
    assert hit == safe  # uniform over the safe cells; and never elsewhere


def test_survey_fraction_extremes():
    assert draw(survey_fraction=1.0).is_survey.all()
    assert not draw(survey_fraction=0.0).is_survey.any()
    assert draw(survey_fraction=0.25).is_survey.sum() == 100


def test_samples_are_deterministic_per_seed():
    a, b, c = draw(seed=11), draw(seed=11), draw(seed=12)
    np.testing.assert_array_equal(a.points_m, b.points_m)
    np.testing.assert_array_equal(a.is_survey, b.is_survey)
    assert not np.array_equal(a.points_m, c.points_m)


def test_clearance_rejects_samples_near_a_building():
    s = draw(min_clearance_m=40.0, n_samples=600)
    assert np.all(WORLD.clearance_m(s.points_m) >= 40.0)
    loose = draw(min_clearance_m=0.0, n_samples=600)
    # The constraint binds: without it some samples do come that close.
    assert np.any(WORLD.clearance_m(loose.points_m) < 40.0)


def test_no_safe_cell_raises_with_threshold_and_count():
    assert 0.005 < GRID.risk.min() < 0.5  # a threshold of 0.005 is below every cell, 0.5 is not
    with pytest.raises(NoSafeSamplesError, match=r"threshold 0\.005 \(0 of 144 cells\)"):
        draw(threshold=0.005)


def test_impossible_clearance_raises_and_terminates():
    with pytest.raises(NoSafeSamplesError, match="no valid survey sample"):
        draw(min_clearance_m=1e6)
    with pytest.raises(NoSafeSamplesError, match="no valid sample"):
        draw(min_clearance_m=1e6, survey_fraction=0.0)


def test_rejection_budget_returns_fewer_valid_samples_rather_than_looping():
    # 150 m of clearance leaves only slivers of the safe cells: about 1 % of candidates pass.
    s = draw(min_clearance_m=150.0, n_samples=200)
    assert 0 < len(s) < s.n_requested == 200
    assert s.n_candidates <= 2 * 5000  # the per-kind budget, survey and free
    assert np.all(WORLD.clearance_m(s.points_m) >= 150.0) and np.all(s.risk < 0.5)


def test_survey_layer_without_safe_cells_raises():
    # The survey altitude is outside the grid: no survey layer at all.
    with pytest.raises(NoSafeSamplesError, match="survey altitude"):
        draw(survey_alt_m=1000.0)


def test_bad_arguments_raise_value_error():
    with pytest.raises(ValueError):
        draw(n_samples=0)
    with pytest.raises(ValueError):
        draw(survey_fraction=1.5)


# ---------------------------------------------------------------------------
# Milestone count, Eq. 14
# ---------------------------------------------------------------------------


def test_heuristic_paper_values():
    assert milestone_count_heuristic(834.0 * 577.0, 180.0, 60.0) == 14
    assert milestone_count_heuristic(481_250.0, 180.0, 60.0) == 14  # wide-834x577's actual fence area
    # 90 deg camera at 100 m: footprint pi * 100^2 m^2 exactly.
    foot = math.pi * 100.0**2
    assert milestone_count_heuristic(10.0 * foot, 100.0, 90.0) == 10
    assert milestone_count_heuristic(10.4 * foot, 100.0, 90.0) == 10
    assert milestone_count_heuristic(10.6 * foot, 100.0, 90.0) == 11


def test_heuristic_at_least_one_and_monotone():
    assert milestone_count_heuristic(0.0, 180.0, 60.0) == 1
    assert milestone_count_heuristic(10.0, 180.0, 60.0) == 1
    ks = [milestone_count_heuristic(481_250.0, h, 60.0) for h in (60.0, 120.0, 180.0, 240.0, 300.0)]
    assert ks == sorted(ks, reverse=True) and ks[0] > ks[-1]


@pytest.mark.parametrize("args", [(-1.0, 180.0, 60.0), (1e5, 0.0, 60.0), (1e5, 180.0, 0.0), (1e5, 180.0, 180.0)])
def test_heuristic_rejects_bad_input(args):
    with pytest.raises(ValueError):
        milestone_count_heuristic(*args)


# ---------------------------------------------------------------------------
# K-medoids, Eq. 13
# ---------------------------------------------------------------------------


def brute_force_objective(points, k):
    return min(objective(points, list(c)) for c in itertools.combinations(range(len(points)), k))


@st.composite
def small_instances(draw_):
    n = draw_(st.integers(1, 10))
    k = draw_(st.integers(1, min(3, n)))
    coords = st.floats(-100.0, 100.0, allow_nan=False) | st.integers(-3, 3).map(float)  # ties too
    pts = draw_(arrays(np.float64, (n, 2), elements=coords))
    return pts, k, draw_(st.integers(0, 2**31 - 1))


# FasterPAM is a swap local search: best of its initialisations is a 1-swap local optimum, and
# the global one only where a single swap reaches it from anywhere (k = 1).  CI found an instance
# where every initialisation ends in a local optimum two swaps from the best: medoids (0, 0) and
# (46, 1), 94.0 m, against (1, 0) and (-91, 0), 93.43 m.
_TWO_SWAPS_FROM_BEST = (np.array([[0.0, 0.0], [0.0, 0.0], [0.0, 1.0], [1.0, 0.0], [46.0, 1.0], [-91.0, 0.0],
                                  [46.0, 0.0]]), 2, 112)


@settings(max_examples=150, deadline=None)
@given(small_instances())
@example(_TWO_SWAPS_FROM_BEST)
def test_fasterpam_best_of_inits_is_swap_optimal_and_exact_for_one_medoid(inst):
    pts, k, seed = inst
    c = cluster_milestones(pts, k, seed=seed)
    best = brute_force_objective(pts, k)
    assert c.objective >= best - 1e-9
    if k == 1:
        assert c.objective == pytest.approx(best, abs=1e-9, rel=1e-12)
    # No swap of one medoid for one other point improves Eq. 13.
    med = c.medoid_indices.tolist()
    for j in range(k):
        for q in set(range(len(pts))) - set(med):
            swapped = med[:j] + [q] + med[j + 1:]
            assert objective(pts, swapped) >= c.objective - 1e-9 * max(1.0, c.objective)
    assert len(set(c.medoid_indices.tolist())) == k
    # Labels are the nearest medoid and the objective is Eq. 13 for them.
    d = np.linalg.norm(pts[:, None] - pts[c.medoid_indices][None], axis=-1)
    np.testing.assert_allclose(d[np.arange(len(pts)), c.labels], d.min(axis=1))
    assert c.objective == pytest.approx(objective(pts, c.medoid_indices))


def test_objective_is_sum_of_member_to_medoid_distances():
    pts = np.array([[0.0, 0.0], [3.0, 4.0], [10.0, 0.0], [10.0, 1.0]])
    # Medoids 0 and 2: point 1 -> 0 (5 m), point 3 -> 2 (1 m).
    assert objective(pts, [0, 2]) == pytest.approx(6.0)
    assert objective(pts, [1]) == pytest.approx(0 + 5 + math.hypot(7, 4) + math.hypot(7, 3))


def test_clustering_separates_obvious_clusters_and_is_deterministic():
    rng = np.random.default_rng(0)
    centres = np.array([[0.0, 0.0], [500.0, 0.0], [0.0, 500.0], [500.0, 500.0]])
    pts = np.vstack([c + rng.normal(0, 10, (50, 2)) for c in centres])
    c = cluster_milestones(pts, 4, seed=5)
    truth = np.repeat(np.arange(4), 50)
    # Each true cluster maps to exactly one label.
    assert all(len(set(c.labels[truth == t])) == 1 for t in range(4))
    assert len(set(c.labels.tolist())) == 4
    c2 = cluster_milestones(pts, 4, seed=5)
    np.testing.assert_array_equal(c.medoid_indices, c2.medoid_indices)


def test_large_inputs_cluster_subsets_and_score_on_all_points(monkeypatch):
    import autonomy.milestones as milestones

    rng = np.random.default_rng(1)
    centres = rng.uniform(0, 1000, (5, 2))
    pts = np.vstack([c + rng.normal(0, 15, (60, 2)) for c in centres])
    full = cluster_milestones(pts, 5, seed=2)
    monkeypatch.setattr(milestones, "_MAX_PAM_POINTS", 100)
    sub = cluster_milestones(pts, 5, seed=2)
    assert len(sub.labels) == len(pts) and len(set(sub.medoid_indices.tolist())) == 5
    assert sub.objective == pytest.approx(objective(pts, sub.medoid_indices))
    assert sub.objective <= 1.05 * full.objective  # subsets of 100 of 300 still find the 5 blobs


def test_more_milestones_than_samples_raises():
    with pytest.raises(NoSafeSamplesError, match="only 3 safe samples for 4 milestones"):
        cluster_milestones(np.zeros((3, 2)), 4, seed=0)
    with pytest.raises(ValueError):
        cluster_milestones(np.zeros((3, 2)), 0, seed=0)


def test_k_equal_to_n_makes_every_point_a_medoid():
    pts = np.array([[0.0, 0.0], [1.0, 0.0], [5.0, 5.0]])
    c = cluster_milestones(pts, 3, seed=0)
    assert sorted(c.medoid_indices.tolist()) == [0, 1, 2]
    assert c.objective == 0.0


# ---------------------------------------------------------------------------
# Voronoi cells
# ---------------------------------------------------------------------------

BOX = (0.0, 0.0, 400.0, 300.0)
BOX_AREA = 400.0 * 300.0


def poly_contains(poly, p):
    return bool(points_in_polygon(np.atleast_2d(p), poly)[0])


def test_voronoi_labels_are_nearest_medoids():
    m = np.array([[0.0, 0.0], [10.0, 0.0]])
    pts = np.array([[[1.0, 5.0], [9.0, -5.0]], [[4.9, 0.0], [5.1, 0.0]]])
    np.testing.assert_array_equal(voronoi_labels(m, pts), [[0, 1], [0, 1]])


def test_voronoi_single_medoid_is_the_whole_box():
    (cell,) = voronoi_polygons(np.array([[100.0, 100.0]]), BOX)
    assert polygon_area_m2(cell) == pytest.approx(BOX_AREA)


def test_voronoi_two_medoids_split_at_the_bisector():
    cells = voronoi_polygons(np.array([[100.0, 150.0], [300.0, 150.0]]), BOX)
    assert [polygon_area_m2(c) for c in cells] == pytest.approx([BOX_AREA / 2] * 2)
    assert np.allclose(cells[0][:, 0].max(), 200.0)


def test_voronoi_collinear_medoids_make_strips():
    m = np.array([[50.0, 150.0], [150.0, 150.0], [250.0, 150.0], [350.0, 150.0]])
    cells = voronoi_polygons(m, BOX)
    assert [polygon_area_m2(c) for c in cells] == pytest.approx([100.0 * 300.0] * 4)


@settings(max_examples=60, deadline=None)
@given(
    arrays(np.float64, st.tuples(st.integers(1, 12), st.just(2)), elements=st.floats(1.0, 299.0)),
    st.integers(0, 2**31 - 1),
)
def test_voronoi_cells_tile_the_box_and_hold_their_medoid(m, seed):
    # Coincident medoids share a cell (tested below); keep these distinct.
    sep = np.linalg.norm(m[:, None] - m[None], axis=-1) + np.eye(len(m)) * 1e9
    assume(sep.min() > 1e-3)
    cells = voronoi_polygons(m, BOX)
    assert sum(polygon_area_m2(c) for c in cells if len(c) >= 3) == pytest.approx(BOX_AREA, rel=1e-9)
    for i, c in enumerate(cells):
        assert poly_contains(c, m[i])
    # Random points land in the cell of their label.
    pts = np.random.default_rng(seed).uniform([0, 0], [400, 300], (40, 2))
    labels = voronoi_labels(m, pts)
    d = np.linalg.norm(pts[:, None] - m[None], axis=-1)
    for p, lab, row in zip(pts, labels, d):
        if len(row) == 1 or np.sort(row)[1] - row.min() > 1e-6:  # skip points on a bisector
            assert poly_contains(cells[lab], p)


def test_voronoi_coincident_medoids_share_a_cell_and_outside_medoid_may_be_empty():
    cells = voronoi_polygons(np.array([[100.0, 100.0], [100.0, 100.0], [300.0, 100.0]]), BOX)
    assert polygon_area_m2(cells[0]) == pytest.approx(polygon_area_m2(cells[1])) == pytest.approx(BOX_AREA / 2)
    far = voronoi_polygons(np.array([[100.0, 100.0], [5000.0, 100.0]]), BOX)
    assert polygon_area_m2(far[0]) == pytest.approx(BOX_AREA) and far[1].shape == (0, 2)


# ---------------------------------------------------------------------------
# Tour order
# ---------------------------------------------------------------------------


def tour_length(start, m, order, closed):
    pts = np.vstack([start, m[order]] + ([start[None]] if closed else []))
    return float(np.linalg.norm(np.diff(pts, axis=0), axis=1).sum())


def brute_force_length(start, m, closed):
    perms = np.array(list(itertools.permutations(range(len(m)))))  # (P, k)
    pts = m[perms]  # (P, k, 3)
    legs = np.linalg.norm(np.diff(pts, axis=1), axis=-1).sum(axis=1)
    legs += np.linalg.norm(pts[:, 0] - start, axis=-1)
    if closed:
        legs += np.linalg.norm(pts[:, -1] - start, axis=-1)
    return float(legs.min())


@pytest.mark.parametrize("closed", [True, False])
def test_tour_local_search_vs_brute_force(closed):
    rng = np.random.default_rng(2024 + closed)
    n_cases, optimal, worst = 120, 0, 0.0
    for _ in range(n_cases):
        k = int(rng.integers(1, 8))
        start = rng.uniform(0, 1000, 3)
        m = rng.uniform(0, 1000, (k, 3))
        t = order_tour(start, m, return_to_start=closed)
        assert sorted(t.order.tolist()) == list(range(k))
        assert sorted(t.greedy_order.tolist()) == list(range(k))
        assert t.improved_length_m <= t.greedy_length_m
        assert t.improved_length_m == pytest.approx(tour_length(start, m, t.order, closed))
        assert t.greedy_length_m == pytest.approx(tour_length(start, m, t.greedy_order, closed))
        best = brute_force_length(start, m, closed)
        ratio = t.improved_length_m / best
        assert ratio <= 1.10
        worst = max(worst, ratio - 1.0)
        optimal += ratio <= 1.0 + 1e-9
    # Measured (these seeds): 119 / 120 optimal closed (worst +0.5 %), 114 / 120 open (worst +2.6 %).
    assert optimal >= 0.8 * n_cases, (optimal, worst)


def test_greedy_order_is_nearest_neighbour():
    rng = np.random.default_rng(7)
    start = rng.uniform(0, 1000, 3)
    m = rng.uniform(0, 1000, (9, 3))
    g = order_tour(start, m).greedy_order
    here, left = start, set(range(9))
    for i in g:
        nearest = min(left, key=lambda j: np.linalg.norm(m[j] - here))
        assert i == nearest
        left.remove(i)
        here = m[i]


def test_tour_untangles_a_crossing():
    # Greedy from the centre-left goes around a square of points in a bow-tie; 2-opt must fix it.
    start = np.array([0.0, 0.0, 100.0])
    ring = np.array([[np.cos(a), np.sin(a), 0.0] for a in np.linspace(0, 2 * np.pi, 12, endpoint=False)])
    m = 500.0 * ring + np.array([600.0, 0.0, 100.0])
    t = order_tour(start, m)
    # The optimum visits the ring in angular order (either way round) from the nearest side.
    seq = np.asarray(t.order)
    steps = np.diff(seq) % 12
    assert np.all(steps == 1) or np.all(steps == 11)


def test_tour_edge_cases():
    t0 = order_tour(np.zeros(3), np.zeros((0, 3)))
    assert t0.order.size == 0 and t0.improved_length_m == 0.0
    t1 = order_tour(np.zeros(3), np.array([[3.0, 4.0, 0.0]]))
    assert t1.order.tolist() == [0] and t1.improved_length_m == pytest.approx(10.0)
    t1o = order_tour(np.zeros(3), np.array([[3.0, 4.0, 0.0]]), return_to_start=False)
    assert t1o.improved_length_m == pytest.approx(5.0)
    # Coincident milestones are fine (zero-length legs).
    t2 = order_tour(np.zeros(3), np.array([[1.0, 0.0, 0.0]] * 3))
    assert sorted(t2.order.tolist()) == [0, 1, 2] and t2.improved_length_m == pytest.approx(2.0)


# ---------------------------------------------------------------------------
# The two scenarios, end to end up to the tour
# ---------------------------------------------------------------------------


def plan_milestones(name):
    sc = load_scenario(SCENARIOS / f"{name}.toml")
    world = World.known_from(sc)
    grid = build_risk_grid(world, sc.planner.grid_resolution_m or 2.0 * sc.uav.min_turn_radius_m)
    samples = draw_safe_samples(
        grid,
        world,
        threshold=sc.planner.collision_risk_threshold,
        n_samples=sc.planner.samples,
        survey_alt_m=sc.camera.survey_alt_m,
        min_clearance_m=sc.planner.safety_clearance_m,
        seed=sc.planner.seed,
    )
    k = sc.planner.milestones or milestone_count_heuristic(sc.fence.area_m2, sc.camera.survey_alt_m, sc.camera.fov_deg)
    survey = samples.survey_points_m
    clustering = cluster_milestones(survey[:, :2], k, seed=sc.planner.seed)
    milestones = survey[clustering.medoid_indices]
    tour = order_tour(sc.entry_enu_m, milestones)
    return sc, samples, clustering, milestones, tour


@pytest.mark.parametrize("name, k", [("dtu-paper", 10), ("wide-834x577", 14)])
def test_scenario_milestones_are_well_spread(name, k):
    sc, samples, clustering, milestones, tour = plan_milestones(name)
    assert sc.planner.collision_risk_threshold == 0.5 and len(samples) == 600
    assert len(milestones) == k and len(np.unique(milestones, axis=0)) == k
    assert np.all(milestones[:, 2] == sc.camera.survey_alt_m)
    assert np.all(sc.fence.contains(milestones))
    footprint_m = float(sc.camera.footprint_radius_m(sc.camera.survey_alt_m))  # 104 m
    sep = np.linalg.norm(milestones[:, None, :2] - milestones[None, :, :2], axis=-1)
    np.fill_diagonal(sep, np.inf)
    # Measured: closest pair 119 m (dtu-paper), 110 m (wide); mean sample-to-milestone 55 m in both.
    assert sep.min() > 0.6 * footprint_m
    assert clustering.objective / len(samples.survey_points_m) < footprint_m
    poly = sc.fence.polygon_enu_m
    cells = voronoi_polygons(milestones[:, :2], (*poly.min(axis=0), *poly.max(axis=0)))
    areas = np.array([polygon_area_m2(c) for c in cells])
    assert areas.max() / areas.min() < 4.0
    assert tour.improved_length_m <= tour.greedy_length_m
