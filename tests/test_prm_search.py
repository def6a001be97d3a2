"""Roadmap edge validity, kNN structure, A* optimality and kinematic corners, grid baseline."""

from __future__ import annotations

import heapq
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra

from autonomy.prm import build_roadmap, connect_points, max_edge_angle_rad, roadmap_from_edges, sub_roadmap
from autonomy.scenario import Cylinder, Fence, UavLimits
from autonomy.search import astar_grid, astar_roadmap, corner_ok, revisit_cost
from autonomy.world import ObstacleSet, World

UAV = UavLimits(
    cruise_speed_mps=30.0,
    min_turn_radius_m=22.0,
    max_climb_rate_mps=8.0,
    max_climb_angle_deg=30.0,
    max_roll_deg=65.0,
    max_pitch_deg=25.0,
    min_pitch_deg=-20.0,
    l1_damping=0.75,
    l1_period_s=15.0,
    declared_turn_radius_m=22.0,
)


def box_world(size_m=400.0, zmin=50.0, zmax=150.0, cylinders=()) -> World:
    poly = np.array([[0.0, 0.0], [size_m, 0.0], [size_m, size_m], [0.0, size_m]])
    return World(Fence(poly, (), zmin, zmax), ObstacleSet.from_obstacles(cylinders))


def l_world() -> World:
    # Concave (L-shaped) fence so segments between inside points can leave it.
    poly = np.array([[0, 0], [400, 0], [400, 200], [200, 200], [200, 400], [0, 400]], float)
    cyl = [
        Cylinder(np.array([100.0, 100.0]), 30.0, 300.0),
        Cylinder(np.array([300.0, 100.0]), 25.0, 90.0),  # lower than the ceiling: can be overflown
        Cylinder(np.array([100.0, 300.0]), 20.0, 300.0),
    ]
    return World(Fence(poly, (), 50.0, 150.0), ObstacleSet.from_obstacles(cyl))


def free_points(world: World, n: int, rng, clearance_m=3.0) -> np.ndarray:
    lo = np.r_[world.fence.polygon_enu_m.min(axis=0), world.fence.min_alt_m]
    hi = np.r_[world.fence.polygon_enu_m.max(axis=0), world.fence.max_alt_m]
    out = np.zeros((0, 3))
    while len(out) < n:
        p = rng.uniform(lo, hi, (4 * n, 3))
        p = p[world.inside(p) & (world.clearance_m(p) > clearance_m)]
        out = np.vstack([out, p])
    return out[:n]


def knn_sets(pts: np.ndarray, k: int) -> list[set]:
    d = np.linalg.norm(pts[:, None] - pts[None], axis=-1)
    np.fill_diagonal(d, np.inf)
    return [set(np.argsort(row)[:k].tolist()) for row in d]


def sample_segment(a, b, step_m=0.5):
    m = int(math.ceil(np.linalg.norm(b - a) / step_m)) + 1
    t = np.linspace(0.0, 1.0, m)[:, None]
    return a + t * (b - a)


# -- roadmap ---------------------------------------------------------------------


def test_roadmap_edges_valid_and_complete_by_brute_force():
    world = l_world()
    rng = np.random.default_rng(0)
    pts = free_points(world, 100, rng)
    k, clearance = 15, 3.0
    rm = build_roadmap(pts, world, UAV, k_neighbors=k, clearance_m=clearance)
    tan_max = math.tan(max_edge_angle_rad(UAV))
    kept = {tuple(e) for e in rm.edges().tolist()}
    knn = knn_sets(pts, k)
    candidates = {(min(i, j), max(i, j)) for i in range(len(pts)) for j in knn[i]}
    assert rm.stats.candidates == len(candidates)
    assert rm.stats.kept == len(kept) == rm.n_edges
    assert kept <= candidates
    removed = {"climb": 0, "fence": 0, "clearance": 0}
    for i, j in sorted(candidates):
        a, b = pts[i], pts[j]
        s = sample_segment(a, b)
        d = b - a
        climb_ok = abs(d[2]) <= tan_max * math.hypot(d[0], d[1])
        inside_ok = bool(world.inside(s).all())
        c = float(world.clearance_m(s).min())  # >= true minimum, within 0.25 m of it
        if (i, j) in kept:
            assert climb_ok and inside_ok, (i, j)
            assert c >= clearance - 0.06, (i, j, c)
        elif not climb_ok:
            removed["climb"] += 1
        elif not inside_ok:
            removed["fence"] += 1
        else:
            # Only a clearance failure remains: the sampled minimum must be (near) below the bound.
            assert c < clearance + 0.3, (i, j, c)
            removed["clearance"] += 1
    assert removed["climb"] == rm.stats.removed_climb
    assert removed["fence"] == rm.stats.removed_fence
    assert removed["clearance"] == rm.stats.removed_clearance
    # The scene is built so every test removes something (else this test could not fail).
    assert min(removed.values()) > 0


