"""The simulated obstacle sensor: vehicle pose over MAVLink -> truth -> detections over Zenoh.

Works against the project's emulator and against real ArduPilot SITL: both
send ``GLOBAL_POSITION_INT`` (position, altitude above home, NED velocity,
``time_boot_ms``) and ``HEARTBEAT`` (armed flag).  The feed also asks for
``GLOBAL_POSITION_INT`` at the sensor rate (``MAV_CMD_SET_MESSAGE_INTERVAL``)
when it first hears an autopilot, for links whose stream rates are off.

Pieces:

* :class:`MavlinkPoseReader` -- a thread running pymavlink's blocking reads
  (``udpin:127.0.0.1:14551``, ``tcp:127.0.0.1:5762``, ...); it keeps only
  the latest pose, reopens the link after an error, and pymavlink's tcp
  ``autoreconnect`` handles a vehicle that restarts.
* :class:`MissionClock` -- mission time for :class:`sitl.truth.TruthWorld`
  (``appears_at_s``, ``start_s`` and encounter ``at_s`` are relative to it),
  measured on the **vehicle's** clock (``time_boot_ms``), so an emulator run
  with ``--speedup`` keeps obstacle timing in simulated time.  ``time_base``:

  - ``"start"`` (default): t = 0 at the first pose the feed receives;
  - ``"armed"``: t = 0 when the vehicle first reports armed (t stays 0 before);
  - ``"boot"``: t = the vehicle's time since boot.

  A vehicle reboot (``time_boot_ms`` going backwards) does not move mission
  time backwards: it continues from where it was.
* :func:`run_sensor_feed` -- the real-time loop at ``[sensor] rate_hz`` (wall
  clock): sense the world now around the latest pose carried forward to now,
  publish on ``uav/<id>/detections`` with the wall-clock unix stamp, and
  optionally write the world it realised (:class:`TruthLog`: the mission
  clock's anchor and the encounter spawns) for the runner that judges the
  flight.  When MAVLink falls silent for
  ``silence_s`` the feed stops publishing (stale poses would place obstacles
  wrongly relative to a moving aircraft) and logs once; it logs again when
  the link comes back.

Altitude is ``relative_alt`` (above the autopilot's home); the scenario's
frame is centred on the scenario's home, so start the vehicle there (poses
more than ``MAX_HOME_DISTANCE_M`` away are ignored, with one warning).
Poses with lat = lon = 0 are "no position yet" (ArduPilot before its EKF
has a fix) and ignored.
"""

from __future__ import annotations

import asyncio
import json
import logging
import math
import threading
import time
from dataclasses import dataclass, field

import numpy as np

from autonomy.scenario import Scenario
from sensors.feed import ZenohPublisher, detections_key
from sensors.aio import wait_for
from sensors.messages import encode_detections
from sensors.zenoh_config import ZenohSettings

from .truth import TruthWorld

log = logging.getLogger(__name__)

TIME_BASES = ("start", "armed", "boot")
MAV_MODE_FLAG_SAFETY_ARMED = 128
MAV_TYPE_GCS = 6
MAV_TYPE_ONBOARD_CONTROLLER = 18
MAV_AUTOPILOT_INVALID = 8
MAV_CMD_SET_MESSAGE_INTERVAL = 511
MSG_ID_GLOBAL_POSITION_INT = 33
# A pose farther than this from the scenario's home means the vehicle was not started there.
MAX_HOME_DISTANCE_M = 100_000.0


@dataclass(frozen=True)
class Pose:
    """One vehicle pose: ENU position [m] / velocity [m/s] in the scenario frame.

    ``t_boot_s`` is the vehicle's time since boot [s]; ``rx_mono_s`` the
    monotonic time [s] it arrived here; ``armed`` the last HEARTBEAT's flag
    (None before any heartbeat).
    """

    t_boot_s: float
    rx_mono_s: float
    pos_enu_m: np.ndarray
    vel_enu_mps: np.ndarray
    armed: bool | None


def pose_from_global_position_int(msg, frame, rx_mono_s: float, armed: bool | None) -> Pose:
    """A pymavlink GLOBAL_POSITION_INT -> :class:`Pose` (relative_alt is metres above home)."""
    e, n, u = frame.to_enu(msg.lat * 1e-7, msg.lon * 1e-7, msg.relative_alt * 1e-3)
    vel = np.array([msg.vy * 0.01, msg.vx * 0.01, -msg.vz * 0.01])  # NED cm/s -> ENU m/s
    return Pose(msg.time_boot_ms * 1e-3, rx_mono_s, np.array([float(e), float(n), float(u)]), vel, armed)


