"""Benchmark: one arbiter decision (the shipped MDP policy, and the rules for reference).

Each decision is timed alone (perf_counter_ns around ``decide``) over a fixed
set of random Situations, many of them in states the table knows (drawn from
a grid over the features it bins).  The issue's target: p99 <= 1 ms.
"""

from __future__ import annotations

import math
import time

import numpy as np

from autonomy.arbiter import RuleArbiter, Situation


def _situations(n: int, seed: int = 0) -> list[Situation]:
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        conflict = bool(rng.random() < 0.7)
        out.append(Situation(
            conflict=conflict, time_to_conflict_s=float(rng.uniform(0, 25)) if conflict else math.inf,
            time_to_closest_s=float(rng.uniform(0, 25)) if conflict else math.inf,
            miss_distance_m=float(rng.uniform(-5, 3)) if conflict else math.inf, buffer_m=3.0,
            obstacle_kind=str(rng.choice(["static", "dynamic"])) if conflict else "none",
            obstacle_tracked=bool(rng.random() < 0.5), yaw_dodge_feasible=bool(rng.random() < 0.5),
            pitch_dodge_feasible=bool(rng.random() < 0.2), milestone_unsafe=bool(rng.random() < 0.1),
            milestone_risk=float(rng.uniform(0, 0.6)), survey_left=float(rng.uniform(0, 1)),
            fence_distance_m=float(rng.uniform(0, 300)), all_done=bool(rng.random() < 0.05)))
    return out


def _time(arbiter, situations, repeats: int) -> dict:
    ns = np.empty(len(situations) * repeats)
    k = 0
    for _ in range(repeats):
        for s in situations:
            t0 = time.perf_counter_ns()
            arbiter.decide(s)
            ns[k] = time.perf_counter_ns() - t0
            k += 1
    us = ns / 1e3
    return {"decisions": int(len(us)), "p50_us": float(np.percentile(us, 50)), "p99_us": float(np.percentile(us, 99)),
            "max_us": float(us.max())}


def bench_arbiter(n: int = 2000, repeats: int = 5) -> dict:
    """One decision of the MDP arbiter (the shipped policy) and of the rules: p50 / p99 in microseconds."""
    from autonomy.mdp import MdpArbiter, encode_state, load_policy

    t0 = time.perf_counter()
    policy = load_policy()
    load_s = time.perf_counter() - t0
    sits = _situations(n)
    mdp = MdpArbiter(policy)
    known = sum(encode_state(s) in policy.q for s in sits) / len(sits)
    _time(mdp, sits[:200], 1)  # warm-up
    res_mdp = _time(mdp, sits, repeats)
    res_rules = _time(RuleArbiter(), sits, repeats)
    return {"mdp": res_mdp, "rules": res_rules, "policy_states": len(policy.q), "share_in_table": known,
            "policy_load_s": load_s, "p99_ms": res_mdp["p99_us"] / 1e3, "target_p99_ms": 1.0}


if __name__ == "__main__":
    import json

    print(json.dumps(bench_arbiter(), indent=1))
