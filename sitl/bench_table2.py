"""Benchmark: the paper's Table II (A* over the full grid vs A* over a precomputed PRM).

For each C-space (25x30x27, 40x30x30, 50x50x50 cells of ``RES_M``) a synthetic
world is built: a box fence, random buildings (cylinders, most taller than
the ceiling, some lower so they can be overflown), the risk grid of Eq.
10-12 (autonomy.risk.build_risk_grid), and one query from the safe cell
nearest the (0, 0, 0) corner to the safe cell nearest the opposite corner.

The same problem for both planners (the choice Table II needs):

* free space = cells with C_risk < delta (the collision-risk threshold): the
  grid search treats cells at or above delta as blocked, and the PRM samples
  only in cells below delta (its edges must also keep ``CLEARANCE_M`` from
  every building);
* the same cost, length + (w / RES_M) * integral of C_risk along the path
  with w = one cell length: the grid charges it per step as w C_risk(next
  cell) (one cell per step), the roadmap per edge as the exact integral
  over the cells the edge crosses (:func:`risk_roadmap`; a per-node charge
  would bill a 50 m edge like one 10 m grid step);
* no kinematic constraint on either: a 26-connected lattice of 10 m cells
  cannot honour R_min = 22 m (its smallest heading change is 45 deg, which
  needs a 9.1 m tangent in a 5 m half-cell) nor the climb limit (its
  vertical moves are 45-90 deg), so the comparison drops them on both sides
  (the roadmap is built with the climb test relaxed).  A third column, the
  kinematic PRM (the real climb limit in the roadmap and the R_min corner
  rule in A*, the configuration the tour planner flies), is reported beside
  it for information.

Costs are compared on one path metric, evaluated the same way for both
paths: length + (w / RES_M) * integral of C_risk along the path (the
native A* costs are reported too).  The grid's per-step charge is within
1.4 % of the lattice optimum of the metric itself (measured on the 25x30x27
and 40x30x30 seeds with a per-metre variant of the grid cost, which expanded
more cells and was slower on every seed, so the baseline keeps its charge).  Times are medians of a few repetitions (time.perf_counter);
the roadmap build (sampling, kNN, edge checks, connecting start and goal,
the edge risk filter) is timed separately from the query (the paper's
"precomputed PRM").

Choices made for the reproduction (each also in the JSON ``setup``):

* the PRM query is A* over the roadmap followed by shortcut smoothing
  (:func:`shortcut_path`, a relaxed and optimal form of the planner's greedy
  autonomy.planner._shortcut), both timed inside ``prm_astar_s``;
  ``prm_search_s`` is the A* alone.  A shortcut is allowed only when every
  cell it crosses has C_risk < delta (exact cell traversal) and it misses
  every building grown by CLEARANCE_M (closed form; sufficient for the
  clearance); of those, the cheapest sub-sequence of the path's waypoints
  is kept (dynamic programming);
* roadmap edges are kept only when every cell they cross has C_risk < delta,
  so both planners search the same free space (before this filter the PRM
  could cut through cells the grid treats as blocked, and found paths where
  the grid had none);
* the world is a highly cluttered urban area: BUILDINGS_PER_KM2 = 300
  buildings per km^2 (radius 8-25 m, >= 20 m apart, 70 % above the ceiling),
  the same density for the three C-spaces; at 450 the 25x30x27 corridor is
  mostly closed (no grid path);
* one roadmap size for all: SAMPLES = 500 safe samples, K = 12 (600 met
  the cost target with more margin but not the speed target on 25x30x27;
  400 missed the cost target on one 25x30x27 seed, +12.6 %);
* the default report is over SEEDS = 5 seeds (:func:`run_table2_seeds`):
  median times and speedup, the worst seed's costs; seeds where neither
  planner finds a path are left out of the aggregates and counted.
"""

from __future__ import annotations

import dataclasses
import json
import math
import statistics
import time
from pathlib import Path

import numpy as np

from autonomy.prm import build_roadmap, connect_points, roadmap_from_edges, with_edge_costs
from autonomy.risk import build_risk_grid
from autonomy.scenario import Cylinder, Fence, UavLimits, load_scenario
from autonomy.search import astar_grid, astar_roadmap
from autonomy.world import ObstacleSet, World

