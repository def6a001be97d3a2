"""The take-off climb-out check (autonomy.takeoff): flown like the simulator, measured against the known buildings."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from autonomy.scenario import Cylinder, builtin_scenario_path, load_scenario
from autonomy.takeoff import CLIMB_OUT_MARGIN_M, TakeoffBlockedError, check_climb_out, fly_climb_out
from autonomy.world import ObstacleSet, World


@pytest.fixture(scope="module")
def scenario():
    return load_scenario(builtin_scenario_path("dtu-paper"))


def _world(scenario, *cylinders):
    return World(scenario.fence, ObstacleSet.from_obstacles(cylinders))


def _cyl(x, y, r=20.0, h=400.0):
    return Cylinder(np.array([x, y], float), r, h, True, 0.0)


def test_the_climb_out_is_a_straight_climb_to_the_entry_altitude_in_still_air(scenario):
    heading = math.radians(30.0)
    c = fly_climb_out(scenario, _world(scenario), heading)
    assert c.completed and c.clearance_m == math.inf and c.obstacle_index is None
    p = c.track_m
    assert p[0].tolist() == [0.0, 0.0, 0.0]
    assert p[-1, 2] == pytest.approx(float(scenario.entry_enu_m[2]), abs=2.0)
    along = p[:, :2] @ np.array([math.cos(heading), math.sin(heading)])
    across = p[:, :2] @ np.array([-math.sin(heading), math.cos(heading)])
    assert np.all(np.diff(along) >= -1e-9) and np.max(np.abs(across)) < 0.5
    # No steeper than the airframe climbs: max_climb_rate at no more than cruise speed.
    uav = scenario.uav
    assert along[-1] > p[-1, 2] / math.tan(math.radians(uav.max_climb_angle_deg))
    assert np.all(np.diff(p[:, 2]) <= uav.max_climb_rate_mps * 0.1 + 1e-6)


def test_a_crosswind_drifts_the_climb_out_downwind(scenario):
    heading = 0.0  # east
    c = fly_climb_out(scenario, _world(scenario), heading, wind_enu_mps=(0.0, 5.0, 0.0))  # blowing north
    assert c.completed and c.track_m[-1, 1] > 50.0


def test_a_building_on_the_climb_out_blocks_the_take_off_and_is_named(scenario):
    heading = math.radians(60.0)
    on_line = _cyl(300.0 * math.cos(heading), 300.0 * math.sin(heading))
    aside = _cyl(300.0 * math.cos(heading + math.pi / 2), 300.0 * math.sin(heading + math.pi / 2))
    world = _world(scenario, aside, on_line)
    with pytest.raises(TakeoffBlockedError, match=r"heading 30 deg passes -\d+\.\d m from known building 1 \(3\d\d m out"):
        check_climb_out(scenario, world, heading)
    # The same buildings, the aircraft turned away from both: clear, and by how much.
    c = check_climb_out(scenario, world, heading + math.pi)
    assert c.clearance_m > 250.0 and c.obstacle_index in (0, 1)
    # A wind estimate that moves changes the measured pass, not what the refusal is (told once).
    refusals = []
    for wind in ((0.0, 0.0, 0.0), (1.5, -1.0, 0.0)):
        with pytest.raises(TakeoffBlockedError) as e:
            check_climb_out(scenario, world, heading, wind)
        refusals.append(e.value)
    assert str(refusals[0]) != str(refusals[1]) and refusals[0].key == refusals[1].key == ("building", 1, 30)


def test_a_low_building_is_cleared_when_the_climb_is_above_it_with_the_margin(scenario):
    heading = 0.0
    c0 = fly_climb_out(scenario, _world(scenario), heading)
    k = int(np.searchsorted(c0.track_m[:, 0], 500.0))
    alt_there = float(c0.track_m[k, 2])
    need = scenario.planner.safety_clearance_m + CLIMB_OUT_MARGIN_M
    # 5 m wide, under the climb by more than the clearance needed (the top of the roof counts): clear.
    low = _cyl(500.0, 0.0, r=5.0, h=alt_there - need - 25.0)
    check_climb_out(scenario, _world(scenario, low), heading)
    # As tall as the climb there: blocked.
    with pytest.raises(TakeoffBlockedError):
        check_climb_out(scenario, _world(scenario, dataclasses.replace(low, height_m=alt_there)), heading)


def test_the_built_in_scenarios_take_off_clear_on_the_simulators_runway():
    from sitl.truth import runway_heading_rad

    for name in ("dtu-paper", "wide-834x577"):
        sc = load_scenario(builtin_scenario_path(name))
        c = check_climb_out(sc, World.known_from(sc), runway_heading_rad(sc), sc.wind.velocity_enu_mps)
        assert c.clearance_m > 100.0


def test_simulate_refuses_a_take_off_into_a_known_building(scenario):
    from sitl.simulate import run_simulation
    from sitl.truth import runway_heading_rad

    h = runway_heading_rad(scenario)
    wall = _cyl(250.0 * math.cos(h), 250.0 * math.sin(h), r=30.0)
    blocked = dataclasses.replace(scenario, obstacles=tuple(scenario.obstacles) + (wall,))
    with pytest.raises(TakeoffBlockedError, match="climb-out"):
        run_simulation(blocked)


def _in_sector(b, sectors):
    return any((a <= b <= z) if a <= z else (b >= a or b <= z) for a, z in sectors)


def test_the_clear_take_off_sectors_hold_the_runway_and_not_the_blocked_bearings():
    from autonomy.takeoff import clear_takeoff_sectors_deg, format_sectors
    from sitl.truth import runway_heading_rad

    sc = load_scenario(builtin_scenario_path("dtu-paper"))
    w = World.known_from(sc)
    sectors = clear_takeoff_sectors_deg(sc, w, sc.wind.velocity_enu_mps)
    runway = math.degrees(math.pi / 2 - runway_heading_rad(sc)) % 360.0
    assert _in_sector(round(runway, -1), sectors)
    for b in range(0, 360, 10):  # every bearing reported clear is, every other is blocked
        try:
            check_climb_out(sc, w, math.pi / 2 - math.radians(b), sc.wind.velocity_enu_mps)
            clear = True
        except TakeoffBlockedError:
            clear = False
        assert clear == _in_sector(b, sectors), b
    assert format_sectors(sectors).endswith(" deg")
    assert clear_takeoff_sectors_deg(sc, _world(sc)) == [(0.0, 350.0)]  # no building
    assert clear_takeoff_sectors_deg(sc, _world(sc, _cyl(0.0, 0.0, r=100.0))) == []  # standing in one
    assert format_sectors([]) == "none" and format_sectors([(350.0, 20.0), (90.0, 90.0)]) == "350-20, 90 deg"


# -- the take-off watch: NAV_TAKEOFF broken off for an obstacle in the climb (Autonomy._takeoff_watch) --


def _climbing(alt_m, heading_rad=0.0):
    from autonomy.core import VehicleState

    v = np.array([28.0 * math.cos(heading_rad), 28.0 * math.sin(heading_rad), 8.0])
    return VehicleState(t_s=20.0, pos_enu_m=np.array([0.0, 0.0, alt_m]), vel_enu_mps=v, airspeed_mps=29.0, mission_seq=1)


def _intruder_ahead(dist_m, heading_rad=0.0, alt_m=60.0):
    import types

    p = np.array([dist_m * math.cos(heading_rad), dist_m * math.sin(heading_rad), alt_m])
    return types.SimpleNamespace(id="s1", kind="sphere", pos_enu_m=p, vel_enu_mps=-15.0 * p / np.linalg.norm(p) * [1, 1, 0],
                                 pos_cov=np.eye(3), radius_m=20.0, height_m=None, confirmed=True, static=False)


def test_an_aircraft_in_the_climb_breaks_the_take_off_off_above_the_minimum_height(scenario):
    from autonomy.core import FIRST_WAYPOINT_SEQ, Autonomy, SetMission
    from sitl.simulate import plan_for

    from sitl.truth import runway_heading_rad

    h = runway_heading_rad(scenario)  # climbing out on the runway, clear of the known buildings
    plan = plan_for(scenario)
    a = Autonomy(scenario, plan)
    low = a.step(20.0, _climbing(20.0, h), [_intruder_ahead(200.0, h, alt_m=55.0)])  # met at ~57 m
    assert low.commands == ()  # 20 m above home: no manoeuvre that close to the ground ...
    # ... but the operator is told at once, once per obstacle.
    assert [d.action for d in low.decisions] == ["continue"] and low.decisions[0].kind is None
    assert "from the take-off climb" in low.decisions[0].reason and "below 30 m the climb goes on" in low.decisions[0].reason
    from daemon.service import decision_event_kind

    assert decision_event_kind(low.decisions[0]) == "warning"  # published as a warning event, the operator's cue
    again = a.step(20.05, _climbing(21.0, h), [_intruder_ahead(190.0, h, alt_m=55.0)])
    assert again.commands == () and again.decisions == ()
    # The height is the airframe's (uav.takeoff_breakoff_min_alt_m): at 15 m the same climb at 20 m
    # is broken off.
    low_floor = dataclasses.replace(scenario, uav=dataclasses.replace(scenario.uav, takeoff_breakoff_min_alt_m=15.0))
    lower = Autonomy(low_floor, plan).step(20.0, _climbing(20.0, h), [_intruder_ahead(200.0, h, alt_m=55.0)])
    assert len(lower.commands) == 1 and lower.commands[0].current_seq == FIRST_WAYPOINT_SEQ
    assert "take-off broken off at 20 m" in lower.decisions[-1].reason
    res = a.step(20.1, _climbing(60.0, h), [_intruder_ahead(200.0, h, alt_m=90.0)])  # where the climb meets it
    assert len(res.commands) == 1 and isinstance(res.commands[0], SetMission)
    assert res.commands[0].current_seq == FIRST_WAYPOINT_SEQ
    assert "take-off broken off at 60 m" in res.decisions[-1].reason
    assert decision_event_kind(res.decisions[-1]) == "replan"
    # Nothing in the way (the intruder behind, flying away): the take-off goes on.
    b = Autonomy(scenario, plan)
    away = _intruder_ahead(200.0, heading_rad=h + math.pi)
    away.vel_enu_mps = -away.vel_enu_mps
    assert b.step(20.0, _climbing(60.0, h), [away]).commands == ()
    assert b.step(20.1, _climbing(60.0, h), []).commands == ()
    # A building found straight ahead beyond the top of the climb (where the aircraft turns to the
    # mission, which the steps then predict): no break-off; within the climb: broken off.
    import types

    def found(dist_m):
        p = np.array([dist_m * math.cos(h), dist_m * math.sin(h), 0.0])
        return types.SimpleNamespace(id=f"b{dist_m:.0f}", kind="cylinder", pos_enu_m=p, vel_enu_mps=np.zeros(3),
                                     pos_cov=np.eye(3), radius_m=20.0, height_m=400.0, confirmed=True, static=True)

    c = Autonomy(scenario, plan)
    assert c.step(20.0, _climbing(172.0, h), [found(400.0)]).commands == ()
    d = Autonomy(scenario, plan)
    assert len(d.step(20.0, _climbing(100.0, h), [found(200.0)]).commands) == 1  # top reached 280 m out


def test_simulate_an_aircraft_met_in_the_climb_is_escaped(scenario):
    """dtu-paper's head-on aircraft moved into the climb (16 s, 150 m): it collided (-4.2 m) while
    the take-off ran on; broken off at 104 m, it passes 12.4 m off."""
    from autonomy.scenario import Encounter, Sphere
    from sitl.simulate import SimConfig, run_simulation

    sph = next(o for o in scenario.obstacles if isinstance(o, Sphere))
    moved = dataclasses.replace(sph, encounter=Encounter(at_s=16.0, range_m=150.0, bearing_deg=0.0))
    sc = dataclasses.replace(scenario, obstacles=tuple(moved if o is sph else o for o in scenario.obstacles))
    rep = run_simulation(sc, config=SimConfig(seed=0)).report
    assert rep["collisions"] == 0 and rep["min_separation_m"] >= scenario.planner.safety_clearance_m
    assert any("take-off broken off" in d["reason"] for d in rep["decisions"])
