"""The lawnmower baseline: the boustrophedon survey a ground station's grid tool would fly.

What QGroundControl's Survey (or Mission Planner's grid) makes of the same
fence at the same altitude, as the reference for coverage per metre flown:

* lanes parallel to a sweep direction, spaced by at most the camera's
  footprint diameter 2 h tan(fov / 2) and centred across the fence, so the
  footprints of neighbouring lanes just touch; the direction is each of the
  fence's longest edges (QGC's default is the longest one) and the pattern
  with the fewest lanes, then the shortest lane total, is kept;
* each lane line is clipped to the polygon (convex or not: every inside run
  is a lane piece), kept ``planning clearance`` from the fence edge, and cut
  where it comes closer than ``planning clearance + R_min`` to a known
  building (room to turn away); pieces are flown in alternating directions;
* consecutive pieces are joined by the 2D Dubins path between their end and
  start poses at 1.05 R_min, polygonised as in the planner's Dubins bridges
  (``dubins_polyline_m``) so that the fillet rule of autonomy.validate
  holds.  A U-turn that leaves the fence has its lane ends pulled in step by
  step; a joint a Dubins path cannot make (a building in the way) is routed
  as the tour's legs are: a Dubins bridge with a free arrival heading, then
  heading-constrained A* over the same PRM roadmap, shortcut; a piece no
  joint reaches is dropped with a warning;
* the result is a real :class:`autonomy.planner.GlobalPlan`: each lane end is
  a milestone (and a roadmap node, so the in-flight amendment can route
  through the remaining lanes), the mission has the planner's turn polygons,
  both are validated, and the mission flown through the autopilot's guidance
  model must keep the planning clearance (buildings it nears are grown and
  the pattern built again, as the planner does).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .errors import NoPathError, PlanningError
from .milestones import Clustering, TourOrder, draw_safe_samples
from .planner import (
    planning_start,
    _FLY_CHECK_ATTEMPTS,
    _GROW_EXTRA_M,
    GlobalPlan,
    _edges_valid_in,
    _LegSearch,
    _planning_world,
    _predicted_shortfall_m,
    _shortcut,
    dubins_bridge_m,
    dubins_polyline_m,
    valid_mission_from_corners,
    with_approach,
    node_clearance_m,
    polyline_length_m,
)
from .prm import build_roadmap, connect_points
from .scenario import Scenario
from .validate import check_path, require_valid
from .world import World

_ARC_FACTOR = 1.05  # Dubins arcs a little wider than R_min: the polygon corners fit strictly
_TRIM_STEP_M = 10.0  # lane ends pulled in by this per failed U-turn
_TRIM_STEPS = 8
_MIN_PIECE_M = 40.0  # shorter lane pieces are not worth a turn (nor R_min: see lane_pattern)
_SAMPLE_STEP_M = 1.0  # lane lines are clipped on samples this far apart
_DIRECTIONS = 3  # longest edges tried as sweep directions
_ATTEMPTS = max(_FLY_CHECK_ATTEMPTS, 6)  # pattern rebuilt with grown buildings / inset fence at most this often


@dataclass(frozen=True)
class LanePattern:
    """Lane pieces of one sweep direction: (M, 2, 2) start/end xy [m], in flight order and direction."""

    direction_rad: float
    spacing_m: float
    pieces_xy_m: np.ndarray
    lane_of_piece: tuple[int, ...]


def footprint_swath_m(scenario: Scenario) -> float:
    """Swath of the nadir camera at survey altitude: the footprint diameter 2 h tan(fov/2) [m]."""
    return 2.0 * float(scenario.camera.footprint_radius_m(scenario.camera.survey_alt_m))


def candidate_directions_rad(polygon_xy_m: np.ndarray, count: int = _DIRECTIONS) -> list[float]:
    """Headings of the polygon's longest edges (distinct modulo pi), longest first [rad]."""
    p = np.asarray(polygon_xy_m, float)
    d = np.roll(p, -1, axis=0) - p
    order = np.argsort(-np.linalg.norm(d, axis=1))
    out: list[float] = []
    for i in order:
        a = math.atan2(d[i, 1], d[i, 0]) % math.pi
        if all(abs((a - b + math.pi / 2) % math.pi - math.pi / 2) > math.radians(2.0) for b in out):
            out.append(a)
        if len(out) == count:
            break
    return out


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """(first, last) indices of the maximal True runs of a 1D mask."""
    m = np.concatenate([[False], mask, [False]]).astype(np.int8)
    d = np.diff(m)
    return list(zip(np.nonzero(d == 1)[0], np.nonzero(d == -1)[0] - 1))


