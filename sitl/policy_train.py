"""Learning the arbiter's policy: rollouts, the estimated MDP, cross-entropy policy search, the learning curve.

Three stages, all on the in-process simulator (``sitl.simulate``), all
reproducible from one seed (results are collected in job order, whatever the
number of worker processes):

1. **Model.**  Rollouts of the rules with epsilon-greedy exploration (over
   the actions :func:`autonomy.mdp.shielded_actions` allows) on the training
   scenarios.  A recording wrapper around the arbiter sees every Situation it
   is asked about; the flown track and its separations say what happened
   until the next decision (collision, clearance violation, metres flown).
   Counting gives the MDP (:func:`autonomy.mdp.estimate_model`), value
   iteration the Q table.
2. **Policy search.**  The cross-entropy method over the continuous
   parameters of :data:`autonomy.mdp.PARAM_SPACE` (the table's trust
   thresholds, the Autonomy's horizons, cooldown, dodge buffer, speed factors
   and the planner's collision-risk threshold), normalised to [0, 1]: each
   iteration samples a population from a diagonal Gaussian, scores each
   candidate by the mean of :func:`score_report` over the training scenarios,
   and refits the Gaussian to the elite.  The CEM suits this problem: the
   score is noisy, non-differentiable and cheap to parallelise by candidate.
3. **Validation.**  The final parameters against the rules on validation
   scenarios never used in training.

The scenario seeds: training ``TRAIN_BASE + k``, validation ``VALID_BASE + k``
(disjoint for fewer than 4000 scenarios).
"""

from __future__ import annotations

import math
import multiprocessing as mp
from dataclasses import dataclass, field, replace

import numpy as np

from autonomy.arbiter import Action, RuleArbiter, Situation
from autonomy.mdp import (
    AUTONOMY_PARAM_NAMES,
    PARAM_SPACE,
    MdpArbiter,
    Policy,
    RewardWeights,
    Transition,
    action_reward,
    encode_state,
    estimate_model,
    policy_from_json,
    policy_from_solution,
    policy_to_json,
    shielded_actions,
    value_iteration,
)

TRAIN_BASE = 1000
VALID_BASE = 5000


@dataclass(frozen=True)
class TrainConfig:
    seed: int = 0
    # Default budget: about 12-15 min on 2 cores (a rollout is ~7 s of wall time per core).
    iterations: int = 3
    population: int = 6
    elite_fraction: float = 0.34
    n_train: int = 5
    n_validation: int = 6
    model_repeats: int = 2  # exploration rollouts per training scenario
    epsilon: float = 0.2  # exploration rate in states with a conflict or an unsafe milestone
    gamma: float = 0.95
    max_time_s: float = 600.0  # simulated seconds per rollout (a looping flight is cut off)
    workers: int = 2
    smoothing: float = 0.7  # CEM: new = smoothing * elite fit + (1 - smoothing) * old
    initial_std: float = 0.25  # in normalised units


@dataclass
class TrainResult:
    policy: Policy
    curve: list[dict] = field(default_factory=list)  # per iteration: best, mean, elite, validation score
    validation: dict = field(default_factory=dict)  # {"mdp": [...], "rules": [...]} per-scenario summaries
    n_transitions: int = 0
    n_states: int = 0


# -- scoring ---------------------------------------------------------------------------------


def score_report(r: dict) -> float:
    """Higher is better: coverage in percent, minus 1000 per collision, 100 per clearance violation,
    1 per 100 m flown, plus 20 for a completed tour."""
    return (100.0 * r["coverage_fraction"] - 1000.0 * r["collisions"] - 100.0 * r["clearance_violations"]
            - r["path_length_m"] / 100.0 + 20.0 * bool(r["completed"]))


def summary(r: dict) -> dict:
    keys = ("scenario", "coverage_fraction", "path_length_m", "collisions", "clearance_violations", "completed",
            "min_separation_m", "flight_time_s")
    out = {k: r[k] for k in keys}
    out["replans"] = dict(r["replans"])
    out["score"] = score_report(r)
    return out


