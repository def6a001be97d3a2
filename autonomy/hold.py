"""Where the aircraft waits when the tour is done: a loiter circle near the entry.

The paper's tour ends by returning to the entry.  A fixed-wing aircraft cannot
stop there: it circles until the operator lands it.  ArduPlane's own answer at
the end of a mission (RTL) takes the aircraft out of AUTO, and with it out of
the autonomy's reach: an aircraft that appears while it circles home would
meet no dodge.  The mission therefore ends with NAV_LOITER_UNLIM at a *hold
point*, and the autonomy keeps predicting and dodging around that circle as
it does along the tour.

The circle is laid tangent to the last leg at the return point, on the side
it turns to (ArduPlane then captures it within ~5 m: measured on
:mod:`autonomy.flight` at 30 m/s, every arrival heading, both directions; a
circle centred on the return point is captured 70-130 m wide).  When neither
tangent circle keeps the margins below from the fence and every known
building, the hold is the clear circle nearest the return point.  Given the
mission's last waypoints, the hold is the first of these candidates (the
tangent circles, then the nearest clear ones, both directions) whose capture
is predicted inside the fence and clear.  Pure functions; no I/O.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np

from .errors import PlanningError
from .predict import predict_track
from .scenario import Scenario
from .world import World

DEFAULT_LOITER_RADIUS_M = 60.0  # ArduPlane's WP_LOITER_RAD default
# ArduPlane's L1 loiter flies the circle within ~2 m (measured on autonomy.flight at 30 m/s in the
# paper's wind); the capture from the return leg swings further out.  These margins cover both.
FENCE_MARGIN_M = 30.0
OBSTACLE_MARGIN_M = 20.0
SEARCH_STEP_M = 10.0
CAPTURE_CANDIDATES = 40  # fallback circles (nearest first) whose capture is predicted


@dataclass(frozen=True)
class Hold:
    center_enu_m: np.ndarray  # (3,) loiter centre, at the entry altitude
    radius_m: float  # loiter radius flown [m]
    direction: int = 1  # +1 clockwise, -1 counter-clockwise (seen from above)

    @property
    def loiter_param_m(self) -> float:
        """NAV_LOITER_UNLIM param3: the radius, negative for counter-clockwise."""
        return self.radius_m * (1 if self.direction >= 0 else -1)


def hold_is_clear(scenario: Scenario, world: World, hold: Hold) -> bool:
    """Whether ``hold``'s circle keeps the margins from the fence edge and every obstacle in ``world``."""
    c = np.asarray(hold.center_enu_m, float)
    fence_ok = bool(scenario.fence.contains_xy(c[:2])) and float(
        scenario.fence.distance_to_edge_m(c[:2])) >= hold.radius_m + FENCE_MARGIN_M
    need = hold.radius_m + scenario.planner.safety_clearance_m + OBSTACLE_MARGIN_M
    return fence_ok and float(world.clearance_m(c)) >= need


def capture_is_clear(scenario: Scenario, world: World, hold: Hold, approach_m) -> bool:
    """Whether the aircraft flying the mission's last waypoints ``approach_m`` (k >= 2, ENU m,
    ending at the return point; from the first, heading for the second, at cruise speed in the
    scenario's wind) is predicted (:func:`autonomy.predict.predict_track`, ArduPlane's L1
    guidance and waypoint acceptance) to capture ``hold`` and fly its first one and a half
    circles inside the fence and with the safety clearance from every building.  Only the
    flight after the hold became the current item is judged: the tour before it was checked
    when it was planned."""
    uav = scenario.uav
    a = np.asarray(approach_m, float).reshape(-1, 3)
    c = np.asarray(hold.center_enu_m, float)
    d = (a[1] - a[0])[:2]
    u = np.array([*(d / max(float(np.linalg.norm(d)), 1e-9)), 0.0])
    cruise = uav.cruise_speed_mps
    path_m = float(np.sum(np.linalg.norm(np.diff(np.vstack([a, c]), axis=0)[:, :2], axis=1)))
    circle_s = 2.0 * np.pi * hold.radius_m / cruise
    track = predict_track(uav, scenario.wind.velocity_enu_mps, a[0], cruise * u, cruise, np.vstack([a[1:], c]),
                          leg_origin_m=a[0], horizon_s=path_m / cruise + 1.5 * circle_s + 10.0,
                          loiter_last_radius_m=hold.loiter_param_m)
    pts = track.pos_m[np.asarray(track.index) >= len(a) - 1]
    if len(pts) == 0:
        return False  # the hold never became current within the horizon
    if not np.all(scenario.fence.contains_xy(pts[:, :2])):
        return False
    return bool(np.min(world.clearance_m(pts)) >= scenario.planner.safety_clearance_m)