def test_knn_degree_bounds_symmetry_and_no_duplicates():
    world = box_world()
    rng = np.random.default_rng(1)
    n, k = 80, 7
    pts = rng.uniform([0, 0, 100], [400, 400, 100], (n, 3))  # level: every candidate flyable
    rm = build_roadmap(pts, world, UAV, k_neighbors=k, clearance_m=3.0)
    deg = rm.degree()
    assert rm.stats.kept == rm.stats.candidates
    assert deg.min() >= k and deg.max() <= n - 1
    knn = knn_sets(pts, k)
    for i in range(n):
        nb = rm.neighbors(i)
        assert i not in nb
        assert len(set(nb.tolist())) == len(nb)
        assert np.all(np.diff(nb) > 0)
        for j in nb.tolist():
            assert j in knn[i] or i in knn[j]
            assert i in rm.neighbors(j)
        np.testing.assert_allclose(rm.neighbor_lengths_m(i), np.linalg.norm(pts[nb] - pts[i], axis=1))
    # Union of kNN lists exactly.
    expect = {(min(i, j), max(i, j)) for i in range(n) for j in knn[i]}
    assert {tuple(e) for e in rm.edges().tolist()} == expect


def test_roadmap_small_inputs_and_duplicates():
    world = box_world()
    one = build_roadmap([[10.0, 10.0, 100.0]], world, UAV, k_neighbors=5, clearance_m=1.0)
    assert one.n_nodes == 1 and one.n_edges == 0
    pts = np.array([[10, 10, 100], [10, 10, 100], [60, 10, 100]], float)
    rm = build_roadmap(pts, world, UAV, k_neighbors=5, clearance_m=1.0)
    assert rm.stats.removed_degenerate == 1
    assert {tuple(e) for e in rm.edges().tolist()} == {(0, 2), (1, 2)}


def test_connect_points_adds_nodes_without_touching_old_edges():
    world = l_world()
    rng = np.random.default_rng(5)
    pts = free_points(world, 120, rng)
    extra = free_points(world, 3, rng)
    k = 8
    rm = build_roadmap(pts, world, UAV, k_neighbors=k, clearance_m=3.0)
    rm2 = connect_points(rm, extra, world, UAV, k, 3.0)
    assert rm2.n_nodes == 123
    old = {tuple(e) for e in rm.edges().tolist()}
    new = {tuple(e) for e in rm2.edges().tolist()}
    assert old <= new
    added = new - old
    assert added and all(max(e) >= 120 for e in added)
    allp = np.vstack([pts, extra])
    knn = knn_sets(allp, k)
    full = build_roadmap(allp, world, UAV, k_neighbors=k, clearance_m=3.0)
    full_edges = {tuple(e) for e in full.edges().tolist()}
    for i, j in added:
        assert i in knn[j] or (i >= 120 and j in knn[i])  # j > i, so j is a new node
        assert (i, j) in full_edges  # the same filters decide
    assert rm2.stats.candidates > rm.stats.candidates


# -- A* on roadmaps ----------------------------------------------------------------


def headings(pts, path):
    d = np.diff(pts[path], axis=0)
    return np.arctan2(d[:, 1], d[:, 0]), np.hypot(d[:, 0], d[:, 1])


def brute_force_states(rm, start, goal, node_cost, R, start_heading=None, start_straight=math.inf):
    """Dijkstra over (node, predecessor) states with the scalar tan-form corner rule."""
    pts = rm.points_m
    if start == goal:
        return 0.0
    dist = {(start, -1): 0.0}
    heap = [(0.0, start, -1)]
    done = set()
    while heap:
        g, n, p = heapq.heappop(heap)
        if (n, p) in done:
            continue
        done.add((n, p))
        if n == goal:
            return g
        for m, L in zip(rm.neighbors(n).tolist(), rm.neighbor_lengths_m(n).tolist()):
            dx, dy = pts[m, :2] - pts[n, :2]
            h_out, l_out = math.atan2(dy, dx), math.hypot(dx, dy)
            if p >= 0:
                ex, ey = pts[n, :2] - pts[p, :2]
                ok = corner_ok(math.atan2(ey, ex), math.hypot(ex, ey), h_out, l_out, R)
            elif start_heading is not None:
                ok = corner_ok(start_heading, start_straight, h_out, l_out, R)
            else:
                ok = True
            if not ok:
                continue
            ng = g + L + node_cost[m]
            if ng < dist.get((m, n), math.inf):
                dist[(m, n)] = ng
                heapq.heappush(heap, (ng, m, n))
    return math.inf


