"""The global planner: the explicit stages of Algorithm 1 with value types between them.

    scenario -> World (known map) -> RiskGrid (Eq. 10-12) -> SafeSamples
    -> milestones (K-medoids, Eq. 13-14) -> TourOrder (greedy + 2-opt/Or-opt)
    -> Roadmap (kNN PRM) -> A* legs (Eq. 15-18, heading-constrained)
    -> shortcut smoothing -> validated GlobalPlan

Stages the paper leaves open, and what is done here:

* Milestones are medoids of the samples at survey altitude (the camera
  survey is flown there); the roadmap uses all samples, so legs may climb
  over a low building.
* Legs are chained with the heading constraint: each leg starts with the
  heading the previous one arrived with, so the whole tour is flyable at
  R_min, milestone corners included.
* A milestone that no leg can reach (boxed in by obstacles, or cut off by
  the heading constraint) is dropped with a warning rather than failing the
  whole survey; when no milestone is reachable the plan fails with
  NoPathError naming the first one.
* A* paths through random samples zig-zag; each leg is shortcut greedily
  (the farthest later node reachable by a valid straight segment), and the
  shortcut is kept only if the whole path still passes the invariants.
* The final path goes through :func:`autonomy.validate.require_valid`: a
  plan that breaks an invariant is never returned.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import numpy as np

from .coverage import CoverageRaster
from .errors import NoPathError, NoSafeSamplesError, PlanningError, StartInvalidError
from .milestones import (
    Clustering,
    SafeSamples,
    TourOrder,
    cluster_milestones,
    draw_safe_samples,
    milestone_count_heuristic,
    order_tour,
)
from .prm import (Roadmap, build_roadmap, connect_points, edges_valid_in, join_points, max_edge_angle_rad,
                  roadmap_from_edges, sub_roadmap)
from .risk import RiskGrid, build_risk_grid
from .scenario import Fence, Scenario, inset_polygon, points_in_polygon, with_planner
from .search import astar_roadmap
from .predict import predict_track
from .turns import corner_radii_m, densify_corners
from .validate import (arcs_clearance_inside, check_path, fillet_arcs_m, fillet_tangent_lengths_m, raise_violations,
                       require_valid)
from .world import ObstacleSet, World


@dataclass(frozen=True)
class GlobalPlan:
    """A validated survey tour in ENU metres, with what produced it (for plots and reports)."""

    waypoints_m: np.ndarray  # (N, 3), starts at the entry and ends back at it
    roles: tuple[str, ...]  # per waypoint: "entry" | "path" | "milestone" | "return"
    # (mission_roles also "turn" (turn polygon vertices) and "approach" (run-in before the entry))
    milestones_m: np.ndarray  # (K', 3) in tour order (dropped ones removed)
    milestone_waypoint_index: tuple[int, ...]  # index in waypoints_m of each milestone
    length_m: float  # 3D polyline length
    grid: RiskGrid
    samples: SafeSamples
    clustering: Clustering
    tour: TourOrder
    roadmap: Roadmap
    all_milestones_m: np.ndarray  # (K, 3) every medoid, cluster order
    dropped_milestones: tuple[int, ...]  # indices into all_milestones_m
    warnings: tuple[str, ...] = ()
    milestone_nodes: tuple[int, ...] = ()  # roadmap node of each milestone (cluster order)
    entry_node: int = -1
    tour_milestones: tuple[int, ...] = ()  # milestone ids (into all_milestones_m) in the order flown
    # The mission the autopilot flies: waypoints_m with every sharp corner as a turn polygon
    # (autonomy.turns), validated as a whole; roles add "turn"; the milestone id per waypoint.
    mission_waypoints_m: np.ndarray | None = None
    mission_roles: tuple[str, ...] = ()
    mission_milestones: tuple[int | None, ...] = ()


def polyline_length_m(points_m: np.ndarray) -> float:
    """3D length of a polyline (N, 3) [m]."""
    p = np.asarray(points_m, float)
    return float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum()) if len(p) > 1 else 0.0


def heading_rad(a: np.ndarray, b: np.ndarray) -> float:
    """ENU yaw of the horizontal direction a -> b [rad]."""
    return math.atan2(b[1] - a[1], b[0] - a[0])


def node_clearance_m(scenario: Scenario) -> float:
    """Clearance demanded of every roadmap node [m].

    A corner of turn angle dpsi is flown on a fillet that cuts inside it; a
    node that keeps safety_clearance plus a quarter of R_min gives the fillet
    room before the segment clearance test even starts.
    """
    return scenario.planner.planning_clearance_m + 0.25 * scenario.uav.min_turn_radius_m


def planning_start(scenario: Scenario, world: World | None = None):
    """(world, entry (3,), grid resolution [m], risk grid): the first stage every global planner
    shares. Raises StartInvalidError when the entry is too close to a building."""
    world = world or World.known_from(scenario)
    p = scenario.planner
    entry = np.asarray(scenario.entry_enu_m, float)
    if world.clearance_m(entry) < p.planning_clearance_m:
        raise StartInvalidError(
            f"the entry point is {float(world.clearance_m(entry)):.1f} m from an obstacle "
            f"(< planning clearance {p.planning_clearance_m:g} m)"
        )
    resolution = p.grid_resolution_m or 2.0 * scenario.uav.grid_turn_radius_m
    return world, entry, resolution, build_risk_grid(world, resolution)


def _no_observer(stage: str) -> None:
    return None


_AUTO_K_STEP = 2  # "auto" milestone counts tried: Eq. 14's K, K + 2, ... up to 1.5 K
_AUTO_K_MAX_FACTOR = 1.5


def plan_global(scenario: Scenario, world: World | None = None, observer=_no_observer, *,
                rechoose_dropped: bool = True) -> GlobalPlan:
    """The whole global plan for a scenario (known obstacles only, or ``world`` if given).

    ``observer(stage)`` is called as each stage ends ("risk_grid", "samples",
    "milestones", "tour", "roadmap", "astar", "shortcut", "validate"), so a
    benchmark can time the stages without the planner reading a clock.

    ``planner.milestones = "auto"``: Eq. 14's K is where the search starts, not the answer.  The
    tour of K milestones is planned and its coverage predicted on the flight the autopilot's
    guidance would fly (:func:`predicted_coverage`); below ``planner.coverage_target`` the tour
    is planned again with K + 2, ... up to 1.5 K, and the first that reaches the target (else
    the one that covers most) is flown.  On wide-834x577 Eq. 14 gives 14 milestones, whose tour
    flies 86% of the fence; 20 fly 94% (at 4.0 km instead of 3.0 km).
    """
    p = scenario.planner
    if p.milestones is None:
        k0 = milestone_count_heuristic(scenario.fence.area_m2, scenario.camera.survey_alt_m, scenario.camera.fov_deg)
        best = None
        tried = []
        for k in range(k0, max(k0, int(math.ceil(_AUTO_K_MAX_FACTOR * k0))) + 1, _AUTO_K_STEP):
            sk = dataclasses.replace(scenario, planner=dataclasses.replace(p, milestones=k))
            try:
                # Milestones chosen again (when a count's tour drops some) only for the count flown, below.
                plan = plan_global(sk, world, observer, rechoose_dropped=False)
            except PlanningError as exc:
                # (Some counts give a tour the planner cannot make valid: the next may.)
                tried.append(f"{k}: no valid tour ({type(exc).__name__})")
                continue
            cov = predicted_coverage(sk, plan.mission_waypoints_m)[0]
            tried.append(f"{k}: {cov * 100:.1f}%")
            if best is None or cov > best[0] + 1e-9:
                best = (cov, k, plan)
            if cov >= p.coverage_target:
                break
        if best is None:
            raise NoPathError(f"milestones = \"auto\": no valid tour for {', '.join(tried)}")
        cov, k, plan = best
        if plan.dropped_milestones and rechoose_dropped:
            # The same tour, unless milestones chosen again give a better one (_milestones_where_the_tour_flies).
            plan = plan_global(dataclasses.replace(scenario, planner=dataclasses.replace(p, milestones=k)), world, observer)
        note = (f"milestones = \"auto\": {k} (Eq. 14 gives {k0}); predicted coverage {', '.join(tried)} "
                f"for the target {p.coverage_target * 100:.0f}%")
        return dataclasses.replace(plan, warnings=plan.warnings + (note,))
    world, entry, resolution, grid = planning_start(scenario, world)
    p = scenario.planner
    uav = scenario.uav
    observer("risk_grid")
    samples = draw_safe_samples(
        grid,
        world,
        threshold=p.collision_risk_threshold,
        n_samples=p.samples,
        survey_alt_m=scenario.camera.survey_alt_m,
        min_clearance_m=node_clearance_m(scenario),
        seed=p.seed,
    )
    observer("samples")
    k = p.milestones or milestone_count_heuristic(scenario.fence.area_m2, scenario.camera.survey_alt_m, scenario.camera.fov_deg)
    survey = samples.survey_points_m
    if len(survey) < k:
        raise NoSafeSamplesError(
            f"only {len(survey)} safe samples at the survey altitude for {k} milestones "
            f"(collision_risk_threshold {p.collision_risk_threshold:g}); lower planner.milestones or raise the threshold"
        )
    clustering = cluster_milestones(survey[:, :2], k, seed=p.seed)
    milestones = survey[clustering.medoid_indices]
    observer("milestones")
    tour = order_tour(entry, milestones)
    observer("tour")

    # Roadmap over every sample, then the entry joined to it.
    roadmap = build_roadmap(samples.points_m, world, uav, k_neighbors=p.prm_neighbors, clearance_m=p.planning_clearance_m)
    roadmap = connect_points(roadmap, entry[None, :], world, uav, p.prm_neighbors, p.planning_clearance_m)
    entry_node = roadmap.n_nodes - 1
    survey_idx = np.nonzero(samples.is_survey)[0]
    milestone_nodes = survey_idx[clustering.medoid_indices]
    node_risk = grid.risk_at(roadmap.points_m)
    observer("roadmap")
    if roadmap.degree()[entry_node] == 0:
        raise StartInvalidError("the entry point connects to no roadmap node (boxed in, or at the fence edge)")

    plan_order = [int(i) for i in tour.order]
    goals = [int(milestone_nodes[m]) for m in plan_order]
    # Route, then fly the mission through ArduPlane's guidance model (autonomy.predict): the
    # aircraft swings wide of corners, so a tracking margin is tried from small to large, and
    # within one, buildings the predicted flight comes too close to are grown and fence edges
    # it crosses are inset.  The first margin whose tour keeps every milestone wins; failing
    # that, the one that keeps the most.
    best = None
    failures = []
    for margin in sorted({p.tracking_margin_m, *(m for m in _TRACKING_MARGINS_M if m > p.tracking_margin_m)}):
        sc = with_planner(scenario, tracking_margin_m=margin)
        rm = roadmap if margin == p.tracking_margin_m else _edges_valid_in(roadmap, world, sc.planner.planning_clearance_m)
        try:
            found = _fly_checked_route(sc, world, rm, node_risk, resolution, entry_node, goals, plan_order, observer)
        except NoPathError as exc:
            failures.append(f"margin {margin:g} m: {exc}")
            continue
        if best is None or len(found[0].dropped) < len(best[0].dropped):
            best = (*found, sc)
        if not found[0].dropped:
            break
    if best is None:
        raise NoPathError("no tour that the autopilot flies clear of every building and inside the fence ("
                          + "; ".join(failures[-1:]) + ")")
    route, grown, inset, fly_warning, scenario_used = best
    if route.dropped and rechoose_dropped:  # cut off by the fly check's insets? chosen again where the tour flies
        again = _milestones_where_the_tour_flies(scenario_used, world, roadmap, node_risk, resolution, entry, entry_node,
                                                 samples, survey_idx, k, route, grown, inset, observer)
        if again is not None:
            route, grown, inset, milestones, clustering, tour, milestone_nodes = again
            fly_warning = None
    p = scenario_used.planner
    warnings = list(scenario.warnings) + [f"milestone {m} dropped: no flyable path to it and on from it" for m in route.dropped]
    if np.any(grown > 0):
        warnings.append("buildings grown by " + ", ".join(f"{g:.0f} m" for g in grown if g > 0)
                        + " so that the tour as the autopilot flies it keeps the planning clearance")
    if fly_warning:
        warnings.append(fly_warning)
    if np.any(inset > p.fence_margin_m):
        warnings.append("planned inside the fence by " + ", ".join(f"{x:.0f} m" for x in inset if x > 0)
                        + " on the edges the tour as the autopilot flies it would cross")
    waypoints, roles, ms_index, dropped, kept = route.waypoints_m, route.roles, route.ms_index, route.dropped, route.kept
    m_pts, m_roles, m_ms = with_approach(scenario, world, route.mission_m, route.mission_roles, route.mission_milestones)
    ms_pts = waypoints[list(ms_index)]
    observer("validate")
    return GlobalPlan(
        waypoints_m=waypoints,
        roles=tuple(roles),
        milestones_m=ms_pts,
        milestone_waypoint_index=tuple(ms_index),
        length_m=polyline_length_m(waypoints),
        grid=grid,
        samples=samples,
        clustering=clustering,
        tour=tour,
        roadmap=roadmap,
        all_milestones_m=milestones,
        dropped_milestones=tuple(dropped),
        warnings=tuple(warnings),
        milestone_nodes=tuple(int(n) for n in milestone_nodes),
        entry_node=entry_node,
        tour_milestones=tuple(kept),
        mission_waypoints_m=m_pts,
        mission_roles=tuple(m_roles),
        mission_milestones=tuple(m_ms),
    )


_FLY_CHECK_ATTEMPTS = 4
_GROW_EXTRA_M = 2.0
_TURN_WEIGHT_R = 2.0  # A* corner cost 2 R (1 - cos dpsi): a 90 deg corner costs two turn radii


@dataclass(frozen=True)
class _Route:
    waypoints_m: np.ndarray
    roles: tuple
    ms_index: tuple
    dropped: tuple
    kept: tuple
    mission_m: np.ndarray
    mission_roles: tuple
    mission_milestones: tuple


def _route(scenario, world, roadmap, node_risk, resolution, entry_node, goals, plan_order) -> _Route:
    """Legs entry -> milestones -> entry over ``roadmap`` in ``world``, shortcut, densified, validated."""
    p = scenario.planner
    uav = scenario.uav
    visits = np.zeros(roadmap.n_nodes, dtype=np.int64)
    search = _LegSearch(roadmap, node_risk, p.revisit_penalty, resolution, uav.min_turn_radius_m, world, scenario,
                        turn_weight_m=_TURN_WEIGHT_R * uav.min_turn_radius_m)
    legs, dropped_idx = _chain_legs(search, np.array([entry_node]), goals, entry_node, visits)
    dropped = [plan_order[i] for i in dropped_idx]
    kept = [m for m in plan_order if m not in dropped]
    if not kept:
        raise NoPathError(
            f"no milestone is reachable on a flyable path from the entry (first: milestone {plan_order[0]})",
            milestone_index=plan_order[0],
        )
    kept_nodes = [goals[plan_order.index(m)] for m in kept]
    waypoints, roles, ms_index = _assemble(search.points(), legs, kept_nodes, entry_node)
    waypoints, roles, ms_index = _shortcut(waypoints, roles, world, scenario)
    ms_pts = waypoints[list(ms_index)]
    require_valid(waypoints, world, uav, p.planning_clearance_m, milestones_m=ms_pts, what="global plan")
    ms_of_wp = {idx: m for idx, m in zip(ms_index, kept)}
    m_pts, m_roles, m_ms = valid_mission_from_corners(waypoints, roles, [ms_of_wp.get(i) for i in range(len(roles))],
                                                      uav, world, p.planning_clearance_m, what="global plan's mission")
    return _Route(waypoints, tuple(roles), tuple(ms_index), tuple(dropped), tuple(kept), m_pts, tuple(m_roles), tuple(m_ms))


_TRACKING_MARGINS_M: tuple[float, ...] = ()  # further margins to try (none: see the docstring of plan_global)


def _fly_checked_route(scenario, world, roadmap, node_risk, resolution, entry_node, goals, plan_order, observer):
    """Route, predict its flight, grow buildings / inset fence edges it comes too close to, re-route.
    Returns (route, grown per building, inset per fence edge); NoPathError when it does not converge."""
    p = scenario.planner
    grown = np.zeros(len(world.obstacles.cyl_radius_m))
    inset = np.full(len(world.fence.polygon_enu_m), p.fence_margin_m)  # per fence edge
    last_short = None
    best = None  # (worst shortfall, route, grown, inset): returned, with a warning, if nothing converges
    plan_world = _planning_world(world, grown, inset) if p.fence_margin_m > 0 else world
    if plan_world is None:
        raise NoPathError(f"the fence is too small for a {p.fence_margin_m:g} m planning margin")
    plan_roadmap = _edges_valid_in(roadmap, plan_world, p.planning_clearance_m) if p.fence_margin_m > 0 else roadmap
    for attempt in range(_FLY_CHECK_ATTEMPTS):
        try:
            route = _route(scenario, plan_world, plan_roadmap, node_risk, resolution, entry_node, goals, plan_order)
        except NoPathError:
            if best is None:
                raise  # not even the first attempt routes: the scenario has no tour
            break  # growing cut every route: keep the best tour so far
        observer("astar" if attempt == 0 else f"astar_{attempt}")
        if best is not None and _same_path(route.mission_m, best[1].mission_m) and attempt > 1:
            break  # growing no longer moves the route: its prediction cannot change either
        short, breach = _predicted_shortfall_m(scenario, world, route.mission_m)
        observer("fly_check" if attempt == 0 else f"fly_check_{attempt}")
        if not np.any(short > 0) and not np.any(breach > 0):
            return route, grown, inset, None
        worst = max(float(short.max()) if len(short) else 0.0, float(breach.max()))
        if best is None or (len(route.dropped), worst) < (len(best[1].dropped), best[0]):
            best = (worst, route, grown.copy(), inset.copy())
        # A small shortfall can leave the route where it is: grow by more when nothing improved.
        short_max = float(short.max()) if len(short) else 0.0  # no buildings: only the fence can be short
        stuck = last_short is not None and short_max >= last_short - 0.5 and not np.any(breach > 0)
        step = _GROW_EXTRA_M * (3.0 if stuck else 1.0)
        last_short = short_max
        grown += np.where(short > 0, short + step, 0.0)
        inset = inset + np.where(breach > 0, breach + step, 0.0)
        plan_world = _planning_world(world, grown, inset)
        if plan_world is None:
            break
        plan_roadmap = _edges_valid_in(roadmap, plan_world, p.planning_clearance_m)
    worst, route, grown, inset = best
    return route, grown, inset, (
        f"the tour as the autopilot's guidance is predicted to fly it comes {worst:.1f} m inside the planning "
        "clearance of a building or beyond the fence; the in-flight checks must correct it")


_RECHOSEN_K_LESS = (0, 2)  # milestone counts tried again: K, K - 2 (_milestones_where_the_tour_flies)


def _milestones_where_the_tour_flies(scenario, world, roadmap, node_risk, resolution, entry, entry_node, samples,
                                     survey_idx, k, route, grown, inset, observer):
    """The tour dropped milestones: the fly check grew buildings and inset fence edges until
    the autopilot's predicted flight kept clear (on a small or narrow fence an inset by the
    whole of a wide L1 swing can leave one corridor open, and the milestones beyond it are
    dropped).  Milestones chosen again among the survey samples of that planning world (K and
    K - 2 of them), routed and fly-checked from scratch in it and in the real world, can give a
    tour that reaches more of the fence.  One of them replaces the first plan only if its
    predicted flight is clean and its predicted coverage higher (the best such): a clean tour
    that covers less is not preferred to a flawed one the in-flight checks correct (on the
    Monte Carlo that choice lost coverage on 10 of 13 scenarios, 29 points on one), nor a
    flawed one that covers more to a clean one.  Random scenario 1027 (threshold 0.60): the
    first tour keeps 2 of 10 milestones (predicted coverage 50%), 6 of 10 chosen again fly
    clean at 90%.  Returns (route, grown, inset, milestones, clustering, tour, milestone nodes),
    or None when the first plan stays the best."""
    plan_world = _planning_world(world, grown, inset)
    if plan_world is None:
        return None
    survey = samples.points_m[survey_idx]
    ok = plan_world.inside(survey) & (plan_world.clearance_m(survey) >= node_clearance_m(scenario))
    sub = np.nonzero(ok)[0]

    def covered(r) -> float:
        mission = with_approach(scenario, world, r.mission_m, r.mission_roles, r.mission_milestones)[0]
        return float(predicted_coverage(scenario, mission)[0])

    best_cov = covered(route)
    best = None
    rm = _edges_valid_in(roadmap, plan_world, scenario.planner.planning_clearance_m)
    for less in _RECHOSEN_K_LESS:
        kk = k - less
        if kk < 2 or len(sub) < 2 * kk:
            continue
        clustering = cluster_milestones(survey[sub, :2], kk, seed=scenario.planner.seed)
        chosen = sub[clustering.medoid_indices]
        milestones = survey[chosen]
        tour = order_tour(entry, milestones)
        nodes = survey_idx[chosen]
        order = [int(i) for i in tour.order]
        # (The fly check starts every edge at the fence margin: counted once in the sum.)
        margin = scenario.planner.fence_margin_m
        for in_world, in_roadmap, g0, i0 in ((plan_world, rm, grown, inset - margin), (world, roadmap, 0.0, 0.0)):
            try:
                new_route, g, i, warning = _fly_checked_route(scenario, in_world, in_roadmap, node_risk, resolution,
                                                             entry_node, [int(nodes[m]) for m in order], order, observer)
            except NoPathError:
                continue
            cov = covered(new_route) if warning is None else -1.0
            if cov > best_cov:
                # Labels over every survey sample, for the plan's Voronoi view.
                labels = np.argmin(np.linalg.norm(survey[:, None, :2] - milestones[None, :, :2], axis=2), axis=1)
                full = Clustering(chosen, labels, float(clustering.objective), clustering.n_init)
                best_cov, best = cov, (new_route, g0 + g, i0 + i, milestones, full, tour, nodes)
    return best


def predicted_coverage(scenario: Scenario, mission_m: np.ndarray):
    """(fraction of the fence the camera sweeps on the predicted flight of ``mission_m``, the
    raster) -- the flight report's coverage (autonomy.coverage), for a plan before it flies."""
    track = _predicted_track(scenario, mission_m)
    raster = CoverageRaster.for_fence(scenario.fence, 5.0)
    raster.sweep_track(track.pos_m, scenario.camera)
    return raster.fraction, raster


