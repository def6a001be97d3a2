"""Typed planning failures.

Planners raise these; the arbiter and the daemon map each class to a response
(try another planner, mark a milestone unsafe, keep the current mission,
return). Every message is one line a pilot can read.
"""

from __future__ import annotations


class PlanningError(RuntimeError):
    """Base class of every planner failure."""


class NoSafeSamplesError(PlanningError):
    """The risk grid has no cell below the collision-risk threshold (nothing safe to survey)."""


class NoPathError(PlanningError):
    """No feasible path between two configurations (e.g. two milestones)."""

    def __init__(self, message: str, milestone_index: int | None = None):
        super().__init__(message)
        self.milestone_index = milestone_index


class StartInvalidError(PlanningError):
    """The start configuration itself is invalid (inside an obstacle, outside the fence)."""


class GoalInvalidError(PlanningError):
    """The goal configuration is invalid (inside an obstacle or its buffer, outside the fence)."""


class InfeasibleDodgeError(PlanningError):
    """No dodge manoeuvre around a conflicting obstacle fits the vehicle's limits."""


class PlanValidationError(PlanningError):
    """A produced plan broke an invariant (fence, band, clearance, turn, climb): never flown."""

    def __init__(self, message: str, violations: tuple = ()):
        super().__init__(message)
        self.violations = violations