class MissionClock:
    """Mission time [s] from vehicle poses (see the module docstring for ``time_base``).

    Monotonic non-decreasing whatever the vehicle's clock does.
    """

    def __init__(self, time_base: str = "start"):
        if time_base not in TIME_BASES:
            raise ValueError(f"time base must be one of {', '.join(TIME_BASES)}, got {time_base!r}")
        self.time_base = time_base
        self._offset_s = 0.0  # added to t_boot to keep vehicle time continuous across reboots
        self._last_boot_s: float | None = None
        self._anchor_s: float | None = 0.0 if time_base == "boot" else None
        self._t_s = 0.0

    def update(self, pose: Pose) -> float:
        boot = float(pose.t_boot_s)
        if self._last_boot_s is not None and boot < self._last_boot_s - 0.5:
            self._offset_s += self._last_boot_s - boot  # reboot: continue from where we were
        self._last_boot_s = boot
        vehicle_s = boot + self._offset_s
        if self._anchor_s is None:
            if self.time_base == "start" or (self.time_base == "armed" and pose.armed):
                self._anchor_s = vehicle_s
            else:
                return self._t_s
        self._t_s = max(self._t_s, vehicle_s - self._anchor_s)
        return self._t_s

    @property
    def t_s(self) -> float:
        return self._t_s

    @property
    def started(self) -> bool:
        return self._anchor_s is not None

    @property
    def anchor_vehicle_s(self) -> float | None:
        """The vehicle's time [s since boot, continued across reboots] of mission time 0, once started."""
        return self._anchor_s


class MavlinkPoseReader:
    """Latest vehicle pose from a pymavlink URL, read on a daemon thread."""

    def __init__(self, url: str, frame, *, request_rate_hz: float = 10.0, reopen_s: float = 1.0, source_system: int = 250):
        self.url = url
        self.frame = frame
        self.request_rate_hz = request_rate_hz
        self.reopen_s = reopen_s
        self.source_system = source_system
        self._lock = threading.Lock()
        self._pose: Pose | None = None
        self._armed: bool | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.poses = 0
        self.no_fix = 0
        self._far_logged = False
        self.reopens = 0
        self.errors = 0

    def start(self) -> "MavlinkPoseReader":
        self._thread = threading.Thread(target=self._run, name=f"mavlink-pose {self.url}", daemon=True)
        self._thread.start()
        return self

    def stop(self, timeout_s: float = 3.0) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout_s)

    def latest(self) -> Pose | None:
        with self._lock:
            return self._pose

    # -- thread --------------------------------------------------------------
    def _open(self):
        from pymavlink import mavutil

        kw = {"autoreconnect": True} if self.url.startswith("tcp:") else {}
        return mavutil.mavlink_connection(self.url, source_system=self.source_system, source_component=191, **kw)

    def _run(self) -> None:
        failing = False
        while not self._stop.is_set():
            conn = None
            try:
                conn = self._open()
                if failing:
                    log.info("MAVLink %s open again", self.url)
                failing = False
                self._read(conn)
            except Exception as e:  # noqa: BLE001 - foreign I/O errors: log once per outage, reopen
                self.errors += 1
                if not failing:
                    log.warning("MAVLink %s: %s; reopening every %.1f s", self.url, e, self.reopen_s)
                failing = True
            finally:
                if conn is not None:
                    try:
                        conn.close()
                    except Exception:  # noqa: BLE001
                        pass
            if not self._stop.is_set():
                self.reopens += 1
                self._stop.wait(self.reopen_s)

    def _read(self, conn) -> None:
        requested: set[int] = set()
        last_hb = 0.0
        while not self._stop.is_set():
            now = time.monotonic()
            if now - last_hb >= 1.0 and _can_send(conn):
                last_hb = now
                conn.mav.heartbeat_send(MAV_TYPE_ONBOARD_CONTROLLER, MAV_AUTOPILOT_INVALID, 0, 0, 0)
            msg = conn.recv_match(type=["GLOBAL_POSITION_INT", "HEARTBEAT"], blocking=True, timeout=0.2)
            if msg is None:
                continue
            kind = msg.get_type()
            if kind == "HEARTBEAT":
                if msg.type == MAV_TYPE_GCS or msg.autopilot == MAV_AUTOPILOT_INVALID:
                    continue  # another GCS or companion, not the autopilot
                with self._lock:
                    self._armed = bool(msg.base_mode & MAV_MODE_FLAG_SAFETY_ARMED)
                sysid = msg.get_srcSystem()
                if sysid not in requested:
                    requested.add(sysid)
                    self._request_position(conn, sysid, msg.get_srcComponent())
            elif kind == "GLOBAL_POSITION_INT":
                if msg.lat == 0 and msg.lon == 0:
                    # ArduPilot (and the emulator) send zeros until the EKF has a position.
                    self.no_fix += 1
                    continue
                pose = pose_from_global_position_int(msg, self.frame, time.monotonic(), self._armed)
                if float(np.hypot(pose.pos_enu_m[0], pose.pos_enu_m[1])) > MAX_HOME_DISTANCE_M:
                    if not self._far_logged:
                        log.warning("MAVLink %s: vehicle is %.0f km from the scenario's home; poses ignored",
                                    self.url, np.hypot(pose.pos_enu_m[0], pose.pos_enu_m[1]) / 1e3)
                        self._far_logged = True
                    continue
                with self._lock:
                    self._pose = pose
                    self.poses += 1

    def _request_position(self, conn, sysid: int, compid: int) -> None:
        interval_us = 1e6 / max(self.request_rate_hz, 1e-3)
        conn.mav.command_long_send(
            sysid, compid, MAV_CMD_SET_MESSAGE_INTERVAL, 0, MSG_ID_GLOBAL_POSITION_INT, interval_us, 0, 0, 0, 0, 0
        )