_APPROACH_RUNS_L1 = (1.5, 1.0, 0.5)  # run-in lengths tried, in L1 distances


def with_approach(scenario: Scenario, world: World, mission_m, roles, milestones):
    """The mission with an "approach" waypoint before the entry, on the line of the first leg.

    After take-off the autopilot flies to the entry from wherever the climb ended, often
    heading the other way; turning onto the first leg there, L1 guidance swings tens of metres
    wide, right after the survey (and the fence check) started.  A run-in point 1.5 L1 (or
    L1, 0.5 L1) before the entry lines the aircraft up first.  It may lie outside the fence (the
    survey starts at the entry) but keeps the planning clearance, as does its run-in.  None
    fits: the mission is returned unchanged."""
    m = np.asarray(mission_m, float)
    if len(m) < 2 or (roles and roles[0] != "entry"):
        return m, tuple(roles), tuple(milestones)
    u = (m[1] - m[0])[:2]
    norm = float(np.linalg.norm(u))
    if norm < 1e-6:
        return m, tuple(roles), tuple(milestones)
    u = u / norm
    need = scenario.planner.planning_clearance_m
    for runs in _APPROACH_RUNS_L1:
        d = runs * scenario.uav.wp_radius_m
        p = np.array([m[0, 0] - d * u[0], m[0, 1] - d * u[1], m[0, 2]])
        if float(world.clearance_m(p)) < need:
            continue
        if float(world.segment_clearance_m(p[None, :], m[:1])[0]) < need:
            continue
        return np.vstack([p[None, :], m]), ("approach", *roles), (None, *milestones)
    return m, tuple(roles), tuple(milestones)


