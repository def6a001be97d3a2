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
* the same step cost, length + w C_risk(next) with w = one cell length;
* no kinematic constraint on either: a 26-connected lattice of 10 m cells
  cannot honour R_min = 22 m (its smallest heading change is 45 deg, which
  needs a 9.1 m tangent in a 5 m half-cell) nor the climb limit (its
  vertical moves are 45-90 deg), so the comparison drops them on both sides
  (the roadmap is built with the climb test relaxed).  A third column, the
  kinematic PRM (the real climb limit in the roadmap and the R_min corner
  rule in A*, the configuration the tour planner flies), is reported beside
  it for information.

Costs are compared on one path metric, evaluated the same way for both
paths: length + (w / RES_M) * integral of C_risk along the path (per-node
risk charges differ between a path of 10 m grid steps and one of 50 m
roadmap edges, so the native A* costs are reported too but are not
comparable).  Times are medians of a few repetitions (time.perf_counter);
the roadmap build (sampling, kNN, edge checks, connecting start and goal) is
timed separately from the query.
"""

from __future__ import annotations

import dataclasses
import json
import math
import statistics
import time
from pathlib import Path

import numpy as np

from autonomy.prm import build_roadmap, connect_points
from autonomy.risk import build_risk_grid
from autonomy.scenario import Cylinder, Fence, UavLimits, load_scenario
from autonomy.search import astar_grid, astar_roadmap
from autonomy.world import ObstacleSet, World

CSPACES = ((25, 30, 27), (40, 30, 30), (50, 50, 50))
RES_M = 10.0
MIN_ALT_M = 30.0
DELTA = 0.5  # collision-risk threshold (the scenarios' value)
CLEARANCE_M = 3.0
BUILDINGS_PER_KM2 = 70.0
SAMPLES = 400  # PRM nodes (safe samples), the same for every C-space
K_NEIGHBORS = 15
GRID_REPS = 5
PRM_REPS = 9

_SCENARIO = Path(__file__).resolve().parents[1] / "scenarios" / "dtu-paper.toml"


def synthetic_world(shape: tuple[int, int, int], rng: np.random.Generator) -> World:
    """Box fence of shape * RES_M, band [MIN_ALT_M, MIN_ALT_M + nz RES_M], random buildings."""
    sx, sy, sz = (n * RES_M for n in shape)
    poly = np.array([[0.0, 0.0], [sx, 0.0], [sx, sy], [0.0, sy]])
    fence = Fence(poly, (), MIN_ALT_M, MIN_ALT_M + sz)
    n_cyl = max(1, int(round(BUILDINGS_PER_KM2 * sx * sy / 1e6)))
    cyl = []
    for _ in range(n_cyl):
        # Keep the corners (start and goal) clear of buildings.
        while True:
            c = rng.uniform([0.1 * sx, 0.1 * sy], [0.9 * sx, 0.9 * sy])
            if all(np.linalg.norm(c - o.center_enu_m) > 20.0 for o in cyl):
                break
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


def run_row(shape, seed: int, uav: UavLimits, samples: int = SAMPLES, k: int = K_NEIGHBORS) -> dict:
    # Separate streams: the world of a row does not depend on the sample count.
    world = synthetic_world(shape, np.random.default_rng([seed, *shape]))
    rng = np.random.default_rng([seed, *shape, 1])
    grid = build_risk_grid(world, RES_M)
    assert grid.shape == tuple(shape), (grid.shape, shape)
    safe = grid.risk < DELTA
    s_cell = nearest_safe_cell(safe, (0, 0, 0))
    g_cell = nearest_safe_cell(safe, np.array(shape) - 1)
    w = RES_M
    t_grid, gres = _median_time(
        lambda: astar_grid(grid.risk, RES_M, s_cell, g_cell, risk_weight_m=w, blocked_threshold=DELTA), GRID_REPS
    )
    ends = np.array([grid.cell_center_m(s_cell), grid.cell_center_m(g_cell)])
    pts = safe_samples(grid, world, samples, rng)

    def build(limits):
        rm = build_roadmap(pts, world, limits, k_neighbors=k, clearance_m=CLEARANCE_M)
        rm = connect_points(rm, ends, world, limits, k, CLEARANCE_M)
        rm.search_lists  # the memoised list form of the CSR belongs to the build, not the query
        return rm

    t_build, rm = _median_time(lambda: build(_relaxed(uav)), 1)
    s, g = rm.n_nodes - 2, rm.n_nodes - 1
    node_risk = grid.risk_at(rm.points_m)
    visits = np.zeros(rm.n_nodes, np.int64)
    q = dict(node_risk=node_risk, visit_counts=visits, revisit_penalty=1000.0, risk_weight_m=w)
    t_prm, pres = _median_time(lambda: astar_roadmap(rm, s, g, turn_radius_m=0.0, **q), PRM_REPS)
    # The kinematic PRM (information only): real climb limit, R_min corners.
    t_kbuild, krm = _median_time(lambda: build(uav), 1)
    kq = dict(q, node_risk=grid.risk_at(krm.points_m))
    t_kin, kres = _median_time(lambda: astar_roadmap(krm, s, g, turn_radius_m=uav.min_turn_radius_m, **kq), PRM_REPS)

    grid_cost = path_metric(grid.cell_center_m(gres.nodes), grid, w) if gres.found else math.inf
    prm_cost = path_metric(rm.points_m[pres.nodes], grid, w) if pres.found else math.inf
    kin_cost = path_metric(krm.points_m[kres.nodes], grid, w) if kres.found else math.inf
    return {
        "cspace": "x".join(str(n) for n in shape),
        "grid_astar_s": t_grid,
        "prm_astar_s": t_prm,
        "speedup": t_grid / t_prm,
        "grid_cost": grid_cost,
        "prm_cost": prm_cost,
        "cost_ratio": prm_cost / grid_cost,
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
        "kin_prm_astar_s": t_kin,
        "kin_prm_build_s": t_kbuild,
        "kin_prm_edges": krm.n_edges,
        "kin_prm_status": kres.status,
        "kin_prm_cost": kin_cost,
        "kin_prm_expansions": kres.expansions,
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


def run_table2(seed: int = 0, samples: int = SAMPLES, k_neighbors: int = K_NEIGHBORS) -> dict:
    """Table II rows (see the module docstring); seconds, metres."""
    uav = load_scenario(_SCENARIO).uav
    rows = [run_row(shape, seed, uav, samples, k_neighbors) for shape in CSPACES]
    return {
        "rows": rows,
        "scenario_600": run_scenario_query(seed),
        "setup": {
            "resolution_m": RES_M,
            "delta": DELTA,
            "clearance_m": CLEARANCE_M,
            "samples": samples,
            "k_neighbors": k_neighbors,
            "risk_weight_m": RES_M,
            "grid_reps": GRID_REPS,
            "prm_reps": PRM_REPS,
            "turn_radius_m": uav.min_turn_radius_m,
            "comparison": "same free space (C_risk < delta), same step cost, no heading/climb constraint on "
            "either (a 10 m 26-connected lattice cannot honour R_min or the climb limit); kin_prm_* = "
            "roadmap with the real climb limit and A* with the R_min corner rule, for information",
            "cost_metric": "length + (w / resolution) * integral of C_risk along the path, both paths alike",
        },
    }


if __name__ == "__main__":
    import sys

    out = run_table2(int(sys.argv[1]) if len(sys.argv) > 1 else 0)
    print(json.dumps(out, indent=2))
