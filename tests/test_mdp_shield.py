"""The shield over the MDP table: what the arbiter may never choose, whatever the table says."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from autonomy.arbiter import Action, RuleArbiter, Situation
from autonomy.mdp import (
    ACTION_INDEX,
    ACTIONS,
    N_SITUATION_STATES,
    SPEED_ONLY,
    MdpArbiter,
    Policy,
    Transition,
    encode_state,
    estimate_model,
    feasible_actions,
    load_policy,
    shielded_actions,
    shield_bans,
    state_bans,
    value_iteration,
)

situations = st.builds(
    Situation,
    conflict=st.booleans(),
    time_to_conflict_s=st.one_of(st.just(math.inf), st.floats(0.0, 60.0)),
    time_to_closest_s=st.one_of(st.just(math.inf), st.floats(0.0, 60.0)),
    miss_distance_m=st.one_of(st.just(math.inf), st.just(0.0), st.just(math.nan), st.floats(-30.0, 30.0)),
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


def _adversarial(s: Situation, favourite: Action | None = None) -> MdpArbiter:
    """A table that knows the state well and values every action, ``favourite`` (or each forbidden one) highest."""
    k = encode_state(s)
    q = {a: -float(ACTION_INDEX[a]) for a in ACTIONS}
    if favourite is not None:
        q[favourite] = 1e6
    return MdpArbiter(Policy({k: q}, {k: {a: 1000 for a in ACTIONS}}, {"min_visits": 1.0, "q_margin": 0.0}))


def _check(s: Situation, a: Action) -> None:
    assert a in feasible_actions(s)
    if a is Action.DODGE_YAW:
        assert s.yaw_dodge_feasible
    if a is Action.DODGE_PITCH:
        assert s.pitch_dodge_feasible
    if a is Action.DODGE_SPEED:
        assert s.yaw_dodge_feasible or s.pitch_dodge_feasible
    touching = s.conflict and not s.miss_distance_m > 0.0
    if touching:
        assert a is not Action.CONTINUE
        if s.yaw_dodge_feasible or s.pitch_dodge_feasible:
            assert a not in SPEED_ONLY


@settings(max_examples=300, deadline=None)
@given(situations, st.sampled_from(ACTIONS))
def test_whatever_the_table_prefers_the_arbiter_stays_inside_the_shield(s, favourite):
    for arb in (_adversarial(s, favourite), MdpArbiter(load_policy()), MdpArbiter(Policy({}, {}))):
        a, why = arb.decide(s)
        assert why
        _check(s, a)
        assert a in shielded_actions(s)


@pytest.mark.parametrize("miss", [-4.0, -0.1, 0.0, math.nan])
@pytest.mark.parametrize("kind", ["static", "dynamic"])
@pytest.mark.parametrize("yaw, pitch", [(True, False), (False, True), (True, True)])
@pytest.mark.parametrize("favourite", SPEED_ONLY)
def test_a_touching_conflict_with_a_feasible_dodge_is_never_met_by_continue_or_a_speed_change(miss, kind, yaw, pitch,
                                                                                            favourite):
    s = Situation(conflict=True, time_to_closest_s=6.0, miss_distance_m=miss, buffer_m=3.0, obstacle_kind=kind,
                  obstacle_tracked=kind == "dynamic", yaw_dodge_feasible=yaw, pitch_dodge_feasible=pitch)
    a, why = _adversarial(s, favourite).decide(s)
    assert a not in SPEED_ONLY, why
    assert a in (Action.DODGE_YAW, Action.DODGE_PITCH, Action.DODGE_SPEED, Action.GLOBAL_REPLAN,
                 Action.SKIP_MILESTONE)
    assert a is not Action.DODGE_YAW or yaw
    assert a is not Action.DODGE_PITCH or pitch


def test_the_shield_leaves_the_table_free_where_the_path_clears_the_obstacle():
    # Miss inside the buffer but positive: a speed change is the table's call.
    s = Situation(conflict=True, time_to_closest_s=6.0, miss_distance_m=1.0, buffer_m=3.0, obstacle_kind="dynamic",
                  obstacle_tracked=True, yaw_dodge_feasible=True)
    assert _adversarial(s, Action.SLOW_DOWN).decide(s)[0] is Action.SLOW_DOWN
    # Touching without a feasible dodge: a speed change is allowed (the rules' answer to an aircraft), continue is not.
    t = Situation(conflict=True, time_to_closest_s=6.0, miss_distance_m=-1.0, buffer_m=3.0, obstacle_kind="dynamic",
                  obstacle_tracked=True)
    assert _adversarial(t, Action.SLOW_DOWN).decide(t)[0] is Action.SLOW_DOWN
    assert _adversarial(t, Action.CONTINUE).decide(t)[0] is not Action.CONTINUE
    assert Action.CONTINUE in shielded_actions(Situation())


@settings(max_examples=200, deadline=None)
@given(situations)
def test_the_rules_always_pass_the_shield(s):
    assert RuleArbiter().decide(s)[0] in shielded_actions(s)


@settings(max_examples=300, deadline=None)
@given(situations)
def test_the_shield_is_a_function_of_the_state(s):
    assert set(shield_bans(s)) == set(state_bans(encode_state(s)))
    assert set(shielded_actions(s)) == set(feasible_actions(s)) - set(shield_bans(s))


def test_every_state_keeps_an_allowed_action():
    for k in range(N_SITUATION_STATES):
        assert {Action.GLOBAL_REPLAN, Action.SKIP_MILESTONE}.isdisjoint(state_bans(k))


def test_value_iteration_never_picks_a_shielded_action_even_when_it_looks_best():
    s = Situation(conflict=True, time_to_closest_s=6.0, miss_distance_m=-2.0, buffer_m=3.0, obstacle_kind="static",
                  yaw_dodge_feasible=True)
    k = encode_state(s)
    # In the rollouts 'continue' happened to end well and the dodge happened to end badly.
    tr = [Transition(k, Action.CONTINUE, 50.0, "end"), Transition(k, Action.DODGE_YAW, -100.0, "violation")]
    m = estimate_model(tr)
    assert m.allowed[0, ACTION_INDEX[Action.CONTINUE]] and not m.shielded[0, ACTION_INDEX[Action.CONTINUE]]
    sol = value_iteration(m.P, m.R, 0.9, m.shielded)
    assert ACTIONS[sol.policy[0]] is Action.DODGE_YAW
    assert np.isneginf(sol.q[0, ACTION_INDEX[Action.CONTINUE]])


def test_exploration_in_training_stays_inside_the_shield():
    from sitl.policy_train import RecordingArbiter

    s = Situation(conflict=True, time_to_closest_s=3.0, miss_distance_m=-1.0, buffer_m=3.0, obstacle_kind="static",
                  yaw_dodge_feasible=True)
    arb = RecordingArbiter(RuleArbiter(), epsilon=1.0, rng_seed=1)
    seen = {arb.decide(s)[0] for _ in range(300)}
    assert seen <= set(shielded_actions(s)) and not seen & set(SPEED_ONLY)
    assert len(seen) > 2


# -- the decision carries its state ------------------------------------------------------------------------


@settings(max_examples=100, deadline=None)
@given(situations)
def test_every_reason_names_the_state_of_the_decision(s):
    for arb in (MdpArbiter(load_policy()), _adversarial(s, Action.SLOW_DOWN)):
        _, why = arb.decide(s)
        assert why.endswith(f"[mdp state {encode_state(s)}]")


def test_policy_show_explains_one_state(capsys):
    from daemon.cli import main

    s = Situation(conflict=True, time_to_closest_s=5.0, miss_distance_m=-1.0, buffer_m=3.0, obstacle_kind="static",
                  yaw_dodge_feasible=True)
    assert main(["policy", "show", "--state", str(encode_state(s))]) == 0
    out = " ".join(capsys.readouterr().out.split())  # rich wraps lines
    assert "predicted to touch the obstacle" in out and "the shield forbids: keep flying the mission" in out
    assert main(["policy", "show", "--state", "-1"]) == 2


# -- the default --------------------------------------------------------------------------------------------


def test_the_mdp_is_the_default_arbiter_and_the_rules_stay_available():
    from autonomy.mdp import configure
    from autonomy.scenario import builtin_scenario_path, load_scenario

    sc = load_scenario(builtin_scenario_path())
    assert sc.arbiter == "mdp"
    tuned, arb, params = configure(sc)
    pol = load_policy()
    assert isinstance(arb, MdpArbiter) and params.horizon_s == pol.param("horizon_s")
    assert tuned.planner.collision_risk_threshold == pytest.approx(pol.param("collision_risk_threshold"))
    rules = load_scenario(builtin_scenario_path(), overrides={"arbiter": "rules"})
    _, arb, _ = configure(rules)
    assert isinstance(arb, RuleArbiter)


def test_a_threshold_the_operator_sets_is_not_replaced_by_the_policys():
    """``--set planner.collision_risk_threshold=X`` (and the sweep's values) is an explicit choice:
    the MDP plans with X, and tunes only a threshold the file alone gives; other keys set do not
    stop the tuning."""
    from autonomy.mdp import configure
    from autonomy.scenario import builtin_scenario_path, load_scenario

    pol = load_policy()
    for x in (0.2, 0.5, 0.8):
        sc = load_scenario(builtin_scenario_path(), overrides={"planner.collision_risk_threshold": x})
        assert "planner.collision_risk_threshold" in sc.set_keys
        tuned, arb, params = configure(sc)
        assert isinstance(arb, MdpArbiter) and tuned.planner.collision_risk_threshold == pytest.approx(x)
        assert params.horizon_s == pol.param("horizon_s")  # the policy's other parameters still apply
    other = load_scenario(builtin_scenario_path(), overrides={"planner.seed": 3})
    assert configure(other)[0].planner.collision_risk_threshold == pytest.approx(pol.param("collision_risk_threshold"))