def path_cost(rm, path, node_cost):
    p = rm.points_m[path]
    return float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum() + sum(node_cost[i] for i in path[1:]))


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**32 - 1))
def test_astar_matches_brute_force_and_corners_are_flyable(seed):
    rng = np.random.default_rng(seed)
    n = int(rng.integers(8, 30))
    k = int(rng.integers(2, 7))
    pts = rng.uniform([0, 0, 95], [400, 400, 105], (n, 3))
    rm = build_roadmap(pts, box_world(), UAV, k_neighbors=k, clearance_m=1.0)
    risk = rng.uniform(0, 1, n)
    visits = rng.integers(0, 3, n)
    K, w = float(rng.uniform(0, 50)), float(rng.uniform(0, 100))
    R = float(rng.choice([0.0, rng.uniform(5, 80)]))
    start, goal = (int(v) for v in rng.integers(0, n, 2))
    heading = float(rng.uniform(-math.pi, math.pi)) if rng.random() < 0.5 else None
    straight = float(rng.choice([math.inf, rng.uniform(10, 200)]))
    res = astar_roadmap(
        rm, start, goal, node_risk=risk, visit_counts=visits, revisit_penalty=K, risk_weight_m=w,
        turn_radius_m=R, start_heading_rad=heading, start_straight_m=straight,
    )
    node_cost = w * risk + revisit_cost(visits, K)
    best = brute_force_states(rm, start, goal, node_cost, R, heading, straight)
    if math.isinf(best):
        assert res.status == "no_path"
        return
    assert res.status == "found"
    assert res.cost == pytest.approx(best, rel=1e-9, abs=1e-9)
    path = res.nodes.tolist()
    assert path[0] == start and path[-1] == goal
    for u, v in zip(path, path[1:]):
        assert v in rm.neighbors(u)
    assert res.cost == pytest.approx(path_cost(rm, path, node_cost), rel=1e-9, abs=1e-9)
    hd, hl = headings(rm.points_m, path)
    for i in range(len(hd) - 1):
        assert corner_ok(hd[i], hl[i], hd[i + 1], hl[i + 1], R)
    if heading is not None and len(hd):
        assert corner_ok(heading, straight, hd[0], hl[0], R)


