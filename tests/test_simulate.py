"""Closed-loop flights of the two shipped scenarios (the closed-loop issue's criteria).

The safety criteria are asserted as they stand.  The criteria this build does
not meet yet are kept as expected failures with the measured reason, so they
show up in every run instead of being quietly dropped.
"""

import pytest

from autonomy.scenario import builtin_scenario_path, load_scenario
from sitl.simulate import SimConfig, run_simulation

REPORT_FIELDS = {
    "scenario", "completed", "coverage_fraction", "path_length_m", "flight_time_s", "min_separation_m",
    "collisions", "clearance_violations", "fence_breaches", "replans", "plan_time_s",
}


@pytest.fixture(scope="module")
def flights():
    out = {}
    for name in ("dtu-paper", "wide-834x577"):
        s = load_scenario(builtin_scenario_path(name))
        out[name] = (s, run_simulation(s))
    return out


@pytest.mark.slow
@pytest.mark.parametrize("name", ["dtu-paper", "wide-834x577"])
def test_flight_is_safe_and_completes(flights, name):
    s, r = flights[name]
    rep = r.report
    assert REPORT_FIELDS <= set(rep)
    assert set(rep["replans"]) == {"speed", "local", "global"}
    assert rep["completed"]
    assert rep["collisions"] == 0
    assert rep["min_separation_m"] >= s.planner.safety_clearance_m
    assert rep["min_building_separation_m"] >= rep["min_separation_m"]
    assert rep["min_building_separation_m"] == pytest.approx(float(r.building_separation_m.min()))
    # Separations from take-off (the climb-out and the run-in count), the track from the entry.
    assert r.flight_times_s[0] == 0.0 and r.flight_times_s[0] < r.times_s[0]
    assert rep["min_separation_m"] == pytest.approx(float(r.flight_separation_m.min()))
    assert rep["clearance_violations"] == 0
    assert 0.0 < rep["coverage_fraction"] <= 1.0
    # Every milestone visited or declared unsafe.
    assert rep["milestones_visited"] + rep["milestones_unsafe"] >= rep["milestones_total"]


@pytest.mark.slow
@pytest.mark.parametrize("name", ["dtu-paper", "wide-834x577"])
def test_flight_meets_the_coverage_and_fence_criteria(flights, name):
    _, r = flights[name]
    assert r.report["fence_breaches"] == 0
    assert r.report["coverage_fraction"] >= 0.90


def _dodges(report, kind: str, tracked: bool):
    return [d for d in report["decisions"] if d["action"].startswith("dodge") and d["kind"] == "local"
            and (d.get("situation") or {}).get("obstacle_kind") == kind
            and (d.get("situation") or {}).get("obstacle_tracked") is tracked]


@pytest.mark.slow
def test_dtu_paper_head_on_aircraft_causes_a_local_replan(flights):
    """The head-on sphere spawns at 150 s, when the tour is done and the aircraft circles its hold:
    it must be dodged there (the hold is a mission item, in AUTO, still protected)."""
    _, r = flights["dtu-paper"]
    assert [d for d in _dodges(r.report, "dynamic", True) if d["t_s"] >= 150.0]
    assert r.report["collisions"] == 0


@pytest.mark.slow
@pytest.mark.xfail(reason="measured with the default MDP arbiter at e7eb475, a39ac7e and f119907 (the same flight): the pop-up building appears at 60 s, "
                          "during the climb-out (the survey starts at 66 s), and the MDP's tour (threshold 0.60) passes "
                          "33 m from its wall, outside every buffer, so no dodge is needed; with the rules' tour it lies "
                          "across the path and is answered by a global amendment (60.2 s), then a local detour (67.8 s); "
                          "issue 3 open", strict=True)
def test_dtu_paper_pop_up_building_causes_a_local_replan(flights):
    _, r = flights["dtu-paper"]
    assert _dodges(r.report, "static", True)


@pytest.mark.slow
@pytest.mark.parametrize("reaction_s", [0.3, 0.6])
def test_dtu_paper_flies_clear_when_the_commands_land_late(reaction_s):
    """The daemon reacts in its step, the upload, the read-back and the switch of the current item:
    at 5x (the fastest sitl run) about 0.25 s of flight.  With every step's commands reaching the
    autopilot 0.3 s and 0.6 s later, and no step in between (the daemon's loop awaits its upload),
    dtu-paper still completes with no collision or clearance violation and the head-on aircraft
    still gets its dodge (the fence is another matter: both fly one breach, the late dodges' exits)."""
    s = load_scenario(builtin_scenario_path("dtu-paper"))
    r = run_simulation(s, config=SimConfig(command_latency_s=reaction_s))
    rep = r.report
    assert rep["completed"] and rep["collisions"] == 0 and rep["clearance_violations"] == 0
    assert _dodges(rep, "dynamic", True)
    landed = r.commands_landed_s
    assert landed and all(b - a == pytest.approx(reaction_s, abs=0.021) for a, b in landed)
    assert not any(a < d["t_s"] < b for d in rep["decisions"] for a, b in landed)


@pytest.mark.slow
def test_an_aircraft_predicted_to_pass_within_its_uncertainty_is_escaped():
    """dtu-paper, sensor seed 2, predicted in still air: the head-on aircraft, confirmed 1.9 s
    before the closest approach, is predicted 4.0 m off the path with sigma 1.5 m.  No escape
    keeps the 3-sigma clearance; the one that flies furthest from it is taken because a
    collision lies within the tracker's uncertainty (before: declined for a speed change, and
    the aircraft passed 2.7 m off, a clearance violation)."""
    s = load_scenario(builtin_scenario_path("dtu-paper"))
    rep = run_simulation(s, config=SimConfig(seed=2, wind_estimate=False)).report
    first = next(d for d in rep["decisions"] if d["t_s"] >= 150.0)
    assert first["t_s"] < 150.5 and first["action"].startswith("dodge") and first["kind"] == "local"
    assert rep["collisions"] == 0 and rep["clearance_violations"] == 0 and rep["min_separation_m"] >= 3.0


@pytest.mark.parametrize("value", ["-0.1", "nan", "inf", "11"])
def test_a_reaction_time_out_of_range_is_one_line_and_exit_2(value, capsys):
    from daemon.cli import main

    assert main(["simulate", "dtu-paper", f"--reaction-s={value}"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["uav-survey: --reaction-s: must be between 0 and 10 seconds"]


def test_a_report_without_a_planned_length_prints_none():
    """sitl's report has no planned length (the daemon planned it): no "(planned nan m)"."""
    from sitl.simulate import format_report

    r = {"scenario": "dtu-paper", "completed": True, "coverage_fraction": 0.955, "path_length_m": 3378.0,
         "flight_time_s": 113.8, "plan_time_s": 0.13, "min_separation_m": 2.8, "collisions": 0,
         "clearance_violations": 1, "fence_breaches": 0, "replans": {"speed": 1, "local": 1, "global": 0}}
    text = format_report(r)
    assert "path length       3378 m\n" in text and "nan" not in text
    assert "(planned 2031 m)" in format_report(r | {"planned_length_m": 2031.0})