FAILED_SCORE = -1000.0


def failed_summary(name: str, exc: BaseException) -> dict:
    """A run that raised (planner failure, or a bug): no coverage, scored like a collision."""
    return {"scenario": name, "coverage_fraction": 0.0, "path_length_m": 0.0, "collisions": 0,
            "clearance_violations": 0, "completed": False, "min_separation_m": math.nan, "flight_time_s": 0.0,
            "replans": {"speed": 0, "local": 0, "global": 0}, "score": FAILED_SCORE,
            "error": f"{type(exc).__name__}: {exc}"}


# -- one rollout --------------------------------------------------------------------------------


class RecordingArbiter:
    """Wraps an arbiter: records (time, state, action) of every decision; optional epsilon-greedy exploration."""

    def __init__(self, inner, epsilon: float = 0.0, rng_seed: int = 0):
        self.inner = inner
        self.name = getattr(inner, "name", "recorded")
        self.epsilon = epsilon
        self.rng = np.random.default_rng(rng_seed)
        self.now_s = math.nan
        self.records: list[tuple[float, int, Action]] = []

    def decide(self, s: Situation) -> tuple[Action, str]:
        a, why = self.inner.decide(s)
        if self.epsilon > 0 and (s.conflict or s.milestone_unsafe) and self.rng.random() < self.epsilon:
            allowed = shielded_actions(s)
            a = allowed[int(self.rng.integers(len(allowed)))]
            why = f"exploring: {a.value}"
        self.records.append((self.now_s, encode_state(s), a))
        return a, why


def _autonomy_class(params):
    from autonomy.core import Autonomy

    class RecordingAutonomy(Autonomy):
        """Tells a recording arbiter the time of each step (the Situation carries none)."""

        def __init__(self, scenario, plan, arbiter=None, params=None, _tuned=params):
            # The tuned parameters of this rollout win over what run_simulation passes.
            super().__init__(scenario, plan, arbiter, params=_tuned)
            # The recording arbiter keeps every decision it is asked for (and draws its exploration
            # for it): a speculation's copy (Autonomy._speculate) would add decisions never flown.
            self.params = replace(self.params, speculate=False)

        def step(self, now_s, vehicle, tracks=()):
            if isinstance(self.arbiter, RecordingArbiter):
                self.arbiter.now_s = now_s
            return super().step(now_s, vehicle, tracks)

    return RecordingAutonomy


def simulate(scenario, arbiter, values: dict | None, max_time_s: float, sim_seed: int):
    """Fly ``scenario`` with ``arbiter`` and the continuous parameters ``values`` (None: defaults)."""
    import sitl.simulate as sim
    from autonomy.core import AutonomyParams
    from autonomy.scenario import with_planner

    params = AutonomyParams()
    if values:
        params = replace(params, **{k: float(values[k]) for k in AUTONOMY_PARAM_NAMES if k in values})
        if "collision_risk_threshold" in values:
            scenario = with_planner(scenario, collision_risk_threshold=float(values["collision_risk_threshold"]))
    # sitl.simulate builds its Autonomy with default parameters: swap in a subclass for this run
    # (this process only; the lead is asked for a params/autonomy_factory argument to run_simulation).
    original = sim.Autonomy
    sim.Autonomy = _autonomy_class(params)
    try:
        return sim.run_simulation(scenario, arbiter=arbiter, config=sim.SimConfig(seed=sim_seed, max_time_s=max_time_s))
    finally:
        sim.Autonomy = original


