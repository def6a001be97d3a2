"""The autopilot through MAVSDK 4.x (``mavsdk.asyncio``): telemetry, safe mission changes, modes, speed.

:class:`VehicleLink` is an async context manager owning one ``Mavsdk``
instance.  What it guarantees:

* every MAVSDK await is bounded (``asyncio.wait_for``); MAVSDK's blocking
  calls run in the loop's executor, so a timed-out call may finish in the
  background, which is harmless here;
* MAVSDK errors become :class:`VehicleError` subclasses;
* telemetry streams (position, velocity, airspeed, wind, armed, in-air,
  mission progress, and the raw HEARTBEAT for ArduPlane's custom mode) fold
  into one :class:`VehicleSnapshot`;
* the link is judged from HEARTBEATs: none for ``heartbeat_timeout_s`` =
  lost; lost for ``reconnect_after_s`` = the MAVSDK instance is rebuilt and
  the autopilot searched for again (a UDP link usually comes back by itself
  before that);
* :meth:`set_mission` changes the mission safely: upload, download, compare
  after normalising ArduPilot's rewrites (item 0 becomes home; INT frames
  read back as their non-INT twins; MISSION frame (2) reads back as 0), then
  MAV_CMD_DO_SET_MISSION_CURRENT (ArduPlane keeps flying to the old active
  waypoint until the current item is set again).  Any failure is retried
  with a doubling backoff (not on a lost link); when every attempt fails the
  last good mission is verified on the vehicle, uploaded again if it differs
  (ArduPilot writes an upload's items as they arrive, so a change cut off
  half-way leaves a mixed list), its current item set again, and
  :class:`MissionUploadError` is raised.  When that fails too (the link lost,
  the vehicle refusing), :attr:`VehicleLink.mission_suspect` stays set and the
  restore is retried in the background (while the link is up, and again at
  every link-up) until it holds;
* an upload that MAVSDK ends as a TIMEOUT is read back before it counts as
  failed: MAVSDK sends nothing after the last item and waits for the
  vehicle's final MISSION_ACK, so a lost ACK ends a complete upload so
  (:class:`TransferTimeout`); the mission read back as uploaded is the upload
  done;
* a call in flight ends as soon as the link is judged lost (LinkLost), not
  at its timeout.

ArduPlane custom modes used: 10 AUTO, 11 RTL, 12 LOITER.
"""

from __future__ import annotations

import asyncio
import json
import logging
import math
import time
from dataclasses import dataclass, field, replace
from typing import Any, Sequence

import numpy as np

from autonomy.scenario import Wind
from sensors.aio import cancel_and_wait, wait_for

log = logging.getLogger(__name__)
mavsdk_log = logging.getLogger("mavsdk")

MODE_AUTO, MODE_RTL, MODE_LOITER = 10, 11, 12
MODE_NAMES = {0: "MANUAL", 1: "CIRCLE", 2: "STABILIZE", 5: "FBWA", 6: "FBWB", 7: "CRUISE", 10: "AUTO", 11: "RTL",
              12: "LOITER", 13: "TAKEOFF", 15: "GUIDED", 16: "INITIALISING"}
MAV_CMD_DO_SET_MODE = 176
MAV_CMD_DO_CHANGE_SPEED = 178
MAV_CMD_DO_SET_MISSION_CURRENT = 224
AUDIT_GRACE_S = 0.05  # a mission change waits this long for a running audit's read-back, then preempts it
# The teardown waits this long [s] for MAVSDK calls still running (VehicleLink._inflight) before it
# destroys MAVSDK: within the daemon's stop budget (daemon.service.STOP_BUDGET_S) with the rest.
TEARDOWN_CALLS_S = 1.5
MAV_CMD_COMPONENT_ARM_DISARM = 400
MAV_CMD_SET_MESSAGE_INTERVAL = 511
MAVLINK_MSG_ID_WIND = 168  # ardupilotmega: ArduPilot's wind estimate
WIND_INTERVAL_US = 1_000_000  # 1 Hz, as ArduPlane's EXTRA3 stream sends it
MAV_MODE_FLAG_SAFETY_ARMED = 128
MAV_MODE_FLAG_CUSTOM_MODE_ENABLED = 1
# Frames ArduPilot reads back differently from how they were written.
_FRAME_TWIN = {5: 0, 6: 3, 11: 10, 2: 0}


class VehicleError(RuntimeError):
    """Anything that went wrong talking to the autopilot."""


class VehicleTimeout(VehicleError):
    """A MAVSDK call did not finish in time."""


class TransferTimeout(VehicleTimeout):
    """MAVSDK itself gave a mission transfer up (its result TIMEOUT): the transfer has ended,
    unlike a call that outlived our own wait, which runs on."""


class LinkLost(VehicleError):
    """No autopilot heartbeat: the call was not attempted."""


class CommandDenied(VehicleError):
    """The autopilot refused a command (COMMAND_ACK result != ACCEPTED) or a mode change."""


class MissionUploadError(VehicleError):
    """A mission change failed every attempt; the last good mission is (again) on the vehicle."""


@dataclass(frozen=True)
class RawItem:
    """One mission item as MISSION_ITEM_INT: x/y in degE7, z in metres (frame-dependent)."""

    seq: int
    frame: int
    command: int
    current: int
    autocontinue: int
    param1: float
    param2: float
    param3: float
    param4: float
    x: int
    y: int
    z: float
    mission_type: int = 0


