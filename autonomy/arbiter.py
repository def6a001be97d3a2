"""The decision between the planners: what to do about the situation ahead.

``Autonomy.step`` condenses what it sees into a :class:`Situation` (the
features of the decision: time to closest approach, predicted miss distance,
obstacle kind, which dodges are feasible, milestone safety, survey left,
fence distance) and asks an arbiter for an :class:`Action`.  The arbiter only
chooses; carrying the action out (and falling back when it fails) is the
Autonomy's job, so an arbiter can never fly an infeasible dodge: dodges that
the local planner could not build are marked infeasible in the Situation, and
an arbiter choosing one anyway gets the global amendment instead.

:class:`RuleArbiter` is the rule set of the paper's overview: dodge locally
when a feasible dodge exists; amend the global path when it does not or when
a milestone becomes unsafe; return when every milestone is done.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass
from typing import Protocol


class Action(enum.Enum):
    CONTINUE = "continue"
    SLOW_DOWN = "slow_down"
    SPEED_UP = "speed_up"
    DODGE_YAW = "dodge_yaw"
    DODGE_PITCH = "dodge_pitch"
    DODGE_SPEED = "dodge_speed"  # a local dodge combined with a speed change
    GLOBAL_REPLAN = "global_replan"
    SKIP_MILESTONE = "skip_milestone"  # mark it unsafe, go to the nearest unvisited safe one
    LOITER = "loiter"
    RETURN = "return"

    @property
    def replan_kind(self) -> str | None:
        """Which flight-report counter the action increments ("speed" | "local" | "global" | None)."""
        return _KIND.get(self)


_KIND = {
    Action.SLOW_DOWN: "speed",
    Action.SPEED_UP: "speed",
    Action.DODGE_YAW: "local",
    Action.DODGE_PITCH: "local",
    Action.DODGE_SPEED: "local",
    Action.GLOBAL_REPLAN: "global",
    Action.SKIP_MILESTONE: "global",
}


@dataclass(frozen=True)
class Situation:
    """What the decision is made on (SI units)."""

    conflict: bool = False
    time_to_conflict_s: float = math.inf  # until the first predicted violation of the buffer
    time_to_closest_s: float = math.inf
    miss_distance_m: float = math.inf  # predicted minimum surface distance on the current path
    buffer_m: float = 0.0  # the safety clearance d_buff the miss distance is judged against
    obstacle_kind: str = "none"  # "none" | "static" | "dynamic"
    obstacle_tracked: bool = False  # seen by the sensor (True) or on the map (False)
    yaw_dodge_feasible: bool = False
    pitch_dodge_feasible: bool = False
    milestone_unsafe: bool = False  # the next milestone lies inside an obstacle's buffer
    milestone_risk: float = 0.0
    survey_left: float = 1.0  # share of milestones not yet visited or declared unsafe
    fence_distance_m: float = math.inf
    all_done: bool = False
    returning: bool = False


class Arbiter(Protocol):
    name: str

    def decide(self, situation: Situation) -> tuple[Action, str]:
        """The action for a situation, and a one-line reason a pilot can read."""


@dataclass(frozen=True)
class RuleArbiter:
    """The paper's rules (section III-A overview)."""

    name: str = "rules"

    def decide(self, s: Situation) -> tuple[Action, str]:
        if s.all_done and not s.returning:
            return Action.RETURN, "every milestone visited or declared unsafe: returning to the entry"
        what = f"{s.obstacle_kind} obstacle predicted {s.miss_distance_m:.1f} m from the path in {s.time_to_closest_s:.1f} s"
        if s.conflict and (s.yaw_dodge_feasible or s.pitch_dodge_feasible):
            # A feasible dodge first, even when the next milestone has become unsafe too (the
            # building that popped up on the path usually makes both true): the amendment that
            # skips the milestone is planned from the roadmap and may not exist where the
            # aircraft is, the dodge is the answer to the obstacle in front of it.
            # The local planner already chose the smaller angle change among the feasible ones.
            if s.yaw_dodge_feasible:
                return Action.DODGE_YAW, f"{what}: dodging in yaw"
            return Action.DODGE_PITCH, f"{what}: dodging in pitch"
        if s.milestone_unsafe:
            return Action.SKIP_MILESTONE, "the next milestone lies inside an obstacle's buffer: going to the nearest safe one"
        if not s.conflict:
            return Action.CONTINUE, "no conflict ahead"
        if s.obstacle_kind == "dynamic":
            # The roadmap knows nothing of moving aircraft: an amended path is no answer to one.
            # Change speed so that the encounter geometry changes, and look again next step.
            return Action.SLOW_DOWN, f"{what}, no feasible dodge yet: slowing down"
        return Action.GLOBAL_REPLAN, f"{what}, no feasible dodge: amending the global path"