def _same_result(a, b):
    # A failed search's expansions depend on which earlier failures each roadmap remembers (a
    # search from inside an exhausted one is not run again: 0 expansions); all else must agree.
    assert a.status == b.status and (a.expansions == b.expansions or a.status == "no_path")
    assert a.nodes.tolist() == b.nodes.tolist()
    assert a.cost == b.cost or (math.isinf(a.cost) and math.isinf(b.cost))
    assert [x.tolist() for x in a.alternatives] == [x.tolist() for x in b.alternatives]


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**32 - 1))
def test_filtered_roadmap_searches_exactly_as_a_fresh_one(seed):
    """sub_roadmap gives the CSR of roadmap_from_edges, and the heading-constrained A* over it (on
    the base's adjacency with the other edges blocked, reusing earlier searches of the same base
    where no examined edge changed) returns what a search over a freshly built roadmap returns."""
    rng = np.random.default_rng(seed)
    n = int(rng.integers(20, 90))
    pts = rng.uniform([0, 0, 95], [400, 400, 105], (n, 3))
    rm = build_roadmap(pts, box_world(), UAV, k_neighbors=int(rng.integers(3, 12)), clearance_m=1.0)
    if rm.n_edges == 0:
        return
    keep1 = rng.random(rm.n_edges) < rng.uniform(0.5, 1.0)
    sub1 = sub_roadmap(rm, keep1)
    keep2 = rng.random(sub1.n_edges) < 0.9
    sub2 = sub_roadmap(sub1, keep2)  # a filter of a filter: still linked to rm
    fresh0 = roadmap_from_edges(pts, rm.edges())  # rm's own searches are reused too: compare with a copy
    fresh1 = roadmap_from_edges(pts, rm.edges()[keep1])
    fresh2 = roadmap_from_edges(pts, fresh1.edges()[keep2])
    for sub, fresh in ((sub1, fresh1), (sub2, fresh2)):
        assert sub.base is rm
        for f in ("indptr", "indices", "length_m", "reverse_edge"):  # (the reverse map renumbered from the base's)
            assert np.array_equal(getattr(sub, f), getattr(fresh, f))
    R = float(rng.uniform(5, 60))
    queries = []
    for _ in range(4):
        start, goal = (int(v) for v in rng.integers(0, n, 2))
        heading = float(rng.uniform(-math.pi, math.pi)) if rng.random() < 0.5 else None
        queries.append(dict(start=start, goal=goal, node_risk=rng.uniform(0, 1, n), visit_counts=rng.integers(0, 2, n),
                            start_heading_rad=heading, goal_arrivals=int(rng.choice([1, 4])),
                            turn_weight_m=float(rng.choice([0.0, 40.0]))))
    # Interleaved and repeated, so that searches are reused across the filtered roadmaps.
    for q in queries + queries[::-1]:
        for rmap, ref in ((sub1, fresh1), (rm, fresh0), (sub2, fresh2), (sub1, fresh1)):
            kw = dict(q, revisit_penalty=20.0, risk_weight_m=30.0, turn_radius_m=R)
            start, goal = kw.pop("start"), kw.pop("goal")
            _same_result(astar_roadmap(rmap, start, goal, **kw), astar_roadmap(ref, start, goal, **kw))


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**32 - 1))
def test_a_joined_node_derives_what_a_fresh_roadmap_computes(seed):
    """join_points with one node splices the parent's derived data (search lists, reverse map,
    state adjacency) instead of computing it over every edge: all of it equals a roadmap built
    from the same edges, bit for bit, and so do the searches (a node on a node, vertical edges
    without a heading, neighbours whose rows were empty, a joined roadmap filtered again)."""
    from autonomy.prm import StateAdjacency, join_points

    rng = np.random.default_rng(seed)
    n = int(rng.integers(15, 80))
    pts = rng.uniform([0, 0, 95], [400, 400, 105], (n, 3))
    if rng.random() < 0.5:  # a point straight above another: an edge without horizontal extent
        pts[1] = pts[0] + [0.0, 0.0, 3.0]
    rm = build_roadmap(pts, box_world(), UAV, k_neighbors=int(rng.integers(2, 10)), clearance_m=1.0)
    if rng.random() < 0.5:  # some nodes without any edge
        rm = roadmap_from_edges(pts, rm.edges()[rng.random(rm.n_edges) < 0.6])
    R = float(rng.choice([0.0, 22.0, float(rng.uniform(5, 60))]))
    if rng.random() < 0.7:
        rm.state_adjacency(R)  # the parent's made first (as the plan's is) or on demand
    new = pts[int(rng.integers(0, n))].copy() if rng.random() < 0.3 else rng.uniform([0, 0, 95], [400, 400, 105])
    joined = join_points(rm, new[None, :], UAV, int(rng.integers(1, 12)))
    assert joined.joined is not None
    fresh = roadmap_from_edges(joined.points_m, joined.edges())
    for f in ("indptr", "indices", "length_m", "reverse_edge"):
        assert np.array_equal(getattr(joined, f), getattr(fresh, f)), f
    for a, b in zip(joined.search_lists, fresh.search_lists):
        assert np.array_equal(np.asarray(a), np.asarray(b))
    assert joined.step_m == fresh.step_m
    ja, fa = joined.state_adjacency(R), StateAdjacency.build(fresh, R)
    assert ja.cmin == fa.cmin and ja.theta == fa.theta and ja.half == fa.half
    assert np.array_equal(ja.theta_a, fa.theta_a)
    assert np.array_equal(ja.cone_order, fa.cone_order) and np.array_equal(ja.cone_ptr, fa.cone_ptr)
    for u in range(joined.n_nodes):
        assert ja.rows[u] == fa.rows[u] and ja.cone_rows[u] == fa.cone_rows[u] and ja.cone_theta[u] == fa.cone_theta[u]
    sub = sub_roadmap(joined, rng.random(joined.n_edges) < 0.8)
    fresh_sub = roadmap_from_edges(joined.points_m, sub.edges())
    N = joined.n_nodes
    for _ in range(3):
        start, goal = (int(v) for v in rng.integers(0, N, 2))
        if rng.random() < 0.5:
            start = N - 1
        kw = dict(node_risk=rng.uniform(0, 1, N), visit_counts=rng.integers(0, 2, N), revisit_penalty=20.0,
                  risk_weight_m=30.0, turn_radius_m=R,
                  start_heading_rad=float(rng.uniform(-math.pi, math.pi)) if rng.random() < 0.5 else None)
        _same_result(astar_roadmap(joined, start, goal, **kw), astar_roadmap(fresh, start, goal, **kw))
        _same_result(astar_roadmap(sub, start, goal, **kw), astar_roadmap(fresh_sub, start, goal, **kw))