def normalised(items: Sequence[RawItem]) -> list[tuple]:
    """What must survive an upload -> download round trip (ArduPilot's rewrites folded away).

    Item 0 (home) is ArduPilot's own: only its presence counts.  INT frames
    compare as their non-INT twins, MISSION (2) as GLOBAL (0).  Floats are
    compared at float32 precision (the wire type); NaN params compare equal.
    """
    out = []
    for it in items:
        if it.seq == 0:
            out.append((0,))
            continue

        def f(v: float) -> float:
            v = float(np.float32(v))
            return 0.0 if math.isnan(v) else round(v, 3)

        out.append((it.seq, _FRAME_TWIN.get(it.frame, it.frame), it.command, it.autocontinue, f(it.param1),
                    f(it.param2), f(it.param3), f(it.param4), int(it.x), int(it.y), f(it.z)))
    return out


@dataclass(frozen=True)
class VehicleSnapshot:
    """Everything the daemon knows of the vehicle, at ``stamp_mono_s`` (time.monotonic)."""

    stamp_mono_s: float = 0.0
    connected: bool = False
    last_heartbeat_mono_s: float | None = None
    custom_mode: int | None = None
    armed: bool = False
    in_air: bool = False
    lat_deg: float = math.nan
    lon_deg: float = math.nan
    rel_alt_m: float = math.nan
    vel_ned_mps: tuple[float, float, float] = (0.0, 0.0, 0.0)
    airspeed_mps: float = math.nan
    wind_ned_mps: tuple[float, float, float] = (0.0, 0.0, 0.0)
    wind_mono_s: float | None = None  # when the last wind estimate arrived (None: never: still air)
    position_mono_s: float | None = None  # when the last position sample arrived
    mission_current: int = 0
    mission_total: int = 0
    # MISSION_CURRENT.total + 1 (ArduPilot counts without home): how many items the vehicle holds,
    # whoever wrote them (MAVSDK's mission progress keeps the count of its own last transfer).
    mission_count_reported: int | None = None
    mission_count_mono_s: float | None = None  # when that report arrived
    position_valid: bool = False
    heading_deg: float | None = None  # compass heading [deg] (GLOBAL_POSITION_INT hdg); None: not reported

    @property
    def flying(self) -> bool:
        """Armed and airborne (EXTENDED_SYS_STATE, or above 5 m when the autopilot does not send it)."""
        return self.armed and (self.in_air or (math.isfinite(self.rel_alt_m) and self.rel_alt_m > 5.0))

    @property
    def mode(self) -> str:
        return MODE_NAMES.get(self.custom_mode, str(self.custom_mode)) if self.custom_mode is not None else "UNKNOWN"


def _reason(e: Exception) -> str:
    r = getattr(e, "result", None)
    return getattr(r, "name", None) or str(e)


def _translated(what: str, e: Exception) -> VehicleError:
    reason = _reason(e)
    return (TransferTimeout if reason == "TIMEOUT" else VehicleError)(f"{what}: {reason}")


def route_mavsdk_log() -> None:
    """MAVSDK's C log -> Python ``logging`` (logger "mavsdk"); idempotent."""
    try:
        from mavsdk.logging import LogLevel, log_subscribe
    except ImportError:  # pragma: no cover - older bindings
        return
    levels = {LogLevel.DEBUG: logging.DEBUG, LogLevel.INFO: logging.INFO, LogLevel.WARN: logging.WARNING,
              LogLevel.ERROR: logging.ERROR}

    def handler(level, message, file, line):
        mavsdk_log.log(levels.get(level, logging.INFO), "%s", message)
        return True  # suppress MAVSDK's own stdout printing

    log_subscribe(handler)


