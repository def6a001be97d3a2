"""The global planner end to end: both shipped scenarios, random scenarios, failures, and the CLI."""

import json
import subprocess
import sys

import numpy as np
import pytest

from autonomy import mission
from autonomy.errors import NoSafeSamplesError, PlanningError, StartInvalidError
from autonomy.planner import plan_global
from autonomy.scenario import builtin_scenario_path, load_scenario, scenario_from_dict
from autonomy.validate import check_path
from autonomy.world import World
from daemon.cli import main
from sitl.scenario_gen import random_scenario
from tests.invariants import assert_path_valid, assert_plan_valid
from tests.tomlw import scenario_dict


@pytest.fixture(scope="module")
def dtu():
    s = load_scenario(builtin_scenario_path("dtu-paper"))
    return s, plan_global(s)


@pytest.fixture(scope="module")
def wide():
    s = load_scenario(builtin_scenario_path("wide-834x577"))
    return s, plan_global(s)


def test_dtu_paper_plan_is_valid_with_ten_milestones(dtu):
    s, plan = dtu
    assert_plan_valid(plan, s)
    assert len(plan.milestones_m) == 10 and plan.dropped_milestones == ()
    assert plan.tour.improved_length_m <= plan.tour.greedy_length_m + 1e-9


def test_wide_plan_is_valid_with_auto_milestones_from_eq14_up_to_the_coverage_target(wide):
    """"auto": Eq. 14's 14 milestones first, then more (by 2, up to 21) until the predicted
    coverage of the tour reaches planner.coverage_target (0.90), else the best of them."""
    from dataclasses import replace

    from autonomy.planner import predicted_coverage

    s, plan = wide
    assert s.planner.milestones is None
    k = len(plan.all_milestones_m)
    assert k in (14, 16, 18, 20)
    assert_plan_valid(plan, s)
    note = [w for w in plan.warnings if w.startswith('milestones = "auto"')]
    assert note and f": {k} (Eq. 14 gives 14)" in note[0]
    cov = predicted_coverage(s, plan.mission_waypoints_m)[0]
    # Every count tried before the chosen one fell short of the target (or had no valid tour),
    # and the chosen one reaches it or covers most.
    tried = {int(t.split(":")[0]): t.split(": ")[1] for t in note[0].split("; predicted coverage ")[1]
             .split(" for the target")[0].split(", ")}
    assert min(tried) == 14 and k in tried
    covs = {kk: float(v.rstrip("%")) / 100 for kk, v in tried.items() if v.endswith("%")}
    assert covs[k] == pytest.approx(cov, abs=6e-4)
    assert all(covs.get(kk, 0.0) < s.planner.coverage_target for kk in tried if kk < k)
    assert cov >= s.planner.coverage_target or covs[k] == max(covs.values())


def test_plan_is_deterministic_for_a_seed(dtu):
    s, plan = dtu
    again = plan_global(s)
    assert np.array_equal(again.waypoints_m, plan.waypoints_m)


def test_milestones_fly_at_survey_altitude(dtu):
    s, plan = dtu
    assert np.allclose(plan.milestones_m[:, 2], s.camera.survey_alt_m)


def test_seeded_success_rate_over_random_scenarios():
    """>= 20 random scenarios (3-6 buildings, 1-3 aircraft, anywhere on Earth): the planner either
    returns a valid plan or a typed PlanningError (one line), and in at least 85% of them a valid
    plan that keeps >= 70% of its milestones.  Measured: 17/20; the misses are small fences
    (400-500 m across) where the turns at R_min plus the clearances leave no room to reach all
    milestones (they are dropped with a warning, never flown into)."""
    ok, failures = 0, []
    for seed in range(20):
        s = random_scenario(seed)
        try:
            plan = plan_global(s)
        except PlanningError as exc:
            assert "\n" not in str(exc)
            failures.append((seed, str(exc)))
            continue
        assert_plan_valid(plan, s)
        if len(plan.milestones_m) >= 0.7 * len(plan.all_milestones_m):
            ok += 1
        else:
            failures.append((seed, f"kept {len(plan.milestones_m)}/{len(plan.all_milestones_m)} milestones"))
    assert ok >= 17, f"{ok}/20 planned; failures: {failures}"