def test_state_search_equals_node_search_without_turn_limit():
    rng = np.random.default_rng(11)
    pts = rng.uniform([0, 0, 95], [400, 400, 105], (200, 3))
    rm = build_roadmap(pts, box_world(), UAV, k_neighbors=8, clearance_m=1.0)
    kw = dict(node_risk=rng.uniform(0, 1, 200), visit_counts=np.zeros(200, int), revisit_penalty=0.0, risk_weight_m=30.0)
    a = astar_roadmap(rm, 0, 1, turn_radius_m=0.0, **kw)
    b = astar_roadmap(rm, 0, 1, turn_radius_m=0.0, start_heading_rad=0.3, **kw)  # forces the state search
    assert a.status == b.status == "found"
    assert a.cost == pytest.approx(b.cost)
    c = astar_roadmap(rm, 0, 1, turn_radius_m=40.0, **kw)
    assert c.status == "found" and c.cost >= a.cost - 1e-9


def corridor_roadmap():
    # Two routes from S (0) to G (1): north corridor (shorter) and south corridor.
    xs = np.arange(50.0, 400.0, 50.0)
    north = np.stack([xs, np.full_like(xs, 230.0), np.full_like(xs, 100.0)], axis=1)
    south = np.stack([xs, np.full_like(xs, 160.0), np.full_like(xs, 100.0)], axis=1)
    pts = np.vstack([[[0.0, 200.0, 100.0], [400.0, 200.0, 100.0]], north, south])
    return build_roadmap(pts, box_world(), UAV, k_neighbors=4, clearance_m=1.0), len(xs)


@pytest.mark.parametrize("R", [0.0, 22.0])
def test_revisit_penalty_steers_second_leg_off_used_nodes(R):
    rm, m = corridor_roadmap()
    n = rm.n_nodes
    risk = np.zeros(n)
    visits = np.zeros(n, int)
    kw = dict(node_risk=risk, revisit_penalty=1000.0, risk_weight_m=10.0, turn_radius_m=R)
    first = astar_roadmap(rm, 0, 1, visit_counts=visits, **kw)
    assert first.status == "found"
    used = set(first.nodes.tolist()[1:-1])
    assert used and used <= set(range(2, 2 + m))  # the north corridor
    np.add.at(visits, first.nodes, 1)
    second = astar_roadmap(rm, 0, 1, visit_counts=visits, **kw)
    assert second.status == "found"
    assert not used & set(second.nodes.tolist())
    # Without the penalty the second leg repeats the first (so the test above can fail).
    again = astar_roadmap(rm, 0, 1, visit_counts=visits, **{**kw, "revisit_penalty": 0.0})
    assert set(again.nodes.tolist()[1:-1]) == used


def test_revisit_cost_is_zero_for_unvisited_nodes():
    np.testing.assert_allclose(revisit_cost([0, 1, 2, 3], 1000.0), [0.0, 1000.0, 1000.0 * math.e, 1000.0 * math.e**2])


def test_no_path_when_goal_disconnected_and_budget():
    rng = np.random.default_rng(2)
    a = rng.uniform([0, 0, 95], [60, 60, 105], (6, 3))
    b = rng.uniform([340, 340, 95], [400, 400, 105], (6, 3))
    rm = build_roadmap(np.vstack([a, b]), box_world(), UAV, k_neighbors=3, clearance_m=1.0)
    kw = dict(node_risk=np.zeros(12), visit_counts=np.zeros(12, int), revisit_penalty=1.0, risk_weight_m=1.0)
    for R in (0.0, 22.0):
        r = astar_roadmap(rm, 0, 11, turn_radius_m=R, **kw)
        assert r.status == "no_path" and len(r.nodes) == 0 and math.isinf(r.cost)
        assert astar_roadmap(rm, 0, 5, turn_radius_m=R, **kw).status == "found"
    assert astar_roadmap(rm, 0, 5, turn_radius_m=0.0, max_expansions=0, **kw).status == "budget"