def transitions_of(records, result, weights: RewardWeights = RewardWeights()) -> list[Transition]:
    """Decision records + the flown track -> transitions (runs of one (state, action) merged)."""
    if not records:
        return []
    t = np.asarray(result.times_s)
    sep = np.asarray(result.separation_m)
    pos = np.asarray(result.track_m)
    seg = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pos, axis=0), axis=1))]) if len(pos) else np.zeros(0)
    buffer_m = result.autonomy.scenario.planner.safety_clearance_m
    merged: list[list] = []  # [t_start, state, action]
    for tt, s, a in records:
        if merged and merged[-1][1] == s and merged[-1][2] is a:
            continue
        merged.append([tt, s, a])
    out = []
    coverage = float(result.report["coverage_fraction"])
    for k, (t0, s, a) in enumerate(merged):
        t1 = merged[k + 1][0] if k + 1 < len(merged) else math.inf
        win = (t > t0) & (t <= t1)
        reward = action_reward(a, weights)
        if win.any():
            i0, i1 = np.nonzero(win)[0][[0, -1]]
            reward += weights.per_metre * float(seg[i1] - seg[max(i0 - 1, 0)])
            smin = float(sep[win].min())
        else:
            smin = math.inf
        if smin < 0.0:
            nxt: int | str = "collision"
            reward += weights.collision
        elif smin < buffer_m:
            nxt = "violation"
            reward += weights.violation
        elif k + 1 < len(merged):
            nxt = merged[k + 1][1]
        else:
            nxt = "end"
            reward += weights.coverage * coverage
        out.append(Transition(int(s), a, float(reward), nxt))
    return out


def _job(job: dict) -> dict:
    """One rollout in a worker: {"scenario": seed, "arbiter": "rules"|"mdp", "policy": json|None, "values":
    dict|None, "epsilon", "rng_seed", "max_time_s", "record"} -> {"summary", "transitions"}."""
    from sitl.scenario_gen import random_scenario

    scenario = random_scenario(job["scenario"])
    if job["arbiter"] == "mdp":
        pol = policy_from_json(job["policy"])
        if job.get("values"):
            pol = replace(pol, params={**pol.params, **job["values"]})
        inner = MdpArbiter(pol)
    else:
        inner = RuleArbiter()
    arb = RecordingArbiter(inner, job.get("epsilon", 0.0), job.get("rng_seed", 0))
    try:
        res = simulate(scenario, arb, job.get("values"), job["max_time_s"], job["scenario"])
    except Exception as exc:  # noqa: BLE001 - a crashing candidate scores as a failed flight, training goes on
        return {"summary": failed_summary(scenario.name, exc), "transitions": []}
    out = {"summary": summary(res.report)}
    if job.get("record"):
        out["transitions"] = transitions_of(arb.records, res)
    return out


def run_jobs(jobs: list[dict], workers: int, progress=None) -> list[dict]:
    """Jobs in worker processes (spawn: no state shared with the parent), results in job order."""
    if workers <= 1:
        out = []
        for j in jobs:
            out.append(_job(j))
            if progress:
                progress()
        return out
    ctx = mp.get_context("spawn")
    out = []
    with ctx.Pool(workers) as pool:
        for r in pool.imap(_job, jobs, chunksize=1):
            out.append(r)
            if progress:
                progress()
    return out


# -- the cross-entropy method ----------------------------------------------------------------------

_NAMES = tuple(PARAM_SPACE)
_LO = np.array([PARAM_SPACE[k][0] for k in _NAMES])
_HI = np.array([PARAM_SPACE[k][1] for k in _NAMES])
_DEF = np.array([PARAM_SPACE[k][2] for k in _NAMES])


def to_values(u: np.ndarray) -> dict:
    x = _LO + np.clip(u, 0.0, 1.0) * (_HI - _LO)
    return {k: float(v) for k, v in zip(_NAMES, x)}


def cem_step(mean: np.ndarray, std: np.ndarray, samples: np.ndarray, scores: np.ndarray, elite_fraction: float,
             smoothing: float, min_std: float = 0.02) -> tuple[np.ndarray, np.ndarray]:
    """Refit the diagonal Gaussian to the elite (highest scores; ties by sample order)."""
    n_elite = max(1, int(round(elite_fraction * len(scores))))
    order = np.argsort(-np.asarray(scores), kind="stable")[:n_elite]
    elite = samples[order]
    new_mean = smoothing * elite.mean(axis=0) + (1 - smoothing) * mean
    new_std = smoothing * elite.std(axis=0) + (1 - smoothing) * std
    return new_mean, np.maximum(new_std, min_std)


