"""The decision process: a finite MDP over discretised Situations, solved by value iteration.

The paper (section III-D) frames the choice between a speed change, a local
dodge, a global amendment or a combination as a finite Markov decision
process whose parameters come from policy search; it gives neither the state
space nor the learned values.  This module is our design:

* **State.**  A :class:`~autonomy.arbiter.Situation` is binned into ten
  features (:data:`FEATURES`): conflict or not, time to closest approach,
  predicted miss distance against the buffer d_buff, obstacle kind (mapped
  building, tracked building, aircraft), which dodges are feasible, whether
  the next milestone is unsafe, its risk, the share of the survey left, the
  distance to the fence and whether the tour is done.  :func:`encode_state`
  maps the bins to one integer (mixed radix), :func:`describe_state` back to
  words a pilot can check.  Three absorbing outcome states follow the
  Situations: ``collision`` (surface distance < 0 before the next decision),
  ``violation`` (< d_buff) and ``end`` (the flight is over).
* **Actions.**  The ten :class:`~autonomy.arbiter.Action` values.
* **Transitions and rewards** are estimated from simulated rollouts by
  counting (state, action) -> next state (:func:`estimate_model`); the reward
  of a transition is the cost of the action (deviation and path length), the
  outcome penalties and, on ``end``, the coverage flown.
* **Solution.**  Value iteration (:func:`value_iteration`), numpy, the
  Bellman optimality update  Q(s,a) = R(s,a) + gamma * sum_s' P(s'|s,a) V(s'),
  V(s) = max_a Q(s,a)  over the actions allowed in s.
* **Policy.**  The Q table of the visited states with its visit counts and
  the continuous parameters found by policy search, a versioned JSON file
  shipped in ``autonomy/data`` (:func:`policy_to_json`, :func:`policy_from_json`).
  :class:`MdpArbiter` looks the Situation up (every reason it gives ends
  with ``[mdp state N]``, the state the decision was made in; ``uav-survey
  policy show --state N`` explains it); where the table knows too
  little (fewer than ``min_visits`` samples, or no advantage of at least
  ``q_margin`` over the rules' action) it keeps the rules' action.
* **Shield.**  Whatever the table says, :class:`MdpArbiter` chooses only
  among :func:`shielded_actions`: never a dodge the Situation marks
  infeasible, and when the current path is predicted to touch the obstacle
  (miss <= 0) never continue, and with a feasible dodge never only a speed
  change.  Training explores inside the same shield.

Pure apart from :func:`load_policy`, which reads the file it is given (or
the shipped one).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from importlib import resources
from typing import Iterable, Mapping

import numpy as np

from .arbiter import Action, RuleArbiter, Situation

POLICY_FORMAT = "uav-survey-policy"
POLICY_VERSION = 1
DEFAULT_POLICY_NAME = "policy-v1.json"

ACTIONS: tuple[Action, ...] = tuple(Action)
ACTION_INDEX = {a: k for k, a in enumerate(ACTIONS)}
DODGES = (Action.DODGE_YAW, Action.DODGE_PITCH, Action.DODGE_SPEED)


class PolicyFileError(ValueError):
    """The policy file is unreadable, corrupt or of another version (one line a pilot can read)."""


# -- the state -------------------------------------------------------------------

# (name, number of bins, words per bin).  Bin edges are below in _bins; changing either is a new version.
FEATURES: tuple[tuple[str, int, tuple[str, ...]], ...] = (
    ("conflict", 2, ("no conflict ahead", "a conflict ahead")),
    ("closest", 4, ("closest approach in < 4 s", "closest approach in 4-8 s", "closest approach in 8-15 s",
                    "closest approach in >= 15 s")),
    ("miss", 3, ("predicted to touch the obstacle", "predicted miss < half the buffer",
                 "predicted miss within the buffer")),
    ("kind", 4, ("no obstacle", "a mapped building", "a building found in flight", "an aircraft")),
    ("dodge", 4, ("no feasible dodge", "a feasible yaw dodge", "a feasible pitch dodge",
                  "feasible yaw and pitch dodges")),
    ("ms_unsafe", 2, ("next milestone safe", "next milestone inside a buffer")),
    ("risk", 2, ("milestone risk < 0.25", "milestone risk >= 0.25")),
    ("survey", 3, ("< 1/3 of the survey left", "1/3-2/3 of the survey left", "> 2/3 of the survey left")),
    ("fence", 2, ("< 60 m from the fence", ">= 60 m from the fence")),
    ("done", 2, ("milestones left", "every milestone done, not yet returning")),
)
_RADIX = np.array([n for _, n, _ in FEATURES])
_PLACE = np.concatenate([[1], np.cumprod(_RADIX[:-1])]).astype(int)
N_SITUATION_STATES = int(np.prod(_RADIX))
OUTCOMES = ("collision", "violation", "end")  # absorbing states after the Situation states
FEATURE_EDGES = {"closest_s": (4.0, 8.0, 15.0), "risk": (0.25,), "survey": (1 / 3, 2 / 3), "fence_m": (60.0,)}


def _bin(x: float, edges: tuple[float, ...]) -> int:
    k = 0
    for e in edges:
        if x >= e:
            k += 1
    return k


def _bins(s: Situation) -> tuple[int, ...]:
    conflict = bool(s.conflict)
    if conflict:
        closest = _bin(s.time_to_closest_s, FEATURE_EDGES["closest_s"])
        miss = 0 if not s.miss_distance_m > 0.0 else (1 if s.miss_distance_m < 0.5 * s.buffer_m else 2)
        kind = 3 if s.obstacle_kind == "dynamic" else (2 if s.obstacle_tracked else 1)
        dodge = int(bool(s.yaw_dodge_feasible)) + 2 * int(bool(s.pitch_dodge_feasible))
    else:  # without a conflict these features mean nothing: one bin each keeps the table small
        closest, miss, kind, dodge = 3, 2, 0, 0
    return (int(conflict), closest, miss, kind, dodge, int(bool(s.milestone_unsafe)),
            _bin(s.milestone_risk, FEATURE_EDGES["risk"]), _bin(s.survey_left, FEATURE_EDGES["survey"]),
            _bin(s.fence_distance_m, FEATURE_EDGES["fence_m"]), int(bool(s.all_done and not s.returning)))


def encode_state(s: Situation) -> int:
    """The state index of a Situation, in [0, N_SITUATION_STATES)."""
    b = _bins(s)
    return int(sum(int(p) * v for p, v in zip(_PLACE, b)))


def decode_state(index: int) -> tuple[int, ...]:
    if not 0 <= index < N_SITUATION_STATES:
        raise ValueError(f"state index {index} outside [0, {N_SITUATION_STATES})")
    return tuple(int(index // p % n) for p, n in zip(_PLACE, _RADIX))


def describe_state(index: int) -> str:
    """The state in words (only the features that matter for it)."""
    b = decode_state(index)
    words = [FEATURES[k][2][v] for k, v in enumerate(b)]
    if not b[0]:
        words = [words[0]] + words[5:]
    return ", ".join(words)


def feasible_actions(s: Situation) -> tuple[Action, ...]:
    """Actions the arbiter may choose: no dodge the Situation marks infeasible, no return with milestones left,
    no loiter (this autonomy does not fly one)."""
    out = []
    for a in ACTIONS:
        if a is Action.DODGE_YAW and not s.yaw_dodge_feasible:
            continue
        if a is Action.DODGE_PITCH and not s.pitch_dodge_feasible:
            continue
        if a is Action.DODGE_SPEED and not (s.yaw_dodge_feasible or s.pitch_dodge_feasible):
            continue
        if a is Action.RETURN and not (s.all_done and not s.returning):
            continue
        if a is Action.LOITER:
            continue
        out.append(a)
    return tuple(out)


SPEED_ONLY = (Action.CONTINUE, Action.SLOW_DOWN, Action.SPEED_UP)


def touches(s: Situation) -> bool:
    """A conflict whose predicted miss is not positive: the current path flies into the obstacle
    (a NaN miss counts as touching)."""
    return bool(s.conflict) and not (s.miss_distance_m > 0.0)


def has_feasible_dodge(s: Situation) -> bool:
    return bool(s.yaw_dodge_feasible or s.pitch_dodge_feasible)


def shield_bans(s: Situation) -> tuple[Action, ...]:
    """What the shield forbids beyond infeasible dodges: when the current path is predicted to
    touch the obstacle (miss <= 0), continue, and with a feasible dodge also a speed change alone."""
    if not touches(s):
        return ()
    return SPEED_ONLY if has_feasible_dodge(s) else (Action.CONTINUE,)


def shielded_actions(s: Situation) -> tuple[Action, ...]:
    """The shield over the table: :func:`feasible_actions` without :func:`shield_bans`.  When the
    current path is predicted to touch the obstacle (miss <= 0):

    * with a feasible dodge, neither keeping the path (continue) nor only changing speed
      (slow down, speed up) is allowed: a dodge, a dodge with a speed change, an amendment or
      skipping the milestone;
    * without one, continue is not allowed (the rules amend, or change speed for an aircraft).

    Never empty: GLOBAL_REPLAN and SKIP_MILESTONE are always feasible."""
    banned = shield_bans(s)
    return tuple(a for a in feasible_actions(s) if a not in banned)


def shield_fallback(s: Situation) -> Action:
    """What the shield puts in place of a forbidden action: the feasible dodge (yaw first, as the
    rules), else the global amendment."""
    if s.yaw_dodge_feasible:
        return Action.DODGE_YAW
    if s.pitch_dodge_feasible:
        return Action.DODGE_PITCH
    return Action.GLOBAL_REPLAN


def state_bans(index: int) -> tuple[Action, ...]:
    """:func:`shield_bans` of a state, by its bins (the bans are a function of the state, so a
    table entry is either always allowed in a state or never)."""
    conflict, _closest, miss, _kind, dodge, *_rest = decode_state(index)
    s = Situation(conflict=bool(conflict), miss_distance_m=(-1.0, 1.0, 2.0)[miss], buffer_m=3.0,
                  yaw_dodge_feasible=bool(dodge & 1), pitch_dodge_feasible=bool(dodge & 2))
    return shield_bans(s)


# -- value iteration ----------------------------------------------------------------


@dataclass(frozen=True)
class Solution:
    values: np.ndarray  # (S,) V*(s)
    q: np.ndarray  # (S, A) Q*(s, a); -inf where the action is not allowed
    policy: np.ndarray  # (S,) argmax action index, -1 where no action is allowed (absorbing)
    iterations: int
    residual: float  # max |V_k - V_{k-1}| at the end


def value_iteration(P: np.ndarray, R: np.ndarray, gamma: float = 0.95, allowed: np.ndarray | None = None,
                    tol: float = 1e-8, max_iterations: int = 10_000) -> Solution:
    """Solve a finite MDP by value iteration.

    P: (S, A, S) transition probabilities (rows of allowed actions sum to 1);
    R: (S, A) expected reward of taking a in s; gamma in [0, 1);
    allowed: (S, A) bool, default all.  States without an allowed action are absorbing with V = 0.
    Stops when the sup-norm change of V is below ``tol * (1 - gamma) / (2 gamma)`` (the greedy
    policy is then within ``tol`` of optimal) or after ``max_iterations``.
    """
    P = np.asarray(P, float)
    R = np.asarray(R, float)
    S, A = R.shape
    if P.shape != (S, A, S):
        raise ValueError(f"P has shape {P.shape}, expected {(S, A, S)}")
    if not 0.0 <= gamma < 1.0:
        raise ValueError(f"gamma must be in [0, 1), got {gamma}")
    allowed = np.ones((S, A), bool) if allowed is None else np.asarray(allowed, bool)
    absorbing = ~allowed.any(axis=1)
    V = np.zeros(S)
    stop = tol * (1.0 - gamma) / (2.0 * gamma) if gamma > 0 else tol
    residual = math.inf
    k = 0
    Q = np.full((S, A), -np.inf)
    for k in range(1, max_iterations + 1):
        Q = np.where(allowed, R + gamma * (P @ V), -np.inf)
        V_new = np.where(absorbing, 0.0, Q.max(axis=1, initial=-np.inf))
        V_new = np.where(np.isfinite(V_new), V_new, 0.0)
        residual = float(np.max(np.abs(V_new - V))) if S else 0.0
        V = V_new
        if residual < stop:
            break
    Q = np.where(allowed, R + gamma * (P @ V), -np.inf)
    pol = np.where(absorbing, -1, np.argmax(np.where(allowed, Q, -np.inf), axis=1))
    return Solution(V, Q, pol, k, residual)


# -- the model from rollouts -------------------------------------------------------------


@dataclass(frozen=True)
class Transition:
    """One decision of a rollout: state index, action, reward until the next decision, next state
    (a Situation state index, or one of OUTCOMES)."""

    state: int
    action: Action
    reward: float
    next_state: int | str


@dataclass(frozen=True)
class RewardWeights:
    """Rewards (dimensionless points; 1 point = 1% of the fence covered)."""

    collision: float = -1000.0
    violation: float = -100.0
    per_metre: float = -0.01  # path length flown until the next decision
    local: float = -1.0  # a dodge spliced in: deviation from the planned path
    global_: float = -3.0  # an amendment: the tour reordered / re-routed
    speed: float = -0.2
    skip: float = -5.0  # a milestone given up: coverage lost
    coverage: float = 100.0  # on "end", times the covered fraction


def action_reward(action: Action, w: RewardWeights = RewardWeights()) -> float:
    """The deviation cost of choosing an action (the outcome terms come from the rollout)."""
    if action is Action.SKIP_MILESTONE:
        return w.skip + w.global_
    kind = action.replan_kind
    return {"local": w.local, "global": w.global_, "speed": w.speed}.get(kind, 0.0)


@dataclass(frozen=True)
class MdpModel:
    """The estimated MDP over the visited states (compact indices), plus the three outcomes."""

    states: np.ndarray  # (n,) Situation state index of each compact state
    counts: np.ndarray  # (n + 3, A) visits of (s, a)
    P: np.ndarray  # (n + 3, A, n + 3)
    R: np.ndarray  # (n + 3, A)

    @property
    def allowed(self) -> np.ndarray:
        return self.counts > 0

    @property
    def shielded(self) -> np.ndarray:
        """``allowed`` without what the shield bans (:func:`state_bans`): what value iteration may choose."""
        mask = self.allowed.copy()
        for k, s in enumerate(self.states):
            for a in state_bans(int(s)):
                mask[k, ACTION_INDEX[a]] = False
        return mask


def estimate_model(transitions: Iterable[Transition]) -> MdpModel:
    """Transition probabilities and expected rewards by counting (maximum likelihood)."""
    tr = list(transitions)
    visited = sorted({t.state for t in tr} | {t.next_state for t in tr if isinstance(t.next_state, int)})
    idx = {s: k for k, s in enumerate(visited)}
    n = len(visited)
    for k, o in enumerate(OUTCOMES):
        idx[o] = n + k
    S, A = n + len(OUTCOMES), len(ACTIONS)
    counts = np.zeros((S, A))
    nxt = np.zeros((S, A, S))
    rew = np.zeros((S, A))
    for t in tr:
        s, a = idx[t.state], ACTION_INDEX[t.action]
        counts[s, a] += 1
        nxt[s, a, idx[t.next_state]] += 1
        rew[s, a] += t.reward
    with np.errstate(invalid="ignore", divide="ignore"):
        P = np.where(counts[..., None] > 0, nxt / np.maximum(counts, 1)[..., None], 0.0)
        R = np.where(counts > 0, rew / np.maximum(counts, 1), 0.0)
    return MdpModel(np.array(visited, int), counts, P, R)


# -- the policy file -----------------------------------------------------------------------

# Continuous parameters searched by the cross-entropy method: name -> (low, high, default).
PARAM_SPACE: dict[str, tuple[float, float, float]] = {
    "min_visits": (1.0, 30.0, 5.0),  # the table is trusted in a state-action with this many samples
    "q_margin": (0.0, 20.0, 2.0),  # and only when it beats the rules' action by this many points
    "horizon_s": (15.0, 40.0, 25.0),  # AutonomyParams
    "dynamic_horizon_s": (6.0, 20.0, 12.0),
    "cooldown_s": (0.5, 3.0, 1.0),
    "dodge_buffer_extra_m": (0.5, 6.0, 2.0),
    "slow_factor": (0.6, 0.95, 0.75),
    "fast_factor": (1.02, 1.3, 1.15),
    "collision_risk_threshold": (0.2, 0.8, 0.5),  # the scenario's planner.collision_risk_threshold
}
AUTONOMY_PARAM_NAMES = ("horizon_s", "dynamic_horizon_s", "cooldown_s", "dodge_buffer_extra_m", "slow_factor",
                        "fast_factor")


@dataclass(frozen=True, eq=False)
class Policy:
    """A solved MDP as the arbiter reads it: per visited state the Q value and visits of each action."""

    q: Mapping[int, Mapping[Action, float]]
    visits: Mapping[int, Mapping[Action, int]]
    params: Mapping[str, float] = field(default_factory=lambda: {k: v[2] for k, v in PARAM_SPACE.items()})
    gamma: float = 0.95
    meta: Mapping[str, object] = field(default_factory=dict)

    def param(self, name: str) -> float:
        return float(self.params.get(name, PARAM_SPACE[name][2]))

    def best(self, state: int, allowed: Iterable[Action] | None = None,
             min_visits: float | None = None) -> tuple[Action, float] | None:
        """The best action of the table in ``state`` among ``allowed`` with enough visits, and its value."""
        q = self.q.get(state)
        if not q:
            return None
        nv = self.visits.get(state, {})
        mv = self.param("min_visits") if min_visits is None else min_visits
        ok = set(allowed) if allowed is not None else set(q)
        cand = [(v, a) for a, v in q.items() if a in ok and nv.get(a, 0) >= mv]
        if not cand:
            return None
        v, a = max(cand, key=lambda x: (x[0], -ACTION_INDEX[x[1]]))
        return a, v


def policy_from_solution(model: MdpModel, sol: Solution, params: Mapping[str, float] | None = None,
                         gamma: float = 0.95, meta: Mapping[str, object] | None = None) -> Policy:
    q: dict[int, dict[Action, float]] = {}
    visits: dict[int, dict[Action, int]] = {}
    for k, s in enumerate(model.states):
        acts = np.nonzero(model.counts[k] > 0)[0]
        if len(acts) == 0:
            continue
        q[int(s)] = {ACTIONS[a]: float(sol.q[k, a]) for a in acts}
        visits[int(s)] = {ACTIONS[a]: int(model.counts[k, a]) for a in acts}
    p = dict(params) if params is not None else {k: v[2] for k, v in PARAM_SPACE.items()}
    return Policy(q, visits, p, gamma, dict(meta or {}))


def _layout() -> dict:
    return {"features": [[n, k] for n, k, _ in FEATURES], "edges": {k: list(v) for k, v in FEATURE_EDGES.items()},
            "actions": [a.value for a in ACTIONS]}


def policy_to_json(policy: Policy) -> str:
    """The policy file's text (compact: one line per state)."""
    states = {}
    for s in sorted(policy.q):
        states[str(s)] = {a.value: [round(v, 3), int(policy.visits.get(s, {}).get(a, 0))]
                          for a, v in sorted(policy.q[s].items(), key=lambda x: ACTION_INDEX[x[0]])}
    doc = {"format": POLICY_FORMAT, "version": POLICY_VERSION, "layout": _layout(), "gamma": policy.gamma,
           "params": {k: round(float(v), 6) for k, v in policy.params.items()}, "meta": policy.meta}
    head = json.dumps(doc, indent=1, sort_keys=True)[:-2]
    body = ",\n".join(f"  {json.dumps(k)}: {json.dumps(v, sort_keys=True)}" for k, v in states.items())
    return head + ',\n "states": {\n' + body + "\n }\n}\n"