def test_threshold_too_low_is_a_typed_error():
    d = scenario_dict()
    d["planner"]["collision_risk_threshold"] = 0.002
    with pytest.raises(NoSafeSamplesError) as ei:
        plan_global(scenario_from_dict(d))
    assert "threshold" in str(ei.value)


def test_entry_inside_a_building_is_a_typed_error():
    d = scenario_dict()
    d["obstacle"].append({"kind": "cylinder", "lat": d["entry"]["lat"], "lon": d["entry"]["lon"], "radius_m": 20.0,
                          "height_m": 400.0})
    with pytest.raises(StartInvalidError):
        plan_global(scenario_from_dict(d))


def test_too_many_milestones_is_a_typed_error():
    d = scenario_dict()
    d["planner"]["milestones"] = 400
    with pytest.raises(NoSafeSamplesError) as ei:
        plan_global(scenario_from_dict(d))
    assert "milestones" in str(ei.value)


def test_checker_catches_broken_paths(dtu):
    """The invariant checker is not vacuous: it flags each class of broken path."""
    s, plan = dtu
    world = World.known_from(s)
    w = plan.waypoints_m.copy()
    c = s.known_cylinders[0]
    through = np.array([[c.center_enu_m[0] - 150, c.center_enu_m[1], 180.0], [c.center_enu_m[0] + 150, c.center_enu_m[1], 180.0]])
    assert any(v.kind == "clearance" for v in check_path(through, world, s.uav, 3.0))
    outside = w.copy()
    outside[3] = [2000.0, 0.0, 180.0]
    assert any(v.kind == "fence" for v in check_path(outside, world, s.uav, 3.0))
    steep = np.array([[0.0, 0.0, 100.0], [50.0, 0.0, 250.0]])
    assert any(v.kind == "climb" for v in check_path(steep, world, s.uav, 3.0))
    hairpin = np.array([[0.0, 0.0, 180.0], [60.0, 0.0, 180.0], [0.0, 10.0, 180.0]])
    assert any(v.kind == "turn" for v in check_path(hairpin, world, s.uav, 3.0))
    assert any(v.kind == "order" for v in check_path(w, world, s.uav, 3.0, milestones_m=plan.milestones_m[::-1]))


# -- exports ------------------------------------------------------------------


def test_json_contract_and_exports(tmp_path):
    from autonomy.mdp import configure

    # The exports are the tour that flies: the MDP arbiter's planning scenario (its threshold).
    s, _, _ = configure(load_scenario(builtin_scenario_path("dtu-paper")), tune_planner=True)
    plan = plan_global(s)
    assert main(["plan", str(builtin_scenario_path("dtu-paper")), "--out-dir", str(tmp_path)]) == 0
    data = json.loads((tmp_path / "dtu-paper.json").read_text())
    assert set(data) >= {"waypoints", "milestones", "length_m", "plan_time_s"}
    assert all(set(w) == {"lat", "lon", "alt_m", "role"} for w in data["waypoints"])
    assert {w["role"] for w in data["waypoints"]} <= {"entry", "path", "milestone", "return"}
    assert data["waypoints"][0]["role"] == "entry" and data["waypoints"][-1]["role"] == "return"
    assert len(data["milestones"]) == 10
    assert [w["role"] for w in data["waypoints"]].count("milestone") == 10
    # Round trip: the JSON waypoints back into ENU reproduce the plan.
    e, n, u = s.frame.to_enu([w["lat"] for w in data["waypoints"]], [w["lon"] for w in data["waypoints"]],
                             [w["alt_m"] for w in data["waypoints"]])
    # The exports carry the mission as flown: the plan's corners with sharp turns as turn polygons
    # (the JSON from the entry on; the autopilot's .plan also has the run-in point before it).
    survey = plan.mission_waypoints_m[[r != "approach" for r in plan.mission_roles]]
    assert np.allclose(np.column_stack([e, n, u]), survey, atol=1e-3)
    assert plan.mission_roles[0] == "approach" and plan.mission_roles[1] == "entry"
    qgc = json.loads((tmp_path / "dtu-paper.plan").read_text())
    assert len(qgc["mission"]["items"]) == len(plan.mission_waypoints_m) + 2  # take-off, ..., RTL (home apart)
    assert_path_valid(np.column_stack([e, n, u]), s)

    items = mission.parse_waypoints_file((tmp_path / "dtu-paper.waypoints").read_text())
    assert items[0].seq == 0 and items[0].frame == 0 and items[0].z_m == pytest.approx(s.home_alt_amsl_m)
    assert items[1].command == mission.MAV_CMD_NAV_TAKEOFF
    assert items[-1].command == mission.MAV_CMD_NAV_RETURN_TO_LAUNCH
    assert [i.seq for i in items] == list(range(len(items)))
    assert all(i.frame == 3 for i in items[1:])

    qgc = json.loads((tmp_path / "dtu-paper.plan").read_text())
    assert qgc["fileType"] == "Plan" and qgc["mission"]["firmwareType"] == 3 and qgc["mission"]["vehicleType"] == 1
    assert len(qgc["mission"]["items"]) == len(items) - 1
    assert qgc["mission"]["plannedHomePosition"][2] == pytest.approx(s.home_alt_amsl_m)
    assert qgc["geoFence"]["polygons"][0]["inclusion"] is True

    gj = json.loads((tmp_path / "dtu-paper.geojson").read_text())
    kinds = [f["properties"]["kind"] for f in gj["features"]]
    assert kinds.count("geofence") == 1 and kinds.count("tour") == 1 and kinds.count("milestone") == 10
    assert kinds.count("cylinder") == 5
    ring = gj["features"][0]["geometry"]["coordinates"][0]
    assert ring[0] == ring[-1]
    assert (tmp_path / "dtu-paper-plan.png").stat().st_size > 10_000