def test_start_heading_forbids_reversal():
    # A straight line of nodes: arriving at node 0 heading away from the others, nothing is flyable.
    pts = np.array([[100.0 + 60 * i, 200.0, 100.0] for i in range(4)])
    rm = build_roadmap(pts, box_world(), UAV, k_neighbors=3, clearance_m=1.0)
    kw = dict(node_risk=np.zeros(4), visit_counts=np.zeros(4, int), revisit_penalty=0.0, risk_weight_m=0.0, turn_radius_m=22.0)
    assert astar_roadmap(rm, 0, 3, start_heading_rad=math.pi, **kw).status == "no_path"
    assert astar_roadmap(rm, 0, 3, start_heading_rad=0.0, **kw).nodes.tolist() == [0, 3]  # k = 3 joins all
    assert astar_roadmap(rm, 0, 3, **kw).status == "found"


def test_same_start_and_goal():
    rm, _ = corridor_roadmap()
    n = rm.n_nodes
    r = astar_roadmap(rm, 3, 3, node_risk=np.ones(n), visit_counts=np.ones(n, int), revisit_penalty=5.0, risk_weight_m=9.0, turn_radius_m=22.0)
    assert r.status == "found" and r.nodes.tolist() == [3] and r.cost == 0.0 and r.length_m == 0.0
    g = astar_grid(np.zeros((3, 3, 3)), 10.0, (1, 1, 1), (1, 1, 1), risk_weight_m=1.0)
    assert g.status == "found" and g.nodes.tolist() == [[1, 1, 1]] and g.cost == 0.0


# -- grid baseline -------------------------------------------------------------------


def grid_dijkstra(risk, res, start, goal, w, thr):
    shape = risk.shape
    n = risk.size
    idx = np.arange(n).reshape(shape)
    rows, cols, vals = [], [], []
    for di in (-1, 0, 1):
        for dj in (-1, 0, 1):
            for dk in (-1, 0, 1):
                if not (di or dj or dk):
                    continue
                src = idx[max(0, -di) : shape[0] - max(0, di), max(0, -dj) : shape[1] - max(0, dj), max(0, -dk) : shape[2] - max(0, dk)]
                dst = idx[max(0, di) : shape[0] - max(0, -di), max(0, dj) : shape[1] - max(0, -dj), max(0, dk) : shape[2] - max(0, -dk)]
                s, d = src.ravel(), dst.ravel()
                ok = (risk.ravel()[s] < thr) & (risk.ravel()[d] < thr)
                rows.append(s[ok])
                cols.append(d[ok])
                vals.append(res * math.sqrt(di * di + dj * dj + dk * dk) + w * risk.ravel()[d[ok]])
    m = csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(n, n))
    dist = dijkstra(m, indices=int(idx[start]))
    return dist[idx[goal]]


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**32 - 1))
def test_grid_astar_optimal_vs_dijkstra(seed):
    rng = np.random.default_rng(seed)
    shape = tuple(int(v) for v in rng.integers(3, 8, 3))
    risk = rng.uniform(0, 1, shape) ** 2
    risk[rng.uniform(size=shape) < 0.25] = 1.0
    start = tuple(int(rng.integers(0, s)) for s in shape)
    goal = tuple(int(rng.integers(0, s)) for s in shape)
    risk[start] = risk[goal] = 0.1
    res_m, w, thr = 10.0, float(rng.uniform(0, 40)), 0.9
    r = astar_grid(risk, res_m, start, goal, risk_weight_m=w, blocked_threshold=thr)
    best = grid_dijkstra(risk, res_m, start, goal, w, thr)
    if start == goal:
        assert r.cost == 0.0
        return
    if math.isinf(best):
        assert r.status == "no_path"
        return
    assert r.status == "found"
    assert r.cost == pytest.approx(best, rel=1e-9)
    cells = r.nodes
    assert tuple(cells[0]) == start and tuple(cells[-1]) == goal
    steps = np.diff(cells, axis=0)
    assert np.all(np.abs(steps).max(axis=1) == 1)
    assert np.all(risk[tuple(cells.T)] < thr)


def test_grid_blocked_goal_and_bad_index():
    risk = np.zeros((4, 4, 4))
    risk[:, 2, :] = 1.0  # a wall
    assert astar_grid(risk, 10.0, (0, 0, 0), (3, 3, 3), risk_weight_m=1.0).status == "no_path"
    risk[3, 3, 3] = 1.0
    assert astar_grid(risk, 10.0, (0, 0, 0), (3, 3, 3), risk_weight_m=1.0).status == "no_path"
    with pytest.raises(ValueError):
        astar_grid(risk, 10.0, (0, 0, 0), (4, 0, 0), risk_weight_m=1.0)