def lane_pattern(world: World, scenario: Scenario, direction_rad: float) -> LanePattern:
    """Boustrophedon lane pieces for one sweep direction (see the module docstring)."""
    poly = world.fence.polygon_enu_m
    u = np.array([math.cos(direction_rad), math.sin(direction_rad)])
    v = np.array([-u[1], u[0]])
    su, sv = poly @ u, poly @ v
    width = float(sv.max() - sv.min())
    swath = footprint_swath_m(scenario)
    n = max(1, int(math.ceil(width / swath - 1e-9)))
    spacing = width / n
    offsets = sv.min() + spacing * (np.arange(n) + 0.5)
    s = np.arange(su.min(), su.max() + _SAMPLE_STEP_M, _SAMPLE_STEP_M)
    alt = scenario.camera.survey_alt_m
    p = scenario.planner
    r = scenario.uav.min_turn_radius_m
    entry = np.asarray(scenario.entry_enu_m, float)[:2]
    lanes: list[list[np.ndarray]] = []
    for off in offsets:
        xy = s[:, None] * u + off * v
        fence_ok = world.fence.contains_xy(xy) & (world.fence.distance_to_edge_m(xy) >= p.planning_clearance_m)
        pts = np.column_stack([xy, np.full(len(xy), alt)])
        ok = fence_ok & (world.clearance_m(pts) >= p.planning_clearance_m + r)
        # A lane ending at the fence stops a turn radius short of it: the U-turn beyond its end stays inside.
        pull = int(math.ceil(_ARC_FACTOR * r / _SAMPLE_STEP_M))
        pieces = []
        for a, b in _runs(ok):
            if a == 0 or not fence_ok[a - 1]:
                a += pull
            if b == len(ok) - 1 or not fence_ok[b + 1]:
                b -= pull
            if (b - a) * _SAMPLE_STEP_M >= max(_MIN_PIECE_M, r):
                pieces.append(np.array([xy[a], xy[b]]))
        lanes.append(pieces)
    # Start on the outer lane nearer the entry, on the piece end nearer it.
    if lanes and np.linalg.norm(offsets[-1] * v - entry @ v * v) < np.linalg.norm(offsets[0] * v - entry @ v * v):
        lane_ids = list(range(n))[::-1]
    else:
        lane_ids = list(range(n))
    first = next((lanes[i] for i in lane_ids if lanes[i]), None)
    forward = True
    if first is not None:
        forward = np.linalg.norm(first[0][0] - entry) <= np.linalg.norm(first[-1][1] - entry)
    out, lane_of = [], []
    for i in lane_ids:
        if not lanes[i]:
            continue
        seq = lanes[i] if forward else [pc[::-1] for pc in lanes[i][::-1]]
        out.extend(seq)
        lane_of.extend([i] * len(seq))
        forward = not forward
    return LanePattern(direction_rad, spacing, np.array(out, float).reshape(-1, 2, 2), tuple(lane_of))


def _pattern_cost(pat: LanePattern) -> tuple[int, float]:
    if not len(pat.pieces_xy_m):
        return (10**9, 0.0)
    return (len(set(pat.lane_of_piece)), -float(np.linalg.norm(pat.pieces_xy_m[:, 1] - pat.pieces_xy_m[:, 0], axis=1).sum()))


def _heading(a, b) -> float:
    return math.atan2(b[1] - a[1], b[0] - a[0])


