"""`uav-survey bench`: the performance benchmarks (wall-clock; never timing asserts in tests).

Each benchmark is a function returning a JSON-able dict; ``format_result``
renders it for a terminal.  Numbers measured on this project's 2-core machine
are written into the README.
"""

from __future__ import annotations

import statistics
import time


def bench_plan(repetitions: int = 7) -> dict:
    """Time each stage of the global plan on the built-in dtu-paper scenario (median of runs): the
    plan that flies, at the arbiter's collision-risk threshold (autonomy.mdp.configure), as `plan`,
    `simulate` and the daemon make it."""
    from autonomy.mdp import configure
    from autonomy.planner import plan_global
    from autonomy.scenario import builtin_scenario_path, load_scenario

    scenario, _, _ = configure(load_scenario(builtin_scenario_path("dtu-paper")), tune_planner=True)
    runs: list[dict[str, float]] = []
    plan = None
    for _ in range(repetitions):
        marks: list[tuple[str, float]] = [("start", time.perf_counter())]
        plan = plan_global(scenario, observer=lambda stage: marks.append((stage, time.perf_counter())))
        stages = {name: t - marks[i][1] for i, (name, t) in enumerate(marks[1:])}
        stages["total"] = marks[-1][1] - marks[0][1]
        runs.append(stages)
    med = {k: statistics.median(r[k] for r in runs) for k in runs[0]}
    return {
        "scenario": scenario.name,
        "collision_risk_threshold": scenario.planner.collision_risk_threshold,
        "repetitions": repetitions,
        "stages_s": med,
        "total_s": med["total"],
        "max_total_s": max(r["total"] for r in runs),
        "milestones": len(plan.milestones_m),
        "waypoints": len(plan.waypoints_m),
        "length_m": plan.length_m,
        "roadmap_nodes": plan.roadmap.n_nodes,
        "roadmap_edges": plan.roadmap.n_edges,
    }


def bench_table2() -> dict:
    from sitl.bench_table2 import run_table2

    return run_table2()


def bench_dodge() -> dict:
    from sitl.bench_local import bench_dodge as run

    return run()


def bench_feed() -> dict:
    from sitl.bench_feed import bench_feed_latency

    return bench_feed_latency()


def bench_emulator() -> dict:
    from sitl.bench_emulator import bench_emulator_cpu, bench_mission_upload

    return {"mission_upload": bench_mission_upload(), "cpu_10x": bench_emulator_cpu()}


def bench_tracker(repetitions: int = 300) -> dict:
    """Tracker update with 20 tracks and 20 detections (median / p99 of repetitions)."""
    import numpy as np

    from autonomy.geo import LocalFrame
    from sensors.messages import Detection
    from sensors.tracker import Tracker

    frame = LocalFrame(28.75, 77.11, 200.0)
    rng = np.random.default_rng(0)
    pos = rng.uniform(-400, 400, (20, 3))
    pos[:, 2] = rng.uniform(100, 250, 20)
    vel = rng.normal(0, 10, (20, 3))
    tr = Tracker(frame)
    times = []
    for k in range(repetitions + 10):
        t = k * 0.1
        p = pos + vel * t + rng.normal(0, 1, pos.shape)
        lat, lon, alt = frame.to_geodetic(p[:, 0], p[:, 1], p[:, 2])
        dets = [Detection("sphere", float(a), float(b), float(c), 15.0, None, None, 1.0, None) for a, b, c in zip(lat, lon, alt)]
        t0 = time.perf_counter()
        tr.update(1e9 + t, dets)
        if k >= 10:
            times.append(time.perf_counter() - t0)
    times.sort()
    return {"tracks": len(tr.tracks()), "median_ms": 1000 * statistics.median(times),
            "p99_ms": 1000 * times[int(0.99 * (len(times) - 1))]}


def bench_simulate() -> dict:
    from sitl.bench_sim import bench_simulate as run

    return run()


def bench_coverage() -> dict:
    from sitl.bench_sim import bench_coverage as run

    return run()


def bench_daemon() -> dict:
    from sitl.bench_daemon import bench_daemon as run

    return run()


def bench_arbiter() -> dict:
    from sitl.bench_arbiter import bench_arbiter as run

    return run()


BENCHMARKS = {"arbiter": bench_arbiter, "simulate": bench_simulate, "coverage": bench_coverage, "table2": bench_table2, "plan": bench_plan, "dodge": bench_dodge, "tracker": bench_tracker,
              "feed": bench_feed, "emulator": bench_emulator, "daemon": bench_daemon}


def format_result(name: str, result: dict) -> str:
    if name == "plan":
        st = " ".join(f"{k}={v * 1000:.0f}ms" for k, v in result["stages_s"].items() if k != "total")
        return (f"plan ({result['scenario']}): total {result['total_s']:.3f} s median of {result['repetitions']} "
                f"(max {result['max_total_s']:.3f} s); {st}; {result['milestones']} milestones, "
                f"{result['roadmap_nodes']} nodes / {result['roadmap_edges']} edges")
    if name == "table2":
        lines = ["table2: C-space   grid A* [s]  PRM-A* [s]  speedup  grid cost  PRM cost"]
        for r in result["rows"]:
            lines.append(f"        {r['cspace']:>9}  {r['grid_astar_s']:10.4f}  {r['prm_astar_s']:10.5f}  {r['speedup']:7.1f}  "
                         f"{r['grid_cost']:9.1f}  {r['prm_cost']:8.1f}")
        return "\n".join(lines)
    import json

    return f"{name}: {json.dumps(result)}"
