"""The daemon: vehicle link, sensor feed -> tracker, Autonomy.step at 10 Hz, status and commands, watchdog.

:class:`Daemon.run` is one ``asyncio.TaskGroup`` of long-lived tasks:

* ``lifecycle``: wait for the vehicle (heartbeat and a position fix), set
  WP_RADIUS = uav.min_turn_radius_m (the planner's turn model assumes it),
  plan, then either upload the mission and arm + AUTO (``auto_start``) or wait
  for the ``start`` command, or - the vehicle already flying and armed -
  re-attach: download its mission, restore the progress persisted in the
  state directory, resume; it never takes off again;
* ``feed``: detections -> tracker (message stamps mapped to the mission clock);
  ``uav/<id>/tracks`` at 2 Hz while anyone subscribes;
* ``autonomy``: 10 Hz ``Autonomy.step`` on the :class:`AutonomyWorker` thread
  (one call at a time; the event loop serves telemetry, heartbeats and the
  watchdog meanwhile), and at once when the feed confirms a new track; a SetMission becomes a verified
  mission change (:meth:`daemon.vehicle.VehicleLink.set_mission`), a refused
  one ``Autonomy.mission_rejected()`` (the old mission keeps flying); a
  SetSpeed becomes DO_CHANGE_SPEED; every decision is an event;
* ``coverage``: the camera footprint swept into the coverage raster at COVERAGE_HZ (5 Hz)
  from telemetry, whatever the autonomy tick awaits;
* ``status``: ``uav/<id>/status`` at ``status_hz`` and on change, tracks;
* ``watchdog``: sd_notify WATCHDOG=1 only while the autonomy loop ticks;
  feed-loss failsafe.

Stop (SIGTERM/SIGINT: ``stop`` set): the tasks are cancelled, the configured
``daemon_loss`` failsafe is applied to a flying aircraft (continue = leave it
on its last good mission), progress is saved, Zenoh and MAVSDK are closed;
all bounded so the whole stop takes < 5 s.

The mission clock (Autonomy's ``now_s``) is real seconds since the daemon
started times ``clock_scale`` (1 on an aircraft; the SITL speedup with a
sped-up emulator).
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import dataclasses
import faulthandler
import functools
import json
import logging
import math
import os
import queue
import socket
import threading
import time
from pathlib import Path

import numpy as np

from autonomy.core import FIRST_WAYPOINT_SEQ, Autonomy, MissionWaypoint, SetMission, SetSpeed, VehicleState
from autonomy.coverage import CoverageRaster
from autonomy.scenario import Wind
from daemon.config import DaemonConfig
from daemon.status import StatusBus, event_message, status_message
from daemon.vehicle import (
    MODE_AUTO,
    MODE_LOITER,
    MODE_NAMES,
    MODE_RTL,
    CommandDenied,
    MissionUploadError,
    VehicleError,
    VehicleLink,
    raw_items,
    same_mission,
    waypoints_from_items,
)
from sensors.aio import cancel_and_wait, wait_for

log = logging.getLogger(__name__)

PROGRESS_FILE = "progress.json"
COVERAGE_FILE = "coverage.npy"
# The vehicle's last verified mission and the change being written (VehicleLink.on_mission_record):
# what a restarted daemon compares the vehicle's mission with.
MISSION_FILE = "mission.json"
STOP_BUDGET_S = 4.5  # SIGTERM -> exit [s]: the clean stop, or a forced one with a stack dump
TRACKS_HZ = 2.0  # uav/<id>/tracks rate (while subscribed)
DEAD_RECKON_MAX_S = 1.0  # a position sample older than this [s of flight] is not carried further
# The coverage sweep's rate [Hz of flight] (no faster than loop_hz): a 0.2 s chord of a 50 m turn
# lies 0.09 m inside its arc, and each sweep costs a wakeup of the loop, a geodetic conversion
# and the raster's update, 0.3-0.4 ms of CPU cold (the CPU bench: 0.55% of a core at 10 Hz).
COVERAGE_HZ = 5.0
TICK_FAILURES_FAILSAFE = 3  # autonomy ticks failing in a row before the daemon_loss failsafe applies
# A mission change taking longer than this [s] is told as a warning: on a clean link it takes
# tens of ms, and the flight was measured safe with commands landing 0.6 s late (tests/
# test_simulate.py); through a link that loses messages each lost item costs ArduPilot's 1 s
# re-request, and every reaction lands that much later.
SLOW_CHANGE_S = 1.0
# A mode change the autopilot refused and the daemon still needs (a failsafe's LOITER / RTL, AUTO
# when the feed is back): asked again this often [s], told once.
MODE_RETRY_S = 2.0
WIND_WAIT_S = 15.0  # link up this long without a wind estimate: warn that predictions run in still air


def wind_status(s) -> dict | None:
    """The wind the autonomy predicts in, for the status (an extension of the contract): where
    it blows from [deg true], its horizontal speed [m/s] and the estimate's age [s]; None when
    the autopilot has sent none (predictions in still air)."""
    if s is None or s.wind_mono_s is None:
        return None
    n, e, _ = s.wind_ned_mps
    w = Wind.from_velocity_enu(e, n)
    return {"from_deg": round(w.from_deg, 1), "speed_mps": round(w.speed_mps, 2),
            "age_s": round(max(0.0, time.monotonic() - s.wind_mono_s), 1)}


class AutonomyWorker:
    """The thread every Autonomy call runs on, one call at a time, in submission order.

    A CPU-bound call (a step may amend the mission: up to seconds) runs off the event loop, so
    telemetry, the watchdog and SIGTERM are served meanwhile.  One long-lived daemon thread
    instead of one thread per call: no thread start on the loop at every tick (it waited for the
    new thread to be scheduled, and cost CPU at 10-20 Hz), a stopping daemon never waits for it,
    and even a caller cancelled mid-call never gets a second Autonomy call running beside the
    first (the next waits in the queue).  The queue is bounded (``max_pending``): a call beyond
    it is refused with :class:`WorkerBusy` (the caller skips that tick); the daemon awaits each
    call under its autonomy lock, so at most one waits behind a cancelled one.
    """

    def __init__(self, max_pending: int = 4, name: str = "autonomy"):
        self._q: queue.Queue = queue.Queue(maxsize=max_pending)
        self._name = name
        self._thread: threading.Thread | None = None
        self._closed = False

    def submit(self, fn, *args) -> asyncio.Future:
        """``fn(*args)`` on the worker thread; the returned future (of the running loop) gets its result."""
        if self._closed:
            raise WorkerBusy("the autonomy worker is stopped")
        loop = asyncio.get_running_loop()
        fut = loop.create_future()
        try:
            self._q.put_nowait((loop, fut, fn, args))
        except queue.Full:
            raise WorkerBusy(f"{self._q.maxsize} Autonomy calls already waiting") from None
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, name=self._name, daemon=True)
            self._thread.start()
        return fut

    def close(self) -> None:
        """No more calls; the thread ends after the one it runs (never joined: it is a daemon thread)."""
        if not self._closed:
            self._closed = True
            try:
                self._q.put_nowait(None)
            except queue.Full:
                pass  # the thread is busy with a full queue; it is a daemon thread and dies with the process

    @staticmethod
    def _settle(fut: asyncio.Future, ok: bool, value) -> None:
        if not fut.done():
            fut.set_result(value) if ok else fut.set_exception(value)

    def _run(self) -> None:
        while True:
            item = self._q.get()
            if item is None:
                return
            loop, fut, fn, args = item
            try:
                outcome = (True, fn(*args))
            except BaseException as exc:  # noqa: BLE001 - handed to the awaiting task, not swallowed
                outcome = (False, exc)
            try:
                loop.call_soon_threadsafe(self._settle, fut, *outcome)
            except RuntimeError:
                pass  # the loop has closed: the daemon stopped, nobody waits for this result


def decision_event_kind(d) -> str:
    """The ``uav/<id>/events`` kind a step's decision is published as: "replan" for one that changed
    the mission or the speed, "warning" for one the autonomy flags for the operator (a threat it
    cannot answer yet: an obstacle in the take-off climb below the break-off height), else
    "decision"."""
    return "replan" if d.kind else "warning" if d.detail.get("warning") else "decision"


def _wake_up(fut: asyncio.Future) -> None:
    if not fut.done():
        fut.set_result(None)


class WorkerBusy(RuntimeError):
    """The autonomy worker refused a call (stopped, or too many waiting)."""


class SdNotify:
    """sd_notify(3) over $NOTIFY_SOCKET (no dependency); a no-op outside systemd."""

    def __init__(self, path: str | None = None):
        self.path = path if path is not None else os.environ.get("NOTIFY_SOCKET")
        self.sent: list[str] = []
        self._sock = None
        if self.path:
            addr = "\0" + self.path[1:] if self.path.startswith("@") else self.path
            self._addr = addr
            self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)

    @property
    def enabled(self) -> bool:
        return self._sock is not None

    def watchdog_interval_s(self) -> float | None:
        us = os.environ.get("WATCHDOG_USEC")
        return int(us) / 1e6 if us and us.isdigit() else None

    def notify(self, text: str) -> None:
        self.sent.append(text)
        if self._sock is not None:
            try:
                self._sock.sendto(text.encode(), self._addr)
            except OSError as e:
                log.debug("sd_notify: %s", e)


def position_enu(s, frame, clock_scale: float) -> tuple[np.ndarray, np.ndarray]:
    """Position [m, ENU] now and velocity [m/s, ENU] of a vehicle snapshot with a valid position.
    The position is as old as its sample (GLOBAL_POSITION_INT comes at 2-5 Hz: up to 6 m at
    30 m/s): carried forward to now along the velocity, as far as DEAD_RECKON_MAX_S of flight
    (``clock_scale``: the aircraft's seconds per wall second)."""
    pos = np.asarray(frame.point_to_enu(s.lat_deg, s.lon_deg, s.rel_alt_m), float)
    n, e, d = s.vel_ned_mps
    vel = np.array([e, n, -d])
    if s.position_mono_s is not None:
        age_s = min(max(0.0, time.monotonic() - s.position_mono_s) * clock_scale, DEAD_RECKON_MAX_S)
        pos = pos + vel * age_s
    return pos, vel


class Daemon:
    """See the module docstring."""

    def __init__(self, config: DaemonConfig, scenario=None, *, notifier: SdNotify | None = None, plan=None):
        self._autonomy_lock = asyncio.Lock()  # one Autonomy call at a time (loop tick or operator replan)
        self._worker = AutonomyWorker()  # ... on one thread off the event loop
        self.cfg = config
        self.scenario = scenario if scenario is not None else config.load_scenario()
        # The arbiter (and, for the MDP, its policy file) at start: a policy that does not load is
        # refused before the vehicle is touched, not after it has been connected to.
        from autonomy.mdp import configure

        self._planning_scenario, self._arbiter, self._arbiter_params = configure(self.scenario,
                                                                                 tune_planner=plan is None)
        self.notify = notifier or SdNotify()
        self._plan = plan
        self.state = "connecting"
        self.autonomy: Autonomy | None = None
        self.vehicle: VehicleLink | None = None
        self.tracker = None
        self.feed = None
        self.bus: StatusBus | None = None
        self.plan_time_s = 0.0
        self._t0_mono = time.monotonic()
        self._bank_sample = None  # the last velocity sample and the bank it gave (_bank_from_turn_rate)
        self._t0_unix = time.time()
        self._last_tick_mono = time.monotonic()
        self._last_decision: dict | None = None
        self._start_evt = asyncio.Event()
        self._status_dirty = asyncio.Event()
        self._poked = False  # a track confirmed, or a building first seen: step now, not at the next tick
        self._wake: asyncio.Future | None = None  # what the autonomy loop waits on between ticks
        self._confirmed_ids: frozenset = frozenset()
        self._building_ids: frozenset = frozenset()  # live building tracks, tentative ones too
        self._failsafe_paused = False
        # What the operator's resume goes back to: "returning" for a pause taken during a return
        # (pause holds the aircraft where it is; resume must not turn the return back into the survey).
        self._resume_to = "flying"
        self._seen_mode: int | None = None  # the autopilot's mode at the last tick (mode changes are edges)
        self._seen_armed = False  # the vehicle armed at the last tick (a disarm in flight is an edge)
        self._feed_seen = False
        self._feed_outage_told = False  # feed_loss = continue: the outage warned of
        self._feed_failsafe_next_mono: float | None = None  # both safe modes refused: the next try
        self._feed_resume_next_mono = 0.0  # feed back, AUTO refused: the next try
        self._feed_resume_told: str | None = None  # the refusal of AUTO last told
        self._entered = False
        self._told_unverified = False  # the last mission_suspect the events told of
        self._replaced: tuple | None = None  # (items reported, own item then) once someone else's mission flies
        self._replaced_reports: set = set()  # stamps of the MISSION_CURRENT reports that disagreed
        self.mission_audits = 0  # in-flight read-backs of the vehicle's mission (see _mission_audit_loop)
        self._own_seq = FIRST_WAYPOINT_SEQ
        self._refusal_key: tuple | None = None  # what the last refused start was refused for (told once)
        self._climb_out_told: str | None = None  # the clear climb-out last told (told when it changes)
        self._clear_headings: tuple | None = None  # ((buildings, wind e, wind n), "20-40, ... deg") of the last scan
        self._reattached = False
        self._mission_record = None  # (last_good, pending) the previous run left in MISSION_FILE
        self._last_pos: np.ndarray | None = None
        self._last_radius_m = 0.0  # the camera footprint's radius at _last_pos [m]
        self._last_saved = None
        self.raster = CoverageRaster.for_fence(self.scenario.fence, 5.0)
        self.state_dir = Path(config.state_dir)
        self.mission_changes = 0
        self.mission_failures = 0
        self.last_change_s: float | None = None  # how long the last mission change took [s, wall clock]
        self.events: list[dict] = []  # the last few (tests, status view)
        self.loop_ticks = 0
        self.tick_errors = 0  # autonomy ticks that raised (a defect): counted, told, survived
        self._tick_errors_in_row = 0
        self._tick_failsafe_refused = False  # the failsafe of failing steps found both safe modes refused
        self._tick_failsafe_next_mono = 0.0
        self._linked_since_mono: float | None = None  # the autopilot link up since (the wind check)
        self._wind_warned = False

    # -- clocks ---------------------------------------------------------------------

    def now_s(self) -> float:
        return (time.monotonic() - self._t0_mono) * self.cfg.clock_scale

    def stamp_to_mission_s(self, unix_s: float) -> float:
        return (unix_s - self._t0_unix) * self.cfg.clock_scale

    # -- events and state ----------------------------------------------------------------

    def event(self, kind: str, message: str, **fields) -> None:
        ev = event_message(self.cfg.vehicle_id, kind, message, **fields)
        self.events = (self.events + [ev])[-100:]
        (log.warning if kind in ("warning", "error") else log.info)("%s: %s", kind, message)
        if self.bus is not None:
            self.bus.publish_event(ev)

    def set_state(self, state: str, why: str = "") -> None:
        if state != "paused":
            self._resume_to = "flying"  # a pause ended by anything (a pilot's AUTO, the feed back) is over
        if state != self.state:
            old, self.state = self.state, state
            self.event("state", f"{old} -> {state}" + (f": {why}" if why else ""), state=state, previous=old)
            self.notify.notify(f"STATUS={state}{': ' + why if why else ''}")
            self._status_dirty.set()

    # -- run ---------------------------------------------------------------------------------

    async def run(self, stop: asyncio.Event) -> int:
        from sensors.feed import DetectionFeed, close_quietly, open_session
        from sensors.tracker import Tracker

        loop = asyncio.get_running_loop()
        # MAVSDK's blocking calls and Zenoh's open/close share the default executor: make room.
        loop.set_default_executor(concurrent.futures.ThreadPoolExecutor(max_workers=32, thread_name_prefix="daemon"))
        self.state_dir.mkdir(parents=True, exist_ok=True)
        self.tracker = Tracker(self.scenario.frame)
        session = await open_session(self.cfg.zenoh)
        self.bus = StatusBus(session, self.cfg.vehicle_id, self._command)
        ap = self.cfg.autopilot
        try:
            with self.bus:
                async with VehicleLink(ap.url, timeout_s=ap.timeout_s, heartbeat_timeout_s=ap.heartbeat_timeout_s,
                                       reconnect_after_s=ap.reconnect_after_s,
                                       upload_attempts=ap.upload_attempts) as vehicle, \
                        DetectionFeed(self.cfg.zenoh, self.cfg.vehicle_id, session=session, close_timeout_s=1.0) as feed:
                    self.vehicle, self.feed = vehicle, feed
                    vehicle.on_change = lambda s: self._status_dirty.set()
                    # Read before anything can be written: what the previous run left (re-attach).
                    self._mission_record = self._load_mission_record()
                    vehicle.on_mission_record = self._save_mission_record
                    self.notify.notify("READY=1")
                    self.notify.notify("STATUS=connecting to the autopilot")
                    z = self.cfg.zenoh
                    log.info("vehicle %s: connecting to the autopilot at %s; Zenoh %s%s%s", self.cfg.vehicle_id, ap.url,
                             z.mode, f", listening on {', '.join(z.listen)}" if z.listen else "",
                             f", connecting to {', '.join(z.connect)}" if z.connect else "")
                    try:
                        async with asyncio.TaskGroup() as tg:
                            tasks = [tg.create_task(c, name=n) for n, c in (
                                ("lifecycle", self._lifecycle()), ("feed", self._feed_loop()),
                                ("autonomy", self._autonomy_loop()), ("coverage", self._coverage_loop()),
                                ("status", self._status_loop()),
                                ("mission-audit", self._mission_audit_loop()),
                                ("watchdog", self._watchdog()))]
                            await stop.wait()
                            # Each task cancelled until it ends: the stop never rests on every
                            # library honouring one cancel (a lost one hung the stop for ever).
                            stubborn = await cancel_and_wait(tasks, what="daemon task")
                            if stubborn:
                                self.event("warning", f"stop: {', '.join(stubborn)} survived a cancel")
                    except* asyncio.CancelledError:
                        pass
                    self.notify.notify("STOPPING=1")
                    await self._on_stop()
        finally:
            self._worker.close()
            await close_quietly(session=session, timeout_s=1.0)
        return 0

    async def _on_stop(self) -> None:
        """The daemon_loss failsafe on a flying aircraft, then the progress saved (bounded)."""
        v = self.vehicle
        fs = self.cfg.failsafe.daemon_loss
        snap = v.snapshot if v else None
        airborne = self.state in ("flying", "paused") or (
            self.state == "link_lost" and getattr(self, "_prev_state", "flying") in ("flying", "paused"))
        if snap is not None and snap.connected and snap.flying and fs != "continue" \
                and self.state in ("flying", "paused"):
            await self._failsafe_mode(fs, "daemon stopping", timeout_s=2.0)
        elif fs != "continue" and airborne and not (snap is not None and snap.connected):
            # Nothing can be commanded, and what the aircraft flies is not known: say so, instead
            # of claiming it stays on its last good mission.
            self.event("error", f"daemon stopping: failsafe {fs} not applied: no autopilot link; the aircraft flies "
                       f"on as the autopilot decides (mode {snap.mode if snap else 'UNKNOWN'} when last heard, "
                       "or its own failsafe)")
        else:
            self.event("info", "daemon stopping: the aircraft stays on its last good mission")
        self.save_progress(force=True)
        self.set_state("stopped")
        if self.bus is not None:
            self.bus.publish_status(self.status())

    # -- lifecycle -----------------------------------------------------------------------

    async def _lifecycle(self) -> None:
        from autonomy.errors import PlanningError
        from autonomy.planner import plan_global

        v = self.vehicle
        self.set_state("connecting")
        await v.wait_connected()
        await v.wait_position(timeout_s=3600.0)
        if self.cfg.autopilot.set_wp_radius:
            r = self.scenario.uav.wp_radius_m  # the L1 distance: what the autonomy predicts the flight with
            try:
                await v.set_param("WP_RADIUS", r)
                self.event("info", f"WP_RADIUS set to {r:.0f} m (the autonomy's flight prediction)")
            except VehicleError as e:
                self.event("warning", f"could not set WP_RADIUS: {e}")
        self.set_state("planning")
        # The scenario's arbiter as it was validated (the MDP policy's threshold and parameters, or the rules).
        scenario = self._planning_scenario
        t0 = time.perf_counter()
        try:
            plan = self._plan if self._plan is not None else await asyncio.to_thread(plan_global, scenario)
        except PlanningError as e:
            # Told on the bus before the daemon ends (exit status 3, the same line on stderr).
            self.event("error", f"no safe plan: {e}")
            self.set_state("no_plan", str(e))
            raise
        self.plan_time_s = time.perf_counter() - t0 if self._plan is None else 0.0
        self.autonomy = Autonomy(scenario, plan, self._arbiter, params=self._arbiter_params)
        self.event("info", f"global plan: {len(plan.mission_waypoints_m)} waypoints, {plan.length_m:.0f} m, "
                   f"{self.plan_time_s:.2f} s", plan_time_s=self.plan_time_s)
        snap = v.snapshot
        if snap.flying:
            await self._reattach()
            return
        self._clear_progress()
        init = self.autonomy.initial_mission()
        told = None
        while True:
            try:
                await v.set_mission(self._items(init.waypoints), None)
                break
            except MissionUploadError as e:
                # Told once per reason, not every 3-4 s while the vehicle refuses (each round is
                # in the log and in status mission_link.attempts_failed).
                if str(e) != told:
                    self.event("error", f"initial mission upload failed: {e}; retrying every 2 s")
                    told = str(e)
                else:
                    log.warning("initial mission upload failed again: %s", e)
                await asyncio.sleep(2.0)
        if told is not None:
            self.event("info", "initial mission upload done after the failures told")
        self.mission_changes += 1
        self.set_state("ready", "mission uploaded")
        self.save_progress(force=True)
        if not self.cfg.auto_start:
            self.event("info", "waiting for the start command")
            await self._start_evt.wait()
        told = None
        while True:
            self._refusal_key = None
            ok, err = await self._start()
            if ok:
                return
            # A blocked take-off is said once, not every 2 s until the aircraft is turned, and not
            # again when only its measured clearance moves with the wind estimate.
            key = self._refusal_key if self._refusal_key is not None else err
            if key != told:
                self.event("error", f"start failed: {err}; retrying every 2 s")
                told = key
            await asyncio.sleep(2.0)

    async def _takeoff_blocked(self) -> str | None:
        """Why the aircraft must not take off on the heading it stands on (None: clear); see
        :mod:`autonomy.takeoff`.  Without a heading from the autopilot the climb-out cannot be
        checked, and it does not take off either."""
        from autonomy.takeoff import TakeoffBlockedError, check_climb_out, clear_takeoff_sectors_deg, format_sectors

        snap = self.vehicle.snapshot
        if snap.heading_deg is None:
            self._refusal_key = ("no heading",)
            return "the autopilot reports no heading: the take-off climb-out cannot be checked"
        heading_rad = math.pi / 2.0 - math.radians(snap.heading_deg)
        n, e, _ = snap.wind_ned_mps if snap.wind_mono_s is not None else (0.0, 0.0, 0.0)
        a = self.autonomy
        world = a.world()
        try:
            c = await self._worker.submit(check_climb_out, a.scenario, world, heading_rad, (e, n, 0.0))
        except TakeoffBlockedError as exc:
            self._refusal_key = exc.key
            # The clear headings depend on the buildings and the wind, not on the heading: one scan
            # (36 climb-outs, 0.2 s) per change of those, not one per start retry (every 2 s).
            key = (len(world.obstacles.cyl_radius_m), round(e), round(n))
            if self._clear_headings is None or self._clear_headings[0] != key:
                sectors = await self._worker.submit(clear_takeoff_sectors_deg, a.scenario, world, (e, n, 0.0))
                self._clear_headings = (key, format_sectors(sectors))
            return f"{exc} (clear headings: {self._clear_headings[1]})"
        told = (f"take-off climb-out on heading {snap.heading_deg:.0f} deg: clear of the known buildings "
                f"by {c.clearance_m:.0f} m" if math.isfinite(c.clearance_m) else
                f"take-off climb-out on heading {snap.heading_deg:.0f} deg: no known building")
        # Said when it changes, not at every try: a start retried every 2 s (the arming or AUTO
        # refused) told it 30 times a minute, pushing the refusal itself out of the event log.
        if told != self._climb_out_told:
            self._climb_out_told = told
            self.event("info", told)
        return None

    async def _start(self) -> tuple[bool, str]:
        v = self.vehicle
        if not v.snapshot.flying:
            fs = self.cfg.failsafe.feed_loss
            if fs != "continue" and not self.feed_alive():
                # The feed-loss failsafe guards a feed lost in flight; one that never came (not
                # started, another vehicle id, a dead sensor) let the aircraft take off blind.
                self._refusal_key = ("no feed",)
                return False, (f"no sensor feed (no valid detection message in the last "
                               f"{self.cfg.failsafe.feed_timeout_s:g} s): the aircraft does not take off without one "
                               f"(failsafe.feed_loss = {fs}; 'continue' flies without it)")
            blocked = await self._takeoff_blocked()
            if blocked is not None:
                self._climb_out_told = None  # once clear again, said again
                return False, blocked
            # What arms is what flies: a mission another ground station uploaded since this daemon's
            # would take off unprotected (the autonomy counts its progress on its own items).
            try:
                held = await v.download()
                if v.last_good is not None and not same_mission(held, v.last_good):
                    self.event("warning", f"the vehicle's mission ({len(held)} items) is not the one this daemon "
                               "uploaded (another ground station?): uploading it again before the take-off")
                    await v.set_mission(v.last_good, None)
            except VehicleError as e:
                self._refusal_key = ("mission check",)
                return False, f"the vehicle's mission could not be checked before the take-off: {e}"
        armed_here = False
        try:
            if not v.snapshot.armed:
                await v.arm()
                armed_here = True
            await v.set_current(1)
            await v.set_mode(MODE_AUTO)
        except VehicleError as e:
            if armed_here and isinstance(e, CommandDenied):
                return False, await self._disarm_after_failed_start(e)
            return False, str(e)
        self.set_state("flying", "armed, AUTO")
        self._climb_out_told = None  # the next take-off (after a reboot on the ground) is told again
        return True, ""

    async def _disarm_after_failed_start(self, refused: VehicleError) -> str:
        """The start armed the aircraft, then the autopilot refused the current item or AUTO: it
        stands armed on the ground in its old mode, where nobody expects a live motor (with
        auto_start until the next try, 2 s later).  Disarmed again; the reason to return.  Only
        after a refusal: a command whose answer was lost may have switched to AUTO, and an
        aircraft on its take-off roll is not disarmed from here."""
        v = self.vehicle
        if v.snapshot.flying or v.snapshot.custom_mode == MODE_AUTO:
            return f"{refused} (the vehicle is in {v.snapshot.mode}: left armed)"
        try:
            await v.disarm()
        except VehicleError as e:
            return f"{refused}; disarming again failed ({e}): the aircraft stands ARMED on the ground"
        return f"{refused} (disarmed again)"

    async def _reattach(self) -> None:
        """The vehicle is flying: take over its mission and the saved progress; never take off again."""
        v = self.vehicle
        a = self.autonomy
        # Without the vehicle's mission nothing the autonomy would command is safe (it would amend
        # a mission it only guesses): keep asking while the aircraft flies its own mission.  The
        # autopilot refuses downloads while an upload is under way, up to its 8 s upload timeout
        # after a daemon killed mid-change.
        items = None
        told = False
        while items is None:
            try:
                items = await v.download()
            except VehicleError as e:
                if not told:
                    self.event("warning", f"re-attach: mission download failed: {e}; retrying every 1 s, the aircraft "
                               "flies its own mission meanwhile")
                    told = True
                await asyncio.sleep(1.0)
        saved = self._load_progress()
        if saved and saved.get("own_seq", 0) >= FIRST_WAYPOINT_SEQ:
            self._own_seq = int(saved["own_seq"])
        items, finish = self._vehicle_mission_on_reattach(items)
        if finish:
            seq = min(max(v.snapshot.mission_current, 1), len(items) - 1)
            try:
                await v.set_current(seq)
                self._save_mission_record(items, None)
            except VehicleError as e:
                self.event("error", f"re-attach: setting the current item {seq} again failed: {e}")
        pts = waypoints_from_items(self.scenario, items)
        mission = None
        if saved and len(saved.get("mission", [])) == len(pts):
            sm = saved["mission"]
            if all(np.linalg.norm(np.array(w[:3]) - p) < 2.0 for w, p in zip(sm, pts)):
                mission = tuple(MissionWaypoint(np.array(w[:3], float), w[3], w[4]) for w in sm)
        if mission is None and len(pts):
            hold_last = bool(items[2:]) and items[-1].command == 17  # the tour's hold (NAV_LOITER_UNLIM)
            mission = tuple(MissionWaypoint(p, "hold" if hold_last and k == len(pts) - 1 else "path", None)
                            for k, p in enumerate(pts))
        if mission:
            # (a refused first change falls back to what flies; the hold as the vehicle flies it)
            a.restore(mission, a.visited, a.unsafe,
                      hold_loiter_param_m=float(items[-1].param3) if items[2:] and items[-1].command == 17 else None)
        if saved:
            replans = {k: max(a.replans.get(k, 0), int(n)) for k, n in saved.get("replans", {}).items()}
            a.restore(a.mission, a.visited | set(saved.get("visited", [])), a.unsafe | set(saved.get("unsafe", [])), replans)
            self._entered = bool(saved.get("entered", False))
            cov = self.state_dir / COVERAGE_FILE
            try:
                seen = np.load(cov)
                if seen.shape == self.raster.seen.shape:
                    self.raster.seen |= seen.astype(bool)
            except (OSError, ValueError):
                pass
        self._reattached = True
        mode = v.snapshot.custom_mode
        self.event("info", f"re-attached to a flying vehicle (mode {v.snapshot.mode}, item {v.snapshot.mission_current}, "
                   f"{len(a.visited)} milestones visited before)")
        if self._replaced is not None:
            self.set_state("paused", "re-attached to a vehicle flying someone else's mission")
        else:
            self.set_state("flying" if mode == MODE_AUTO else ("returning" if mode == MODE_RTL else "paused"),
                           "re-attached")

    def _vehicle_mission_on_reattach(self, items: list) -> tuple[list, bool]:
        """The mission to take over from a flying vehicle whose mission read back as ``items``,
        judged against what the previous run recorded (:data:`MISSION_FILE`):

        * the last mission it verified: taken over;
        * the change it was making when it stopped, whole on the vehicle (killed between the
          upload and the set-current): taken over, and its current item set again (ArduPlane
          flies to the target it loaded before the upload until then);
        * neither, with a change recorded as under way: the change was cut off half-written
          (ArduPilot writes items as they arrive), so the last verified mission is restored
          (:meth:`VehicleLink.begin_restore`; no autonomy step until it holds);
        * neither, with no change under way: someone else (another ground station) changed the
          mission while this daemon was down.  As in flight (:meth:`_mission_replaced`) the
          autonomy stands by (its own mission restored as the one it last verified, no step)
          until ``resume`` or ``replan`` plans the rest of the survey from where the aircraft is;
          the aircraft flies the other mission meanwhile, untouched;
        * no record (the first run on this state directory): taken over as found.

        Returns (the mission the autonomy takes as its own -- the last good one if it is being
        restored or someone else's flies --, whether its current item must be set again)."""
        v = self.vehicle
        good, pending = self._mission_record if self._mission_record is not None else (None, None)
        if good is None or same_mission(items, good):
            v.adopt_mission(items)
            self._save_mission_record(items, None)
            return items, False
        if pending is not None and same_mission(items, pending):
            v.adopt_mission(items)  # the record keeps it pending until the current item is set
            self.event("warning", "re-attach: the mission change under way when the daemon stopped is whole on the "
                       "vehicle; its current item is set again")
            return items, True
        if pending is not None:
            self.event("error", f"re-attach: the vehicle holds a half-written mission ({len(items)} items), cut off "
                       f"when the daemon stopped; restoring the last verified one ({len(good)} items)")
            v.begin_restore(good)
            return list(good), False
        v.adopt_mission(good)  # ours, as in flight after someone else's upload (the record stays)
        self._stand_by_for_foreign_mission(len(items), f"re-attach: the vehicle's {len(items)} items are not the "
                                           f"{len(good)} this daemon last verified")
        return list(good), False

    def _save_mission_record(self, last_good, pending) -> None:
        """Persist (last_good, pending) atomically (VehicleLink.on_mission_record)."""
        def rows(items):  # RawItem's fields in order (dataclasses.astuple deep-copies: 30x slower)
            return None if items is None else [list(vars(i).values()) for i in items]

        try:
            # Durable: after a power loss mid-upload an old record would have the restarted daemon
            # take the half-written mission for someone else's and fly it (1 ms here, more on SD).
            self._write_state(MISSION_FILE, {"last_good": rows(last_good), "pending": rows(pending)}, durable=True)
        except OSError as e:
            log.warning("cannot save the mission record in %s: %s", self.state_dir, e)

    def _load_mission_record(self):
        """(last_good, pending) as the previous run left them, or None (none, another vehicle or
        scenario, or unreadable: said in the log, and the vehicle's mission is taken as found)."""
        from daemon.vehicle import RawItem

        def items(rows):
            return None if rows is None else [RawItem(*r) for r in rows]

        try:
            d = self._read_state(MISSION_FILE)
            return None if d is None else (items(d["last_good"]), items(d["pending"]))
        except (OSError, ValueError, TypeError, KeyError) as e:
            log.warning("ignoring the mission record %s: %s", self.state_dir / MISSION_FILE, e)
            return None

    def _write_state(self, name: str, fields: dict, durable: bool = False) -> None:
        """``fields`` as the state file ``name``, this vehicle's and scenario's, written atomically
        (a temporary file replaced: a daemon killed meanwhile leaves the previous one).  With
        ``durable`` the data and the rename are on the disk when this returns (fsync of the file,
        then of the directory): it survives the companion computer's power loss too.  OSError."""
        data = {"schema": 1, "scenario": self.scenario.name, "vehicle_id": self.cfg.vehicle_id, **fields}
        tmp = self.state_dir / (name + ".tmp")
        with open(tmp, "w") as f:
            f.write(json.dumps(data))
            if durable:
                f.flush()
                os.fsync(f.fileno())
        os.replace(tmp, self.state_dir / name)
        if durable:
            fd = os.open(self.state_dir, os.O_RDONLY)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)

    def _read_state(self, name: str) -> dict | None:
        """The state file ``name`` parsed, if it is this vehicle's and scenario's; None if absent or
        another's.  ValueError if it is not a JSON object; OSError if it cannot be read."""
        try:
            text = (self.state_dir / name).read_text()
        except FileNotFoundError:
            return None
        d = json.loads(text)
        if not isinstance(d, dict):
            raise ValueError("not a JSON object")
        if d.get("scenario") != self.scenario.name or d.get("vehicle_id") != self.cfg.vehicle_id:
            return None
        return d

    def _items(self, waypoints) -> list:
        pts = np.array([w.pos_enu_m for w in waypoints], float).reshape(-1, 3)
        a = self.autonomy
        return raw_items(self.scenario, pts, takeoff=not self._reattached, roles=[w.role for w in waypoints],
                         loiter_radius_m=a.hold_loiter_param_m if a is not None else None)

    # -- feed ----------------------------------------------------------------------------

    async def _feed_loop(self) -> None:
        from sensors.messages import encode_tracks

        last_pub = 0.0
        while True:
            msg = await self.feed.get()
            self._feed_seen = True
            t = self.stamp_to_mission_s(msg.stamp_s)
            tracks = self.tracker.update(t, msg.detections)
            confirmed = frozenset(tr.id for tr in tracks if tr.confirmed)
            buildings = frozenset(tr.id for tr in tracks if tr.kind == "cylinder")
            if confirmed - self._confirmed_ids or buildings - self._building_ids:
                # A new obstacle, or a building's first sighting (the step answers it ahead of its
                # confirmation, Autonomy._speculate): step now, not at the next tick.
                self._poke_autonomy()
            self._confirmed_ids = confirmed
            self._building_ids = buildings
            # uav/<id>/tracks at TRACKS_HZ, and only while someone subscribes (encoding 20 tracks
            # costs about 0.9 ms: 0.4% of a core at 5 Hz, for nobody when no ground station listens).
            if time.monotonic() - last_pub >= 1.0 / TRACKS_HZ:
                last_pub = time.monotonic()  # asked at TRACKS_HZ too, not at every message
                if self.bus.wanted("tracks"):
                    self.bus.publish_tracks(encode_tracks(time.time(), tracks, self.scenario.frame))

    def feed_alive(self) -> bool:
        s = self.feed.seconds_since_last_valid_message() if self.feed else None
        return s is not None and s < self.cfg.failsafe.feed_timeout_s

    # -- autonomy ----------------------------------------------------------------------------

    def vehicle_state(self, now_s: float) -> VehicleState | None:
        s = self.vehicle.snapshot
        if not (s.connected and s.position_valid):
            return None
        pos, vel = position_enu(s, self.scenario.frame, self.cfg.clock_scale)
        n, e, _ = s.vel_ned_mps
        wn, we, wd = s.wind_ned_mps
        air = s.airspeed_mps if math.isfinite(s.airspeed_mps) else float(np.hypot(n, e))
        return VehicleState(now_s, pos, vel, air, int(s.mission_current),
                            s.mode, np.array([we, wn, -wd]), roll_rad=self._bank_from_turn_rate(n, e))

    def _check_wind(self) -> None:
        """An operator must know when the predictions run in still air: a warning event once the
        link has been up WIND_WAIT_S without a wind estimate (the link asks for WIND at 1 Hz),
        an info event when one arrives after that."""
        now = time.monotonic()
        if self._linked_since_mono is None:
            self._linked_since_mono = now
        has_wind = self.vehicle.snapshot.wind_mono_s is not None
        if not has_wind and not self._wind_warned and now - self._linked_since_mono >= WIND_WAIT_S:
            self._wind_warned = True
            self.event("warning", f"no wind estimate from the autopilot (WIND, #168) in {WIND_WAIT_S:g} s: "
                       "the autonomy predicts in still air")
        elif has_wind and self._wind_warned:
            self._wind_warned = False
            self.event("info", "wind estimate received from the autopilot: the autonomy predicts in it")

    def _bank_from_turn_rate(self, vn: float, ve: float) -> float:
        """The bank of a coordinated turn at the ground track's turn rate: tan(roll) = V omega / g
        (right turn positive).  The prediction starts in the turn the aircraft is in; the rate comes
        from the last two velocity samples (no attitude stream needed), 0 when they are too close
        together or too far apart to tell.  Asked again before a new velocity sample arrives (the
        tick and an operator's replan), it gives the same answer.  Times are the aircraft's: with a
        sped-up emulator (clock_scale X) the course changes X times faster per wall second, and a
        wall-clock rate would be X times too steep (at 2x and 5x it banked every prediction at the
        roll limit)."""
        t = time.monotonic() * self.cfg.clock_scale
        last = self._bank_sample  # (t, vn, ve, compass course [rad, clockwise], roll) or None
        if last is not None and (vn, ve) == (last[1], last[2]):
            return last[4]
        course = math.atan2(ve, vn)
        speed = math.hypot(vn, ve)
        roll = 0.0
        if last is not None and speed >= 5.0 and 0.05 <= t - last[0] <= 1.0:
            rate = (course - last[3] + math.pi) % (2.0 * math.pi) - math.pi
            limit = math.radians(self.scenario.uav.max_roll_deg)
            roll = max(-limit, min(limit, math.atan(speed * (rate / (t - last[0])) / 9.80665)))
        self._bank_sample = (t, vn, ve, course, roll)
        return roll

    async def _autonomy_loop(self) -> None:
        """``tick`` at ``loop_hz``, and at once when the feed confirms a new track or first sees a
        building (answered ahead of its confirmation): an obstacle the autonomy has not seen yet
        should not wait up to a period for its step (the detection -> changed mission latency).
        Such an extra step does not move the schedule."""
        period = 1.0 / self.cfg.loop_hz
        next_t = time.monotonic() + period
        loop = asyncio.get_running_loop()
        while True:
            delay = next_t - time.monotonic()
            if delay > 0.0 and not self._poked:
                # One future woken by the timer or by _poke_autonomy (no task per tick, as wait_for made).
                self._wake = wake = loop.create_future()
                timer = loop.call_later(delay, _wake_up, wake)
                try:
                    await wake
                finally:
                    timer.cancel()
                    self._wake = None
            self._poked = False
            if time.monotonic() >= next_t:
                next_t += period  # the scheduled tick (an early one on a new track leaves it in place)
            if time.monotonic() - next_t > 5 * period:
                next_t = time.monotonic() + period  # fell behind (a long upload): do not burst
            self._last_tick_mono = time.monotonic()
            self.loop_ticks += 1
            try:
                await self.tick()
                self._tick_errors_in_row = 0
            except Exception as e:  # noqa: BLE001 - a defect in a step must not end the daemon
                await self._tick_failed(e)

    async def _tick_failed(self, e: Exception) -> None:
        """A tick raised (a defect, in the autonomy or here): the loop goes on, the aircraft keeps
        its last good mission; the first failure of a run is an error event with the traceback in
        the log, and TICK_FAILURES_FAILSAFE in a row -- the daemon can no longer protect the
        aircraft -- apply the daemon_loss failsafe as a stopping daemon would."""
        self.tick_errors += 1
        self._tick_errors_in_row += 1
        n = self._tick_errors_in_row
        if n == 1:
            log.error("autonomy tick failed", exc_info=e)
            self.event("error", f"autonomy step failed ({type(e).__name__}: {e}); the aircraft keeps its last "
                       "good mission")
        if n < TICK_FAILURES_FAILSAFE:
            return
        fs = self.cfg.failsafe.daemon_loss
        snap = self.vehicle.snapshot if self.vehicle else None
        applicable = fs != "continue" and snap is not None and snap.flying and self.state in ("flying", "complete")
        if n > TICK_FAILURES_FAILSAFE:
            # Applied, or told that it could not be: with both safe modes refused it is asked
            # again every MODE_RETRY_S while the steps go on failing (it was tried once, and
            # the aircraft flew on unprotected however long the defect lasted), told once.
            if not (applicable and self._tick_failsafe_refused and time.monotonic() >= self._tick_failsafe_next_mono):
                return
        elif not applicable:
            self.event("error", f"autonomy step failed {n} times in a row: the aircraft flies its last good "
                       f"mission unprotected (failsafe daemon_loss = {fs})")
            return
        mode = await self._failsafe_mode(fs, f"autonomy step failed {n} times in a row",
                                         tell_failure=n == TICK_FAILURES_FAILSAFE)
        self._tick_failsafe_refused = mode is None
        self._tick_failsafe_next_mono = time.monotonic() + MODE_RETRY_S
        if mode is not None:  # (a fallback to the other mode is told by _failsafe_mode)
            self.set_state("paused" if mode == MODE_LOITER else "returning",
                           f"autonomy step failed {n} times in a row: failsafe {fs} ({MODE_NAMES[mode]})")

    async def _failsafe_mode(self, fs: str, why: str, timeout_s: float | None = None,
                             tell_failure: bool = True) -> int | None:
        """The failsafe ``fs`` ("loiter" or "return") applied: its mode (LOITER / RTL), or the other
        safe one if the autopilot refuses it (ArduPlane refuses RTL without a home, a mode denied
        by a parameter or a failsafe of its own: a refused RTL must not leave the aircraft in AUTO
        with nobody protecting its mission when LOITER would hold it).  Returns the mode now
        flown (MODE_LOITER / MODE_RTL), or None if both were refused or failed: the aircraft stays
        in the mode it flies, which is said in an error event.  Every step is an event."""
        v = self.vehicle
        first = MODE_LOITER if fs == "loiter" else MODE_RTL
        other = MODE_RTL if first == MODE_LOITER else MODE_LOITER
        errors = []
        for mode in (first, other):
            try:
                call = v.set_mode(mode)
                await (wait_for(call, timeout_s) if timeout_s is not None else call)
            except (VehicleError, asyncio.TimeoutError) as e:
                errors.append(f"{MODE_NAMES[mode]}: {str(e) or 'no answer in time'}")
                if not isinstance(e, CommandDenied):
                    break  # no answer (the link): a second mode change would only hold the caller
                continue
            if mode == first:
                self.event("warning", f"{why}: failsafe {fs} ({MODE_NAMES[mode]})")
            else:
                self.event("error", f"{why}: failsafe {fs} refused ({errors[0]}): {MODE_NAMES[mode]} instead")
            return mode
        snap = v.snapshot
        if not tell_failure:
            log.warning("%s: failsafe %s failed again: %s", why, fs, "; ".join(errors))
            return None
        self.event("error", f"{why}: failsafe {fs} failed ({'; '.join(errors)}): the aircraft stays in {snap.mode}"
                   + (", flying its last good mission unprotected" if snap.custom_mode == MODE_AUTO else ""))
        return None

    def _poke_autonomy(self) -> None:
        """Step at once (event loop thread): the feed confirmed a new track or first saw a building."""
        self._poked = True
        if self._wake is not None:
            _wake_up(self._wake)

    async def tick(self) -> None:
        """One autonomy step (public for tests and benchmarks)."""
        a = self.autonomy
        v = self.vehicle
        if a is None or v is None:
            return
        if not v.connected:
            if self.state in ("flying", "paused", "returning", "complete"):
                self._prev_state = self.state
                self.set_state("link_lost", "no autopilot heartbeat")
            return
        if self.state == "link_lost":
            self.set_state(getattr(self, "_prev_state", "flying"), "autopilot link back")
        if self._disarmed_in_flight(v.snapshot):
            return
        if v.mission_suspect and v.mission_changing:
            return  # a change (an operator replan) is being written: step once it is verified or undone
        if self._mission_unverified(v.mission_suspect):
            # A change cut off half-way (ArduPilot writes items as they come): the autonomy would
            # step on the mission it believes flies; the link restores that mission first.
            return
        if self._mission_replaced(v):
            await self._watch_foreign_flight()
            return
        self._follow_mode(v.snapshot)
        self._check_wind()
        now = self.now_s()
        vs = self.vehicle_state(now)
        if vs is None:
            return
        self._judge_entry(vs.mission_seq)
        # Progress first: the last milestone passed since the previous step counts before the
        # completion check (the autopilot may already be in RTL, where no step runs).
        self._own_seq = vs.mission_seq  # the item of this daemon's mission being flown (see _mission_replaced)
        async with self._autonomy_lock:
            seen = a.observe(now, vs)  # bookkeeping only (tens of us): on the loop, no thread hop
        for d in seen.decisions:
            self.event("decision", f"{d.action}: {d.reason}", action=d.action, reason=d.reason, t_s=d.t_s)
        if self.state in ("flying", "returning") and a.all_done and vs.mission_seq > a.last_waypoint_seq:
            self.set_state("complete", "every milestone visited or unsafe; the aircraft circles its hold in AUTO"
                           if a.hold_seq is not None else "every milestone visited or unsafe; the autopilot returns home")
            self.save_progress(force=True)
        # Complete, the aircraft circles the hold in AUTO: the same step keeps protecting it.
        holding = self.state == "complete" and v.snapshot.custom_mode == MODE_AUTO and a.hold_seq is not None
        if self.state != "flying" and not holding:
            return
        if v.snapshot.custom_mode == MODE_RTL:
            self.set_state("returning", "the autopilot is in RTL")
            return
        async with self._autonomy_lock:
            try:
                # Every live track: the step acts on confirmed ones and answers a building about
                # to be confirmed ahead (Autonomy._speculate).
                res = await self._worker.submit(a.step, now, vs, self.tracker.tracks())
            except WorkerBusy as e:
                log.warning("autonomy step skipped: %s", e)
                return
        for d in res.decisions:
            self._last_decision = {"action": d.action, "reason": d.reason, "stamp": time.time()}
            self.event(decision_event_kind(d), f"{d.action}: {d.reason}", action=d.action,
                       reason=d.reason, t_s=d.t_s, replan_kind=d.kind, situation=d.detail.get("situation"))
            self._status_dirty.set()
        for cmd in res.commands:
            await self.apply(cmd)
        self.save_progress()

    def _disarmed_in_flight(self, snap) -> bool:
        """Whether the vehicle, armed when last seen, is disarmed now while the daemon believes it
        in the air (flying, paused, returning, complete): the autopilot rebooted (ArduPlane comes
        back disarmed, in INITIALISING then MANUAL, its mission as it stored it or none) or the
        flight ended.  Then nothing the autonomy would command applies -- it would step on a
        flight that is over and refuse ``start`` for ever ("state is flying") -- so the daemon
        says so in an error event and goes back to ``ready``: no step, no command; ``start``
        checks the take-off and reads the vehicle's mission back (uploading the last good one
        again if it was lost or differs) before it arms.  Edges only: the arming seen at the
        start's heartbeat, up to a heartbeat after the state became flying, counts from then."""
        armed, was = snap.armed, self._seen_armed
        self._seen_armed = armed
        if armed or not was or self.state not in ("flying", "paused", "returning", "complete"):
            return False
        alt = f", {snap.rel_alt_m:.0f} m above home" if math.isfinite(snap.rel_alt_m) else ""
        self.event("error", f"the vehicle disarmed in flight (mode {snap.mode}{alt}): the autopilot rebooted or the "
                   "flight ended; the autonomy stands by, and start checks the vehicle's mission before it flies again")
        self._failsafe_paused = False
        self._replaced, self._replaced_reports = None, set()  # start flies this daemon's mission again
        self.set_state("ready", "the vehicle is disarmed")
        self.save_progress(force=True)
        return True

    def _follow_mode(self, snap) -> None:
        """The autopilot's mode is the truth, whoever changed it (the pilot's switch, another
        ground station, an autopilot failsafe): a change away from AUTO while flying stands the
        autonomy by (state paused: no mission or speed command while someone else flies the
        aircraft), a change to AUTO while paused or returning means the mission flies and is
        protected again, RTL means returning.  Edges only: the daemon's own mode commands set
        the state first, and the heartbeat reporting them (up to 1 s later) changes nothing."""
        mode, seen = snap.custom_mode, self._seen_mode
        self._seen_mode = mode
        if mode is None or mode == seen or seen is None or not snap.flying:
            return
        name = snap.mode
        if mode == MODE_AUTO and self.state in ("paused", "returning") and self._replaced is not None:
            return  # AUTO flies someone else's mission: still standing by (resume / replan takes over)
        if mode == MODE_AUTO and self.state in ("paused", "returning"):
            self._failsafe_paused = False
            self.set_state("flying", "the autopilot is in AUTO again: the autonomy protects the mission")
        elif mode == MODE_RTL and self.state in ("flying", "paused"):
            self.set_state("returning", "the autopilot is in RTL")
        elif mode not in (MODE_AUTO, MODE_RTL) and self.state == "flying":
            self.set_state("paused", f"the autopilot was switched to {name}: the autonomy stands by "
                           "(no mission or speed command) until AUTO or the resume command")

    def _mission_replaced(self, v) -> bool:
        """Whether the vehicle's mission is someone else's now (another ground station uploaded
        one in flight): its item count, as the autopilot reports it in MISSION_CURRENT, differs
        from the mission this daemon last verified, in two reports sent after that verification
        (one could be a report in flight from before it; after the first no step is taken until
        the next report tells).  Then the autonomy stands by (state
        paused, no step: its progress is counted on its own mission's items, which no longer
        fly) until ``resume`` or ``replan`` plans the rest of the survey from where the aircraft
        is.  A change with the same item count is not seen this way."""
        if self._replaced is not None:
            return True
        snap = v.snapshot
        n, at = snap.mission_count_reported, snap.mission_count_mono_s
        if (n is None or at is None or v.last_good is None or v.mission_changing or v.mission_suspect
                or at <= v.last_good_mono_s or n == len(v.last_good) or not snap.flying):
            if self._replaced_reports:
                log.info("one mission count report disagreed with the verified mission, the next agrees: stepping again")
            self._replaced_reports = set()
            return False
        self._replaced_reports.add(at)
        if len(self._replaced_reports) < 2:
            return True  # no step (no progress counted on items that may be someone else's) until the next report
        self._stand_by_for_foreign_mission(n, f"{n} items, not the {len(v.last_good)} this daemon verified")
        return True

    async def _watch_foreign_flight(self) -> None:
        """While someone else's mission flies, what the camera sees still counts: the coverage
        raster is swept (:meth:`_coverage_loop`), and the milestones flown over are visited
        (:meth:`Autonomy.overflown`), so that resume does not send the aircraft back to them."""
        a, vs = self.autonomy, self.vehicle_state(self.now_s())
        if a is None or vs is None or self._replaced is None:
            return
        async with self._autonomy_lock:  # an operator's replan may be reading the progress on the worker
            over = a.overflown(vs.pos_enu_m)
        if over:
            self.event("info", f"milestones {list(over)} flown over on someone else's mission: counted visited",
                       milestones=list(over))
        self.save_progress()  # (a restart while standing by keeps them, and the coverage)

    def _stand_by_for_foreign_mission(self, n_items: int, how: str) -> None:
        """Someone else's mission of ``n_items`` flies (``how``: what showed it): the autonomy stands by (state
        paused, no step) until ``resume`` or ``replan`` plans the rest of the survey from where the
        aircraft is (:meth:`_replan`, which plans on from the item of its own mission it flew)."""
        self._replaced = (n_items, self._own_seq)
        self.event("warning", f"the vehicle's mission was changed by someone else ({how}): the autonomy stands "
                   "by; resume or replan plans the rest of the survey from where the aircraft is")
        self.set_state("paused", "the vehicle's mission was changed by someone else")

    async def _mission_audit_loop(self) -> None:
        """Every ``autopilot.mission_audit_s`` in flight, the vehicle's mission read back and compared
        with the one last verified (:meth:`VehicleLink.audit_mission`): an upload by another ground
        station with the same item count changes nothing that MISSION_CURRENT reports, so
        :meth:`_mission_replaced` cannot see it; flying it the autonomy would count progress on
        items that are not its own.  A failed download is retried at the next period."""
        period = self.cfg.autopilot.mission_audit_s
        if period <= 0:
            return  # off
        while True:
            await asyncio.sleep(period)
            v = self.vehicle
            if (v is None or not v.connected or self._replaced is not None or not v.snapshot.flying
                    or self.state not in ("flying", "paused", "complete")):
                continue
            try:
                got = await v.audit_mission()
            except VehicleError as e:
                log.info("mission audit: %s; asking again in %g s", e, period)
                continue
            self.mission_audits += 1
            # (judged again: the read-back takes a while, and a vehicle that rebooted meanwhile has
            # lost or kept its mission for reasons of its own: start checks it before flying again)
            if got is not None and self._replaced is None and v.snapshot.flying \
                    and self.state in ("flying", "paused", "complete"):
                self._stand_by_for_foreign_mission(len(got), f"read back, its {len(got)} items differ from the "
                                                   f"{len(v.last_good)} this daemon verified")

    def _mission_unverified(self, suspect: bool) -> bool:
        """``suspect`` (VehicleLink.mission_suspect, which the link restores by itself), told on
        each change: an error event when the vehicle's mission becomes unverified, a warning
        when the last good one is back."""
        if suspect != self._told_unverified:
            self._told_unverified = suspect
            if suspect:
                self.event("error", "the vehicle's mission is unverified after an interrupted change: no autonomy "
                           "step until the last good mission is restored")
            else:
                self.event("warning", "an interrupted mission change was undone: the last good mission is on the "
                           "vehicle again")
        return suspect

    async def apply(self, cmd) -> bool:
        v, a = self.vehicle, self.autonomy
        if isinstance(cmd, SetMission):
            items = self._items(cmd.waypoints)
            t0, failed0 = time.monotonic(), v.upload_failures
            try:
                await v.set_mission(items, cmd.current_seq)
                self.mission_changes += 1
                self._timed_change(time.monotonic() - t0, v.upload_failures - failed0)
                self.event("info", f"mission changed: {len(cmd.waypoints)} waypoints, current {cmd.current_seq} "
                           f"({cmd.reason})", current_seq=cmd.current_seq)
                self.save_progress(force=True)
                return True
            except (MissionUploadError, VehicleError) as e:
                if v.last_good is not None and same_mission(v.last_good, items):
                    # Uploaded and verified, only setting the current item failed: the new mission
                    # is the one on the vehicle (the autonomy keeps it; its next step sees the flight).
                    self.mission_changes += 1
                    self.mission_failures += 1
                    self.event("error", f"mission changed but its current item {cmd.current_seq} was not set: "
                               f"the autopilot flies its old target first: {e}", current_seq=cmd.current_seq)
                    self.save_progress(force=True)
                    return False
                a.mission_rejected()
                self.mission_failures += 1
                self.event("error", f"mission change refused, the previous mission keeps flying: {e}")
                return False
        if isinstance(cmd, SetSpeed):
            try:
                await v.set_speed(cmd.airspeed_mps)
                return True
            except VehicleError as e:
                a.speed_rejected()
                self.event("warning", f"speed change to {cmd.airspeed_mps:.1f} m/s failed, the autonomy predicts "
                           f"the flight at {a.speed_target_mps:.1f} m/s: {e}")
        return False

    def _timed_change(self, took_s: float, failed_attempts: int) -> None:
        self.last_change_s = took_s
        if took_s > SLOW_CHANGE_S:
            self.event("warning", f"the mission change took {took_s:.1f} s ({failed_attempts} failed attempts): the "
                       "link to the autopilot loses messages, and every reaction lands that much later",
                       took_s=round(took_s, 3), failed_attempts=failed_attempts)

    async def _coverage_loop(self) -> None:
        """The camera's coverage swept from telemetry at the loop's rate, in a task of its own: what
        the camera sees does not wait for the tick, which awaits its step, a mission change
        (seconds through a link that loses messages: 3% loss, 2.8 s p50) or the restore of an
        interrupted one; swept only after such a wait, its seconds of flight counted as one
        straight chord, not the arc a turn flies.  From the survey entry on, which the tick judges
        (:meth:`_judge_entry`)."""
        period = 1.0 / min(self.cfg.loop_hz, COVERAGE_HZ * self.cfg.clock_scale)
        failures = 0
        while True:
            await asyncio.sleep(period)
            v = self.vehicle
            if v is None or self.autonomy is None:
                continue
            s = v.snapshot
            if not (s.connected and s.position_valid):
                # No telemetry: what the camera saw meanwhile is not known.  The sweep starts
                # again where the aircraft is when the link is back (a chord from where it was
                # before would count a straight line of ground as seen, 1.8 km after 60 s).
                self._last_pos = None
                continue
            try:
                pos, _ = position_enu(s, self.scenario.frame, self.cfg.clock_scale)
                self._sweep(pos)
            except Exception:  # noqa: BLE001 - bookkeeping must not end the daemon: counted, told once
                failures += 1
                if failures == 1:
                    log.exception("coverage sweep failed (told once; the flight goes on)")

    def _judge_entry(self, mission_seq: int) -> None:
        """The survey entry is passed once this daemon's own verified mission flies beyond it (the
        tick asks only then: someone else's items, or a half-written mission's, say nothing of it)."""
        entry = self.autonomy.entry_seq if self.autonomy else FIRST_WAYPOINT_SEQ
        if not self._entered and mission_seq > entry:
            self._entered = True

    def _sweep(self, pos_enu_m: np.ndarray) -> None:
        """Coverage from the last position to ``pos_enu_m`` [m, ENU], once the survey entry is passed."""
        p = np.asarray(pos_enu_m, float)
        radius_m = float(self.scenario.camera.footprint_radius_m(np.array([max(0.0, p[2])]))[0])
        if self._entered and self._last_pos is not None:
            self.raster.sweep(self._last_pos, p, self._last_radius_m, radius_m)
        self._last_pos, self._last_radius_m = p, radius_m

    # -- commands -----------------------------------------------------------------------------

    async def _command(self, name: str) -> tuple[bool, str]:
        v = self.vehicle
        self.event("command", f"operator command {name}", command=name)
        try:
            if name == "start":
                if self.state != "ready":
                    return False, f"start: only when ready (state is {self.state})"
                if not self.cfg.auto_start and not self._start_evt.is_set():
                    blocked = None if v.snapshot.flying else await self._takeoff_blocked()
                    if blocked is not None:
                        return False, f"start: {blocked}"
                    self._start_evt.set()
                    for _ in range(100):
                        await asyncio.sleep(0.05)
                        if self.state == "flying":
                            return True, ""
                    return False, "start: the vehicle did not arm / switch to AUTO in time"
                return await self._start()
            if name == "pause":
                if self.state not in ("flying", "returning", "complete"):
                    return False, f"pause: nothing to pause (state is {self.state})"
                await v.set_mode(MODE_LOITER)
                resume_to = "returning" if self.state == "returning" else "flying"
                self.set_state("paused", "operator pause (LOITER)" + (" during the return" if resume_to == "returning" else ""))
                self._resume_to = resume_to
                return True, ""
            if name == "resume":
                if self.state != "paused":
                    return False, f"resume: not paused (state is {self.state})"
                if self._resume_to == "returning":
                    await v.set_mode(MODE_RTL)
                    self.set_state("returning", "operator resume: the return goes on (RTL)")
                    return True, ""
                if self._replaced is not None:
                    ok, err = await self._replan()
                    # (not ok, but no longer standing by: the new mission flies, only its current
                    # item was refused -- AUTO as for any resume)
                    if not ok and self._replaced is not None:  # e.g. no route starts where the aircraft is
                        return False, f"resume: {err} (still standing by: try again from elsewhere)"
                await v.set_mode(MODE_AUTO)
                self._failsafe_paused = False
                self.set_state("flying", "operator resume (AUTO)")
                return True, ""
            if name == "return":
                if self.state not in ("flying", "paused", "complete", "returning"):
                    return False, f"return: not flying (state is {self.state})"
                await v.set_mode(MODE_RTL)
                self.set_state("returning", "operator return (RTL)")
                return True, ""
            if name == "replan":
                return await self._replan()
        except VehicleError as e:
            return False, f"{name}: {e}"
        return False, f"unknown command {name!r}"

    async def _replan(self) -> tuple[bool, str]:

        a = self.autonomy
        if a is None or self.state not in ("flying", "paused"):
            return False, f"replan: not flying (state is {self.state})"
        vs = self.vehicle_state(self.now_s())
        if vs is None:
            return False, "replan: no vehicle position"
        if self._replaced is not None:
            # The vehicle flies someone else's mission: its item numbers mean nothing to the
            # autonomy, which plans on from the item of its own mission it was flying.
            vs = dataclasses.replace(vs, mission_seq=self._replaced[1])
        i = max(0, vs.mission_seq - FIRST_WAYPOINT_SEQ)
        if i >= len(a.mission):
            return False, "replan: the mission is already complete"
        async with self._autonomy_lock:
            try:
                res = await self._worker.submit(functools.partial(a.replan, reorder=self._replaced is not None),
                                                vs.t_s, vs, "operator replan")
            except WorkerBusy as e:
                return False, f"replan: {e}"
        for d in res.decisions:
            self._last_decision = {"action": d.action, "reason": d.reason, "stamp": time.time()}
            self.event("replan", f"{d.action}: {d.reason}", action=d.action, reason=d.reason, t_s=d.t_s,
                       replan_kind=d.kind)
        missions = [c for c in res.commands if isinstance(c, SetMission)]
        if not missions:
            # The planner's own account (which building or fence edge ruled the routes out) tells
            # the operator whether trying again from elsewhere can help.
            why = next((d.detail["amendment_failed"] for d in res.decisions if d.detail.get("amendment_failed")), "")
            return False, f"replan: no safe amendment found{f' ({why})' if why else ''}; the mission is unchanged"
        partly = ""
        for c in res.commands:
            if not await self.apply(c):
                v = self.vehicle
                if not (isinstance(c, SetMission) and v.last_good is not None
                        and same_mission(v.last_good, self._items(c.waypoints))):
                    return False, "replan: the vehicle refused the new mission; the previous one keeps flying"
                # Verified on the vehicle, only its current item refused: the new mission flies
                # (from the autopilot's old target on), and the operator must not hear otherwise.
                partly = (f"replan: the new mission is on the vehicle, but its current item {c.current_seq} was not "
                          "set: the autopilot flies its old target first")
        if self._replaced is not None:
            self._replaced = None
            self._replaced_reports = set()
            self.event("info", "the autonomy's mission is on the vehicle again: the survey goes on from here")
            if self.state == "paused":
                self.set_state("flying", "replanned over someone else's mission")
        return (False, partly) if partly else (True, "")

    # -- status, watchdog, failsafe ---------------------------------------------------------

    def status(self) -> dict:
        a = self.autonomy
        s = self.vehicle.snapshot if self.vehicle else None
        started = self.vehicle.change_started_mono if self.vehicle else None
        changing_s = None if started is None else round(time.monotonic() - started, 3)  # the change under way
        total = a.last_waypoint_seq + 2 if a else 0  # home .. RTL
        return status_message(
            vehicle_id=self.cfg.vehicle_id, state=self.state,
            lat=s.lat_deg if s else math.nan, lon=s.lon_deg if s else math.nan, alt_m=s.rel_alt_m if s else math.nan,
            current=s.mission_current if s else 0, total=total,
            milestones_done=len(a.visited | a.unsafe) if a else 0,
            milestones_total=len(a.plan.all_milestones_m) if a else 0,
            coverage_fraction=self.raster.fraction, tracks=len(self.tracker.confirmed_tracks()) if self.tracker else 0,
            last_decision=self._last_decision, autopilot=bool(s and s.connected), sensors=self.feed_alive(),
            extra={
                "mode": s.mode if s else "UNKNOWN", "armed": bool(s and s.armed),
                "milestones_visited": len(a.visited) if a else 0, "milestones_unsafe": len(a.unsafe) if a else 0,
                "replans": dict(a.replans) if a else {"speed": 0, "local": 0, "global": 0},
                "plan_time_s": self.plan_time_s, "mission_changes": self.mission_changes,
                "mission_failures": self.mission_failures, "tick_errors": self.tick_errors,
                "events_dropped": self.bus.dropped["events"] if self.bus is not None else 0,  # a stalled ground link
                "feed": self.feed.stats() if self.feed else {},
                "mission_time_s": self.now_s(),
                "entry_seq": a.entry_seq if a else FIRST_WAYPOINT_SEQ,  # the survey starts past this item
                "wind": wind_status(s),
                # False while an interrupted change may have left the vehicle a half-written mission.
                "mission_verified": not (self.vehicle is not None and self.vehicle.mission_suspect),
                # How the mission protocol fares on the autopilot link (a lossy one slows every change).
                "mission_link": {
                    "last_change_s": None if self.last_change_s is None else round(self.last_change_s, 3),
                    "changing_s": changing_s,
                    "attempts_failed": self.vehicle.upload_failures if self.vehicle else 0,
                    "final_acks_lost": self.vehicle.upload_acks_lost if self.vehicle else 0,
                    "restores": self.vehicle.mission_restores if self.vehicle else 0,
                },
            })

    async def _status_loop(self) -> None:
        period = 1.0 / self.cfg.status_hz
        while True:
            try:
                await wait_for(self._status_dirty.wait(), period)
            except asyncio.TimeoutError:
                pass
            self._status_dirty.clear()
            self.bus.publish_status(self.status())
            await asyncio.sleep(0.05)  # at most 20 Hz on a burst of changes

    def _loop_healthy(self, now_mono: float) -> bool:
        """The autonomy loop ticks, or its tick awaits a mission change still within the change's
        own bound (through a link that loses messages a change takes seconds, 10 s at 10% loss:
        systemd's watchdog must not kill the daemon in the middle of it, whose restart would write
        the mission again through the same link)."""
        if now_mono - self._last_tick_mono < max(2.0, 5.0 / self.cfg.loop_hz):
            return True
        v = self.vehicle
        started = v.change_started_mono if v is not None else None
        return started is not None and now_mono - started < v.change_budget_s

    async def _watchdog(self) -> None:
        interval = self.notify.watchdog_interval_s() or 2.0
        while True:
            await asyncio.sleep(min(1.0, interval / 3))
            if self._loop_healthy(time.monotonic()):
                self.notify.notify("WATCHDOG=1")
            await self._feed_failsafe()

    async def _feed_failsafe(self) -> None:
        fs = self.cfg.failsafe.feed_loss
        if self.state not in ("flying", "paused"):
            return
        if not self._feed_seen and time.monotonic() - self._t0_mono < self.cfg.failsafe.feed_timeout_s:
            # A feed never heard gets its timeout from the daemon's start, as a lost one from its
            # last message (it was exempt for good: a daemon re-attached to a flying aircraft
            # without a feed flew it blind, and no failsafe came).
            return
        alive = self.feed_alive()
        if not alive and self.state == "flying":
            # Both safe modes refused: asked again every MODE_RETRY_S, told once per outage
            # (this runs at the watchdog's rate, 0.67 s).
            now = time.monotonic()
            retry = self._feed_failsafe_next_mono
            if retry is not None and now < retry:
                return
            if fs == "continue":
                if not self._feed_outage_told:  # warn once per outage
                    self._feed_outage_told = True
                    self.event("warning", f"sensor feed silent for {self.cfg.failsafe.feed_timeout_s:g} s: "
                               "failsafe continue")
                return
            if retry is None:
                self.event("warning", f"sensor feed silent for {self.cfg.failsafe.feed_timeout_s:g} s: failsafe {fs}")
            mode = await self._failsafe_mode(fs, "sensor feed lost", tell_failure=retry is None)
            self._feed_failsafe_next_mono = None if mode is not None else now + MODE_RETRY_S
            if mode == MODE_LOITER:
                self._failsafe_paused = True
                self.set_state("paused", "sensor feed lost (LOITER)")
            elif mode == MODE_RTL:
                self.set_state("returning", "sensor feed lost (RTL)")
        elif alive and self._feed_failsafe_next_mono is not None:
            self._feed_failsafe_next_mono = None  # the feed is back before the failsafe held: the outage is over
        if alive:
            self._feed_outage_told = False
        if alive and self.state == "paused" and self._failsafe_paused:
            snap = self.vehicle.snapshot
            if snap.custom_mode != MODE_LOITER:
                self._failsafe_paused = False  # someone else changed the mode meanwhile: theirs stands
                self.event("warning", f"the sensor feed is back, but the autopilot was switched to {snap.mode} "
                           "during the feed-loss LOITER: it stays there")
                return
            # AUTO refused: tried again every MODE_RETRY_S, told once (this runs at the
            # watchdog's rate: a refusal was a command and an error event every 0.67 s).
            now = time.monotonic()
            if now < self._feed_resume_next_mono:
                return
            try:
                await self.vehicle.set_mode(MODE_AUTO)
                self._failsafe_paused = False
                self._feed_resume_next_mono, told = 0.0, self._feed_resume_told
                self._feed_resume_told = None
                self.set_state("flying", "sensor feed back" + (" (AUTO accepted after a refusal)" if told else ""))
            except VehicleError as e:
                self._feed_resume_next_mono = now + MODE_RETRY_S
                if str(e) != self._feed_resume_told:
                    self._feed_resume_told = str(e)
                    self.event("error", f"resuming after the feed came back failed: {e}; the aircraft stays in "
                               f"LOITER, AUTO asked again every {MODE_RETRY_S:g} s")

    # -- persistence -----------------------------------------------------------------------

    def save_progress(self, force: bool = False) -> None:
        a = self.autonomy
        if a is None:
            return
        key = (len(a.visited), len(a.unsafe), id(a.mission), self._entered, int(time.monotonic() / 5.0))
        if not force and key == self._last_saved:
            return
        self._last_saved = key
        data = {
            "saved_unix": time.time(),
            "visited": sorted(int(m) for m in a.visited), "unsafe": sorted(int(m) for m in a.unsafe),
            "replans": dict(a.replans), "entered": self._entered,
            # The item of this daemon's mission being flown: a restart that finds someone else's
            # mission on the vehicle plans on from here when the operator resumes (see _reattach).
            "own_seq": int(self._own_seq),
            "mission": [[*map(float, w.pos_enu_m), w.role, None if w.milestone is None else int(w.milestone)]
                        for w in a.mission],
            "coverage_fraction": self.raster.fraction,
        }
        try:
            self._write_state(PROGRESS_FILE, data)
            ctmp = self.state_dir / "coverage.tmp.npy"
            np.save(ctmp, self.raster.seen)
            os.replace(ctmp, self.state_dir / COVERAGE_FILE)
        except OSError as e:
            log.warning("cannot save progress in %s: %s", self.state_dir, e)

    def _load_progress(self) -> dict | None:
        try:
            d = self._read_state(PROGRESS_FILE)
            if d is None or _progress_ok(d):
                return d
        except (OSError, ValueError):
            pass
        log.warning("ignoring %s: not a progress record of this daemon", self.state_dir / PROGRESS_FILE)
        return None

    def _clear_progress(self) -> None:
        for f in (PROGRESS_FILE, COVERAGE_FILE, MISSION_FILE):
            try:
                (self.state_dir / f).unlink()
            except OSError:
                pass