def policy_from_json(text: str, source: str = "policy file") -> Policy:
    """Parse a policy file; PolicyFileError (one line) when it is corrupt or of another version/layout."""
    try:
        doc = json.loads(text)
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise PolicyFileError(f"{source}: not valid JSON ({exc.msg} at line {exc.lineno})") from None
    if not isinstance(doc, dict) or doc.get("format") != POLICY_FORMAT:
        raise PolicyFileError(f"{source}: not a uav-survey policy file (format {doc.get('format') if isinstance(doc, dict) else None!r})")
    if doc.get("version") != POLICY_VERSION:
        raise PolicyFileError(f"{source}: policy version {doc.get('version')!r}, this software reads version {POLICY_VERSION}: retrain with `uav-survey policy train`")
    if doc.get("layout") != _layout():
        raise PolicyFileError(f"{source}: the state layout (features, bin edges, actions) differs from this software's: retrain with `uav-survey policy train`")
    try:
        gamma = float(doc["gamma"])
        params = {str(k): float(v) for k, v in doc["params"].items()}
        unknown = set(params) - set(PARAM_SPACE)
        if unknown:
            raise ValueError(f"unknown parameter {sorted(unknown)[0]!r}")
        q: dict[int, dict[Action, float]] = {}
        visits: dict[int, dict[Action, int]] = {}
        for ks, acts in doc["states"].items():
            s = int(ks)
            decode_state(s)
            q[s] = {}
            visits[s] = {}
            for av, (v, n) in acts.items():
                a = Action(av)
                v = float(v)
                if not math.isfinite(v) or int(n) < 0:
                    raise ValueError(f"state {s}, action {av}: value {v}, visits {n}")
                q[s][a] = v
                visits[s][a] = int(n)
        meta = doc.get("meta", {})
        if not 0.0 <= gamma < 1.0:
            raise ValueError(f"gamma {gamma} outside [0, 1)")
    except (KeyError, TypeError, ValueError, AttributeError) as exc:
        raise PolicyFileError(f"{source}: corrupt policy ({type(exc).__name__}: {exc})") from None
    return Policy(q, visits, params, gamma, meta if isinstance(meta, dict) else {})


