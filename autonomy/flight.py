"""ArduPlane's guidance and a point-mass fixed-wing model: the simulator's aircraft and the autonomy's predictor.

Three layers, each usable on its own, and a fast path through all three:

* :class:`PlaneModel` -- a pure point-mass fixed-wing model.  ``step(state,
  command, dt_s)`` returns the next frozen :class:`PlaneState`; simulated time
  is passed in, nothing reads a clock.
* :class:`L1Controller` and :class:`TecsController` -- lateral and vertical
  guidance.  The L1 law follows ArduPilot's ``AP_L1_Control``
  (``update_waypoint`` / ``update_loiter`` / ``update_heading_hold``,
  ``turn_distance``): L1 = damping * period * V_g / pi, K_L1 = 4 damping^2,
  a_lat = K_L1 V_g^2 / L1 sin(Nu).  With damping = 1/sqrt(2) this is the
  paper's Eq. 36, a = 2 V^2 sin(eta) / L1.
* :class:`AutoNavigator` -- mission execution the way ArduPlane 4.x does it
  (AP_Mission + commands_logic): NAV_TAKEOFF / WAYPOINT / LOITER_* /
  RETURN_TO_LAUNCH, DO_JUMP, DO_CHANGE_SPEED, the RTL / LOITER / GUIDED /
  MANUAL / FBWA modes, MISSION_CURRENT / MISSION_ITEM_REACHED style events.
* :func:`fly_auto_waypoints` -- the navigator and the model fused into one
  loop for the common case (AUTO flying waypoint legs), the predictor's hot
  path; it gives the same numbers as the separate calls, several times faster.

Frames and signs
----------------
Positions and velocities are local ENU metres (x = east, y = north, z = up
above home), as everywhere in :mod:`autonomy`.  ``heading_rad`` and
``course_rad`` are ENU yaw angles (counter-clockwise from east).  Roll follows
the aviation convention: positive = right wing down = turning clockwise seen
from above, so the ENU yaw rate is ``-g tan(roll) / V``.  Lateral
acceleration demands are positive to the right, as in ArduPilot.  Bearings
reported for MAVLink (``target_bearing_deg`` ...) are compass degrees
(clockwise from north).  Internally the L1 code works in north-east
coordinates so that it reads like ArduPilot's source line for line.
"""

from __future__ import annotations

import dataclasses
import enum
import math
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from .scenario import GRAVITY_MPS2, UavLimits, Wind

__all__ = ["AutoNavigator", "ControlCommand", "FlightMode", "L1Controller", "MAV_CMD_DO_CHANGE_SPEED", "MAV_CMD_DO_JUMP", "MAV_CMD_NAV_LAND", "MAV_CMD_NAV_LAST", "MAV_CMD_NAV_LOITER_TIME", "MAV_CMD_NAV_LOITER_TURNS", "MAV_CMD_NAV_LOITER_UNLIM", "MAV_CMD_NAV_RETURN_TO_LAUNCH", "MAV_CMD_NAV_TAKEOFF", "MAV_CMD_NAV_WAYPOINT", "MissionState", "NavControllerOutput", "NavEvent", "NavItem", "PlaneModel", "PlaneState", "TecsController", "fly_auto_waypoints", "simulate_mission"]

_TWO_PI = 2.0 * math.pi
_HALF_PI = 0.5 * math.pi
_RAD_5 = math.radians(5.0)
_RAD_120 = math.radians(120.0)
_INDECISION = 0.9 * math.pi  # AP_L1_Control::_prevent_indecision's |Nu| limit

# MAV_CMD ids understood by the navigator.
MAV_CMD_NAV_WAYPOINT = 16
MAV_CMD_NAV_LOITER_UNLIM = 17
MAV_CMD_NAV_LOITER_TURNS = 18
MAV_CMD_NAV_LOITER_TIME = 19
MAV_CMD_NAV_RETURN_TO_LAUNCH = 20
MAV_CMD_NAV_LAND = 21
MAV_CMD_NAV_TAKEOFF = 22
MAV_CMD_NAV_LAST = 95  # AP_Mission::is_nav_cmd: every id <= 95 is a navigation command
MAV_CMD_DO_JUMP = 177
MAV_CMD_DO_CHANGE_SPEED = 178

_SUPPORTED_NAV = frozenset(
    {
        MAV_CMD_NAV_WAYPOINT,
        MAV_CMD_NAV_LOITER_UNLIM,
        MAV_CMD_NAV_LOITER_TURNS,
        MAV_CMD_NAV_LOITER_TIME,
        MAV_CMD_NAV_RETURN_TO_LAUNCH,
        MAV_CMD_NAV_TAKEOFF,
    }
)


def _wrap_pi(a: float) -> float:
    """Angle wrapped to [-pi, pi) [rad]."""
    return (a + math.pi) % _TWO_PI - math.pi


def _clamp(x: float, lo: float, hi: float) -> float:
    return lo if x < lo else hi if x > hi else x


# ---------------------------------------------------------------------------
# Point-mass model
# ---------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class PlaneState:
    """State of the point-mass aircraft at simulated time ``t_s``.

    ``vel_enu_mps`` is the ground velocity (air velocity + wind in flight).
    ``heading_rad`` is the ENU yaw of the air-relative velocity, ``course_rad``
    the ENU yaw of the ground track, ``flight_path_angle_rad`` the air-relative
    climb angle.  ``roll_rad`` is positive right-wing-down.
    """

    t_s: float
    pos_enu_m: np.ndarray  # (3,)
    vel_enu_mps: np.ndarray  # (3,) ground velocity
    airspeed_mps: float
    heading_rad: float
    course_rad: float
    roll_rad: float
    flight_path_angle_rad: float
    armed: bool = True
    on_ground: bool = False

    @property
    def groundspeed_mps(self) -> float:
        """Horizontal ground speed [m/s]."""
        return math.hypot(float(self.vel_enu_mps[0]), float(self.vel_enu_mps[1]))

    @property
    def climb_rate_mps(self) -> float:
        """Vertical speed, up positive [m/s]."""
        return float(self.vel_enu_mps[2])


@dataclass(frozen=True, slots=True)
class ControlCommand:
    """Autopilot-level demands to the model.

    ``roll_cmd_rad``: commanded bank, positive right.  ``airspeed_cmd_mps``:
    commanded airspeed.  The vertical channel is either
    ``flight_path_angle_cmd_rad`` (when not None) or ``climb_rate_cmd_mps``
    (converted with the current airspeed, gamma = asin(h_dot / V)).
    """

    roll_cmd_rad: float
    airspeed_cmd_mps: float
    climb_rate_cmd_mps: float = 0.0
    flight_path_angle_cmd_rad: float | None = None


def _slots_constructor(cls, fields: tuple[str, ...]):
    """A positional constructor for a frozen slots dataclass that sets the slots directly.

    Same object as ``cls(*args)`` (these classes have no ``__post_init__``), at half the cost:
    the generated frozen ``__init__`` goes through ``object.__setattr__`` once per field, and
    the simulator and the predictor make one state and one command per step.
    """
    new = object.__new__
    setters = tuple(cls.__dict__[f].__set__ for f in fields)
    assert fields == tuple(f.name for f in dataclasses.fields(cls))
    if len(fields) == 10:
        s0, s1, s2, s3, s4, s5, s6, s7, s8, s9 = setters

        def make(a0, a1, a2, a3, a4, a5, a6, a7, a8=True, a9=False):
            o = new(cls)
            s0(o, a0), s1(o, a1), s2(o, a2), s3(o, a3), s4(o, a4), s5(o, a5), s6(o, a6), s7(o, a7), s8(o, a8), s9(o, a9)
            return o
    else:
        s0, s1, s2, s3 = setters

        def make(a0, a1, a2=0.0, a3=None):
            o = new(cls)
            s0(o, a0), s1(o, a1), s2(o, a2), s3(o, a3)
            return o
    return make


_new_state = _slots_constructor(
    PlaneState,
    ("t_s", "pos_enu_m", "vel_enu_mps", "airspeed_mps", "heading_rad", "course_rad", "roll_rad",
     "flight_path_angle_rad", "armed", "on_ground"),
)
_new_command = _slots_constructor(
    ControlCommand, ("roll_cmd_rad", "airspeed_cmd_mps", "climb_rate_cmd_mps", "flight_path_angle_cmd_rad")
)


