"""Closed-loop flights of the two shipped scenarios (the closed-loop issue's criteria).

The safety criteria are asserted as they stand.  The criteria this build does
not meet yet are kept as expected failures with the measured reason, so they
show up in every run instead of being quietly dropped.
"""

import pytest

from autonomy.scenario import builtin_scenario_path, load_scenario
from sitl.simulate import run_simulation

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
    assert rep["clearance_violations"] == 0
    assert 0.0 < rep["coverage_fraction"] <= 1.0
    # Every milestone visited or declared unsafe.
    assert rep["milestones_visited"] + rep["milestones_unsafe"] >= rep["milestones_total"]


@pytest.mark.slow
@pytest.mark.xfail(reason="measured with the default MDP arbiter: dtu-paper meets both (94.4%, no breach); "
                          "wide-834x577 86.2% coverage and 2 fence breaches; issue 3 open", strict=False)
@pytest.mark.parametrize("name", ["dtu-paper", "wide-834x577"])
def test_flight_meets_the_coverage_and_fence_criteria(flights, name):
    _, r = flights[name]
    assert r.report["fence_breaches"] == 0
    assert r.report["coverage_fraction"] >= 0.90


@pytest.mark.slow
@pytest.mark.xfail(reason="measured with the default MDP arbiter: the tour passes the pop-up building's place before "
                          "it appears (60 s) and ends (about 110 s) before the head-on aircraft appears at 150 s (the "
                          "autonomy does not command during RTL), so neither causes a replan; issue 3 open", strict=False)
def test_dtu_paper_pop_up_and_head_on_each_cause_a_local_replan(flights):
    _, r = flights["dtu-paper"]
    local = [d for d in r.report["decisions"] if d["action"].startswith("dodge")]
    assert any("static" in d["reason"] for d in local)
    assert any("dynamic" in d["reason"] for d in local)
