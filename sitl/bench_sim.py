"""Closed-loop benchmarks: simulation speed over real time, and coverage per km of the paper's
planner against the lawnmower baseline (``uav-survey bench``; numbers go into the README)."""

from __future__ import annotations


def _load(name: str):
    from autonomy.scenario import builtin_scenario_path, load_scenario

    return load_scenario(builtin_scenario_path(name))


def bench_simulate(scenario: str = "dtu-paper", repeats: int = 3, arbiter: str | None = None) -> dict:
    """Simulate a scenario ``repeats`` times; medians of wall time and of the real-time ratios.

    Two ratios, both over the wall time of the whole ``run_simulation`` call
    (planning included; also given without it):

    * ``realtime_whole_flight``: the whole simulated time (take-off, climb and
      transit to the entry included: all of it is simulated) over wall time.
      This is the ratio the ">= 50x faster than real time" target is judged on.
    * ``realtime_survey``: the survey's flight time (entry -> end, the flight
      report's ``flight_time_s``) over wall time.  ``speedup`` is this one, as
      before (kept for older readers).

    ``load_1min`` is the 1-minute load average at the start and the end: the
    machine is shared, and these numbers mean little without it; ``cpu_time_s``
    (this process's CPU time for the run) is what the load disturbs least.
    """
    import dataclasses
    import os
    import statistics
    import time

    from sitl.simulate import run_simulation

    s = _load(scenario)
    if arbiter is not None:
        s = dataclasses.replace(s, arbiter=arbiter)
    load0 = os.getloadavg()[0]
    runs = []
    for _ in range(max(1, repeats)):
        cpu0 = time.process_time()
        res = run_simulation(s)
        cpu = time.process_time() - cpu0
        r = res.report
        sim_s = float(res.times_s[-1]) if len(res.times_s) else 0.0  # mission time at the end (t = 0: take-off)
        wall = max(res.wall_time_s, 1e-9)
        fly_wall = max(res.wall_time_s - r["plan_time_s"], 1e-9)
        runs.append({"wall_time_s": res.wall_time_s, "cpu_time_s": cpu, "plan_time_s": r["plan_time_s"], "simulated_time_s": sim_s,
                     "flight_time_s": r["flight_time_s"], "realtime_whole_flight": sim_s / wall,
                     "realtime_survey": r["flight_time_s"] / wall,
                     "realtime_whole_flight_excl_planning": sim_s / fly_wall,
                     "realtime_survey_excl_planning": r["flight_time_s"] / fly_wall,
                     "realtime_whole_flight_cpu": sim_s / max(cpu, 1e-9), "completed": r["completed"]})
    med = {k: statistics.median(run[k] for run in runs) for k in runs[0] if k != "completed"}
    whole = med["realtime_whole_flight"]
    return {"scenario": scenario, "arbiter": s.arbiter, "repeats": len(runs), **med,
            "wall_time_max_s": max(run["wall_time_s"] for run in runs),
            "completed": all(run["completed"] for run in runs),
            "speedup": med["realtime_survey"], "speedup_flight_only": med["realtime_survey_excl_planning"],
            "target_50x_whole_flight": "met" if whole >= 50.0 else "missed",
            "target_50x_survey_only": "met" if med["realtime_survey"] >= 50.0 else "missed",
            "load_1min": [round(load0, 2), round(os.getloadavg()[0], 2)]}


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
