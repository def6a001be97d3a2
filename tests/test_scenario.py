"""Scenario format: both shipped scenarios load; every class of invalid input is one ScenarioError line."""

import copy
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from autonomy.scenario import (
    ScenarioError,
    load_scenario,
    parse_override,
    parse_scenario,
    physical_turn_radius_m,
    points_in_polygon,
    polygon_problem,
)
from tests.tomlw import SCENARIOS, dumps, scenario_dict


def parse(d: dict, **kw):
    return parse_scenario(dumps(d), source="test.toml", **kw)


def expect_error(d: dict, key_fragment: str, problem_fragment: str = ""):
    with pytest.raises(ScenarioError) as ei:
        parse(d)
    msg = str(ei.value)
    assert "\n" not in msg
    assert msg.startswith("test.toml: ")
    assert key_fragment in ei.value.key, msg
    assert problem_fragment in ei.value.problem, msg
    return msg


def test_shipped_scenarios_load():
    dtu = load_scenario(SCENARIOS / "dtu-paper.toml")
    assert dtu.name == "dtu-paper"
    assert len(dtu.known_cylinders) == 4  # the fifth is unknown and pops up
    assert len(dtu.spheres) == 1 and dtu.spheres[0].encounter is not None
    assert abs(dtu.fence.area_m2 - 317_012) / 317_012 < 0.001
    wide = load_scenario(SCENARIOS / "wide-834x577.toml")
    assert wide.planner.milestones is None  # "auto"
    assert len(wide.spheres) == 2 and wide.spheres[0].loop


def test_turn_radius_inconsistency_warns_and_uses_physical_radius():
    d = scenario_dict()
    s = parse(d)
    phys = physical_turn_radius_m(30.0, 65.0)
    assert abs(phys - 42.8) < 0.05
    assert s.uav.airframe_turn_radius_m == pytest.approx(phys)
    assert s.uav.min_turn_radius_m == pytest.approx(phys)
    assert s.uav.declared_turn_radius_m == 22.0
    assert any("42.8" in w for w in s.warnings)
    # L1 guidance at a 15 s period cannot follow circles below L1 / 2 = 53.7 m: warned, and planned
    # with when asked to.
    l1 = 0.75 * 15.0 * 30.0 / (2 * 3.141592653589793)
    assert any("L1" in w and "53.7" in w for w in s.warnings)
    d["planner"]["l1_turn_radius"] = True
    assert parse(d).uav.min_turn_radius_m == pytest.approx(l1)
    trusted = parse(d, trust_turn_radius=True)
    assert trusted.uav.min_turn_radius_m == 22.0
    d["uav"]["min_turn_radius_m"] = 60.0
    assert parse(d).warnings == () and parse(d).uav.min_turn_radius_m == 60.0
    d["uav"]["min_turn_radius_m"] = 45.0
    d["uav"]["l1_period_s"] = 10.0  # L1 / 2 = 35.8 m: the bank limit decides
    assert parse(d).uav.min_turn_radius_m == 45.0


def test_integers_accepted_for_floats():
    d = scenario_dict()
    d["uav"]["cruise_speed_mps"] = 30
    d["home"]["alt_amsl_m"] = 215
    assert parse(d).uav.cruise_speed_mps == 30.0


def test_polygon_winding_either_way_and_ccw_inside():
    d = scenario_dict()
    d["geofence"]["polygon"] = list(reversed(d["geofence"]["polygon"]))
    s = parse(d)
    x, y = s.fence.polygon_enu_m[:, 0], s.fence.polygon_enu_m[:, 1]
    assert 0.5 * (np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))) > 0


def test_concave_polygon_accepted():
    d = scenario_dict()
    a, b, dd, c = d["geofence"]["polygon"]
    mid = [(a[0] + c[0]) / 2 - 0.0015, (a[1] + c[1]) / 2]  # a notch pushed into the top edge
    d["geofence"]["polygon"] = [a, b, dd, c, mid]
    s = parse(d)
    assert len(s.fence.polygon_enu_m) == 5