class PlaneModel:
    """Point-mass fixed-wing aircraft in a steady wind (configuration only; pure).

    Dynamics (integrated with a fixed internal step of at most ``max_substep_s``):

    * airspeed: first order toward the command (time constant
      ``airspeed_tau_s``), command clamped to [min_airspeed_mps, max_airspeed_mps];
    * bank: first order toward the command (``roll_tau_s``) with a roll-rate
      limit, the bank limited to the limits' ``max_roll_deg``;
    * heading: coordinated turn, yaw rate = g tan(roll) / V (clockwise for
      positive roll);
    * flight-path angle: first order (``fpa_tau_s``), limited by
      ``max_climb_angle_deg``, ``max_pitch_deg`` / ``min_pitch_deg`` (pitch is
      taken equal to the flight-path angle: a point mass has no angle of attack)
      and by ``max_climb_rate_mps`` at the current airspeed;
    * wind: ground velocity = air velocity + ``Wind.velocity_enu_mps``;
    * ground: on the ground the aircraft rolls along its heading (the wheels
      cancel the drift), wings level, and lifts off once its speed reaches
      ``rotation_speed_mps`` with a climb commanded.  Disarmed on the ground it
      does not move.  Touching z = 0 while descending puts it on the ground.
    """

    def __init__(
        self,
        limits: UavLimits,
        wind: Wind | None = None,
        *,
        airspeed_tau_s: float = 2.0,
        roll_tau_s: float = 0.5,
        max_roll_rate_dps: float = 60.0,
        fpa_tau_s: float = 1.0,
        min_airspeed_mps: float | None = None,
        max_airspeed_mps: float | None = None,
        rotation_speed_mps: float | None = None,
        max_substep_s: float = 0.02,
    ):
        if airspeed_tau_s <= 0 or roll_tau_s <= 0 or fpa_tau_s <= 0 or max_roll_rate_dps <= 0:
            raise ValueError("time constants and the roll-rate limit must be > 0")
        self.limits = limits
        self.wind = wind if wind is not None else Wind()
        w = self.wind.velocity_enu_mps
        self._wind_e, self._wind_n = float(w[0]), float(w[1])
        self.airspeed_tau_s = float(airspeed_tau_s)
        self.roll_tau_s = float(roll_tau_s)
        self.max_roll_rate_rps = math.radians(max_roll_rate_dps)
        self.fpa_tau_s = float(fpa_tau_s)
        v = limits.cruise_speed_mps
        self.min_airspeed_mps = float(min_airspeed_mps if min_airspeed_mps is not None else 0.6 * v)
        self.max_airspeed_mps = float(max_airspeed_mps if max_airspeed_mps is not None else 1.4 * v)
        if not 0.0 < self.min_airspeed_mps < self.max_airspeed_mps:
            raise ValueError("need 0 < min_airspeed_mps < max_airspeed_mps")
        self.rotation_speed_mps = float(rotation_speed_mps if rotation_speed_mps is not None else self.min_airspeed_mps)
        self.max_substep_s = float(max_substep_s)
        self.max_roll_rad = limits.max_roll_rad
        # Flight-path limits that do not depend on airspeed [rad].
        self._gamma_up_rad = min(limits.max_climb_angle_rad, math.radians(limits.max_pitch_deg))
        self._gamma_down_rad = min(limits.max_climb_angle_rad, math.radians(-limits.min_pitch_deg))
        self.max_climb_rate_mps = limits.max_climb_rate_mps

    # -- construction helpers -------------------------------------------------

    def state_in_flight(self, pos_enu_m, heading_rad: float, airspeed_mps: float | None = None, t_s: float = 0.0):
        """A level, wings-level, armed state flying at ``airspeed_mps`` (default cruise)."""
        v = self.limits.cruise_speed_mps if airspeed_mps is None else float(airspeed_mps)
        ve = v * math.cos(heading_rad) + self._wind_e
        vn = v * math.sin(heading_rad) + self._wind_n
        return PlaneState(
            t_s=float(t_s),
            pos_enu_m=np.array(pos_enu_m, dtype=float).reshape(3),
            vel_enu_mps=np.array((ve, vn, 0.0)),
            airspeed_mps=v,
            heading_rad=_wrap_pi(heading_rad),
            course_rad=math.atan2(vn, ve),
            roll_rad=0.0,
            flight_path_angle_rad=0.0,
            armed=True,
            on_ground=False,
        )

    def state_on_ground(self, pos_enu_m=(0.0, 0.0, 0.0), heading_rad: float = 0.0, armed: bool = True, t_s: float = 0.0):
        """At rest on the ground (z forced to >= 0)."""
        p = np.array(pos_enu_m, dtype=float).reshape(3)
        p[2] = max(p[2], 0.0)
        return PlaneState(
            t_s=float(t_s),
            pos_enu_m=p,
            vel_enu_mps=np.zeros(3),
            airspeed_mps=0.0,
            heading_rad=_wrap_pi(heading_rad),
            course_rad=_wrap_pi(heading_rad),
            roll_rad=0.0,
            flight_path_angle_rad=0.0,
            armed=armed,
            on_ground=True,
        )

    # -- dynamics -------------------------------------------------------------

    def flight_path_limits_rad(self, airspeed_mps: float) -> tuple[float, float]:
        """(steepest descent as a negative angle, steepest climb) at this airspeed [rad]."""
        v = max(airspeed_mps, 1e-3)
        by_rate = math.asin(min(1.0, self.max_climb_rate_mps / v))
        return -min(self._gamma_down_rad, by_rate), min(self._gamma_up_rad, by_rate)

    def step(self, state: PlaneState, command: ControlCommand, dt_s: float) -> PlaneState:
        """Advance ``state`` by ``dt_s`` seconds under ``command``; returns a new state."""
        # The arithmetic is the plain one (first-order lags, coordinated turn), written with the
        # clamps and flight_path_limits_rad inlined: this runs once per step of every simulation
        # and prediction.  Every expression is evaluated as in the plain form, so the numbers are
        # the same to the bit.
        if not dt_s > 0.0:
            raise ValueError(f"dt_s must be > 0, got {dt_s}")
        n = max(1, math.ceil(dt_s / self.max_substep_s - 1e-9))
        h = dt_s / n
        pos = state.pos_enu_m
        x, y, z = float(pos[0]), float(pos[1]), float(pos[2])
        v = state.airspeed_mps
        psi = state.heading_rad
        phi = state.roll_rad
        gam = state.flight_path_angle_rad
        on_ground = state.on_ground
        if on_ground and not state.armed:
            # Disarmed on the ground: nothing moves, time passes.
            return _new_state(
                state.t_s + dt_s, state.pos_enu_m, np.zeros(3), 0.0, psi, state.course_rad, 0.0, 0.0, False, True
            )
        sin, cos, asin = math.sin, math.cos, math.asin
        pi = math.pi
        two_pi = _TWO_PI
        g = GRAVITY_MPS2
        we, wn = self._wind_e, self._wind_n
        a_v = 1.0 - math.exp(-h / self.airspeed_tau_s)
        a_g = 1.0 - math.exp(-h / self.fpa_tau_s)
        phi_max = self.max_roll_rad
        n_phi_max = -phi_max
        rate_max = self.max_roll_rate_rps
        n_rate_max = -rate_max
        roll_tau = self.roll_tau_s
        min_air = self.min_airspeed_mps
        max_air = self.max_airspeed_mps
        rot_speed = self.rotation_speed_mps
        mcr = self.max_climb_rate_mps
        gamma_up, gamma_down = self._gamma_up_rad, self._gamma_down_rad
        v_lo = 0.0 if on_ground else min_air
        v_in = command.airspeed_cmd_mps
        v_cmd = _clamp(v_in, v_lo, max_air)
        phi_cmd = _clamp(command.roll_cmd_rad, n_phi_max, phi_max)
        fpa_cmd = command.flight_path_angle_cmd_rad
        climb_cmd = command.climb_rate_cmd_mps
        v_cmd_air = max(v_cmd, min_air)
        v_cmd_ground = _clamp(v_in, 0.0, max_air)
        ve = vn = vu = 0.0
        for _ in range(n):
            v += ((v_cmd_ground if on_ground else v_cmd_air) - v) * a_v
            # flight_path_limits_rad(v)
            q = mcr / (1e-3 if 1e-3 > v else v)
            by_rate = asin(q if q < 1.0 else 1.0)
            gdown = -(by_rate if by_rate < gamma_down else gamma_down)
            gup = by_rate if by_rate < gamma_up else gamma_up
            vmax1 = 1.0 if 1.0 > v else v
            if fpa_cmd is not None:
                gam_cmd = fpa_cmd
            else:
                gc = climb_cmd / vmax1
                gam_cmd = asin(-1.0 if gc < -1.0 else 1.0 if gc > 1.0 else gc)
            gam_cmd = gdown if gam_cmd < gdown else gup if gam_cmd > gup else gam_cmd
            if on_ground:
                if v >= rot_speed and gam_cmd > 0.0:
                    on_ground = False  # rotate and lift off
                else:
                    phi = 0.0
                    gam = 0.0
                    cpsi, spsi = cos(psi), sin(psi)
                    ve, vn, vu = v * cpsi, v * spsi, 0.0
                    x += ve * h
                    y += vn * h
                    continue
            # Bank: first-order response with a rate limit.
            rate = (phi_cmd - phi) / roll_tau
            rate = n_rate_max if rate < n_rate_max else rate_max if rate > rate_max else rate
            phi = phi + rate * h
            phi = n_phi_max if phi < n_phi_max else phi_max if phi > phi_max else phi
            # Flight-path angle: first order, then the (airspeed-dependent) limits.
            gam = gam + (gam_cmd - gam) * a_g
            gam = gdown if gam < gdown else gup if gam > gup else gam
            # Coordinated turn: positive roll turns clockwise (ENU yaw decreases).
            psi = (psi - g * math.tan(phi) / vmax1 * h + pi) % two_pi - pi
            vh = v * cos(gam)
            ve = vh * cos(psi) + we
            vn = vh * sin(psi) + wn
            vu = v * sin(gam)
            x += ve * h
            y += vn * h
            z += vu * h
            if z <= 0.0 and vu < 0.0:
                # Touchdown: stop the descent on the ground plane.
                z = 0.0
                gam = 0.0
                phi = 0.0
                vu = 0.0
                on_ground = True
        if on_ground:
            course = psi if v > 0.0 else state.course_rad
        else:
            course = math.atan2(vn, ve)
        return _new_state(
            state.t_s + dt_s,
            np.array((x, y, z)),
            np.array((ve, vn, vu)),
            v,
            psi,
            course,
            phi,
            gam,
            state.armed,
            on_ground,
        )


# ---------------------------------------------------------------------------
# L1 lateral guidance (ArduPilot AP_L1_Control)
# ---------------------------------------------------------------------------


def _cross(ax: float, ay: float, bx: float, by: float) -> float:
    """ArduPilot's Vector2f operator% (a.x b.y - a.y b.x)."""
    return ax * by - ay * bx


class L1Controller:
    """Nonlinear L1 guidance (Park, Deyst & How 2004) as ArduPilot's AP_L1_Control implements it.

    Inputs are ENU positions / velocities; internally the law is evaluated in
    north-east coordinates exactly like the C++ (cross product a % b, bearings
    atan2(east, north)).  Each ``update_*`` returns the lateral acceleration
    demand [m/s^2], positive to the right; :meth:`nav_roll_rad` turns it into a
    bank command.  The paper's Eq. 36 is the straight-line case with
    damping = 1/sqrt(2).
    """

    def __init__(self, period_s: float, damping: float, xtrack_i_gain: float = 0.02):
        if period_s <= 0 or damping <= 0:
            raise ValueError("L1 period and damping must be > 0")
        self.period_s = float(period_s)
        self.damping = float(damping)
        self.xtrack_i_gain = float(xtrack_i_gain)
        # A target straight behind (|Nu| > 0.9 pi) is a coin toss: the side the autopilot turns to
        # follows from a few degrees of heading or wind, which no prediction knows that well.
        # behind_turn_sign (+1 right, -1 left, 0 as the law decides) forces that side on the first
        # fresh such decision; behind_turn_seen is the side the first one took (0: none met).
        # The autonomy predicts both sides when one was met (autonomy.predict, both_ways).
        self.behind_turn_sign = 0
        self.behind_turn_seen = 0
        self.reset()

    def reset(self) -> None:
        self.lat_acc_mps2 = 0.0
        self.l1_dist_m = 0.0
        self.crosstrack_error_m = 0.0
        self.nav_bearing_rad = 0.0  # compass bearing to the L1 point
        self.target_bearing_rad = 0.0  # compass bearing to the target waypoint
        self.bearing_error_rad = 0.0
        self.wp_circle = False  # AP_L1_Control::_WPcircle (reached_loiter_target)
        self._last_nu = 0.0
        self._xtrack_i = 0.0

    # -- helpers -------------------------------------------------------------

    def nav_roll_rad(self, max_roll_rad: float) -> float:
        """Bank for the last demand, atan(a / g), limited to +-max_roll_rad [rad]."""
        return _clamp(math.atan(self.lat_acc_mps2 / GRAVITY_MPS2), -max_roll_rad, max_roll_rad)

    def turn_distance(self, wp_radius_m: float, turn_angle_deg: float | None = None) -> float:
        """Waypoint acceptance distance [m]: min(WP_RADIUS, L1), reduced linearly below a 90 deg turn."""
        d90 = min(wp_radius_m, self.l1_dist_m)
        if turn_angle_deg is None:
            return d90
        a = abs(turn_angle_deg)
        return d90 if a >= 90.0 else d90 * a / 90.0

    def _behind_turn(self, nu: float) -> float:
        """``nu`` [rad] of a fresh decision on a target behind (|nu| > 0.9 pi, the last |nu| not)
        with behind_turn_sign applied, or behind_turn_seen noted (see __init__)."""
        if self.behind_turn_sign:
            nu = math.copysign(nu, self.behind_turn_sign)
            self.behind_turn_sign = 0  # the first such decision only: the later ones as the law decides
        if not self.behind_turn_seen:
            self.behind_turn_seen = 1 if nu > 0.0 else -1
        return nu

    def _prevent_indecision(self, nu: float, yaw_compass_rad: float) -> float:
        limit = 0.9 * math.pi
        if (
            abs(nu) > limit
            and abs(self._last_nu) > limit
            and abs(_wrap_pi(self.target_bearing_rad - yaw_compass_rad)) > math.radians(120.0)
            and nu * self._last_nu < 0.0
        ):
            nu = self._last_nu
        return nu

    # -- laws ----------------------------------------------------------------

    def update_waypoint(self, pos_enu, vel_enu, heading_rad: float, prev_enu, next_enu, dt_s: float, dist_min_m: float = 0.0):
        """Track the line prev -> next (AP_L1_Control::update_waypoint); returns a_lat [m/s^2]."""
        # _wrap_pi, _clamp and _cross are written out (the simulator calls this at 50 Hz); the
        # expressions are theirs, so are the numbers.
        atan2, hypot = math.atan2, math.hypot
        pi = math.pi
        dt = min(dt_s, 0.1)
        damping = self.damping
        k_l1 = 4.0 * damping * damping
        # NE coordinates (Python floats: numpy scalars would give the same numbers, 5x slower).
        pn, pe = float(pos_enu[1]), float(pos_enu[0])
        gn, ge = float(vel_enu[1]), float(vel_enu[0])
        yaw = _HALF_PI - heading_rad  # compass yaw
        nxt_n, nxt_e = next_enu[1], next_enu[0]
        prv_n, prv_e = prev_enu[1], prev_enu[0]
        target_bearing = self.target_bearing_rad = atan2(nxt_e - pe, nxt_n - pn)
        gs = hypot(gn, ge)
        if gs < 0.1 or not abs((atan2(ge, gn) - yaw + pi) % _TWO_PI - pi) < _HALF_PI:  # not moving forwards
            gs = 0.1
            gn, ge = math.cos(yaw) * gs, math.sin(yaw) * gs
        l1_dist = 0.3183099 * damping * self.period_s * gs
        if dist_min_m > l1_dist:
            l1_dist = dist_min_m
        self.l1_dist_m = l1_dist
        abn, abe = nxt_n - prv_n, nxt_e - prv_e
        ab_len = hypot(abn, abe)
        if ab_len < 1.0e-6:
            abn, abe = nxt_n - pn, nxt_e - pe
            if hypot(abn, abe) < 1.0e-6:
                abn, abe = math.cos(yaw), math.sin(yaw)
        nrm = hypot(abn, abe)
        abn, abe = abn / nrm, abe / nrm
        an, ae = pn - prv_n, pe - prv_e  # A_air: aircraft relative to WP A
        xte = self.crosstrack_error_m = an * abe - ae * abn
        wp_a_dist = hypot(an, ae)
        along = an * abn + ae * abe
        if wp_a_dist > l1_dist and along / (1.0 if 1.0 > wp_a_dist else wp_a_dist) < -0.7071:
            # Behind WP A by more than L1 and outside a +-135 deg arc: fly to A.
            un, ue = an / wp_a_dist, ae / wp_a_dist
            nu = atan2(gn * -ue - ge * -un, gn * -un + ge * -ue)
            self.nav_bearing_rad = atan2(-ue, -un)
        elif along > ab_len + gs * 3.0:
            # Passed B by 3 s: head back to B.
            bn, be = pn - nxt_n, pe - nxt_e
            bl = hypot(bn, be)
            if 1e-9 > bl:
                bl = 1e-9
            un, ue = bn / bl, be / bl
            nu = atan2(gn * -ue - ge * -un, gn * -un + ge * -ue)
            self.nav_bearing_rad = atan2(-ue, -un)
        else:
            nu2 = atan2(gn * abe - ge * abn, gn * abn + ge * abe)
            sine_nu1 = xte / (0.1 if 0.1 > l1_dist else l1_dist)
            nu1 = math.asin(-0.7071 if sine_nu1 < -0.7071 else 0.7071 if sine_nu1 > 0.7071 else sine_nu1)
            if self.xtrack_i_gain <= 0.0:
                self._xtrack_i = 0.0
            elif abs(nu1) < _RAD_5:
                xi = self._xtrack_i + nu1 * self.xtrack_i_gain * dt
                self._xtrack_i = -0.1 if xi < -0.1 else 0.1 if xi > 0.1 else xi
            nu1 += self._xtrack_i
            nu = nu1 + nu2
            self.nav_bearing_rad = (atan2(abe, abn) + nu1 + pi) % _TWO_PI - pi
        last_nu = self._last_nu
        if abs(nu) > _INDECISION and not abs(last_nu) > _INDECISION:
            nu = self._behind_turn(nu)
        # _prevent_indecision
        if (
            abs(nu) > _INDECISION
            and abs(last_nu) > _INDECISION
            and abs((target_bearing - yaw + pi) % _TWO_PI - pi) > _RAD_120
            and nu * last_nu < 0.0
        ):
            nu = last_nu
        self._last_nu = nu
        nu = -1.5708 if nu < -1.5708 else 1.5708 if nu > 1.5708 else nu
        lat_acc = self.lat_acc_mps2 = k_l1 * gs * gs / l1_dist * math.sin(nu)
        self.wp_circle = False
        self.bearing_error_rad = nu
        return lat_acc

    def update_loiter(self, pos_enu, vel_enu, heading_rad: float, center_enu, radius_m: float, direction: int):
        """Capture and hold a circle (AP_L1_Control::update_loiter); direction +1 clockwise, -1 counter-clockwise."""
        radius = abs(radius_m)
        omega = 6.2832 / self.period_s
        kx = omega * omega
        kv = 2.0 * self.damping * omega
        k_l1 = 4.0 * self.damping * self.damping
        pn, pe = pos_enu[1], pos_enu[0]
        gn, ge = vel_enu[1], vel_enu[0]
        yaw = _HALF_PI - heading_rad
        gs = max(math.hypot(gn, ge), 1.0)
        self.target_bearing_rad = math.atan2(center_enu[0] - pe, center_enu[1] - pn)
        self.l1_dist_m = 0.3183099 * self.damping * self.period_s * gs
        an, ae = pn - center_enu[1], pe - center_enu[0]
        a_len = math.hypot(an, ae)
        if a_len > 0.1:
            un, ue = an / a_len, ae / a_len
        elif math.hypot(gn, ge) < 0.1:
            un, ue = math.cos(yaw), math.sin(yaw)
        else:
            vl = math.hypot(gn, ge)
            un, ue = gn / vl, ge / vl
        xtrack_vel_cap = _cross(un, ue, gn, ge)
        ltrack_vel_cap = -(gn * un + ge * ue)
        nu = math.atan2(xtrack_vel_cap, ltrack_vel_cap)
        if abs(nu) > _INDECISION and not abs(self._last_nu) > _INDECISION:
            nu = self._behind_turn(nu)
        nu = self._prevent_indecision(nu, yaw)
        self._last_nu = nu
        nu = _clamp(nu, -_HALF_PI, _HALF_PI)
        lat_acc_cap = k_l1 * gs * gs / self.l1_dist_m * math.sin(nu)
        xtrack_vel_circ = -ltrack_vel_cap
        xtrack_err_circ = a_len - radius
        self.crosstrack_error_m = xtrack_err_circ
        lat_acc_circ_pd = xtrack_err_circ * kx + xtrack_vel_circ * kv
        vel_tangent = xtrack_vel_cap * direction
        if ltrack_vel_cap < 0.0 and vel_tangent < 0.0:
            lat_acc_circ_pd = max(lat_acc_circ_pd, 0.0)
        lat_acc_circ_ctr = vel_tangent * vel_tangent / max(0.5 * radius, radius + xtrack_err_circ)
        lat_acc_circ = direction * (lat_acc_circ_pd + lat_acc_circ_ctr)
        self.nav_bearing_rad = math.atan2(-ue, -un)
        if xtrack_err_circ > 0.0 and direction * lat_acc_cap < direction * lat_acc_circ:
            # Capture phase: L1 law toward the centre.  A momentary drop out of
            # the circle law keeps wp_circle (ArduPilot's 200 ms hysteresis),
            # here for as long as the same circle is flown.
            self.lat_acc_mps2 = lat_acc_cap
            self.bearing_error_rad = nu
        else:
            self.lat_acc_mps2 = lat_acc_circ
            self.wp_circle = True
            self.bearing_error_rad = 0.0
        return self.lat_acc_mps2

    def update_heading_hold(self, heading_compass_rad: float, vel_enu, yaw_heading_rad: float):
        """Hold a compass heading (AP_L1_Control::update_heading_hold); returns a_lat [m/s^2]."""
        omega_a = 4.4428 / self.period_s
        self.target_bearing_rad = _wrap_pi(heading_compass_rad)
        self.nav_bearing_rad = self.target_bearing_rad
        nu = _wrap_pi(self.target_bearing_rad - (_HALF_PI - yaw_heading_rad))
        gs = math.hypot(vel_enu[0], vel_enu[1])
        self.l1_dist_m = gs / omega_a
        self.wp_circle = False
        self.crosstrack_error_m = 0.0
        self.bearing_error_rad = nu
        nu = _clamp(nu, -_HALF_PI, _HALF_PI)
        self.lat_acc_mps2 = 2.0 * math.sin(nu) * gs * omega_a
        return self.lat_acc_mps2

    def update_level_flight(self, yaw_heading_rad: float) -> float:
        """Wings level (AP_L1_Control::update_level_flight)."""
        self.target_bearing_rad = _wrap_pi(_HALF_PI - yaw_heading_rad)
        self.nav_bearing_rad = self.target_bearing_rad
        self.bearing_error_rad = 0.0
        self.crosstrack_error_m = 0.0
        self.wp_circle = False
        self.lat_acc_mps2 = 0.0
        return 0.0