def default_policy_path():
    """The policy shipped inside the package (a Traversable)."""
    return resources.files("autonomy") / "data" / DEFAULT_POLICY_NAME


def load_policy(path=None) -> Policy:
    """Read and parse a policy file (default: the shipped one)."""
    p = default_policy_path() if path is None else path
    try:
        text = p.read_text(encoding="utf-8") if hasattr(p, "read_text") else open(p, encoding="utf-8").read()
    except (OSError, UnicodeDecodeError) as exc:
        raise PolicyFileError(f"{p}: cannot read the policy file ({exc.__class__.__name__}: {exc})") from None
    return policy_from_json(text, source=str(p))


# -- the arbiter ---------------------------------------------------------------------------

_WORDS = {
    Action.CONTINUE: "keep flying the mission",
    Action.SLOW_DOWN: "slow down",
    Action.SPEED_UP: "speed up",
    Action.DODGE_YAW: "dodge in yaw",
    Action.DODGE_PITCH: "dodge in pitch",
    Action.DODGE_SPEED: "dodge with a speed change",
    Action.GLOBAL_REPLAN: "amend the global path",
    Action.SKIP_MILESTONE: "give up the next milestone, go to the nearest safe one",
    Action.LOITER: "loiter",
    Action.RETURN: "return to the entry",
}