@pytest.mark.parametrize(
    "mutate, key, problem",
    [
        (lambda d: d.pop("schema"), "schema", "missing"),
        (lambda d: d.update(schema=2), "schema", "unsupported"),
        (lambda d: d.update(schema=True), "schema", "integer"),
        (lambda d: d.pop("name"), "name", "missing"),
        (lambda d: d.update(name=""), "name", "non-empty"),
        (lambda d: d.update(bogus=1), "bogus", "unknown key"),
        (lambda d: d.pop("uav"), "[uav]", "missing table"),
        (lambda d: d["uav"].pop("cruise_speed_mps"), "uav.cruise_speed_mps", "missing key"),
        (lambda d: d["uav"].update(cruise_sped_mps=30.0), "uav.cruise_sped_mps", "unknown key"),
        (lambda d: d["uav"].update(cruise_speed_mps="fast"), "uav.cruise_speed_mps", "expected a number"),
        (lambda d: d["uav"].update(cruise_speed_mps=True), "uav.cruise_speed_mps", "expected a number"),
        (lambda d: d["uav"].update(cruise_speed_mps=math.nan), "uav.cruise_speed_mps", "finite"),
        (lambda d: d["uav"].update(cruise_speed_mps=math.inf), "uav.cruise_speed_mps", "finite"),
        (lambda d: d["uav"].update(cruise_speed_mps=-3.0), "uav.cruise_speed_mps", "> 0"),
        (lambda d: d["uav"].update(max_roll_deg=90.0), "uav.max_roll_deg", "within"),
        (lambda d: d["uav"].update(min_pitch_deg=5.0), "uav.min_pitch_deg", "within"),
        (lambda d: d["uav"].update(max_climb_rate_mps=40.0), "uav.max_climb_rate_mps", "below cruise"),
        (lambda d: d["home"].update(lat=91.0), "home.lat", "latitude"),
        (lambda d: d["home"].update(lon=-181.0), "home.lon", "longitude"),
        (lambda d: d["geofence"].update(polygon=d["geofence"]["polygon"][:2]), "geofence.polygon", "at least 3"),
        (
            lambda d: d["geofence"].update(polygon=[d["geofence"]["polygon"][i] for i in (0, 2, 1, 3)]),
            "geofence.polygon",
            "self-intersects",
        ),
        (
            lambda d: d["geofence"].update(polygon=[[28.75, 77.11], [28.751, 77.111], [28.752, 77.112]]),
            "geofence.polygon",
            "no area",
        ),
        (
            lambda d: d["geofence"].update(polygon=[d["geofence"]["polygon"][0]] * 2 + d["geofence"]["polygon"][1:]),
            "geofence.polygon",
            "coincide",
        ),
        (lambda d: d["geofence"].update(polygon=[[28.7, 77.1, 3.0]] * 3), "geofence.polygon[0]", "expected [lat, lon]"),
        (lambda d: d["geofence"].update(polygon="square"), "geofence.polygon", "list"),
        (lambda d: d["geofence"].update(min_alt_m=300.0), "geofence.min_alt_m", "below max_alt_m"),
        (lambda d: d["geofence"].update(min_alt_m=-10.0, max_alt_m=300.0), "geofence.min_alt_m", ">= 0"),
        (lambda d: d["entry"].update(lat=28.76), "entry", "outside the geofence polygon (by "),
        (lambda d: d["entry"].update(alt_m=30.0), "entry.alt_m", "altitude band"),
        (lambda d: d["camera"].update(survey_alt_m=400.0), "camera.survey_alt_m", "altitude band"),
        (lambda d: d["camera"].update(fov_deg=180.0), "camera.fov_deg", "within"),
        (lambda d: d["planner"].update(collision_risk_threshold=1.5), "planner.collision_risk_threshold", "within"),
        (lambda d: d["planner"].update(milestones="many"), "planner.milestones", "auto"),
        (lambda d: d["planner"].update(milestones=0), "planner.milestones", "positive"),
        (lambda d: d["planner"].update(milestones=2.5), "planner.milestones", "integer"),
        (lambda d: d["planner"].update(prm_neighbors=0), "planner.prm_neighbors", "positive"),
        (lambda d: d["planner"].update(seed=1.5), "planner.seed", "integer"),
        (lambda d: d["planner"].update(seed=-1), "planner.seed", ">= 0"),  # was: an internal error at planning
        # Grids the planner could not allocate (0.01 m asked for 643 TiB; 2 m ran out of 4 GB).
        (lambda d: d["planner"].update(grid_resolution_m=0.01), "planner.grid_resolution_m", "at most 2e+06"),
        (lambda d: d["planner"].update(grid_resolution_m=2.0), "planner.grid_resolution_m", "3.8 m or coarser"),
        (lambda d: d["geofence"].update(max_alt_m=1e7), "geofence.max_alt_m", "implausibly high"),
        (lambda d: d["geofence"].update(polygon=[[28.70, 77.05], [28.70, 77.35], [28.95, 77.35], [28.95, 77.05]]),
         "geofence.polygon", "coverage raster"),  # 29 x 28 km
        (lambda d: d["planner"].update(strategy="spiral"), "planner.strategy", "one of"),
        (lambda d: d["wind"].update(speed_mps=35.0), "wind.speed_mps", "below"),
        (lambda d: d.update(arbiter="coin"), "arbiter", "one of"),
        (lambda d: d["obstacle"][0].update(radius_m=0.0), "obstacle[0].radius_m", "> 0"),
        (lambda d: d["obstacle"][0].update(radius_m=-5.0), "obstacle[0].radius_m", "> 0"),
        (lambda d: d["obstacle"][0].update(height_m=math.nan), "obstacle[0].height_m", "finite"),
        (lambda d: d["obstacle"][0].pop("lat"), "obstacle[0].lat", "missing"),
        (lambda d: d["obstacle"][0].update(known="yes"), "obstacle[0].known", "true or false"),
        (lambda d: d["obstacle"][0].update(speed_mps=3.0), "obstacle[0].speed_mps", "unknown key"),
        (lambda d: d["obstacle"][0].update(kind="cube"), "obstacle[0].kind", "cylinder"),
        (lambda d: d["obstacle"][0].pop("kind"), "obstacle[0].kind", "missing"),
        (lambda d: d["obstacle"][5].pop("encounter"), "obstacle[5]", "exactly one of path or encounter"),
        (lambda d: d["obstacle"][5]["encounter"].pop("at_s"), "obstacle[5].encounter.at_s", "missing"),
        (lambda d: d["obstacle"][5]["encounter"].update(when=3), "obstacle[5].encounter.when", "unknown"),
        (lambda d: d["obstacle"][5].update(loop=True), "obstacle[5].loop", "only allowed with path"),
        (lambda d: d["obstacle"][5].update(radius_m=-1.0), "obstacle[5].radius_m", "> 0"),
        (lambda d: d["obstacle"][5].update(path=[[28.75, 77.11, 100.0]]), "obstacle[5]", "exactly one"),
    ],
)
def test_invalid_scenarios_give_one_line(mutate, key, problem):
    d = copy.deepcopy(scenario_dict())
    mutate(d)
    expect_error(d, key, problem)