# ---------------------------------------------------------------------------
# Vertical guidance (TECS-like)
# ---------------------------------------------------------------------------


class TecsController:
    """A small total-energy-style height / speed controller.

    Like ArduPilot's TECS it first rate-limits the height demand to the climb
    and sink limits (so the aircraft is asked for a feasible trajectory), then
    demands a climb rate = demanded height rate + height error / ``time_const_s``.
    Airspeed is the throttle channel's job (the model's first-order airspeed
    loop); when the aircraft is underspeed the climb demand is scaled down so
    that kinetic energy is restored first (TECS's speed priority).
    """

    def __init__(self, time_const_s: float = 5.0, underspeed_margin_mps: float = 3.0):
        self.time_const_s = float(time_const_s)
        self.underspeed_margin_mps = float(underspeed_margin_mps)
        self.hgt_dem_m: float | None = None
        self.hgt_rate_dem_mps = 0.0

    def reset(self, height_m: float) -> None:
        self.hgt_dem_m = float(height_m)
        self.hgt_rate_dem_mps = 0.0

    def update(
        self,
        height_m: float,
        height_target_m: float,
        airspeed_mps: float,
        airspeed_target_mps: float,
        dt_s: float,
        max_climb_mps: float,
        max_sink_mps: float,
    ) -> tuple[float, float]:
        """Return (airspeed_cmd_mps, climb_rate_cmd_mps) for one step."""
        if self.hgt_dem_m is None:
            self.reset(height_m)
        prev = self.hgt_dem_m
        # _clamp written out (once per step of every simulation and prediction).
        lo, hi = -max_sink_mps * dt_s, max_climb_mps * dt_s
        step = height_target_m - prev
        step = lo if step < lo else hi if step > hi else step
        hgt_dem = self.hgt_dem_m = prev + step
        rate = self.hgt_rate_dem_mps = step / dt_s if dt_s > 0 else 0.0
        climb = rate + (hgt_dem - height_m) / self.time_const_s
        climb = -max_sink_mps if climb < -max_sink_mps else max_climb_mps if climb > max_climb_mps else climb
        deficit = airspeed_target_mps - airspeed_mps
        margin = self.underspeed_margin_mps
        if climb > 0.0 and deficit > margin:
            climb *= _clamp(1.0 - (deficit - margin) / max(margin, 1e-3), 0.0, 1.0)
        return airspeed_target_mps, climb


# ---------------------------------------------------------------------------
# Mission and navigator
# ---------------------------------------------------------------------------


@dataclass(frozen=True)
class NavItem:
    """One mission item (MAVLink MISSION_ITEM_INT semantics, ENU position).

    ``pos_enu_m`` is (3,) metres (z above home) or None for items without a
    location (DO_*, or "here").  Parameters follow the MAV_CMD definitions:
    NAV_WAYPOINT param2 acceptance radius, param3 pass-by distance;
    LOITER_UNLIM param3 radius (negative = counter-clockwise); LOITER_TURNS
    param1 turns, param3 radius; LOITER_TIME param1 seconds, param3 radius;
    TAKEOFF param1 minimum pitch [deg]; DO_JUMP param1 target index, param2
    repeat count (-1 forever); DO_CHANGE_SPEED param1 speed type (0 airspeed),
    param2 speed [m/s] (-1 no change, -2 default).
    """

    command: int
    pos_enu_m: np.ndarray | None = None
    param1: float = 0.0
    param2: float = 0.0
    param3: float = 0.0
    param4: float = 0.0

    def __post_init__(self):
        if self.pos_enu_m is not None:
            p = np.array(self.pos_enu_m, dtype=float).reshape(3)
            p.flags.writeable = False  # the navigator keeps references as copies
            object.__setattr__(self, "pos_enu_m", p)

    @property
    def is_nav(self) -> bool:
        return self.command <= MAV_CMD_NAV_LAST


def _waypoint_items(points_m: np.ndarray) -> list[NavItem]:
    """NAV_WAYPOINT items (no parameters) at the rows of ``points_m`` (M, 3) [m], made in one go.

    Equal to ``[NavItem(MAV_CMD_NAV_WAYPOINT, p) for p in points_m]``: the positions are rows of
    one private read-only copy instead of one copy each (the predictor builds a mission per
    prediction; the per-item constructor is most of its set-up time).
    """
    pts = np.array(points_m, dtype=float).reshape(-1, 3)
    pts.flags.writeable = False
    new = object.__new__
    out = []
    for p in pts:
        it = new(NavItem)
        it.__dict__.update(command=MAV_CMD_NAV_WAYPOINT, pos_enu_m=p, param1=0.0, param2=0.0, param3=0.0, param4=0.0)
        out.append(it)
    return out


class FlightMode(enum.IntEnum):
    """ArduPlane flight modes (values are ArduPlane's custom_mode numbers)."""

    MANUAL = 0
    FBWA = 5
    AUTO = 10
    RTL = 11
    LOITER = 12
    GUIDED = 15


class MissionState(enum.Enum):
    STOPPED = "stopped"
    RUNNING = "running"
    COMPLETE = "complete"


# Module-level aliases of the enum members: an attribute lookup on an Enum class costs ~0.2 us,
# and the navigator compares modes several times per step.
_MANUAL, _FBWA, _AUTO, _RTL, _LOITER, _GUIDED = (
    FlightMode.MANUAL, FlightMode.FBWA, FlightMode.AUTO, FlightMode.RTL, FlightMode.LOITER, FlightMode.GUIDED
)
_STOPPED, _RUNNING, _COMPLETE = MissionState.STOPPED, MissionState.RUNNING, MissionState.COMPLETE


class NavEvent(NamedTuple):
    """Something a MAVLink layer reports.

    kind: ``"started"`` (nav item ``index`` started: MISSION_CURRENT),
    ``"do_started"`` (a DO item ran), ``"reached"`` (MISSION_ITEM_REACHED
    ``index``; ArduPlane also reports completed DO items), ``"mode"`` (mode changed,
    ``index`` = custom_mode), ``"text"`` (STATUSTEXT, ``index`` = related item or -1).
    """

    t_s: float
    kind: str
    index: int
    text: str


@dataclass(frozen=True)
class NavControllerOutput:
    """The fields of MAVLink NAV_CONTROLLER_OUTPUT, in SI units / compass degrees."""

    nav_roll_deg: float
    nav_pitch_deg: float
    nav_bearing_deg: float
    target_bearing_deg: float
    wp_dist_m: float
    alt_error_m: float
    aspd_error_mps: float
    xtrack_error_m: float


