"""Benchmark of one local dodge computation (the daemon recomputes it every 10 Hz step).

``bench_dodge`` times ``autonomy.local.plan_dynamic_dodge`` (the hot path:
a moving obstacle on a converging course) and ``plan_static_dodge`` on
random, seeded encounters in the dtu-paper vehicle's limits and reports
p50 / p99 wall-clock times in milliseconds, and the same percentiles of the
calling thread's CPU time (``*_cpu_*``): on a machine shared with other work
the wall-clock p99 mostly measures the scheduler (a call preempted by another
process waits a whole time slice), the CPU time is what the computation costs.
The 1-minute load average before and after the run is reported with them.
No timing asserts live in tests.
"""

from __future__ import annotations

import math
import os
import time

import numpy as np


def _cases(n: int, seed: int):
    rng = np.random.default_rng(seed)
    for _ in range(n):
        # Aircraft at the origin heading north at 180 m; target 400-800 m ahead.
        heading = math.pi / 2 + rng.uniform(-0.3, 0.3)
        target = np.array([rng.uniform(-100, 100), rng.uniform(400, 800), 180.0 + rng.uniform(-20, 20)])
        # Obstacle placed so that it meets the aircraft's course 60-160 m ahead, coming from any bearing.
        meet = rng.uniform(60, 160)
        speed = rng.uniform(0.0, 25.0)
        course = rng.uniform(-math.pi, math.pi)
        t_meet = meet / 30.0
        vel = speed * np.array([math.cos(course), math.sin(course), 0.0])
        pos = np.array([0.0, meet, 180.0 + rng.uniform(-10, 10)]) - vel * t_meet
        radius = rng.uniform(10.0, 35.0)
        yield heading, target, pos, vel, radius


def bench_dodge(n: int = 1000, seed: int = 7) -> dict:
    """p50 / p99 [ms] of one dynamic and one static dodge computation over ``n`` random encounters."""
    from autonomy.errors import InfeasibleDodgeError
    from autonomy.local import MovingObstacle, plan_dynamic_dodge, plan_static_dodge
    from autonomy.scenario import Cylinder, builtin_scenario_path, load_scenario

    uav = load_scenario(builtin_scenario_path("dtu-paper")).uav
    start = np.array([0.0, 0.0, 180.0])
    dyn, sta, dyn_cpu, sta_cpu = [], [], [], []
    kinds: dict[str, int] = {}
    load_before = os.getloadavg()[0]
    for heading, target, pos, vel, radius in _cases(n, seed):
        m = MovingObstacle(pos, vel, radius, np.eye(3), id=0)
        c0 = time.thread_time()
        t0 = time.perf_counter()
        try:
            r = plan_dynamic_dodge(start, heading, 30.0, target, m, d_buff_m=3.0, uav=uav, horizon_s=20.0)
            kinds[r.kind] = kinds.get(r.kind, 0) + 1
        except InfeasibleDodgeError:
            kinds["infeasible"] = kinds.get("infeasible", 0) + 1
        dyn.append(time.perf_counter() - t0)
        dyn_cpu.append(time.thread_time() - c0)
        cyl = Cylinder(np.array([pos[0] * 0.2, 200.0 + pos[1] * 0.1]), radius + 10.0, 400.0)
        c0 = time.thread_time()
        t0 = time.perf_counter()
        try:
            plan_static_dodge(start, heading, target, cyl, d_buff_m=3.0, uav=uav)
        except InfeasibleDodgeError:
            pass
        sta.append(time.perf_counter() - t0)
        sta_cpu.append(time.thread_time() - c0)
    dyn_ms, sta_ms = np.array(dyn) * 1e3, np.array(sta) * 1e3
    dyn_cpu_ms, sta_cpu_ms = np.array(dyn_cpu) * 1e3, np.array(sta_cpu) * 1e3
    return {
        "cases": n,
        "dynamic_p50_ms": float(np.percentile(dyn_ms, 50)),
        "dynamic_p99_ms": float(np.percentile(dyn_ms, 99)),
        "dynamic_max_ms": float(dyn_ms.max()),
        "static_p50_ms": float(np.percentile(sta_ms, 50)),
        "static_p99_ms": float(np.percentile(sta_ms, 99)),
        "dynamic_cpu_p50_ms": float(np.percentile(dyn_cpu_ms, 50)),
        "dynamic_cpu_p99_ms": float(np.percentile(dyn_cpu_ms, 99)),
        "static_cpu_p50_ms": float(np.percentile(sta_cpu_ms, 50)),
        "static_cpu_p99_ms": float(np.percentile(sta_cpu_ms, 99)),
        "load_1m": [round(load_before, 2), round(os.getloadavg()[0], 2)],
        "dynamic_outcomes": kinds,
    }


if __name__ == "__main__":
    import json

    print(json.dumps(bench_dodge(), indent=2))