class VehicleLink:
    """The MAVSDK adapter (see the module docstring).

    ``async with VehicleLink(url) as v: await v.wait_connected(); ...``
    """

    def __init__(self, url: str, *, timeout_s: float = 5.0, heartbeat_timeout_s: float = 3.0,
                 reconnect_after_s: float = 10.0, upload_attempts: int = 4, backoff_s: float = 0.2):
        self.url = url
        self.timeout_s = float(timeout_s)
        self.heartbeat_timeout_s = float(heartbeat_timeout_s)
        self.reconnect_after_s = float(reconnect_after_s)
        self.upload_attempts = int(upload_attempts)
        self.backoff_s = float(backoff_s)
        self._snap = VehicleSnapshot()
        self._ever_lost = False  # the heartbeat was lost once: its return is a warning, the first link up is not
        self._mavsdk = None
        self._system = None
        self._tasks: list[asyncio.Task] = []
        # MAVSDK calls whose thread has not returned (a timed-out or abandoned call runs on in its
        # executor thread): the teardown lets them end before it destroys MAVSDK, whose pending
        # callbacks are then never called and whose threads the event loop's end would wait for.
        self._inflight: set[asyncio.Future] = set()
        self._supervisor: asyncio.Task | None = None
        self._connected_evt: asyncio.Event | None = None
        self.last_good: list[RawItem] | None = None  # the mission last verified on the vehicle
        self.last_good_mono_s = -math.inf  # when it was (reports sent before it are about another mission)
        # From an upload's first message until it is verified, what the vehicle holds is not known:
        # ArduPilot truncates its mission on MISSION_COUNT and writes each item as it arrives, so
        # a change cut off (NACK, timeout, link loss) leaves a mission half new, half old.  Set,
        # the last good mission is restored -- at once, or when the link is back.
        self.mission_suspect = False
        self.mission_restores = 0
        self._mission_lock = asyncio.Lock()  # one mission change or restore at a time
        self._lost_evt: asyncio.Event | None = None  # set while the link is lost: calls in flight end
        self._restoring: asyncio.Task | None = None  # the background restore (_reconcile), if running
        self._audit_dl: asyncio.Future | None = None  # the mission audit's read-back, while it runs
        self.audits_preempted = 0
        self.reconnects = 0
        self.upload_failures = 0
        self.upload_acks_lost = 0  # uploads MAVSDK timed out that the read-back showed complete
        self._receiving = False  # the last upload was cut off and the vehicle refused its read-back
        self.change_started_mono: float | None = None  # when the set_mission under way began
        self.on_change = None  # callable(snapshot) on armed/mode/connected/mission-current changes
        # callable(last_good, pending) whenever either changes: ``pending`` is the list being
        # written to the vehicle (a change, or a restore of the last good one) until that change is
        # done, or still the cut-off one while the mission is suspect.  The daemon persists both,
        # so that a daemon killed mid-upload knows at its restart what the vehicle may hold.
        self.on_mission_record = None

    # -- lifecycle ------------------------------------------------------------

    async def __aenter__(self) -> "VehicleLink":
        route_mavsdk_log()
        self._connected_evt = asyncio.Event()
        self._lost_evt = asyncio.Event()
        self._supervisor = asyncio.create_task(self._supervise(), name="vehicle-link")
        return self

    async def __aexit__(self, *exc) -> None:
        await self.close()

    async def close(self) -> None:
        if self._supervisor is not None:
            await cancel_and_wait([self._supervisor], what="vehicle link")
            self._supervisor = None
        await self._teardown()

    async def _open(self) -> None:
        from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
        from mavsdk.asyncio.plugins.action import ActionAsync
        from mavsdk.asyncio.plugins.mavlink_direct import MavlinkDirectAsync
        from mavsdk.asyncio.plugins.mission_raw import MissionRawAsync
        from mavsdk.asyncio.plugins.param import ParamAsync
        from mavsdk.asyncio.plugins.telemetry import TelemetryAsync

        cfg = Configuration.create_with_component_type(ComponentType.COMPANION_COMPUTER)
        self._mavsdk = Mavsdk(cfg)
        try:
            await wait_for(self._mavsdk.add_any_connection(self.url), self.timeout_s)
        except Exception as e:
            raise VehicleError(f"cannot open {self.url}: {e}") from e
        system = None
        while system is None:
            system = await self._mavsdk.first_autopilot(timeout_s=2.0)
        self._system = system
        self.telemetry = TelemetryAsync(system)
        self.mission_raw = MissionRawAsync(system)
        self.action = ActionAsync(system)
        self.param = ParamAsync(system)
        self.direct = MavlinkDirectAsync(system)
        self._tasks = [asyncio.create_task(c, name=f"telemetry-{c.__name__}") for c in (
            self._t_heartbeat(), self._t_position(), self._t_velocity(), self._t_fw(), self._t_armed(),
            self._t_in_air(), self._t_progress(), self._t_wind(), self._t_wind_ardupilot(), self._t_heading(),
            self._t_mission_current())]
        log.info("autopilot found on %s", self.url)

    async def _teardown(self) -> None:
        await cancel_and_wait(self._tasks, what="telemetry stream")
        self._tasks = []
        try:
            await self._end_inflight_calls()
        except Exception as e:  # noqa: BLE001 - MAVSDK is destroyed below whatever happened here
            log.warning("ending MAVSDK calls at teardown: %s", e)
        if self._mavsdk is not None:
            m, self._mavsdk = self._mavsdk, None
            try:
                await wait_for(asyncio.to_thread(m.destroy), 1.5)
            except Exception as e:  # noqa: BLE001 - shutdown goes on
                log.warning("MAVSDK destroy: %s", e)
        self._system = None

    async def _end_inflight_calls(self) -> None:
        """Let the MAVSDK calls still running end before MAVSDK is destroyed: a mission transfer in
        flight (an upload over a lossy link takes seconds) ends at once when cancelled, the other
        calls within their own MAVSDK timeouts, bounded here by TEARDOWN_CALLS_S.  (A cancelled
        upload leaves the vehicle's mission half-written: the mission record, still pending,
        has the restarted daemon restore the last good one.)"""
        if not self._inflight or getattr(self, "mission_raw", None) is None:
            return
        for cancel in (self.mission_raw.cancel_mission_upload, self.mission_raw.cancel_mission_download):
            try:
                await wait_for(cancel(), 0.5)
            except Exception as e:  # noqa: BLE001 - shutdown goes on
                log.debug("%s at teardown: %s", cancel.__name__, e)
        if self._inflight:  # (the cancel may have ended them all)
            _, left = await asyncio.wait(set(self._inflight), timeout=TEARDOWN_CALLS_S)
            if left:
                log.warning("%d MAVSDK call(s) still running at teardown", len(left))

    async def _supervise(self) -> None:
        """Open the link; watch the heartbeats; rebuild MAVSDK after a long silence."""
        while True:
            try:
                await self._open()
            except VehicleError as e:
                log.warning("%s; retrying", e)
                await self._teardown()
                await asyncio.sleep(1.0)
                continue
            lost_since = None
            while True:
                await asyncio.sleep(0.2)
                now = time.monotonic()
                hb = self._snap.last_heartbeat_mono_s
                ok = hb is not None and now - hb < self.heartbeat_timeout_s
                if ok != self._snap.connected:
                    self._update(connected=ok)
                    if not ok:
                        self._ever_lost = True
                        log.warning("autopilot link LOST")
                    elif self._ever_lost:
                        log.warning("autopilot link back")
                    else:
                        log.info("autopilot link up")
                    if ok:
                        self._lost_evt.clear()
                        self._tasks = [t for t in self._tasks if not t.done()]
                        self._tasks.append(asyncio.create_task(self._request_wind(), name="request-wind"))
                        if self.mission_suspect:
                            self._start_restoring()
                    else:
                        self._lost_evt.set()  # calls in flight end now, not at their timeout
                if ok:
                    self._connected_evt.set()
                    lost_since = None
                    continue
                self._connected_evt.clear()
                lost_since = lost_since or now
                if now - lost_since > self.reconnect_after_s:
                    log.warning("autopilot silent for %.0f s: reconnecting", now - lost_since)
                    self.reconnects += 1
                    await self._teardown()
                    break

    async def _request_wind(self) -> None:
        """Ask for WIND at 1 Hz on every link-up: ArduPilot streams it only where SRn_EXTRA3 is
        set, and without it the autonomy predicts in still air.  A refusal is logged, not fatal
        (the daemon then reports that it has no wind estimate)."""
        try:
            await self.command_long(MAV_CMD_SET_MESSAGE_INTERVAL, MAVLINK_MSG_ID_WIND, WIND_INTERVAL_US,
                                    what="WIND at 1 Hz")
        except VehicleError as e:
            log.warning("%s; predictions use the last wind estimate, or still air", e)

    @property
    def connected(self) -> bool:
        return self._snap.connected

    @property
    def snapshot(self) -> VehicleSnapshot:
        return self._snap

    async def wait_connected(self, timeout_s: float | None = None) -> None:
        try:
            await wait_for(self._connected_evt.wait(), timeout_s)
        except asyncio.TimeoutError:
            raise VehicleTimeout(f"no autopilot heartbeat on {self.url} within {timeout_s:g} s") from None

    async def wait_position(self, timeout_s: float) -> VehicleSnapshot:
        """Until a valid position (GPS fix, home set)."""
        t_end = time.monotonic() + timeout_s
        while not (self._snap.connected and self._snap.position_valid and self._snap.custom_mode not in (None, 16)):
            if time.monotonic() > t_end:
                raise VehicleTimeout("no valid vehicle position in time")
            await asyncio.sleep(0.05)
        return self._snap

    # -- telemetry ----------------------------------------------------------------

    def _update(self, **kw) -> None:
        old = self._snap
        new = replace(old, stamp_mono_s=time.monotonic(), **kw)
        self._snap = new
        if self.on_change is not None and (old.armed, old.custom_mode, old.connected, old.mission_current) != (
                new.armed, new.custom_mode, new.connected, new.mission_current):
            try:
                self.on_change(new)
            except Exception:  # noqa: BLE001
                log.exception("on_change callback")

    async def _stream(self, gen, fold) -> None:
        try:
            async for v in gen:
                fold(v)
        except asyncio.CancelledError:
            raise
        except Exception as e:  # noqa: BLE001 - a broken stream is logged, the link supervisor reopens
            log.warning("telemetry stream ended: %s", e)

    async def _t_heartbeat(self):
        def fold(m):
            try:
                if m.system_id != (self._sysid or m.system_id) or m.component_id not in (1, 0):
                    return
                f = json.loads(m.fields_json)
                if f.get("type") == 6:  # a GCS heartbeat echoed: not the autopilot
                    return
                self._update(last_heartbeat_mono_s=time.monotonic(), custom_mode=int(f.get("custom_mode", 0)),
                             armed=bool(int(f.get("base_mode", 0)) & MAV_MODE_FLAG_SAFETY_ARMED))
            except (ValueError, TypeError):
                pass

        self._sysid = None
        await self._stream(self.direct.subscribe_message("HEARTBEAT"), fold)

    async def _t_position(self):
        def fold(p):
            valid = not (p.latitude_deg == 0.0 and p.longitude_deg == 0.0) and math.isfinite(p.latitude_deg)
            self._update(lat_deg=p.latitude_deg, lon_deg=p.longitude_deg, rel_alt_m=p.relative_altitude_m,
                         position_valid=valid, position_mono_s=time.monotonic())

        await self._stream(self.telemetry.subscribe_position(), fold)

    async def _t_velocity(self):
        await self._stream(self.telemetry.subscribe_velocity_ned(),
                           lambda v: self._update(vel_ned_mps=(v.north_m_s, v.east_m_s, v.down_m_s)))

    async def _t_fw(self):
        await self._stream(self.telemetry.subscribe_fixedwing_metrics(),
                           lambda m: self._update(airspeed_mps=m.airspeed_m_s))

    async def _t_wind(self):
        def fold(w):
            v = (w.wind_x_ned_m_s, w.wind_y_ned_m_s, w.wind_z_ned_m_s)
            if all(math.isfinite(x) for x in v):
                self._update(wind_ned_mps=v, wind_mono_s=time.monotonic())

        await self._stream(self.telemetry.subscribe_wind(), fold)

    async def _t_wind_ardupilot(self):
        # ArduPilot reports its wind estimate in WIND (#168, ardupilotmega), not in the WIND_COV
        # that MAVSDK's telemetry wind reads: without it the autonomy would predict in still air.
        def fold(m):
            try:
                if m.system_id != (self._sysid or m.system_id):
                    return
                f = json.loads(m.fields_json)
                frm, speed, down = float(f["direction"]), float(f["speed"]), float(f.get("speed_z", 0.0))
                if math.isfinite(frm) and math.isfinite(speed) and math.isfinite(down) and 0.0 <= speed < 100.0:
                    # ``direction`` is where the wind comes from, as Wind.from_deg.
                    e, n, _ = Wind(speed, frm).velocity_enu_mps
                    self._update(wind_ned_mps=(float(n), float(e), down), wind_mono_s=time.monotonic())
            except (ValueError, TypeError, KeyError):
                pass  # a malformed estimate keeps the last one

        await self._stream(self.direct.subscribe_message("WIND"), fold)

    async def _t_mission_current(self):
        def fold(m):
            try:
                if m.system_id != (self._sysid or m.system_id):
                    return
                total = json.loads(m.fields_json).get("total")
                # 0: not supported; UINT16_MAX: no mission (then there is no count to compare either).
                if isinstance(total, int) and 0 < total < 65535:
                    self._update(mission_count_reported=total + 1, mission_count_mono_s=time.monotonic())
            except (ValueError, TypeError, AttributeError):
                pass

        await self._stream(self.direct.subscribe_message("MISSION_CURRENT"), fold)

    async def _t_heading(self):
        def fold(h):
            deg = float(h.heading_deg)
            # ArduPilot sends hdg = UINT16_MAX (655.35 deg) while it has no yaw estimate.
            self._update(heading_deg=deg % 360.0 if math.isfinite(deg) and 0.0 <= deg <= 360.0 else None)

        await self._stream(self.telemetry.subscribe_heading(), fold)

    async def _t_armed(self):
        await self._stream(self.telemetry.subscribe_armed(), lambda a: self._update(armed=bool(a)))

    async def _t_in_air(self):
        await self._stream(self.telemetry.subscribe_in_air(), lambda a: self._update(in_air=bool(a)))

    async def _t_progress(self):
        await self._stream(self.mission_raw.subscribe_mission_progress(),
                           lambda p: self._update(mission_current=int(p.current), mission_total=int(p.total)))

    # -- calls ------------------------------------------------------------------------

    async def _call(self, what: str, coro_fn, timeout_s: float | None = None):
        """One bounded MAVSDK call with its errors translated.  It ends at its timeout, or as soon
        as the link is judged lost (a mission upload would otherwise hold its caller, the
        autonomy loop, for its whole 15 s timeout after the aircraft fell silent)."""
        from mavsdk.asyncio import MavsdkError

        if self._system is None or not self._snap.connected:
            raise LinkLost(f"{what}: no autopilot link")
        limit = timeout_s or self.timeout_s
        call = asyncio.ensure_future(coro_fn())
        self._inflight.add(call)
        call.add_done_callback(self._call_ended)
        lost = asyncio.ensure_future(self._lost_evt.wait())
        try:
            done, _ = await asyncio.wait({call, lost}, timeout=limit, return_when=asyncio.FIRST_COMPLETED)
        finally:
            # The call is not cancelled: its thread runs on whatever asyncio does, and it stays
            # tracked until it returns (_teardown waits for it).
            lost.cancel()
        if call not in done:
            if lost in done:
                raise LinkLost(f"{what}: the autopilot link was lost during the call")
            raise VehicleTimeout(f"{what}: no answer within {limit:g} s")
        try:
            return call.result()
        except MavsdkError as e:
            raise _translated(what, e) from e
        except Exception as e:
            from mavsdk.exceptions import MavsdkError as CoreError

            if isinstance(e, CoreError):
                raise _translated(what, e) from e
            raise

    def _call_ended(self, fut: asyncio.Future) -> None:
        self._inflight.discard(fut)
        if not fut.cancelled():
            fut.exception()  # retrieved: an abandoned call's error was already reported as its timeout

    async def command_long(self, command: int, *params: float, what: str | None = None) -> None:
        """COMMAND_LONG through MAVSDK's MavlinkDirect; CommandDenied unless ACCEPTED."""
        from mavsdk.plugins.mavlink_direct import MavlinkMessage

        p = list(params) + [0.0] * (7 - len(params))
        fields = {"target_system": 1, "target_component": 1, "command": command, "confirmation": 0}
        fields.update({f"param{k + 1}": float(v) for k, v in enumerate(p)})
        msg = MavlinkMessage(message_name="COMMAND_LONG", system_id=0, component_id=0, target_system_id=1,
                             target_component_id=1, fields_json=json.dumps(fields))
        name = what or f"command {command}"
        ack = await self._call(name, lambda: self.direct.send_command(msg))
        try:
            result = int(json.loads(ack.fields_json).get("result", -1))
        except (ValueError, TypeError, AttributeError):
            raise VehicleError(f"{name}: unreadable COMMAND_ACK") from None
        if result != 0:
            raise CommandDenied(f"{name}: refused (MAV_RESULT {result})")

    async def set_mode(self, custom_mode: int) -> None:
        await self.command_long(MAV_CMD_DO_SET_MODE, MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, custom_mode,
                                what=f"mode {MODE_NAMES.get(custom_mode, custom_mode)}")

    async def arm(self) -> None:
        await self.command_long(MAV_CMD_COMPONENT_ARM_DISARM, 1.0, what="arm")

    async def disarm(self) -> None:
        """Disarm (not forced: ArduPlane refuses it in the air)."""
        await self.command_long(MAV_CMD_COMPONENT_ARM_DISARM, 0.0, what="disarm")

    async def set_current(self, seq: int) -> None:
        await self.command_long(MAV_CMD_DO_SET_MISSION_CURRENT, float(seq), what=f"set current item {seq}")

    async def set_speed(self, airspeed_mps: float) -> None:
        # param1 0 = airspeed; param3 -1 = throttle unchanged.
        await self.command_long(MAV_CMD_DO_CHANGE_SPEED, 0.0, float(airspeed_mps), -1.0, what="change speed")

    async def set_param(self, name: str, value: float) -> None:
        """Set an integer parameter, falling back to a float one (ArduPilot types vary by firmware)."""
        try:
            await self._call(f"param {name}", lambda: self.param.set_param_int(name, int(round(value))))
        except VehicleError:
            await self._call(f"param {name}", lambda: self.param.set_param_float(name, float(value)))

    async def download(self) -> list[RawItem]:
        got = await self._call("mission download", self.mission_raw.download_mission, 3 * self.timeout_s)
        return [RawItem(g.seq, g.frame, g.command, g.current, g.autocontinue, g.param1, g.param2, g.param3,
                        g.param4, g.x, g.y, g.z, g.mission_type) for g in got]

    async def _upload(self, items: Sequence[RawItem]) -> None:
        from mavsdk.plugins.mission_raw import MissionItem

        mi = [MissionItem(i.seq, i.frame, i.command, i.current, i.autocontinue, i.param1, i.param2, i.param3,
                          i.param4, i.x, i.y, i.z, i.mission_type) for i in items]
        await self._call("mission upload", lambda: self.mission_raw.upload_mission(mi), 3 * self.timeout_s)

    async def _write(self, items: Sequence[RawItem]) -> list[RawItem]:
        """Upload ``items``, then read the vehicle's mission back (returned).  An upload that MAVSDK
        ends as a TIMEOUT may be complete on the vehicle, its final MISSION_ACK lost (MAVSDK
        resends nothing after the last item): the read-back decides, and a mission read back as
        uploaded is the upload done.  Otherwise the upload's error is raised.  Cut off before its
        last item, the vehicle is still receiving and refuses the read-back until its own upload
        timeout (8 s on ArduPilot): :attr:`_receiving` is then set.  (Watching the vehicle's item
        requests instead would tell the two apart at once, but a MAVLink subscription in
        MAVSDK's receive path slowed every change on a clean link from 10-11 to 17 ms, p50.)"""
        self._receiving = False
        try:
            await self._upload(items)
        except TransferTimeout as e:
            try:
                got = await self.download()
            except VehicleError:
                self._receiving = True
                raise e from None
            if not same_mission(got, items):
                raise
            self.upload_acks_lost += 1
            log.info("%s, but the vehicle holds the whole new mission (its final ACK was lost)", e)
            return got
        return await self.download()

    async def set_mission(self, items: Sequence[RawItem], current_seq: int | None) -> None:
        """Upload, verify by download, then set the current item (see the module docstring)."""
        check_layout(items)
        self.change_started_mono = time.monotonic()
        try:
            await self._preempt_audit()
            async with self._mission_lock:
                await self._set_mission(items, current_seq)
        finally:
            self.change_started_mono = None

    @property
    def change_budget_s(self) -> float:
        """The longest a :meth:`set_mission` can take [s], every await at its timeout: waiting for
        the mission lock (a read-back), each attempt's upload, read-back after a lost ACK,
        read-back and set-current, the backoffs, then the restore (read-back, upload,
        read-back, set-current).  A change through a link that loses messages takes seconds;
        one running longer than this is hung."""
        t = self.timeout_s
        transfer = 3.0 * t  # _upload's and download's bound
        attempt = 3.0 * transfer + t
        backoffs = self.backoff_s * (2.0 ** max(0, self.upload_attempts - 1) - 1.0)
        return AUDIT_GRACE_S + transfer + self.upload_attempts * attempt + backoffs + attempt

    async def _set_mission(self, items: Sequence[RawItem], current_seq: int | None) -> None:
        delay = self.backoff_s
        last: Exception | None = None
        for attempt in range(self.upload_attempts):
            if not self._snap.connected:
                last = last or LinkLost("mission upload: no autopilot link")
                break  # nothing was sent: retrying a silent link only holds the caller
            try:
                self.mission_suspect = True  # from the MISSION_COUNT on
                if attempt == 0:
                    self._record(items)  # pending until done; a retry leaves the record as it is
                got = await self._write(items)
                if not same_mission(got, items):
                    raise VehicleError(f"mission read back differs from the upload ({len(got)} vs {len(items)} items)")
                self.adopt_mission(items)
                self.mission_suspect = False
            except VehicleError as e:
                last = e
                self.upload_failures += 1
                log.warning("mission change attempt %d/%d failed: %s", attempt + 1, self.upload_attempts, e)
                if isinstance(e, LinkLost):
                    break
                if attempt + 1 < self.upload_attempts:
                    await asyncio.sleep(delay)
                    delay *= 2.0
                continue
            # Verified on the vehicle: only its current item is left to set.  A refusal is retried
            # as that command alone, within the attempts left (uploading the same mission again
            # would only repeat what is done, seconds through a lossy link).
            refused = None
            while current_seq is not None:
                try:
                    await self.set_current(current_seq)
                    refused = None
                    break
                except VehicleError as e:
                    refused = last = e
                    self.upload_failures += 1
                    attempt += 1
                    log.warning("mission change attempt %d/%d failed: %s", attempt, self.upload_attempts, e)
                    if isinstance(e, LinkLost) or attempt >= self.upload_attempts:
                        break
                    await asyncio.sleep(delay)
                    delay *= 2.0
            if refused is None:
                self._record(None)  # done only now: killed before the set-current, a restart sets it again
                return
            break
        # Every attempt failed: make sure what flies is a checked mission.
        if self.mission_suspect:
            if self.last_good is None:
                self.mission_suspect = False  # nothing known to restore (the first upload, on the ground)
            else:
                try:
                    # Cut off before its last item, the vehicle is still receiving that upload and
                    # refuses a read-back for seconds; a new upload restarts its receive at once.
                    await self._restore_last_good(read_first=not self._receiving)
                except VehicleError as e:
                    log.error("restoring the last good mission failed (%s): retried in the background", e)
                    self._start_restoring()
        if not self.mission_suspect:
            self._record(None)
        raise MissionUploadError(f"mission change failed after {self.upload_attempts} attempts: {last}")

    async def _restore_last_good(self, read_first: bool = True) -> bool:
        """The vehicle's mission made the last good one again, verified; True if it had to be
        re-uploaded (``read_first``: not if it still holds it).  Then the current item is set
        again (to the one flown, kept in range): ArduPlane flies to the target it loaded from the
        current item, which may be a half-written one."""
        good = self.last_good
        if read_first and same_mission(await self.download(), good):
            self.mission_suspect = False
            self._record(None)
            return False
        self._record(good)
        if not same_mission(await self._write(good), good):
            raise VehicleError("the restored mission reads back different")
        self.mission_suspect = False
        self.adopt_mission(good)  # verified on the vehicle again, as of now
        self.mission_restores += 1
        seq = min(max(self._snap.mission_current, 1), len(good) - 1)
        await self.set_current(seq)
        self._record(None)
        log.warning("the last good mission (%d items) restored on the vehicle, current item %d", len(good), seq)
        return True

    async def audit_mission(self) -> list[RawItem] | None:
        """The vehicle's mission read back, if it is no longer the one last verified (another
        ground station uploaded one: same item count or not); None if it still is, or if it
        cannot be judged now (a change of ours under way, nothing verified yet, the mission
        suspect: those paths verify it themselves).  VehicleError if the download fails (the
        autopilot refuses one while someone uploads: the next audit asks again).

        Holds the mission lock for the download (MAVSDK runs one mission transfer at a time, and
        a change must not be judged half-way).  A change asked for meanwhile waits at most
        :data:`AUDIT_GRACE_S` for it, then preempts it (:meth:`_preempt_audit`): an audit never
        holds a dodge for a stalled read-back's timeout."""
        if self._mission_lock.locked() or self.last_good is None or self.mission_suspect:
            return None
        async with self._mission_lock:  # free: taken without yielding, so the checks above still hold
            good = self.last_good
            dl = self._audit_dl = asyncio.ensure_future(self.download())
            try:
                await asyncio.wait({dl})  # (a preempting change cancels dl, not this task)
            finally:
                self._audit_dl = None
                if not dl.done():
                    dl.cancel()  # this task was cancelled (a stop)
            if dl.cancelled():
                await self._cancel_download()
                return None
            got = dl.result()  # VehicleError as the download raised it
            return None if same_mission(got, good) else got

    async def _preempt_audit(self) -> None:
        """A change wants the mission lock: let a running audit's read-back finish if it does within
        :data:`AUDIT_GRACE_S`, else cancel it (the next audit asks again)."""
        dl = self._audit_dl
        if dl is None or dl.done():
            return
        try:
            await wait_for(asyncio.shield(dl), AUDIT_GRACE_S)
        except Exception:  # noqa: BLE001 - a timeout, or the audit's own failure: not the change's business
            pass
        if not dl.done():
            dl.cancel()
            self.audits_preempted += 1
            log.info("mission audit preempted by a mission change")

    async def _cancel_download(self) -> None:
        """End MAVSDK's side of a cancelled read-back (its transfer queue would hold the change's
        upload until the download timed out)."""
        try:
            await self._call("cancel mission download", self.mission_raw.cancel_mission_download, 1.0)
        except VehicleError as e:
            log.debug("cancel mission download: %s", e)

    async def restore_mission(self) -> bool:
        """If a cut-off change left the vehicle's mission unverified (:attr:`mission_suspect`),
        make it the last good one now; True if it had to be re-uploaded.  VehicleError if the
        vehicle does not let it (still suspect then)."""
        async with self._mission_lock:
            if not self.mission_suspect or self.last_good is None:
                return False
            return await self._restore_last_good()

    @property
    def mission_changing(self) -> bool:
        """A mission change or restore is being written right now (its outcome not yet known)."""
        return self._mission_lock.locked()

    def adopt_mission(self, items: Sequence[RawItem]) -> None:
        """``items`` is the vehicle's mission as of now (verified, or read back at a re-attach)."""
        self.last_good = list(items)
        self.last_good_mono_s = time.monotonic()

    def begin_restore(self, last_good: Sequence[RawItem]) -> None:
        """The vehicle's mission is known not to be ``last_good`` (a restarted daemon found the
        change it was killed in half-written): make ``last_good`` the one to restore, mark the
        mission suspect and restore it in the background, as after a cut-off change."""
        self.last_good = list(last_good)
        self.mission_suspect = True
        self._start_restoring()

    def _record(self, pending: Sequence[RawItem] | None) -> None:
        """Tell :attr:`on_mission_record` (a failing recorder is logged: the change goes on)."""
        if self.on_mission_record is None:
            return
        try:
            self.on_mission_record(self.last_good, None if pending is None else list(pending))
        except Exception as e:  # noqa: BLE001 - persistence must not stop a mission change
            log.warning("cannot record the mission state: %s", e)

    def _start_restoring(self) -> None:
        """The one retry of a restore (after a refused one, and at every link-up while the mission
        is suspect): a background task, at most one at a time."""
        if self._restoring is None or self._restoring.done():
            self._restoring = asyncio.create_task(self._reconcile(), name="restore-mission")
            self._tasks.append(self._restoring)

    async def _reconcile(self) -> None:
        """Restore the last good mission until it holds, backing off to 2 s between tries, while
        the link is up (a lost link ends it; the next link-up starts it again)."""
        delay = self.backoff_s
        while self.mission_suspect and self._snap.connected:
            await asyncio.sleep(delay)
            try:
                await self.restore_mission()
            except VehicleError as e:
                log.warning("restoring the last good mission: %s", e)
            delay = min(2.0 * delay, 2.0)