def _can_send(conn) -> bool:
    # A udpin link learns its peer from the first packet; before that it has nowhere to send.
    return not hasattr(conn, "last_address") or conn.last_address is not None


class TruthLog:
    """The world as the feed realised it, as JSON lines, for whoever judges the flight.

    The mission clock's anchor (``{"anchor_vehicle_s": ..}``, the vehicle's time of mission time
    0) and each encounter spawn (``{"spawn": id, "t_s", "pos_enu_m", "vel_enu_mps",
    "uav_pos_enu_m", "track_rad"}``).  A runner that recomputed them from its own MAVLink
    samples would judge another world: its samples come at other instants, so its mission
    clock starts up to one position period apart (1.5-3 m along a 15 m/s aircraft's path) and
    its encounter spawns from another heading.  Write errors are logged once and end the log;
    they never stop the sensor.
    """

    def __init__(self, path):
        self.path = path
        self._f = None
        if path is not None:
            try:
                self._f = open(path, "w", buffering=1, encoding="utf-8")
            except OSError as e:
                log.warning("feed: truth log %s: %s; not written", path, e)

    def write(self, record: dict) -> None:
        if self._f is None:
            return
        try:
            self._f.write(json.dumps(record) + "\n")
        except (OSError, ValueError) as e:
            log.warning("feed: truth log %s: %s; no more written", self.path, e)
            self.close()

    def anchor(self, vehicle_s: float) -> None:
        self.write({"anchor_vehicle_s": float(vehicle_s)})

    def spawn(self, sphere_id: str, sp) -> None:
        self.write({"spawn": sphere_id, "t_s": float(sp.t_s), "pos_enu_m": [float(x) for x in sp.pos_enu_m],
                    "vel_enu_mps": [float(x) for x in sp.vel_enu_mps],
                    "uav_pos_enu_m": [float(x) for x in sp.uav_pos_enu_m], "track_rad": float(sp.track_rad)})

    def close(self) -> None:
        if self._f is not None:
            try:
                self._f.close()
            except OSError:
                pass
            self._f = None


def read_truth_log(path) -> tuple[float | None, dict]:
    """(anchor_vehicle_s or None, {sphere id: sitl.truth.Spawn}) from a :class:`TruthLog` file.

    Lines that do not parse (a feed killed mid-line) are skipped; a missing file reads as
    (None, {}).
    """
    from .truth import Spawn

    anchor, spawns = None, {}
    try:
        with open(path, encoding="utf-8", errors="replace") as f:
            lines = f.read().splitlines()
    except OSError:
        return None, {}
    for line in lines:
        try:
            r = json.loads(line)
            if "anchor_vehicle_s" in r:
                a = float(r["anchor_vehicle_s"])
                anchor = a if math.isfinite(a) else anchor
            elif "spawn" in r:
                vecs = [np.asarray(r[k], float).reshape(3) for k in ("pos_enu_m", "vel_enu_mps", "uav_pos_enu_m")]
                sp = Spawn(float(r["t_s"]), vecs[0], vecs[1], vecs[2], float(r["track_rad"]))
                if all(np.isfinite(v).all() for v in vecs) and math.isfinite(sp.t_s) and math.isfinite(sp.track_rad):
                    spawns[str(r["spawn"])] = sp
        except (ValueError, TypeError, KeyError, AttributeError):
            continue
    return anchor, spawns


@dataclass
class FeedStats:
    published: int = 0
    publish_errors: int = 0
    silences: int = 0
    last_t_s: float = 0.0
    spawned: list[str] = field(default_factory=list)