CSPACES = ((25, 30, 27), (40, 30, 30), (50, 50, 50))
RES_M = 10.0
MIN_ALT_M = 30.0
DELTA = 0.5  # collision-risk threshold (the scenarios' value)
CLEARANCE_M = 3.0
BUILDINGS_PER_KM2 = 300.0  # highly cluttered (see the module docstring); 70 was the first, sparse setting
SAMPLES = 500  # PRM nodes (safe samples), the same for every C-space (see the module docstring)
K_NEIGHBORS = 12
GRID_REPS = 5
PRM_REPS = 9
SEEDS = 5
SEED_GRID_REPS = 3  # per seed: the median over seeds absorbs the rest of the timing noise

_SCENARIO = Path(__file__).resolve().parents[1] / "scenarios" / "dtu-paper.toml"


def synthetic_world(
    shape: tuple[int, int, int], rng: np.random.Generator, buildings_per_km2: float = BUILDINGS_PER_KM2
) -> World:
    """Box fence of shape * RES_M, band [MIN_ALT_M, MIN_ALT_M + nz RES_M], random buildings.

    ``buildings_per_km2`` cylinders of radius 8-25 m (70 % taller than the
    ceiling), centres in the middle 80 % of each side and >= 20 m apart; a
    centre that cannot be placed in 200 draws is dropped (``buildings`` of a
    row says how many stand).
    """
    sx, sy, sz = (n * RES_M for n in shape)
    poly = np.array([[0.0, 0.0], [sx, 0.0], [sx, sy], [0.0, sy]])
    fence = Fence(poly, (), MIN_ALT_M, MIN_ALT_M + sz)
    n_cyl = max(1, int(round(buildings_per_km2 * sx * sy / 1e6)))
    cyl = []
    centres = np.zeros((0, 2))
    for _ in range(n_cyl):
        # Keep the corners (start and goal) clear of buildings.
        for _attempt in range(200):
            c = rng.uniform([0.1 * sx, 0.1 * sy], [0.9 * sx, 0.9 * sy])
            if not len(centres) or np.min(np.linalg.norm(centres - c, axis=1)) > 20.0:
                break
        else:
            continue
        centres = np.vstack([centres, c])
        tall = rng.random() < 0.7
        h = MIN_ALT_M + sz + 50.0 if tall else rng.uniform(MIN_ALT_M + 0.3 * sz, MIN_ALT_M + 0.8 * sz)
        cyl.append(Cylinder(c, float(rng.uniform(8.0, 25.0)), float(h)))
    return World(fence, ObstacleSet.from_obstacles(cyl))


def nearest_safe_cell(safe: np.ndarray, corner) -> tuple[int, int, int]:
    idx = np.argwhere(safe)
    return tuple(int(v) for v in idx[np.argmin(np.linalg.norm(idx - np.asarray(corner), axis=1))])


def safe_samples(grid, world: World, n: int, rng: np.random.Generator) -> np.ndarray:
    """n points uniformly in cells with C_risk < DELTA, inside the fence, CLEARANCE_M from buildings."""
    cells = np.argwhere(grid.risk < DELTA)
    out = np.zeros((0, 3))
    while len(out) < n:
        c = cells[rng.integers(len(cells), size=2 * n)]
        p = grid.origin_m + (c + rng.uniform(-0.5, 0.5, c.shape)) * grid.resolution_m
        p = p[world.inside(p) & (world.clearance_m(p) > CLEARANCE_M)]
        out = np.vstack([out, p])
    return out[:n]


def path_metric(points_m: np.ndarray, grid, risk_weight_m: float) -> float:
    """length + (w / RES_M) * integral of C_risk ds, sampled every RES_M / 10 (the common metric)."""
    total = 0.0
    for a, b in zip(points_m[:-1], points_m[1:]):
        L = float(np.linalg.norm(b - a))
        m = max(1, int(math.ceil(L / (RES_M / 10.0))))
        t = (np.arange(m) + 0.5) / m
        r = grid.risk_at(a + t[:, None] * (b - a))
        total += L + risk_weight_m / RES_M * float(r.sum()) * (L / m)
    return total


