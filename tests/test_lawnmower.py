"""The lawnmower baseline: a valid GlobalPlan whose lanes are straight, parallel, swath-spaced."""

from __future__ import annotations

import math

import numpy as np
import pytest

from autonomy.lawnmower import candidate_directions_rad, footprint_swath_m, lane_pattern, plan_lawnmower
from autonomy.scenario import builtin_scenario_path, load_scenario
from autonomy.validate import check_path
from autonomy.world import World


@pytest.fixture(scope="module")
def dtu():
    s = load_scenario(builtin_scenario_path("dtu-paper"))
    return s, plan_lawnmower(s)


def test_plan_and_mission_are_valid(dtu):
    s, plan = dtu
    world = World.known_from(s)
    c = s.planner.planning_clearance_m
    assert not check_path(plan.waypoints_m, world, s.uav, c, milestones_m=plan.milestones_m)
    # The run-in point before the entry may lie outside the fence; from the entry on, all is checked.
    survey = plan.mission_waypoints_m[[r != "approach" for r in plan.mission_roles]]
    assert not check_path(survey, world, s.uav, c)
    approach = plan.mission_waypoints_m[[r == "approach" for r in plan.mission_roles]]
    assert len(approach) <= 1 and (not len(approach) or float(world.clearance_m(approach[0])) >= c)
    assert np.allclose(plan.waypoints_m[0], s.entry_enu_m) and np.allclose(plan.waypoints_m[-1], s.entry_enu_m)
    assert plan.roles[0] == "entry" and plan.roles[-1] == "return"


def test_lanes_are_parallel_at_survey_altitude_and_swath_spaced(dtu):
    s, plan = dtu
    kept = [m for m in range(len(plan.all_milestones_m)) if m not in plan.dropped_milestones]
    ends = plan.all_milestones_m[kept].reshape(-1, 2, 3)
    assert len(ends) >= 2
    assert np.allclose(ends[:, :, 2], s.camera.survey_alt_m)
    d = ends[:, 1, :2] - ends[:, 0, :2]
    u = d / np.linalg.norm(d, axis=1)[:, None]
    # Every lane piece along +-u0 (boustrophedon: alternate pieces may be reversed).
    assert np.all(np.abs(u @ u[0]) > math.cos(math.radians(0.5)))
    v = np.array([-u[0, 1], u[0, 0]])
    offsets = np.unique(np.round(ends[:, 0, :2] @ v, 3))
    if len(offsets) > 1:
        assert np.diff(np.sort(offsets)).max() <= footprint_swath_m(s) + 1e-6


def test_milestones_are_lane_ends_in_flight_order(dtu):
    _, plan = dtu
    idx = plan.milestone_waypoint_index
    assert list(idx) == sorted(idx)
    assert plan.tour_milestones == tuple(sorted(plan.tour_milestones))
    # Consecutive milestones of one piece are joined by a single straight waypoint segment.
    for a, b in zip(idx[0::2], idx[1::2]):
        assert b == a + 1


def test_lane_pattern_clips_a_concave_fence_and_skips_buildings():
    """A U-shaped fence: the lanes across the notch come in two pieces, none inside the notch or near a building."""
    from sitl.scenario_gen import random_scenario_dict
    from autonomy.scenario import scenario_from_dict

    d = random_scenario_dict(7, n_buildings=(1, 1), n_aircraft=(1, 1))
    s0 = scenario_from_dict(d)
    # Replace the fence with a U in ENU around the entry, written back as lat/lon.
    u_xy = np.array([[-100, -50], [800, -50], [800, 550], [500, 550], [500, 150], [200, 150], [200, 550], [-100, 550]], float)
    d["geofence"]["polygon"] = [list(s0.frame.enu_to_point((x, y, 0.0))[:2]) for x, y in u_xy]
    la, lo, _ = s0.frame.enu_to_point((350.0, 50.0, 0.0))
    d["obstacle"] = [{"kind": "cylinder", "lat": la, "lon": lo, "radius_m": 25.0, "height_m": 400.0}]
    s = scenario_from_dict(d)
    world = World.known_from(s)
    pat = lane_pattern(world, s, 0.0)  # along x: the lanes at y > 150 cross the notch
    lanes = {}
    for k, lane in enumerate(pat.lane_of_piece):
        lanes.setdefault(lane, []).append(pat.pieces_xy_m[k])
    assert len(lanes) == 3  # 600 m across / 208 m swath
    assert all(len(v) == 2 for v in lanes.values())  # two arms of the U; the building splits the bottom lane
    r = s.uav.min_turn_radius_m
    for a, b in pat.pieces_xy_m:
        line = np.column_stack([np.linspace(a, b, 200), np.full(200, s.camera.survey_alt_m)])
        assert np.all(s.fence.contains_xy(line[:, :2]))
        assert world.clearance_m(line).min() >= s.planner.planning_clearance_m + r - 1.0
    assert candidate_directions_rad(s.fence.polygon_enu_m)[0] == pytest.approx(0.0, abs=1e-6)
