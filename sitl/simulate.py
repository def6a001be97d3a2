"""The in-process closed loop: plane + truth + sensor + tracker + Autonomy on a simulated clock.

What flies here is what flies on the aircraft: the same ``Autonomy.step``
the daemon calls, fed by the same tracker from the same detection messages,
commanding the mission of an ArduPlane-like navigator (item 0 home, 1
takeoff, 2.. waypoints, the last of them the hold: NAV_LOITER_UNLIM near the
entry, :mod:`autonomy.hold`; an amended mission keeps flying to the old
active waypoint until the current item is set, as on ArduPlane).

Rates (simulated time): physics and guidance 50 Hz, sensor at
``sensor.rate_hz``, autonomy 10 Hz.  Mission time 0 is the take-off: the
aircraft stands armed at home in AUTO, NAV_TAKEOFF climbs it out on a heading
pointing out of the fence (buildings are inside it) to the entry altitude,
and it turns back to the entry.  Scenario times (``appears_at_s``,
``encounter.at_s``, ``start_s``) count from the take-off, as the sensor feed's
do on the real stack.  The flight report covers entry -> end; the flight ends
when every milestone is visited or declared unsafe, the aircraft has come
back to its hold circle, and every event the scenario schedules (a building
appearing, an aircraft starting or spawning, :func:`events_end_s`) has
happened at least ``hold_after_events_s`` before, so that what the
scenario throws at the aircraft meets it also when the tour was quicker (or at
``max_time_s``).

The autopilot's waypoint radius (ArduPlane WP_RADIUS) is the L1 distance
(``UavLimits.wp_radius_m``), as the daemon sets it on the real autopilot.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from autonomy.arbiter import RuleArbiter
from autonomy.core import FIRST_WAYPOINT_SEQ, Autonomy, AutonomyParams, MissionWaypoint, SetMission, SetSpeed, VehicleState
from autonomy.coverage import flight_metrics, flight_report
from autonomy.planner import GlobalPlan, plan_global
from autonomy.hold import DEFAULT_LOITER_RADIUS_M
from autonomy.scenario import Cylinder, Scenario, Sphere
from autonomy.takeoff import check_climb_out
from autonomy.world import World
from sensors.tracker import Tracker
from sitl.plane import (
    MAV_CMD_NAV_LOITER_UNLIM,
    MAV_CMD_NAV_RETURN_TO_LAUNCH,
    MAV_CMD_NAV_TAKEOFF,
    MAV_CMD_NAV_WAYPOINT,
    AutoNavigator,
    FlightMode,
    NavItem,
    PlaneModel,
)
from sitl.truth import TruthWorld, runway_heading_rad


@dataclass(frozen=True)
class SimConfig:
    dt_s: float = 0.02  # physics and guidance, 50 Hz
    autonomy_hz: float = 10.0
    # A tour that has not finished by then is reported as not completed (the shipped scenarios'
    # tours take 150 s; a scenario the autonomy loops in must not run for an hour of sim time).
    max_time_s: float = 900.0
    hold_after_events_s: float = 30.0  # the flight goes on this long after the scenario's last event
    seed: int = 0  # sensor noise
    record_every: int = 5  # keep every Nth physics sample in the recorded track (10 Hz)
    # The daemon's reaction time [s]: its step, the upload, the read-back and the switch of the
    # current item take this long; the commands reach the navigator only then, and no step runs
    # in between (the daemon's loop awaits its upload).  0: the in-process ideal.
    command_latency_s: float = 0.0
    # Predict in the scenario's wind (True), or in still air as a daemon without a wind estimate.
    wind_estimate: bool = True


@dataclass
class SimResult:
    report: dict
    times_s: np.ndarray
    track_m: np.ndarray
    separation_m: np.ndarray
    plan: GlobalPlan
    autonomy: Autonomy
    coverage_seen: np.ndarray
    coverage_origin_m: np.ndarray
    coverage_resolution_m: float
    sphere_tracks: dict = field(default_factory=dict)  # id -> (t, xyz)
    dodge_points_m: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    wall_time_s: float = 0.0
    # From take-off (times_s, track_m and separation_m start at the entry): the report's separations.
    flight_times_s: np.ndarray = field(default_factory=lambda: np.zeros(0))
    flight_separation_m: np.ndarray = field(default_factory=lambda: np.zeros(0))
    building_separation_m: np.ndarray = field(default_factory=lambda: np.zeros(0))  # flight_times_s', buildings only
    commands_landed_s: list = field(default_factory=list)  # (decided, reached the navigator) [s] per step's commands


def plan_for(scenario: Scenario) -> GlobalPlan:
    """The global plan of the scenario's strategy: the paper's tour, or the lawnmower baseline."""
    if scenario.planner.strategy == "lawnmower":
        from autonomy.lawnmower import plan_lawnmower

        return plan_lawnmower(scenario)
    return plan_global(scenario)


def events_end_s(scenario: Scenario) -> float:
    """Mission time [s] of the scenario's last scheduled event: a building appearing, an encounter
    spawning, a path aircraft starting (and, when it does not loop, finishing its path once)."""
    last = 0.0
    for o in scenario.obstacles:
        if isinstance(o, Cylinder):
            last = max(last, float(o.appears_at_s))
        elif isinstance(o, Sphere) and o.encounter is not None:
            last = max(last, float(o.encounter.at_s))
        elif isinstance(o, Sphere):
            t = float(o.start_s)
            if not o.loop and o.path_enu_m is not None and len(o.path_enu_m) > 1 and o.speed_mps > 0:
                t += float(np.linalg.norm(np.diff(np.asarray(o.path_enu_m, float), axis=0), axis=1).sum()) / o.speed_mps
            last = max(last, t)
    return last


def nav_items(scenario: Scenario, waypoints: tuple[MissionWaypoint, ...], loiter_radius_m: float | None = None) -> list[NavItem]:
    """Mission of the navigator in the autopilot's layout (see the module docstring): a last
    waypoint of role "hold" is NAV_LOITER_UNLIM of ``loiter_radius_m`` (negative: counter-clockwise),
    else RTL ends it."""
    entry_alt = float(scenario.entry_enu_m[2])
    items = [NavItem(MAV_CMD_NAV_WAYPOINT, (0.0, 0.0, 0.0)), NavItem(MAV_CMD_NAV_TAKEOFF, (0.0, 0.0, entry_alt), param1=15.0)]
    hold = bool(waypoints) and waypoints[-1].role == "hold"
    items += [NavItem(MAV_CMD_NAV_WAYPOINT, w.pos_enu_m) for w in (waypoints[:-1] if hold else waypoints)]
    if hold:
        items.append(NavItem(MAV_CMD_NAV_LOITER_UNLIM, waypoints[-1].pos_enu_m,
                             param3=float(loiter_radius_m or DEFAULT_LOITER_RADIUS_M)))
    else:
        items.append(NavItem(MAV_CMD_NAV_RETURN_TO_LAUNCH))
    return items


def run_simulation(scenario: Scenario, *, plan: GlobalPlan | None = None, arbiter=None, config: SimConfig = SimConfig(),
                   progress=None, params: AutonomyParams | None = None, extra_detections=None,
                   step_observer=None) -> SimResult:
    """Fly the scenario; ``progress(t_s)`` is called now and then (for a progress bar).

    Probes (``sitl.bench_daemon step-latency``): ``extra_detections(t_s, plane_state, autonomy)``
    returns detections added to each sensor scan (objects not in the truth, as a bench publishes
    them); ``step_observer(t_s, vehicle_state, step_result, wall_s)`` sees every autonomy step
    and the wall time it took."""
    wall0 = time.perf_counter()
    plan_time_s = 0.0
    if arbiter is None:
        # The scenario's arbiter as it was validated: the MDP policy brings its searched Autonomy
        # parameters and collision-risk threshold (autonomy.mdp.configure); the rules, the defaults.
        from autonomy.mdp import configure

        scenario, arbiter, tuned = configure(scenario, tune_planner=plan is None)
        params = params or tuned
    if plan is None:
        t0 = time.perf_counter()
        plan = plan_for(scenario)
        plan_time_s = time.perf_counter() - t0
    autonomy = Autonomy(scenario, plan, arbiter, params=params or AutonomyParams())
    uav = scenario.uav
    nav = AutoNavigator(uav, nav_items(scenario, autonomy.mission, autonomy.hold_loiter_param_m), home_enu_m=(0.0, 0.0, 0.0),
                        wp_radius_m=uav.wp_radius_m, rtl_altitude_m=float(scenario.entry_enu_m[2]),
                        mode=FlightMode.AUTO)
    model = PlaneModel(uav, scenario.wind)
    # Take off pointing away from the fence's centroid: the climb-out stays clear of the buildings.
    # Checked as the daemon checks it before arming (TakeoffBlockedError if a known building is in the way).
    runway_rad = runway_heading_rad(scenario)
    check_climb_out(scenario, World.known_from(scenario), runway_rad, scenario.wind.velocity_enu_mps)
    state = model.state_on_ground((0.0, 0.0, 0.0), runway_rad, armed=True)
    nav.set_current(1)
    truth = TruthWorld(scenario, seed=config.seed)
    tracker = Tracker(scenario.frame)
    dt = config.dt_s
    sensor_every = max(1, int(round(1.0 / (scenario.sensor.rate_hz * dt))))
    autonomy_every = max(1, int(round(1.0 / (config.autonomy_hz * dt))))
    # Recorded from take-off: the report's separations are "over the flight"; coverage, path, time
    # and breaches are judged from the entry, on the samples from entry_k on.
    times, track, seps, seps_b = [], [], [], []
    entry_k = None
    sphere_tracks: dict[str, list] = {}
    dodge_pts: list[np.ndarray] = []
    tracks = ()
    latency_steps = int(round(config.command_latency_s / dt))
    pending: tuple | None = None  # (physics step it lands at, decided at [s], commands) on their way
    landed: list[tuple[float, float]] = []  # (decided, reached the navigator) [s]
    wind_estimate = scenario.wind.velocity_enu_mps if config.wind_estimate else np.zeros(3)

    def command(commands) -> None:
        for cmd in commands:
            if isinstance(cmd, SetMission):
                nav.set_mission(nav_items(scenario, cmd.waypoints, autonomy.hold_loiter_param_m))
                nav.set_current(cmd.current_seq)
                dodge_pts.extend(w.pos_enu_m for w in cmd.waypoints if w.role == "dodge")
            elif isinstance(cmd, SetSpeed):
                nav.new_airspeed_mps = cmd.airspeed_mps  # what MAV_CMD_DO_CHANGE_SPEED sets

    hold_until_s = events_end_s(scenario) + config.hold_after_events_s
    n = 0
    t = 0.0
    returned = False
    entered = False
    while t <= config.max_time_s:
        if not entered and nav.current_index > autonomy.entry_seq:
            entered = True  # the entry waypoint was reached: the survey (and the report) starts
            entry_k = len(times)
        truth.advance(t, state.pos_enu_m, state.vel_enu_mps)
        if n % sensor_every == 0:
            msg = truth.sense(t, state.pos_enu_m)
            dets = msg.detections
            if extra_detections is not None:
                dets = tuple(dets) + tuple(extra_detections(t, state, autonomy))
            tracks = tracker.update(msg.stamp_s, dets)
        if n % autonomy_every == 0 and pending is None:
            vs = VehicleState(t, state.pos_enu_m, state.vel_enu_mps, state.airspeed_mps, nav.current_index,
                              wind_enu_mps=wind_estimate, roll_rad=state.roll_rad)
            wall_step0 = time.perf_counter()
            res = autonomy.step(t, vs, tracks)  # every live track, as the daemon passes them
            if step_observer is not None:
                step_observer(t, vs, res, time.perf_counter() - wall_step0)
            if res.commands:
                pending = (n + latency_steps, t, res.commands)
            if progress is not None and n % (autonomy_every * 50) == 0:
                progress(t)
        if pending is not None and n >= pending[0]:  # with no latency: before this physics step
            command(pending[2])
            landed.append((pending[1], t))
            pending = None
        if n % config.record_every == 0:
            sep_b, sep_a = truth.separation_by_kind_m(t, state.pos_enu_m)
            times.append(t)
            track.append(state.pos_enu_m.copy())
            seps.append(min(sep_b, sep_a))
            seps_b.append(sep_b)
            if entered:
                sph = truth.sphere_states(t)
                for k, ident in enumerate(sph.ids):
                    sphere_tracks.setdefault(ident, []).append((t, *np.asarray(sph.pos_enu_m[k], float)))
        cmd = nav.update(state, dt)
        state = model.step(state, cmd, dt)
        n += 1
        t = n * dt
        if autonomy.returned(nav.current_index) and (t >= hold_until_s or nav.mode != FlightMode.AUTO):
            returned = True
            break
    sep_b, sep_a = truth.separation_by_kind_m(t, state.pos_enu_m)
    times.append(t)
    track.append(state.pos_enu_m.copy())
    seps.append(min(sep_b, sep_a))
    seps_b.append(sep_b)
    if entry_k is None:
        entry_k = len(times) - 1  # never entered: the report judges the last sample only
    flight_times, flight_seps = np.array(times), np.array(seps)
    times_a, track_a, seps_a = flight_times[entry_k:], np.array(track)[entry_k:], flight_seps[entry_k:]
    nearest_building_m = float(np.min(seps_b))
    metrics, raster = flight_metrics(times_a, track_a, seps_a, scenario.fence, scenario.camera,
                                     scenario.planner.safety_clearance_m, flight_separation_m=flight_seps)
    report = flight_report(
        scenario.name, returned and autonomy.all_done, metrics, autonomy.replans, plan_time_s,
        # Extensions (DESIGN: extend compatibly).
        milestones_visited=len(autonomy.visited),
        milestones_unsafe=len(autonomy.unsafe),
        milestones_total=len(plan.all_milestones_m),
        planned_length_m=plan.length_m,
        # The nearest building alone (the minimum above is often an aircraft's): what the
        # collision-risk threshold trades against coverage.
        min_building_separation_m=nearest_building_m if math.isfinite(nearest_building_m) else None,
        decisions=[{"t_s": d.t_s, "action": d.action, "reason": d.reason, "kind": d.kind,
                    "situation": d.detail.get("situation")} for d in autonomy.decisions],
    )
    return SimResult(
        report=report, times_s=times_a, track_m=track_a, separation_m=seps_a, plan=plan, autonomy=autonomy,
        coverage_seen=raster.seen & raster.inside, coverage_origin_m=raster.origin_xy_m,
        coverage_resolution_m=raster.resolution_m,
        sphere_tracks={k: np.array(v) for k, v in sphere_tracks.items()},
        dodge_points_m=np.array(dodge_pts).reshape(-1, 3), wall_time_s=time.perf_counter() - wall0,
        flight_times_s=flight_times, flight_separation_m=flight_seps,
        building_separation_m=np.array(seps_b), commands_landed_s=landed,
    )


def format_report(report: dict, wall_time_s: float | None = None) -> str:
    """The flight report for a terminal."""
    r = report
    lines = [
        f"{r['scenario']}: {'completed' if r['completed'] else 'NOT completed'}",
        f"  coverage          {r['coverage_fraction'] * 100:.1f}% of the fence",
        f"  path length       {r['path_length_m']:.0f} m"
        + (f" (planned {r['planned_length_m']:.0f} m)" if r.get("planned_length_m") is not None else ""),
        f"  flight time       {r['flight_time_s']:.1f} s",
        (f"  min separation    {r['min_separation_m']:.2f} m"
         if r["min_separation_m"] is not None and math.isfinite(r["min_separation_m"])
         else "  min separation    none (no obstacle in the scenario)")
        + (f" (buildings {r['min_building_separation_m']:.2f} m)" if r.get("min_building_separation_m") is not None else ""),
        f"  collisions        {r['collisions']}",
        f"  clearance viol.   {r['clearance_violations']}",
        f"  fence breaches    {r['fence_breaches']}",
        f"  replans           speed {r['replans']['speed']}, local {r['replans']['local']}, global {r['replans']['global']}",
        f"  milestones        {r.get('milestones_visited', 0)} visited, {r.get('milestones_unsafe', 0)} unsafe of {r.get('milestones_total', 0)}",
        f"  plan time         {r['plan_time_s']:.3f} s",
    ]
    if wall_time_s:
        lines.append(f"  simulated {r['flight_time_s']:.0f} s of survey in {wall_time_s:.1f} s of wall time")
    return "\n".join(lines)