def _same_path(a: np.ndarray, b: np.ndarray) -> bool:
    return a.shape == b.shape and bool(np.allclose(a, b, atol=1e-6))


def _planning_world(world: World, grown_m: np.ndarray, inset_m: float) -> World | None:
    """The world the routes are planned in: buildings grown, fence inset (None: cannot inset that far)."""
    o = world.obstacles
    fence = world.fence
    if np.any(np.asarray(inset_m) > 0):
        poly = inset_polygon(fence.polygon_enu_m, inset_m)
        if poly is None:
            return None
        fence = Fence(poly, fence.polygon_latlon_deg, fence.min_alt_m, fence.max_alt_m)
    return World(fence, ObstacleSet(o.cyl_xy_m, o.cyl_radius_m + grown_m, o.cyl_height_m + grown_m, o.sph_xyz_m, o.sph_radius_m))


def _edges_valid_in(roadmap: Roadmap, world: World, clearance_m: float) -> Roadmap:
    """The roadmap without the edges that leave ``world``'s fence or come closer than ``clearance_m`` to its obstacles."""
    e = roadmap.edges()
    if not len(e):
        return roadmap
    ok = _edges_clear_of(roadmap, world.obstacles, clearance_m)
    # Every edge already passed this very fence's test when the roadmap was built: skip it.
    if roadmap.fence_checked is not world.fence:
        ok = _edges_inside(roadmap, ok, world)
    pts = roadmap.points_m
    if roadmap.edge_cost_m is None:
        # The same CSR, linked to the unfiltered roadmap: A* reuses its adjacency and its searches.
        return sub_roadmap(roadmap, ok)
    return roadmap_from_edges(pts, e[ok], roadmap.stats)