def action_words(a: Action) -> str:
    return _WORDS[a]


@dataclass(frozen=True, eq=False)
class MdpArbiter:
    """The learned policy with the rules as fallback (see the module docstring)."""

    policy: Policy
    name: str = "mdp"
    rules: RuleArbiter = field(default_factory=RuleArbiter)

    @classmethod
    def default(cls) -> "MdpArbiter":
        return cls(load_policy())

    def decide(self, s: Situation) -> tuple[Action, str]:
        rule_a, rule_reason = self.rules.decide(s)
        allowed = shielded_actions(s)
        if rule_a not in allowed:  # cannot happen with RuleArbiter; kept so a changed rule set stays safe
            rule_a = shield_fallback(s)
            rule_reason += f" (that action is not allowed by the shield: {action_words(rule_a)} instead)"
        state = encode_state(s)
        tag = f" [mdp state {state}]"  # the decision's state, for the flight report and the events
        best = self.policy.best(state, allowed)
        if best is None or best[0] is rule_a:
            return rule_a, rule_reason + tag
        a, v = best
        rule_v = self.policy.q.get(state, {}).get(rule_a)
        rule_known = rule_v is not None and self.policy.visits.get(state, {}).get(rule_a, 0) >= self.policy.param("min_visits")
        if rule_known and v < rule_v + self.policy.param("q_margin"):
            return rule_a, rule_reason + tag
        vs = f"{rule_v:.1f}" if rule_v is not None else "unknown"
        return a, (f"{describe_state(state)}: {action_words(a)} (policy value {v:.1f}, the rules' {rule_a.value} {vs})"
                   + tag)