def test_edge_costs_enter_the_step_cost_as_dijkstra_says():
    from autonomy.prm import with_edge_costs

    rng = np.random.default_rng(5)
    pts = rng.uniform([0, 0, 95], [400, 400, 105], (120, 3))
    rm = build_roadmap(pts, box_world(), UAV, k_neighbors=6, clearance_m=1.0)
    rm = with_edge_costs(rm, rng.uniform(0, 80, len(rm.indices)))
    risk = rng.uniform(0, 1, rm.n_nodes)
    w = 30.0
    src = rm.edge_sources()
    W = csr_matrix((rm.length_m + rm.edge_cost_m + w * risk[rm.indices], rm.indices, rm.indptr), shape=(rm.n_nodes,) * 2)
    d = dijkstra(W, indices=0)
    for goal in range(1, rm.n_nodes, 7):
        res = astar_roadmap(rm, 0, goal, node_risk=risk, visit_counts=np.zeros(rm.n_nodes), revisit_penalty=0.0,
                            risk_weight_m=w, turn_radius_m=0.0)
        if math.isinf(d[goal]):
            assert res.status == "no_path"
        else:
            assert res.cost == pytest.approx(d[goal], rel=1e-9)
    assert len(src) == len(rm.edge_cost_m)
    with pytest.raises(ValueError):
        with_edge_costs(rm, -np.ones(len(rm.indices)))


def test_heading_cone_holds_every_flyable_successor():
    # The cone slice of a state must contain every out-edge that passes the corner test.
    rng = np.random.default_rng(9)
    pts = rng.uniform([0, 0, 95], [400, 400, 105], (150, 3))
    rm = build_roadmap(pts, box_world(), UAV, k_neighbors=10, clearance_m=1.0)
    from bisect import bisect_left, bisect_right

    for R in (5.0, 22.0, 80.0):
        adj = rm.state_adjacency(R)
        _, ind, _, ux, uy, _ = rm.search_lists
        for s in range(len(ind)):
            u, a = ind[s], adj.half[s]
            ok = {e for e, v, l, x, y, c in adj.rows[u] if ux[s] * x + uy[s] * y >= max(c, adj.cmin[s])}
            if a >= math.pi:
                cone = {r[0] for r in adj.rows[u]}
            else:
                lo = adj.theta[s] - a
                lo += 2 * math.pi if lo < -math.pi else 0.0
                i = bisect_left(adj.cone_theta[u], lo)
                cone = {r[0] for r in adj.cone_rows[u][i:bisect_right(adj.cone_theta[u], lo + 2 * a, i)]}
            assert ok <= cone


def test_world_inside_is_fence_contains_on_random_and_boundary_points():
    """World.inside takes a shortcut past the fence's boundary-distance pass; the answer is the same."""
    rng = np.random.default_rng(5)
    for world in (box_world(), l_world()):
        fence = world.fence
        poly = fence.polygon_enu_m
        lo, hi = poly.min(axis=0) - 30.0, poly.max(axis=0) + 30.0
        p = np.column_stack([rng.uniform(lo, hi, (20000, 2)), rng.uniform(fence.min_alt_m - 20, fence.max_alt_m + 20, 20000)])
        k = rng.integers(0, len(poly), 2000)
        on_edge = poly[k] + rng.uniform(0, 1, (2000, 1)) * (np.roll(poly, -1, axis=0)[k] - poly[k])
        z = rng.choice([fence.min_alt_m, fence.max_alt_m, fence.max_alt_m + 1e-9, fence.min_alt_m - 2e-9, 100.0], 2000 + len(poly))
        q = np.column_stack([np.vstack([on_edge, poly]), z])
        for pts in (p, q, p.reshape(100, 200, 3)):
            assert np.array_equal(world.inside(pts), fence.contains(pts))