def _predicted_shortfall_m(scenario: Scenario, world: World, mission_m: np.ndarray, start_heading_rad=None):
    """(per building: how much closer than the planning clearance the predicted flight of the mission
    comes (<= 0: it keeps the clearance); how far outside the fence polygon it goes (<= 0: never)).
    The flight starts at mission_m[0] heading for mission_m[1]."""
    o = world.obstacles
    if len(mission_m) < 2:
        return np.zeros(len(o.cyl_radius_m)), np.zeros(len(world.fence.polygon_enu_m))
    track = _predicted_track(scenario, mission_m, start_heading_rad)
    if len(o.cyl_radius_m):
        d = o.signed_distance_each_m(track.pos_m)[:, : len(o.cyl_radius_m)].min(axis=0)
    else:
        d = np.zeros(0)
    return scenario.planner.planning_clearance_m - d, edge_breaches_m(world.fence.polygon_enu_m, track.pos_m)


def _predicted_track(scenario: Scenario, mission_m: np.ndarray, start_heading_rad=None):
    """The predicted flight of a whole mission from mission_m[0], heading for mission_m[1] (or
    ``start_heading_rad``), in the scenario's wind (autonomy.predict)."""
    start = mission_m[0]
    h = start_heading_rad if start_heading_rad is not None else heading_rad(start, mission_m[1])
    v = scenario.uav.cruise_speed_mps
    vel = np.array([math.cos(h), math.sin(h), 0.0]) * v + scenario.wind.velocity_enu_mps
    return predict_track(scenario.uav, scenario.wind.velocity_enu_mps, start, vel, v, mission_m[1:],
                         horizon_s=mission_horizon_s(scenario, mission_m), wp_radius_m=scenario.uav.wp_radius_m)


def edge_breaches_m(poly: np.ndarray, points_m: np.ndarray) -> np.ndarray:
    """Per polygon edge: how far the points outside the polygon lie beyond it (0 where none) (N,) [m]."""
    n = len(poly)
    out = np.zeros(n)
    pts = np.asarray(points_m, float)[:, :2]
    outside = ~points_in_polygon(pts, poly)
    if not outside.any():
        return out
    q = pts[outside]
    a = poly
    b = np.roll(poly, -1, axis=0)
    ab = b - a
    t = np.clip(np.einsum("pnk,nk->pn", q[:, None, :] - a[None], ab) / np.einsum("nk,nk->n", ab, ab), 0.0, 1.0)
    closest = a[None] + t[..., None] * ab[None]
    dist = np.linalg.norm(q[:, None, :] - closest, axis=-1)  # (P, N)
    nearest = np.argmin(dist, axis=1)
    np.maximum.at(out, nearest, dist[np.arange(len(q)), nearest])
    return out


def mission_horizon_s(scenario: Scenario, mission_m: np.ndarray) -> float:
    """Long enough to fly the whole mission (1.5 x its length at cruise speed, plus a minute)."""
    return 1.5 * polyline_length_m(mission_m) / scenario.uav.cruise_speed_mps + 60.0


# Each corner of a turn polygon turns at most this much: with WP_RADIUS = L1 the turn starts
# L1 * angle / 90 ahead, about the fillet tangent of R_L1 = L1 / 2 at 45 deg (0.41 R vs 0.5 R).
MISSION_MAX_TURN_RAD = math.radians(45.0)


def mission_from_corners(points_m, roles, milestones, radius_m: float, first: int = 1, min_radius_m: float | None = None):
    """Densify sharp corners (autonomy.turns) keeping per-waypoint roles and milestone ids.

    A replaced corner's middle polygon vertex keeps its role and milestone; the other
    vertices are "turn" waypoints.
    """
    r_min = min_radius_m if min_radius_m is not None else radius_m
    radii = corner_radii_m(points_m, min(r_min, radius_m), radius_m, MISSION_MAX_TURN_RAD, first=first)
    return _densified_mission(points_m, roles, milestones, radii, first)[:3]


def _densified_mission(points_m, roles, milestones, radii, first: int):
    pts, origin, middle = densify_corners(points_m, radii, MISSION_MAX_TURN_RAD, first=first)
    mids = {v: k for k, v in middle.items()}
    out_roles, out_ms = [], []
    for j, o in enumerate(origin):
        if o in middle and mids.get(j) is None:
            out_roles.append("turn")
            out_ms.append(None)
        else:
            out_roles.append(roles[o])
            out_ms.append(milestones[o])
    return pts, out_roles, out_ms, origin


def valid_mission_from_corners(points_m, roles, milestones, uav, world: World, clearance_m: float, *, what: str):
    """:func:`mission_from_corners` at the guidance's corner radius (``uav.corner_radius_m``), validated
    (autonomy.validate) in ``world`` with ``clearance_m``; PlanValidationError if it is not flyable.

    A corner whose polygon at that radius breaks the clearance, the fence or the turn fit (a
    wider turn cuts further inside the corner, towards a building standing there) is drawn at
    R_min instead: that polygon circumscribes the R_min fillet the corner path was validated
    with and lies between that arc and the two legs, so it keeps what they keep.  Corners that
    keep everything at the wider radius are left as :func:`mission_from_corners` draws them.
    """
    r_min = min(uav.min_turn_radius_m, uav.corner_radius_m)
    r_max = np.full(len(points_m), float(uav.corner_radius_m))
    while True:
        radii = corner_radii_m(points_m, r_min, r_max, MISSION_MAX_TURN_RAD)
        pts, m_roles, m_ms, origin = _densified_mission(points_m, roles, milestones, radii, 1)
        violations = check_path(pts, world, uav, clearance_m)
        # A violation's index is a waypoint or the segment starting there: both ends count.
        touched = {origin[j] for v in violations for j in (v.index, v.index + 1) if 0 <= j < len(origin)}
        wide = [k for k in touched if r_max[k] > r_min + 1e-9]
        if not wide:
            raise_violations(violations, what)
            return pts, m_roles, m_ms
        r_max[wide] = r_min


def _arrival(roadmap: Roadmap, nodes: np.ndarray) -> tuple[float, float]:
    """Heading [rad] and horizontal length [m] of a leg's last segment."""
    a, b = roadmap.points_m[nodes[-2]], roadmap.points_m[nodes[-1]]
    return heading_rad(a, b), float(np.linalg.norm((b - a)[:2]))


