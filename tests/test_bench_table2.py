"""Table II bench: the smoothing primitives against brute force, and one small row end to end."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import sitl.bench_table2 as B
from autonomy.risk import build_risk_grid
from autonomy.scenario import load_scenario

SHAPE = (25, 30, 27)
_WORLD = B.synthetic_world(SHAPE, np.random.default_rng(3), 300.0)
_GRID = build_risk_grid(_WORLD, B.RES_M)
_LO = _GRID.origin_m - 0.5 * B.RES_M
_HI = _LO + np.array(SHAPE) * B.RES_M

coord = st.tuples(*(st.floats(0.0, 1.0) for _ in range(3)))


def _point(u):
    return _LO + np.array(u) * (_HI - _LO) * 0.999999


@settings(max_examples=150, deadline=None)
@given(coord, coord, st.sampled_from(["any", "level", "vertical"]))
def test_risk_profile_matches_dense_sampling(u, v, kind):
    a, b = _point(u), _point(v)
    if kind == "level":
        b[2] = a[2]
    elif kind == "vertical":
        b[:2] = a[:2]
    r_max, r_int = B.segments_risk_profile(a, b[None], _GRID)
    t = np.linspace(0.0, 1.0, 40001)
    r = _GRID.risk_at(a + t[:, None] * (b - a))
    # Dense sampling can only miss cells, never add one: the exact max is >= the sampled one.
    assert r_max[0] >= r.max() - 1e-12
    assert math.isclose(r_int[0], r.mean() * np.linalg.norm(b - a), rel_tol=0.0, abs_tol=0.05 * B.RES_M)


@settings(max_examples=150, deadline=None)
@given(coord, coord)
def test_grown_cylinder_miss_implies_clearance(u, v):
    a, b = _point(u), _point(v)
    miss = B.segments_miss_inflated_cylinders(a, b[None], _WORLD.obstacles, B.CLEARANCE_M)[0]
    clear = _WORLD.segment_clearance_m(a[None], b[None])[0]
    if miss:
        assert clear >= B.CLEARANCE_M - 0.05  # segment_clearance_m is exact to its 0.05 m tolerance
    if clear > B.CLEARANCE_M + 0.05 * B.RES_M + 1e-6 and abs(b[2] - a[2]) < 1e-9 and a[2] > _WORLD.obstacles.cyl_height_m.max():
        assert miss  # level and above every roof: nothing to hit


def test_shortcut_keeps_ends_is_free_and_no_costlier():
    rng = np.random.default_rng(0)
    pts = B.safe_samples(_GRID, _WORLD, 40, rng)
    # A zig-zag through safe samples: the raw "path" need not be free, but every kept jump must be.
    path = pts[np.argsort(pts[:, 0])][:12]
    out = B.shortcut_path(path, _GRID, _WORLD, B.RES_M)
    assert np.array_equal(out[0], path[0]) and np.array_equal(out[-1], path[-1])
    idx = [int(np.nonzero(np.all(path == p, axis=1))[0][0]) for p in out]
    assert idx == sorted(idx)
    for i, j in zip(idx[:-1], idx[1:]):
        if j > i + 1:
            assert B.segments_free(path[i], path[j][None], _GRID, _WORLD)[0]
    assert B.path_metric(out, _GRID, B.RES_M) <= B.path_metric(path, _GRID, B.RES_M) * 1.01


def test_shortcut_straightens_an_open_detour():
    # No buildings, no risk: any polyline collapses to its two ends.
    empty = B.synthetic_world((10, 10, 10), np.random.default_rng(0), 0.0)
    grid = build_risk_grid(empty.__class__(empty.fence, B.ObstacleSet()), B.RES_M)
    # Interior cells (the fence border raises the local score of the outer layer).
    path = grid.origin_m + np.array([[20, 20, 20], [50, 25, 30], [60, 70, 40], [70, 70, 60.0]])
    assert np.all(grid.risk_at(path) < B.DELTA)
    out = B.shortcut_path(path, grid, empty.__class__(empty.fence, B.ObstacleSet()), B.RES_M)
    assert len(out) == 2


def test_table2_bench_row_solves_both_queries():
    row = B.run_row(SHAPE, 0, load_scenario(B._SCENARIO).uav, samples=150, k=10, kinematic=False, grid_reps=1)
    assert row["grid_status"] == row["prm_status"] == "found"
    assert row["cspace"] == "25x30x27" and row["prm_nodes"] == 152
    assert row["prm_smoothed_waypoints"] <= row["prm_waypoints"]
    # Smoothing never makes the roadmap path costlier; the grid optimum is over the same free space.
    assert row["prm_cost"] <= row["prm_raw_cost"] + 1e-6
    assert 0.8 < row["cost_ratio"] < 1.5


def test_shortcut_is_the_cheapest_free_subsequence():
    import itertools

    rng = np.random.default_rng(4)
    pts = B.safe_samples(_GRID, _WORLD, 60, rng)
    path = pts[np.argsort(pts[:, 0] + pts[:, 1])][::8][:7]

    def seg_cost(p, q):
        return float(np.linalg.norm(q - p) + B.segments_risk_profile(p, q[None], _GRID)[1][0])

    n = len(path)
    best = math.inf
    for r in range(n - 1):
        for mid in itertools.combinations(range(1, n - 1), r):
            idx = [0, *mid, n - 1]
            jumps = [(i, j) for i, j in zip(idx, idx[1:]) if j > i + 1]
            if all(B.segments_free(path[i], path[j][None], _GRID, _WORLD)[0] for i, j in jumps):
                best = min(best, sum(seg_cost(path[i], path[j]) for i, j in zip(idx, idx[1:])))
    out = B.shortcut_path(path, _GRID, _WORLD, B.RES_M)
    got = sum(seg_cost(p, q) for p, q in zip(out[:-1], out[1:]))
    assert got == pytest.approx(best, rel=1e-9)


def test_risk_roadmap_edges_cost_the_integral_both_ways():
    from autonomy.prm import build_roadmap

    rng = np.random.default_rng(2)
    pts = B.safe_samples(_GRID, _WORLD, 120, rng)
    uav = B._relaxed(load_scenario(B._SCENARIO).uav)
    rm = B.risk_roadmap(build_roadmap(pts, _WORLD, uav, k_neighbors=8, clearance_m=B.CLEARANCE_M), _GRID, B.RES_M)
    src = rm.edge_sources()
    r_max, r_int = B.segments_risk_profile(rm.points_m[src], rm.points_m[rm.indices], _GRID)
    assert np.all(r_max < B.DELTA)
    np.testing.assert_allclose(rm.edge_cost_m, r_int, rtol=1e-9, atol=1e-9)  # w / resolution = 1