def _with_z(xy: np.ndarray, z0: float, z1: float) -> np.ndarray:
    """Altitude linear in horizontal distance along a polyline (M, 2) -> (M, 3)."""
    seg = np.linalg.norm(np.diff(xy, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    f = s / s[-1] if s[-1] > 1e-9 else np.zeros_like(s)
    return np.column_stack([xy, z0 + f * (z1 - z0)])


class _Builder:
    """Joins lane pieces into one validated waypoint path (one planning call; not shared)."""

    def __init__(self, scenario: Scenario, world: World, search: _LegSearch | None, node_of):
        self.scenario = scenario
        self.world = world
        self.search = search
        self.node_of = node_of  # xy -> roadmap node, for the A* fallback
        self.r = scenario.uav.min_turn_radius_m
        self.clear = scenario.planner.planning_clearance_m

    def valid(self, pts: np.ndarray) -> bool:
        return not check_path(pts, self.world, self.scenario.uav, self.clear)

    def dubins(self, pa, ha, pb, hb) -> np.ndarray:
        """Polygonised Dubins path pa (ha) -> pb (hb), both ends included (M, 3)."""
        mid = dubins_polyline_m((pa[0], pa[1], ha), (pb[0], pb[1], hb), _ARC_FACTOR * self.r)
        xy = np.vstack([pa[:2], mid, pb[:2]])
        keep = np.concatenate([[True], np.linalg.norm(np.diff(xy, axis=0), axis=1) > 1e-6])
        return _with_z(xy[keep], pa[2], pb[2])

    def join(self, before, pa, ha, pb, hb, after) -> np.ndarray | None:
        """Interior points of a valid joint pa -> pb (excluding both), checked with the
        neighbouring points ``before`` / ``after`` (or None) so the corners at pa and pb count."""

        def ok(path):
            win = [np.atleast_2d(before)] if before is not None else []
            win.append(path)
            if after is not None:
                win.append(after[None])
            return self.valid(np.vstack(win))

        hbs = [hb] if hb is not None else [2 * math.pi * k / 12 for k in range(12)]
        best = None
        for h in hbs:
            path = self.dubins(pa, ha, pb, h)
            if ok(path) and (best is None or polyline_length_m(path) < polyline_length_m(best)):
                best = path
        if best is not None:
            return best[1:-1]
        br = dubins_bridge_m(self.world, self.scenario, pa, ha, pb, run_in_m=self.r)
        if br is not None and ok(np.vstack([pa[None], br])):
            return br[:-1]
        return self._astar(before, pa, ha, pb, after, ok)

    def _astar(self, before, pa, ha, pb, after, ok):
        if self.search is None:
            return None
        na, nb = self.node_of(pa), self.node_of(pb)
        if na is None or nb is None:
            return None
        s = self.search
        behind = pa - np.array([math.cos(ha), math.sin(ha), 0.0]) * (2.0 * self.r)
        s.extra_points.append(behind.tolist())
        base = np.array([s.roadmap.n_nodes + len(s.extra_points) - 1, na], np.int64)
        visits = np.zeros(s.roadmap.n_nodes, dtype=np.int64)
        for alt in s.leg(na, nb, visits, base):
            pts = s.points()[np.asarray(alt)]
            roles = ["entry"] + ["path"] * (len(pts) - 2) + ["milestone"]
            pts2, _, _ = _shortcut(pts, roles, self.world, self.scenario)
            if ok(pts2):
                return pts2[1:-1]
        return None


def _build_path(scenario: Scenario, world: World, pieces: np.ndarray, builder: _Builder):
    """Waypoints (N, 3), roles, per-waypoint milestone id, dropped piece indices, warnings."""
    alt = scenario.camera.survey_alt_m
    entry = np.asarray(scenario.entry_enu_m, float)
    pcs = [np.column_stack([pc, [alt, alt]]) for pc in pieces]
    pts: list[np.ndarray] = [entry]
    roles: list[str] = ["entry"]
    ms: list[int | None] = [None]
    dropped: list[int] = []
    warnings: list[str] = []
    prev_heading = None
    cur = entry
    for k, pc in enumerate(pcs):
        a, b = pc[0].copy(), pc[1].copy()
        hb = _heading(a, b)
        joint = None
        for _ in range(_TRIM_STEPS + 1):
            if prev_heading is None:
                joint = None
                best = None
                for j in range(12):  # free heading out of the entry
                    h0 = 2 * math.pi * j / 12
                    path = builder.dubins(cur, h0, a, hb)
                    if builder.valid(np.vstack([path, b[None]])):
                        if best is None or polyline_length_m(path) < polyline_length_m(best):
                            best = path
                joint = best[1:-1] if best is not None else builder.join(None, cur, _heading(cur, a), a, hb, b)
            else:
                joint = builder.join(np.array(pts[-3:-1]), cur, prev_heading, a, hb, b)
            if joint is not None:
                break
            # Pull both lane ends in (a U-turn too close to the fence edge), while the pieces stay long enough.
            u = (b - a) / max(np.linalg.norm((b - a)[:2]), 1e-9)
            if np.linalg.norm((b - a)[:2]) - _TRIM_STEP_M < _MIN_PIECE_M:
                break
            a = a + _TRIM_STEP_M * u
            if prev_heading is not None and roles[-1] == "milestone" and len(pts) >= 2:
                back = pts[-1] - pts[-2]
                lb = float(np.linalg.norm(back[:2]))
                if lb - _TRIM_STEP_M >= _MIN_PIECE_M:
                    pts[-1] = pts[-1] - _TRIM_STEP_M * back / lb
                    cur = pts[-1]
        if joint is None:
            dropped.append(k)
            warnings.append(f"lane piece {k} dropped: no flyable joint reaches it")
            continue
        for q in joint:
            pts.append(np.asarray(q, float))
            roles.append("path")
            ms.append(None)
        pts += [a, b]
        roles += ["milestone", "milestone"]
        ms += [2 * k, 2 * k + 1]
        cur, prev_heading = b, hb
    if prev_heading is None:
        raise NoPathError("no lane piece of the survey pattern is reachable from the entry", milestone_index=0)
    back = builder.join(np.array(pts[-3:-1]), cur, prev_heading, entry, None, None)
    if back is None:
        raise NoPathError("no flyable way back to the entry from the last lane", milestone_index=None)
    for q in back:
        pts.append(np.asarray(q, float))
        roles.append("return")
        ms.append(None)
    pts.append(entry)
    roles.append("return")
    ms.append(None)
    return np.array(pts, float), roles, ms, dropped, warnings


def plan_lawnmower(scenario: Scenario, world: World | None = None) -> GlobalPlan:
    """The lawnmower survey as a :class:`GlobalPlan` (see the module docstring).

    ``all_milestones_m`` are the lane piece ends (2 per piece, in flight order); pieces that
    no joint reaches are in ``dropped_milestones``.  Raises StartInvalidError / NoPathError
    like :func:`autonomy.planner.plan_global`.
    """
    world, entry, resolution, grid = planning_start(scenario, world)
    p = scenario.planner
    uav = scenario.uav
    samples = draw_safe_samples(grid, world, threshold=p.collision_risk_threshold, n_samples=p.samples,
                                survey_alt_m=scenario.camera.survey_alt_m, min_clearance_m=node_clearance_m(scenario),
                                seed=p.seed)
    base_roadmap = build_roadmap(samples.points_m, world, uav, k_neighbors=p.prm_neighbors, clearance_m=p.planning_clearance_m)

    # Sweep directions best first (fewest lanes, then most lane length); the next one when a
    # direction's pattern cannot be made to keep the clearance as flown.
    dirs = candidate_directions_rad(world.fence.polygon_enu_m)
    dirs.sort(key=lambda d: _pattern_cost(lane_pattern(world, scenario, d)))
    failure: PlanningError | None = None
    for direction in dirs:
        try:
            grown = np.zeros(len(world.obstacles.cyl_radius_m))
            inset = np.zeros(len(world.fence.polygon_enu_m))  # per fence edge
            last_short = None
            plan_world = world
            for attempt in range(_ATTEMPTS):
                pat = lane_pattern(plan_world, scenario, direction)
                if not len(pat.pieces_xy_m):
                    raise NoPathError("the survey pattern has no lane inside the fence clear of the buildings", milestone_index=0)
                ends = np.column_stack([pat.pieces_xy_m.reshape(-1, 2), np.full(2 * len(pat.pieces_xy_m), scenario.camera.survey_alt_m)])
                roadmap = connect_points(base_roadmap, ends, world, uav, p.prm_neighbors, p.planning_clearance_m)
                roadmap = connect_points(roadmap, entry[None, :], world, uav, p.prm_neighbors, p.planning_clearance_m)
                entry_node = roadmap.n_nodes - 1
                plan_roadmap = _edges_valid_in(roadmap, plan_world, p.planning_clearance_m) if attempt else roadmap
                n0 = base_roadmap.n_nodes

                def node_of(xy, _ends=ends, _n0=n0, _entry_node=entry_node):
                    if np.linalg.norm(np.asarray(xy)[:2] - entry[:2]) < 1e-6:
                        return _entry_node
                    d = np.linalg.norm(_ends[:, :2] - np.asarray(xy)[:2], axis=1)
                    i = int(np.argmin(d))
                    return _n0 + i if d[i] < 1e-6 else None

                node_risk = grid.risk_at(plan_roadmap.points_m)
                search = _LegSearch(plan_roadmap, node_risk, p.revisit_penalty, resolution, uav.min_turn_radius_m, plan_world, scenario)
                builder = _Builder(scenario, plan_world, search, node_of)
                waypoints, roles, ms, dropped_pieces, warns = _build_path(scenario, plan_world, pat.pieces_xy_m, builder)
                ms_index = [i for i, r in enumerate(roles) if r == "milestone"]
                require_valid(waypoints, plan_world, uav, p.planning_clearance_m, milestones_m=waypoints[ms_index],
                              what="lawnmower plan")
                m_pts, m_roles, m_ms = valid_mission_from_corners(waypoints, roles, ms, uav, plan_world,
                                                                  p.planning_clearance_m, what="lawnmower mission")
                short, breach = _predicted_shortfall_m(scenario, world, m_pts)
                if not np.any(short > 0) and not np.any(breach > 0):
                    break
                # As the planner does: a small shortfall can leave the pattern where it is; grow more when stuck.
                stuck = last_short is not None and float(short.max()) >= last_short - 0.5 and not np.any(breach > 0)
                step = _GROW_EXTRA_M * ((3.0 + attempt) if stuck else 1.0)
                last_short = float(short.max())
                grown += np.where(short > 0, short + step, 0.0)
                inset = inset + np.where(breach > 0, breach + step, 0.0)
                plan_world = _planning_world(world, grown, inset)
                if plan_world is None:
                    raise NoPathError(f"the lawnmower mission as the autopilot flies it leaves the fence by {float(breach.max()):.0f} m, "
                                      f"and the fence cannot be inset by {float(inset.max()):.0f} m to keep it inside")
            else:
                what = (f"passes {float(short.max()):.1f} m closer to a building than the planning clearance" if np.any(short > 0)
                        else f"leaves the fence by {float(breach.max()):.1f} m")
                raise NoPathError(f"the lawnmower mission, flown by the autopilot's guidance, still {what} "
                                  f"after {_ATTEMPTS} attempts")
        except PlanningError as exc:
            failure = exc
            continue
        break
    else:
        raise failure
    # Trimming moved some lane ends: the milestones are where the lanes are flown.
    all_ms = ends.copy()
    for i, m in enumerate(ms):
        if m is not None:
            all_ms[m] = waypoints[i]
    dropped = tuple(sorted(m for k in dropped_pieces for m in (2 * k, 2 * k + 1)))
    kept = tuple(m for m in ms if m is not None)
    warnings = list(scenario.warnings) + warns
    if np.any(grown > 0):
        warnings.append("buildings grown by " + ", ".join(f"{g:.0f} m" for g in grown if g > 0)
                        + " so that the survey pattern as the autopilot flies it keeps the planning clearance")
    if np.any(inset > 0):
        warnings.append("planned inside the fence by " + ", ".join(f"{x:.0f} m" for x in inset if x > 0)
                        + " on the edges the survey pattern as the autopilot flies it would cross")
    m_pts, m_roles, m_ms = with_approach(scenario, world, m_pts, m_roles, m_ms)
    length = polyline_length_m(waypoints)
    k = len(all_ms)
    order = np.array(kept, int)
    # The amendment routes through the roadmap to the lane ends where they are flown.
    final_roadmap = connect_points(base_roadmap, all_ms, world, uav, p.prm_neighbors, p.planning_clearance_m)
    final_roadmap = connect_points(final_roadmap, entry[None, :], world, uav, p.prm_neighbors, p.planning_clearance_m)
    return GlobalPlan(
        waypoints_m=waypoints,
        roles=tuple(roles),
        milestones_m=waypoints[ms_index],
        milestone_waypoint_index=tuple(ms_index),
        length_m=length,
        grid=grid,
        samples=samples,
        clustering=Clustering(np.arange(k), np.zeros(0, int), math.nan),
        tour=TourOrder(order, order, length, length),
        roadmap=final_roadmap,
        all_milestones_m=all_ms,
        dropped_milestones=dropped,
        warnings=tuple(warnings),
        milestone_nodes=tuple(range(n0, n0 + k)),
        entry_node=final_roadmap.n_nodes - 1,
        tour_milestones=kept,
        mission_waypoints_m=m_pts,
        mission_roles=tuple(m_roles),
        mission_milestones=tuple(m_ms),
    )