@dataclass(frozen=True)
class _LegSearch:
    """A* legs with the planner's fixed cost parameters, and Dubins bridges where the roadmap fails.

    Bridge points are not roadmap nodes: they get indices from N on
    (``extra_points``, filled during one planning call only).
    """

    roadmap: Roadmap
    node_risk: np.ndarray
    revisit_penalty: float
    risk_weight_m: float
    turn_radius_m: float
    world: World
    scenario: Scenario
    extra_points: list = field(default_factory=list)
    arrivals: int = 8
    turn_weight_m: float = 0.0

    def points(self) -> np.ndarray:
        if not self.extra_points:
            return self.roadmap.points_m
        return np.vstack([self.roadmap.points_m, np.asarray(self.extra_points, float)])

    def heading_of(self, nodes: np.ndarray) -> tuple[float, float]:
        """Heading [rad] and horizontal length [m] of the last segment of a node path."""
        pts = self.points()
        a, b = pts[nodes[-2]], pts[nodes[-1]]
        return heading_rad(a, b), float(np.linalg.norm((b - a)[:2]))

    def bridge(self, prev: np.ndarray, goal: int, *, run_in_m: float) -> np.ndarray | None:
        """A Dubins bridge from the end of ``prev`` (flying its last heading) to node ``goal``, as a node path."""
        if len(prev) < 2:
            return None
        hd, _ = self.heading_of(prev)
        pts = self.points()
        br = dubins_bridge_m(self.world, self.scenario, pts[prev[-1]], hd, pts[goal], run_in_m=run_in_m)
        if br is None:
            return None
        first = self.roadmap.n_nodes + len(self.extra_points)
        self.extra_points.extend(br[:-1].tolist())
        return np.concatenate([[int(prev[-1])], np.arange(first, first + len(br) - 1), [goal]]).astype(np.int64)

    def leg(self, start: int, goal: int, visits, arrived_by: np.ndarray | None) -> "_Arrivals | tuple":
        """Candidate paths start -> goal (cheapest first, distinct final edges), flown on from the
        heading of ``arrived_by`` (the previous leg's nodes; None = free heading). Empty if none.

        The search stops at its first arrival; the other arrivals (the same search run on for up to
        4x its expansions + 200) are searched only when a caller goes past the first (:class:`_Arrivals`)."""
        heading, straight = (None, math.inf) if arrived_by is None or len(arrived_by) < 2 else self.heading_of(arrived_by)
        visits = np.array(visits, copy=True)  # the later search must see the counts of now

        def search(arrivals: int):
            return astar_roadmap(
                self.roadmap, start, goal,
                node_risk=self.node_risk, visit_counts=visits, revisit_penalty=self.revisit_penalty,
                risk_weight_m=self.risk_weight_m, turn_radius_m=self.turn_radius_m,
                start_heading_rad=heading, start_straight_m=straight, goal_arrivals=arrivals,
                turn_weight_m=self.turn_weight_m,
            )

        res = search(1)
        if res.status != "found":
            return ()
        first = np.asarray(res.nodes, dtype=np.int64)
        if self.arrivals <= 1:
            return (first,)
        return _Arrivals(first, lambda: search(self.arrivals))


class _Arrivals:
    """A leg's candidate paths, cheapest first, the first known and the rest searched on demand.

    A* pops states in the same order whether it stops at the first arrival at the goal or runs on
    for more, so the first path is the full search's first one and the rest are the full search's
    too: the tour chains the same legs, the extra search is made only for a leg whose first arrival
    leaves the next leg no flyable start (measured: most legs never need it)."""

    __slots__ = ("_items", "_more")

    def __init__(self, first: np.ndarray, more):
        self._items = [first]
        self._more = more  # () -> SearchResult with every arrival; None once run

    def _expand(self) -> None:
        if self._more is not None:
            res, self._more = self._more(), None
            if res.status == "found" and res.alternatives:
                self._items = [self._items[0]] + [np.asarray(a, np.int64) for a in res.alternatives[1:]]

    def __bool__(self) -> bool:
        return True

    def __len__(self) -> int:
        self._expand()
        return len(self._items)

    def __getitem__(self, k: int) -> np.ndarray:
        if k != 0:
            self._expand()
        return self._items[k]

    def __iter__(self):
        yield self._items[0]
        self._expand()
        yield from self._items[1:]


def _chain_legs(search: _LegSearch, base: np.ndarray, goals: list[int], return_node: int, visits: np.ndarray):
    """Chain heading-constrained legs from ``base`` (a node path ending at the start; one node = free
    heading) -> goals[0] -> ... -> return_node.

    Each leg keeps its alternative arrivals; the next leg is tried from each
    until one is flyable (and that arrival is committed).  A milestone no
    arrival can fly to is dropped -- unless nothing at all (no later
    milestone, not the way back) is flyable from the milestone before it
    while the one before that reaches it: then that dead end is dropped
    instead and the tour goes on from the one before it.  When the way back to the entry fails, the last milestone is
    dropped and the return is tried from the one before.
    Returns (legs as node arrays, indices into ``goals`` of dropped ones).
    """
    # Stack of (goal index, alternatives of the leg that reached it); the entry is the base.
    stack: list[tuple[int, tuple[np.ndarray, ...]]] = [(-1, (np.asarray(base, np.int64),))]
    dropped: list[int] = []

    n_roadmap = len(visits)

    # (id(alts), target) -> (alts, (k, legs)): an attempt made before from the same arrivals.
    # Valid while ``visits`` stands (it weighs the legs' costs), so cleared whenever it changes.
    memo: dict = {}

    def count(nodes: np.ndarray, delta: int, into: np.ndarray | None = None) -> None:
        """V_count over roadmap nodes only (bridge points are not searchable nodes)."""
        if into is None:
            memo.clear()
        v = visits if into is None else into
        idx = nodes[1:]
        v[idx[idx < n_roadmap]] += delta

    def try_from(alts, goal: int):
        for k, prev in enumerate(alts):
            trial_visits = visits.copy()  # every leg below the top is counted in ``visits``
            count(prev, 1, trial_visits)
            nxt = search.leg(int(prev[-1]), goal, trial_visits, prev if len(prev) > 1 else None)
            if nxt:
                return k, nxt
        return None, ()

    def attempt(alts, target: int, run_in_m: float):
        """(index of the arrival used, candidate legs) from ``alts`` to ``target``: a roadmap leg,
        else a Dubins bridge; (None, ()) if neither flies."""
        hit = memo.get((id(alts), target))
        if hit is not None and hit[0] is alts:
            return hit[1]
        k, nxt = try_from(alts, target)
        if not nxt:
            k = None
            for j, prev in enumerate(alts):
                br = search.bridge(prev, target, run_in_m=run_in_m)
                if br is not None:
                    k, nxt = j, (br,)
                    break
        memo[(id(alts), target)] = (alts, (k, nxt))
        return k, nxt

    def run_in_for(gi):  # a milestone is reached with a straight run-in; the way back needs none
        return 0.0 if gi is None else search.turn_radius_m

    for gi in list(range(len(goals))) + [None]:
        while True:
            top_i, alts = stack[-1]
            target = return_node if gi is None else goals[gi]
            k, nxt = attempt(alts, target, run_in_for(gi))
            if nxt:
                chosen = alts[k]
                count(chosen, 1)
                stack[-1] = (top_i, (chosen,))
                if gi is not None:
                    stack.append((gi, nxt))
                else:
                    stack.append((len(goals), (nxt[0],)))
                    count(nxt[0], 1)
                break
            if gi is not None:
                # A dead end: the top milestone's arrival flies on to nothing at all (a milestone
                # just past the entry, reached heading for a close fence edge), while the one
                # before it reaches this goal.  Dropping every later milestone for it would leave
                # no tour: drop it and go on from the one before.  (Asked in that order: the goal
                # from below is one search, the dead end one per later goal.)
                if (len(stack) > 1 and attempt(stack[-2][1], target, run_in_for(gi))[1]
                        and not any(attempt(alts, goals[j] if j < len(goals) else return_node,
                                            run_in_for(j if j < len(goals) else None))[1]
                                    for j in range(gi + 1, len(goals) + 1))):
                    last_i, _ = stack.pop()
                    dropped.append(last_i)
                    count(stack[-1][1][0], -1)  # un-commit, as for a failed return below
                    continue
                dropped.append(gi)
                break
            # No way back to the entry from the last milestone: drop it, retry from the one before.
            if len(stack) == 1:
                return [], list(range(len(goals)))
            last_i, last_alts = stack.pop()
            dropped.append(last_i)
            # The new top's arrival was committed when the dropped leg was chosen; un-commit it
            # (the top of the stack is never counted in ``visits``).
            count(stack[-1][1][0], -1)
    legs = [alts[0] for _, alts in stack[1:]]
    return legs, sorted(dropped)


