"""The shared invariant checker every planner test uses (wraps autonomy.validate.check_path).

A planner test calls ``assert_plan_valid(plan, scenario)`` (a GlobalPlan) or
``assert_path_valid(waypoints, scenario, world)``: fence, band, segment and
fillet clearance, turns at R_min, climb, milestone order.  The planner runs
the same checks on its own output; the tests check independently of any
planner flag that the result really holds, and add brute-force sampling of
clearance so that a bug in the exact segment distance cannot hide itself.
"""

from __future__ import annotations

import numpy as np

from autonomy.validate import check_path, fillet_arcs_m
from autonomy.world import World


def brute_force_min_clearance_m(waypoints_m: np.ndarray, world: World, step_m: float = 0.5) -> float:
    """Minimum obstacle clearance along the polyline by dense sampling (independent of world's golden search)."""
    w = np.asarray(waypoints_m, float)
    pts = []
    for a, b in zip(w[:-1], w[1:]):
        n = max(2, int(np.ceil(np.linalg.norm(b - a) / step_m)) + 1)
        t = np.linspace(0.0, 1.0, n)[:, None]
        pts.append(a + t * (b - a))
    return float(world.clearance_m(np.vstack(pts)).min())


def assert_path_valid(waypoints_m, scenario, world: World | None = None, *, milestones_m=None, clearance_m=None):
    world = world or World.known_from(scenario)
    clearance_m = scenario.planner.planning_clearance_m if clearance_m is None else clearance_m
    v = check_path(waypoints_m, world, scenario.uav, clearance_m, milestones_m=milestones_m)
    assert not v, "plan invariants broken: " + "; ".join(map(str, v[:5]))
    # Independent checks: dense sampling of segments and fillet arcs, and containment of every sample.
    assert brute_force_min_clearance_m(waypoints_m, world) >= clearance_m - 1e-6
    for _, arc, _ in fillet_arcs_m(np.asarray(waypoints_m, float), scenario.uav.min_turn_radius_m, max_step_rad=0.02):
        assert world.clearance_m(arc).min() >= clearance_m - 0.05
        assert world.inside(arc).all()


def assert_plan_valid(plan, scenario, world: World | None = None):
    assert plan.roles[0] == "entry"
    assert np.allclose(plan.waypoints_m[0], scenario.entry_enu_m)
    assert np.allclose(plan.waypoints_m[-1], scenario.entry_enu_m), "the tour must return to the entry"
    assert set(plan.roles) <= {"entry", "path", "milestone", "return"}
    assert len(plan.roles) == len(plan.waypoints_m)
    assert [plan.roles[i] for i in plan.milestone_waypoint_index] == ["milestone"] * len(plan.milestones_m)
    assert_path_valid(plan.waypoints_m, scenario, world, milestones_m=plan.milestones_m)
    assert abs(plan.length_m - float(np.linalg.norm(np.diff(plan.waypoints_m, axis=0), axis=1).sum())) < 1e-6