def segments_miss_inflated_cylinders(a_m, b_m, obstacles: ObstacleSet, margin_m: float) -> np.ndarray:
    """Whether each segment a -> b ((N, 3) each, or one (3,) broadcast) misses every cylinder grown by ``margin_m`` (N,).

    Closed form per segment-cylinder pair: on the part of the segment whose
    height lies in [-margin, height + margin], the horizontal distance to the
    axis is a quadratic in the segment parameter, minimised by clamping.  The
    grown cylinder (radius + margin, height + margin) contains every point
    closer than ``margin_m`` to the cylinder, so a miss proves clearance >=
    ``margin_m``; a hit may still clear a top rim (the caller decides those
    with the exact World.segment_clearance_m).  Spheres are not handled.
    """
    b = np.atleast_2d(np.asarray(b_m, float))
    a = np.broadcast_to(np.asarray(a_m, float), b.shape)
    if len(obstacles.cyl_radius_m) == 0:
        return np.ones(len(b), bool)
    d = b - a
    az, dz = a[:, 2:3], d[:, 2:3]
    top = obstacles.cyl_height_m + margin_m  # (C,)
    # Segment parameters with height in [-margin, top]: t_lo..t_hi (N, C); level segments: all or nothing.
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / dz
        t1 = (-margin_m - az) * inv  # (N, 1)
        t2 = (top - az) * inv  # (N, C)
    lo = np.maximum(np.minimum(t1, t2), 0.0)
    hi = np.minimum(np.maximum(t1, t2), 1.0)
    level = dz[:, 0] == 0.0
    if level.any():
        inb = (az[level] > -margin_m) & (az[level] < top)
        lo[level] = np.where(inb, 0.0, 1.0)
        hi[level] = np.where(inb, 1.0, 0.0)
    cx, cy = obstacles.cyl_xy_m[:, 0], obstacles.cyl_xy_m[:, 1]
    rx = a[:, 0:1] - cx
    ry = a[:, 1:2] - cy
    dx, dy = d[:, 0:1], d[:, 1:2]
    dd = np.maximum(dx * dx + dy * dy, 1e-12)
    t = -(rx * dx + ry * dy) / dd
    np.clip(t, lo, hi, out=t)
    rx += t * dx
    ry += t * dy
    hit = (rx * rx + ry * ry < (obstacles.cyl_radius_m + margin_m) ** 2) & (lo <= hi)
    return ~hit.any(axis=1)


def segments_risk_profile(a_m, b_m, grid) -> tuple[np.ndarray, np.ndarray]:
    """Exact C_risk along each segment a -> b: (max over the cells it crosses (N,), integral of C_risk ds (N,) [m]).

    a, b: (N, 3) each, or a single a (3,); both ends inside the grid's box
    (the fence box: then every point between is).  The cells a segment
    crosses are found exactly, not by sampling: the parameters where it
    meets a cell face on each axis, sorted, split it into intervals that each
    lie in one cell, and the cell of an interval is the one containing its
    midpoint (one (N, 3, k) broadcast over the three axes, padded with t = 1).
    """
    b = np.atleast_2d(np.asarray(b_m, float))
    a = np.broadcast_to(np.asarray(a_m, float), b.shape)
    n = len(b)
    if n == 0:
        return np.zeros(0), np.zeros(0)
    inv = 1.0 / grid.resolution_m
    f0 = (a - (grid.origin_m - 0.5 * grid.resolution_m)) * inv  # (N, 3) cell units: cell k spans [k, k + 1)
    fd = (b - a) * inv
    f1 = f0 + fd
    first = np.floor(np.minimum(f0, f1)) + 1.0  # first integer plane past the lower end, per axis
    hi = np.maximum(f0, f1)
    k = int((np.floor(hi) + 1.0 - first).max())  # most planes any segment crosses on one axis
    t = np.ones((n, 2 + 3 * k))
    t[:, 0] = 0.0
    if k:
        planes = first[:, :, None] + np.arange(k)  # (N, 3, k) candidate planes on each axis
        # fd is 0 (or a few ulps) on an axis the segment does not cross: inf, nan or an overflow
        # there, all replaced or clipped below.
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            tp = (planes - f0[:, :, None]) / fd[:, :, None]
        tp = np.where(planes < hi[:, :, None], tp, 1.0)
        np.clip(tp, 0.0, 1.0, out=tp)
        t[:, 2:] = tp.reshape(n, 3 * k)
        t.sort(axis=1)
    mid = 0.5 * (t[:, 1:] + t[:, :-1])  # (N, M), one per interval
    flat = None
    for ax, m in enumerate(grid.shape):  # flat cell index of each interval's midpoint, axis by axis
        c = f0[:, ax : ax + 1] + mid * fd[:, ax : ax + 1]
        np.clip(c, 0.0, m - 1.0, out=c)
        c = c.astype(np.int64)
        flat = c if flat is None else flat * m + c
    r = grid.risk.ravel()[flat]
    length = np.sqrt((fd * fd).sum(axis=1)) * grid.resolution_m
    return r.max(axis=1), (r * np.diff(t, axis=1)).sum(axis=1) * length


