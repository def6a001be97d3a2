"""Autonomy: one ``step(now, vehicle_state, tracks) -> commands`` for the simulator and the daemon.

The object holds the global plan, the mission flown on the autopilot, the
world (the map plus every building the sensor found, never forgotten), the
progress through the milestones and the decision log.  Each step it

1. folds the vehicle's mission index into milestone progress;
2. adds confirmed tracks of unknown buildings to the world;
3. predicts conflicts along the remaining path (buildings, and aircraft
   propagated with their velocity and covariance) with the local planner;
4. condenses that into a :class:`~autonomy.arbiter.Situation`, asks the
   arbiter for an action and carries it out: a local dodge spliced into the
   mission, a global amendment from the aircraft's position, a speed change,
   or nothing.  A dodge that cannot be built, or whose mission would break an
   invariant, falls back to the global amendment; a failed amendment keeps
   the mission flying and is logged.

A building track the tracker has not confirmed yet (one or two hits of three)
that the predicted flight would meet is answered ahead: the step is made on a
copy of the object as if the track were confirmed, its radius grown by 0.5
more position sigma, and the copy's commands are sent at the scan that
confirms the track inside that cylinder, if nothing else changed and their
flight from the state then meets nothing closer (Autonomy._speculate).
Milestones the answer gave up that the building confirmed leaves safe are
taken back by an amendment after the cooldown (Autonomy._recover).

Mission layout on the autopilot (ArduPilot): seq 0 home, seq 1 NAV_TAKEOFF,
seq 2.. the waypoints of :attr:`Autonomy.mission`.  Its last waypoint is the
*hold* (role "hold", :mod:`autonomy.hold`): a NAV_LOITER_UNLIM near the entry
where the aircraft circles, still in AUTO and still protected, once the tour is
done; only when no hold circle fits in the fence does the mission end with
NAV_RETURN_TO_LAUNCH instead.
A :class:`SetMission` carries the whole waypoint list and the seq to make
current (ArduPlane keeps flying to the old active waypoint until the current
item is set again); the items before ``replace_from_seq`` are unchanged.

Pure: time is passed in, nothing is read from a clock, no I/O.
"""

from __future__ import annotations

import copy
import dataclasses
import math
from dataclasses import dataclass, field
from typing import Protocol, Sequence

import numpy as np

from .arbiter import Action, Arbiter, RuleArbiter, Situation
from .errors import InfeasibleDodgeError, PlanningError
from .flight import _line_path_proportion
from .hold import Hold, hold_candidates, hold_is_clear, plan_hold
from .local import K_SIGMA, DodgeResult, MovingObstacle, conflicts_on_track, plan_dynamic_dodge, plan_static_dodge, turn_then_straight_m
from .predict import PredictedTrack, predict_track
from .planner import (GlobalPlan, _planning_world, edge_breaches_m, mission_from_corners, mission_horizon_s,
                      amendment_base, node_clearance_m, replan_route)
from .scenario import Cylinder, Fence, Scenario
from .world import ObstacleSet, World

FIRST_WAYPOINT_SEQ = 2  # 0 = home, 1 = NAV_TAKEOFF


# In the reason of every decision sent from an answer made ahead (Autonomy._adopted): what tells
# such a decision from one decided at the scan (the step-latency probe counts them by it).
ANSWERED_AHEAD_NOTE = "at the building's first sightings"


@dataclass(frozen=True)
class MissionWaypoint:
    pos_enu_m: np.ndarray  # (3,)
    role: str  # "approach" | "entry" | "path" | "milestone" | "turn" | "return" | "dodge" | "hold"
    milestone: int | None = None  # milestone id (index into plan.all_milestones_m)


@dataclass(frozen=True)
class VehicleState:
    t_s: float
    pos_enu_m: np.ndarray  # (3,)
    vel_enu_mps: np.ndarray  # (3,) ground velocity
    airspeed_mps: float
    mission_seq: int  # the autopilot's current mission item
    mode: str = "AUTO"
    wind_enu_mps: np.ndarray = field(default_factory=lambda: np.zeros(3))  # estimate (ArduPilot WIND)
    roll_rad: float = 0.0  # bank, right wing down positive (ATTITUDE.roll): the turn under way

    @property
    def course_rad(self) -> float:
        v = self.vel_enu_mps
        return math.atan2(float(v[1]), float(v[0]))


class TrackLike(Protocol):
    """What the autonomy reads of a tracked obstacle (sensors.tracker.Track has these)."""

    id: str
    kind: str  # "cylinder" | "sphere"
    pos_enu_m: np.ndarray
    vel_enu_mps: np.ndarray
    pos_cov: np.ndarray
    radius_m: float
    height_m: float | None
    confirmed: bool
    static: bool
    # Optional (read as 0 when absent): consecutive scans without an update, as
    # sensors.tracker.Track.misses; a coasting building brings no news (Autonomy._building_news).
    # misses: int


@dataclass(frozen=True)
class SetMission:
    waypoints: tuple[MissionWaypoint, ...]
    current_seq: int
    replace_from_seq: int
    reason: str


@dataclass(frozen=True)
class SetSpeed:
    airspeed_mps: float
    reason: str


@dataclass(frozen=True)
class Decision:
    t_s: float
    action: str
    reason: str
    kind: str | None  # "speed" | "local" | "global" | None (flight-report counter)
    detail: dict = field(default_factory=dict)


def _intruder(c, moving) -> MovingObstacle | None:
    """The tracked aircraft of a dynamic conflict (None for a building or one no longer tracked)."""
    if c.kind != "dynamic":
        return None
    return next((m for m in moving if m.id == c.obstacle_id), None)


def situation_record(s: Situation) -> dict:
    """A Situation as a JSON-able dict (non-finite numbers as None)."""
    out = {}
    for f in dataclasses.fields(s):
        v = getattr(s, f.name)
        if isinstance(v, (bool, np.bool_)):
            out[f.name] = bool(v)
        elif isinstance(v, (int, float, np.floating, np.integer)):
            out[f.name] = round(float(v), 3) if math.isfinite(float(v)) else None
        else:
            out[f.name] = v
    return out


@dataclass(frozen=True)
class StepResult:
    commands: tuple = ()
    decisions: tuple[Decision, ...] = ()


def _hold_approach_m(tour) -> np.ndarray | None:
    """The last (up to) three waypoints of ``tour`` (the mission without its hold), ENU m: the leg
    the hold's capture is predicted from (autonomy.hold.capture_is_clear); None below two."""
    return np.array([w.pos_enu_m for w in tour[-3:]]) if len(tour) >= 2 else None


@dataclass(frozen=True)
class AutonomyParams:
    horizon_s: float = 25.0  # conflict look-ahead for buildings (predicted flight)
    predict_dt_s: float = 0.1  # step of the flight prediction
    repredict_s: float = 0.5  # the current mission's prediction is refreshed this often
    dynamic_horizon_s: float = 12.0  # and for aircraft: beyond this their prediction is too uncertain to act on
    cooldown_s: float = 1.0  # no two mission changes closer than this ...
    urgent_s: float = 5.0  # ... unless a collision is predicted within this
    known_match_m: float = 10.0  # a tracked building this close to a mapped one is the mapped one
    track_radius_margin_sigmas: float = 2.0  # tracked building radius grown by this many position sigmas
    # Speculation (Autonomy._speculate): a building track the tracker has not confirmed yet that
    # the predicted flight would meet is answered ahead, as if confirmed, on a copy of the
    # autonomy, its radius grown by this many more of its position sigmas; the answer is sent
    # when the track is confirmed inside that cylinder (else the step decides anew) and no older
    # than speculation_max_age_s: the tracker confirms within 5 scans (0.4 s at 10 Hz; a daemon
    # at clock_scale 3, as in the latency bench, counts 1.2 s), and the answer's flight is
    # judged again from the state at confirmation anyway.
    speculate: bool = True
    speculation_margin_sigmas: float = 0.5
    speculation_max_age_s: float = 1.5
    speculation_slack_m: float = 1.0  # the answer's flight from the state now may pass a conflict this much closer
    # Back to cruise speed (no conflict asks for it) only when the flight at cruise keeps the safety
    # clearance plus this much from every obstacle: the predicted flight at a new speed errs by
    # ~0.6 m 1.5 s ahead (unseen draw 1051 / sensor seed 1054: predicted 3.16 m from a building at
    # cruise, flown 2.52 m -- a clearance violation for an optional change).
    speed_return_margin_m: float = 1.0
    # Milestones an answer sent at confirmation gave up, safe for the building confirmed, are taken
    # back by an amendment after the cooldown, tried this many times (again after 2, then 4
    # cooldowns: the aircraft beside the building often reaches no roadmap node at first) before
    # they count unsafe (Autonomy._recover).
    recover_tries: int = 3
    dodge_buffer_extra_m: float = 2.0  # dodges keep d_buff + this (room for tracking error)
    dodge_buffer_steps_m: tuple[float, ...] = (0.0, 10.0, 25.0)  # static dodges retried with these extra buffers
    dodge_earlier_starts: int = 3  # ... and from up to this many waypoints earlier (or the aircraft)
    # An amendment whose predicted flight passes a building or leaves the fence is planned again
    # with that building grown and that fence edge inset, up to this many times in all.  5, not 3
    # (2026-12-24): from mid-leg on every leg, 182 instead of 166 of 186 amendments succeed on
    # wide-834x577 (4: 177); over Monte Carlo and validation 71 instead of 98 fail (68 with the
    # inset capped short of the aircraft, in _global).
    amend_attempts: int = 5
    amend_hold_circles: float = 2.0  # an amendment's predicted flight circles the hold this often
    amend_hold_candidates: int = 8  # other holds tried when only the capture of the hold leaves the fence
    # The escape fan (Autonomy._escape): yaw offsets off the course [deg], tried on both sides
    # smallest first, and how long the aircraft holds the new course before rejoining [s].
    escape_offsets_deg: tuple[float, ...] = (20.0, 35.0, 50.0, 70.0, 90.0, 120.0)
    escape_runs_s: tuple[float, ...] = (6.0, 10.0)
    # ... of which only these many are flown by the prediction: those whose turn-then-straight
    # path clears the obstacle (smallest deviation first), then the best of the others.
    escape_validate_clear: int = 6
    escape_validate_best: int = 2
    escape_min_gain_m: float = 5.0  # a best-effort escape must predict at least this much more miss
    escape_min_gain_urgent_m: float = 1.0  # ... or this much when a collision is predicted within urgent_s
    escape_urgent_run_s: float = 3.0  # and the fan also tries this short hold then
    static_escape_within_s: float = 8.0  # buildings: the fan only when the conflict is this close
    # ... or, further out, for a building the flight would pass within its safety clearance, once
    # this many amendments in a row failed, turning at most far_escape_max_deg off course (one
    # failure is often followed by a route a step later: the threshold sweep's 0.2 run 8 escaped
    # 120 deg off course 21 s before a building, one step before an amendment would have routed
    # round it, and met the head-on aircraft on a straight leg later).
    far_escape_after_failures: int = 2
    far_escape_max_deg: float = 50.0
    # A dodge's predicted flight must stay this far inside the fence (or as far as the aircraft
    # is now, if less): the prediction is 3-6 m off after 3-6 s (measured on the shipped and
    # random scenarios), and a dodge that grazes the edge on the prediction breaches it in flight.
    fence_margin_m: float = 8.0
    intruder_turn_s: float = 4.0  # aircraft are also kept clear of as if they stayed where they are, this long
    # The current mission's predicted flight leaving the fence by more than this within the
    # horizon (a dodge flown earlier made the aircraft meet a later corner at another heading):
    # the rest of the tour is amended inside the fence (Autonomy._fence_watch).
    fence_watch_m: float = 0.0
    # A fence-watch amendment that failed is tried again after cooldown_s, then twice, four and
    # eight times that while it keeps failing on the same mission (each search costs 0.1-0.3 s:
    # Monte Carlo seed 1057 searched 11 times for a breach none could avoid).
    fence_watch_backoff_max: int = 8
    # A predicted breach within fence_margin_m (the prediction's error) gives up no milestone to
    # stay inside, unless it is this close [s]: then it is trusted (validation seeds 5010 and 5059
    # predicted 4.0-4.3 m out 16-20 s ahead, refused every amendment dropping a milestone, and
    # breached by 4.3 and 2.2 m: ArduPlane's fence action ends the survey at any depth).
    fence_watch_trust_s: float = 12.0
    slow_factor: float = 0.75  # SLOW_DOWN flies this share of cruise speed
    fast_factor: float = 1.15


def _amendment_flights(autonomy: "Autonomy", vehicle, i: int, world: World, hold_s, both_ways: bool):
    """``autonomy._amendment_flight`` for one amendment's tries, ``flight(new, hold=None)``, made
    once per distinct amended mission: a try whose growth or inset changed nothing in the route
    (11 of 83 tries in the latency replica) flies the same, so its flight is not predicted again."""
    flown: dict = {}

    def flight(new, hold: Hold | None = None):
        key = (len(new), tuple((np.asarray(w.pos_enu_m, float).tobytes(), w.role) for w in new[i:]),
               None if hold is None else float(hold.loiter_param_m))
        if key not in flown:
            flown[key] = autonomy._amendment_flight(vehicle, i, new, world, hold_s, both_ways, hold)
        return flown[key]

    return flight


@dataclass(frozen=True)
class _Speculation:
    """A step made ahead on a tentative building track (Autonomy._speculate)."""

    shadow: "Autonomy"  # the copy that made it, its state after the step
    result: StepResult  # what it commanded and logged
    track_id: str
    cylinder: Cylinder  # the building it answered (the track's estimate then, grown)
    made_s: float
    state_key: tuple  # Autonomy._state_key when made
    misses_m: dict  # obstacle id -> the closest miss [m] of each conflict on the answer's own flight then
    aircraft: frozenset  # the ids of the aircraft tracked then
    mission_seq: int  # the item the aircraft flew to then


_SET_CURRENT = object()  # a leg origin: where a set-current starts the leg (Autonomy._set_current_origin)


def _same_waypoint(a, b, j: int) -> bool:
    """Whether waypoint ``j`` of two missions is the same (position, role, milestone)."""
    return (j < len(a) and j < len(b) and a[j].role == b[j].role and a[j].milestone == b[j].milestone
            and np.array_equal(a[j].pos_enu_m, b[j].pos_enu_m))


def _cylinder_within(outer: Cylinder, xy, radius_m: float, height_m: float) -> bool:
    """Whether the cylinder (xy, radius_m, height_m) lies inside ``outer``."""
    d = math.hypot(float(xy[0] - outer.center_enu_m[0]), float(xy[1] - outer.center_enu_m[1]))
    return d + radius_m <= outer.radius_m + 1e-9 and height_m <= outer.height_m + 1e-9