def train(cfg: TrainConfig = TrainConfig(), progress=None, log=None) -> TrainResult:
    """The three stages of the module docstring.  ``progress(stage, done, total)``, ``log(line)``."""
    rng = np.random.default_rng(cfg.seed)
    train_ids = [TRAIN_BASE + k for k in range(cfg.n_train)]
    valid_ids = [VALID_BASE + k for k in range(cfg.n_validation)]

    def run(stage, jobs):
        done = [0]

        def tick():
            done[0] += 1
            if progress:
                progress(stage, done[0], len(jobs))

        if progress:
            progress(stage, 0, len(jobs))
        return run_jobs(jobs, cfg.workers, tick)

    # 1. the model
    jobs = [{"scenario": s, "arbiter": "rules", "epsilon": cfg.epsilon, "rng_seed": int(rng.integers(2**31)),
             "max_time_s": cfg.max_time_s, "record": True} for s in train_ids for _ in range(cfg.model_repeats)]
    rolls = run("model rollouts", jobs)
    transitions = [t for r in rolls for t in r["transitions"]]
    model = estimate_model(transitions)
    sol = value_iteration(model.P, model.R, cfg.gamma, model.shielded)
    base = policy_from_solution(model, sol, gamma=cfg.gamma)
    base_json = policy_to_json(base)
    if log:
        log(f"model: {len(transitions)} transitions over {len(model.states)} states; value iteration "
            f"{sol.iterations} iterations (residual {sol.residual:.2e})")

    # 2. the cross-entropy method
    mean = (_DEF - _LO) / (_HI - _LO)
    std = np.full(len(_NAMES), cfg.initial_std)
    curve: list[dict] = []
    best_u, best_score = mean.copy(), -math.inf
    for it in range(cfg.iterations):
        samples = np.clip(mean + std * rng.standard_normal((cfg.population, len(_NAMES))), 0.0, 1.0)
        jobs = [{"scenario": s, "arbiter": "mdp", "policy": base_json, "values": to_values(u),
                 "max_time_s": cfg.max_time_s} for u in samples for s in train_ids]
        res = run(f"search {it + 1}/{cfg.iterations}", jobs)
        sc = np.array([r["summary"]["score"] for r in res]).reshape(cfg.population, len(train_ids)).mean(axis=1)
        k = int(np.argmax(sc))
        if sc[k] > best_score:
            best_score, best_u = float(sc[k]), samples[k].copy()
        mean, std = cem_step(mean, std, samples, sc, cfg.elite_fraction, cfg.smoothing)
        curve.append({"iteration": it + 1, "best": float(sc.max()), "mean": float(sc.mean()),
                      "elite": float(np.sort(sc)[::-1][:max(1, int(round(cfg.elite_fraction * len(sc))))].mean()),
                      "best_so_far": best_score})
        if log:
            log(f"iteration {it + 1}: train score best {sc.max():.1f}, mean {sc.mean():.1f}, best so far {best_score:.1f}")

    # 3. validation of the best candidate against the rules
    values = to_values(best_u) if cfg.iterations else {k: float(v) for k, v in zip(_NAMES, _DEF)}
    vjobs = ([{"scenario": s, "arbiter": "mdp", "policy": base_json, "values": values, "max_time_s": cfg.max_time_s}
              for s in valid_ids]
             + [{"scenario": s, "arbiter": "rules", "max_time_s": cfg.max_time_s} for s in valid_ids])
    vres = run("validation", vjobs)
    n = len(valid_ids)
    validation = {"mdp": [r["summary"] for r in vres[:n]], "rules": [r["summary"] for r in vres[n:]]}
    for c in curve:
        c["validation_rules"] = float(np.mean([r["score"] for r in validation["rules"]])) if n else math.nan
    if curve:
        curve[-1]["validation_mdp"] = float(np.mean([r["score"] for r in validation["mdp"]])) if n else math.nan
    meta = {"seed": cfg.seed, "iterations": cfg.iterations, "population": cfg.population,
            "train_scenarios": [train_ids[0], train_ids[-1]] if train_ids else [],
            "validation_scenarios": [valid_ids[0], valid_ids[-1]] if valid_ids else [],
            "transitions": len(transitions), "states": int(len(model.states)), "max_time_s": cfg.max_time_s,
            "curve": curve}
    pol = replace(base, params=values, meta=meta)
    return TrainResult(pol, curve, validation, len(transitions), int(len(model.states)))