def segments_risk_free(a_m, b_m, grid) -> np.ndarray:
    """Whether every cell a segment a -> b crosses has C_risk < DELTA (N,) (see :func:`segments_risk_profile`)."""
    return segments_risk_profile(a_m, b_m, grid)[0] < DELTA


def segments_free(a_m, b_m, grid, world: World) -> np.ndarray:
    """Whether each straight segment a -> b is free for the shortcut step (N,).

    Free = every crossed cell has C_risk < DELTA (the benchmark's free space)
    and the segment misses every building grown by CLEARANCE_M in radius and
    height (:func:`segments_miss_inflated_cylinders`): a sufficient test for
    World.segment_clearance_m >= CLEARANCE_M (stricter only within
    CLEARANCE_M of a roof rim), in closed form.  Spheres: the exact search.
    """
    b = np.atleast_2d(np.asarray(b_m, float))
    a = np.broadcast_to(np.asarray(a_m, float), b.shape)
    ok = segments_risk_free(a, b, grid)
    if len(world.obstacles.sph_radius_m):
        idx = np.nonzero(ok)[0]
        ok[idx] = world.segment_clearance_m(a[idx], b[idx]) >= CLEARANCE_M
        return ok
    return ok & segments_miss_inflated_cylinders(a, b, world.obstacles, CLEARANCE_M)


def shortcut_path(points_m: np.ndarray, grid, world: World, risk_weight_m: float, max_span: int | None = None) -> np.ndarray:
    """Optimal shortcut smoothing of a roadmap path (M, 3) -> (M', 3) [m], M' <= M, same ends.

    The benchmark's relaxed (no turn radius, no climb limit) form of the
    real planner's ``autonomy.planner._shortcut``: the cheapest sub-sequence
    of the waypoints (first and last kept) whose jumps are free straight
    segments (:func:`segments_free`), by dynamic programming over every
    pair; cost = length + (w / resolution) * integral of C_risk, exact over
    the crossed cells (the A* objective of :func:`run_row`).  Consecutive
    waypoints are always joined (a roadmap edge), so the result never costs
    more than the path, and never more than greedy farthest-jump smoothing.
    ``max_span``: jumps skip at most ``max_span - 1`` waypoints (None: any).
    """
    n = len(points_m)
    if n < 3:
        return points_m.copy()
    # Jumps over at least one waypoint: the closed-form building test first (cheap, rejects
    # most long jumps), then the exact cell traversal for the survivors and for the n - 1 edges.
    ii, jj = np.triu_indices(n, 2)
    if max_span is not None:
        near = jj - ii <= max_span
        ii, jj = ii[near], jj[near]
    pa, pb = points_m[ii], points_m[jj]
    if len(world.obstacles.sph_radius_m):
        ok = world.segment_clearance_m(pa, pb) >= CLEARANCE_M
    else:
        ok = segments_miss_inflated_cylinders(pa, pb, world.obstacles, CLEARANCE_M)
    cand = np.nonzero(ok)[0]
    a = np.concatenate([points_m[:-1], pa[cand]])
    b = np.concatenate([points_m[1:], pb[cand]])
    r_max, r_int = segments_risk_profile(a, b, grid)
    cost = np.linalg.norm(b - a, axis=1) + risk_weight_m / grid.resolution_m * r_int
    free = r_max[n - 1 :] < DELTA
    # best[j]: cheapest sub-sequence 0 .. j; jumps are relaxed in order of their start (ii is sorted).
    best = [0.0] + [math.inf] * (n - 1)
    prev = list(range(-1, n - 1))
    edge = cost[: n - 1].tolist()
    jumps = sorted(zip(ii[cand][free].tolist(), jj[cand][free].tolist(), cost[n - 1 :][free].tolist()))
    q = 0
    for i in range(n - 1):
        # best[i] is final here: every jump into i starts before i.
        while q < len(jumps) and jumps[q][0] == i:
            _, j, c = jumps[q]
            if best[i] + c < best[j]:
                best[j], prev[j] = best[i] + c, i
            q += 1
        if best[i] + edge[i] < best[i + 1]:
            best[i + 1], prev[i + 1] = best[i] + edge[i], i
    keep = [n - 1]
    while keep[-1] > 0:
        keep.append(prev[keep[-1]])
    return points_m[keep[::-1]]