def _progress_ok(d) -> bool:
    """Whether a parsed progress file has the fields and types :meth:`Daemon.save_progress` writes
    (a damaged one would otherwise fail the re-attach, and the restarted daemon with it, every time)."""
    def ints(v):
        return isinstance(v, list) and all(isinstance(x, int) for x in v)

    def waypoint(w):
        return (isinstance(w, list) and len(w) == 5 and all(isinstance(x, (int, float)) for x in w[:3])
                and isinstance(w[3], str) and (w[4] is None or isinstance(w[4], int)))

    return (isinstance(d, dict) and ints(d.get("visited", [])) and ints(d.get("unsafe", []))
            and isinstance(d.get("replans", {}), dict) and all(isinstance(n, int) for n in d.get("replans", {}).values())
            and isinstance(d.get("mission", []), list) and all(waypoint(w) for w in d.get("mission", []))
            and isinstance(d.get("own_seq", 0), int) and not isinstance(d.get("own_seq", 0), bool))


async def run_until_signalled(config: DaemonConfig, scenario=None) -> int:
    """The daemon until SIGTERM / SIGINT (what `uav-survey run` calls).

    The stop is bounded twice: every await of the clean stop has its own timeout, and the
    signal also arms a deadline of :data:`STOP_BUDGET_S` outside Python (faulthandler's
    watchdog thread, which needs neither the event loop nor the GIL): a stop that still hangs
    -- a task that does not end on cancellation, a native call that never returns, the
    executor's threads that ``asyncio.run`` joins at its end -- dumps every thread's stack to
    stderr (the journal) and exits with status 1.  The caller ends the deadline once
    ``asyncio.run`` has returned (:func:`end_stop_deadline`).  SIGUSR1 dumps the stacks of a
    running daemon without stopping it."""
    import signal

    stop = asyncio.Event()
    loop = asyncio.get_running_loop()

    def on_signal(name: str) -> None:
        if not stop.is_set():
            log.info("%s: stopping (a stop that hangs ends the process in %.1f s, with a stack dump)",
                     name, STOP_BUDGET_S)
            faulthandler.dump_traceback_later(STOP_BUDGET_S, exit=True)
            # The thread dump shows an idle event loop when the stop hangs on an await that never
            # ends: name those awaits too, while the loop still runs, just before the deadline.
            loop.call_later(STOP_BUDGET_S - 0.5, _log_pending_tasks)
        stop.set()

    for sig in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(sig, on_signal, sig.name)
    if hasattr(signal, "SIGUSR1"):
        faulthandler.register(signal.SIGUSR1, all_threads=True)
    return await Daemon(config, scenario).run(stop)


def _log_pending_tasks() -> None:
    """Every asyncio task still pending, with where it awaits (a stop that has not ended)."""
    import io

    out = io.StringIO()
    for t in asyncio.all_tasks():
        out.write(f"task {t.get_name()}:\n")
        t.print_stack(limit=8, file=out)
    log.error("the stop has not ended; pending tasks:\n%s", out.getvalue())


def end_stop_deadline() -> None:
    """The clean stop is over (``asyncio.run`` returned): no forced exit any more."""
    faulthandler.cancel_dump_traceback_later()
