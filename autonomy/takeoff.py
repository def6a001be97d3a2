"""The take-off climb-out, checked against the known buildings before the aircraft is armed.

NAV_TAKEOFF is the one part of the mission the autonomy cannot reshape in flight:
ArduPlane holds the runway heading until the take-off altitude (the entry's,
180 m in the paper's scenario: about 740 m of ground roll and climb, 26 s), and a
mission change before it completes would skip it (``Autonomy.step`` breaks it off
only for an obstacle met in the climb).  So the climb-out is flown beforehand with the same model the
simulator and the emulator fly (:mod:`autonomy.flight`: the ground roll, the
rotation, the climb at NAV_TAKEOFF's minimum pitch, in the estimated wind)
from the take-off point along the heading the aircraft stands on, and its
clearance from every known building is measured; a climb-out that passes a
building closer than ``planner.safety_clearance_m`` plus ``margin_m`` is
refused (:class:`TakeoffBlockedError`) and the aircraft is not armed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .errors import PlanningError
from .flight import MAV_CMD_NAV_TAKEOFF, MAV_CMD_NAV_WAYPOINT, AutoNavigator, FlightMode, NavItem, PlaneModel
from .predict import wind_from_vector
from .scenario import Scenario
from .world import World

TAKEOFF_PITCH_DEG = 15.0  # NAV_TAKEOFF param1 of the mission (autonomy.mission) and the simulator
CLIMB_OUT_MARGIN_M = 10.0  # beyond the planning clearance: the model is not the aircraft


class TakeoffBlockedError(PlanningError):
    """The take-off climb-out along the aircraft's heading passes a known building too closely.

    ``key`` names the refusal without its measured numbers (which move with the wind estimate):
    an operator is told again only when it changes."""

    def __init__(self, message: str, key: tuple = ()):
        super().__init__(message)
        self.key = key


@dataclass(frozen=True)
class ClimbOut:
    heading_rad: float  # ENU yaw of the take-off run [rad] (0 = east, counter-clockwise)
    track_m: np.ndarray  # (N, 3) ENU positions from the take-off point until NAV_TAKEOFF completes [m]
    clearance_m: float  # smallest distance from a known building's surface along it [m] (inf: none)
    obstacle_index: int | None  # that building's index in the world's cylinders
    completed: bool  # the take-off altitude was reached within the flown time
    closest_k: int | None = None  # the sample of track_m closest to that building


def fly_climb_out(scenario: Scenario, world: World, heading_rad: float, wind_enu_mps=(0.0, 0.0, 0.0), *,
                  dt_s: float = 0.1, max_s: float = 180.0) -> ClimbOut:
    """NAV_TAKEOFF to the entry altitude flown from the take-off point (ENU origin) on
    ``heading_rad`` in the wind ``wind_enu_mps`` (the air mass's velocity [m/s]), and its clearance
    from the known buildings of ``world`` (signed distance, negative inside one)."""
    uav = scenario.uav
    model = PlaneModel(uav, wind_from_vector(wind_enu_mps), max_substep_s=dt_s)
    alt_m = float(scenario.entry_enu_m[2])
    items = [NavItem(MAV_CMD_NAV_WAYPOINT, (0.0, 0.0, 0.0)),
             NavItem(MAV_CMD_NAV_TAKEOFF, (0.0, 0.0, alt_m), param1=TAKEOFF_PITCH_DEG),
             # After the take-off the aircraft turns to the mission: only the straight part matters here.
             NavItem(MAV_CMD_NAV_WAYPOINT, (5000.0 * math.cos(heading_rad), 5000.0 * math.sin(heading_rad), alt_m))]
    nav = AutoNavigator(uav, items, wp_radius_m=uav.wp_radius_m, mode=FlightMode.AUTO)
    state = model.state_on_ground((0.0, 0.0, 0.0), heading_rad, armed=True)
    nav.set_current(1)
    track = [np.asarray(state.pos_enu_m, float)]
    completed = False
    for _ in range(int(math.ceil(max_s / dt_s))):
        state = model.step(state, nav.update(state, dt_s), dt_s)
        track.append(np.asarray(state.pos_enu_m, float))
        if nav.current_index > 1:
            completed = True
            break
    pts = np.array(track)
    clearance, index, closest = math.inf, None, None
    o = world.obstacles
    if len(o.cyl_radius_m):
        per = o.signed_distance_each_m(pts)[:, :len(o.cyl_radius_m)]  # (N, C): the cylinders come first
        index = int(np.argmin(per.min(axis=0)))
        closest = int(np.argmin(per[:, index]))
        clearance = float(per[closest, index])
    return ClimbOut(float(heading_rad), pts, clearance, index, completed, closest)


def check_climb_out(scenario: Scenario, world: World, heading_rad: float, wind_enu_mps=(0.0, 0.0, 0.0), *,
                    margin_m: float = CLIMB_OUT_MARGIN_M) -> ClimbOut:
    """:func:`fly_climb_out`, raising :class:`TakeoffBlockedError` (one line, with the heading as a
    compass bearing) when it passes a known building closer than the planning clearance plus
    ``margin_m``, or does not reach the take-off altitude."""
    c = fly_climb_out(scenario, world, heading_rad, wind_enu_mps)
    bearing_deg = math.degrees(math.pi / 2.0 - heading_rad) % 360.0
    need_m = float(scenario.planner.safety_clearance_m) + float(margin_m)
    if not c.completed:
        raise TakeoffBlockedError(f"the take-off on heading {bearing_deg:.0f} deg does not reach "
                                  f"{float(scenario.entry_enu_m[2]):.0f} m in the model",
                                  key=("no climb", round(bearing_deg)))
    if c.clearance_m < need_m:
        k = c.closest_k
        d = float(np.hypot(*c.track_m[k, :2]))
        raise TakeoffBlockedError(
            f"the take-off climb-out on heading {bearing_deg:.0f} deg passes {c.clearance_m:.1f} m from known "
            f"building {c.obstacle_index} ({d:.0f} m out, at {c.track_m[k, 2]:.0f} m; at least {need_m:.0f} m needed): "
            f"turn the aircraft onto a clear heading", key=("building", c.obstacle_index, round(bearing_deg)))
    return c


def clear_takeoff_sectors_deg(scenario: Scenario, world: World, wind_enu_mps=(0.0, 0.0, 0.0), *,
                              step_deg: float = 10.0) -> list[tuple[float, float]]:
    """The compass bearings [deg] a take-off may face, as (first, last) clear bearings of each
    run of ``step_deg``-spaced bearings that pass :func:`check_climb_out` (a run may wrap past
    north: first > last).  [(0, 360 - step_deg)] when every bearing is clear, [] when none is."""
    bearings = np.arange(0.0, 360.0, step_deg)
    ok = []
    for b in bearings:
        try:
            check_climb_out(scenario, world, math.pi / 2.0 - math.radians(float(b)), wind_enu_mps)
            ok.append(True)
        except TakeoffBlockedError:
            ok.append(False)
    ok = np.array(ok)
    if ok.all():
        return [(0.0, float(bearings[-1]))]
    if not ok.any():
        return []
    # Start the scan just after a blocked bearing so that a run across north stays in one piece.
    start = int(np.flatnonzero(~ok)[0]) + 1
    runs, first = [], None
    n = len(bearings)
    for k in range(start, start + n):
        i = k % n
        if ok[i] and first is None:
            first = i
        if first is not None and (not ok[(k + 1) % n] or k == start + n - 1):
            runs.append((float(bearings[first]), float(bearings[i])))
            first = None
    return runs


def format_sectors(sectors: list[tuple[float, float]]) -> str:
    """'250-330, 10-40 deg' (compass bearings), or 'none'."""
    if not sectors:
        return "none"
    return ", ".join(f"{a:.0f}" if a == b else f"{a:.0f}-{b:.0f}" for a, b in sectors) + " deg"