def test_a_file_with_a_byte_order_mark_loads(tmp_path):
    """As Windows editors save it (was: "not valid TOML: Invalid statement (at line 1, column 1)")."""
    f = tmp_path / "bom.toml"
    f.write_bytes(b"\xef\xbb\xbf" + (SCENARIOS / "dtu-paper.toml").read_bytes())
    assert load_scenario(f).name == "dtu-paper"


def test_the_risk_grid_resolution_the_bound_suggests_is_accepted():
    d = copy.deepcopy(scenario_dict())
    d["planner"]["grid_resolution_m"] = 3.8  # what the 2 m refusal suggests on dtu-paper
    assert parse(d).planner.grid_resolution_m == 3.8


def test_sphere_path_validation():
    d = scenario_dict("wide-834x577")
    d["obstacle"][6]["path"] = [[28.75, 77.11]]
    expect_error(d, "obstacle[6].path[0]", "expected [lat, lon, alt_m]")
    d = scenario_dict("wide-834x577")
    d["obstacle"][6]["path"] = []
    expect_error(d, "obstacle[6].path", "expected a list")


def test_not_toml_and_unreadable(tmp_path):
    with pytest.raises(ScenarioError) as ei:
        parse_scenario("schema = = 1", source="x.toml")
    assert "not valid TOML" in str(ei.value) and "\n" not in str(ei.value)
    with pytest.raises(ScenarioError) as ei:
        load_scenario(tmp_path / "missing.toml")
    assert "cannot read" in str(ei.value)
    p = tmp_path / "bin.toml"
    p.write_bytes(b"\xff\xfe\x00")
    with pytest.raises(ScenarioError) as ei:
        load_scenario(p)
    assert "UTF-8" in str(ei.value)


