"""The track the autopilot will actually fly: ArduPlane's guidance run forward in time.

A planned polyline is not what a fixed-wing aircraft on L1 guidance flies: it
turns late and converges on each new leg over about one L1 period (with the
paper's NAVL1_PERIOD of 15 s at 30 m/s, 20-50 m off a sharp corner).  Every
clearance decision in flight is therefore made on a prediction: the same
guidance model the simulator flies (:mod:`autonomy.flight`: ArduPlane's L1
and waypoint logic, a TECS-like vertical loop, a point-mass airframe in the
estimated wind), started from the vehicle's state and mission, at a coarse
step.  On the real aircraft this is a model of the autopilot's own
algorithm, not of an unknown controller; the buffers cover the rest.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from .flight import MAV_CMD_NAV_LOITER_UNLIM, FlightMode, NavItem, PlaneModel, AutoNavigator, _waypoint_items, fly_auto_waypoints
from .scenario import UavLimits, Wind


@dataclass(frozen=True)
class PredictedTrack:
    t_s: np.ndarray  # (N,) seconds from now
    pos_m: np.ndarray  # (N, 3)
    index: np.ndarray  # (N,) index into the given waypoints of the one being flown to
    done: bool  # the last waypoint was reached within the horizon
    # The same flight turning the other way at the first target met straight behind (|Nu| > 0.9 pi,
    # where the side ArduPlane's L1 turns to hangs on a few degrees of heading or wind), when one
    # was met and asked for (predict_track's both_ways); else None.
    other_way: "PredictedTrack | None" = None

    def both_ways(self) -> tuple["PredictedTrack", ...]:
        """This track and, when there is one, the other way's."""
        return (self,) if self.other_way is None else (self, self.other_way)


def wind_from_vector(wind_enu_mps) -> Wind:
    """A Wind (speed, direction it blows from) from the air mass velocity over ground (ENU)."""
    w = np.asarray(wind_enu_mps, float)
    speed = float(np.hypot(w[0], w[1]))
    if speed < 1e-9:
        return Wind(0.0, 0.0)
    to_deg = math.degrees(math.atan2(w[0], w[1]))
    return Wind(speed, (to_deg + 180.0) % 360.0)