def compare(policy: Policy, n: int = 100, workers: int = 2, max_time_s: float = 600.0, base: int = VALID_BASE,
            progress=None) -> dict:
    """MDP (with the policy's parameters) vs the rules on validation scenarios base .. base + n - 1."""
    ids = [base + k for k in range(n)]
    pj = policy_to_json(policy)
    jobs = ([{"scenario": s, "arbiter": "mdp", "policy": pj, "values": dict(policy.params), "max_time_s": max_time_s}
             for s in ids] + [{"scenario": s, "arbiter": "rules", "max_time_s": max_time_s} for s in ids])
    res = run_jobs(jobs, workers, progress)
    return {"mdp": [r["summary"] for r in res[:n]], "rules": [r["summary"] for r in res[n:]]}


def table(cmp: dict) -> list[dict]:
    """Totals and means per arbiter (a run that failed to plan counts with coverage 0 and path 0)."""
    rows = []
    for name in ("rules", "mdp"):
        rs = cmp[name]
        if not rs:
            continue
        rows.append({"arbiter": name, "scenarios": len(rs), "collisions": int(sum(r["collisions"] for r in rs)),
                     "clearance_violations": int(sum(r["clearance_violations"] for r in rs)),
                     "runs_with_collision": int(sum(r["collisions"] > 0 for r in rs)),
                     "coverage_pct": 100.0 * float(np.mean([r["coverage_fraction"] for r in rs])),
                     "coverage_median_pct": 100.0 * float(np.median([r["coverage_fraction"] for r in rs])),
                     "path_length_m": float(np.mean([r["path_length_m"] for r in rs])),
                     "failed": int(sum("error" in r for r in rs)),  # no flight: the planner (or a bug) raised
                     "completed": int(sum(bool(r["completed"]) for r in rs)),
                     "score": float(np.mean([r["score"] for r in rs]))})
    return rows


def plot_curve(curve: list[dict], path) -> None:
    """The learning curve (training score per CEM iteration, validation scores) as a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4), dpi=110)
    it = [c["iteration"] for c in curve]
    ax.plot(it, [c["mean"] for c in curve], "o-", label="population mean (train)")
    ax.plot(it, [c["elite"] for c in curve], "s-", label="elite mean (train)")
    ax.plot(it, [c["best_so_far"] for c in curve], "^-", label="best so far (train)")
    if curve and "validation_rules" in curve[-1]:
        ax.axhline(curve[-1]["validation_rules"], color="grey", ls="--", label="rules (validation)")
    if curve and "validation_mdp" in curve[-1]:
        ax.plot([it[-1]], [curve[-1]["validation_mdp"]], "r*", ms=12, label="MDP, final (validation)")
    ax.set_xlabel("cross-entropy iteration")
    ax.set_ylabel("score (coverage % - penalties - path/100 m)")
    ax.set_title("Arbiter policy search")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


__all__ = ["TrainConfig", "TrainResult", "train", "compare", "table", "plot_curve", "score_report", "cem_step",
           "RecordingArbiter", "simulate", "transitions_of", "run_jobs"]