def _edges_clear_of(roadmap: Roadmap, obstacles: ObstacleSet, clearance_m: float) -> np.ndarray:
    """Which of ``roadmap.edges()`` keep ``clearance_m`` from every one of ``obstacles`` (E,) bool:
    ``segment_clearance_m >= clearance_m``, computed only for the edges whose midpoint lies within
    an obstacle's horizontal reach (radius + clearance + the edge's half length).  Every other edge
    passes its obstacles horizontally farther than radius + clearance, so it keeps the clearance:
    a few hundred of the ~10,000 edges are measured instead of all."""
    e = roadmap.edges()
    ok = np.ones(len(e), bool)
    if not len(e) or obstacles.count == 0:
        return ok
    tree, mid, half = roadmap.edge_midpoint_index
    centres = np.vstack([obstacles.cyl_xy_m, obstacles.sph_xyz_m[:, :2]])
    reach = np.concatenate([obstacles.cyl_radius_m, obstacles.sph_radius_m]) + clearance_m + 1e-6
    near = []
    for c, r, cand in zip(centres, reach, tree.query_ball_point(centres, reach + float(half.max()))):
        cand = np.asarray(cand, np.int64)
        # Each edge by its own half length: nearer than that to the centre, it is measured.
        near.append(cand[np.hypot(*(mid[cand] - c).T) - half[cand] <= r])
    idx = np.unique(np.concatenate(near)) if near else np.zeros(0, np.int64)
    if len(idx):
        pts = roadmap.points_m
        ok[idx] = obstacles.segment_clearance_m(pts[e[idx, 0]], pts[e[idx, 1]]) >= clearance_m
    return ok


def _edges_inside(roadmap: Roadmap, keep: np.ndarray, world: World) -> np.ndarray:
    """``keep`` (E,) over ``roadmap.edges()`` and'ed with ``world.segment_inside``, which is asked only
    for the kept edges near the fence's boundary: an edge whose midpoint lies inside the polygon
    farther from its boundary than half the edge's length (+ 1 mm), with both ends in the band,
    lies inside as a whole (most of them, the fence inset by metres)."""
    idx = np.flatnonzero(keep)
    if not len(idx):
        return keep.copy()
    _, mid, half = roadmap.edge_midpoint_index
    e = roadmap.edges()[idx]
    a, b = roadmap.points_m[e[:, 0]], roadmap.points_m[e[:, 1]]
    band = world.fence.in_band
    sure = band(a[:, 2]) & band(b[:, 2]) & world.deep_inside_xy(mid[idx], half[idx] + 1e-3)
    out = keep.copy()
    rest = ~sure
    out[idx[rest]] = world.segment_inside(a[rest], b[rest])
    return out


def _assemble(points_m: np.ndarray, legs, milestone_nodes, entry_node: int):
    """Concatenate legs (node paths over ``points_m``) into one waypoint list with roles."""
    ms_set = {int(n) for n in milestone_nodes}
    nodes: list[int] = [entry_node]
    for leg in legs:
        nodes.extend(int(n) for n in leg[1:])
    pts = points_m[nodes]
    roles = []
    ms_index = []
    returning = False
    seen_ms: set[int] = set()
    for i, n in enumerate(nodes):
        if i == 0:
            roles.append("entry")
        elif n in ms_set and n not in seen_ms:
            roles.append("milestone")
            ms_index.append(i)
            seen_ms.add(n)
            returning = len(seen_ms) == len(ms_set)
        elif i == len(nodes) - 1:
            roles.append("return")
        else:
            roles.append("return" if returning else "path")
    return pts.copy(), roles, ms_index


def _segment_ok(world: World, scenario: Scenario, a: np.ndarray, b: np.ndarray):
    """Whether straight segments a -> b ((3,) or (N, 3) each [m]) are flyable: a horizontal extent,
    the climb limit, inside the fence and band, the planning clearance.  A bool, or (N,) bools.

    Vectorised: the fence and clearance queries run once for all segments that pass the cheap tests.
    """
    a2, b2 = np.atleast_2d(a), np.atleast_2d(b)
    d = b2 - a2
    lh = np.sqrt(d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1])
    ok = lh >= 1e-6
    with np.errstate(divide="ignore", invalid="ignore"):
        ok &= ~(np.abs(d[:, 2]) / lh > math.tan(max_edge_angle_rad(scenario.uav)))
    idx = np.flatnonzero(ok)
    if len(idx):
        inside = world.segment_inside(a2[idx], b2[idx])
        ok[idx[~inside]] = False
        idx = idx[inside]
    if len(idx):
        ok[idx] = world.segment_clearance_m(a2[idx], b2[idx]) >= scenario.planner.planning_clearance_m
    return bool(ok[0]) if np.ndim(a) == 1 else ok


def _local_turns_ok(pts: np.ndarray, a: int, b: int, world: World, scenario: Scenario) -> bool:
    """Whether the corners at positions a and b = a + 1 of ``pts`` (just joined) are flyable.

    Checks the fillet tangent sums on the three segments touching a or b and
    the clearance and containment of the two fillet arcs; tangents are taken
    on a window wide enough that every one used has both its neighbours.
    """
    radius = scenario.uav.min_turn_radius_m
    lo = max(0, a - 2)
    hi = min(len(pts), b + 3)
    win = pts[lo:hi]
    t = fillet_tangent_lengths_m(win, radius)
    if lo > 0:
        t[0] = 0.0  # not used: only segments from a - 1 on are checked
    lh = np.linalg.norm(np.diff(win[:, :2], axis=0), axis=1)
    for seg in (a - 1, a, b):
        k = seg - lo
        if 0 <= k < len(lh) and seg >= 0 and t[k] + t[k + 1] > lh[k] + 1e-6:
            return False
    # An arc depends only on its corner and the two neighbours: build just the two needed.
    lo2 = max(0, a - 1)
    arcs = [arc for arc in fillet_arcs_m(pts[lo2 : min(len(pts), b + 2)], radius) if arc[0] + lo2 in (a, b)]
    if not arcs:
        return True
    # Both arcs in one query: the per-call overhead, not the geometry, is what costs here.
    _, clear, inside = arcs_clearance_inside(arcs, world)
    return bool(np.all(clear >= scenario.planner.planning_clearance_m) and np.all(inside))


def _shortcut(waypoints: np.ndarray, roles: list[str], world: World, scenario: Scenario):
    """Greedy shortcutting between fixed points (entry, milestones, end), keeping the invariants.

    From each kept waypoint, jump to the farthest later waypoint of the same
    leg that a valid straight segment reaches with both new corners flyable.
    """
    fixed = [i for i, r in enumerate(roles) if r in ("entry", "milestone")] + [len(roles) - 1]
    keep = list(range(len(waypoints)))
    # Every segment the greedy may try (i < j - 1 within a leg), tested in one vectorised call.
    cand = [(i, j) for lo, hi in zip(fixed[:-1], fixed[1:]) for i in range(lo, hi - 1) for j in range(i + 2, hi + 1)]
    seg_ok = {}
    if cand:
        ci, cj = np.array(cand).T
        seg_ok = dict(zip(cand, _segment_ok(world, scenario, waypoints[ci], waypoints[cj]).tolist()))
    for s_i in range(len(fixed) - 1):
        i, hi = fixed[s_i], fixed[s_i + 1]
        while i < hi:
            j = hi
            while j > i + 1:
                if seg_ok[(i, j)]:
                    trial = [k for k in keep if not (i < k < j)]
                    a = trial.index(i)
                    if _local_turns_ok(waypoints[trial], a, a + 1, world, scenario):
                        keep = trial
                        break
                j -= 1
            i = j
    new_roles = [roles[k] for k in keep]
    ms_index = [n for n, r in enumerate(new_roles) if r == "milestone"]
    return waypoints[keep].copy(), new_roles, ms_index


# -- Dubins bridges: heading-constrained connections the roadmap cannot make ----------------

_BRIDGE_MAX_ARC_STEP_RAD = math.radians(30.0)
_BRIDGE_GOAL_HEADINGS = 12