def test_overrides():
    k, v = parse_override("planner.collision_risk_threshold=0.3")
    assert (k, v) == ("planner.collision_risk_threshold", 0.3)
    assert parse_override("planner.strategy=lawnmower") == ("planner.strategy", "lawnmower")
    s = load_scenario(SCENARIOS / "dtu-paper.toml", overrides=dict([k_v for k_v in [(k, v)]]))
    assert s.planner.collision_risk_threshold == 0.3
    with pytest.raises(ScenarioError):
        load_scenario(SCENARIOS / "dtu-paper.toml", overrides={"planner.colision": 0.3})
    with pytest.raises(ScenarioError):
        load_scenario(SCENARIOS / "dtu-paper.toml", overrides={"nope.x": 1})
    with pytest.raises(ScenarioError):
        parse_override("no-equals-sign")


# -- property tests of the polygon helpers ---------------------------------


@settings(max_examples=200, deadline=None)
@given(
    st.lists(st.tuples(st.floats(-1000, 1000), st.floats(-1000, 1000)), min_size=3, max_size=8),
)
def test_polygon_problem_never_raises(pts):
    polygon_problem(np.array(pts))


def _reference_crossing(poly):
    """The pair-by-pair self-intersection test polygon_problem made before it was vectorised
    (the first crossing pair in (i, j) order, or None)."""
    def orient(a, b, c):
        v = (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0])
        return 0 if abs(v) < 1e-9 else (1 if v > 0 else -1)

    def on_seg(a, b, c):
        return (min(a[0], b[0]) - 1e-9 <= c[0] <= max(a[0], b[0]) + 1e-9
                and min(a[1], b[1]) - 1e-9 <= c[1] <= max(a[1], b[1]) + 1e-9)

    def crosses(p1, p2, p3, p4):
        o1, o2, o3, o4 = orient(p1, p2, p3), orient(p1, p2, p4), orient(p3, p4, p1), orient(p3, p4, p2)
        return ((o1 != o2 and o3 != o4) or (o1 == 0 and on_seg(p1, p2, p3)) or (o2 == 0 and on_seg(p1, p2, p4))
                or (o3 == 0 and on_seg(p3, p4, p1)) or (o4 == 0 and on_seg(p3, p4, p2)))

    n = len(poly)
    for i in range(n):
        for j in range(i + 1, n):
            if (j + 1) % n == i or (i + 1) % n == j:
                continue
            if crosses(poly[i], poly[(i + 1) % n], poly[j], poly[(j + 1) % n]):
                return i, j
    return None


@settings(max_examples=400, deadline=None)
@given(st.lists(st.tuples(st.integers(-4, 4), st.integers(-4, 4)), min_size=3, max_size=12)
       | st.lists(st.tuples(st.floats(-1000, 1000), st.floats(-1000, 1000)), min_size=3, max_size=12))
