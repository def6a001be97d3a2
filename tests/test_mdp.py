"""The MDP arbiter: value iteration, the state encoding, the policy file, the arbiter's guard, training."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from autonomy.arbiter import Action, RuleArbiter, Situation
from autonomy.mdp import (
    ACTION_INDEX,
    ACTIONS,
    N_SITUATION_STATES,
    POLICY_VERSION,
    MdpArbiter,
    Policy,
    PolicyFileError,
    Transition,
    decode_state,
    describe_state,
    encode_state,
    estimate_model,
    explain_policy,
    feasible_actions,
    load_policy,
    policy_from_json,
    policy_to_json,
    value_iteration,
)

situations = st.builds(
    Situation,
    conflict=st.booleans(),
    time_to_conflict_s=st.one_of(st.just(math.inf), st.floats(0.0, 60.0)),
    time_to_closest_s=st.one_of(st.just(math.inf), st.floats(0.0, 60.0)),
    miss_distance_m=st.one_of(st.just(math.inf), st.floats(-30.0, 30.0)),
    buffer_m=st.floats(0.0, 10.0),
    obstacle_kind=st.sampled_from(("none", "static", "dynamic")),
    obstacle_tracked=st.booleans(),
    yaw_dodge_feasible=st.booleans(),
    pitch_dodge_feasible=st.booleans(),
    milestone_unsafe=st.booleans(),
    milestone_risk=st.floats(0.0, 1.0),
    survey_left=st.floats(0.0, 1.0),
    fence_distance_m=st.one_of(st.just(math.inf), st.floats(-10.0, 1000.0)),
    all_done=st.booleans(),
    returning=st.booleans(),
)


# -- value iteration -------------------------------------------------------------------


def _two_state_mdp():
    """State 0: 'stay' (reward 1, stay in 0) or 'quit' (reward 5, to the terminal 2).
    State 1: 'go' (reward 0, to 0) or 'quit' (reward 9.5, to 2).  State 2 absorbing.
    With gamma = 0.9: V(0) = max(1 / (1 - 0.9), 5) = 10 (stay); V(1) = max(0.9 * 10, 9.5) = 9.5 (quit)."""
    P = np.zeros((3, 2, 3))
    R = np.zeros((3, 2))
    P[0, 0, 0] = 1.0
    R[0, 0] = 1.0
    P[0, 1, 2] = 1.0
    R[0, 1] = 5.0
    P[1, 0, 0] = 1.0
    R[1, 0] = 0.0
    P[1, 1, 2] = 1.0
    R[1, 1] = 9.5
    allowed = np.array([[True, True], [True, True], [False, False]])
    return P, R, allowed


def test_value_iteration_solves_a_small_mdp_by_hand():
    P, R, allowed = _two_state_mdp()
    sol = value_iteration(P, R, 0.9, allowed, tol=1e-10)
    assert sol.values == pytest.approx([10.0, 9.5, 0.0], abs=1e-6)
    assert list(sol.policy) == [0, 1, -1]
    assert sol.q[0] == pytest.approx([10.0, 5.0], abs=1e-6)
    assert sol.q[1] == pytest.approx([9.0, 9.5], abs=1e-6)
    assert np.all(np.isneginf(sol.q[2]))


def test_value_iteration_respects_the_allowed_mask_and_stochastic_transitions():
    P, R, allowed = _two_state_mdp()
    allowed[0, 0] = False  # no staying in 0: V(0) = 5, and then V(1) = max(4.5, 9.5)
    sol = value_iteration(P, R, 0.9, allowed, tol=1e-10)
    assert sol.values[:2] == pytest.approx([5.0, 9.5])
    assert sol.policy[0] == 1
    # A coin flip: from 1, 'go' reaches 0 or the terminal with probability 1/2 each.
    P[1, 0] = [0.5, 0.0, 0.5]
    R[1, 1] = 0.0
    allowed[0, 0] = True
    sol = value_iteration(P, R, 0.9, allowed, tol=1e-10)
    assert sol.values[1] == pytest.approx(0.9 * 0.5 * 10.0)


def test_value_iteration_rejects_bad_input():
    P, R, allowed = _two_state_mdp()
    with pytest.raises(ValueError):
        value_iteration(P[:, :, :2], R)
    with pytest.raises(ValueError):
        value_iteration(P, R, gamma=1.0)


def test_estimate_model_counts_transitions():
    tr = [Transition(7, Action.CONTINUE, -1.0, 7), Transition(7, Action.CONTINUE, -3.0, 9),
          Transition(9, Action.DODGE_YAW, -5.0, "collision"), Transition(9, Action.GLOBAL_REPLAN, 2.0, "end")]
    m = estimate_model(tr)
    assert list(m.states) == [7, 9]
    c = ACTION_INDEX[Action.CONTINUE]
    assert m.P[0, c] == pytest.approx([0.5, 0.5, 0.0, 0.0, 0.0])
    assert m.R[0, c] == pytest.approx(-2.0)
    assert m.P[1, ACTION_INDEX[Action.DODGE_YAW], 2] == 1.0  # "collision" is the first outcome
    assert m.counts.sum() == 4 and m.allowed.sum() == 3
    sol = value_iteration(m.P, m.R, 0.9, m.allowed)
    assert ACTIONS[sol.policy[1]] is Action.GLOBAL_REPLAN


# -- the state ------------------------------------------------------------------------------


@settings(max_examples=200, deadline=None)
@given(situations)
def test_every_situation_has_a_state_that_reads_in_words(s):
    k = encode_state(s)
    assert 0 <= k < N_SITUATION_STATES
    b = decode_state(k)
    assert b[0] == int(s.conflict)
    assert b[-1] == int(s.all_done and not s.returning)
    assert describe_state(k)


def test_states_separate_what_the_decision_depends_on():
    a = Situation(conflict=True, time_to_closest_s=3.0, miss_distance_m=1.0, buffer_m=3.0, obstacle_kind="static",
                  yaw_dodge_feasible=True)
    assert encode_state(a) != encode_state(Situation(**{**a.__dict__, "yaw_dodge_feasible": False}))
    assert encode_state(a) != encode_state(Situation(**{**a.__dict__, "obstacle_kind": "dynamic"}))
    assert encode_state(a) != encode_state(Situation(**{**a.__dict__, "time_to_closest_s": 20.0}))
    assert "yaw dodge" in describe_state(encode_state(a))


# -- the policy file ---------------------------------------------------------------------------


def _policy():
    s1 = encode_state(Situation(conflict=True, time_to_closest_s=5.0, miss_distance_m=0.5, buffer_m=3.0,
                                obstacle_kind="dynamic", yaw_dodge_feasible=True))
    s2 = encode_state(Situation())
    return Policy({s1: {Action.DODGE_YAW: -1.25, Action.SLOW_DOWN: -7.5}, s2: {Action.CONTINUE: 3.0}},
                  {s1: {Action.DODGE_YAW: 12, Action.SLOW_DOWN: 4}, s2: {Action.CONTINUE: 99}},
                  {"min_visits": 3.0, "q_margin": 1.0, "horizon_s": 20.0}, 0.9, {"seed": 4})


def test_policy_file_round_trips():
    p = _policy()
    q = policy_from_json(policy_to_json(p))
    assert {s: dict(v) for s, v in q.q.items()} == {s: dict(v) for s, v in p.q.items()}
    assert {s: dict(v) for s, v in q.visits.items()} == {s: dict(v) for s, v in p.visits.items()}
    assert dict(q.params) == dict(p.params) and q.gamma == 0.9 and q.meta["seed"] == 4
    assert policy_to_json(q) == policy_to_json(p)


@pytest.mark.parametrize("mangle, words", [
    (lambda t: t[: len(t) // 2], "not valid JSON"),
    (lambda t: t.replace(f'"version": {POLICY_VERSION}', '"version": 99'), "version 99"),
    (lambda t: t.replace('"uav-survey-policy"', '"something-else"'), "not a uav-survey policy"),
    (lambda t: t.replace('"dodge_yaw": [', '"dodge_sideways": ['), "corrupt"),
    (lambda t: t.replace('"closest_s": [', '"closest_s": [1.0, '), "layout"),
    (lambda t: t.replace('"horizon_s"', '"warp_factor"'), "corrupt"),
])
def test_corrupt_or_foreign_policy_files_are_rejected_in_one_line(mangle, words):
    text = policy_to_json(_policy())
    bad = mangle(text)
    assert bad != text
    with pytest.raises(PolicyFileError) as e:
        policy_from_json(bad, source="test.json")
    msg = str(e.value)
    assert words in msg and "\n" not in msg and msg.startswith("test.json")


def test_a_missing_policy_file_is_a_policy_error(tmp_path):
    with pytest.raises(PolicyFileError, match="cannot read"):
        load_policy(tmp_path / "nope.json")
    f = tmp_path / "p.json"
    f.write_text(policy_to_json(_policy()))
    assert len(load_policy(f).q) == 2


def test_the_shipped_policy_loads_and_explains_itself():
    p = load_policy()
    assert p.q, "the shipped policy has no states"
    rows = explain_policy(p, limit=5)
    assert rows and all(r["words"] for r in rows)
    assert 0.0 <= p.gamma < 1.0


# -- the arbiter -----------------------------------------------------------------------------------


@settings(max_examples=300, deadline=None)
@given(situations)
def test_the_arbiter_never_chooses_an_infeasible_dodge(s):
    # An adversarial table: dodges (and return) look best everywhere.
    k = encode_state(s)
    q = {Action.DODGE_YAW: 1000.0, Action.DODGE_PITCH: 900.0, Action.DODGE_SPEED: 800.0, Action.RETURN: 700.0,
         Action.LOITER: 650.0, Action.CONTINUE: 0.0, Action.GLOBAL_REPLAN: 0.0}
    pol = Policy({k: q}, {k: {a: 100 for a in q}}, {"min_visits": 1.0, "q_margin": 0.0})
    for arb in (MdpArbiter(pol), MdpArbiter(load_policy())):
        a, why = arb.decide(s)
        assert a in feasible_actions(s) and why
        if a is Action.DODGE_YAW:
            assert s.yaw_dodge_feasible
        if a is Action.DODGE_PITCH:
            assert s.pitch_dodge_feasible
        if a is Action.DODGE_SPEED:
            assert s.yaw_dodge_feasible or s.pitch_dodge_feasible
    # ... and the table is used where it may be: the best feasible dodge wins.
    a, _ = MdpArbiter(pol).decide(s)
    if s.yaw_dodge_feasible:
        assert a is Action.DODGE_YAW
    elif s.pitch_dodge_feasible:
        assert a is Action.DODGE_PITCH


@settings(max_examples=200, deadline=None)
@given(situations)
def test_without_knowledge_the_arbiter_is_the_rules(s):
    a, _ = MdpArbiter(Policy({}, {})).decide(s)
    assert a is RuleArbiter().decide(s)[0]


def test_the_table_is_trusted_only_with_enough_visits_and_margin():
    s = Situation(conflict=True, time_to_closest_s=5.0, miss_distance_m=0.5, buffer_m=3.0, obstacle_kind="dynamic",
                  yaw_dodge_feasible=True)
    k = encode_state(s)
    assert RuleArbiter().decide(s)[0] is Action.DODGE_YAW

    def arb(visits, margin, slow_q):
        return MdpArbiter(Policy({k: {Action.DODGE_YAW: 0.0, Action.SLOW_DOWN: slow_q}},
                                 {k: {Action.DODGE_YAW: 50, Action.SLOW_DOWN: visits}},
                                 {"min_visits": 10.0, "q_margin": margin}))

    assert arb(50, 1.0, 5.0).decide(s)[0] is Action.SLOW_DOWN
    assert arb(5, 1.0, 5.0).decide(s)[0] is Action.DODGE_YAW  # too few visits
    assert arb(50, 10.0, 5.0).decide(s)[0] is Action.DODGE_YAW  # not enough of an advantage


# -- training ----------------------------------------------------------------------------------


def test_transitions_from_a_flown_track():
    from sitl.policy_train import transitions_of

    res = SimpleNamespace(
        times_s=np.arange(0.0, 5.0, 1.0), separation_m=np.array([50.0, 40.0, 2.0, 30.0, 40.0]),
        track_m=np.column_stack([np.arange(0.0, 50.0, 10.0), np.zeros(5), np.zeros(5)]),
        autonomy=SimpleNamespace(scenario=SimpleNamespace(planner=SimpleNamespace(safety_clearance_m=3.0))),
        report={"coverage_fraction": 0.5})
    recs = [(0.0, 1, Action.CONTINUE), (0.5, 1, Action.CONTINUE), (1.5, 2, Action.DODGE_YAW), (3.5, 3, Action.CONTINUE)]
    tr = transitions_of(recs, res)
    assert [t.state for t in tr] == [1, 2, 3]  # the repeated (1, continue) is merged
    assert tr[0].next_state == 2 and tr[0].reward == pytest.approx(-0.01 * 10.0)
    assert tr[1].next_state == "violation"  # 2 m < 3 m buffer at t = 2 s
    assert tr[2].next_state == "end" and tr[2].reward > 40.0


def test_cem_step_refits_to_the_elite():
    from sitl.policy_train import cem_step

    samples = np.array([[0.0, 0.0], [1.0, 1.0], [0.9, 0.1], [0.2, 0.8]])
    m, s = cem_step(np.full(2, 0.5), np.full(2, 0.3), samples, np.array([0.0, 3.0, 2.0, 1.0]), 0.5, 1.0)
    assert m == pytest.approx([0.95, 0.55]) and s == pytest.approx([0.05, 0.45])


@pytest.mark.slow
def test_training_is_deterministic_for_a_seed():
    from sitl.policy_train import TrainConfig, train

    cfg = TrainConfig(seed=3, iterations=1, population=2, n_train=1, n_validation=1, model_repeats=1,
                      max_time_s=40.0, workers=1)
    a = train(cfg)
    b = train(TrainConfig(**{**cfg.__dict__, "workers": 2}))
    assert policy_to_json(a.policy) == policy_to_json(b.policy)
    assert a.curve == b.curve and a.n_transitions > 0


def test_a_policy_file_that_does_not_load_is_one_line_and_exit_2(tmp_path, monkeypatch, capsys):
    """The default arbiter reads the shipped policy: a corrupt one is bad input (one line, status 2),
    never a traceback, and the daemon refuses it at start, before it connects to a vehicle."""
    import autonomy.mdp as mdp
    from daemon.cli import main

    bad = tmp_path / "policy.json"
    bad.write_text("{not json", encoding="utf-8")
    monkeypatch.setattr(mdp, "default_policy_path", lambda: bad)
    assert main(["simulate"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    errors = [line for line in err if line.startswith("uav-survey:")]
    assert len(errors) == 1 and "policy" in errors[0]
    assert not any("Traceback" in line for line in err) and all(l.startswith(("warning:", "uav-survey:")) for l in err)
    from dataclasses import replace

    from autonomy.scenario import builtin_scenario_path, load_scenario

    s = load_scenario(builtin_scenario_path("dtu-paper"))
    with pytest.raises(mdp.PolicyFileError):
        mdp.configure(s)
    # The rules need no policy file.
    assert isinstance(mdp.configure(replace(s, arbiter="rules"))[1], RuleArbiter)