def dubins_polyline_m(start_xy_yaw, goal_xy_yaw, turn_radius_m: float, max_step_rad: float = _BRIDGE_MAX_ARC_STEP_RAD):
    """A 2D Dubins path as a polyline flyable by fillets at ``turn_radius_m`` (M, 2) [m], end points excluded.

    Each arc of the Dubins path of radius R' is replaced by the vertices of
    its circumscribed polygon (one per turn of at most ``max_step_rad``): a
    corner turning D has fillet tangent R tan(D/2) and the polygon's sides
    are 2 R' tan(D/2), so with R' >= R every corner's fillet fits in half of
    each side.  Straight parts are the lines between the polygons.
    """
    from .dubins import dubins_shortest

    path = dubins_shortest(tuple(start_xy_yaw), tuple(goal_xy_yaw), turn_radius_m)
    x, y, yaw = start_xy_yaw
    verts = []
    for kind, seg in zip(path.word, path.segment_lengths_m):
        if kind == "S":
            x += seg * math.cos(yaw)
            y += seg * math.sin(yaw)
            continue
        theta = seg / turn_radius_m
        if theta < 1e-9:
            continue
        k = max(1, int(math.ceil(theta / max_step_rad - 1e-9)))
        d = theta / k
        side = 1.0 if kind == "L" else -1.0
        cx = x - side * turn_radius_m * math.sin(yaw)
        cy = y + side * turn_radius_m * math.cos(yaw)
        a0 = math.atan2(y - cy, x - cx)
        rv = turn_radius_m / math.cos(d / 2.0)
        for i in range(k):
            a = a0 + side * (i + 0.5) * d
            verts.append((cx + rv * math.cos(a), cy + rv * math.sin(a)))
        a_end = a0 + side * theta
        x, y = cx + turn_radius_m * math.cos(a_end), cy + turn_radius_m * math.sin(a_end)
        yaw += side * theta
    return np.array(verts, float).reshape(-1, 2)


def dubins_bridge_m(
    world: World,
    scenario: Scenario,
    start_m: np.ndarray,
    heading_rad: float,
    goal_m: np.ndarray,
    *,
    run_in_m: float,
) -> np.ndarray | None:
    """Shortest valid Dubins-based polyline from ``start_m`` (flying ``heading_rad``) to ``goal_m``.

    Tries ``_BRIDGE_GOAL_HEADINGS`` arrival headings; each candidate ends with a
    straight run-in of ``run_in_m`` into the goal (room for the next leg's first
    turn).  Altitude varies linearly with horizontal distance.  Every segment must
    pass the roadmap's edge tests and every corner the fillet rule.  Returns the
    points after ``start_m`` up to and including ``goal_m`` (M, 3), or None.
    """
    radius = scenario.uav.min_turn_radius_m
    # A little larger than R_min: the polygon corners then fit strictly, never on the limit.
    r_arc = radius * 1.05
    # Every arrival heading's polyline first (cheap), then the checks (the cost) shortest first
    # until one passes: the shortest valid one, the lowest heading index among equal lengths.
    cands = []
    for j in range(_BRIDGE_GOAL_HEADINGS):
        h = 2.0 * math.pi * j / _BRIDGE_GOAL_HEADINGS
        pre = goal_m[:2] - run_in_m * np.array([math.cos(h), math.sin(h)])
        mid = dubins_polyline_m((float(start_m[0]), float(start_m[1]), heading_rad), (float(pre[0]), float(pre[1]), h), r_arc)
        xy = np.vstack([start_m[:2], mid, [pre] if run_in_m > 1e-6 else np.zeros((0, 2)), goal_m[:2]])
        # Drop consecutive duplicates (a zero-length arc or run-in).
        keep = np.concatenate([[True], np.linalg.norm(np.diff(xy, axis=0), axis=1) > 1e-6])
        xy = xy[keep]
        if len(xy) < 2:
            continue
        seg = np.linalg.norm(np.diff(xy, axis=0), axis=1)
        cands.append((float(seg.sum()), j, xy, seg))
    cands.sort(key=lambda c: (c[0], c[1]))
    # Altitude linear in horizontal distance; a candidate climbing steeper than an edge may is out.
    dz_m = goal_m[2] - start_m[2]
    max_slope = math.tan(max_edge_angle_rad(scenario.uav))
    paths = []
    for length, _, xy, seg in cands:
        if abs(dz_m) / max(length, 1e-9) > max_slope:
            continue
        s = np.concatenate([[0.0], np.cumsum(seg)]) / max(length, 1e-9)
        paths.append(np.column_stack([xy, start_m[2] + s * dz_m]))
    if not paths:
        return None
    # Containment of every candidate's segments in one call (a test per segment: the same
    # numbers as a call per candidate; most candidates fail here, so it was most of the cost).
    inside = np.split(world.segment_inside(np.vstack([p[:-1] for p in paths]), np.vstack([p[1:] for p in paths])),
                      np.cumsum([len(p) - 1 for p in paths])[:-1])
    # The obstacle distance at every candidate's corners and segment midpoints, in one call too: a
    # segment is never clearer than a point on it, so a point inside the clearance fails its
    # candidate without the costly exact test along the segments (the 1e-6 m keeps rounding on
    # the exact test's side: it would fail such a candidate too).
    clearance = scenario.planner.planning_clearance_m
    probes = np.split(world.clearance_m(np.vstack([np.vstack([p, 0.5 * (p[:-1] + p[1:])]) for p in paths])),
                      np.cumsum([2 * len(p) - 1 for p in paths])[:-1])
    for pts, seg_inside, probe_m in zip(paths, inside, probes):
        if not np.all(seg_inside) or np.min(probe_m) < clearance - 1e-6:
            continue
        a, b = pts[:-1], pts[1:]
        if np.min(world.segment_clearance_m(a, b)) < clearance:
            continue
        if not all(_local_turns_ok(pts, i, i + 1, world, scenario) for i in range(1, len(pts) - 1)):
            continue
        return pts[1:]
    return None


@dataclass(frozen=True)
class Route:
    """A replanned remainder of the tour, from (not including) the aircraft's position."""

    waypoints_m: np.ndarray  # (N, 3)
    roles: tuple[str, ...]
    milestone_ids: tuple[int | None, ...]  # per waypoint: the milestone it is, or None
    dropped: tuple[int, ...]  # milestone ids that could not be reached
    unsafe: tuple[int, ...]  # milestone ids inside the new obstacles' buffers


def amendment_base(plan: GlobalPlan, scenario: Scenario, start_m) -> Roadmap:
    """The plan's roadmap with ``start_m`` (the aircraft's position [m]) joined to its nearest
    nodes by every edge that has a length and keeps the climb limit (:func:`autonomy.prm.join_points`):
    :func:`replan_route` keeps the edges valid in its world from it."""
    return join_points(plan.roadmap, np.asarray(start_m, float)[None, :], scenario.uav, scenario.planner.prm_neighbors)


def amendment_roadmap(plan: GlobalPlan, scenario: Scenario, world: World, new_obstacles: ObstacleSet, start_m,
                      base: Roadmap | None = None) -> tuple[Roadmap, float]:
    """The roadmap :func:`replan_route` searches, and the clearance [m] of the start's edges.

    The plan's roadmap without the edges the new obstacles cut; inside an inset fence (the
    autopilot was predicted to swing out) without those that leave it too; the aircraft's
    position (``start_m``) its last node, joined as :func:`autonomy.prm.connect_points` joins it.
    Already closer than the planning clearance to something (it is flying away from it), the
    start's own edges may keep what it has now, never less than the safety clearance.

    A subset of ``base`` (:func:`amendment_base` for this start; made when None): every retry of
    one amendment (grown obstacles, an inset fence) is searched on the same adjacency, made once
    (the searches the same as on a fresh roadmap, :func:`autonomy.prm.sub_roadmap`).
    """
    p = scenario.planner
    start = np.asarray(start_m, float)
    if base is None:
        base = amendment_base(plan, scenario, start)
    elif base.n_nodes != plan.roadmap.n_nodes + 1 or not np.array_equal(base.points_m[-1], start):
        raise ValueError("the amendment base was joined at another start")
    start_clearance = max(p.safety_clearance_m, min(p.planning_clearance_m, float(world.clearance_m(start)) - 0.5))
    e = base.edges()
    from_start = e[:, 1] == base.n_nodes - 1  # (i < j: the start, the last node, is always j)
    old = ~from_start
    keep = np.empty(len(e), bool)
    # The plan's own edges, in the same order as among the base's.
    keep_old = _edges_clear_of(plan.roadmap, new_obstacles, p.planning_clearance_m)
    if world.fence is not scenario.fence:
        keep_old = _edges_inside(plan.roadmap, keep_old, world)
    keep[old] = keep_old
    keep[from_start] = edges_valid_in(base.points_m, e[from_start], world, start_clearance)
    return sub_roadmap(base, keep), start_clearance