def explain_policy(policy: Policy, min_visits: float | None = None, limit: int | None = None) -> list[dict]:
    """State -> best action, value, visits, the rules' action there; the most visited states first."""
    rows = []
    for s, q in policy.q.items():
        b = policy.best(s, None, min_visits)
        n = sum(policy.visits.get(s, {}).values())
        rows.append({"state": s, "words": describe_state(s), "best": b[0] if b else None,
                     "value": b[1] if b else max(q.values()), "visits": n,
                     "actions": {a: (v, policy.visits.get(s, {}).get(a, 0)) for a, v in q.items()}})
    rows.sort(key=lambda r: (-r["visits"], r["state"]))
    return rows[:limit] if limit else rows


# -- wiring into the Autonomy ------------------------------------------------------------------


def policy_autonomy_params(policy: Policy, base=None):
    """The Autonomy's parameters with the policy's searched values (``horizon_s`` ... ``fast_factor``)."""
    from dataclasses import replace

    from .core import AutonomyParams

    base = AutonomyParams() if base is None else base
    return replace(base, **{k: policy.param(k) for k in AUTONOMY_PARAM_NAMES})


def configure(scenario, policy: Policy | None = None, tune_planner: bool = True):
    """(scenario, arbiter, AutonomyParams) for ``scenario.arbiter``: the rules with the defaults, or the MDP with
    the policy's parameters (and, with ``tune_planner``, its collision-risk threshold in the scenario the global
    plan is made from, unless the operator set ``planner.collision_risk_threshold`` over the file: ``--set``
    is an explicit choice, the sweep's among them)."""
    from .core import AutonomyParams
    from .scenario import with_planner

    if scenario.arbiter == "rules":
        return scenario, RuleArbiter(), AutonomyParams()
    pol = load_policy() if policy is None else policy
    if tune_planner and "planner.collision_risk_threshold" not in scenario.set_keys:
        scenario = with_planner(scenario, collision_risk_threshold=pol.param("collision_risk_threshold"))
    return scenario, MdpArbiter(pol), policy_autonomy_params(pol)