@dataclass
class _Loiter:
    direction: int = 1
    radius_m: float = 60.0
    sum_deg: float = 0.0
    total_deg: float = 0.0
    start_time_s: float | None = None
    old_target_bearing_deg: float = 0.0
    time_max_s: float = 0.0


@dataclass
class _Target:
    """Navigation target, like ArduPlane's prev_WP_loc / next_WP_loc (ENU, z above home)."""

    prev: tuple[float, float, float] = (0.0, 0.0, 0.0)
    next: tuple[float, float, float] = (0.0, 0.0, 0.0)
    crosstrack: bool = False
    next_wp_crosstrack: bool = False
    offset_alt_m: float = 0.0
    turn_angle_deg: float = 90.0


def _line_path_proportion(p1, p2, cur) -> float:
    """Location::line_path_proportion: along-track fraction of cur on p1 -> p2 (1 when p1 == p2)."""
    dx, dy = p2[0] - p1[0], p2[1] - p1[1]
    d2 = dx * dx + dy * dy
    if d2 < 0.001:
        return 1.0
    return ((cur[0] - p1[0]) * dx + (cur[1] - p1[1]) * dy) / d2


def _compass_bearing_deg(a, b) -> float:
    """Compass bearing a -> b [deg, 0..360)."""
    return math.degrees(math.atan2(b[0] - a[0], b[1] - a[1])) % 360.0


def _wrap_180(a_deg: float) -> float:
    return (a_deg + 180.0) % 360.0 - 180.0