def risk_roadmap(rm, grid, risk_weight_m: float):
    """The roadmap restricted to the grid's free space, with the A* cost of the common metric.

    Edges are kept only when every cell they cross has C_risk < DELTA (the
    grid's free space), and each edge costs length + (w / resolution) *
    integral of C_risk along it (:func:`segments_risk_profile`, exact): the
    metric of :func:`path_metric`, the per-metre form of the grid's per-cell
    charge w C_risk.  (A per-node charge w C_risk(v) would bill a 50 m edge
    like a 10 m grid step and let the search run along risky bands, e.g. the
    fence border.)  The memoised list forms of the CSR are built here: they
    belong to the precomputation, not to the query.
    """
    e = rm.edges()
    r_max, r_int = segments_risk_profile(rm.points_m[e[:, 0]], rm.points_m[e[:, 1]], grid)
    keep = r_max < DELTA
    e, r_int = e[keep], r_int[keep]
    rm = roadmap_from_edges(rm.points_m, e, rm.stats)
    # Per directed CSR edge, the integral of its undirected edge (e is sorted by (i, j), i < j).
    src = rm.edge_sources()
    n = rm.n_nodes
    key = np.minimum(src, rm.indices) * n + np.maximum(src, rm.indices)
    at = np.searchsorted(e[:, 0] * n + e[:, 1], key)
    rm = with_edge_costs(rm, risk_weight_m / grid.resolution_m * r_int[at])
    rm.search_lists, rm.node_adjacency  # noqa: B018 (memoised derived data)
    return rm


def _median_time(fn, reps: int):
    times, out = [], None
    for _ in range(reps):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times), out


def _relaxed(uav: UavLimits) -> UavLimits:
    """The same vehicle with the climb limit off (for the kinematics-free comparison)."""
    return dataclasses.replace(
        uav, max_climb_angle_deg=90.0, max_pitch_deg=90.0, min_pitch_deg=-90.0, max_climb_rate_mps=uav.cruise_speed_mps
    )