def test_a_search_from_inside_an_exhausted_one_fails_without_searching():
    """A heading-constrained search that empties its heap short of the goal is remembered: the same
    search again, or one from a start whose first states it closed, is no_path at once (0
    expansions); searches it cannot speak for (another goal, a start it never reached) still run
    and give what a fresh roadmap gives.

    The goal is connected over the nodes (the node-graph heuristic is finite, the search runs) but
    not flyably: the only way to it leaves a straight line at 90 deg by a 10 m edge, a corner no
    22 m turn fits, and the line ends in dead ends (no reversal at R > 0)."""
    pts = np.array([[0, 0, 100], [200, 0, 100], [400, 0, 100],  # the line
                    [200, 10, 100], [200, 210, 100], [200, 410, 100]], float)  # the branch to the goal 5
    rm = roadmap_from_edges(pts, np.array([[0, 1], [1, 2], [1, 3], [3, 4], [4, 5]]))
    kw = dict(node_risk=np.zeros(6), visit_counts=np.zeros(6, int), revisit_penalty=1.0, risk_weight_m=1.0,
              turn_radius_m=22.0)
    first = astar_roadmap(rm, 0, 5, **kw)
    assert first.status == "no_path" and first.expansions > 0
    again = astar_roadmap(rm, 0, 5, **kw)
    assert again.status == "no_path" and again.expansions == 0
    for start in (0, 2):  # every start on the line: no_path, as a fresh roadmap says
        fresh = roadmap_from_edges(pts, rm.edges())
        for heading in (None, 0.0, math.pi):
            r = astar_roadmap(rm, start, 5, start_heading_rad=heading, **kw)
            assert r.status == astar_roadmap(fresh, start, 5, start_heading_rad=heading, **kw).status == "no_path"
    fresh = roadmap_from_edges(pts, rm.edges())
    for start, goal in ((0, 2), (3, 5), (5, 3), (1, 5)):
        res = astar_roadmap(rm, start, goal, **kw)
        assert res.status == "found"
        _same_result(res, astar_roadmap(fresh, start, goal, **kw))


def test_a_goal_cut_off_over_the_nodes_is_no_path_without_searching():
    """The heuristic is the cost to the goal over the nodes: a goal no node path reaches is known
    unreachable before any state is expanded."""
    rng = np.random.default_rng(2)
    a = rng.uniform([0, 0, 95], [60, 60, 105], (6, 3))
    b = rng.uniform([340, 340, 95], [400, 400, 105], (6, 3))
    rm = build_roadmap(np.vstack([a, b]), box_world(), UAV, k_neighbors=3, clearance_m=1.0)
    kw = dict(node_risk=np.zeros(12), visit_counts=np.zeros(12, int), revisit_penalty=1.0, risk_weight_m=1.0,
              turn_radius_m=22.0)
    for start in range(6):
        r = astar_roadmap(rm, start, 11, **kw)
        assert r.status == "no_path" and r.expansions == 0


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**32 - 1))
def test_leg_arrivals_searched_on_demand_are_the_full_searchs(seed):
    """The tour's leg search stops at the first arrival and searches the others only when asked:
    its first path, and all of them once asked, are what one search for every arrival returns."""
    from autonomy.planner import _LegSearch

    rng = np.random.default_rng(seed)
    n = int(rng.integers(20, 90))
    pts = rng.uniform([0, 0, 95], [400, 400, 105], (n, 3))
    rm = build_roadmap(pts, box_world(), UAV, k_neighbors=int(rng.integers(3, 12)), clearance_m=1.0)
    fresh = roadmap_from_edges(pts, rm.edges())
    risk = rng.uniform(0, 1, n)
    R = float(rng.uniform(5, 60))
    search = _LegSearch(rm, risk, 20.0, 30.0, R, box_world(), None, arrivals=8, turn_weight_m=40.0)
    for _ in range(4):
        start, goal = (int(v) for v in rng.integers(0, n, 2))
        visits = rng.integers(0, 2, n)
        prev = np.array([int(rng.integers(0, n)), start]) if rng.random() < 0.5 and start != goal else None
        if prev is not None and prev[0] == prev[1]:
            prev = None
        legs = search.leg(start, goal, visits, prev)
        heading, straight = (None, math.inf) if prev is None else search.heading_of(prev)
        full = astar_roadmap(fresh, start, goal, node_risk=risk, visit_counts=visits, revisit_penalty=20.0,
                             risk_weight_m=30.0, turn_radius_m=R, start_heading_rad=heading, start_straight_m=straight,
                             goal_arrivals=8, turn_weight_m=40.0)
        if full.status != "found":
            assert not legs
            continue
        want = [x.tolist() for x in (full.alternatives or (full.nodes,))]
        assert legs[0].tolist() == want[0]
        visits[:] = 0  # the later search must use the counts of the call, not of now
        assert [x.tolist() for x in legs] == want and len(legs) == len(want)