class AutoNavigator:
    """ArduPlane-like mission execution and flight modes over :class:`NavItem` missions.

    Stateful (like the autopilot it imitates) but clock-free: every decision
    uses the ``PlaneState.t_s`` it is given.  ``update(state, dt_s)`` returns
    the :class:`ControlCommand` for :meth:`PlaneModel.step`.

    Commands arriving from outside (``set_mode``, ``set_current``,
    ``reposition``) take effect at the next ``update`` (as a MAVLink command
    is handled in the autopilot's next loop); ``current_index`` changes at once.

    ArduPlane behaviours kept on purpose:

    * index 0 is home; a mission starts at item 1;
    * ``set_mission`` replaces the stored items but keeps the current index and
      keeps flying the *active* nav item (its own copy) until it completes or
      ``set_current`` restarts the item at an index;
    * WAYPOINT accepted within ``turn_distance(wp_radius, next_turn_angle)``
      (param2 overrides) or once past the finish line through the waypoint
      perpendicular to the leg;
    * mission end without RTL: mode RTL, loiter over home at ``rtl_altitude_m``;
    * leaving AUTO stops the mission; entering AUTO again resumes (restarts)
      the current item, or starts over from item 1 when it had completed.
    """

    def __init__(
        self,
        limits: UavLimits,
        mission: Sequence[NavItem] = (),
        *,
        home_enu_m=(0.0, 0.0, 0.0),
        wp_radius_m: float = 90.0,
        loiter_radius_m: float = 60.0,
        rtl_radius_m: float = 0.0,
        rtl_altitude_m: float = 100.0,
        cruise_airspeed_mps: float | None = None,
        min_airspeed_mps: float | None = None,
        max_airspeed_mps: float | None = None,
        glide_slope_min_m: float = 15.0,
        xtrack_i_gain: float = 0.02,
        tecs_time_const_s: float = 5.0,
        mode: FlightMode = FlightMode.MANUAL,
    ):
        self.limits = limits
        self.wp_radius_m = float(wp_radius_m)
        self.loiter_radius_m = float(loiter_radius_m)
        self.rtl_radius_m = float(rtl_radius_m)
        self.rtl_altitude_m = float(rtl_altitude_m)
        self.cruise_airspeed_mps = float(cruise_airspeed_mps or limits.cruise_speed_mps)
        self.min_airspeed_mps = float(min_airspeed_mps or 0.6 * limits.cruise_speed_mps)
        self.max_airspeed_mps = float(max_airspeed_mps or 1.4 * limits.cruise_speed_mps)
        self.glide_slope_min_m = float(glide_slope_min_m)
        self._sin_up = math.sin(min(limits.max_climb_angle_rad, math.radians(limits.max_pitch_deg)))
        self._sin_down = math.sin(min(limits.max_climb_angle_rad, math.radians(-limits.min_pitch_deg)))
        self.l1 = L1Controller(limits.l1_period_s, limits.l1_damping, xtrack_i_gain)
        self._max_roll_rad = limits.max_roll_rad
        self.tecs = TecsController(tecs_time_const_s)
        self._home = tuple(float(v) for v in np.asarray(home_enu_m, float).reshape(3))
        self.mission: tuple[NavItem, ...] = ()
        self.set_mission(mission)
        self.mode = mode
        self.mission_state = _STOPPED
        self.current_index = 0
        self.active_item: NavItem | None = None  # own copy of the running nav item
        self.new_airspeed_mps: float | None = None  # DO_CHANGE_SPEED target
        self.events: list[NavEvent] = []
        self.wp_dist_m = 0.0
        self.target_alt_m = 0.0
        self.guided_target_enu_m: tuple[float, float, float] | None = None
        self._jumps: dict[int, int] = {}
        self._tgt = _Target()
        self._loiter = _Loiter()
        self._condition = 0
        self._takeoff_alt_m = 0.0
        self._takeoff_pitch_rad = math.radians(4.0)
        self._hold_course_rad: float | None = None
        self._hold_alt_m = 0.0
        self._pending_enter = True
        self._pending_current: int | None = None
        self._resume_origin: tuple | None = None
        self._resume_index: int | None = None
        self._pending_reposition: tuple | None = None
        self._t = 0.0
        self._last_cmd = ControlCommand(0.0, self.cruise_airspeed_mps)
        self._nav_raw = (0.0, 0.0, None, 0.0, 0.0, 0.0)

    # -- public API -----------------------------------------------------------

    @property
    def home_enu_m(self) -> np.ndarray:
        """Home (mission item 0 when it has a position, else the constructor's) [m]."""
        return np.array(self._home)

    @property
    def target_bearing_deg(self) -> float:
        """Compass bearing from the aircraft to the active target [deg]."""
        return math.degrees(self.l1.target_bearing_rad) % 360.0

    @property
    def nav_output(self) -> NavControllerOutput:
        """NAV_CONTROLLER_OUTPUT values of the last update."""
        roll_cmd, climb, fpa_cmd, v, v_target, z = self._nav_raw
        pitch = fpa_cmd if fpa_cmd is not None else math.asin(_clamp(climb / max(v, 1.0), -1.0, 1.0))
        return NavControllerOutput(
            nav_roll_deg=math.degrees(roll_cmd),
            nav_pitch_deg=math.degrees(pitch),
            nav_bearing_deg=math.degrees(self.l1.nav_bearing_rad) % 360.0,
            target_bearing_deg=self.target_bearing_deg,
            wp_dist_m=self.wp_dist_m,
            alt_error_m=self.target_alt_m - z,
            aspd_error_mps=v_target - v,
            xtrack_error_m=self.l1.crosstrack_error_m,
        )

    @property
    def target_enu_m(self) -> np.ndarray:
        """The position being flown to (ArduPlane's next_WP_loc) [m]."""
        return np.array(self._tgt.next)

    def set_mission(self, items: Sequence[NavItem]) -> None:
        """Replace the stored mission (index 0 = home).

        The current index and the active navigation target are kept: the
        aircraft goes on flying the old active item until it completes or
        :meth:`set_current` is called (ArduPlane's behaviour on upload).
        DO_JUMP counters are reset.
        """
        items = tuple(items)
        for it in items:
            if not isinstance(it, NavItem):
                raise TypeError(f"mission items must be NavItem, got {type(it).__name__}")
        self.mission = items
        if items and items[0].pos_enu_m is not None:
            self._home = tuple(float(v) for v in items[0].pos_enu_m)
        self._jumps = {}

    def set_mode(self, mode: FlightMode) -> None:
        """Change flight mode; the mode is entered at the next update."""
        mode = FlightMode(mode)
        if mode == self.mode and not self._pending_enter:
            return  # ArduPlane ignores a change to the mode it is in
        if mode != _AUTO and self.mode == _AUTO and self.mission_state == _RUNNING:
            self.mission_state = _STOPPED
        self.mode = mode
        self._pending_enter = True
        self._emit("mode", int(mode), mode.name)

    def set_current(self, index: int) -> None:
        """MAV_CMD_DO_SET_MISSION_CURRENT / MISSION_SET_CURRENT: (re)start the item at ``index``.

        In AUTO the item starts at the next update; otherwise the index is
        stored and used when AUTO is entered.
        """
        index = int(index)
        if not 0 <= index < len(self.mission):
            raise ValueError(f"mission index {index} outside 0..{len(self.mission) - 1}")
        self.current_index = index
        if self.mode == _AUTO:
            self._pending_current = index
        else:
            if self.mission_state == _COMPLETE:
                self.mission_state = _STOPPED
            self._resume_index = index

    def resume_leg(self, index: int, origin_enu_m) -> None:
        """Start item ``index`` as a leg already under way from ``origin_enu_m`` (the waypoint reached
        before it): what the autopilot is doing when a predictor picks it up mid-leg."""
        self.set_current(index)
        o = np.asarray(origin_enu_m, float).reshape(3)
        self._resume_origin = (float(o[0]), float(o[1]), float(o[2]))

    def reposition(self, pos_enu_m) -> None:
        """GUIDED reposition (MAV_CMD_DO_REPOSITION): switch to GUIDED, loiter around the point.

        ``pos_enu_m[2]`` NaN keeps the current altitude.
        """
        p = np.asarray(pos_enu_m, float).reshape(3)
        self._pending_reposition = (float(p[0]), float(p[1]), float(p[2]))
        if self.mode != _GUIDED:
            self.set_mode(_GUIDED)

    def drain_events(self) -> list[NavEvent]:
        """Return and clear the events reported since the last call."""
        ev, self.events = self.events, []
        return ev

    def update(self, state: PlaneState, dt_s: float) -> ControlCommand:
        """One navigation / guidance step at ``state.t_s``; returns the command for the next ``dt_s``."""
        self._t = state.t_s
        pos = state.pos_enu_m
        cur = (float(pos[0]), float(pos[1]), float(pos[2]))
        if self._pending_enter:
            self._pending_enter = False
            self._enter_mode(state, cur)
        if self._pending_reposition is not None and self.mode == _GUIDED:
            self._set_guided_wp(self._pending_reposition, cur)
            self._pending_reposition = None
        if self._pending_current is not None and self.mode == _AUTO:
            idx, self._pending_current = self._pending_current, None
            self.mission_state = _RUNNING
            self._advance(state, cur, idx)
            if self._resume_origin is not None:
                # Continue a leg already under way: crosstrack from its origin, not from here.
                self._tgt.prev = self._resume_origin
                self._tgt.crosstrack = True
                self._resume_origin = None
                self._setup_alt_slope(cur)
        tg = self._tgt
        self.wp_dist_m = math.hypot(tg.next[0] - cur[0], tg.next[1] - cur[1])
        self._loiter_angle_update(cur)

        lat_acc = None  # None: wings level
        climb_override = None
        alt_target = None
        if self.mode == _AUTO:
            lat_acc, alt_target, climb_override = self._auto_navigate(state, cur, dt_s)
        elif self.mode == _RTL:
            lat_acc = self._update_loiter(state, cur, self.rtl_radius_m, dt_s)
            alt_target = self._sloped_alt(cur)
        elif self.mode == _LOITER:
            lat_acc = self._update_loiter(state, cur, 0.0, dt_s)
            alt_target = self._hold_alt_m
        elif self.mode == _GUIDED:
            lat_acc = self._update_loiter(state, cur, 0.0, dt_s)
            alt_target = self._sloped_alt(cur)
        else:  # MANUAL / FBWA: wings level, hold the altitude of mode entry
            self.l1.update_level_flight(state.heading_rad)
            alt_target = self._hold_alt_m

        if lat_acc is None:
            roll_cmd = 0.0
        else:
            roll_cmd = self.l1.nav_roll_rad(self._max_roll_rad)
        self.target_alt_m = alt_target if alt_target is not None else cur[2]
        v_target = self._target_airspeed()
        v = state.airspeed_mps
        vv = max(v, self.min_airspeed_mps)
        # _climb_limits(vv), written out
        r = self.limits.max_climb_rate_mps
        up, down = min(r, vv * self._sin_up), min(r, vv * self._sin_down)
        v_cmd, climb = self.tecs.update(cur[2], self.target_alt_m, v, v_target, dt_s, up, down)
        if climb_override is not None:
            climb = max(climb, climb_override)
        fpa_cmd = None
        if state.on_ground:
            # Takeoff roll: pitch up at the takeoff pitch once rolling (lift-off at rotation speed);
            # on the ground for any other reason: stay put.
            roll_cmd = 0.0
            if self._wants_takeoff():
                fpa_cmd = self._takeoff_pitch_rad
            else:
                fpa_cmd, v_cmd, climb = 0.0, 0.0, 0.0
        cmd = self._last_cmd = _new_command(roll_cmd, v_cmd, climb, fpa_cmd)
        # Kept raw; NavControllerOutput is built only when asked for (hot loop).
        self._nav_raw = (roll_cmd, climb, fpa_cmd, v, v_target, cur[2])
        return cmd

    # -- internals: helpers --------------------------------------------------

    def _emit(self, kind: str, index: int, text: str) -> None:
        self.events.append(NavEvent(self._t, kind, index, text))

    def _climb_limits(self, v: float) -> tuple[float, float]:
        """(max climb rate, max sink rate) at airspeed v: rate limit and the angle limits [m/s]."""
        r = self.limits.max_climb_rate_mps
        return min(r, v * self._sin_up), min(r, v * self._sin_down)

    def _target_airspeed(self) -> float:
        v = self.cruise_airspeed_mps
        if self.new_airspeed_mps is not None and (self.mode == _AUTO or self.mode == _GUIDED):
            v = self.new_airspeed_mps
        return _clamp(v, self.min_airspeed_mps, self.max_airspeed_mps)

    def _wants_takeoff(self) -> bool:
        return (
            self.mode == _AUTO
            and self.active_item is not None
            and self.active_item.command == MAV_CMD_NAV_TAKEOFF
            and self.mission_state == _RUNNING
        )

    def _sloped_alt(self, cur) -> float:
        """Altitude target sloped by along-track progress (ArduPlane set_target_altitude_proportion)."""
        tg = self._tgt
        if tg.offset_alt_m == 0.0:
            return tg.next[2]
        p = _clamp(_line_path_proportion(tg.prev, tg.next, cur), 0.0, 1.0)
        return tg.next[2] - tg.offset_alt_m * (1.0 - p)

    def _setup_alt_slope(self, cur) -> None:
        """ArduPlane setup_alt_slope: AUTO slopes both ways; RTL / GUIDED slope only down."""
        tg = self._tgt
        if self.mode == _AUTO or (self.mode in (_RTL, _GUIDED) and cur[2] > tg.next[2]):
            off = tg.next[2] - tg.prev[2]
            tg.offset_alt_m = 0.0 if abs(off) < self.glide_slope_min_m or self.glide_slope_min_m <= 0 else off
        else:
            tg.offset_alt_m = 0.0

    def _setup_turn_angle(self) -> None:
        """Turn at the end of the current leg, from the next nav item's position (AP_Mission::get_next_ground_course_cd)."""
        tg = self._tgt
        nxt = self._peek_next_nav_pos(self.current_index + 1)
        if nxt is None or self.active_item is None or self.active_item.pos_enu_m is None:
            tg.turn_angle_deg = 90.0
            return
        here = tuple(self.active_item.pos_enu_m)
        if math.hypot(nxt[0] - here[0], nxt[1] - here[1]) < 1e-3:
            tg.turn_angle_deg = 90.0
            return
        leg = _compass_bearing_deg(tg.prev, tg.next)
        nxt_course = _compass_bearing_deg(here, nxt)
        tg.turn_angle_deg = _wrap_180(nxt_course - leg)

    def _peek_next_nav_pos(self, index: int):
        """Position of the next nav item from ``index`` without consuming DO_JUMP counters."""
        r = self._next_cmd(index, increment=False)
        if r is None:
            return None
        idx, item = r
        guard = 0
        while not item.is_nav and guard < 64:
            r = self._next_cmd(idx + 1, increment=False)
            if r is None:
                return None
            idx, item = r
            guard += 1
        if item.pos_enu_m is None or item.command not in _SUPPORTED_NAV or item.command == MAV_CMD_NAV_RETURN_TO_LAUNCH:
            return None
        return tuple(item.pos_enu_m)

    def _set_next_wp(self, loc, cur) -> None:
        """ArduPlane set_next_WP: crosstrack from the previous target unless told otherwise."""
        tg = self._tgt
        if tg.next_wp_crosstrack:
            tg.prev = tg.next
            tg.crosstrack = True
        else:
            tg.prev = cur
            tg.next_wp_crosstrack = True
            tg.crosstrack = False
        tg.next = loc
        # Already past the new waypoint (e.g. after a jump): restart the leg from here.
        if _line_path_proportion(tg.prev, tg.next, cur) >= 1.0 and tg.prev != cur:
            tg.prev = cur
            self._emit("text", self.current_index, "Resetting previous waypoint")
        self._loiter_angle_reset()
        self._setup_alt_slope(cur)
        self._setup_turn_angle()

    def _loiter_angle_reset(self) -> None:
        lo = self._loiter
        lo.sum_deg = 0.0
        lo.total_deg = 0.0

    def _loiter_angle_update(self, cur) -> None:
        """ArduPlane loiter_angle_update: sum the bearing-to-centre change once on the circle."""
        lo = self._loiter
        nxt = self._tgt.next
        bearing = math.degrees(math.atan2(nxt[0] - cur[0], nxt[1] - cur[1])) % 360.0  # _compass_bearing_deg
        reached = self.l1.wp_circle
        if lo.sum_deg == 0.0 and not reached:
            delta = 0.0
        elif lo.sum_deg == 0.0:
            delta = 0.01
        else:
            delta = _wrap_180(bearing - lo.old_target_bearing_deg)
        lo.old_target_bearing_deg = bearing
        lo.sum_deg += delta * lo.direction

    def _loc_or_here(self, item: NavItem, cur):
        """Item position; a missing position (or 0, 0) means "here", zero altitude means current altitude."""
        if item.pos_enu_m is None:
            return cur
        p = item.pos_enu_m
        return (float(p[0]), float(p[1]), float(p[2]))

    def _loiter_direction_from(self, radius_param: float) -> int:
        if radius_param < 0:
            return -1
        if radius_param > 0:
            return 1
        return -1 if self.loiter_radius_m < 0 else 1

    # -- internals: modes ----------------------------------------------------

    def _enter_mode(self, state: PlaneState, cur) -> None:
        tg = self._tgt
        tg.next_wp_crosstrack = False  # a mode change flies straight to the first target
        self._loiter.start_time_s = None
        self.l1.wp_circle = False
        if self.mode == _AUTO:
            resume, self._resume_index = self._resume_index, None
            fresh = self.mission_state == _COMPLETE or self.active_item is None
            self.mission_state = _RUNNING
            if resume is not None:
                self._advance(state, cur, max(resume, 1))
            elif fresh:
                self._jumps = {}
                self._advance(state, cur, 1)
            else:
                # Resume: restart the active item (ArduPlane MIS_RESTART = 0).
                self._start_nav(self.current_index, self.active_item, state, cur)
        elif self.mode == _RTL:
            self._do_rtl(cur)
        elif self.mode == _LOITER:
            self._loiter.direction = -1 if self.loiter_radius_m < 0 else 1
            tg.prev = cur
            tg.next = cur
            tg.crosstrack = False
            tg.offset_alt_m = 0.0
            self._hold_alt_m = cur[2]
            self._loiter_angle_reset()
        elif self.mode == _GUIDED:
            if self._pending_reposition is None:
                self._set_guided_wp((cur[0], cur[1], cur[2]), cur)
        else:
            self._hold_alt_m = cur[2]
        self.tecs.reset(cur[2])

    def _do_rtl(self, cur) -> None:
        tg = self._tgt
        tg.next_wp_crosstrack = False
        tg.crosstrack = False
        tg.prev = cur
        alt = self.rtl_altitude_m if self.rtl_altitude_m >= 0 else cur[2]
        tg.next = (self._home[0], self._home[1], self._home[2] + alt)
        self._loiter.direction = -1 if self.loiter_radius_m < 0 else 1
        self._loiter.start_time_s = None
        self._loiter_angle_reset()
        self._setup_alt_slope(cur)
        self._tgt.turn_angle_deg = 90.0

    def _set_guided_wp(self, loc, cur) -> None:
        z = loc[2] if math.isfinite(loc[2]) else cur[2]
        self.guided_target_enu_m = (loc[0], loc[1], z)
        self._loiter.direction = -1 if self.loiter_radius_m < 0 else 1
        tg = self._tgt
        tg.prev = cur
        tg.next = self.guided_target_enu_m
        tg.crosstrack = False
        self._setup_alt_slope(cur)
        self._loiter.start_time_s = None
        self._loiter_angle_reset()
        self.l1.wp_circle = False

    def _update_loiter(self, state: PlaneState, cur, radius_param: float, dt_s: float) -> float:
        """ArduPlane update_loiter: fly to the circle (crosstrack when far in AUTO), then circle it."""
        lo = self._loiter
        radius = abs(radius_param)
        if radius <= 1.0:
            radius = abs(self.loiter_radius_m) if abs(self.loiter_radius_m) > 1.0 else 60.0
        lo.radius_m = radius
        tg = self._tgt
        pos, vel = cur, state.vel_enu_mps
        if (
            lo.start_time_s is None
            and self.mode in (_AUTO, _GUIDED)
            and tg.crosstrack
            and self.wp_dist_m > radius * 3.0
        ):
            acc = self.l1.update_waypoint(pos, vel, state.heading_rad, tg.prev, tg.next, dt_s)
        else:
            acc = self.l1.update_loiter(pos, vel, state.heading_rad, tg.next, radius, lo.direction)
        if lo.start_time_s is None:
            if self.l1.wp_circle or _line_path_proportion(tg.prev, tg.next, cur) > 1.0:
                lo.start_time_s = state.t_s
                # On the circle the along-track slope means nothing any more (the
                # projection swings +-radius around the centre): hold the item's altitude.
                tg.offset_alt_m = 0.0
                if self.mode == _GUIDED:
                    self._emit("reached", 0, "Reached guided point")
        return acc

    def _is_heading_lined_up(self, cur, state: PlaneState, target) -> bool:
        """ModeLoiter::isHeadingLinedUp: ground course within 10 deg (+10 per lap) of the bearing to target."""
        centre = self._tgt.next
        r = abs(self.loiter_radius_m)
        if math.hypot(target[0] - centre[0], target[1] - centre[1]) < r * 1.05:
            return True
        bearing = _compass_bearing_deg(cur, target)
        course = math.degrees(math.atan2(state.vel_enu_mps[0], state.vel_enu_mps[1])) % 360.0
        err = abs(_wrap_180(bearing - course))
        expanded = 10.0 * int(abs(self._loiter.sum_deg) // 360.0)
        return err < 10.0 + expanded

    def _verify_loiter_heading(self, cur, state: PlaneState, init: bool) -> bool:
        nxt = self._peek_next_nav_pos(self.current_index + 1)
        if nxt is None:
            return True
        if init:
            self._loiter.sum_deg = 0.0
        return self._is_heading_lined_up(cur, state, nxt)

    # -- internals: mission sequencing ---------------------------------------

    def _next_cmd(self, index: int, increment: bool = True):
        """AP_Mission::get_next_cmd: the first item from ``index``, following DO_JUMPs."""
        guard = 0
        n = len(self.mission)
        while 0 <= index < n and guard < 64:
            guard += 1
            item = self.mission[index]
            if item.command == MAV_CMD_DO_JUMP:
                target = int(item.param1)
                repeat = int(item.param2)
                if target <= 0 or target >= n or target == index:
                    index += 1
                    continue
                done = self._jumps.get(index, 0)
                if repeat < 0 or done < repeat:
                    if increment:
                        self._jumps[index] = done + 1
                        left = "forever" if repeat < 0 else str(repeat - done - 1)
                        self._emit("text", index, f"Jump to #{target}, {left} left")
                    index = target
                    continue
                index += 1
                continue
            return index, item
        return None

    def _advance(self, state: PlaneState, cur, start_index: int) -> None:
        """AP_Mission::advance_current_nav_cmd: start DO items on the way, then the next nav item."""
        idx = start_index
        guard = 0
        while guard < 256:
            guard += 1
            r = self._next_cmd(idx)
            if r is None:
                self._mission_complete(cur)
                return
            idx, item = r
            if item.is_nav:
                if item.command in _SUPPORTED_NAV:
                    self._start_nav(idx, item, state, cur)
                    return
                self._emit("text", idx, f"Skipping invalid cmd #{item.command}")
            else:
                self._start_do(idx, item)
            idx += 1
        self._mission_complete(cur)

    def _mission_complete(self, cur) -> None:
        self.mission_state = _COMPLETE
        self._emit("text", self.current_index, "Mission complete, changing mode to RTL")
        self.mode = _RTL
        self._emit("mode", int(_RTL), FlightMode.RTL.name)
        self._do_rtl(cur)

    def _start_do(self, idx: int, item: NavItem) -> None:
        self._emit("do_started", idx, f"DO cmd {item.command}")
        if item.command == MAV_CMD_DO_CHANGE_SPEED:
            if int(item.param1) == 0:  # airspeed
                if item.param2 == -2.0:
                    self.new_airspeed_mps = None
                elif self.min_airspeed_mps <= item.param2 <= self.max_airspeed_mps:
                    self.new_airspeed_mps = float(item.param2)
                    self._emit("text", idx, f"Set airspeed {item.param2:.0f} m/s")
            self._emit("reached", idx, "")
        else:
            self._emit("text", idx, f"Skipping invalid cmd #{item.command}")

    def _start_nav(self, idx: int, item: NavItem, state: PlaneState, cur) -> None:
        """ArduPlane start_command for nav items; keeps ``item`` as the active copy."""
        self.current_index = idx
        self.active_item = item
        self._condition = 0
        self._loiter.start_time_s = None
        self.l1.wp_circle = False
        self._emit("started", idx, f"Mission: {idx} cmd {item.command}")
        c = item.command
        tg = self._tgt
        if c == MAV_CMD_NAV_TAKEOFF:
            tg.prev = cur
            # Takeoff altitude: the item's z (above home); no position means 30 m.
            self._takeoff_alt_m = float(item.pos_enu_m[2]) if item.pos_enu_m is not None else self._home[2] + 30.0
            self._takeoff_pitch_rad = math.radians(item.param1 if item.param1 > 0 else 4.0)
            self._takeoff_pitch_rad = min(self._takeoff_pitch_rad, math.radians(self.limits.max_pitch_deg))
            tg.next = (cur[0], cur[1], self._takeoff_alt_m)
            tg.offset_alt_m = 0.0
            self._hold_course_rad = None
        elif c == MAV_CMD_NAV_WAYPOINT:
            self._set_next_wp(self._loc_or_here(item, cur), cur)
        elif c in (MAV_CMD_NAV_LOITER_UNLIM, MAV_CMD_NAV_LOITER_TURNS, MAV_CMD_NAV_LOITER_TIME):
            self._set_next_wp(self._loc_or_here(item, cur), cur)
            self._loiter.direction = self._loiter_direction_from(item.param3)
            if c == MAV_CMD_NAV_LOITER_TURNS:
                self._loiter.total_deg = max(item.param1, 0.0) * 360.0
                self._condition = 1
            elif c == MAV_CMD_NAV_LOITER_TIME:
                self._loiter.time_max_s = max(item.param1, 0.0)
                self._condition = 1
        elif c == MAV_CMD_NAV_RETURN_TO_LAUNCH:
            self.mission_state = _STOPPED
            self.mode = _RTL
            self._emit("mode", int(_RTL), FlightMode.RTL.name)
            self._do_rtl(cur)

    def _complete_nav(self, cur, state: PlaneState) -> None:
        idx = self.current_index
        self._emit("reached", idx, f"Reached item #{idx}")
        self._advance(state, cur, idx + 1)

    def _auto_navigate(self, state: PlaneState, cur, dt_s: float):
        """Run (verify) the active item; returns (lat_acc or None, altitude target, climb floor or None)."""
        item = self.active_item
        if self.mission_state != _RUNNING or item is None:
            self.l1.update_level_flight(state.heading_rad)
            return None, cur[2], None
        c = item.command
        tg = self._tgt
        if c == MAV_CMD_NAV_TAKEOFF:
            if self._hold_course_rad is None and (state.groundspeed_mps > 3.0 or not state.on_ground):
                self._hold_course_rad = _HALF_PI - state.course_rad  # compass course locked at speed
            if self._hold_course_rad is not None:
                acc = self.l1.update_heading_hold(self._hold_course_rad, state.vel_enu_mps, state.heading_rad)
            else:
                acc = self.l1.update_level_flight(state.heading_rad)
            climb_floor = None
            if not state.on_ground:
                climb_floor = state.airspeed_mps * math.sin(self._takeoff_pitch_rad)
            if cur[2] > self._takeoff_alt_m:
                self._emit("text", self.current_index, f"Takeoff complete at {cur[2]:.2f}m")
                tg.next = tg.prev = cur
                tg.next_wp_crosstrack = False
                self._hold_course_rad = None
                self._complete_nav(cur, state)
                return acc, cur[2], None
            return acc, self._takeoff_alt_m, climb_floor
        if c == MAV_CMD_NAV_WAYPOINT:
            acc = self._verify_nav_wp(item, state, cur, dt_s)
            return acc, self._sloped_alt(cur), None
        if c in (MAV_CMD_NAV_LOITER_UNLIM, MAV_CMD_NAV_LOITER_TURNS, MAV_CMD_NAV_LOITER_TIME):
            acc = self._update_loiter(state, cur, item.param3, dt_s)
            alt = self._sloped_alt(cur)
            lo = self._loiter
            done = False
            if c == MAV_CMD_NAV_LOITER_TURNS:
                if self.l1.wp_circle:
                    if self._condition != 0:
                        if lo.sum_deg > lo.total_deg and lo.sum_deg > 0.01:
                            self._condition = 0
                            done = self._verify_loiter_heading(cur, state, True)
                    else:
                        done = self._verify_loiter_heading(cur, state, False)
                if done:
                    self._emit("text", self.current_index, "Loiter orbits complete")
            elif c == MAV_CMD_NAV_LOITER_TIME:
                # The timer runs from reaching the circle (update_loiter's start time).
                if lo.start_time_s is None:
                    pass
                elif self._condition != 0:
                    if state.t_s - lo.start_time_s > lo.time_max_s:
                        self._condition = 0
                        done = self._verify_loiter_heading(cur, state, True)
                else:
                    done = self._verify_loiter_heading(cur, state, False)
                if done:
                    self._emit("text", self.current_index, "Loiter time complete")
            if done:
                self._complete_nav(cur, state)
            return acc, alt, None
        self.l1.update_level_flight(state.heading_rad)
        return None, cur[2], None

    def _verify_nav_wp(self, item: NavItem, state: PlaneState, cur, dt_s: float) -> float:
        """ArduPlane verify_nav_wp: L1 along the leg, accept within turn distance or past the finish line."""
        tg = self._tgt
        passby = max(0.0, item.param3)
        acceptance = max(0.0, item.param2)
        nxt = flex_next = tg.next
        prev = tg.prev
        if passby > 0:
            dx, dy = nxt[0] - prev[0], nxt[1] - prev[1]
            d = math.hypot(dx, dy)
            if d > 0:
                flex_next = (nxt[0] + dx / d * passby, nxt[1] + dy / d * passby, nxt[2])
        start = prev if tg.crosstrack else cur
        l1 = self.l1
        acc = l1.update_waypoint(cur, state.vel_enu_mps, state.heading_rad, start, flex_next, dt_s)
        if acceptance <= 0 and passby == 0:
            acceptance = l1.turn_distance(self.wp_radius_m, tg.turn_angle_deg)
        wp_dist = math.hypot(flex_next[0] - cur[0], flex_next[1] - cur[1])
        if wp_dist <= acceptance:
            self._emit("text", self.current_index, f"Reached waypoint #{self.current_index} dist {wp_dist:.0f}m")
            self._complete_nav(cur, state)
        elif _line_path_proportion(prev, flex_next, cur) >= 1.0:
            self._emit("text", self.current_index, f"Passed waypoint #{self.current_index} dist {wp_dist:.0f}m")
            self._complete_nav(cur, state)
        return acc


def simulate_mission(
    model: PlaneModel, navigator: AutoNavigator, state: PlaneState, duration_s: float, dt_s: float = 0.02
) -> Iterator[tuple[PlaneState, list[NavEvent]]]:
    """Closed loop navigator -> model for ``duration_s``; yields (state, events of that step) after every step."""
    steps = int(round(duration_s / dt_s))
    for _ in range(steps):
        cmd = navigator.update(state, dt_s)
        state = model.step(state, cmd, dt_s)
        yield state, navigator.drain_events()


# ---------------------------------------------------------------------------
# Fused loop: the predictor's hot path
# ---------------------------------------------------------------------------


def _fused_leg_ok(model: PlaneModel, nav: AutoNavigator, v: float, on_ground: bool, dt_s: float) -> bool:
    """Whether the next step is one fly_auto_waypoints can fly fused (see there)."""
    item = nav.active_item
    tg = nav._tgt
    return not (
        nav.mode != _AUTO
        or nav.mission_state != _RUNNING
        or item is None
        or item.command != MAV_CMD_NAV_WAYPOINT
        or item.param2 > 0.0  # an acceptance radius or a pass-by distance: not the common case
        or item.param3 > 0.0
        or not tg.crosstrack
        or nav._pending_enter
        or nav._pending_reposition is not None
        or nav._pending_current is not None
        or nav._loiter.sum_deg != 0.0
        or nav.l1.wp_circle
        or nav.tecs.hgt_dem_m is None
        or on_ground
        or not v > 0.0
        or max(1, math.ceil(dt_s / model.max_substep_s - 1e-9)) != 1
    )


def _l1_write_back(l1: L1Controller, lat_acc, l1_dist, xte, nav_bearing, target_bearing, nu, last_nu, xi) -> None:
    l1.lat_acc_mps2 = lat_acc
    l1.l1_dist_m = l1_dist
    l1.crosstrack_error_m = xte
    l1.nav_bearing_rad = nav_bearing
    l1.target_bearing_rad = target_bearing
    l1.bearing_error_rad = nu
    l1.wp_circle = False
    l1._last_nu = last_nu
    l1._xtrack_i = xi


def fly_auto_waypoints(
    model: PlaneModel,
    navigator: AutoNavigator,
    state: PlaneState,
    dt_s: float,
    max_steps: int,
    track: list | None = None,
    seq: list | None = None,
) -> tuple[PlaneState, int]:
    """Up to ``max_steps`` steps of ``navigator.update`` + ``model.step``, fused into one loop.

    The fused case: AUTO flying WAYPOINT legs from a fixed start (crosstrack),
    without an acceptance radius or pass-by distance, in flight, one model
    substep per step; or AUTO circling a NAV_LOITER_UNLIM (the hold at the end
    of a tour, which the autonomy's predictions fly to their horizon), see
    :func:`_fly_loiter_unlim`.  Reaching or passing a waypoint is handled inside (by
    the navigator's own sequencing code); the run stops *before* a step that
    is not in the fused case (so it returns at once when the navigator is not
    in it), after a step that leaves it (another item, a mode change, a
    touchdown), or after ``max_steps``.  The caller runs the ordinary calls
    from there.  The arithmetic is the separate calls' own, operation for
    operation, so the numbers are the same to the last bit; afterwards the
    navigator (events included), its L1 / TECS controllers and the returned
    state are what the separate calls would have left.

    ``track`` (if given) gets the (x, y, z) position [m] after every step,
    ``seq`` the navigator's ``current_index`` after every step.  Returns
    (state after the last step, number of steps flown).

    Why: a Python call per controller per step and a fresh PlaneState /
    ControlCommand / numpy arrays per step cost several times the arithmetic;
    the predictor runs hundreds of steps per prediction and many predictions
    per decision.
    """
    nav = navigator
    if max_steps <= 0 or not dt_s > 0.0:
        return state, 0
    if not _fused_leg_ok(model, nav, state.airspeed_mps, state.on_ground, dt_s):
        if _fused_loiter_ok(model, nav, state.airspeed_mps, state.on_ground, dt_s):
            return _fly_loiter_unlim(model, nav, state, dt_s, max_steps, track, seq)
        return state, 0
    tg = nav._tgt
    lo = nav._loiter
    l1 = nav.l1
    tecs = nav.tecs
    sin, cos, tan, asin, atan, atan2, hypot, exp = (
        math.sin, math.cos, math.tan, math.asin, math.atan, math.atan2, math.hypot, math.exp
    )
    pi = math.pi
    two_pi = _TWO_PI
    half_pi = _HALF_PI
    g = GRAVITY_MPS2
    # -- L1 constants --
    dt_l1 = min(dt_s, 0.1)
    k_l1 = 4.0 * l1.damping * l1.damping
    l1_gain = 0.3183099 * l1.damping * l1.period_s
    xi_gain = l1.xtrack_i_gain
    rad5 = math.radians(5.0)
    indecision = 0.9 * pi
    rad120 = math.radians(120.0)
    xi = l1._xtrack_i
    last_nu = l1._last_nu
    # -- navigator / TECS constants --
    max_roll_nav = nav.limits.max_roll_rad
    n_max_roll_nav = -max_roll_nav
    min_air_nav = nav.min_airspeed_mps
    r_climb = nav.limits.max_climb_rate_mps
    sin_up, sin_down = nav._sin_up, nav._sin_down
    tc = tecs.time_const_s
    margin = tecs.underspeed_margin_mps
    margin_div = max(margin, 1e-3)
    hgt_dem = tecs.hgt_dem_m
    # -- model constants (PlaneModel.step with n = 1, h = dt_s) --
    h = dt_s  # PlaneModel.step's dt_s / n, n = 1
    we, wn = model._wind_e, model._wind_n
    a_v = 1.0 - exp(-h / model.airspeed_tau_s)
    a_g = 1.0 - exp(-h / model.fpa_tau_s)
    phi_max = model.max_roll_rad
    n_phi_max = -phi_max
    rate_max = model.max_roll_rate_rps
    n_rate_max = -rate_max
    roll_tau = model.roll_tau_s
    min_air = model.min_airspeed_mps
    max_air = model.max_airspeed_mps
    mcr = model.max_climb_rate_mps
    gamma_up, gamma_down = model._gamma_up_rad, model._gamma_down_rad
    wind_speed = hypot(we, wn)
    # -- the carried state --
    t = state.t_s
    x, y, z = float(state.pos_enu_m[0]), float(state.pos_enu_m[1]), float(state.pos_enu_m[2])
    ve, vn = float(state.vel_enu_mps[0]), float(state.vel_enu_mps[1])
    vu = float(state.vel_enu_mps[2])
    v = state.airspeed_mps
    psi = state.heading_rad
    phi = state.roll_rad
    gam = state.flight_path_angle_rad
    # After a fused step the ground velocity is the air velocity along psi plus the wind; when the
    # horizontal airspeed beats the wind by 0.2 m/s, update_waypoint's "ground speed < 0.1 or not
    # moving forwards" test is false by a wide margin (the course is > 0.1 deg inside +-90 deg of
    # the heading), so it is skipped.  The caller's state is tested the long way.
    fwd_sure = False
    # The airspeed-dependent limits are recomputed only when the airspeed changes (it settles at
    # the command): same expressions, same values.
    vk_model = None
    gdown = gup = vmax1 = 0.0
    out = track.append if track is not None else None
    out_seq = seq.append if seq is not None else None
    landed = False
    steps = 0
    x0 = y0 = z0 = v0 = t0 = wp_dist = l1_dist = nu1 = nav_bearing = alt = roll_cmd = climb = hgt_rate = 0.0
    lat_acc = xte = nu = 0.0
    l1_done = False  # the last step's L1 state and loiter bearing are written back already
    while True:
        # ---- a leg: constants while it is flown ----
        px, py, _pz = tg.prev
        nx, ny, nz = tg.next
        # L1 line A -> B in NE coordinates (update_waypoint with prev = tg.prev since crosstrack).
        abn, abe = ny - py, nx - px
        ab_len = hypot(abn, abe)
        # Location::line_path_proportion(prev, next, .): the finish line and the altitude slope.
        ldx, ldy = nx - px, ny - py
        ld2 = ldx * ldx + ldy * ldy
        if ab_len < 1.0e-6 or ld2 < 0.001:
            break  # a zero-length leg: accepted in its first step, the ordinary way
        l1_done = False  # the leg's first step is flown (steps < max_steps here)
        nrm = hypot(abn, abe)
        abn, abe = abn / nrm, abe / nrm
        ab_bearing = atan2(abe, abn)
        offset_alt = tg.offset_alt_m
        turn_angle = abs(tg.turn_angle_deg)
        wp_radius = nav.wp_radius_m
        v_target = nav._target_airspeed()
        v_cmd_eff = max(_clamp(v_target, min_air, max_air), min_air)
        vk_tecs = None
        lo_s = hi_s = up = down = 0.0
        under = False
        fac = 1.0
        switched = False
        cur_index = nav.current_index
        while steps < max_steps:
            # ---- AutoNavigator.update -> _verify_nav_wp -> L1Controller.update_waypoint ----
            wp_dist = hypot(nx - x, ny - y)
            gn, ge = vn, ve
            yaw = half_pi - psi
            gs = hypot(gn, ge)
            if not fwd_sure and (gs < 0.1 or not abs((atan2(ge, gn) - yaw + pi) % two_pi - pi) < half_pi):
                gs = 0.1
                gn, ge = cos(yaw) * gs, sin(yaw) * gs
            l1_dist = l1_gain * gs
            if 0.0 > l1_dist:
                l1_dist = 0.0
            an, ae = y - py, x - px
            xte = an * abe - ae * abn
            along = an * abn + ae * abe
            # update_waypoint's "behind A" test; ahead of A (along >= 0) it is false whatever the
            # distance to A, so that is only worked out behind A.
            if (
                along < 0.0
                and (wp_a_dist := hypot(an, ae)) > l1_dist
                and along / (1.0 if 1.0 > wp_a_dist else wp_a_dist) < -0.7071
            ):
                un, ue = an / wp_a_dist, ae / wp_a_dist
                nu = atan2(gn * -ue - ge * -un, gn * -un + ge * -ue)
                nav_bearing = atan2(-ue, -un)
            elif along > ab_len + gs * 3.0:
                bn, be = y - ny, x - nx
                bl = hypot(bn, be)
                if 1e-9 > bl:
                    bl = 1e-9
                un, ue = bn / bl, be / bl
                nu = atan2(gn * -ue - ge * -un, gn * -un + ge * -ue)
                nav_bearing = atan2(-ue, -un)
            else:
                s1 = xte / (0.1 if 0.1 > l1_dist else l1_dist)
                nu1 = asin(-0.7071 if s1 < -0.7071 else 0.7071 if s1 > 0.7071 else s1)
                if xi_gain <= 0.0:
                    xi = 0.0
                elif abs(nu1) < rad5:
                    xi = xi + nu1 * xi_gain * dt_l1
                    xi = -0.1 if xi < -0.1 else 0.1 if xi > 0.1 else xi
                nu1 += xi
                nu = nu1 + atan2(gn * abe - ge * abn, gn * abn + ge * abe)
                nav_bearing = None  # wrap(bearing of A->B + nu1), worked out when written back
            if abs(nu) > indecision and not abs(last_nu) > indecision:
                nu = l1._behind_turn(nu)
            if (
                abs(nu) > indecision
                and abs(last_nu) > indecision
                and abs((atan2(nx - x, ny - y) - yaw + pi) % two_pi - pi) > rad120
                and nu * last_nu < 0.0
            ):
                nu = last_nu
            last_nu = nu
            nu = -1.5708 if nu < -1.5708 else 1.5708 if nu > 1.5708 else nu
            lat_acc = k_l1 * gs * gs / l1_dist * sin(nu)
            # Acceptance within turn_distance, else the finish line through the waypoint.
            d90 = l1_dist if l1_dist < wp_radius else wp_radius
            prop = ((x - px) * ldx + (y - py) * ldy) / ld2
            if wp_dist <= (d90 if turn_angle >= 90.0 else d90 * turn_angle / 90.0):
                switched = "Reached"
            elif prop >= 1.0:
                switched = "Passed"
            if switched:
                # The waypoint is done: the navigator's own sequencing, as in _verify_nav_wp.
                cur = (x, y, z)
                nav._t = t
                nav.wp_dist_m = wp_dist
                lo.old_target_bearing_deg = _compass_bearing_deg(cur, tg.next)
                _l1_write_back(l1, lat_acc, l1_dist, xte,
                               nav_bearing if nav_bearing is not None else (ab_bearing + nu1 + pi) % two_pi - pi,
                               atan2(nx - x, ny - y), nu, last_nu, xi)
                l1_done = True
                # The state this step starts from (the sequencing code is handed it, as in update).
                course = state.course_rad if steps == 0 else atan2(vn, ve)
                pre = _new_state(t, np.array(cur), np.array((ve, vn, vu)), v, psi, course, phi, gam, state.armed, False)
                idx = nav.current_index
                nav._emit("text", idx, f"{switched} waypoint #{idx} dist {wp_dist:.0f}m")
                nav._complete_nav(cur, pre)
                cur_index = nav.current_index
                alt = nav._sloped_alt(cur)
                v_target = nav._target_airspeed()
                v_cmd_eff = max(_clamp(v_target, min_air, max_air), min_air)
                vk_tecs = None
            elif offset_alt == 0.0:
                alt = nz
            else:
                alt = nz - offset_alt * (1.0 - (0.0 if prop < 0.0 else prop))  # prop < 1 here
            roll_cmd = atan(lat_acc / g)
            roll_cmd = n_max_roll_nav if roll_cmd < n_max_roll_nav else max_roll_nav if roll_cmd > max_roll_nav else roll_cmd
            # ---- TecsController.update (climb limits of AutoNavigator._climb_limits) ----
            if v != vk_tecs:
                vk_tecs = v
                vv = min_air_nav if min_air_nav > v else v
                up = vv * sin_up
                up = up if up < r_climb else r_climb
                down = vv * sin_down
                down = down if down < r_climb else r_climb
                lo_s, hi_s = -down * dt_s, up * dt_s
                deficit = v_target - v
                under = deficit > margin
                if under:
                    fac = 1.0 - (deficit - margin) / margin_div
                    fac = 0.0 if fac < 0.0 else 1.0 if fac > 1.0 else fac
            hstep = alt - hgt_dem
            hstep = lo_s if hstep < lo_s else hi_s if hstep > hi_s else hstep
            hgt_dem = hgt_dem + hstep
            hgt_rate = hstep / dt_s
            climb = hgt_rate + (hgt_dem - z) / tc
            climb = -down if climb < -down else up if climb > up else climb
            if climb > 0.0 and under:
                climb *= fac
            # ---- PlaneModel.step (one substep, in flight) ----
            phi_cmd = n_phi_max if roll_cmd < n_phi_max else phi_max if roll_cmd > phi_max else roll_cmd
            x0, y0, z0, v0, t0 = x, y, z, v, t
            v = v + (v_cmd_eff - v) * a_v
            if v != vk_model:
                vk_model = v
                q = mcr / (1e-3 if 1e-3 > v else v)
                by_rate = asin(q if q < 1.0 else 1.0)
                gdown = -(by_rate if by_rate < gamma_down else gamma_down)
                gup = by_rate if by_rate < gamma_up else gamma_up
                vmax1 = 1.0 if 1.0 > v else v
            gc = climb / vmax1
            gam_cmd = asin(-1.0 if gc < -1.0 else 1.0 if gc > 1.0 else gc)
            gam_cmd = gdown if gam_cmd < gdown else gup if gam_cmd > gup else gam_cmd
            rate = (phi_cmd - phi) / roll_tau
            rate = n_rate_max if rate < n_rate_max else rate_max if rate > rate_max else rate
            phi = phi + rate * h
            phi = n_phi_max if phi < n_phi_max else phi_max if phi > phi_max else phi
            gam = gam + (gam_cmd - gam) * a_g
            gam = gdown if gam < gdown else gup if gam > gup else gam
            psi = (psi - g * tan(phi) / vmax1 * h + pi) % two_pi - pi
            vh = v * cos(gam)
            ve = vh * cos(psi) + we
            vn = vh * sin(psi) + wn
            vu = v * sin(gam)
            x += ve * h
            y += vn * h
            z += vu * h
            t = t + dt_s
            steps += 1
            if z <= 0.0 and vu < 0.0:
                # Touchdown, as PlaneModel.step does it; on the ground the fused run is over.
                z = gam = phi = vu = 0.0
                landed = True
            if out is not None:
                out((x, y, z))
            if out_seq is not None:
                out_seq(cur_index)
            if landed or switched:
                break
            fwd_sure = vh - wind_speed > 0.2
        if landed or not switched or steps >= max_steps:
            break
        # After a waypoint switch: go on if the next step is fused too.
        fwd_sure = vh - wind_speed > 0.2
        if not _fused_leg_ok(model, nav, v, False, dt_s):
            break
    if steps == 0:
        return state, 0
    # ---- write back what the separate calls leave behind ----
    # wp_dist and l1_dist still hold the last step's values (a run ends before the next step's).
    nav._t = t0
    nav.wp_dist_m = wp_dist
    nav.target_alt_m = alt
    nav._last_cmd = ControlCommand(roll_cmd, v_target, climb, None)
    nav._nav_raw = (roll_cmd, climb, None, v0, v_target, z0)
    if not l1_done:
        # _loiter_angle_update off the circle: the bearing is remembered, the sum stays 0.
        lo.old_target_bearing_deg = _compass_bearing_deg((x0, y0, z0), tg.next)
        _l1_write_back(l1, lat_acc, l1_dist, xte,
                       nav_bearing if nav_bearing is not None else (ab_bearing + nu1 + pi) % two_pi - pi,
                       atan2(nx - x0, ny - y0), nu, last_nu, xi)
    tecs.hgt_dem_m = hgt_dem
    tecs.hgt_rate_dem_mps = hgt_rate
    # On the ground the course is the heading (v > 0: the airspeed only ever moves toward a positive command).
    course = psi if landed else atan2(vn, ve)
    new_state = PlaneState(t, np.array((x, y, z)), np.array((ve, vn, vu)), v, psi, course, phi, gam, state.armed, landed)
    return new_state, steps


def _fused_loiter_ok(model: PlaneModel, nav: AutoNavigator, v: float, on_ground: bool, dt_s: float) -> bool:
    """Whether the next step is one _fly_loiter_unlim can fly (see there)."""
    item = nav.active_item
    return not (
        nav.mode != _AUTO
        or nav.mission_state != _RUNNING
        or item is None
        or item.command != MAV_CMD_NAV_LOITER_UNLIM
        or nav._pending_enter
        or nav._pending_reposition is not None
        or nav._pending_current is not None
        or nav.tecs.hgt_dem_m is None
        or on_ground
        or not v > 0.0
        or max(1, math.ceil(dt_s / model.max_substep_s - 1e-9)) != 1
    )


def _fly_loiter_unlim(
    model: PlaneModel, nav: AutoNavigator, state: PlaneState, dt_s: float, max_steps: int, track, seq
) -> tuple[PlaneState, int]:
    """fly_auto_waypoints for AUTO on a NAV_LOITER_UNLIM: navigator + model steps in one loop.

    Each step is ``AutoNavigator.update`` (loiter-angle bookkeeping, ``_update_loiter`` with
    ``L1Controller.update_loiter``, the sloped altitude, the roll limit, the climb limits and
    ``TecsController.update``) followed by ``PlaneModel.step`` in flight with one substep,
    written out around the same controller calls, with the same operations in the same
    order (so the same numbers to the last bit); what is skipped is the per-step state and
    command objects and the dispatch.  The crosstrack approach to a far circle (more than 3
    radii away, before the circle is first reached) calls ``L1Controller.update_waypoint`` as
    ``_update_loiter`` does.  The item never completes, so the run goes on to ``max_steps``
    unless the aircraft touches down.  Afterwards the navigator, its controllers and the
    returned state are what the separate calls would have left.
    """
    tg = nav._tgt
    lo = nav._loiter
    l1 = nav.l1
    tecs = nav.tecs
    item = nav.active_item
    sin, cos, tan, asin, atan2, hypot, exp, degrees = (
        math.sin, math.cos, math.tan, math.asin, math.atan2, math.hypot, math.exp, math.degrees
    )
    pi = math.pi
    two_pi = _TWO_PI
    g = GRAVITY_MPS2
    # -- navigator constants (AutoNavigator.update / _update_loiter for this item) --
    radius = abs(item.param3)
    if radius <= 1.0:
        radius = abs(nav.loiter_radius_m) if abs(nav.loiter_radius_m) > 1.0 else 60.0
    radius3 = radius * 3.0
    direction = lo.direction
    nxt = tg.next
    nx, ny = nxt[0], nxt[1]
    crosstrack = tg.crosstrack
    max_roll_nav = nav._max_roll_rad
    min_air_nav = nav.min_airspeed_mps
    r_climb = nav.limits.max_climb_rate_mps
    sin_up, sin_down = nav._sin_up, nav._sin_down
    v_target = nav._target_airspeed()  # nothing in the loop changes the mode or the speed setting
    # -- model constants (PlaneModel.step with n = 1, h = dt_s) --
    h = dt_s
    we, wn = model._wind_e, model._wind_n
    a_v = 1.0 - exp(-h / model.airspeed_tau_s)
    a_g = 1.0 - exp(-h / model.fpa_tau_s)
    phi_max = model.max_roll_rad
    n_phi_max = -phi_max
    rate_max = model.max_roll_rate_rps
    n_rate_max = -rate_max
    roll_tau = model.roll_tau_s
    min_air = model.min_airspeed_mps
    max_air = model.max_airspeed_mps
    mcr = model.max_climb_rate_mps
    gamma_up, gamma_down = model._gamma_up_rad, model._gamma_down_rad
    v_cmd_air = max(_clamp(v_target, min_air, max_air), min_air)
    # -- L1Controller.update_loiter / nav_roll_rad / TecsController.update constants --
    omega = 6.2832 / l1.period_s
    kx = omega * omega
    kv = 2.0 * l1.damping * omega
    k_l1 = 4.0 * l1.damping * l1.damping
    l1_gain = 0.3183099 * l1.damping * l1.period_s
    indecision = 0.9 * math.pi
    rad120 = math.radians(120.0)
    half_pi = _HALF_PI
    atan = math.atan
    tc = tecs.time_const_s
    margin = tecs.underspeed_margin_mps
    margin_div = max(margin, 1e-3)
    hgt_dem = tecs.hgt_dem_m
    hgt_rate = tecs.hgt_rate_dem_mps
    wp_circle = l1.wp_circle
    last_nu = l1._last_nu
    tb = l1.target_bearing_rad
    l1_dist = l1.l1_dist_m
    xte = l1.crosstrack_error_m
    nav_bearing = l1.nav_bearing_rad
    lat_acc = l1.lat_acc_mps2
    bearing_error = l1.bearing_error_rad
    # -- the carried state --
    t = state.t_s
    x, y, z = float(state.pos_enu_m[0]), float(state.pos_enu_m[1]), float(state.pos_enu_m[2])
    ve, vn = float(state.vel_enu_mps[0]), float(state.vel_enu_mps[1])
    vu = float(state.vel_enu_mps[2])
    v = state.airspeed_mps
    psi = state.heading_rad
    phi = state.roll_rad
    gam = state.flight_path_angle_rad
    out = track.append if track is not None else None
    out_seq = seq.append if seq is not None else None
    cur_index = nav.current_index
    landed = False
    steps = 0
    t0 = v0 = z0 = wp_dist = alt = roll_cmd = climb = 0.0
    while steps < max_steps:
        # ---- AutoNavigator.update ----
        wp_dist = hypot(nx - x, ny - y)
        cur = (x, y, z)
        # _loiter_angle_update
        bearing = degrees(atan2(nx - x, ny - y)) % 360.0
        if lo.sum_deg == 0.0 and not wp_circle:
            delta = 0.0
        elif lo.sum_deg == 0.0:
            delta = 0.01
        else:
            delta = _wrap_180(bearing - lo.old_target_bearing_deg)
        lo.old_target_bearing_deg = bearing
        lo.sum_deg += delta * direction
        # _auto_navigate -> _update_loiter
        lo.radius_m = radius
        if lo.start_time_s is None and crosstrack and wp_dist > radius3:
            # The crosstrack approach to a far circle: the waypoint law, called as _update_loiter
            # calls it, on the controller's state as the last step left it.
            l1._last_nu = last_nu
            lat_acc = l1.update_waypoint(cur, (ve, vn, vu), psi, tg.prev, nxt, dt_s)
            tb, l1_dist, xte = l1.target_bearing_rad, l1.l1_dist_m, l1.crosstrack_error_m
            nav_bearing, bearing_error = l1.nav_bearing_rad, l1.bearing_error_rad
            wp_circle, last_nu = l1.wp_circle, l1._last_nu
        else:
            # L1Controller.update_loiter written out
            gn, ge = vn, ve
            yaw = half_pi - psi
            gs = hypot(gn, ge)
            gs = max(gs, 1.0)
            tb = atan2(nx - x, ny - y)
            l1_dist = l1_gain * gs
            an, ae = y - ny, x - nx
            a_len = hypot(an, ae)
            if a_len > 0.1:
                un, ue = an / a_len, ae / a_len
            elif hypot(gn, ge) < 0.1:
                un, ue = cos(yaw), sin(yaw)
            else:
                vl = hypot(gn, ge)
                un, ue = gn / vl, ge / vl
            xtrack_vel_cap = un * ge - ue * gn  # _cross(un, ue, gn, ge)
            ltrack_vel_cap = -(gn * un + ge * ue)
            nu = atan2(xtrack_vel_cap, ltrack_vel_cap)
            if abs(nu) > indecision and not abs(last_nu) > indecision:
                nu = l1._behind_turn(nu)
            if (  # _prevent_indecision
                abs(nu) > indecision
                and abs(last_nu) > indecision
                and abs((tb - yaw + pi) % two_pi - pi) > rad120
                and nu * last_nu < 0.0
            ):
                nu = last_nu
            last_nu = nu
            nu = -half_pi if nu < -half_pi else half_pi if nu > half_pi else nu
            lat_acc_cap = k_l1 * gs * gs / l1_dist * sin(nu)
            xtrack_vel_circ = -ltrack_vel_cap
            xte = xtrack_err_circ = a_len - radius
            lat_acc_circ_pd = xtrack_err_circ * kx + xtrack_vel_circ * kv
            vel_tangent = xtrack_vel_cap * direction
            if ltrack_vel_cap < 0.0 and vel_tangent < 0.0:
                lat_acc_circ_pd = max(lat_acc_circ_pd, 0.0)
            lat_acc_circ_ctr = vel_tangent * vel_tangent / max(0.5 * radius, radius + xtrack_err_circ)
            lat_acc_circ = direction * (lat_acc_circ_pd + lat_acc_circ_ctr)
            nav_bearing = atan2(-ue, -un)
            if xtrack_err_circ > 0.0 and direction * lat_acc_cap < direction * lat_acc_circ:
                lat_acc = lat_acc_cap
                bearing_error = nu
            else:
                lat_acc = lat_acc_circ
                wp_circle = True
                bearing_error = 0.0
        if lo.start_time_s is None and (wp_circle or _line_path_proportion(tg.prev, nxt, cur) > 1.0):
            lo.start_time_s = t
            tg.offset_alt_m = 0.0
        alt = nxt[2] if tg.offset_alt_m == 0.0 else nav._sloped_alt(cur)
        # nav_roll_rad
        roll_cmd = atan(lat_acc / g)
        roll_cmd = -max_roll_nav if roll_cmd < -max_roll_nav else max_roll_nav if roll_cmd > max_roll_nav else roll_cmd
        vv = max(v, min_air_nav)
        up, down = min(r_climb, vv * sin_up), min(r_climb, vv * sin_down)
        # TecsController.update (hgt_dem_m is set: checked by _fused_loiter_ok)
        lo_s, hi_s = -down * dt_s, up * dt_s
        hstep = alt - hgt_dem
        hstep = lo_s if hstep < lo_s else hi_s if hstep > hi_s else hstep
        hgt_dem = hgt_dem + hstep
        hgt_rate = hstep / dt_s
        climb = hgt_rate + (hgt_dem - z) / tc
        climb = -down if climb < -down else up if climb > up else climb
        deficit = v_target - v
        if climb > 0.0 and deficit > margin:
            fac = 1.0 - (deficit - margin) / margin_div
            climb *= 0.0 if fac < 0.0 else 1.0 if fac > 1.0 else fac
        # ---- PlaneModel.step (one substep, in flight) ----
        phi_cmd = n_phi_max if roll_cmd < n_phi_max else phi_max if roll_cmd > phi_max else roll_cmd
        t0, v0, z0 = t, v, z
        v = v + (v_cmd_air - v) * a_v
        q = mcr / (1e-3 if 1e-3 > v else v)
        by_rate = asin(q if q < 1.0 else 1.0)
        gdown = -(by_rate if by_rate < gamma_down else gamma_down)
        gup = by_rate if by_rate < gamma_up else gamma_up
        vmax1 = 1.0 if 1.0 > v else v
        gc = climb / vmax1
        gam_cmd = asin(-1.0 if gc < -1.0 else 1.0 if gc > 1.0 else gc)
        gam_cmd = gdown if gam_cmd < gdown else gup if gam_cmd > gup else gam_cmd
        rate = (phi_cmd - phi) / roll_tau
        rate = n_rate_max if rate < n_rate_max else rate_max if rate > rate_max else rate
        phi = phi + rate * h
        phi = n_phi_max if phi < n_phi_max else phi_max if phi > phi_max else phi
        gam = gam + (gam_cmd - gam) * a_g
        gam = gdown if gam < gdown else gup if gam > gup else gam
        psi = (psi - g * tan(phi) / vmax1 * h + pi) % two_pi - pi
        vh = v * cos(gam)
        ve = vh * cos(psi) + we
        vn = vh * sin(psi) + wn
        vu = v * sin(gam)
        x += ve * h
        y += vn * h
        z += vu * h
        t = t + dt_s
        steps += 1
        if z <= 0.0 and vu < 0.0:
            z = gam = phi = vu = 0.0
            landed = True
        if out is not None:
            out((x, y, z))
        if out_seq is not None:
            out_seq(cur_index)
        if landed:
            break
    if steps == 0:
        return state, 0
    # ---- what the last update leaves behind ----
    l1.lat_acc_mps2 = lat_acc
    l1.l1_dist_m = l1_dist
    l1.crosstrack_error_m = xte
    l1.nav_bearing_rad = nav_bearing
    l1.target_bearing_rad = tb
    l1.bearing_error_rad = bearing_error
    l1.wp_circle = wp_circle
    l1._last_nu = last_nu
    tecs.hgt_dem_m = hgt_dem
    tecs.hgt_rate_dem_mps = hgt_rate
    nav._t = t0
    nav.wp_dist_m = wp_dist
    nav.target_alt_m = alt
    nav._last_cmd = _new_command(roll_cmd, v_target, climb, None)
    nav._nav_raw = (roll_cmd, climb, None, v0, v_target, z0)
    course = psi if landed else atan2(vn, ve)
    return PlaneState(t, np.array((x, y, z)), np.array((ve, vn, vu)), v, psi, course, phi, gam, state.armed, landed), steps