def test_polygon_problem_names_the_crossing_the_pairwise_test_finds(pts):
    """On a small integer lattice (collinear overlaps, touching vertices) and on random floats."""
    poly = np.array(pts, float)
    problem = polygon_problem(poly)
    ref = _reference_crossing(poly)
    if problem is not None and "self-intersects" in problem:
        n = len(poly)
        i, j = ref
        assert problem == f"self-intersects (edge {i}-{(i + 1) % n} crosses edge {j}-{(j + 1) % n})"
    elif problem is None:
        assert ref is None


def test_a_fence_of_thousands_of_points_is_checked_at_once():
    """A 3000-point circle (a surveyed boundary) is simple; the same with two points swapped is not."""
    t = np.linspace(0.0, 2.0 * np.pi, 3000, endpoint=False)
    circle = np.column_stack([1000.0 * np.cos(t), 1000.0 * np.sin(t)])
    assert polygon_problem(circle) is None
    bad = circle.copy()
    bad[[100, 102]] = bad[[102, 100]]
    assert polygon_problem(bad) == "self-intersects (edge 99-100 crosses edge 102-103)"  # p99->p102 and p100->p103


@settings(max_examples=200, deadline=None)
@given(st.floats(-50, 150), st.floats(-50, 150))
def test_point_in_square(x, y):
    sq = np.array([[0.0, 0.0], [100.0, 0.0], [100.0, 100.0], [0.0, 100.0]])
    inside = bool(points_in_polygon(np.array([x, y]), sq))
    margin = min(abs(x), abs(x - 100), abs(y), abs(y - 100))
    if margin > 1e-6:  # within 1 micrometre the boundary counts as inside by design
        assert inside == (0 <= x <= 100 and 0 <= y <= 100)
    elif 0 - 1e-6 <= x <= 100 + 1e-6 and 0 - 1e-6 <= y <= 100 + 1e-6:
        assert inside


@settings(max_examples=200, deadline=None)
@given(st.floats(-10, 10), st.floats(-10, 10), st.integers(0, 5))
def test_random_mutations_never_traceback(a, b, which):
    """Any numeric perturbation of any key either parses or raises ScenarioError, nothing else."""
    d = scenario_dict()
    tables = ["uav", "camera", "sensor", "planner", "geofence", "entry", "home"]
    t = tables[which % len(tables)]
    key = sorted(d[t])[int(abs(a)) % len(d[t])]
    d[t][key] = b
    try:
        parse(d)
    except ScenarioError as exc:
        assert "\n" not in str(exc)


@given(st.floats(0.0, 60.0), st.floats(0.0, 359.999))
def test_wind_from_its_velocity_is_the_same_wind(speed_mps, from_deg):
    from autonomy.scenario import Wind

    e, n, _ = Wind(speed_mps, from_deg).velocity_enu_mps
    w = Wind.from_velocity_enu(e, n)
    assert w.speed_mps == pytest.approx(speed_mps, abs=1e-9)
    assert 0.0 <= w.from_deg < 360.0
    if speed_mps > 1e-6:
        assert abs((w.from_deg - from_deg + 180.0) % 360.0 - 180.0) < 1e-6


def test_the_take_off_break_off_height_is_optional_in_uav_and_checked():
    from autonomy.scenario import ScenarioError, builtin_scenario_path, load_scenario

    path = builtin_scenario_path("dtu-paper")
    assert load_scenario(path).uav.takeoff_breakoff_min_alt_m == 30.0
    assert load_scenario(path, overrides={"uav.takeoff_breakoff_min_alt_m": 12.5}).uav.takeoff_breakoff_min_alt_m == 12.5
    with pytest.raises(ScenarioError, match="uav.takeoff_breakoff_min_alt_m: must be >= 0"):
        load_scenario(path, overrides={"uav.takeoff_breakoff_min_alt_m": -1.0})