def same_mission(a: Sequence[RawItem], b: Sequence[RawItem], z_tol_m: float = 0.02, p_tol: float = 1e-3) -> bool:
    """Equal after :func:`normalised`, with altitudes within ``z_tol_m`` (ArduPilot stores centimetres)
    and params within ``p_tol`` (relative, float32 on the wire)."""
    na, nb = normalised(a), normalised(b)
    if len(na) != len(nb):
        return False
    for x, y in zip(na, nb):
        if len(x) != len(y) or x[:4] != y[:4] or x[8:10] != y[8:10]:
            return False
        if len(x) == 1:  # home
            continue
        if any(abs(u - v) > p_tol * max(1.0, abs(u)) for u, v in zip(x[4:8], y[4:8])) or abs(x[10] - y[10]) > z_tol_m:
            return False
    return True


def check_layout(items: Sequence[RawItem]) -> None:
    """ArduPilot's mission conventions: seq 0.., item 0 home, exactly one current item."""
    if not items:
        raise ValueError("empty mission")
    if [i.seq for i in items] != list(range(len(items))):
        raise ValueError("mission seq must run 0, 1, 2, ...")
    if sum(1 for i in items if i.current) != 1:
        raise ValueError("exactly one mission item must be current")


def raw_items(scenario, waypoints_enu_m: np.ndarray, *, takeoff: bool = True, roles=None,
              loiter_radius_m: float | None = None) -> list[RawItem]:
    """Home, NAV_TAKEOFF to the entry altitude, one NAV_WAYPOINT per waypoint (frame 6, degE7), RTL.

    The layout of :mod:`autonomy.core` (seq 0 home, 1 takeoff, 2.. waypoints,
    last RTL); ``takeoff=False`` puts a plain waypoint at the entry in seq 1
    instead (a re-attached, flying vehicle never takes off again).  With ``roles`` whose last is
    "hold", the last item is the hold's NAV_LOITER_UNLIM (param3 ``loiter_radius_m``, negative
    counter-clockwise) and no RTL follows (:mod:`autonomy.mission`).
    """
    from autonomy import mission

    w = np.asarray(waypoints_enu_m, float).reshape(-1, 3)
    geo = mission.waypoints_geodetic(scenario, w, list(roles) if roles is not None else ["path"] * len(w))
    items = mission.mission_items(scenario, geo, loiter_radius_m=loiter_radius_m)
    out = []
    for it in items:
        frame = it.frame
        cmd = it.command
        if it.seq > 0 and frame == mission.MAV_FRAME_GLOBAL_RELATIVE_ALT:
            frame = mission.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT
        if cmd == mission.MAV_CMD_NAV_TAKEOFF and not takeoff:
            e = scenario.frame.enu_to_point(scenario.entry_enu_m)
            out.append(RawItem(it.seq, frame, mission.MAV_CMD_NAV_WAYPOINT, 0, 1, 0, 0, 0, 0,
                               int(round(e[0] * 1e7)), int(round(e[1] * 1e7)), round(float(e[2]), 2)))
            continue
        out.append(RawItem(it.seq, frame, cmd, it.current, it.autocontinue, it.param1, it.param2, it.param3,
                           it.param4, int(round(it.lat_deg * 1e7)), int(round(it.lon_deg * 1e7)), round(float(it.z_m), 2)))
    return out


def waypoints_from_items(scenario, items: Sequence[RawItem]) -> np.ndarray:
    """The NAV_WAYPOINTs (and a final hold's NAV_LOITER_UNLIM) from seq 2 up to the final RTL, in
    ENU [m] (for re-attaching)."""
    pts = []
    for it in items[2:]:
        if it.command == 20:
            break
        if it.command in (16, 17):
            pts.append(scenario.frame.point_to_enu(it.x / 1e7, it.y / 1e7, it.z))
    return np.array(pts, float).reshape(-1, 3)