def test_plan_exports_the_tour_the_simulator_flies(tmp_path):
    """`plan` planned at the scenario file's threshold while the simulator and the daemon fly the
    MDP arbiter's (its policy's 0.60 unless the threshold is set): on dtu-paper a 1962 m tour was
    exported (14 waypoints), a 2031 m one flown (19).  Now both are the same tour, with either arbiter."""
    from sitl.simulate import run_simulation

    for k, overrides in enumerate(({}, {"arbiter": "rules"}, {"planner.collision_risk_threshold": 0.45})):
        out = tmp_path / str(k)
        sets = [a for key, v in overrides.items() for a in ("--set", f"{key}={v}")]
        assert main(["plan", "dtu-paper", "--out-dir", str(out)] + sets) == 0
        exported = json.loads((out / "dtu-paper.json").read_text())
        s = load_scenario(builtin_scenario_path("dtu-paper"), overrides=overrides)
        flown = run_simulation(s).plan
        e, n, u = s.frame.to_enu([w["lat"] for w in exported["waypoints"]], [w["lon"] for w in exported["waypoints"]],
                                 [w["alt_m"] for w in exported["waypoints"]])
        survey = flown.mission_waypoints_m[[r != "approach" for r in flown.mission_roles]]
        assert survey.shape == (len(e), 3) and np.allclose(np.column_stack([e, n, u]), survey, atol=1e-3), sets