async def run_sensor_feed(
    scenario: Scenario,
    mavlink_url: str,
    zenoh_settings: ZenohSettings,
    vehicle_id: str,
    *,
    time_base: str = "start",
    seed: int = 0,
    silence_s: float = 2.0,
    duration_s: float | None = None,
    rate_hz: float | None = None,
    speedup: float = 1.0,
    truth_log=None,
    stop: asyncio.Event | None = None,
) -> FeedStats:
    """Run the simulated sensor until ``stop`` is set or ``duration_s`` (wall) has passed.

    Publishes one detection message per tick at ``rate_hz`` (default the
    scenario's ``[sensor] rate_hz``) while poses are fresh.  Each tick senses the world at
    *now*: the latest pose carried forward along its velocity by the time since it arrived
    (``speedup`` times the wall time, the vehicle's clock), stamped with the wall time now.
    Sensing at the pose's own time and stamping it now would place every moving obstacle up to
    one position period (0.1-0.2 s, 1.5-3 m at 15 m/s) behind where the stamp says, and a
    tick that found no new pose would sense the same instant again with a new noise draw (a
    free hit towards a track's confirmation).  ``truth_log``: a path for :class:`TruthLog`.
    """
    if not (math.isfinite(speedup) and speedup > 0):
        raise ValueError(f"speedup must be > 0, got {speedup}")
    clock = MissionClock(time_base)
    record = TruthLog(truth_log)
    t_sensed = -math.inf
    rate = float(rate_hz or scenario.sensor.rate_hz)
    period = 1.0 / rate
    truth = TruthWorld(scenario, seed=seed)
    reader = MavlinkPoseReader(mavlink_url, scenario.frame, request_rate_hz=max(rate, 10.0)).start()
    stats = FeedStats()
    key = detections_key(vehicle_id)
    t_end = None if duration_s is None else time.monotonic() + duration_s
    silent = True
    heard = False
    try:
        async with ZenohPublisher(zenoh_settings, key) as pub:
            log.info("feed: %s -> %s (%s), %.1f Hz, time base %s", mavlink_url, key, zenoh_settings.connect, rate, time_base)
            next_tick = time.monotonic()
            while not (stop is not None and stop.is_set()) and (t_end is None or time.monotonic() < t_end):
                pose = reader.latest()
                now = time.monotonic()
                fresh = pose is not None and now - pose.rx_mono_s <= silence_s
                if not fresh:
                    if not silent and heard:
                        stats.silences += 1
                        log.warning("feed: MAVLink silent for %.1f s; not publishing until it is back", silence_s)
                    silent = True
                else:
                    if silent:
                        log.info("feed: MAVLink pose %s", "back" if heard else "received")
                    silent, heard = False, True
                    was_started = clock.started
                    t = clock.update(pose)
                    if clock.started and not was_started:
                        record.anchor(clock.anchor_vehicle_s)
                    # The pose carried forward to now (0 before the clock starts: nothing moves then).
                    ahead_s = max(0.0, now - pose.rx_mono_s) * speedup if clock.started else 0.0
                    t = max(t + ahead_s, t_sensed)  # never back: the truth's clock is monotonic
                    t_sensed = t
                    pos = pose.pos_enu_m + pose.vel_enu_mps * ahead_s
                    spawned = truth.advance(t, pos, pose.vel_enu_mps)
                    if spawned:
                        stats.spawned.extend(spawned)
                        spawns = truth.spawns
                        for ident in spawned:
                            record.spawn(ident, spawns[ident])
                        log.info("feed: t=%.1f s spawned %s", t, ", ".join(spawned))
                    msg = truth.sense(t, pos, stamp_s=time.time())
                    if pub.put(encode_detections(msg)):
                        stats.published += 1
                    else:
                        stats.publish_errors += 1
                    stats.last_t_s = t
                next_tick += period
                delay = next_tick - time.monotonic()
                if delay < -period:  # fell behind (stalled loop): do not burst to catch up
                    next_tick = time.monotonic()
                    delay = 0.0
                await _sleep_or_stop(max(delay, 0.0), stop)
    finally:
        record.close()
        await asyncio.to_thread(reader.stop)
    return stats


async def _sleep_or_stop(delay_s: float, stop: asyncio.Event | None) -> None:
    if stop is None:
        await asyncio.sleep(delay_s)
        return
    try:
        await wait_for(stop.wait(), delay_s)
    except asyncio.TimeoutError:
        pass


__all__ = [
    "FeedStats",
    "MavlinkPoseReader",
    "MissionClock",
    "Pose",
    "TIME_BASES",
    "TruthLog",
    "pose_from_global_position_int",
    "read_truth_log",
    "run_sensor_feed",
]