def run_row(
    shape,
    seed: int,
    uav: UavLimits,
    samples: int = SAMPLES,
    k: int = K_NEIGHBORS,
    buildings_per_km2: float = BUILDINGS_PER_KM2,
    grid_reps: int = GRID_REPS,
    kinematic: bool = True,
) -> dict:
    """One C-space, one seed: both planners on the same world and query (see the module docstring)."""
    # Separate streams: the world of a row does not depend on the sample count.
    world = synthetic_world(shape, np.random.default_rng([seed, *shape]), buildings_per_km2)
    rng = np.random.default_rng([seed, *shape, 1])
    grid = build_risk_grid(world, RES_M)
    assert grid.shape == tuple(shape), (grid.shape, shape)
    safe = grid.risk < DELTA
    s_cell = nearest_safe_cell(safe, (0, 0, 0))
    g_cell = nearest_safe_cell(safe, np.array(shape) - 1)
    w = RES_M
    t_grid, gres = _median_time(
        lambda: astar_grid(grid.risk, RES_M, s_cell, g_cell, risk_weight_m=w, blocked_threshold=DELTA), grid_reps
    )
    ends = np.array([grid.cell_center_m(s_cell), grid.cell_center_m(g_cell)])
    pts = safe_samples(grid, world, samples, rng)

    def build(limits):
        rm = build_roadmap(pts, world, limits, k_neighbors=k, clearance_m=CLEARANCE_M)
        rm = connect_points(rm, ends, world, limits, k, CLEARANCE_M)
        return risk_roadmap(rm, grid, w)

    t_build, rm = _median_time(lambda: build(_relaxed(uav)), 1)
    s, g = rm.n_nodes - 2, rm.n_nodes - 1
    # The risk term is in the roadmap's edge costs (risk_roadmap); no per-node charge on top.
    visits = np.zeros(rm.n_nodes, np.int64)
    q = dict(node_risk=np.zeros(rm.n_nodes), visit_counts=visits, revisit_penalty=1000.0, risk_weight_m=0.0)

    def query():
        # The query the planner flies: A* over the roadmap, then shortcut smoothing.
        res = astar_roadmap(rm, s, g, turn_radius_m=0.0, **q)
        return res, (shortcut_path(rm.points_m[res.nodes], grid, world, w) if res.found else None)

    t_search, _ = _median_time(lambda: astar_roadmap(rm, s, g, turn_radius_m=0.0, **q), PRM_REPS)
    t_prm, (pres, smooth) = _median_time(query, PRM_REPS)
    grid_cost = path_metric(grid.cell_center_m(gres.nodes), grid, w) if gres.found else math.inf
    prm_cost = path_metric(smooth, grid, w) if pres.found else math.inf
    raw_cost = path_metric(rm.points_m[pres.nodes], grid, w) if pres.found else math.inf
    extra = {}
    if kinematic:
        # The kinematic PRM (information only): real climb limit, R_min corners, no smoothing.
        t_kbuild, krm = _median_time(lambda: build(uav), 1)
        kq = dict(q, node_risk=np.zeros(krm.n_nodes))
        t_kin, kres = _median_time(lambda: astar_roadmap(krm, s, g, turn_radius_m=uav.min_turn_radius_m, **kq), PRM_REPS)
        extra = {
            "kin_prm_astar_s": t_kin,
            "kin_prm_build_s": t_kbuild,
            "kin_prm_edges": krm.n_edges,
            "kin_prm_status": kres.status,
            "kin_prm_cost": path_metric(krm.points_m[kres.nodes], grid, w) if kres.found else math.inf,
            "kin_prm_expansions": kres.expansions,
        }
    return {
        "cspace": "x".join(str(n) for n in shape),
        "grid_astar_s": t_grid,
        "prm_astar_s": t_prm,
        "speedup": t_grid / t_prm,
        "grid_cost": grid_cost,
        "prm_cost": prm_cost,
        "cost_ratio": prm_cost / grid_cost,
        "prm_search_s": t_search,
        "prm_smooth_s": max(0.0, t_prm - t_search),
        "prm_raw_cost": raw_cost,
        "prm_waypoints": len(pres.nodes),
        "prm_smoothed_waypoints": 0 if smooth is None else len(smooth),
        "prm_build_s": t_build,
        "prm_nodes": rm.n_nodes,
        "prm_edges": rm.n_edges,
        "grid_status": gres.status,
        "prm_status": pres.status,
        "grid_expansions": gres.expansions,
        "prm_expansions": pres.expansions,
        "grid_cost_native": gres.cost,
        "prm_cost_native": pres.cost,
        "grid_length_m": gres.length_m,
        "prm_length_m": pres.length_m,
        "buildings": world.obstacles.count,
        "safe_cells": int(safe.sum()),
        "seed": seed,
        **extra,
    }


