"""Autonomy.step invariants that the closed-loop tests would only show indirectly."""

import numpy as np
import pytest

from autonomy.core import FIRST_WAYPOINT_SEQ, Autonomy, SetMission, VehicleState
from autonomy.planner import plan_global
from autonomy.scenario import builtin_scenario_path, load_scenario


@pytest.fixture(scope="module")
def autonomy_parts():
    s = load_scenario(builtin_scenario_path("dtu-paper"))
    return s, plan_global(s)


def test_no_mission_change_while_taking_off(autonomy_parts):
    """During NAV_TAKEOFF a mission change would set a later item current and skip the take-off."""
    s, plan = autonomy_parts
    a = Autonomy(s, plan)
    for t in np.arange(0.0, 20.0, 0.1):
        on_ground = VehicleState(float(t), np.array([0.0, 0.0, min(5.0 * t, 150.0)]), np.array([0.0, 28.0, 5.0]), 28.0, 1)
        res = a.step(float(t), on_ground)
        assert res.commands == () and res.decisions == ()


def test_initial_mission_and_rejection_keep_the_last_good_mission(autonomy_parts):
    s, plan = autonomy_parts
    a = Autonomy(s, plan)
    first = a.initial_mission()
    assert isinstance(first, SetMission) and first.current_seq == FIRST_WAYPOINT_SEQ
    assert len(first.waypoints) == len(plan.mission_waypoints_m)
    before = a.mission
    vs = VehicleState(70.0, plan.mission_waypoints_m[1].copy(), np.array([30.0, 0.0, 0.0]), 30.0, FIRST_WAYPOINT_SEQ + 2)
    res = a.replan(70.0, vs, "operator replan")
    if res.commands:
        assert a.mission is not before
        a.mission_rejected()
    assert a.mission is before