def plan_hold(scenario: Scenario, world: World, near_enu_m=None, radius_m: float = DEFAULT_LOITER_RADIUS_M,
              arrival_heading_rad: float | None = None, approach_m=None) -> Hold:
    """The hold for an aircraft arriving at ``near_enu_m`` (default: the entry) on
    ``arrival_heading_rad`` (ENU, counter-clockwise from east): the tangent circle of ``radius_m``
    to its right (clockwise), else to its left, when it keeps the fence margin and the obstacle
    margin; else the clear circle nearest ``near_enu_m``, the radius shrinking towards 1.2 x the
    minimum turn radius when none fits.  Raises PlanningError when no circle fits at all.

    ``approach_m``: the mission's last waypoints (ending at ``near_enu_m``): the circle chosen
    is then the first of those (the tangent ones, then up to CAPTURE_CANDIDATES of the others,
    nearest first) whose capture is predicted clear (:func:`capture_is_clear`), and the choice
    above only when none is.  ArduPlane moves on to the hold a waypoint radius before the
    return point, and a circle near the return point is captured 70-130 m wide of it: random
    scenario 1027's hold, 25 m from the return point, was flown 27 m out of the fence."""
    candidates = hold_candidates(scenario, world, near_enu_m, radius_m, arrival_heading_rad)
    first = next(candidates, None)  # the choice without the capture check
    if first is None:
        raise PlanningError(f"no hold circle of radius >= {1.2 * scenario.uav.min_turn_radius_m:.0f} m fits inside "
                            "the fence clear of the buildings")
    if approach_m is None or len(np.asarray(approach_m).reshape(-1, 3)) < 2:
        return first
    for hold in itertools.chain((first,), candidates):
        if capture_is_clear(scenario, world, hold, approach_m):
            return hold
    return first


def hold_candidates(scenario, world, near_enu_m, radius_m, arrival_heading_rad):
    """Clear circles in the order plan_hold prefers them (lazily: the grid search only when no
    tangent circle is clear): the tangent ones, then the others nearest first, clockwise before
    counter-clockwise, at the largest radius any fits."""
    near = np.asarray(scenario.entry_enu_m if near_enu_m is None else near_enu_m, float)
    alt = float(near[2])
    if arrival_heading_rad is not None and np.isfinite(arrival_heading_rad):
        right = np.array([np.sin(arrival_heading_rad), -np.cos(arrival_heading_rad), 0.0])
        for direction in (1, -1):
            hold = Hold(np.array([near[0], near[1], alt]) + direction * radius_m * right, float(radius_m), direction)
            if hold_is_clear(scenario, world, hold):
                yield hold
    xy, ok, r = _clear_centres(scenario, world, near, radius_m)
    if xy is None:
        return
    cand = xy[ok]
    for j in np.argsort(np.linalg.norm(cand - near[:2], axis=1), kind="stable")[:CAPTURE_CANDIDATES]:
        for direction in (1, -1):
            yield Hold(np.array([cand[j][0], cand[j][1], alt]), r, direction)


def _clear_centres(scenario, world, near, radius_m):
    """(candidate centres (N, 2): ``near`` first, then a SEARCH_STEP_M grid inside the fence;
    which of them centre a clear circle; its radius) at the largest radius of radius_m,
    0.75 radius_m and 1.2 R_min that fits somewhere; (None, None, None) when none does."""
    alt = float(near[2])
    poly = scenario.fence.polygon_enu_m
    lo, hi = poly.min(axis=0), poly.max(axis=0)
    xs = np.arange(lo[0], hi[0] + SEARCH_STEP_M, SEARCH_STEP_M)
    ys = np.arange(lo[1], hi[1] + SEARCH_STEP_M, SEARCH_STEP_M)
    gx, gy = np.meshgrid(xs, ys)
    xy = np.column_stack([gx.ravel(), gy.ravel()])
    inside = scenario.fence.contains_xy(xy)
    xy = np.vstack([near[None, :2], xy[inside]])  # the preferred point itself first
    edge_m = scenario.fence.distance_to_edge_m(xy)
    clear_m = world.clearance_m(np.column_stack([xy, np.full(len(xy), alt)]))
    inside_pts = np.concatenate([[bool(scenario.fence.contains_xy(near[:2]))], np.ones(len(xy) - 1, bool)])
    r_floor = 1.2 * scenario.uav.min_turn_radius_m
    for r in sorted({float(radius_m), max(r_floor, 0.75 * radius_m), r_floor}, reverse=True):
        ok = inside_pts & (edge_m >= r + FENCE_MARGIN_M) & (
            clear_m >= r + scenario.planner.safety_clearance_m + OBSTACLE_MARGIN_M)
        if np.any(ok):
            return xy, ok, r
    return None, None, None