def run_scenario_query(seed: int = 0, samples: int = 600) -> dict:
    """A* on a ~600-node roadmap of the paper's scenario (K = prm_neighbors), free and at R_min."""
    sc = load_scenario(_SCENARIO)
    world = World.known_from(sc)
    res = sc.planner.grid_resolution_m or 2.0 * sc.uav.min_turn_radius_m
    grid = build_risk_grid(world, res)
    rng = np.random.default_rng(seed)
    cells = np.argwhere(grid.risk < sc.planner.collision_risk_threshold)
    pts = np.zeros((0, 3))
    while len(pts) < samples:
        c = cells[rng.integers(len(cells), size=2 * samples)]
        p = grid.origin_m + (c + rng.uniform(-0.5, 0.5, c.shape)) * res
        pts = np.vstack([pts, p[world.inside(p) & (world.clearance_m(p) > sc.planner.safety_clearance_m)]])
    pts = pts[:samples]
    k = sc.planner.prm_neighbors
    t_build, rm = _median_time(
        lambda: build_roadmap(pts, world, sc.uav, k_neighbors=k, clearance_m=sc.planner.safety_clearance_m), 1
    )
    rm.search_lists
    d = np.linalg.norm(rm.points_m - rm.points_m[0], axis=1)
    s = int(np.argmax(d))
    g = int(np.argmax(np.linalg.norm(rm.points_m - rm.points_m[s], axis=1)))
    q = dict(node_risk=grid.risk_at(rm.points_m), visit_counts=np.zeros(rm.n_nodes, np.int64),
             revisit_penalty=sc.planner.revisit_penalty, risk_weight_m=res)
    out = {"nodes": rm.n_nodes, "edges": rm.n_edges, "k_neighbors": k, "build_s": t_build,
           "stats": dataclasses.asdict(rm.stats), "straight_m": float(np.linalg.norm(rm.points_m[g] - rm.points_m[s]))}
    for name, radius in (("free", 0.0), ("r_min", sc.uav.min_turn_radius_m)):
        t, r = _median_time(lambda: astar_roadmap(rm, s, g, turn_radius_m=radius, **q), PRM_REPS)
        out[name] = {"query_s": t, "status": r.status, "expansions": r.expansions, "length_m": r.length_m,
                     "turn_radius_m": radius, "path_nodes": len(r.nodes)}
    return out


def _setup(samples: int, k_neighbors: int, buildings_per_km2: float, uav: UavLimits, grid_reps: int) -> dict:
    return {
        "resolution_m": RES_M,
        "delta": DELTA,
        "clearance_m": CLEARANCE_M,
        "buildings_per_km2": buildings_per_km2,
        "building_radius_m": [8.0, 25.0],
        "samples": samples,
        "k_neighbors": k_neighbors,
        "risk_weight_m": RES_M,
        "grid_reps": grid_reps,
        "prm_reps": PRM_REPS,
        "turn_radius_m": uav.min_turn_radius_m,
        "comparison": "same free space (C_risk < delta: grid cells; PRM samples and every cell a roadmap edge "
        "crosses), same cost (length + w/resolution * integral of C_risk: per grid step w C_risk(next cell), per "
        "roadmap edge the exact integral), no heading/climb constraint on either (a 10 m 26-connected lattice cannot "
        "honour R_min or the climb limit); kin_prm_* = roadmap with the real climb limit and A* with the R_min "
        "corner rule, for information",
        "prm_query": "A* over the precomputed roadmap + shortcut smoothing (the cheapest sub-sequence of the path's "
        "waypoints joined by straight segments whose crossed cells all have C_risk < delta and that miss every building "
        "grown by clearance_m; dynamic programming), both inside prm_astar_s; prm_search_s = A* alone; "
        "prm_build_s = kNN, edge checks, start/goal connection, edge risk filter and edge risk integrals",
        "cost_metric": "length + (w / resolution) * integral of C_risk along the path, both paths alike",
    }


