"""Closed-loop benchmarks: simulation speed over real time, and coverage per km of the paper's
planner against the lawnmower baseline (``uav-survey bench``; numbers go into the README)."""

from __future__ import annotations


def _load(name: str):
    from autonomy.scenario import builtin_scenario_path, load_scenario

    return load_scenario(builtin_scenario_path(name))


def bench_simulate(scenario: str = "dtu-paper") -> dict:
    """Simulate a scenario once: flight time over wall time (planning included, and without it)."""
    from sitl.simulate import run_simulation

    res = run_simulation(_load(scenario))
    r = res.report
    fly_wall = max(res.wall_time_s - r["plan_time_s"], 1e-9)
    return {"scenario": scenario, "flight_time_s": r["flight_time_s"], "wall_time_s": res.wall_time_s,
            "plan_time_s": r["plan_time_s"], "speedup": r["flight_time_s"] / res.wall_time_s,
            "speedup_flight_only": r["flight_time_s"] / fly_wall, "completed": r["completed"]}


def bench_coverage(scenarios=("dtu-paper", "wide-834x577")) -> dict:
    """Per scenario and strategy: coverage, path flown, coverage per km, collisions."""
    from autonomy.errors import PlanningError
    from autonomy.lawnmower import plan_lawnmower
    from autonomy.planner import plan_global
    from sitl.simulate import run_simulation

    rows = []
    for name in scenarios:
        s = _load(name)
        for strategy, planner in (("prm", plan_global), ("lawnmower", plan_lawnmower)):
            try:
                plan = planner(s)
                r = run_simulation(s, plan=plan).report
            except PlanningError as exc:
                rows.append({"scenario": name, "strategy": strategy, "error": f"{type(exc).__name__}: {exc}"})
                continue
            km = r["path_length_m"] / 1000.0
            rows.append({"scenario": name, "strategy": strategy, "coverage_fraction": r["coverage_fraction"],
                         "path_length_m": r["path_length_m"], "planned_length_m": plan.length_m,
                         "coverage_per_km": r["coverage_fraction"] / km if km > 0 else 0.0,
                         "completed": r["completed"], "collisions": r["collisions"],
                         "min_separation_m": r["min_separation_m"]})
    return {"rows": rows}