def replan_route(
    plan: GlobalPlan,
    scenario: Scenario,
    world: World,
    new_obstacles: ObstacleSet,
    start_m,
    heading_rad: float,
    milestone_ids,
    *,
    reorder: bool = False,
    base: Roadmap | None = None,
) -> Route:
    """Global path amendment in flight: from the aircraft (position, heading) through the given
    unvisited milestones and back to the entry, avoiding ``new_obstacles`` too (``world`` must
    already contain them).  The milestones keep the given (tour) order; ``reorder`` re-orders them
    nearest first then 2-opt / Or-opt, as after a skipped milestone (the paper: "route to the
    nearest unvisited safe milestone").

    Milestones that now lie within the node clearance of an obstacle are unsafe and skipped
    (the paper: "marked unsafe"); the rest are chained as in the initial plan.  Raises
    NoPathError when not even the way back to the entry is flyable.

    ``base``: :func:`amendment_base` for this start (made here when None); the retries of one
    amendment pass the same one.
    """
    p = scenario.planner
    uav = scenario.uav
    start = np.asarray(start_m, float)
    roadmap, start_clearance = amendment_roadmap(plan, scenario, world, new_obstacles, start, base)
    start_node = roadmap.n_nodes - 1
    if roadmap.degree()[start_node] == 0:
        raise StartInvalidError("the aircraft's position connects to no roadmap node")
    node_risk = np.concatenate([plan.grid.risk_at(roadmap.points_m[:-1]), plan.grid.risk_at(start[None, :])])
    ids = [int(m) for m in milestone_ids]
    clear = world.clearance_m(plan.all_milestones_m[ids]) if ids else np.zeros(0)
    unsafe = tuple(m for m, c in zip(ids, clear) if c < node_clearance_m(scenario))
    safe = [m for m in ids if m not in unsafe]
    if safe and reorder:
        order = order_tour(start, plan.all_milestones_m[safe], return_to_start=False).order
        safe = [safe[int(i)] for i in order]
    behind = start - np.array([math.cos(heading_rad), math.sin(heading_rad), 0.0]) * (2.0 * uav.min_turn_radius_m)
    # The heading-constrained search keeps the turns' fit but not their fillets' clearance: a
    # corner whose turn swings into a building's clearance (Monte Carlo 1037: 3.6 m from it,
    # every amendment for 20 s failing) takes its node out of the roadmap, and the search runs
    # again without it -- lazily, as only the path found is checked.
    protected = {start_node, int(plan.entry_node)} | {int(plan.milestone_nodes[m]) for m in safe}
    blocked = np.zeros(roadmap.n_nodes, bool)
    edges = roadmap.edges()
    searched = roadmap
    first_failure: PlanningError | None = None  # what was wrong with the path first found: the error told
    for _ in range(_AMEND_CORNER_ROUNDS):
        route, failure, bad_nodes = _amended_route(plan, scenario, world, searched, node_risk, start_node, start,
                                                   behind, safe, unsafe, start_clearance)
        if route is not None:
            return route
        first_failure = first_failure or failure
        bad_nodes = [n for n in bad_nodes if n < roadmap.n_nodes and n not in protected and not blocked[n]]
        if not bad_nodes:
            break
        blocked[bad_nodes] = True
        searched = sub_roadmap(roadmap, ~(blocked[edges[:, 0]] | blocked[edges[:, 1]]))
    raise first_failure


# Rounds of replan_route's search, each without the nodes whose corners did not fly in the last.
_AMEND_CORNER_ROUNDS = 3


def _amended_route(plan, scenario, world, roadmap, node_risk, start_node, start, behind, safe, unsafe,
                   start_clearance):
    """One search of :func:`replan_route` on ``roadmap``: (Route, None, ()) or (None, the failure,
    the roadmap nodes of the searched path whose corners do not fly)."""
    p = scenario.planner
    uav = scenario.uav
    resolution = plan.grid.resolution_m
    search = _LegSearch(roadmap, node_risk, p.revisit_penalty, resolution, uav.min_turn_radius_m, world, scenario)
    search.extra_points.append(behind.tolist())
    base = np.array([roadmap.n_nodes, start_node], np.int64)
    visits = np.zeros(roadmap.n_nodes, dtype=np.int64)
    legs, dropped_idx = _chain_legs(search, base, [plan.milestone_nodes[m] for m in safe], plan.entry_node, visits)
    dropped = tuple(safe[i] for i in dropped_idx)
    kept = [m for m in safe if m not in dropped]
    if not legs:
        return None, NoPathError("no flyable path from the aircraft back to the entry", milestone_index=None), ()
    pts_all = search.points()
    nodes = [start_node] + [int(n) for leg in legs for n in leg[1:]]
    pts = pts_all[nodes]
    node_to_ms = {plan.milestone_nodes[m]: m for m in kept}
    roles, ms_ids = ["path"], [None]
    seen: set[int] = set()
    for n in nodes[1:]:
        m = node_to_ms.get(n)
        if m is not None and m not in seen:
            roles.append("milestone")
            ms_ids.append(m)
            seen.add(m)
        else:
            roles.append("return" if len(seen) == len(kept) else "path")
            ms_ids.append(None)
    roles[-1] = "return"
    # Shortcut between the fixed points (the start counts as fixed).
    roles_fixed = ["entry"] + roles[1:]
    keep_ms = [m for m in ms_ids if m is not None]
    shortcut = _shortcut(pts, roles_fixed, world, scenario)
    # The shortcut knows no heading at the start: where it leaves the aircraft a first turn
    # tighter than R_min (or a corner that does not fly), the path as searched from that heading
    # is tried.
    failure: PlanningError | None = None
    for pts2, roles2, _ in (shortcut, (pts, roles_fixed, None)):
        ms_iter = iter(keep_ms)
        ms_ids2 = [next(ms_iter) if r == "milestone" else None for r in roles2]
        try:
            pts2, roles2, ms_ids2 = valid_mission_from_corners(pts2, list(roles2), ms_ids2, uav, world,
                                                                 start_clearance, what="amended path")
        except PlanningError as exc:
            failure = failure or exc
            continue
        # The start turn: the aircraft flies ``heading_rad`` into the start point (the virtual point
        # behind it only gives the heading; it is not flown, so it enters no clearance check).
        t = fillet_tangent_lengths_m(np.vstack([behind[None, :], pts2]), uav.min_turn_radius_m)
        if len(pts2) <= 1 or t[1] + t[2] <= float(np.linalg.norm((pts2[1] - pts2[0])[:2])) + 1e-6:
            return Route(pts2[1:].copy(), tuple(roles2[1:]), tuple(ms_ids2[1:]), dropped, unsafe), None, ()
        failure = failure or NoPathError("the amended path's first turn is tighter than R_min", milestone_index=None)
    return None, failure, [nodes[k] for k in _unflyable_corners(pts, world, scenario, start_clearance)]


def _unflyable_corners(pts: np.ndarray, world: World, scenario: Scenario, clearance_m: float) -> list[int]:
    """Indices of the inner corners of ``pts`` whose R_min fillet does not fit its legs, comes
    closer than ``clearance_m`` to an obstacle or leaves the fence (the corners
    :func:`valid_mission_from_corners` draws at R_min keep what that fillet keeps)."""
    radius = scenario.uav.min_turn_radius_m
    bad: set[int] = set()
    arcs = fillet_arcs_m(pts, radius)
    if arcs:
        idx, clear, inside = arcs_clearance_inside(arcs, world)
        bad |= {int(k) for k, c, ok in zip(idx, clear, inside) if c < clearance_m or not ok}
    t = fillet_tangent_lengths_m(pts, radius)
    lh = np.linalg.norm(np.diff(pts[:, :2], axis=0), axis=1)
    for k in np.flatnonzero(t[:-1] + t[1:] > lh + 1e-6):
        bad |= {int(k), int(k) + 1}
    return sorted(k for k in bad if 0 < k < len(pts) - 1)