def predict_track(
    uav: UavLimits,
    wind_enu_mps,
    pos_m,
    vel_ground_mps,
    airspeed_mps: float,
    waypoints_m,
    *,
    leg_origin_m=None,
    horizon_s: float = 20.0,
    dt_s: float = 0.1,
    wp_radius_m: float | None = None,
    airspeed_target_mps: float | None = None,
    loiter_last_radius_m: float | None = None,
    roll_rad: float | None = None,
    loiter_max_s: float | None = None,
    both_ways: bool = False,
) -> PredictedTrack:
    """Fly ``waypoints_m`` (M, 3) from the given state for ``horizon_s`` and return the track.

    ``leg_origin_m``: the waypoint reached before waypoints_m[0] (the L1 leg runs from it);
    None starts the leg from the current position, as a freshly set current item does.
    ``loiter_last_radius_m``: the last waypoint is a NAV_LOITER_UNLIM of that radius [m] (negative:
    counter-clockwise; the
    hold at the end of the tour, :mod:`autonomy.hold`), circled until the horizon.
    ``roll_rad``: the aircraft's bank now (right wing down positive); given, the prediction starts
    in the turn and the climb (the vertical speed of ``vel_ground_mps``) the aircraft is in (a
    wings-level start is ~10 m off within 3 s when a 50 deg turn is under way); None starts it
    level and wings level (a plan's flight, from a waypoint).
    ``loiter_max_s``: with ``loiter_last_radius_m``, stop this long [s] after the hold became the
    current item (its capture and first circles; more circles only repeat them), before the horizon.
    ``both_ways``: when the flight meets a target straight behind, fly it again turning the other
    way there (PredictedTrack.other_way): a decision must hold whichever way the autopilot turns.
    """
    wps = np.asarray(waypoints_m, float).reshape(-1, 3)
    pos = np.asarray(pos_m, float)
    if len(wps) == 0:
        return PredictedTrack(np.zeros(1), pos[None, :].copy(), np.zeros(1, int), True)
    wind = np.asarray(wind_enu_mps, float)
    model = PlaneModel(uav, wind_from_vector(wind), max_substep_s=dt_s)
    air = np.asarray(vel_ground_mps, float)[:2] - wind[:2]
    heading = math.atan2(air[1], air[0]) if np.hypot(*air) > 1.0 else 0.0
    state = model.state_in_flight(pos, heading, airspeed_mps=max(airspeed_mps, 0.6 * uav.cruise_speed_mps))
    vz = float(np.asarray(vel_ground_mps, float)[2])
    if roll_rad is not None:
        v = np.array(state.vel_enu_mps, float)
        v[2] = vz
        gamma = math.asin(max(-1.0, min(1.0, vz / max(state.airspeed_mps, 1.0))))
        state = dataclasses.replace(state, roll_rad=float(roll_rad), vel_enu_mps=v, flight_path_angle_rad=gamma)
    origin = pos if leg_origin_m is None else np.asarray(leg_origin_m, float)
    # Home, the leg origin, the waypoints: NAV_WAYPOINT items (made in one go, _waypoint_items).
    items = _waypoint_items(np.vstack(((0.0, 0.0, 0.0), origin, wps)))
    if loiter_last_radius_m is not None:
        items[-1] = NavItem(MAV_CMD_NAV_LOITER_UNLIM, items[-1].pos_enu_m, param3=float(loiter_last_radius_m))

    def navigator(behind_turn_sign: int) -> AutoNavigator:
        nav = AutoNavigator(uav, items, wp_radius_m=wp_radius_m or uav.wp_radius_m, mode=FlightMode.AUTO)
        nav.l1.behind_turn_sign = behind_turn_sign
        if airspeed_target_mps is not None:
            nav.new_airspeed_mps = float(airspeed_target_mps)
        if leg_origin_m is None:
            nav.set_current(2)
        else:
            nav.resume_leg(2, origin)
        return nav

    def fly(nav: AutoNavigator) -> PredictedTrack:
        return _fly(model, nav, state, pos, dt_s, horizon_s, loiter_max_s, loiter_last_radius_m, len(items), len(wps))

    nav = navigator(0)
    nominal = fly(nav)
    seen = nav.l1.behind_turn_seen
    if not (both_ways and seen):
        return nominal
    other = fly(navigator(-seen))
    return dataclasses.replace(nominal, other_way=other)


def _fly(model: PlaneModel, nav: AutoNavigator, state, pos, dt_s: float, horizon_s: float, loiter_max_s,
         loiter_last_radius_m, n_items: int, n_wps: int) -> PredictedTrack:
    """predict_track's flight of ``nav`` from ``state`` (its navigator set up)."""
    n = max(1, int(math.ceil(horizon_s / dt_s)))
    track = [(float(pos[0]), float(pos[1]), float(pos[2]))]
    seq = [2]  # the navigator's current_index after each step (index 0: the start, reported as 0)
    last = n_items - 1
    m_last = n_wps - 1
    done = False
    k = 0
    loiter_end = None  # the step at which the prediction stops circling the hold (loiter_max_s)
    while k < n:
        if loiter_max_s is not None and loiter_last_radius_m is not None and nav.current_index == last:
            if loiter_end is None:
                loiter_end = k + max(1, int(math.ceil(loiter_max_s / dt_s)))
            if k >= loiter_end:
                break
        # Whole legs and the waypoint switches between them run fused (same numbers as the calls
        # below, several times faster); a step the fused loop does not fly (the first one, a
        # zero-length leg ...) runs the ordinary way.
        state, m = fly_auto_waypoints(model, nav, state, dt_s, (n if loiter_end is None else min(n, loiter_end)) - k,
                                      track, seq)
        if m:
            k += m
            if nav.current_index > last or nav.mode != FlightMode.AUTO:
                done = True
                break
            if k >= n:
                break
        cmd = nav.update(state, dt_s)
        state = model.step(state, cmd, dt_s)
        k += 1
        p = state.pos_enu_m
        track.append((float(p[0]), float(p[1]), float(p[2])))
        seq.append(nav.current_index)
        if nav.current_index > last or nav.mode != FlightMode.AUTO:
            done = True
            break
    idx = np.minimum(np.array(seq, int) - 2, m_last)
    idx[0] = 0
    # ts[k] = k * dt_s, as before (not a running sum).
    return PredictedTrack(np.arange(k + 1) * dt_s, np.array(track), idx, done)