class Autonomy:
    """See the module docstring."""

    def __init__(self, scenario: Scenario, plan: GlobalPlan, arbiter: Arbiter | None = None,
                 params: AutonomyParams | None = None):
        self.scenario = scenario
        self.plan = plan
        if arbiter is None:
            # The scenario's arbiter (default: the MDP policy with its searched parameters;
            # ``arbiter = "rules"`` the paper's rules with the defaults).
            from .mdp import configure

            _, arbiter, tuned = configure(scenario, tune_planner=False)
            params = params or tuned
        self.arbiter: Arbiter = arbiter
        self.params = params or AutonomyParams()
        self.map_world = World.known_from(scenario)
        # The run-in from the take-off to the entry flies outside the fence by design: dodges there
        # keep the altitude band and the clearance, not the polygon (Autonomy._dodge_world).
        f = scenario.fence
        big = 1e7
        self._run_in_fence = Fence(np.array([[-big, -big], [big, -big], [big, big], [-big, big]]), (),
                                   f.min_alt_m, f.max_alt_m)
        self._found: dict[str, Cylinder] = {}  # tracked buildings not on the map, by track id
        self._first_found_s: dict[str, float] = {}  # when each of them was first added (s)
        self.mission: tuple[MissionWaypoint, ...] = tuple(
            MissionWaypoint(np.asarray(p, float), r, m)
            for p, r, m in zip(plan.mission_waypoints_m, plan.mission_roles, plan.mission_milestones)
        )
        # Where the aircraft circles when the tour is done (None: no circle fits; the autopilot's
        # RTL ends the mission instead, out of the autonomy's reach).
        try:
            end = self.mission[-1].pos_enu_m if self.mission else None
            arrival = None
            if len(self.mission) >= 2:
                d = self.mission[-1].pos_enu_m - self.mission[-2].pos_enu_m
                arrival = math.atan2(float(d[1]), float(d[0]))
            self.hold: Hold | None = plan_hold(scenario, self.map_world, end, arrival_heading_rad=arrival,
                                               approach_m=_hold_approach_m(self.mission))
        except PlanningError:
            self.hold = None
        self.mission = self._with_hold(self.mission)
        self._previous_mission = self.mission
        self.visited: set[int] = set()
        self.unsafe: set[int] = set(plan.dropped_milestones)
        self.returning = False
        self.finished = False
        self.replans = {"speed": 0, "local": 0, "global": 0}
        self.decisions: list[Decision] = []
        self._last_change_s = -math.inf
        self._amend_retry_s = -math.inf  # a failed amendment is not tried again before this
        self._amend_failures_in_row = 0  # amendments failed since the last mission change
        # (building track id, until [s]): an amendment answering a building found since the last
        # mission change failed with no dodge to fall back on; the steps until then still look for
        # a dodge of it (Autonomy._redodging).
        self._redodge: tuple[str, float] | None = None
        self._takeoff_warned: set[str] = set()  # obstacles told of in the climb below the break-off height
        # Fence watch: (mission it failed on, consecutive failures, not again before) (Autonomy._fence_watch).
        self._fence_watch_failed: tuple = (None, 0, -math.inf, False)  # mission, fails, not before [s], kept milestones
        self._found_at_s = -math.inf  # when the last building not on the map was added
        self._decided_on: Situation | None = None  # the Situation of the decision being logged
        self._dodge_side: int | None = None
        self._last_action: Action | None = None
        self.speed_target_mps = scenario.uav.cruise_speed_mps
        self._hold_stuck_in: World | None = None  # the world in which no other hold fits (said once)
        self._hold_judged: tuple | None = None  # (world, hold, unclear): Autonomy._hold_unclear
        self._speed_held_for: tuple | None = None  # (mission id, target): a refused speed change, said once
        self._speed_before_change = self.speed_target_mps  # what a refused SetSpeed leaves flying
        self._speed_track_cache: tuple | None = None  # (key, made at [s], flight, fence excess [m]): _speed_change_problem
        self._origin: tuple[int, np.ndarray] | None = None  # (seq made current, position then)
        self._track_cache = None
        self._fence_cache = None  # (the prediction, its points outside the fence): Autonomy._fence_watch
        self._vehicle: VehicleState | None = None
        self._milestone_cache = None  # (world, milestone id, unsafe, risk)
        self._speculation: _Speculation | None = None  # a step made ahead on a tentative building track
        self._speculated: dict[str, Cylinder] = {}  # live tentative tracks answered ahead: the cylinder each was
        # Milestones an answer sent at a building's confirmation gave up for the larger building it
        # was made for, which the building confirmed leaves safe: an amendment after the cooldown
        # takes them back into the tour, or counts them unsafe (Autonomy._recover).
        self._recoverable: set[int] = set()
        self._recover_order: tuple[int, ...] = ()  # the tour's milestone order before that answer
        self._recover_failed: tuple[int, float] = (0, -math.inf)  # (tries failed, not again before [s])

    # -- mission bookkeeping -------------------------------------------------

    @property
    def milestone_ids(self) -> tuple[int, ...]:
        return tuple(range(len(self.plan.all_milestones_m)))

    @property
    def all_done(self) -> bool:
        return all(m in self.visited or m in self.unsafe for m in self.milestone_ids)

    @property
    def entry_seq(self) -> int:
        """Mission seq of the entry waypoint: the survey (and the flight report) starts once the
        autopilot has passed it (a run-in "approach" waypoint may come first)."""
        for k, w in enumerate(self.mission):
            if w.role == "entry":
                return FIRST_WAYPOINT_SEQ + k
        return FIRST_WAYPOINT_SEQ

    @property
    def last_waypoint_seq(self) -> int:
        """Seq of the tour's last waypoint: the aircraft is back (circling the hold, or in the
        autopilot's RTL when the mission has none) once the current item is past it."""
        hold = 1 if self.mission and self.mission[-1].role == "hold" else 0
        return FIRST_WAYPOINT_SEQ + len(self.mission) - 1 - hold

    @property
    def hold_seq(self) -> int | None:
        """Seq of the hold's NAV_LOITER_UNLIM (None: the mission ends with RTL)."""
        return FIRST_WAYPOINT_SEQ + len(self.mission) - 1 if self.mission and self.mission[-1].role == "hold" else None

    @property
    def hold_loiter_param_m(self) -> float | None:
        """NAV_LOITER_UNLIM param3 of the hold (radius [m], negative counter-clockwise); None: no hold."""
        return None if self.hold is None else self.hold.loiter_param_m

    def returned(self, mission_seq: int) -> bool:
        """The tour is done and the aircraft is back: past the tour's last waypoint."""
        return self.all_done and mission_seq > self.last_waypoint_seq

    def _holding(self, i: int) -> bool:
        """The autopilot flies (to) the hold circle: the last item of the mission."""
        return i == len(self.mission) - 1 and self.mission[i].role == "hold"

    def _with_hold(self, waypoints) -> tuple[MissionWaypoint, ...]:
        """``waypoints`` ending with the hold (appended when missing)."""
        waypoints = tuple(waypoints)
        if self.hold is None or (waypoints and waypoints[-1].role == "hold"):
            return waypoints
        return waypoints + (MissionWaypoint(np.asarray(self.hold.center_enu_m, float).copy(), "hold"),)

    def initial_mission(self) -> SetMission:
        return SetMission(self.mission, FIRST_WAYPOINT_SEQ, FIRST_WAYPOINT_SEQ, "initial global plan")

    def observe(self, now_s: float, vehicle: VehicleState) -> StepResult:
        """Bookkeeping only (no decision): fold the vehicle's mission item into milestone progress,
        and account for the end of the mission.  The daemon calls it on every telemetry update,
        also while the autopilot flies RTL (when ``step`` is not called)."""
        self._decided_on = None
        i = self._progress(vehicle)
        if vehicle.mission_seq >= FIRST_WAYPOINT_SEQ and (i >= len(self.mission) or self._holding(i)):
            return self._account_mission_end(now_s) or StepResult()
        return StepResult()

    def _account_mission_end(self, now_s: float) -> StepResult | None:
        left = [m for m in self.milestone_ids if m not in self.visited and m not in self.unsafe]
        if not left:
            return None
        # Defensive: every change of the mission accounts for the milestones it removes; one
        # that still slipped out is not flown to any more, and is said so.
        self.unsafe.update(left)
        return self._log(now_s, Action.CONTINUE, f"the mission ended without milestones {left}: counted unsafe", None)

    def replan(self, now_s: float, vehicle: VehicleState, reason: str, *, reorder: bool = False) -> StepResult:
        """An operator's request for a global amendment from where the aircraft is now.
        ``reorder``: the milestones left are flown nearest first (then 2-opt / Or-opt) rather than
        in tour order -- for an aircraft that someone else's mission took elsewhere, where the
        tour order from the item last flown would send it back over ground already covered."""
        self._decided_on = None
        self._vehicle = vehicle
        i = self._progress(vehicle)
        return self._global(now_s, vehicle, i, self.world(), Action.GLOBAL_REPLAN, reason, reorder=reorder)

    def overflown(self, pos_enu_m) -> tuple[int, ...]:
        """Milestones the aircraft at ``pos_enu_m`` (ENU, m) is over, counted visited: those not yet
        visited or unsafe within the camera footprint's radius at its height, and no farther than
        the autopilot's waypoint radius (``uav.wp_radius_m``), horizontally.  For flight that no
        mission item of the autonomy's accounts for (someone else's mission); returns the ids
        newly counted."""
        p = np.asarray(pos_enu_m, float)
        left = [m for m in self.milestone_ids if m not in self.visited and m not in self.unsafe]
        if not left:
            return ()
        footprint_m = float(self.scenario.camera.footprint_radius_m(np.array([max(0.0, float(p[2]))]))[0])
        reach_m = min(footprint_m, self.scenario.uav.wp_radius_m)
        d_m = np.linalg.norm(self.plan.all_milestones_m[left, :2] - p[None, :2], axis=1)
        over = tuple(int(m) for m, d in zip(left, d_m) if d <= reach_m)
        self.visited.update(over)
        return over

    def restore(self, mission, visited=(), unsafe=(), replans=None, hold_loiter_param_m: float | None = None) -> None:
        """Resume from persisted progress (a restarted daemon re-attaching to a flying vehicle).

        A ``mission`` ending with its hold makes that circle the hold (an amendment or a found
        building may have moved it since the plan): its centre, and the radius and direction of
        ``hold_loiter_param_m`` (NAV_LOITER_UNLIM param3 as the vehicle flies it; None: the
        plan's)."""
        mission = tuple(mission)
        if self.hold is not None and mission and mission[-1].role == "hold":
            radius, direction = self.hold.radius_m, self.hold.direction
            # The vehicle's param3 only when it is a radius at all (0, NaN or absurd: the plan's).
            p = float(hold_loiter_param_m) if hold_loiter_param_m is not None else 0.0
            if math.isfinite(p) and 1.0 <= abs(p) <= 10_000.0:
                radius, direction = abs(p), (1 if p > 0 else -1)
            self.hold = Hold(np.asarray(mission[-1].pos_enu_m, float).copy(), radius, direction)
        self.mission = self._with_hold(mission)
        self._previous_mission = self.mission
        self.visited = set(visited)
        self.unsafe = set(unsafe) | set(self.plan.dropped_milestones)
        if replans:
            self.replans.update({k: int(v) for k, v in replans.items() if k in self.replans})
        self._track_cache = None
        self._recoverable = set()  # not in the restored mission, not unsafe: the mission's end counts them
        self._recover_failed = (0, -math.inf)
        self._drop_speculation()

    def mission_rejected(self) -> None:
        """The vehicle refused the last SetMission: the previous mission keeps flying."""
        self.mission = self._previous_mission
        self._drop_speculation()

    def world(self) -> World:
        """The map plus every building found in flight."""
        return self.map_world.with_obstacles(list(self._found.values())) if self._found else self.map_world

    def found_obstacles(self) -> ObstacleSet:
        return ObstacleSet.from_obstacles(list(self._found.values()))

    # -- the step -------------------------------------------------------------

    def step(self, now_s: float, vehicle: VehicleState, tracks: Sequence[TrackLike] = ()) -> StepResult:
        """One decision: ``tracks`` are the tracker's live tracks (tentative ones too: a building
        track about to be confirmed is answered ahead, :meth:`_speculate`; only confirmed tracks
        are acted on)."""
        if self._speculation is not None:
            adopted, keep, _ = self._adopted(self._speculation, now_s, vehicle, tracks)
            if adopted is not None:
                return adopted
            if not keep:
                self._drop_speculation()
        res = self._step(now_s, vehicle, tracks)
        if res.commands or res.decisions:
            self._drop_speculation()  # made on a state this step has changed
        elif self.params.speculate and self._speculation is None:
            self._speculation = self._speculate(now_s, vehicle, tracks)
        return res

    def _step(self, now_s: float, vehicle: VehicleState, tracks: Sequence[TrackLike]) -> StepResult:
        self._decided_on = None
        self._vehicle = vehicle
        i = self._progress(vehicle)
        if self._ingest(now_s, tracks):
            self._found_at_s = now_s
        moving = self._moving(tracks)
        if vehicle.mission_seq < FIRST_WAYPOINT_SEQ:
            # Taking off: the autopilot flies NAV_TAKEOFF; a mission change now would skip it
            # (setting a later item current), and a prediction from the ground means nothing --
            # unless the climb is about to meet an obstacle (_takeoff_watch).
            return self._takeoff_watch(now_s, vehicle, moving)
        if i >= len(self.mission):  # past the last waypoint: the autopilot's RTL is flying
            ended = self._account_mission_end(now_s)
            if ended is not None:
                return ended
            if self.all_done and not self.finished:
                self.finished = True
                return self._log(now_s, Action.CONTINUE, "tour complete: the autopilot returns home (RTL)", None)
            return StepResult()
        if self._holding(i):
            logged = self._account_mission_end(now_s) or StepResult()
            if self.all_done and not self.finished:
                self.finished = True
                c = self.hold.center_enu_m
                done = self._log(now_s, Action.CONTINUE, f"tour complete: holding on a {self.hold.radius_m:.0f} m "
                                 f"circle at ({c[0]:.0f}, {c[1]:.0f}) m, still watching for obstacles", None)
                logged = StepResult((), logged.decisions + done.decisions)
            if not moving and not self._found_since_change:
                # The circle was chosen clear of every known building; only news can threaten it.
                return logged
            if self._found_since_change and not hold_is_clear(self.scenario, self.world(), self.hold):
                moved = self._moved_hold(now_s)
                if moved is not None:
                    return moved
        cooling = now_s - self._last_change_s < self.params.cooldown_s
        redodge = self._redodge if self._redodge is not None and now_s < self._redodge[1] else None
        if cooling and not self._found_since_change and not moving and redodge is None:
            return StepResult()
        world = self.world()
        track = self._predicted(now_s, vehicle, i)
        conflicts = self._conflicts(track, world, moving)
        moved = self._hold_moved_ahead(now_s, vehicle, i, conflicts)
        if moved is not None:
            return moved
        redo_only = False  # a step that only looks for the dodge of a building whose amendment failed
        if cooling:
            # The cooldown keeps the mission from thrashing, but not against a collision that
            # is about to happen: a building that popped up right ahead, an aircraft closing in;
            # nor against a building first found since the change, which no step has answered
            # yet (news, not a second thought on the same picture).
            c0 = conflicts[0] if conflicts else None
            if c0 is None:
                return StepResult()
            answered = self._new_since_change(c0) or (c0.t_s <= self.params.urgent_s and c0.miss_distance_m < 0.0)
            redo_only = not answered and self._redodging(c0, redodge)
            if not (answered or redo_only):
                return StepResult()
        if not conflicts and not cooling:
            watched = self._fence_watch(now_s, vehicle, i, world, track, moving)
            if watched is not None:
                return watched
            if self._recoverable and not self._sighting(tracks):
                recovered = self._recover(now_s, vehicle, i, world)
                if recovered.commands or recovered.decisions:
                    return recovered
        situation, dodge = self._situation(vehicle, i, world, moving, conflicts, track)
        self._decided_on = situation
        dodge_error = dodge if isinstance(dodge, str) else None
        dodge = dodge if isinstance(dodge, tuple) else None
        if redo_only:
            # Only the dodge of the building whose amendment failed (Autonomy._redodge): the arbiter
            # chose the amendment, which waits out the cooldown; its fallback is this dodge.
            if dodge is None:
                return StepResult()
            c0 = conflicts[0]
            why = (f"the amendment failed: {c0.kind} obstacle predicted {c0.miss_distance_m:.1f} m from the path "
                   f"in {c0.t_s:.1f} s, a dodge valid now")
            return self._dodge_command(now_s, i, dodge, why, f"{why}: dodging ({dodge[3]})")
        action, reason = self.arbiter.decide(situation)
        returned_log = ()
        if action is Action.RETURN:
            # Returning is bookkeeping (the tour already ends at the entry): log it and decide
            # again on the same situation now returning, so a conflict found in this very step
            # is answered in it, not a step later.
            self.returning = True
            returned_log = self._log(now_s, action, reason, None).decisions
            situation = dataclasses.replace(situation, returning=True)
            self._decided_on = situation
            action, reason = self.arbiter.decide(situation)
            if action is Action.RETURN:
                return StepResult((), returned_log)
        news = bool(conflicts) and self._new_since_change(conflicts[0])
        if action in (Action.GLOBAL_REPLAN, Action.SKIP_MILESTONE) and now_s < self._amend_retry_s:
            res = StepResult()  # the last amendment failed moments ago: the dodge or the escape below, if any
        else:
            res = self._act(now_s, vehicle, i, world, moving, situation, dodge, dodge_error, action, reason)
        if (not res.commands and conflicts and dodge is not None
                and action in (Action.GLOBAL_REPLAN, Action.SKIP_MILESTONE)):
            # The arbiter preferred an amendment and it failed (it would wait out the cooldown,
            # and the aircraft keep flying at the obstacle): the feasible dodge now instead.
            c0 = conflicts[0]
            why = f"the amendment failed: {c0.kind} obstacle predicted {c0.miss_distance_m:.1f} m from the path in {c0.t_s:.1f} s"
            extra = self._dodge_command(now_s, i, dodge, why, f"{why}: dodging ({dodge[3]})")
            res = StepResult(res.commands + extra.commands, res.decisions + extra.decisions)
        if not res.commands and conflicts and action in (Action.GLOBAL_REPLAN, Action.SKIP_MILESTONE):
            extra = self._escape_after_failure(now_s, vehicle, i, world, moving, conflicts[0], situation, res)
            res = StepResult(res.commands + extra.commands, res.decisions + extra.decisions)
        if not res.commands and news and conflicts[0].kind == "static" and any("amendment_failed" in d.detail for d in res.decisions):
            # A building just found, its amendment failed and no dodge of it was valid from here (the
            # aircraft beside it often reaches no roadmap node, and a dodge's validation fails on a
            # turn it is in).  The amendment waits out the cooldown; the dodge, 10-30 ms, is looked
            # for again at every step until then instead of the aircraft flying on at the building
            # for the whole cooldown (the latency bench: 0.5 s at 3x, 1.35 s at 1x, before a dodge
            # the step after it found valid).
            self._redodge = (str(conflicts[0].obstacle_id), now_s + self.params.cooldown_s)
        return StepResult(res.commands, returned_log + res.decisions) if returned_log else res

    @staticmethod
    def _redodging(c, redodge) -> bool:
        """Whether conflict ``c`` is with the building whose amendment failed (Autonomy._redodge)."""
        return redodge is not None and c.kind == "static" and str(c.obstacle_id) == redodge[0]

    @staticmethod
    def _moving(tracks) -> list[MovingObstacle]:
        """The confirmed aircraft tracks, as the local planner propagates them."""
        return [MovingObstacle(np.asarray(t.pos_enu_m, float), np.asarray(t.vel_enu_mps, float), float(t.radius_m),
                               np.asarray(t.pos_cov, float), t.id)
                for t in tracks if t.kind == "sphere" and t.confirmed]

    def _takeoff_watch(self, now_s, vehicle: VehicleState, moving) -> StepResult:
        """NAV_TAKEOFF flies straight on at its climb until the take-off altitude; a building or an
        aircraft in the buffer of that climb within the horizon breaks the take-off off (the first
        waypoint set current: from the next step on the mission is protected as any leg is).  The
        known buildings were checked before arming (autonomy.takeoff); this answers the ones found
        and the aircraft met in the climb."""
        alt_m = float(vehicle.pos_enu_m[2])
        if vehicle.mission_seq != FIRST_WAYPOINT_SEQ - 1:
            return StepResult()
        low = alt_m < self.scenario.uav.takeoff_breakoff_min_alt_m
        if not low and now_s - self._last_change_s < self.params.cooldown_s:
            return StepResult()  # broken off already: the command is on its way
        v = np.asarray(vehicle.vel_enu_mps, float)
        if float(np.hypot(v[0], v[1])) < 0.5 * self.scenario.uav.cruise_speed_mps:
            return StepResult()
        top_m = float(self.scenario.entry_enu_m[2])
        t = np.arange(0.0, self.params.horizon_s + 1e-9, self.params.predict_dt_s)
        pos = np.asarray(vehicle.pos_enu_m, float)[None, :] + t[:, None] * np.array([v[0], v[1], 0.0])
        climb = max(float(v[2]), 0.0)
        pos[:, 2] = np.minimum(alt_m + climb * t, max(top_m, alt_m))
        # The take-off completes at the top and the aircraft turns to the mission, which the steps
        # then predict: straight on only until then (at least urgent_s, the turn starts slowly).
        t_top = (top_m - alt_m) / climb if climb > 0.1 else math.inf
        keep = t <= max(t_top, self.params.urgent_s)
        t, pos = t[keep], pos[keep]
        conflicts = self._conflicts((t, pos, np.zeros(len(t), int)), self.world(), moving)
        if not conflicts:
            return StepResult()
        c = conflicts[0]
        if low:
            return self._takeoff_warning(now_s, c, alt_m)
        reason = (f"{c.kind} obstacle predicted {c.miss_distance_m:.1f} m from the take-off climb in {c.t_s:.1f} s: "
                  f"take-off broken off at {alt_m:.0f} m, flying the mission from its first waypoint")
        cmd = self._set_mission(self.mission, FIRST_WAYPOINT_SEQ, FIRST_WAYPOINT_SEQ, reason)
        return self._command(now_s, Action.DODGE_YAW, reason, cmd)

    def _takeoff_warning(self, now_s, c, alt_m: float) -> StepResult:
        """An obstacle in the way of the climb below uav.takeoff_breakoff_min_alt_m: no manoeuvre this
        close to the ground (the take-off holds its heading and climbs on), but the operator is told
        at once -- a pilot may take over -- once per obstacle; the watch breaks the take-off off
        from that height on if the obstacle is still in the way."""
        key = str(c.obstacle_id)
        if key in self._takeoff_warned:
            return StepResult()
        self._takeoff_warned.add(key)
        floor_m = self.scenario.uav.takeoff_breakoff_min_alt_m
        reason = (f"{c.kind} obstacle predicted {c.miss_distance_m:.1f} m from the take-off climb in {c.t_s:.1f} s, "
                  f"at {alt_m:.0f} m: below {floor_m:.0f} m the climb goes on straight (no turn this close to the "
                  f"ground); broken off from {floor_m:.0f} m if still in the way")
        # detail "warning": the daemon publishes it as a warning event (an operator's cue), not a decision.
        return self._log(now_s, Action.CONTINUE, reason, None, {"warning": True})

    def _fence_watch(self, now_s, vehicle, i, world, track, moving=()) -> StepResult | None:
        """No obstacle in the way, but the current mission's predicted flight leaves the fence within
        the horizon: amend the rest of the tour (the amendment's whole predicted flight is kept
        inside the fence, :meth:`_global`).  ArduPlane answers a breach with its fence action (RTL),
        which ends the survey.  Outside the arbiter: the breach is an invariant of the mission, as the
        hold's clearance is, not a state the policy weighs.  Not before the entry (the run-in may
        start outside the fence), not on the hold (chosen inside it), not from outside the fence."""
        if self._before_entry(vehicle) or self._holding(i) or not len(track[0]) or self._track_cache is None:
            return None
        # Which points of the prediction lie outside: once per prediction (every repredict_s),
        # not every step (0.2-0.4 ms each on 250 points: the daemon's CPU budget).
        fence = self.scenario.fence
        full = self._track_cache[2]
        if self._fence_cache is None or self._fence_cache[0] is not full:
            self._fence_cache = (full, tuple(~fence.contains_xy(f.pos_m[:, :2]) for f in full.both_ways()))
        # The step's track is a suffix of the prediction (its age dropped); the other way's too.
        age = now_s - self._track_cache[1]
        beyond, t_out, other_only = 0.0, math.inf, False
        for k, (f, out) in enumerate(zip(full.both_ways(), self._fence_cache[1])):
            keep = f.t_s >= age
            if not out[keep].any():
                continue
            b = float(edge_breaches_m(fence.polygon_enu_m, f.pos_m[keep][out[keep]]).max(initial=0.0))
            if b > beyond:
                other_only = k == 1 and beyond <= self.params.fence_watch_m
                beyond, t_out = b, float(f.t_s[keep][int(np.argmax(out[keep]))] - age)
        if beyond <= 0.0 or not bool(fence.contains_xy(np.asarray(vehicle.pos_enu_m, float)[:2])):
            return None
        if beyond <= self.params.fence_watch_m:
            return None
        keep_milestones = self._fence_watch_keeps_milestones(beyond, t_out)
        if self._fence_watch_backing_off(now_s, keep_milestones):
            return None
        failed_on, fails, _, failed_keeping = self._fence_watch_failed
        which = "predicted flight turning the other way at a target behind" if other_only else "predicted flight"
        reason = f"{which} leaves the fence by {beyond:.1f} m in {t_out:.1f} s: amending the global path"
        mission = self.mission
        res = self._global(now_s, vehicle, i, world, Action.GLOBAL_REPLAN, reason,
                           keep_milestones=keep_milestones, both_ways=other_only, fence_answer=True)
        if res.commands:
            self._fence_watch_failed = (None, 0, -math.inf, False)
            return res
        fails = fails + 1 if failed_on is mission and failed_keeping == keep_milestones else 1
        wait = self.params.cooldown_s * min(2 ** (fails - 1), self.params.fence_watch_backoff_max)
        self._fence_watch_failed = (mission, fails, now_s + wait, keep_milestones)
        if t_out <= self.params.fence_watch_trust_s:
            # No amendment keeps inside and the breach is near enough to be trusted: ArduPlane's
            # fence action (RTL) would end the survey there.  One point off the course that the
            # predicted flight keeps inside is the last answer before flying on out.
            esc = self._fence_escape(vehicle, i, world, moving, both_ways=other_only)
            if isinstance(esc, tuple):
                why = f"predicted flight leaves the fence by {beyond:.1f} m in {t_out:.1f} s, the amendment failed"
                extra = self._dodge_command(now_s, i, esc, why, f"{why}: escaping ({esc[3]})")
                if extra.commands:
                    self._fence_watch_failed = (None, 0, -math.inf, False)
                return StepResult(res.commands + extra.commands, res.decisions + extra.decisions)
        return res

    def _fence_escape(self, vehicle, i, world, moving, both_ways: bool = False):
        """The fence watch's last answer: one dodge point off the current course (the escape fan's
        yaw offsets, smallest first, both sides; a turn at R_min then ``escape_runs_s`` straight,
        :func:`autonomy.local.turn_then_straight_m`) inserted before item i, the rest of the
        mission kept, taken when the spliced mission's predicted flight meets no obstacle and keeps
        inside the fence by its margin (:meth:`_flight_conflicts`; ``both_ways``: on either flight
        when it meets a target straight behind, as the watch judged the breach).  Returns (insert_at,
        remove_to, DodgeResult, note) or the one-line reason none exists."""
        tries = [(cd, run_s) for cd in self._yaw_escapes(vehicle) for run_s in self.params.escape_runs_s]
        found, _ = self._escape_tries(vehicle, i, i, world, moving, tries, both_ways=both_ways)
        if found is not None:
            return found[:3] + (found[3] + ", inside the fence",)
        return "no point off the course keeps the predicted flight inside the fence"

    def _fence_watch_keeps_milestones(self, beyond_m: float, t_out_s: float) -> bool:
        """Whether the fence watch's amendment must keep every milestone: a breach deeper than the
        prediction's error (fence_margin_m), or one close enough to be trusted (fence_watch_trust_s),
        ends the survey on the real autopilot (its fence action at any depth), so its amendment may
        give up milestones to stay inside; a shallow breach far ahead is no reason to."""
        return beyond_m <= self.params.fence_margin_m and t_out_s > self.params.fence_watch_trust_s

    def _fence_watch_backing_off(self, now_s: float, keep_milestones: bool) -> bool:
        """Whether the fence watch waits: the same mission's amendment failed moments ago (the
        backoff of fence_watch_backoff_max), unless this search may give up milestones where that
        one could not (a different search)."""
        failed_on, _, not_before, failed_keeping = self._fence_watch_failed
        return failed_on is self.mission and now_s < not_before and (keep_milestones or not failed_keeping)

    def _escape_after_failure(self, now_s, vehicle, i, world, moving, c, situation, res: StepResult) -> StepResult:
        """The arbiter's amendment gave nothing (``res``: this step's result so far; often the
        aircraft, next to a building that just appeared, reaches no roadmap node) while ``c`` is
        predicted: the escape fan is the last answer before doing nothing -- for a conflict within
        static_escape_within_s, or for a building the flight would pass within its safety clearance
        (or hit) further out once the amendment failed in this step and far_escape_after_failures
        times in a row, then a clear and gentle escape only (validation 5002: a run-in turn cutting
        through a known building 21 s ahead failed ten amendments in a row, and the fan was tried
        only 8 s before it)."""
        pp = self.params
        far = c.t_s > pp.static_escape_within_s
        if far and not (c.kind == "static" and c.miss_distance_m < self.scenario.planner.safety_clearance_m
                        and any("amendment_failed" in d.detail for d in res.decisions)
                        and self._amend_failures_in_row >= pp.far_escape_after_failures):
            return StepResult()
        k = min(i + int(c.path_index), len(self.mission) - 1)
        esc = self._escape(vehicle, i, world, moving, c, k, "the amendment failed", far_ahead=far)
        if not isinstance(esc, tuple):
            return StepResult()
        self._decided_on = situation
        why = f"{c.kind} obstacle predicted {c.miss_distance_m:.1f} m from the path in {c.t_s:.1f} s, the amendment failed"
        return self._dodge_command(now_s, i, esc, why, f"{why}: escaping ({esc[3]})")

    def _dodge_command(self, now_s, i, dodge, why: str, reason: str) -> StepResult:
        """Fly ``dodge`` (insert_at, remove_to, DodgeResult, note) as a yaw or pitch dodge decided
        by the autonomy itself (a fallback, not the arbiter's action); nothing if it breaks an
        invariant of the mission."""
        cmd = self._apply_dodge(i, dodge, why)
        if cmd is None:
            return StepResult()
        action = Action.DODGE_PITCH if dodge[2].kind == "pitch" else Action.DODGE_YAW
        return self._command(now_s, action, reason, cmd, detail={"kind": dodge[2].kind})

    def _act(self, now_s, vehicle, i, world, moving, situation, dodge, dodge_error, action, reason) -> StepResult:
        """Carry out the arbiter's action."""
        if action is Action.CONTINUE:
            cruise = self.scenario.uav.cruise_speed_mps
            if not situation.conflict and abs(self.speed_target_mps - cruise) > 1e-6:
                # The conflict cleared at the speed flown now; at cruise speed the same mission
                # turns wider and meets an aircraft at another time (Monte Carlo 1051: back to
                # cruise 1.3 s before a building 3.6 s ahead that no dodge could answer).
                problem = self._speed_change_problem(now_s, vehicle, i, world, moving, cruise, static_only=False,
                                                     margin_m=self.params.speed_return_margin_m)
                if problem is not None:
                    return self._speed_held(now_s, cruise, problem)
                self._speed_told(cruise)
                return self._command(now_s, Action.CONTINUE, "conflict cleared: back to cruise speed",
                                     SetSpeed(cruise, "conflict cleared"))
            return StepResult()
        if action is Action.RETURN:
            self.returning = True
            return self._log(now_s, action, reason, None)
        if action in (Action.DODGE_YAW, Action.DODGE_PITCH, Action.DODGE_SPEED):
            if dodge is not None:
                cmd = self._apply_dodge(i, dodge, reason)
                if cmd is not None:
                    return self._command(now_s, action, f"{reason} ({dodge[3]})", cmd, detail={"kind": dodge[2].kind})
            reason += "; the dodge broke an invariant: amending the global path instead"
            action = Action.GLOBAL_REPLAN
        if dodge_error and action is Action.GLOBAL_REPLAN:
            reason += f" ({dodge_error})"
        if action in (Action.GLOBAL_REPLAN, Action.SKIP_MILESTONE):
            return self._global(now_s, vehicle, i, world, action, reason)
        if action in (Action.SLOW_DOWN, Action.SPEED_UP):
            factor = self.params.slow_factor if action is Action.SLOW_DOWN else self.params.fast_factor
            target = self.scenario.uav.cruise_speed_mps * factor
            if abs(target - self.speed_target_mps) < 1e-6:
                return StepResult()  # already flying that speed
            # A speed change answers an aircraft; it must not carry the mission's turns into a
            # building or out of the fence (faster turns are wider).
            problem = self._speed_change_problem(now_s, vehicle, i, world, moving, target, static_only=True)
            if problem is not None:
                return self._speed_held(now_s, target, f"{reason}; not changed: {problem}", action)
            self._speed_told(target)
            return self._command(now_s, action, reason, SetSpeed(target, reason))
        return self._log(now_s, action, reason + " (not carried out by this autonomy)", None)

    def _speed_change_problem(self, now_s: float, vehicle: VehicleState, i: int, world: World, moving,
                              target_mps: float, *, static_only: bool, margin_m: float = 0.0) -> str | None:
        """None when the current mission flown at ``target_mps`` [m/s] (predicted over the horizon)
        keeps the safety clearance (+ ``margin_m``) from every building (and, unless ``static_only``,
        every aircraft) and breaches the fence no deeper than it does at the speed flown now; else why not.

        Asked every step while the aircraft flies slow with nothing in the way: the flight at
        ``target_mps`` is predicted as often as the current mission's own (every repredict_s), its
        conflicts with the obstacles as tracked now judged at every call."""
        key = (id(self.mission), vehicle.mission_seq, self.speed_target_mps, target_mps)
        c = self._speed_track_cache
        if c is None or c[0] != key or now_s - c[1] > self.params.repredict_s:
            flight = self._predict(vehicle, self.mission[i:], self._leg_origin(vehicle, i), airspeed_target_mps=target_mps)
            beyond_m = 0.0
            if not self._before_entry(vehicle):  # the run-in may lie outside the fence by design
                poly = self.scenario.fence.polygon_enu_m
                now_m = float(edge_breaches_m(poly, self._predicted(now_s, vehicle, i)[1]).max(initial=0.0))
                new_m = float(edge_breaches_m(poly, flight.pos_m).max(initial=0.0))
                beyond_m = new_m if new_m > now_m + 1.0 else 0.0
            c = (key, now_s, flight, beyond_m)
            self._speed_track_cache = c
        _, made_s, flight, beyond_m = c
        keep = flight.t_s >= now_s - made_s
        bad = self._conflicts((flight.t_s[keep] - (now_s - made_s), flight.pos_m[keep], flight.index[keep]), world,
                              () if static_only else moving,
                              buffer_m=self.scenario.planner.safety_clearance_m + margin_m)
        if bad:
            b = bad[0]
            return (f"at {target_mps:.1f} m/s the flight would pass {b.miss_distance_m:.1f} m from "
                    f"{b.kind} obstacle {b.obstacle_id} in {b.t_s:.1f} s")
        if beyond_m > 0.0:
            return f"at {target_mps:.1f} m/s the flight would leave the fence by {beyond_m:.1f} m (more than now)"
        return None

    def _speed_told(self, target_mps: float) -> None:
        """A SetSpeed to ``target_mps`` is returned: predictions fly it from now on."""
        self._speed_before_change = self.speed_target_mps
        self.speed_target_mps = target_mps
        self._speed_held_for = None

    def speed_rejected(self) -> None:
        """The vehicle refused the last SetSpeed: it flies the speed it was told before, and the
        predictions (the speed changes' checks among them) must too."""
        self.speed_target_mps = self._speed_before_change

    def _speed_held(self, now_s: float, target_mps: float, why: str, action: Action = Action.CONTINUE) -> StepResult:
        """The speed change to ``target_mps`` refused for ``why``: said once per mission and
        target (the step asks again every cycle, and says nothing new)."""
        key = (id(self.mission), round(target_mps, 3))
        if self._speed_held_for == key:
            return StepResult()
        self._speed_held_for = key
        return self._log(now_s, action, f"keeping {self.speed_target_mps:.1f} m/s: {why}", None,
                         {"speed_held_mps": self.speed_target_mps})

    # -- prediction ------------------------------------------------------------------

    def _before_entry(self, vehicle: VehicleState) -> bool:
        """Still flying to the entry (from the take-off, perhaps outside the fence, where the
        roadmap reaches nothing): amendments start at the entry, dodges never skip it."""
        return vehicle.mission_seq <= self.entry_seq

    def _leg_origin(self, vehicle: VehicleState, i: int):
        """Where the autopilot's current L1 leg starts: as the last set-current of this item left it
        (:meth:`_set_current_origin`), else the previous mission waypoint."""
        if self._origin is not None and self._origin[0] == vehicle.mission_seq:
            return self._origin[1]
        return self.mission[i - 1].pos_enu_m if i >= 1 else None

    def _hold_unclear(self) -> bool:
        """Whether the hold's circle is no longer clear in the current world (judged once per
        world and hold: a World is a value, the same object until a building is found)."""
        world = self.world()
        judged = self._hold_judged
        if judged is None or judged[0] is not world or judged[1] is not self.hold:
            judged = (world, self.hold, not hold_is_clear(self.scenario, world, self.hold))
            self._hold_judged = judged
        return judged[2]

    def _hold_moved_ahead(self, now_s: float, vehicle: VehicleState, i: int, conflicts) -> StepResult | None:
        """A building found near the hold before the aircraft gets there: the hold moves now, one
        item, the current item and the flight to it kept -- unless ``conflicts`` (the current
        mission's) meet something before the hold: that is answered first, the hold at a later
        step.  Left to the conflict search, the flight's circles of the hold met the building and
        each amendment of the tour grew that building until no route was left ("no flyable path
        from the aircraft back to the entry": 5 of 68 buildings placed 250-550 m ahead on
        dtu-paper's legs), the mission held meanwhile."""
        if self._holding(i) or self.hold_seq is None or not self._hold_unclear():
            return None
        hold_index = len(self.mission) - 1 - i  # in the prediction's waypoint indices
        if any(int(c.path_index) < hold_index for c in conflicts):
            return None
        return self._moved_hold(now_s, current_seq=vehicle.mission_seq)

    def _moved_hold(self, now_s: float, current_seq: int | None = None) -> StepResult | None:
        """A building found in flight touches the hold circle: hold elsewhere (nearest clear circle).
        ``current_seq``: the item the autopilot flies, kept current (default: the hold itself).
        None when no other circle fits (said once per world)."""
        world = self.world()
        try:
            new = plan_hold(self.scenario, world, self.mission[-2].pos_enu_m if len(self.mission) > 1 else None,
                            self.hold.radius_m, approach_m=_hold_approach_m(self.mission[:-1]))
        except PlanningError as exc:
            if self._hold_stuck_in is world:
                return None
            self._hold_stuck_in = world
            return self._log(now_s, Action.CONTINUE, f"the hold circle is no longer clear and no other fits ({exc})", None)
        self.hold = new
        wps = self.mission[:-1] + (MissionWaypoint(np.asarray(new.center_enu_m, float).copy(), "hold"),)
        hold_seq = FIRST_WAYPOINT_SEQ + len(self.mission) - 1
        current = hold_seq if current_seq is None else current_seq
        cmd = self._set_mission(wps, current, min(current, hold_seq), "hold circle moved clear of a found building")
        return self._command(now_s, Action.CONTINUE, cmd.reason, cmd)

    def _set_current_origin(self, vehicle: VehicleState, i: int, new_mission, flying_i: int | None = None):
        """Where the L1 leg to ``new_mission[i]`` starts once that mission is set current at index i.

        ArduPlane's set_next_WP on a set-current keeps cross-tracking: the new leg runs from the
        waypoint the autopilot was flying to (the current mission's item ``flying_i``, by default
        i), not from where the aircraft is, and its altitude slopes from that waypoint's altitude;
        only when the aircraft is already past the new waypoint along that line does it start from
        here (None).  Predicting the new leg from the aircraft's position instead is tens of
        metres wrong within seconds when the old target lies off the new course."""
        flying_i = i if flying_i is None else flying_i
        if flying_i >= len(self.mission) or i >= len(new_mission):
            return None
        old = self.mission[flying_i].pos_enu_m
        # The navigator's own test (1 also when the same target is set again: restarted from here).
        past = _line_path_proportion(old, new_mission[i].pos_enu_m, vehicle.pos_enu_m) >= 1.0
        return None if past else np.asarray(old, float).copy()

    def _predict(self, vehicle: VehicleState, waypoints, origin, horizon_s: float | None = None,
                 loiter_max_s: float | None = None, both_ways: bool = False, hold: Hold | None = None,
                 airspeed_target_mps: float | None = None) -> PredictedTrack:
        """The predicted flight of ``waypoints``; a last waypoint of role "hold" is circled as
        ``hold`` (default: the autonomy's hold); flown at ``airspeed_target_mps`` (default: the
        speed the autopilot was last told)."""
        hold = self.hold if hold is None else hold
        loiter_r = hold.loiter_param_m if (hold is not None and len(waypoints) and waypoints[-1].role == "hold") else None
        return predict_track(
            self.scenario.uav, vehicle.wind_enu_mps, vehicle.pos_enu_m, vehicle.vel_enu_mps, vehicle.airspeed_mps,
            np.array([w.pos_enu_m for w in waypoints]).reshape(-1, 3), leg_origin_m=origin,
            horizon_s=self.params.horizon_s if horizon_s is None else horizon_s, dt_s=self.params.predict_dt_s,
            wp_radius_m=self.scenario.uav.wp_radius_m,
            airspeed_target_mps=self.speed_target_mps if airspeed_target_mps is None else airspeed_target_mps,
            loiter_last_radius_m=loiter_r,
            roll_rad=float(vehicle.roll_rad),
            loiter_max_s=loiter_max_s,
            both_ways=both_ways,
        )

    def _predicted(self, now_s: float, vehicle: VehicleState, i: int):
        """The predicted flight of the current mission from the vehicle (re-predicted at most every
        ``repredict_s`` unless the mission or the item changed); times shifted to now."""
        # A speed change is a new flight too: turns at 30 m/s are 1.8x as wide as at 0.75 of it.
        key = (id(self.mission), vehicle.mission_seq, self.speed_target_mps)
        c = self._track_cache
        if c is None or c[0] != key or now_s - c[1] > self.params.repredict_s:
            # Both ways at a target straight behind: the fence watch judges both (_fence_watch).
            c = (key, now_s, self._predict(vehicle, self.mission[i:], self._leg_origin(vehicle, i), both_ways=True))
            self._track_cache = c
        age = now_s - c[1]
        tr = c[2]
        keep = tr.t_s >= age
        return tr.t_s[keep] - age, tr.pos_m[keep], tr.index[keep]

    def _conflicts(self, track, world: World, moving, buffer_m: float | None = None):
        t, pos, idx = track
        d_buff = self.scenario.planner.safety_clearance_m if buffer_m is None else buffer_m
        out = conflicts_on_track(t, pos, idx, world.obstacles, (), d_buff, static_ids=self._static_ids(world))
        if moving:
            near = t <= self.params.dynamic_horizon_s
            out += conflicts_on_track(t[near], pos[near], idx[near], ObstacleSet(), moving, d_buff)
            # An aircraft can turn: for the next few seconds the aircraft keeps clear of where each
            # intruder is now too, not only of where its velocity takes it (one on a back-and-forth
            # route reversed 1.9 s before it met an aircraft that had closed in behind it).
            soon = t <= self.params.intruder_turn_s
            if soon.any():
                still = [MovingObstacle(m.pos_m, np.zeros(3), m.radius_m, m.pos_cov, m.id) for m in moving]
                seen = {c.obstacle_id for c in out if c.kind == "dynamic"}
                out += tuple(c for c in conflicts_on_track(t[soon], pos[soon], idx[soon], ObstacleSet(), still, d_buff)
                             if c.obstacle_id not in seen)
        return tuple(sorted(out, key=lambda c: c.t_s))

    def _flight_conflicts(self, vehicle: VehicleState, i: int, new_mission, world: World, moving,
                          both_ways: bool = False, leg_origin=_SET_CURRENT):
        """(conflicts, how far [m] beyond the fence) on the predicted flight of ``new_mission`` set
        current at index i, its leg starting at ``leg_origin`` [m, ENU] (None: from here; by
        default where the set-current starts it, :meth:`_set_current_origin`); ``both_ways``: on
        either flight when it meets a target straight behind (PredictedTrack.other_way)."""
        fence = self.scenario.fence
        bad: tuple = ()
        beyond = 0.0
        if leg_origin is _SET_CURRENT:
            leg_origin = self._set_current_origin(vehicle, i, new_mission)
        for tr in self._predict(vehicle, new_mission[i:], leg_origin, both_ways=both_ways).both_ways():
            out = float(edge_breaches_m(fence.polygon_enu_m, self._from_entry(tr, new_mission, i)).max(initial=0.0))
            if out <= 0.0 and self.params.fence_margin_m > 0.0:
                here = float(fence.distance_to_edge_m(vehicle.pos_enu_m[:2])) if bool(fence.contains_xy(vehicle.pos_enu_m[:2])) else 0.0
                margin = min(self.params.fence_margin_m, here)
                if margin > 0.0:
                    out = max(0.0, margin - float(fence.distance_to_edge_m(tr.pos_m[:, :2]).min()))
            beyond = max(beyond, out)
            bad += self._conflicts((tr.t_s, tr.pos_m, tr.index), world, moving)
        return tuple(sorted(bad, key=lambda c: c.t_s)), beyond

    @staticmethod
    def _from_entry(tr: PredictedTrack, mission, i: int) -> np.ndarray:
        """The predicted points of ``mission`` (flown from index i) from its entry on: the run-in
        before it lies outside the fence by design, the fence is judged after it."""
        e = next((q for q, w in enumerate(mission) if w.role == "entry"), None)
        if e is None or i > e:
            return tr.pos_m
        return tr.pos_m[tr.index > e - i]

    def _dodge_fence(self, vehicle: VehicleState) -> Fence:
        """The fence a dodge keeps to: the scenario's, or before the entry the altitude band only (a
        dodge there lies before the entry, on the run-in outside the fence: one that would skip the
        entry is refused, Autonomy._validated)."""
        return self._run_in_fence if self._before_entry(vehicle) else self.scenario.fence

    def _dodge_world(self, vehicle: VehicleState, world: World) -> World:
        """``world`` with :meth:`_dodge_fence` (the same obstacles)."""
        if not self._before_entry(vehicle):
            return world
        return World(self._run_in_fence, world.obstacles)

    def _flies_clear(self, vehicle: VehicleState, i: int, new_mission, world: World, moving,
                     both_ways: bool = False) -> str | None:
        """None when the predicted flight of ``new_mission`` (set current at index i) keeps the
        safety clearance from every obstacle and stays inside the fence; else what it would hit."""
        bad, beyond = self._flight_conflicts(vehicle, i, new_mission, world, moving, both_ways)
        if beyond > 0.0 and not bad:
            return f"its predicted flight leaves the fence by {beyond:.1f} m"
        if bad:
            c = bad[0]
            return f"its predicted flight passes {c.miss_distance_m:.1f} m from {c.kind} obstacle {c.obstacle_id} in {c.t_s:.1f} s"
        return None

    # -- internals ---------------------------------------------------------------

    def _progress(self, vehicle: VehicleState) -> int:
        i = max(0, vehicle.mission_seq - FIRST_WAYPOINT_SEQ)
        for w in self.mission[: min(i, len(self.mission))]:
            if w.milestone is not None:
                self.visited.add(w.milestone)
        return i

    @property
    def _found_since_change(self) -> bool:
        return self._found_at_s > self._last_change_s

    def _new_since_change(self, conflict) -> bool:
        """Whether ``conflict`` is with a building first found after the last mission change."""
        sid = conflict.obstacle_id
        if conflict.kind != "static" or not isinstance(sid, str) or not sid.startswith("track-"):
            return False
        return self._first_found_s.get(sid[6:], -math.inf) > self._last_change_s

    def _track_sigma_m(self, t: TrackLike) -> float:
        """A track's horizontal position sigma [m] (the mean of its two axes' variances)."""
        return math.sqrt(max(float(np.trace(np.asarray(t.pos_cov)[:2, :2])) / 2.0, 0.0))

    def _track_cylinder(self, t: TrackLike) -> tuple[np.ndarray, float, float]:
        """(centre xy [m], radius [m], height [m]) a building track adds to the world: its radius
        grown by track_radius_margin_sigmas position sigmas; no height known: above the fence."""
        radius = float(t.radius_m) + self.params.track_radius_margin_sigmas * self._track_sigma_m(t)
        height = float(t.height_m) if t.height_m else self.scenario.fence.max_alt_m + 100.0
        return np.asarray(t.pos_enu_m, float)[:2].copy(), radius, height

    def _unmapped(self, cyl: list) -> np.ndarray:
        """Per building track of ``cyl``: not one of the map's (none closer than known_match_m)."""
        known = self.map_world.obstacles
        if not cyl or not len(known.cyl_radius_m):
            return np.ones(len(cyl), bool)
        xys = np.array([np.asarray(t.pos_enu_m, float)[:2] for t in cyl])
        # All at once (the same norms as one track at a time).
        return ~np.any(np.linalg.norm(known.cyl_xy_m[None, :, :] - xys[:, None, :], axis=2) - known.cyl_radius_m
                       < self.params.known_match_m, axis=1)

    def _building_news(self, tracks) -> list[tuple[str, Cylinder, bool]]:
        """(track id, cylinder, first time) for each confirmed building track not on the map that the
        world lacks or has more than 0.5 m smaller (radius or height): what :meth:`_ingest` adds.

        A building track coasting (missed at its last scans: out of range, or out of view) brings
        no news once found: its covariance then grows with the constant-velocity model's velocity
        uncertainty, which a building does not have (seen 3 times: sigma 0.6 m at the last hit, 2.2 m
        after 1 s of coasting, 4.1 m after 2 s), and the cylinder grown by it would be kept for
        the rest of the flight -- 7 m wider after a 2 s coast -- and would count as a new
        building at every scan it grows by 0.5 m."""
        cyl = [t for t in tracks if t.kind == "cylinder" and t.confirmed
               and not (getattr(t, "misses", 0) and t.id in self._found)]
        news = []
        for t, free in zip(cyl, self._unmapped(cyl)):
            if not free:
                continue
            xy, radius, height = self._track_cylinder(t)
            old = self._found.get(t.id)
            if old is None or radius > old.radius_m + 0.5 or height > old.height_m + 0.5:
                r = max(radius, old.radius_m) if old else radius
                h = max(height, old.height_m) if old else height
                news.append((t.id, Cylinder(xy, r, h, known=False, name=f"track-{t.id}"), old is None))
        return news

    def _ingest(self, now_s: float, tracks) -> bool:
        """Add confirmed tracks of buildings that are not on the map; never remove one."""
        news = self._building_news(tracks)
        for tid, cyl, first in news:
            if first:
                self._first_found_s[tid] = now_s
            self._found[tid] = cyl
        return bool(news)

    # -- speculation ---------------------------------------------------------------

    def _state_key(self, vehicle: VehicleState) -> tuple:
        """What a speculation is made on: a command, a decision logged, a building found, a
        milestone counted unsafe or another speed told since make it stale (the item flown is
        judged apart, :meth:`_adopted`)."""
        return (("mission", id(self.mission)), ("decisions", len(self.decisions)),
                ("last change", self._last_change_s), ("found", self._found_at_s, tuple(self._found)),
                ("speed", self.speed_target_mps), ("unsafe", len(self.unsafe)),
                ("returning", self.returning), ("finished", self.finished), ("hold", id(self.hold)))

    def _speculate(self, now_s: float, vehicle: VehicleState, tracks) -> "_Speculation | None":
        """This step made again, on a copy of the autonomy, as if a tentative building track that the
        current mission's predicted flight would meet were confirmed now (its radius grown by
        speculation_margin_sigmas more position sigmas); None when there is no such track or the
        copy commands nothing.  :meth:`_adopted` sends the copy's commands at the scan that
        confirms the track inside that cylinder, with the same aircraft tracked, if its flight
        from the state then meets no obstacle closer than its flight judged now did.

        Why: an amendment is 100-300 ms of route search and predicted flights; made at the track's
        first scans, the tracker's confirmation (3 hits, 0.2 s at 10 Hz) is answered at once
        instead.  One copy per step, one per track while its estimate stays inside."""
        if vehicle.mission_seq < FIRST_WAYPOINT_SEQ:
            return None
        tentative = [t for t in tracks if t.kind == "cylinder" and not t.confirmed and t.id not in self._found]
        if self._speculated:  # only live tentative tracks can be answered again
            live = {t.id for t in tentative}
            self._speculated = {k: c for k, c in self._speculated.items() if k in live}
        if not tentative:
            return None
        i = self._progress(vehicle)
        if i >= len(self.mission):
            return None
        p = self.params
        d_buff = self.scenario.planner.planning_clearance_m + p.dodge_buffer_extra_m
        t_s, pos, _ = self._predicted(now_s, vehicle, i)
        near = pos[t_s <= p.horizon_s]
        for t, free in zip(tentative, self._unmapped(tentative)):
            if not free:
                continue
            xy, radius, height = self._track_cylinder(t)
            radius += p.speculation_margin_sigmas * self._track_sigma_m(t)
            tried = self._speculated.get(t.id)
            if tried is not None and _cylinder_within(tried, xy, radius, height):
                continue  # answered ahead already (the copy commanded nothing) and the estimate stays inside
            miss = np.hypot(near[:, 0] - xy[0], near[:, 1] - xy[1]) - radius
            if not np.any((miss < d_buff) & (near[:, 2] < height + d_buff)):
                continue
            cyl = Cylinder(xy, radius, height, known=False, name=f"track-{t.id}")
            self._speculated[t.id] = cyl
            key = self._state_key(vehicle)
            shadow = self._copy()
            shadow._found[t.id] = cyl
            shadow._first_found_s[t.id] = now_s
            shadow._found_at_s = now_s
            res = shadow._step(now_s, vehicle, tracks)
            if not res.commands:
                return None
            # The answer's own flight from this state: at confirmation it is judged against it.
            moving = self._moving(tracks)
            misses = shadow._closest_misses_m(vehicle, i, moving) if shadow.mission is not self.mission else {}
            return _Speculation(shadow, res, t.id, cyl, now_s, key, misses, frozenset(m.id for m in moving),
                                vehicle.mission_seq)
        return None

    def _adopted(self, spec: "_Speculation", now_s: float, vehicle: VehicleState, tracks) -> tuple:
        """(this step's result, keep the speculation, why in a few words): the speculation's commands when its track is
        confirmed inside the cylinder it was answered for, nothing else changed (the same aircraft
        tracked; with any, a mission change alone) and the mission it sets, predicted from the
        state now, meets no obstacle more than speculation_slack_m closer than it did from the
        state it was made on; (None, True) while the track is still tentative inside that
        cylinder; (None, False): stale, the step decides anew."""
        age = now_s - spec.made_s
        if not 0.0 <= age <= self.params.speculation_max_age_s:
            return None, False, "stale: too old"
        key = self._state_key(vehicle)
        if key != spec.state_key:
            return None, False, "stale: " + ", ".join(a[0] for a, b in zip(key, spec.state_key) if a != b) + " changed"
        moving = self._moving(tracks)
        if frozenset(m.id for m in moving) != spec.aircraft:
            return None, False, "stale: another set of aircraft"  # the copy did not decide on it
        t = next((t for t in tracks if t.id == spec.track_id and t.kind == "cylinder"), None)
        if t is None:
            return None, False, "the track is gone"
        xy, radius, height = self._track_cylinder(t)
        if not _cylinder_within(spec.cylinder, xy, radius, height):
            return None, False, "the track moved out of the building answered"
        sets = [c for c in spec.result.commands if isinstance(c, SetMission)]
        commands = spec.result.commands
        flying_i = None  # the item the autopilot flies to, when the answer is set current before it
        if vehicle.mission_seq != spec.mission_seq:
            # Items passed meanwhile (a turn polygon's points lie 20-30 m apart; at the SITL's 3x, 2-3
            # of 50 answers in the latency bench).  An answer that leaves them as they were is made
            # current from the item flown to now.  One that changed some is made current at its
            # first item ahead of the aircraft (:meth:`_rebase`): its flight from this state, from
            # the leg ArduPlane starts, is judged below as any answer's is.  Making it again would hold the confirmation up 40-70 ms, deciding anew 100-300 ms.
            # Refused, the step answers the track again from here while it is tentative
            # (Autonomy.step).
            if vehicle.mission_seq < spec.mission_seq or len(sets) != len(commands) or not sets:
                return None, False, "stale: the answer changes an item passed since"
            passed = range(spec.mission_seq - FIRST_WAYPOINT_SEQ, vehicle.mission_seq - FIRST_WAYPOINT_SEQ)
            changed = next((j for j in passed if not _same_waypoint(sets[-1].waypoints, self.mission, j)), None)
            current_seq = vehicle.mission_seq
            if changed is not None:
                k = self._rebase(vehicle, sets[-1], changed)
                if isinstance(k, str):
                    return None, False, f"stale: the answer changes an item passed since ({k})"
                flying_i, current_seq = vehicle.mission_seq - FIRST_WAYPOINT_SEQ, FIRST_WAYPOINT_SEQ + k
            commands = tuple(dataclasses.replace(c, current_seq=current_seq if flying_i is not None
                                                 else max(c.current_seq, current_seq)) for c in commands)
            sets = list(commands)
        if not t.confirmed:
            return None, True, ""
        if any(tid != t.id for tid, _, _ in self._building_news(tracks)):
            return None, False, "stale: another building found"  # at this scan: the copy did not see it
        if moving and len(sets) != len(commands):
            return None, False, "stale: a speed change"  # answers aircraft, whose estimates moved since
        shadow = spec.shadow
        found = Cylinder(xy, radius, height, known=False, name=f"track-{t.id}")
        # Milestones the answer gave up that the building confirmed leaves safe: within the node
        # clearance of the larger building answered, or dropped by a route search that the
        # building a sigma smaller lets keep them (Monte Carlo 1008: one of ten, 2.9 points of
        # coverage; in the latency bench 3 of 50 samples, 37-60 m from the building).  Deciding
        # anew would cost a global amendment (100-300 ms of flight on towards the building); the
        # answer keeps clear of the larger one, so it is sent now and they are taken back by an
        # amendment after the cooldown (Autonomy._recover), off the collision's clock.
        shadow._found[t.id] = found  # the world as confirmed (the answer keeps clear of the larger one)
        given_up = sorted(shadow.unsafe - self.unsafe)
        safe_again: list[int] = []
        if given_up:
            clear_m = np.atleast_1d(shadow.world().clearance_m(self.plan.all_milestones_m[given_up]))
            need_m = node_clearance_m(self.scenario)
            safe_again = [m for m, c in zip(given_up, clear_m) if c >= need_m]
        if safe_again:
            shadow.unsafe.difference_update(safe_again)
            shadow._recoverable.update(safe_again)
            shadow._recover_order = tuple(w.milestone for w in self.mission if w.milestone is not None)
        shadow._first_found_s[t.id] = now_s
        shadow._found_at_s = now_s
        if sets:
            # Set current now, from here: its leg, and its flight judged again from this state.
            i = sets[-1].current_seq - FIRST_WAYPOINT_SEQ
            origin = self._set_current_origin(vehicle, i, shadow.mission, flying_i)
            shadow._origin = (sets[-1].current_seq,
                              origin if origin is not None else np.asarray(vehicle.pos_enu_m, float).copy())
            shadow._track_cache = None
            # The answer met its own criteria on the state it was made on (an amendment's fence
            # test is not a dodge's margin; a hold moved clear may still leave a conflict to the
            # next step) and the fence watch judges the mission flown at every step: what the
            # older state can have hidden is a building met closer, or one not met then.
            # Set current before the item flown, the leg starts at that item (ArduPlane cross-tracks
            # from its target), not where the answer was judged from when made.
            now_m = shadow._closest_misses_m(vehicle, i, moving, origin if flying_i is not None else _SET_CURRENT)
            if any(m < spec.misses_m.get(k, math.inf) - self.params.speculation_slack_m for k, m in now_m.items()):
                return None, False, "its flight from the state now meets an obstacle closer"
        if commands:
            shadow._last_change_s = now_s
        if shadow._amend_retry_s >= spec.made_s:
            shadow._amend_retry_s += age
        note = f" (answered {age:.2f} s ahead, {ANSWERED_AHEAD_NOTE})"
        if flying_i is not None:
            note += "; items it changed were passed since: set current at its first item ahead"
        if safe_again:
            note += f"; milestones {safe_again}, given up for the building answered, are safe for the one confirmed: taken back after the cooldown"
        decisions = tuple(dataclasses.replace(d, t_s=now_s, reason=d.reason + note) for d in spec.result.decisions)
        log, visited = self.decisions, self.visited
        self.__dict__.update(shadow.__dict__)
        log.extend(decisions)
        self.decisions = log
        self.visited |= visited  # milestones passed meanwhile
        self._progress(vehicle)
        self._vehicle = vehicle
        self._speculation = None
        return StepResult(commands, decisions), False, "sent"

    def _rebase(self, vehicle: VehicleState, cmd: SetMission, changed: int) -> int | str:
        """Where to set current an answer that changed items from index ``changed`` on, which the
        aircraft has passed since the answer was made: the index of its first item from ``changed``
        on that lies ahead of the aircraft, beyond the acceptance radius (the items before it lay
        between the aircraft then and where it flies now: a dodge's turn points are sampled from
        the position it was made at).  Or why it cannot: a milestone or a dodge point would be
        skipped, a milestone passed since would be flown back to (one the answer changed), or one
        of the answer's items before the item flown would count visited (:meth:`_progress`)."""
        flying_i = vehicle.mission_seq - FIRST_WAYPOINT_SEQ
        if any(w.milestone is not None for w in self.mission[changed:flying_i]):
            return "a milestone passed"
        pos = np.asarray(vehicle.pos_enu_m, float)[:2]
        ground = np.asarray(vehicle.vel_enu_mps, float)[:2]
        radius_m = self.scenario.uav.wp_radius_m
        for k in range(changed, len(cmd.waypoints)):
            w = cmd.waypoints[k]
            to_item = np.asarray(w.pos_enu_m, float)[:2] - pos
            if float(np.hypot(*to_item)) > radius_m and float(to_item @ ground) > 0.0:
                if any(v.milestone is not None for v in cmd.waypoints[k:flying_i]):
                    return "a milestone before the item flown"
                return k
            if w.milestone is not None or w.role in ("dodge", "hold"):
                return f"its {w.role} item {k} is not ahead"
        return "no item of it ahead"

    def _sighting(self, tracks) -> bool:
        """Whether a building not found yet is being sighted (a tentative track, maybe answered
        ahead): news a search of 100-300 ms that only regains coverage must not hold up."""
        return self._speculation is not None or any(t.kind == "cylinder" and not t.confirmed and t.id not in self._found
                                                    for t in tracks)

    def _recover(self, now_s: float, vehicle: VehicleState, i: int, world: World) -> StepResult:
        """Take the milestones of _recoverable back into the tour: a global amendment from here
        (the milestones in the tour's order before the answer gave them up, as a decision anew
        would have kept them) that keeps every milestone of the tour.  A failed one is tried again
        (recover_tries in all, after 2 and then 4 cooldowns), then they count unsafe, as the
        answer sent at the building's confirmation counted them, and at once when the tour is
        returning.  Called with no conflict predicted, the cooldown over and no building
        being sighted (:meth:`_sighting`): the aircraft flies a mission that is safe, this only
        regains coverage."""
        flown = {w.milestone for w in self.mission[i:]}
        back = sorted(m for m in self._recoverable if m not in self.visited and m not in self.unsafe and m not in flown)
        self._recoverable = set(back)
        if not back:
            self._recover_failed = (0, -math.inf)
            return StepResult()
        if self.returning:
            return self._recovery_given_up(now_s, back, "the tour is returning")
        fails, not_before_s = self._recover_failed
        if now_s < max(not_before_s, self._amend_retry_s):
            return StepResult()
        reason = (f"milestones {back}, given up for a building answered ahead of its confirmation, are safe "
                  "for the building confirmed: amending the global path to take them back")
        # It answers no conflict: a failure holds up none (no cooldown, no count towards the far escape).
        res = self._global(now_s, vehicle, i, world, Action.GLOBAL_REPLAN, reason, keep_milestones=True,
                           extra_milestones=back, order=self._recover_order, answers_conflict=False)
        if res.commands:
            self._recoverable, self._recover_failed = set(), (0, -math.inf)
            return res
        fails += 1
        if fails >= self.params.recover_tries:
            given_up = self._recovery_given_up(now_s, back, f"{fails} amendments failed")
            return StepResult(res.commands, res.decisions + given_up.decisions)
        self._recover_failed = (fails, now_s + self.params.cooldown_s * 2.0 ** fails)
        return res

    def _recovery_given_up(self, now_s: float, back: list[int], why: str) -> StepResult:
        self.unsafe.update(back)
        self._recoverable, self._recover_failed = set(), (0, -math.inf)
        return self._log(now_s, Action.CONTINUE, f"milestones {back}, given up for a building answered ahead: "
                         f"not taken back ({why}), counted unsafe", None)

    def _drop_speculation(self) -> None:
        """Forget the answer made ahead: it was made on a state that is gone, so its track, while
        still tentative, is answered again (Autonomy._speculate skips tracks in _speculated)."""
        if self._speculation is not None:
            self._speculated.pop(self._speculation.track_id, None)
            self._speculation = None

    def _closest_misses_m(self, vehicle: VehicleState, i: int, moving, leg_origin=_SET_CURRENT) -> dict:
        """Obstacle id -> the closest miss [m] of its conflicts on the predicted flight of this
        autonomy's mission set current at index i (both ways at a target straight behind), its leg
        starting at ``leg_origin`` (:meth:`_flight_conflicts`)."""
        bad, _ = self._flight_conflicts(vehicle, i, self.mission, self.world(), moving, both_ways=True,
                                        leg_origin=leg_origin)
        misses: dict = {}
        for c in bad:
            misses[c.obstacle_id] = min(misses.get(c.obstacle_id, math.inf), c.miss_distance_m)
        return misses

    def _copy(self) -> "Autonomy":
        """A deep copy sharing the immutable scenario, plan, arbiter, parameters and map, with an
        empty decision log (the speculation's copy)."""
        shared = (self.scenario, self.plan, self.arbiter, self.params, self.map_world, self._run_in_fence)
        memo = {id(x): x for x in shared}
        log, spec = self.decisions, self._speculation
        self.decisions, self._speculation = [], None
        try:
            return copy.deepcopy(self, memo)
        finally:
            self.decisions, self._speculation = log, spec

    def _beyond_buffer(self, k: int, world: World, cyl: Cylinder, d_buff: float) -> int:
        """The first mission index from ``k`` whose waypoint lies outside the building's buffer
        (d_buff + 1 m): a dodge drops those the building popped up on and aims beyond them (a
        milestone there is unsafe anyway); never past the entry, the hold or the last waypoint."""
        clear_of = World(world.fence, ObstacleSet.from_obstacles([cyl]))
        while (k < len(self.mission) - 1 and self.mission[k].role not in ("entry", "hold")
               and float(clear_of.clearance_m(self.mission[k].pos_enu_m)) < d_buff + 1.0):
            k += 1
        return k

    def _routing_only(self, a: int, b: int) -> bool:
        """Whether mission[a:b] holds only routing points (no milestone, entry or hold) a dodge may drop."""
        return not any(w.milestone is not None or w.role in ("entry", "hold") for w in self.mission[a:b])

    def _static_ids(self, world: World) -> list:
        n_map = len(self.map_world.obstacles.cyl_radius_m)
        return [f"map-{k}" for k in range(n_map)] + [f"track-{k}" for k in self._found]

    def _situation(self, vehicle, i, world, moving, conflicts, track):
        ms_left = [m for m in self.milestone_ids if m not in self.visited and m not in self.unsafe]
        survey_left = len(ms_left) / max(1, len(self.milestone_ids))
        next_ms = next((w.milestone for w in self.mission[i:] if w.milestone is not None and w.milestone in ms_left), None)
        ms_unsafe = False
        ms_risk = 0.0
        if next_ms is not None:
            # The same for the same milestone in the same world (a World is an immutable value, and
            # self.world() returns the same object until a building is found): asked every step.
            c = self._milestone_cache
            if c is None or c[0] is not world or c[1] != next_ms:
                p = self.plan.all_milestones_m[next_ms]
                c = (world, next_ms, bool(world.clearance_m(p) < node_clearance_m(self.scenario)),
                     float(self.plan.grid.risk_at(p)))
                self._milestone_cache = c
            ms_unsafe, ms_risk = c[2], c[3]
        fence_d = float(self.scenario.fence.distance_to_edge_m(vehicle.pos_enu_m[:2]))
        base = dict(survey_left=survey_left, milestone_unsafe=ms_unsafe, milestone_risk=ms_risk,
                    fence_distance_m=fence_d, all_done=self.all_done, returning=self.returning,
                    buffer_m=self.scenario.planner.safety_clearance_m)
        if not conflicts:
            return Situation(**base), None
        c = conflicts[0]
        dodge = self._try_dodge(vehicle, i, world, moving, c, track)
        kind = dodge[2].kind if isinstance(dodge, tuple) else None
        return Situation(
            conflict=True, time_to_conflict_s=c.t_s, time_to_closest_s=c.t_closest_s, miss_distance_m=c.miss_distance_m,
            obstacle_kind=c.kind, obstacle_tracked=(c.kind == "dynamic" or str(c.obstacle_id).startswith("track-")),
            yaw_dodge_feasible=kind == "yaw", pitch_dodge_feasible=kind == "pitch", **base,
        ), dodge

    def _try_dodge(self, vehicle, i, world, moving, c, track):
        """(insert_at, remove_to, DodgeResult) for the first conflict, or a one-line reason why no valid dodge exists.
        ``track``: the current mission's predicted flight (t, pos, index) the conflict was found on."""
        uav = self.scenario.uav
        world = self._dodge_world(vehicle, world)
        d_buff = self.scenario.planner.safety_clearance_m + self.params.dodge_buffer_extra_m
        j = int(c.path_index)
        k = min(i + j, len(self.mission) - 1)  # the waypoint ending the conflicting segment
        if c.kind == "dynamic":
            # Never skip a milestone: dodge toward the first milestone before the conflict, if any.
            for q in range(i, k):
                if self.mission[q].milestone is not None:
                    k = q
                    break
            start, heading, insert_at = vehicle.pos_enu_m, vehicle.course_rad, i
            mv = next(m for m in moving if m.id == c.obstacle_id)
            sides = [self._dodge_side] + [sd for sd in (-1, 1) if sd != self._dodge_side]
            why = "no dodge sequence"
            for side in sides:
                try:
                    res = plan_dynamic_dodge(start, heading, max(float(np.linalg.norm(vehicle.vel_enu_mps)), 1.0),
                                             self.mission[k].pos_enu_m, mv, d_buff_m=d_buff, uav=uav, world=world,
                                             horizon_s=self.params.dynamic_horizon_s, prefer_side=side)
                except InfeasibleDodgeError as exc:
                    why = str(exc)
                    continue
                found = self._validated(vehicle, i, world, moving, insert_at, k, res,
                                        f"the {res.kind} dodge to the {'left' if res.side > 0 else 'right'}")
                if isinstance(found, tuple):
                    return found
                why = found
            return self._escape(vehicle, i, world, moving, c, k, why)
        else:
            cyl = self._cylinder_of(c.obstacle_id)
            if cyl is None:
                return f"unknown obstacle id {c.obstacle_id!r}"
            starts = []  # (start, heading, insert_at), the preferred first
            if j == 0:
                starts.append((vehicle.pos_enu_m, vehicle.course_rad, i))
            else:
                # From the waypoint before the building the dodge keeps the tour's shape, but a
                # building found near that waypoint leaves no room to turn (R_min) there: then
                # from a waypoint or two earlier, or from the aircraft itself, dropping the routing
                # points up to the building (never a milestone or the entry: those are flown to).
                q = k - 1
                while q >= i - 1 and len(starts) <= self.params.dodge_earlier_starts and self._routing_only(q + 1, k):
                    if q >= i:
                        a = vehicle.pos_enu_m if q == i else self.mission[q - 1].pos_enu_m
                        start = self.mission[q].pos_enu_m
                        starts.append((start, math.atan2(start[1] - a[1], start[0] - a[0]), q + 1))
                    else:
                        starts.append((vehicle.pos_enu_m, vehicle.course_rad, i))
                    q -= 1
            k = self._beyond_buffer(k, world, cyl, d_buff)
            why = "no dodge"
            # The autopilot flies wider than the dodge polygon: grow the buffer, and aim further
            # along the mission (more room to turn), until the predicted flight keeps the clearance.
            # The paper's dodge from the waypoint before the building first, then the detour at the
            # predicted closest approach, then the paper's dodge from earlier starts.
            for n_start, (start, heading, insert_at) in enumerate(starts):
                for extra in self.params.dodge_buffer_steps_m:
                    for k_t in range(k, min(k + 3, len(self.mission))):
                        if k_t > k and not self._routing_only(k_t - 1, k_t):
                            break  # never dodge past a milestone (or the entry)
                        try:
                            res = plan_static_dodge(start, heading, self.mission[k_t].pos_enu_m, cyl,
                                                    d_buff_m=d_buff + extra, uav=uav, world=world)
                        except InfeasibleDodgeError as exc:
                            why = str(exc)
                            continue
                        found = self._validated(vehicle, i, world, moving, insert_at, k_t, res,
                                                f"the {res.kind} dodge with a {d_buff + extra:g} m buffer"
                                                + (" from the aircraft" if insert_at == i and j > 0 else
                                                   " from an earlier waypoint" if insert_at < starts[0][2] else ""))
                        if isinstance(found, tuple):
                            return found
                        why = found
                if n_start == 0:
                    det = self._detour(vehicle, i, world, moving, c, cyl, d_buff, track)
                    if isinstance(det, tuple):
                        return det
            # The escape fan only for a building close ahead: further out, the global amendment
            # has room to route around it (and keeps the tour's shape).
            if c.t_s > self.params.static_escape_within_s:
                return why
            return self._escape(vehicle, i, world, moving, c, k, why)

    def _detour(self, vehicle, i, world, moving, c, cyl: Cylinder, d_buff: float, track):
        """One dodge point beside the building where the predicted flight comes closest to it,
        pushed out to R_obst + d_buff (+ the buffer steps), on the side the flight passes (then
        the other), inserted before the waypoint flown toward there; each judged by the predicted
        flight of the spliced mission.  The paper's dodge reasons from the waypoint before the
        building with its tangents; with a building found near that waypoint (closer than the
        42.8 m turn radius allows) it has no geometry, while ArduPlane's L1 path through a point
        beside the building often flies clear.  Returns (insert_at, remove_to, DodgeResult,
        note) or None."""
        t, pos, idx = track
        if not len(t):
            return None
        m = min(int(np.searchsorted(t, c.t_closest_s)), len(t) - 1)
        q = pos[m]
        centre = np.asarray(cyl.center_enu_m, float)
        away = q[:2] - centre
        if float(np.hypot(*away)) < 1e-6:  # straight through the centre: the side to the track's left
            a = pos[min(m + 1, len(pos) - 1)] - pos[max(m - 1, 0)]
            away = np.array([-a[1], a[0]])
        away = away / max(float(np.hypot(*away)), 1e-9)
        insert_at = min(i + int(idx[m]), len(self.mission) - 1)
        if self._holding(insert_at):
            return None  # the hold is moved, not dodged into
        remove_to = self._beyond_buffer(insert_at, world, cyl, d_buff)
        prev = self.mission[insert_at - 1].pos_enu_m if insert_at > i else vehicle.pos_enu_m
        nxt = self.mission[remove_to].pos_enu_m
        direct = math.atan2(float(nxt[1] - prev[1]), float(nxt[0] - prev[0]))
        # Along the flight past the building (for the order of the arc's points).
        along = pos[min(m + 1, len(pos) - 1), :2] - pos[max(m - 1, 0), :2]
        along = along / max(float(np.hypot(*along)), 1e-9)
        clearance = self.scenario.planner.planning_clearance_m
        for side in (1.0, -1.0):
            out = side * away
            phi0 = math.atan2(float(out[1]), float(out[0]))
            # Turning from the flight's direction toward `out`: the arc runs the other way round.
            turn = 1.0 if float(along[0] * out[1] - along[1] * out[0]) < 0.0 else -1.0
            for extra in self.params.dodge_buffer_steps_m:
                r = float(cyl.radius_m) + d_buff + extra
                # Three points on an arc around it (the arc's polygon circumscribes the buffer
                # circle; L1 flies wide of a single sharp corner), then one point abeam the building.
                for offsets in (tuple(turn * math.radians(a) for a in (-45.0, 0.0, 45.0)), (0.0,)):
                    rv = r / math.cos(math.radians(22.5)) if len(offsets) > 1 else r
                    pts = np.array([[centre[0] + rv * math.cos(phi0 + o), centre[1] + rv * math.sin(phi0 + o), float(q[2])]
                                    for o in offsets])
                    if not all(bool(world.inside(p_)) and float(world.clearance_m(p_)) >= clearance for p_ in pts):
                        continue
                    p1 = pts[0]
                    dev = abs((math.atan2(float(p1[1] - prev[1]), float(p1[0] - prev[0])) - direct + math.pi)
                              % (2.0 * math.pi) - math.pi)
                    lr = float(np.sign((nxt[0] - prev[0]) * (p1[1] - prev[1]) - (nxt[1] - prev[1]) * (p1[0] - prev[0])))
                    length = float(np.linalg.norm(pts[0] - prev) + np.sum(np.linalg.norm(np.diff(pts, axis=0), axis=1))
                                   + np.linalg.norm(nxt - pts[-1]))
                    res = DodgeResult("ok", "yaw", pts, float(dev), length, int(-lr) or 1)
                    what = "a detour point" if len(pts) == 1 else "a detour arc"
                    found = self._validated(vehicle, i, world, moving, insert_at, remove_to, res,
                                            f"{what} {r:.0f} m from the building's centre")
                    if isinstance(found, tuple):
                        return found
        return None

    def _escape(self, vehicle, i, world, moving, c, k: int, why: str, far_ahead: bool = False):
        """The fallback when the paper's dodge geometry gives no mission that flies clear: one dodge
        point off the current course (a fan of yaw offsets, then a climb and a descent), each judged
        by the predicted flight of the spliced mission, smallest deviation first.

        The geometric dodge reasons about straight legs; ArduPlane's L1 guidance flies wide of
        them, and a conflict found on the predicted flight can be one the geometry calls clear.
        When no candidate keeps the clearance, the one with the largest predicted miss is taken
        if it beats the current mission's by ``escape_min_gain_m``: doing nothing (or only a speed
        change) while a collision is predicted is the worst choice.  Within ``urgent_s`` a collision
        counts as predicted when it lies within the intruder's uncertainty: the mean miss less K_SIGMA
        standard deviations of the intruder's position at the closest approach (a head-on
        aircraft 1.9 s out, confirmed from three detections, predicted to pass 4.0 m off with
        sigma 1.5 m, passed 2.7 m off while the escapes that promised 4 m more were declined).
        ``far_ahead`` (a building beyond static_escape_within_s, the amendments failed): a clear
        escape at most far_escape_max_deg off course, never the best-effort candidate.
        Returns (insert_at, remove_to, DodgeResult, note) or the one-line reason none exists."""
        uav = self.scenario.uav
        pp = self.params
        speed = max(float(np.linalg.norm(vehicle.vel_enu_mps[:2])), 1.0)
        world = self._dodge_world(vehicle, world)
        cands = self._yaw_escapes(vehicle, pp.far_escape_max_deg if far_ahead else math.inf)
        gam = uav.max_flight_path_angle_rad
        cands.insert(min(2, len(cands)), (gam, "pitch", 0, vehicle.course_rad, gam))
        cands.insert(min(3, len(cands)), (uav.max_descent_angle_rad, "pitch", 0, vehicle.course_rad,
                                          -uav.max_descent_angle_rad))
        ranked = self._escape_ranked(vehicle, c, cands, speed, moving)
        remove_to = min(max(k, i), len(self.mission) - 1)
        if self._before_entry(vehicle):
            remove_to = min(remove_to, self.entry_seq - FIRST_WAYPOINT_SEQ)  # the survey still starts at the entry
        current_miss = c.miss_distance_m
        # Within urgent_s a collision the tracker's uncertainty allows is treated as predicted.
        urgent = c.t_s <= pp.urgent_s and self._plausible_miss_m(c, moving) < 0.0
        runs = pp.escape_runs_s if c.t_s > pp.urgent_s else (pp.escape_urgent_run_s, *pp.escape_runs_s)
        found, best = self._escape_tries(vehicle, i, remove_to, world, moving,
                                         [(cd, run_s) for run_s in runs for cd in ranked])
        if found is None and (current_miss < 0.0 or urgent):
            # A collision is predicted and the promising few do not fly clear: the whole fan (the
            # cheap ranking knows neither the autopilot's turn nor the other obstacles).
            found, rest = self._escape_tries(vehicle, i, remove_to, world, moving,
                                             [(cd, run_s) for run_s in runs for cd in cands if cd not in ranked])
            if rest is not None and (best is None or rest[0] > best[0]):
                best = rest
        if found is not None:
            return found
        # A collision about to happen takes any real improvement; further out, only a clear one.
        gain = pp.escape_min_gain_m if not urgent else pp.escape_min_gain_urgent_m
        if best is not None and best[0] >= current_miss + gain and not far_ahead:
            miss, res = best
            return (i, remove_to, res, f"best-effort {res.kind} dodge {math.degrees(res.delta_angle_rad):.0f} deg off course: "
                               f"predicted miss {miss:.1f} m instead of {current_miss:.1f} m")
        return why + "; no escape off the course flies clear either"

    @staticmethod
    def _plausible_miss_m(c, moving) -> float:
        """The conflict's miss [m] at the edge of what the tracker knows: for an aircraft the mean
        miss less K_SIGMA standard deviations of its position at the closest approach (what the
        conflict test itself inflates its radius by); for a building the miss itself."""
        mv = _intruder(c, moving)
        if mv is None:
            return float(c.miss_distance_m)
        return float(c.miss_distance_m) - K_SIGMA * float(mv.sigma_h_m(max(float(c.t_closest_s), 0.0)))

    def _yaw_escapes(self, vehicle, max_deg: float = math.inf) -> list:
        """The escape fan's yaw candidates, (deviation [rad], "yaw", side, course [rad], 0.0) for each
        of escape_offsets_deg up to ``max_deg``, smallest first, the last dodge's side first."""
        sides = [self._dodge_side or -1]
        sides.append(-sides[0])
        return [(math.radians(off), "yaw", sd, vehicle.course_rad + sd * math.radians(off), 0.0)
                for off in self.params.escape_offsets_deg if off <= max_deg for sd in sides]

    def _escape_tries(self, vehicle, i, remove_to, world, moving, tries, both_ways: bool = False):
        """Each ((deviation, kind, side, course, flight-path angle), run [s]) of ``tries`` in turn: one
        dodge point where a turn at R_min onto that course then ``run`` straight ends
        (:func:`autonomy.local.turn_then_straight_m`), spliced in place of items i..remove_to, kept
        when it lies inside the fence with the planning clearance.  Returns (the first whose
        predicted flight meets no obstacle and keeps inside the fence by its margin, as
        (insert_at, remove_to, DodgeResult, note), or None; the best of the others as (predicted
        miss [m], DodgeResult), a breach costing 0.1 m per m, or None)."""
        uav = self.scenario.uav
        speed = max(float(np.linalg.norm(vehicle.vel_enu_mps[:2])), 1.0)
        p0 = np.asarray(vehicle.pos_enu_m, float)
        band = (world.fence.min_alt_m + 5.0, world.fence.max_alt_m - 5.0)
        best = None
        for (dev, kind, sd, psi_c, gamma_c), run_s in tries:
            (x, y, z), _ = turn_then_straight_m(p0, vehicle.course_rad, speed, uav.min_turn_radius_m,
                                                np.array([psi_c]), np.array([gamma_c]), np.array([run_s]), band)
            pt = np.array([x[0, 0], y[0, 0], z[0, 0]])
            if not bool(world.inside(pt)) or float(world.clearance_m(pt)) < self.scenario.planner.planning_clearance_m:
                continue
            res = DodgeResult("ok", kind, pt[None, :], float(dev), float(np.linalg.norm(pt - p0)), int(sd))
            bad, beyond = self._flight_conflicts(vehicle, i, self._spliced(i, remove_to, res.points_m), world, moving,
                                                 both_ways=both_ways)
            if not bad and beyond <= 0.0:
                return (i, remove_to, res, f"escape {kind} dodge {math.degrees(dev):.0f} deg off course"), best
            # Leaving the fence is a breach, not a collision: it costs less than any shortfall of
            # the miss, and the candidate still ranks by its miss.
            miss = min((b.miss_distance_m for b in bad), default=self.scenario.planner.safety_clearance_m) - 0.1 * beyond
            if best is None or miss > best[0]:
                best = (miss, res)
        return None, best

    def _escape_ranked(self, vehicle, c, cands, speed_mps: float, moving):
        """The escape candidates worth the predicted flight (3-5 ms each; all 14 candidates x 2-3
        runs took up to ~0.2 s in an emergency): each candidate's turn-then-straight path
        (turn_then_straight_m, all at once) over the conflict's time window against the
        conflict's obstacle; those that clear it by the safety clearance in their order
        (smallest deviation first), then the others by that cheap miss."""
        pp = self.params
        uav = self.scenario.uav
        fence = self._dodge_fence(vehicle)
        t_end = min(max(float(c.t_closest_s) + 3.0, 4.0), 15.0)
        ts = np.arange(0.0, t_end + 1e-9, 0.25)
        psi = np.array([cd[3] for cd in cands])
        gam = np.array([cd[4] for cd in cands])
        (x, y, z), _ = turn_then_straight_m(np.asarray(vehicle.pos_enu_m, float), vehicle.course_rad, speed_mps,
                                            uav.min_turn_radius_m, psi, gam, ts,
                                            (fence.min_alt_m + 5.0, fence.max_alt_m - 5.0))
        z = np.broadcast_to(z, x.shape)
        if c.kind == "dynamic":
            mv = _intruder(c, moving)
            if mv is None:
                return cands
            cx = mv.pos_m[0] + mv.vel_mps[0] * ts
            cy = mv.pos_m[1] + mv.vel_mps[1] * ts
            cz = mv.pos_m[2] + mv.vel_mps[2] * ts
            miss = (np.sqrt((x - cx) ** 2 + (y - cy) ** 2 + (z - cz) ** 2) - mv.radius_m).min(axis=1)
            soon = ts <= pp.intruder_turn_s  # and kept clear of where it is now (Autonomy._conflicts)
            still = np.sqrt((x[:, soon] - mv.pos_m[0]) ** 2 + (y[:, soon] - mv.pos_m[1]) ** 2
                            + (z[:, soon] - mv.pos_m[2]) ** 2) - mv.radius_m
            miss = np.minimum(miss, still.min(axis=1))
        else:
            cyl = self._cylinder_of(c.obstacle_id)
            if cyl is None:
                return cands
            side = np.hypot(x - cyl.center_enu_m[0], y - cyl.center_enu_m[1]) - cyl.radius_m
            miss = np.maximum(side, z - cyl.height_m).min(axis=1)
        # Out of the fence (with the dodges' margin) within the window: ranked after the others.
        inside = fence.contains_xy(np.stack([x.ravel(), y.ravel()], axis=1)).reshape(x.shape).all(axis=1)
        clear = [n for n in range(len(cands)) if miss[n] >= self.scenario.planner.safety_clearance_m and inside[n]]
        miss = np.where(inside, miss, miss - 1e3)
        rest = sorted((n for n in range(len(cands)) if n not in clear), key=lambda n: -miss[n])
        return [cands[n] for n in clear[: pp.escape_validate_clear] + rest[: pp.escape_validate_best]]

    def _validated(self, vehicle, i, world, moving, insert_at: int, remove_to: int, res, label: str):
        """(insert_at, remove_to, res) when the mission with this dodge spliced in is predicted to fly
        clear; else the one-line reason (``label``: which dodge it was)."""
        if res.kind == "none" or len(res.points_m) == 0:
            return "the local planner finds the direct course clear"
        if any(w.role == "entry" for w in self.mission[insert_at:remove_to]):
            return f"{label}: it would skip the entry"
        # Whichever way the autopilot turns to a target it meets straight behind (MC 1051: a
        # detour predicted to turn right there, flown turning left, 57 m out of the fence).  The
        # escapes (Autonomy._escape) judge one way: refusing them costs more than it saves.
        bad = self._flies_clear(vehicle, i, self._spliced(insert_at, remove_to, res.points_m), world, moving,
                                both_ways=True)
        return (insert_at, remove_to, res, label) if bad is None else f"{label}: {bad}"

    def _cylinder_of(self, obstacle_id) -> Cylinder | None:
        sid = str(obstacle_id)
        if sid.startswith("map-"):
            return self.map_world_cylinder(int(sid[4:]))
        if sid.startswith("track-"):
            return self._found.get(sid[6:])
        return None

    def map_world_cylinder(self, k: int) -> Cylinder:
        o = self.map_world.obstacles
        return Cylinder(o.cyl_xy_m[k], float(o.cyl_radius_m[k]), float(o.cyl_height_m[k]))

    def _spliced(self, insert_at: int, remove_to: int, points_m) -> tuple[MissionWaypoint, ...]:
        dodge = tuple(MissionWaypoint(np.asarray(p, float), "dodge") for p in points_m)
        return self._densified(self.mission[:insert_at] + dodge + self.mission[remove_to:], insert_at)

    def _densified(self, waypoints: tuple[MissionWaypoint, ...], first: int) -> tuple[MissionWaypoint, ...]:
        """Sharp corners from index ``first`` on as turn polygons (the part before is flown already)."""
        if len(waypoints) < 3:
            return waypoints
        pts, roles, ms = mission_from_corners(np.array([w.pos_enu_m for w in waypoints]), [w.role for w in waypoints],
                                              [w.milestone for w in waypoints], self.scenario.uav.corner_radius_m,
                                              min_radius_m=self.scenario.uav.min_turn_radius_m,
                                              first=max(1, first))
        return tuple(MissionWaypoint(p, r, m) for p, r, m in zip(pts, roles, ms))

    def _apply_dodge(self, i, dodge, reason) -> SetMission | None:
        insert_at, remove_to, res, _ = dodge
        # A milestone the dodge removes lies inside the obstacle's buffer: it is unsafe now, and
        # must count so (else the tour could never complete).
        self.unsafe.update(w.milestone for w in self.mission[insert_at:remove_to]
                           if w.milestone is not None and w.milestone not in self.visited)
        new = self._spliced(insert_at, remove_to, res.points_m)
        self._dodge_side = res.side or self._dodge_side
        return self._set_mission(new, FIRST_WAYPOINT_SEQ + i, FIRST_WAYPOINT_SEQ + min(insert_at, i), reason)

    def _global(self, now_s, vehicle, i, world, action, reason, keep_milestones: bool = False,
                reorder: bool = False, both_ways: bool = False, fence_answer: bool = False,
                extra_milestones: Sequence[int] = (), order: Sequence[int] = (),
                answers_conflict: bool = True) -> StepResult:
        """Amend the rest of the tour (replan_route from the aircraft, or from the entry before it).
        ``keep_milestones``: an amendment that drops a milestone or declares one unsafe counts as
        failed (the fence watch, for a breach predicted within the prediction's error).
        ``reorder``: the milestones left nearest first (always so for a skipped milestone).
        ``both_ways``: the amendment's flight is judged both ways at a target straight behind (the
        fence watch, for a breach only the other way gives: else it would amend again at once).
        ``extra_milestones``: milestones the mission no longer flies to that the tour takes back
        (Autonomy._recover), in ``order`` with the others (the tour's order before they were given up).
        ``answers_conflict`` False: a failure neither waits out the cooldown nor counts towards the
        far escape (a search that only regains coverage, Autonomy._recover).
        ``fence_answer``: the amendment answers a predicted breach (the fence watch).  Otherwise a
        try that passes every building but leaves the fence no deeper than the current mission
        flown on would is taken when no try keeps inside: it answers what it was made for, and the
        fence watch sees its breach within the horizon as on any mission."""
        ms = [w.milestone for w in self.mission[i:] if w.milestone is not None
              and w.milestone not in self.visited and w.milestone not in self.unsafe]
        ms += [m for m in extra_milestones if m not in ms and m not in self.visited and m not in self.unsafe]
        if order:
            rank = {m: k for k, m in enumerate(order)}
            ms.sort(key=lambda m: rank.get(m, len(rank)))
        # Before the entry the amendment starts at the entry (the aircraft may be outside the
        # fence, where the roadmap reaches nothing, and the survey must still start there): the
        # run-in and the entry are kept, the tour after it is planned anew.
        e = self.entry_seq - FIRST_WAYPOINT_SEQ
        pre_entry = self._before_entry(vehicle) and e < len(self.mission) - 1
        keep = e + 1 if pre_entry else i
        if pre_entry:
            start = self.mission[e].pos_enu_m
            before = self.mission[e - 1].pos_enu_m if e >= 1 else vehicle.pos_enu_m
            heading = math.atan2(float(start[1] - before[1]), float(start[0] - before[0]))
        else:
            start, heading = vehicle.pos_enu_m, vehicle.course_rad
        # Milestones the current mission no longer flies to (skipped by an earlier amendment) stay out.
        grown_world, extra = world, self.found_obstacles()
        fence_inset = np.zeros(len(self.scenario.fence.polygon_enu_m))
        # The hold's capture and first circles; the prediction need not circle it to the horizon.
        hold_s = (self.params.amend_hold_circles * 2.0 * math.pi * self.hold.radius_m / self.scenario.uav.cruise_speed_mps
                  if self.hold is not None else None)
        route = None
        new_hold = None  # a hold moved for the amended tour's end
        why = ""
        base = amendment_base(self.plan, self.scenario, start)  # one roadmap adjacency for every try
        flight = _amendment_flights(self, vehicle, i, world, hold_s, both_ways)
        shallowest = None  # (breach [m], route): the try clear of buildings that leaves the fence least
        before = None  # (world, new obstacles, inset) before the last growth or inset
        backed_off = False
        for _ in range(self.params.amend_attempts):
            try:
                cand = replan_route(self.plan, self.scenario, grown_world, extra, start,
                                    heading, ms, reorder=reorder or action is Action.SKIP_MILESTONE, base=base)
            except PlanningError as exc:
                why = str(exc)
                if before is None or backed_off:
                    break
                # The growth or the inset closed every route (the latency bench: a building found
                # 3-4 s ahead grown over the aircraft's way out): once, halfway back.
                backed_off = True
                grown_world, extra, fence_inset = self._halfway(before, (grown_world, extra, fence_inset))
                continue
            first = 1 if pre_entry else 0  # from the entry: the route's start is the entry itself
            new = self._with_hold(self.mission[:keep] + tuple(MissionWaypoint(p, r, m) for p, r, m in
                                              list(zip(cand.waypoints_m, cand.roles, cand.milestone_ids))[first:]))
            # The whole amended mission is predicted (not only the conflict horizon): it replaces
            # the rest of the tour, and nothing else checks its far end against the fence.
            bad, beyond, in_hold = flight(new)
            if not bad and not np.any(beyond > 0):
                route = cand
                break
            if not bad and (shallowest is None or float(beyond.max()) < shallowest[0]):
                shallowest = (float(beyond.max()), cand)
            if not bad and in_hold:
                # Only the hold's capture from the amended tour's last leg leaves the fence (the
                # hold was chosen for the tour's old end; validation 5060 flew it 8.8 m out):
                # another hold for this tour's end whose capture the amendment's flight keeps inside.
                for moved in self._holds_for(new[:-1], world):
                    bad2, beyond2, _ = flight(new[:-1] + (MissionWaypoint(np.asarray(moved.center_enu_m, float).copy(),
                                                                          "hold"),), moved)
                    if not bad2 and not np.any(beyond2 > 0):
                        route, new_hold = cand, moved
                        break
                if route is not None:
                    break
            if bad or np.any(beyond > 0):
                before = (grown_world, extra, fence_inset)
            if bad:
                # The amendment flown by the autopilot comes too close to a building: grow it and retry.
                why = f"its predicted flight passes {bad[0].miss_distance_m:.1f} m from {bad[0].obstacle_id}"
                grown_world, extra = self._grown(grown_world, extra, bad)
            if np.any(beyond > 0):
                # ... or swings out of the fence: plan the retry inside the fence by that much more.
                why = (why + "; " if bad else "") + f"its predicted flight leaves the fence by {beyond.max():.1f} m"
                fence_inset = fence_inset + np.where(beyond > 0, beyond + 5.0, 0.0)
                if bool(self.scenario.fence.contains(start)):
                    # Inset past the aircraft, the route would have to start outside its fence
                    # (Monte Carlo 1009, validation 5027: "connects to no roadmap node"): no edge
                    # is inset closer than 2 m to where the route starts.
                    fence_inset = np.minimum(fence_inset, np.maximum(
                        self.scenario.fence.distance_to_each_edge_m(start[:2]) - 2.0, 0.0))
                fence = self._inset_fence(grown_world.obstacles, fence_inset)
                if fence is None:
                    break
                grown_world = World(fence, grown_world.obstacles)
        if route is None and shallowest is not None and not fence_answer:
            now_breach_m = self._flown_on_breach_m(vehicle, i, world, hold_s, both_ways)
            if shallowest[0] <= now_breach_m + 1e-6:
                route = shallowest[1]
                reason += (f"; its predicted flight leaves the fence by {shallowest[0]:.1f} m, no deeper than "
                           f"the current mission's ({now_breach_m:.1f} m)")
        if route is not None and keep_milestones and (route.dropped or route.unsafe):
            why = f"it drops milestones {sorted(set(route.dropped) | set(route.unsafe))}"
            route = None
        if route is None:
            # A failed attempt waits out the cooldown too (100-300 ms each; and a step that acts
            # on nothing new for that long has flown the validation scenarios safer: 5037 met an
            # aircraft at -0.5 m when dodges went on meanwhile, +1.8 m this way), and even an
            # urgent conflict that bypasses the cooldown does not search again before then.
            if answers_conflict:
                self._amend_retry_s = now_s + self.params.cooldown_s
                self._amend_failures_in_row += 1
                self._last_change_s = now_s
            return self._log(now_s, action, f"{reason}; amendment failed ({why}): keeping the current mission", None,
                             {"amendment_failed": why})
        self.unsafe.update(route.unsafe)
        self.unsafe.update(route.dropped)
        if new_hold is not None:
            self.hold = new_hold
            reason += "; the hold moved for the amended tour's end"
        first = 1 if pre_entry else 0
        new_wps = tuple(MissionWaypoint(p, r, m) for p, r, m in
                        list(zip(route.waypoints_m, route.roles, route.milestone_ids))[first:])
        replace_from = keep if pre_entry else i
        cmd = self._set_mission(self.mission[:keep] + new_wps, FIRST_WAYPOINT_SEQ + i, FIRST_WAYPOINT_SEQ + min(i, replace_from),
                                reason)
        detail = {"unsafe": sorted(route.unsafe), "dropped": sorted(route.dropped)}
        return self._command(now_s, action, reason, cmd, detail)

    def _halfway(self, a, b):
        """(world, new obstacles, fence inset) halfway between two of _global's tries: the buildings'
        radii and heights and the edges' insets the means of both (b grew from a)."""
        (wa, _, ia), (wb, _, ib) = a, b
        oa, ob = wa.obstacles, wb.obstacles
        r = 0.5 * (oa.cyl_radius_m + ob.cyl_radius_m)
        h = 0.5 * (oa.cyl_height_m + ob.cyl_height_m)
        obstacles = ObstacleSet(ob.cyl_xy_m, r, h, ob.sph_xyz_m, ob.sph_radius_m)
        inset = 0.5 * (ia + ib)
        fence = self._inset_fence(obstacles, inset) if np.any(inset > 0) else self.scenario.fence
        return World(fence or wa.fence, obstacles), ObstacleSet(ob.cyl_xy_m, r, h), inset

    def _inset_fence(self, obstacles: ObstacleSet, inset_m: np.ndarray) -> Fence | None:
        """The scenario's fence with each edge moved in by ``inset_m`` [m] (None: not possible)."""
        inset_world = _planning_world(World(self.scenario.fence, obstacles), np.zeros(len(obstacles.cyl_radius_m)), inset_m)
        return None if inset_world is None else inset_world.fence

    def _flown_on_breach_m(self, vehicle: VehicleState, i: int, world: World, hold_s, both_ways: bool) -> float:
        """How far [m] the current mission's whole predicted flight from here leaves the fence (0: never),
        predicted as an amendment's is, from where its L1 leg starts now."""
        _, beyond, _ = self._judged_flight(vehicle, i, self.mission, self._leg_origin(vehicle, i), world, hold_s,
                                           both_ways)
        return float(beyond.max())

    def _amendment_flight(self, vehicle: VehicleState, i: int, new, world: World, hold_s, both_ways: bool,
                          hold: Hold | None = None):
        """(conflicts, per-edge fence breach [m], whether the first breach lies in the hold's
        capture) on the predicted flight of the amended mission ``new`` set current at index i.
        The whole mission is predicted (not only the conflict horizon): it replaces the rest of
        the tour, and nothing else checks its far end against the fence.  Buildings within the
        conflict horizon (beyond it the step's own checks see them in time, as they do on every
        mission), the fence along all of it; both ways at a target straight behind (``both_ways``)."""
        return self._judged_flight(vehicle, i, new, self._set_current_origin(vehicle, i, new), world, hold_s,
                                   both_ways, hold)

    def _judged_flight(self, vehicle: VehicleState, i: int, new, origin, world: World, hold_s, both_ways: bool,
                       hold: Hold | None = None):
        """:meth:`_amendment_flight` with the L1 leg to new[i] starting at ``origin``."""
        remaining_m = np.vstack([vehicle.pos_enu_m[None, :], [w.pos_enu_m for w in new[i:]]])
        flights = self._predict(vehicle, new[i:], origin,
                                horizon_s=mission_horizon_s(self.scenario, remaining_m), loiter_max_s=hold_s,
                                both_ways=both_ways, hold=hold).both_ways()
        poly = self.scenario.fence.polygon_enu_m
        bad = ()
        beyond = np.zeros(len(poly))
        in_hold = True
        last = len(new) - i - 1
        for tr in flights:
            near = tr.t_s <= self.params.horizon_s
            bad += self._conflicts((tr.t_s[near], tr.pos_m[near], tr.index[near]), world, [])
            pts = self._from_entry(tr, new[i:], 0)
            out = edge_breaches_m(poly, pts)
            if np.any(out > 0):
                outside = ~self.scenario.fence.contains_xy(pts[:, :2])
                idx = tr.index if len(pts) == len(tr.index) else tr.index[-len(pts):]
                in_hold = in_hold and new[-1].role == "hold" and bool(idx[int(np.argmax(outside))] == last)
            beyond = np.maximum(beyond, out)
        return tuple(sorted(bad, key=lambda c: c.t_s)), beyond, bool(np.any(beyond > 0) and in_hold)

    def _holds_for(self, tour, world: World):
        """Holds for the end of ``tour`` (a mission without its hold) other than the current one,
        in plan_hold's order (tangent to the last leg, then the nearest clear circles), at most
        ``amend_hold_candidates``: each is judged by the amendment's own predicted flight (the
        capture predicted from the last leg alone, autonomy.hold.capture_is_clear, called the
        hold of validation 5060 clear; from the aircraft it was flown 8.8 m out of the fence)."""
        if self.hold is None or len(tour) < 2:
            return
        end, before = tour[-1].pos_enu_m, tour[-2].pos_enu_m
        arrival = math.atan2(float(end[1] - before[1]), float(end[0] - before[0]))
        n = 0
        for h in hold_candidates(self.scenario, world, end, self.hold.radius_m, arrival):
            if n >= self.params.amend_hold_candidates:
                return
            if np.allclose(h.center_enu_m, self.hold.center_enu_m) and h.loiter_param_m == self.hold.loiter_param_m:
                continue
            yield h
            n += 1

    def _grown(self, world: World, extra: ObstacleSet, conflicts) -> tuple[World, ObstacleSet]:
        """World and new-obstacle set with the buildings of ``conflicts`` grown by their shortfall + 10 m."""
        ids = self._static_ids(world)
        o = world.obstacles
        r = o.cyl_radius_m.copy()
        h = o.cyl_height_m.copy()
        for c in conflicts:
            if c.kind != "static" or c.obstacle_id not in ids:
                continue
            j = ids.index(c.obstacle_id)
            if j < len(r):
                g = max(0.0, self.scenario.planner.safety_clearance_m - c.miss_distance_m) + 10.0
                r[j] += g
                h[j] += g
        grown = World(world.fence, ObstacleSet(o.cyl_xy_m, r, h, o.sph_xyz_m, o.sph_radius_m))
        # The roadmap's edges were built against the map: every grown obstacle counts as new.
        return grown, ObstacleSet(o.cyl_xy_m, r, h)

    def _set_mission(self, waypoints, current_seq, replace_from_seq, reason) -> SetMission:
        waypoints = self._with_hold(waypoints)
        origin = None
        if self._vehicle is not None:
            origin = self._set_current_origin(self._vehicle, current_seq - FIRST_WAYPOINT_SEQ, waypoints)
            if origin is None:
                origin = np.asarray(self._vehicle.pos_enu_m, float).copy()
        self._previous_mission = self.mission
        self.mission = waypoints
        self._amend_failures_in_row = 0
        if origin is not None:
            self._origin = (current_seq, origin)
        self._track_cache = None
        return SetMission(self.mission, current_seq, replace_from_seq, reason)

    def _command(self, now_s, action: Action, reason, cmd, detail=None) -> StepResult:
        self._last_change_s = now_s
        self._redodge = None  # a change made: the cooldown holds second thoughts again
        res = self._log(now_s, action, reason, cmd, detail)
        return res

    def _log(self, now_s, action: Action, reason, cmd, detail=None) -> StepResult:
        kind = action.replan_kind if cmd is not None else None
        if kind:
            self.replans[kind] += 1
        detail = dict(detail or {})
        if self._decided_on is not None:
            # The state the arbiter decided on, with the action and the reason: one record.
            detail.setdefault("situation", situation_record(self._decided_on))
            self._decided_on = None
        d = Decision(now_s, action.value, reason, kind, detail)
        self.decisions.append(d)
        self._last_action = action
        return StepResult((cmd,) if cmd is not None else (), (d,))