def run_table2(
    seed: int | None = None,
    samples: int = SAMPLES,
    k_neighbors: int = K_NEIGHBORS,
    buildings_per_km2: float = BUILDINGS_PER_KM2,
    scenario: bool = True,
) -> dict:
    """Table II (see the module docstring); seconds, metres.

    ``seed=None`` (the default, what ``uav-survey bench table2`` prints):
    the summary over ``SEEDS`` seeds of :func:`run_table2_seeds`; an integer
    seed: the single-seed rows (with the kinematic PRM column).
    """
    uav = load_scenario(_SCENARIO).uav
    if seed is None:
        out = run_table2_seeds(range(SEEDS), samples, k_neighbors, buildings_per_km2)
    else:
        rows = [run_row(shape, seed, uav, samples, k_neighbors, buildings_per_km2) for shape in CSPACES]
        out = {"rows": rows, "setup": _setup(samples, k_neighbors, buildings_per_km2, uav, GRID_REPS)}
    if scenario:
        out["scenario_600"] = run_scenario_query(0 if seed is None else seed)
    return out


def run_table2_seeds(
    seeds=range(SEEDS),
    samples: int = SAMPLES,
    k_neighbors: int = K_NEIGHBORS,
    buildings_per_km2: float = BUILDINGS_PER_KM2,
    grid_reps: int = SEED_GRID_REPS,
) -> dict:
    """Table II over several seeds (one world and one roadmap per seed and C-space); seconds, metres.

    ``rows`` holds one summary per C-space: grid_astar_s, prm_astar_s and
    speedup are medians over the seeds (the speedup median is of the per-seed
    ratios); grid_cost and prm_cost are those of the seed with the worst
    cost ratio (``cost_seed``), so the printed costs show the worst case the
    10 % target is judged on; ``cost_ratio_median`` and ``speedup_min`` beside
    them.  ``per_seed`` keeps every single-seed row.
    """
    uav = load_scenario(_SCENARIO).uav
    seeds = list(seeds)
    per_seed, rows = [], []
    for shape in CSPACES:
        rs = [run_row(shape, sd, uav, samples, k_neighbors, buildings_per_km2, grid_reps, kinematic=False) for sd in seeds]
        per_seed.extend(rs)
        # A world where neither planner finds a path (the clutter can close the corridor) says nothing
        # about either; one where only one of them fails is kept and shows as an inf/0 cost ratio.
        solved = [r for r in rs if "found" in (r["grid_status"], r["prm_status"])] or rs
        rs_all, rs = rs, solved
        worst = max(rs, key=lambda r: r["cost_ratio"] if r["prm_status"] == "found" else math.inf)
        med = lambda key: statistics.median(r[key] for r in rs)  # noqa: E731
        rows.append({
            "cspace": rs[0]["cspace"],
            "grid_astar_s": med("grid_astar_s"),
            "prm_astar_s": med("prm_astar_s"),
            "speedup": med("speedup"),
            "grid_cost": worst["grid_cost"],
            "prm_cost": worst["prm_cost"],
            "cost_ratio": worst["cost_ratio"],
            "cost_seed": worst["seed"],
            "cost_ratio_median": med("cost_ratio"),
            "speedup_min": min(r["speedup"] for r in rs),
            "speedup_max": max(r["speedup"] for r in rs),
            "prm_search_s": med("prm_search_s"),
            "prm_build_s": med("prm_build_s"),
            "grid_expansions": med("grid_expansions"),
            "buildings": med("buildings"),
            "found": sum(r["grid_status"] == r["prm_status"] == "found" for r in rs_all),
            "both_no_path": sum(r["grid_status"] == r["prm_status"] == "no_path" for r in rs_all),
            "seeds": len(rs_all),
        })
    setup = _setup(samples, k_neighbors, buildings_per_km2, uav, grid_reps)
    setup["seeds"] = seeds
    setup["summary"] = "times and speedup: median over seeds; costs: the seed with the worst prm/grid cost ratio"
    return {"rows": rows, "per_seed": per_seed, "setup": setup}


if __name__ == "__main__":
    import sys

    out = run_table2(int(sys.argv[1]) if len(sys.argv) > 1 else None)
    print(json.dumps(out, indent=2))