def test_cli_bad_scenario_is_one_line_exit_2(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("schema = 1\nname = 'x'\n")
    r = subprocess.run([sys.executable, "-m", "daemon.cli", "plan", str(bad)], capture_output=True, text=True)
    assert r.returncode == 2
    assert r.stderr.strip().count("\n") == 0 and "bad.toml" in r.stderr and "Traceback" not in r.stderr


def test_cli_no_safe_plan_is_one_line_exit_3():
    r = subprocess.run([sys.executable, "-m", "daemon.cli", "plan", "dtu-paper", "--set", "planner.collision_risk_threshold=0.002"],
                       capture_output=True, text=True)
    assert r.returncode == 3
    lines = [ln for ln in r.stderr.splitlines() if not ln.startswith("warning:")]
    assert len(lines) == 1 and "threshold" in lines[0] and "Traceback" not in r.stderr


def test_cli_formats_to_stdout():
    for fmt in ("json", "plan", "waypoints", "geojson"):
        r = subprocess.run([sys.executable, "-m", "daemon.cli", "plan", "dtu-paper", "--format", fmt], capture_output=True, text=True)
        assert r.returncode == 0, r.stderr
        assert "take-off headings clear of the known buildings" in r.stderr and "130-340 deg" in r.stderr
        if fmt == "waypoints":
            assert r.stdout.startswith("QGC WPL 110")
        else:
            json.loads(r.stdout)


def _corner_world():
    """A 90 deg corner at (200, 0) and a building inside it, 28 m from the corner on its bisector:
    the 53.7 m turn polygon passes 22.2 m from the corner (5.8 m from the wall), the 42.8 m one
    17.7 m (10.3 m from the wall); both legs pass 13.9 m from the wall."""
    from autonomy.scenario import Cylinder, Fence, UavLimits
    from autonomy.world import ObstacleSet

    uav = UavLimits(cruise_speed_mps=30.0, min_turn_radius_m=42.8, max_climb_rate_mps=8.0, max_climb_angle_deg=30.0,
                    max_roll_deg=65.0, max_pitch_deg=25.0, min_pitch_deg=-20.0, l1_damping=0.75, l1_period_s=15.0,
                    declared_turn_radius_m=42.8)
    c = (28.0 + 20.0) / np.sqrt(2.0)
    cyl = Cylinder(np.array([200.0 - c, c]), 20.0, 400.0)
    fence = Fence(np.array([[-100.0, -100.0], [400.0, -100.0], [400.0, 400.0], [-100.0, 400.0]]), (), 50.0, 300.0)
    pts = np.array([[0.0, 0.0, 150.0], [200.0, 0.0, 150.0], [200.0, 200.0, 150.0]])
    return pts, World(fence, ObstacleSet.from_obstacles([cyl])), uav


def test_mission_corner_that_a_wide_turn_cuts_into_a_building_is_drawn_at_r_min():
    from autonomy.errors import PlanValidationError
    from autonomy.planner import mission_from_corners, valid_mission_from_corners
    from autonomy.world import ObstacleSet

    pts, world, uav = _corner_world()
    roles = ["entry", "path", "return"]
    assert uav.corner_radius_m == pytest.approx(53.7, abs=0.05)
    assert not check_path(pts, world, uav, 8.0)  # the corner path is valid at R_min
    wide, _, _ = mission_from_corners(pts, roles, [None] * 3, uav.corner_radius_m, min_radius_m=42.8)
    assert any(v.kind == "clearance" for v in check_path(wide, world, uav, 8.0))
    kept, k_roles, _ = valid_mission_from_corners(pts, roles, [None] * 3, uav, world, 8.0, what="test")
    assert not check_path(kept, world, uav, 8.0)
    assert len(kept) == len(wide) and k_roles.count("path") == 1 and k_roles.count("turn") == len(kept) - 3
    assert not np.allclose(kept, wide)
    # Where the wide turn keeps the clearance it is kept: the same mission as without the check.
    empty = World(world.fence, ObstacleSet.from_obstacles([]))
    far, _, _ = valid_mission_from_corners(pts, roles, [None] * 3, uav, empty, 8.0, what="test")
    np.testing.assert_array_equal(far, wide)
    # What R_min cannot fix is still refused: a clearance the corner path itself does not keep.
    with pytest.raises(PlanValidationError, match="^test is not flyable: "):
        valid_mission_from_corners(pts, roles, [None] * 3, uav, world, 15.0, what="test")


def test_random_scenario_whose_wide_corner_cut_a_building_plans():
    """Monte Carlo seed 1042 raised PlanValidationError (a mission corner 3.3 m from a building for
    8 m of planning clearance) before such corners fell back to R_min."""
    s = random_scenario(1042)
    assert_plan_valid(plan_global(s), s)


def test_an_amendment_whose_shortcut_turns_too_tight_at_the_aircraft_flies_the_searched_path(dtu, monkeypatch):
    """The leg search starts from the aircraft's heading; the shortcut after it does not know that
    heading and may leave a first turn tighter than R_min.  Then the path as searched is flown
    instead of failing the amendment ("the amended path's first turn is tighter than R_min", the
    reason of a failed amendment in the latency bench's in-process replica).  Here the shortcut is
    made to put a point 30 m behind the aircraft (a reversal no aircraft can fly)."""
    import math

    import autonomy.planner as planner
    from autonomy.validate import fillet_tangent_lengths_m
    from autonomy.world import ObstacleSet

    s, plan = dtu
    world = World.known_from(s)
    start = np.asarray(plan.mission_waypoints_m[3], float)
    heading = math.atan2(*(plan.mission_waypoints_m[4] - start)[1::-1])
    ms = [m for m in range(len(plan.all_milestones_m))]
    ok = planner.replan_route(plan, s, world, ObstacleSet.from_obstacles([]), start, heading, ms)
    real = planner._shortcut

    def reversing(pts, roles, w, sc):
        p2, r2, extra = real(pts, roles, w, sc)
        back = p2[0] - 30.0 * np.array([math.cos(heading), math.sin(heading), 0.0])
        return np.vstack([p2[:1], back[None, :], p2[1:]]), [r2[0], "path", *r2[1:]], extra

    monkeypatch.setattr(planner, "_shortcut", reversing)
    route = planner.replan_route(plan, s, world, ObstacleSet.from_obstacles([]), start, heading, ms)
    visits = lambda r: [m for m in r.milestone_ids if m is not None]  # noqa: E731
    assert visits(route) == visits(ok) and route.dropped == ok.dropped  # the same milestones, in order
    behind = start - 2.0 * s.uav.min_turn_radius_m * np.array([math.cos(heading), math.sin(heading), 0.0])
    pts = np.vstack([behind[None, :], start[None, :], route.waypoints_m])
    t = fillet_tangent_lengths_m(pts, s.uav.min_turn_radius_m)
    assert t[1] + t[2] <= float(np.linalg.norm((pts[2] - pts[1])[:2])) + 1e-6  # the first turn fits R_min
    assert check_path(np.vstack([start[None, :], route.waypoints_m]), world, s.uav, s.planner.safety_clearance_m) == ()


class _TableSearch:
    """A stand-in for the planner's leg search: a leg start -> goal exists iff it is in ``legs``."""

    turn_radius_m = 40.0

    def __init__(self, legs, bridges=()):
        self.legs, self.bridges = set(legs), set(bridges)

    def leg(self, start, goal, visits, arrived_by):
        return (np.array([start, goal], np.int64),) if (start, goal) in self.legs else ()

    def bridge(self, prev, goal, *, run_in_m):
        return np.array([prev[-1], goal], np.int64) if (int(prev[-1]), goal) in self.bridges else None


@pytest.mark.parametrize("legs, bridges, dropped", [
    # Milestone 1 is a dead end (nothing flies on from it): it is dropped, not every milestone after it.
    ({(0, 1), (0, 2), (2, 3), (3, 0)}, (), [0]),
    # Milestone 2 cannot be reached from 1, but 3 can: 2 is dropped, as before.
    ({(0, 1), (1, 3), (3, 0), (0, 2)}, (), [1]),
    # ... also when 3 is reached from 1 only on a Dubins bridge: 1 is no dead end.
    ({(0, 1), (0, 2), (3, 0)}, {(1, 3)}, [1]),
    # Everything flies: nothing dropped.
    ({(0, 1), (1, 2), (2, 3), (3, 0)}, (), []),
])
def test_a_dead_end_milestone_is_dropped_instead_of_every_milestone_after_it(legs, bridges, dropped):
    """Monte Carlo seed 1043: the first milestone, 9 m past the entry and reached heading for a
    fence edge, left no flyable leg on in the world inset to keep the predicted flight inside the
    fence; every later milestone was dropped for it, the tour failed, and the plan kept the tour
    that swings 19.7 m out of the fence."""
    from autonomy.planner import _chain_legs

    legs_out, dropped_out = _chain_legs(_TableSearch(legs, bridges), np.array([0]), [1, 2, 3], 0, np.zeros(4, np.int64))
    assert dropped_out == dropped
    flown = [int(leg[-1]) for leg in legs_out]
    assert flown[-1] == 0 and [g for g in (1, 2, 3) if g not in flown] == [[1, 2, 3][i] for i in dropped]


@pytest.mark.slow
def test_monte_carlo_1043_plans_a_tour_predicted_inside_the_fence():
    from autonomy.mdp import configure
    from autonomy.planner import _predicted_shortfall_m

    sc, _, _ = configure(random_scenario(1043), tune_planner=True)
    plan = plan_global(sc)
    assert not any("beyond the fence" in w for w in plan.warnings), plan.warnings
    m = plan.mission_waypoints_m[1:] if plan.mission_roles[0] == "approach" else plan.mission_waypoints_m
    _, breach = _predicted_shortfall_m(sc, World.known_from(sc), m)  # flown from the entry, as the fly-check does
    assert not np.any(breach > 0)


def test_a_chain_of_unreachable_milestones_costs_a_bounded_number_of_leg_searches():
    """The dead-end rule asks from the milestone below first (one search) and reuses every
    attempt made from the same arrivals: milestones no leg reaches cost a few searches each, not
    one per later milestone each (a daemon amendment once took 951 ms on such a chain)."""
    from autonomy.planner import _chain_legs

    class Counting(_TableSearch):
        calls = 0

        def leg(self, start, goal, visits, arrived_by):
            Counting.calls += 1
            return super().leg(start, goal, visits, arrived_by)

    goals = list(range(1, 13))  # 12 milestones; only 1 and 2 are reachable, and the way back from 2
    search = Counting({(0, 1), (1, 2), (2, 0)})
    legs, dropped = _chain_legs(search, np.array([0]), goals, 0, np.zeros(13, np.int64))
    assert dropped == list(range(2, 12)) and [int(leg[-1]) for leg in legs] == [1, 2, 0]
    assert Counting.calls <= 4 * len(goals), Counting.calls


def test_milestones_cut_off_by_the_fly_checks_correction_are_chosen_again_where_the_tour_flies(monkeypatch):
    """Monte Carlo seed 1027 at threshold 0.60 (the MDP's): the fly check's fence insets (34-57 m,
    the L1 swings of the first tour) leave one corridor open and the tour keeps 2 of its 10
    milestones (predicted coverage about 50%, 45% flown).  Chosen again inside that planning
    world, the milestones give a valid tour whose predicted flight is clean and covers more."""
    import autonomy.planner as planner
    from autonomy.planner import predicted_coverage

    from autonomy.scenario import with_planner

    s = with_planner(random_scenario(1027), collision_risk_threshold=0.6)
    plan = plan_global(s)
    assert_plan_valid(plan, s)
    kept = len(plan.tour_milestones)
    assert kept >= 5 and kept + len(plan.dropped_milestones) == len(plan.all_milestones_m)
    assert not any("in-flight checks must correct" in w for w in plan.warnings), plan.warnings
    after = predicted_coverage(s, plan.mission_waypoints_m)[0]

    monkeypatch.setattr(planner, "_milestones_where_the_tour_flies", lambda *a: None)
    first = plan_global(s)
    assert len(first.tour_milestones) <= 3
    before = predicted_coverage(s, first.mission_waypoints_m)[0]
    assert after > before + 0.2, (before, after)  # measured 0.50 -> 0.90


def test_an_amendments_retries_search_one_base_as_fresh_roadmaps_would(dtu):
    """The amended roadmap is a subset of one base per aircraft position (autonomy.planner.
    amendment_roadmap): the same CSR as the plan's roadmap filtered for the new obstacles and the
    inset fence with the start joined by connect_points, and routes of retries that share the base
    (grown buildings, an inset fence, as Autonomy._global retries) equal to those planned alone."""
    import math

    import autonomy.planner as planner
    from autonomy.prm import connect_points, roadmap_from_edges
    from autonomy.scenario import Cylinder
    from autonomy.world import ObstacleSet

    s, plan = dtu
    p = s.planner
    known = World.known_from(s)
    rng = np.random.default_rng(7)
    wps = plan.mission_waypoints_m
    outcomes, near = set(), []
    for case in range(8):
        k = int(rng.integers(1, len(wps) - 2))
        f = float(rng.uniform(0.2, 0.8))
        start = wps[k] + f * (wps[k + 1] - wps[k])
        heading = math.atan2(*(wps[k + 1] - wps[k])[1::-1])
        ahead = start + float(rng.uniform(120, 300)) * np.array([math.cos(heading), math.sin(heading), 0.0])
        radius = float(rng.uniform(15, 35))
        if case % 2:  # ahead of the aircraft
            centre = ahead[:2] + rng.normal(0.0, 20.0, 2)
        else:  # beside it, 6 m from its wall: the start's edges keep less than the planning clearance
            centre = start[:2] + (radius + 6.0) * np.array([-math.sin(heading), math.cos(heading)])
        building = Cylinder(centre, radius, 400.0, known=False)
        world = known.with_obstacles([building])
        extra = ObstacleSet.from_obstacles([building])
        ms = list(range(len(plan.all_milestones_m)))[k // 3:]
        base = planner.amendment_base(plan, s, start)
        for attempt in range(3):
            rm, clearance = planner.amendment_roadmap(plan, s, world, extra, start, base)
            # The construction before the shared base: filter, inset, connect.
            e = plan.roadmap.edges()
            a, b = plan.roadmap.points_m[e[:, 0]], plan.roadmap.points_m[e[:, 1]]
            ok = extra.segment_clearance_m(a, b) >= p.planning_clearance_m
            if world.fence is not s.fence:
                ok &= world.segment_inside(a, b)
            assert clearance == max(p.safety_clearance_m, min(p.planning_clearance_m, float(world.clearance_m(start)) - 0.5))
            ref = connect_points(roadmap_from_edges(plan.roadmap.points_m, e[ok]), start[None, :], world, s.uav,
                                 p.prm_neighbors, clearance)
            assert rm.base is base
            near.append(clearance)
            for field in ("points_m", "indptr", "indices", "length_m"):
                assert np.array_equal(getattr(rm, field), getattr(ref, field)), (case, attempt, field)

            def route(shared):
                try:
                    r = planner.replan_route(plan, s, world, extra, start, heading, ms, base=shared)
                except PlanningError as exc:
                    return type(exc).__name__, str(exc)
                return r.waypoints_m.tolist(), r.roles, r.milestone_ids, r.dropped, r.unsafe

            shared = route(base)
            assert shared == route(None), (case, attempt)
            outcomes.add(isinstance(shared[0], str))
            # The next retry as Autonomy._global makes it: the building grown, then the fence inset.
            o = world.obstacles
            grow = np.where(np.arange(len(o.cyl_radius_m)) == len(o.cyl_radius_m) - 1, 12.0, 0.0)
            world = World(world.fence, ObstacleSet(o.cyl_xy_m, o.cyl_radius_m + grow, o.cyl_height_m + grow))
            extra = ObstacleSet(o.cyl_xy_m, o.cyl_radius_m + grow, o.cyl_height_m + grow)
            if attempt == 1:
                inset = planner._planning_world(world, np.zeros(len(o.cyl_radius_m)), np.full(len(s.fence.polygon_enu_m), 8.0))
                world = World(inset.fence, world.obstacles)
    assert False in outcomes  # routes were found (and compared)
    assert min(near) < p.planning_clearance_m - 1.0  # some starts' edges kept less than the planning clearance
    with pytest.raises(ValueError, match="another start"):
        planner.amendment_roadmap(plan, s, known, ObstacleSet.from_obstacles([]), wps[1], base)


def test_the_edges_clear_of_new_obstacles_are_those_measured_clear(dtu):
    """planner._edges_clear_of measures only the edges within an obstacle's reach: the same answer
    as measuring every edge, for buildings and spheres across the roadmap (some cut edges)."""
    import autonomy.planner as planner
    from autonomy.world import ObstacleSet

    s, plan = dtu
    rm = plan.roadmap
    e = rm.edges()
    a, b = rm.points_m[e[:, 0]], rm.points_m[e[:, 1]]
    rng = np.random.default_rng(3)
    cut = 0
    for _ in range(6):
        n_cyl, n_sph = int(rng.integers(0, 4)), int(rng.integers(0, 3))
        xy = rm.points_m[rng.integers(0, rm.n_nodes, n_cyl + n_sph), :2] + rng.normal(0.0, 30.0, (n_cyl + n_sph, 2))
        obs = ObstacleSet(xy[:n_cyl], rng.uniform(5, 40, n_cyl), rng.uniform(100, 400, n_cyl),
                          np.column_stack([xy[n_cyl:], rng.uniform(150, 210, n_sph)]), rng.uniform(10, 40, n_sph))
        got = planner._edges_clear_of(rm, obs, 8.0)
        assert np.array_equal(got, obs.segment_clearance_m(a, b) >= 8.0)
        cut += int((~got).sum())
    assert cut > 0


def test_the_edges_inside_an_inset_fence_are_those_segment_inside_accepts(dtu):
    """planner._edges_inside asks segment_inside only near the boundary: the same answer as asking
    it for every kept edge, for the fence inset by a few metres up to far into the roadmap, and for
    a concave polygon across it."""
    import autonomy.planner as planner
    from autonomy.scenario import Fence

    s, plan = dtu
    rm = plan.roadmap
    e = rm.edges()
    a, b = rm.points_m[e[:, 0]], rm.points_m[e[:, 1]]
    rng = np.random.default_rng(5)
    known = World.known_from(s)
    lo, hi = rm.points_m[:, :2].min(axis=0), rm.points_m[:, :2].max(axis=0)
    c = 0.5 * (lo + hi)
    ell = np.array([lo, [hi[0], lo[1]], [hi[0], c[1]], c, [c[0], hi[1]], [lo[0], hi[1]]])  # an L
    worlds = [planner._planning_world(known, np.zeros(len(known.obstacles.cyl_radius_m)), inset)
              for inset in (np.full(len(s.fence.polygon_enu_m), 3.0), np.array([40.0, 0.0, 120.0, 7.0]))]
    worlds.append(World(Fence(ell, (), s.fence.min_alt_m, 185.0), known.obstacles))  # a band cutting nodes off too
    rejected = 0
    for w in worlds:
        keep = rng.random(len(e)) < 0.9
        got = planner._edges_inside(rm, keep, w)
        want = keep & w.segment_inside(a, b)
        assert np.array_equal(got, want)
        rejected += int((keep & ~got).sum())
    assert rejected > 100


def test_amendment_searches_again_without_a_corner_whose_turn_meets_a_building():
    """Monte Carlo 1037 (sensor seeds 1037-1039): with one fence edge inset by 8.8 m (the
    amendment's first try was predicted 3.8 m out), the heading-constrained search found a path
    whose corner at (286, -97) turns at R_min 2.7-4.1 m from a building (the search keeps the
    turns' fit, not their fillets' clearance), and every amendment for 20 s failed on it ("amended
    path is not flyable"; a fence breach followed at seed 1038).  The corner's node is taken out
    and the search runs again: a route comes back, and it keeps every invariant."""
    import math

    import autonomy.planner as planner
    from autonomy.mdp import configure
    from autonomy.world import ObstacleSet

    s, _, _ = configure(random_scenario(1037), tune_planner=True)
    plan = plan_global(s)
    world = World.known_from(s)
    inset = np.zeros(len(s.fence.polygon_enu_m))
    inset[2] = 3.8 + 5.0  # as core.Autonomy._global insets an edge the amendment's flight left by 3.8 m
    inset_world = planner._planning_world(world, np.zeros(len(world.obstacles.cyl_radius_m)), inset)
    world = World(inset_world.fence, world.obstacles)
    start = np.array([-10.785, -31.837, 167.785])
    heading = 0.5556
    ms = [1, 9, 4, 2, 7, 3, 5, 0, 8, 6]
    # The path first found turns at a corner that does not fly (what the old code failed on).
    found = planner._amended_route
    first = []

    def recorded(*a, **kw):
        out = found(*a, **kw)
        first.append(out)
        return out

    import unittest.mock

    with unittest.mock.patch.object(planner, "_amended_route", recorded):
        route = planner.replan_route(plan, s, world, ObstacleSet.from_obstacles([]), start, heading, ms)
    assert first[0][0] is None and "not flyable" in str(first[0][1]) and first[0][2], first[0][1]
    assert len(first) >= 2
    assert not route.dropped and not route.unsafe
    pts = np.vstack([start[None, :], route.waypoints_m])
    assert_path_valid(pts, s, world)
    # Flown from the aircraft's heading: the first turn fits R_min.
    behind = start - 2.0 * s.uav.min_turn_radius_m * np.array([math.cos(heading), math.sin(heading), 0.0])
    t = planner.fillet_tangent_lengths_m(np.vstack([behind[None, :], pts]), s.uav.min_turn_radius_m)
    assert t[1] + t[2] <= float(np.linalg.norm((pts[1] - pts[0])[:2])) + 1e-6
