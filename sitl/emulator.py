"""An ArduPlane 4.x stand-in on the wire: :mod:`sitl.plane` behind MAVLink endpoints.

:class:`ArduPlaneEmulator` runs the point-mass plane and the ArduPlane-like
navigator of :mod:`sitl.plane` in simulated time and serves every given
pymavlink-style URL at once (``udpout:HOST:PORT``, ``udpin:HOST:PORT``,
``tcpin:HOST:PORT``) as system 1, component 1, the way ArduPlane SITL behaves
on the wire:

* HEARTBEAT (FIXED_WING, ARDUPILOTMEGA, custom mode in ArduPlane numbering,
  16 = INITIALISING during the first ``boot_s`` simulated seconds), the usual
  streams, SET_MESSAGE_INTERVAL / REQUEST_MESSAGE, AUTOPILOT_VERSION;
* the mission protocol as ArduPilot implements it: the vehicle asks with
  MISSION_REQUEST, item 0 is home, INT frames read back as their non-INT
  twins, re-requests and an upload timeout that keeps the old mission;
* COMMAND_LONG / COMMAND_INT with COMMAND_ACK, pre-arm checks, modes;
* fault injection (dropped / refused mission items, denied modes, silence,
  reboot) through methods of the emulator.

Time: physics and everything the aircraft does run in simulated time
(``speedup`` simulated seconds per real second, 50 Hz physics).  Stream
rates are simulated rates, capped at ``max_stream_hz`` in real time so that
a fast simulation does not flood the link; the heartbeat is sent at least
once a real second.  Link-level timers (mission re-request / timeout,
silence) are real seconds: they are about the link, not the aircraft.

One background thread does all of it (``select`` on the sockets, wake-ups for
physics and streams).  Public methods may be called from any thread.
"""

from __future__ import annotations

import asyncio
import dataclasses
import logging
import math
import random
import select
import socket
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from autonomy.scenario import Scenario
from sitl.plane import (
    MAV_CMD_DO_CHANGE_SPEED,
    MAV_CMD_DO_JUMP,
    MAV_CMD_NAV_LAST,
    MAV_CMD_NAV_LOITER_TIME,
    MAV_CMD_NAV_LOITER_TURNS,
    MAV_CMD_NAV_LOITER_UNLIM,
    MAV_CMD_NAV_RETURN_TO_LAUNCH,
    MAV_CMD_NAV_TAKEOFF,
    MAV_CMD_NAV_WAYPOINT,
    AutoNavigator,
    FlightMode,
    MissionState,
    NavItem,
    PlaneModel,
    PlaneState,
)

log = logging.getLogger(__name__)

M = mavlink2

# ArduPlane custom_mode numbers (FlightMode holds the ones the navigator flies).
MODE_CIRCLE = 1
MODE_INITIALISING = 16
MODE_NAMES = {
    0: "MANUAL", 1: "CIRCLE", 2: "STABILIZE", 3: "TRAINING", 4: "ACRO", 5: "FBWA", 6: "FBWB", 7: "CRUISE",
    8: "AUTOTUNE", 10: "AUTO", 11: "RTL", 12: "LOITER", 13: "TAKEOFF", 15: "GUIDED", 16: "INITIALISING",
}
# Reported mode -> the navigator mode that flies it (modes without their own
# behaviour in sitl.plane fly like the closest one).
_MODE_FLOWN_AS = {
    0: FlightMode.MANUAL, 1: FlightMode.LOITER, 2: FlightMode.FBWA, 3: FlightMode.FBWA, 4: FlightMode.FBWA,
    5: FlightMode.FBWA, 6: FlightMode.FBWA, 7: FlightMode.FBWA, 10: FlightMode.AUTO, 11: FlightMode.RTL,
    12: FlightMode.LOITER, 15: FlightMode.GUIDED,
}
_GUIDED_LIKE = {1, 10, 11, 12, 13, 15}

# ArduPilot's short command names in "Mission: N <name>".
_CMD_NAMES = {
    MAV_CMD_NAV_WAYPOINT: "WP", MAV_CMD_NAV_LOITER_UNLIM: "LoitUnlim", MAV_CMD_NAV_LOITER_TURNS: "LoitTurns",
    MAV_CMD_NAV_LOITER_TIME: "LoitTime", MAV_CMD_NAV_RETURN_TO_LAUNCH: "RTL", 21: "Land",
    MAV_CMD_NAV_TAKEOFF: "Takeoff", MAV_CMD_DO_JUMP: "Jump", MAV_CMD_DO_CHANGE_SPEED: "ChangeSpeed",
}

ARDUPLANE_VERSION = (4, 5, 7)
FORCE_ARM_MAGIC = 21196
# AP's GCS_MAVLINK::capabilities() for Plane (no FTP: nothing is served over it here).
CAPABILITIES = (
    M.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT
    | M.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
    | M.MAV_PROTOCOL_CAPABILITY_MISSION_INT
    | M.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
    | M.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
    | M.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_GLOBAL_INT
    | M.MAV_PROTOCOL_CAPABILITY_COMPASS_CALIBRATION
    | M.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    | M.MAV_PROTOCOL_CAPABILITY_MISSION_FENCE
    | M.MAV_PROTOCOL_CAPABILITY_MISSION_RALLY
)
_KNOWN_CMDS = frozenset(M.enums["MAV_CMD"].keys())
# Frames accepted in a mission item; stored as (relative_alt, read-back frame).
_FRAMES = {
    M.MAV_FRAME_GLOBAL: (False, M.MAV_FRAME_GLOBAL),
    M.MAV_FRAME_GLOBAL_INT: (False, M.MAV_FRAME_GLOBAL),
    M.MAV_FRAME_MISSION: (False, M.MAV_FRAME_GLOBAL),
    M.MAV_FRAME_GLOBAL_RELATIVE_ALT: (True, M.MAV_FRAME_GLOBAL_RELATIVE_ALT),
    M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT: (True, M.MAV_FRAME_GLOBAL_RELATIVE_ALT),
    # Terrain frames: flat terrain at home height here, so relative to home.
    M.MAV_FRAME_GLOBAL_TERRAIN_ALT: (True, M.MAV_FRAME_GLOBAL_TERRAIN_ALT),
    M.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT: (True, M.MAV_FRAME_GLOBAL_TERRAIN_ALT),
}

# SYS_STATUS sensor bits.
_S_GYRO, _S_ACCEL, _S_MAG, _S_BARO = 1, 2, 4, 8
_S_GPS = M.MAV_SYS_STATUS_SENSOR_GPS
_S_RC = M.MAV_SYS_STATUS_SENSOR_RC_RECEIVER
_S_AHRS = M.MAV_SYS_STATUS_AHRS
_S_PREARM = M.MAV_SYS_STATUS_PREARM_CHECK
_EKF_GOOD = 831  # attitude, velocities, positions, predicted positions: a healthy EKF3
_EKF_NO_GPS = M.EKF_ATTITUDE | M.EKF_VELOCITY_VERT | M.EKF_CONST_POS_MODE

# Default stream rates [Hz, simulated] (close to what MAVProxy asks ArduPlane SITL for).
DEFAULT_STREAMS_HZ = {
    M.MAVLINK_MSG_ID_ATTITUDE: 10.0,
    M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 5.0,
    M.MAVLINK_MSG_ID_VFR_HUD: 4.0,
    M.MAVLINK_MSG_ID_SYS_STATUS: 1.0,
    M.MAVLINK_MSG_ID_GPS_RAW_INT: 2.0,
    M.MAVLINK_MSG_ID_EKF_STATUS_REPORT: 1.0,
    M.MAVLINK_MSG_ID_NAV_CONTROLLER_OUTPUT: 2.0,
    M.MAVLINK_MSG_ID_MISSION_CURRENT: 1.0,
    M.MAVLINK_MSG_ID_SYSTEM_TIME: 1.0,
    M.MAVLINK_MSG_ID_HOME_POSITION: 0.2,
    M.MAVLINK_MSG_ID_WIND: 1.0,  # ArduPlane's estimate, in its EXTRA3 stream (ardupilotmega WIND, #168)
}

DEFAULT_PARAMS: dict[str, tuple[float, int]] = {
    "FORMAT_VERSION": (13.0, M.MAV_PARAM_TYPE_INT16),
    "SYSID_THISMAV": (1.0, M.MAV_PARAM_TYPE_INT16),
    "SYSID_MYGCS": (255.0, M.MAV_PARAM_TYPE_INT16),
    "Q_ENABLE": (0.0, M.MAV_PARAM_TYPE_INT8),
    "WP_RADIUS": (90.0, M.MAV_PARAM_TYPE_INT16),
    "WP_LOITER_RAD": (60.0, M.MAV_PARAM_TYPE_INT16),
    "RTL_RADIUS": (0.0, M.MAV_PARAM_TYPE_INT16),
    "RTL_AUTOLAND": (0.0, M.MAV_PARAM_TYPE_INT8),
    "ALT_HOLD_RTL": (10000.0, M.MAV_PARAM_TYPE_INT32),
    "TKOFF_ALT": (50.0, M.MAV_PARAM_TYPE_REAL32),
    "AIRSPEED_CRUISE": (22.0, M.MAV_PARAM_TYPE_REAL32),
    "AIRSPEED_MIN": (13.0, M.MAV_PARAM_TYPE_INT16),
    "AIRSPEED_MAX": (31.0, M.MAV_PARAM_TYPE_INT16),
    "ROLL_LIMIT_DEG": (45.0, M.MAV_PARAM_TYPE_REAL32),
    "NAVL1_PERIOD": (17.0, M.MAV_PARAM_TYPE_REAL32),
    "NAVL1_DAMPING": (0.75, M.MAV_PARAM_TYPE_REAL32),
    "MIS_TOTAL": (0.0, M.MAV_PARAM_TYPE_INT16),
    "MIS_RESTART": (0.0, M.MAV_PARAM_TYPE_INT8),
    "ARMING_CHECK": (1.0, M.MAV_PARAM_TYPE_INT32),
}


# ---------------------------------------------------------------------------
# Options and faults
# ---------------------------------------------------------------------------


@dataclass
class EmulatorOptions:
    """Behaviour knobs.  Times marked *sim* are simulated seconds, *real* are wall-clock seconds."""

    boot_s: float = 3.0  # sim: custom_mode 16 (INITIALISING) until then
    gps_fix_s: float = 5.0  # sim: GPS fix 6, home set, EKF healthy from then on
    heading_deg: float | None = None  # initial compass heading; None = the simulator's runway (away from the fence centroid)
    physics_hz: float = 50.0  # sim
    max_stream_hz: float = 50.0  # real: cap of any one stream
    mission_retry_s: float = 1.0  # real: re-request a missing item after this
    mission_timeout_s: float = 8.0  # real: give the upload up after this
    # ArduPilot's MissionItemProtocol truncates the stored mission to MISSION_COUNT's count and
    # writes every item as it arrives (replace or append): an upload cut off by a NACK, a timeout
    # or a lost link leaves a mission half new, half old.  True keeps the old mission until the
    # last item (PX4's transactional upload), for tests of a client written for that.
    atomic_upload: bool = False
    reboot_s: float = 1.0  # real: silent while "rebooting"
    # SYSID_THISMAV: the system id the autopilot sends from and answers to (ArduPilot ignores a
    # command or mission message addressed to another system id; 0 is broadcast).  Not always 1:
    # two aircraft on one radio network, or a vehicle configured so.
    sysid: int = 1
    max_mission_items: int = 724  # ArduPilot's limit with the default storage
    streams_hz: dict[int, float] = field(default_factory=lambda: dict(DEFAULT_STREAMS_HZ))


@dataclass
class Faults:
    """Faults injected into the emulator (see the ``ArduPlaneEmulator`` fault methods)."""

    drop_items: dict[int, int] = field(default_factory=dict)  # seq -> times to drop (-1 always)
    nack_items: dict[int, int] = field(default_factory=dict)  # seq -> MAV_MISSION_RESULT to answer
    denied_modes: set[int] = field(default_factory=set)
    denied_commands: set[int] = field(default_factory=set)  # MAV_CMD numbers answered MAV_RESULT_DENIED
    silent_until_real: float = 0.0
    ignore_item_requests: int = 0  # download item requests left unanswered (-1: all), as a congested link
    lose_upload_acks: int = 0  # final MISSION_ACKs of completed uploads lost on the way (-1: all)
    # Each MAVLink message lost with this probability, either way (a congested radio link: every
    # message, telemetry, mission protocol, commands and their acks alike), from a seeded stream.
    link_loss: float = 0.0
    link_loss_rng: random.Random = field(default_factory=lambda: random.Random(0))


class RawItem(NamedTuple):
    """A stored mission item as ArduPilot keeps it (read-back form)."""

    frame: int
    command: int
    autocontinue: int
    param1: float
    param2: float
    param3: float
    param4: float
    x: int  # lat * 1e7
    y: int  # lon * 1e7
    z: float  # m (frame-dependent)


class MissionItemError(ValueError):
    """An uploaded mission item ArduPilot would refuse; ``result`` is the MAV_MISSION_RESULT."""

    def __init__(self, result: int, text: str):
        super().__init__(text)
        self.result = result


# ---------------------------------------------------------------------------
# Links (pymavlink URL forms)
# ---------------------------------------------------------------------------


def _parser() -> M.MAVLink:
    mav = M.MAVLink(None, srcSystem=1, srcComponent=1)
    mav.robust_parsing = True
    return mav


def _split_hostport(url: str, rest: str) -> tuple[str, int]:
    host, sep, port = rest.rpartition(":")
    if not sep or not port.isdigit():
        raise ValueError(f"bad MAVLink URL {url!r}: expected HOST:PORT after the scheme")
    return host or "0.0.0.0", int(port)


class _Peer:
    """One remote end: its parser and where to send to."""

    __slots__ = ("parser", "addr", "sock")

    def __init__(self, sock: socket.socket, addr):
        self.parser = _parser()
        self.sock = sock
        self.addr = addr


class _Link:
    """A served URL; ``mav`` packs outgoing messages (own sequence numbers)."""

    sysid = 1  # the autopilot's system id (EmulatorOptions.sysid, set by set_sysid)

    def __init__(self, url: str):
        self.url = url
        self.mav = M.MAVLink(None, srcSystem=self.sysid, srcComponent=1)
        self.tx_bytes = 0

    def set_sysid(self, sysid: int) -> None:
        self.sysid = int(sysid)
        self.reset_seq()

    def pack(self, msg) -> bytes:
        buf = msg.pack(self.mav)
        self.mav.seq = (self.mav.seq + 1) % 256
        return buf

    def reset_seq(self) -> None:
        self.mav = M.MAVLink(None, srcSystem=self.sysid, srcComponent=1)


class _UdpOut(_Link):
    def __init__(self, url: str, host: str, port: int):
        super().__init__(url)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setblocking(False)
        self.sock.connect((host, port))
        self.peer = _Peer(self.sock, None)
        self.port = self.sock.getsockname()[1]

    def sockets(self):
        return [self.sock]

    def readable(self, sock) -> list:
        out = []
        while True:
            try:
                data = sock.recv(65535)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:  # ICMP port unreachable while nobody listens yet
                break
            out.append((self.peer, data))
        return out

    def send(self, buf: bytes, peer=None) -> None:
        try:
            self.sock.send(buf)
            self.tx_bytes += len(buf)
        except OSError:
            pass

    def close(self):
        self.sock.close()


class _UdpIn(_Link):
    """Bound UDP socket; answers every address it has heard from (pymavlink answers the last one)."""

    def __init__(self, url: str, host: str, port: int):
        super().__init__(url)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.sock.bind((host, port))
        self.sock.setblocking(False)
        self.port = self.sock.getsockname()[1]
        self.peers: dict = {}

    def sockets(self):
        return [self.sock]

    def readable(self, sock) -> list:
        out = []
        while True:
            try:
                data, addr = sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:
                break
            peer = self.peers.get(addr)
            if peer is None:
                peer = self.peers[addr] = _Peer(self.sock, addr)
            out.append((peer, data))
        return out

    def send(self, buf: bytes, peer=None) -> None:
        targets = [peer] if peer is not None else list(self.peers.values())
        for p in targets:
            try:
                self.sock.sendto(buf, p.addr)
                self.tx_bytes += len(buf)
            except OSError:
                pass

    def close(self):
        self.sock.close()


class _TcpIn(_Link):
    """Listening TCP socket, any number of clients (as SITL's SERIALn ports)."""

    def __init__(self, url: str, host: str, port: int):
        super().__init__(url)
        self.lsock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self.lsock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.lsock.bind((host, port))
        self.lsock.listen(4)
        self.lsock.setblocking(False)
        self.port = self.lsock.getsockname()[1]
        self.clients: dict[socket.socket, _Peer] = {}

    def sockets(self):
        return [self.lsock, *self.clients]

    def readable(self, sock) -> list:
        if sock is self.lsock:
            try:
                c, addr = self.lsock.accept()
            except OSError:
                return []
            c.setblocking(False)
            c.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            self.clients[c] = _Peer(c, addr)
            return []
        peer = self.clients.get(sock)
        if peer is None:
            return []
        try:
            data = sock.recv(65535)
        except (BlockingIOError, InterruptedError):
            return []
        except OSError:
            data = b""
        if not data:
            self._drop(sock)
            return []
        return [(peer, data)]

    def _drop(self, sock):
        self.clients.pop(sock, None)
        try:
            sock.close()
        except OSError:
            pass

    def send(self, buf: bytes, peer=None) -> None:
        targets = [peer] if peer is not None else list(self.clients.values())
        for p in targets:
            try:
                p.sock.sendall(buf)  # small messages; a full buffer means a dead client
                self.tx_bytes += len(buf)
            except (BlockingIOError, OSError):
                self._drop(p.sock)

    def close(self):
        for c in list(self.clients):
            self._drop(c)
        self.lsock.close()


def open_link(url: str) -> _Link:
    """Open one pymavlink-style URL: ``udpout:HOST:PORT``, ``udpin:HOST:PORT`` (``udp:`` too), ``tcpin:HOST:PORT``."""
    from daemon.config import EMULATOR_URL_SCHEMES, pymavlink_url_problem

    problem = pymavlink_url_problem(url, EMULATOR_URL_SCHEMES)
    if problem:
        raise ValueError(problem)
    scheme, sep, rest = url.partition(":")
    host, port = _split_hostport(url, rest)
    scheme = scheme.lower()
    if scheme == "udpout":
        return _UdpOut(url, host, port)
    if scheme in ("udpin", "udp"):
        return _UdpIn(url, host, port)
    if scheme == "tcpin":
        return _TcpIn(url, host, port)
    raise ValueError(f"unsupported MAVLink URL scheme {scheme!r} in {url!r} (udpout:, udpin:, tcpin:)")


# ---------------------------------------------------------------------------
# Mission upload state
# ---------------------------------------------------------------------------


@dataclass
class _Upload:
    link: _Link
    peer: _Peer
    sysid: int
    compid: int
    start: int
    end: int  # inclusive
    count: int  # new mission length (full upload) or the old length (partial)
    partial: bool
    items: list = field(default_factory=list)
    next_seq: int = 0
    last_rx_real: float = 0.0
    last_req_real: float = 0.0


# ---------------------------------------------------------------------------
# The emulator
# ---------------------------------------------------------------------------


def _now_real() -> float:
    return time.monotonic()


class ArduPlaneEmulator:
    """ArduPlane 4.x on the wire, flown by :mod:`sitl.plane` (see the module docstring).

    Use as a context manager (``with``, or ``async with``), or ``start()`` /
    ``stop()``.  ``urls`` are pymavlink forms; ``ports`` gives the bound local
    port of each link after start (useful with port 0).
    """

    def __init__(
        self,
        scenario: Scenario,
        urls: Sequence[str],
        *,
        speedup: float = 1.0,
        options: EmulatorOptions | None = None,
        faults: Faults | None = None,
    ):
        if not urls:
            raise ValueError("need at least one MAVLink URL")
        if not speedup > 0.0:
            raise ValueError(f"speedup must be > 0, got {speedup}")
        self.scenario = scenario
        self.urls = list(urls)
        self.speedup = float(speedup)
        self.options = options or EmulatorOptions()
        self.faults = faults or Faults()
        self._lock = threading.RLock()
        self._links: list[_Link] = []
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._wake_r, self._wake_w = socket.socketpair()
        self._wake_r.setblocking(False)
        self._wake_w.setblocking(False)
        self.error: BaseException | None = None
        self.params = {k: list(v) for k, v in DEFAULT_PARAMS.items()}
        self.params["AIRSPEED_CRUISE"][0] = scenario.uav.cruise_speed_mps
        self.params["ROLL_LIMIT_DEG"][0] = scenario.uav.max_roll_deg
        self.params["NAVL1_PERIOD"][0] = scenario.uav.l1_period_s
        self.params["NAVL1_DAMPING"][0] = scenario.uav.l1_damping
        self._home_lat, self._home_lon = scenario.home_lat_deg, scenario.home_lon_deg
        self._home_alt = scenario.home_alt_amsl_m
        self._mission: list[RawItem] = [self._home_item()]
        self._nav_stale = False  # storage written item by item (an upload under way): the navigator reloads it
        self._reboot_until_real = 0.0
        self._last_ack: tuple | None = None  # (peer, sysid, compid, last seq, mission_type) of the last upload
        self.received: list[str] = []  # names of messages received (tests / debugging)
        self._boot()

    # -- lifecycle --------------------------------------------------------------

    def _boot(self) -> None:
        """Power-on state: on the ground at home, disarmed, initialising; the stored mission kept."""
        sc = self.scenario
        opts = self.options
        self.model = PlaneModel(sc.uav, sc.wind)
        self.nav = AutoNavigator(
            sc.uav,
            wp_radius_m=self.params["WP_RADIUS"][0],
            loiter_radius_m=self.params["WP_LOITER_RAD"][0],
            rtl_altitude_m=self.params["ALT_HOLD_RTL"][0] / 100.0 if self.params["ALT_HOLD_RTL"][0] >= 0 else -1.0,
        )
        if opts.heading_deg is not None:
            yaw = math.pi / 2 - math.radians(opts.heading_deg)
        else:
            # The simulator's runway (sitl.truth.runway_heading_rad): the in-process flight and the
            # emulated one take off the same way, clear of the buildings.
            from sitl.truth import runway_heading_rad

            yaw = runway_heading_rad(sc)
        self.state: PlaneState = self.model.state_on_ground((0.0, 0.0, 0.0), yaw, armed=False)
        self.nav.set_mission(self._nav_items(self._mission))
        self._sim_t = 0.0
        self._real_anchor = _now_real()
        self._sim_anchor = 0.0
        self._announced_ready = False
        self._announced_gps = False
        self._mode_alias: int | None = None
        self._upload: _Upload | None = None
        self._stream_next: dict[int, float] = {}
        self._hb_next = 0.0
        self._yaw_rate = 0.0
        self._boot_text_pending = True
        self._geo_cache: tuple | None = None
        self._unix_at_boot = time.time()
        self.reached: list[int] = []
        for link in self._links:
            link.reset_seq()

    def start(self) -> "ArduPlaneEmulator":
        """Open every link and start the background thread; returns self."""
        if self._thread is not None:
            raise RuntimeError("emulator already started")
        try:
            for url in self.urls:
                self._links.append(open_link(url))
                self._links[-1].set_sysid(self.options.sysid)
        except Exception:
            self._close_links()
            raise
        with self._lock:
            self._real_anchor = _now_real()
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="arduplane-emulator", daemon=True)
        self._thread.start()
        return self

    def stop(self, timeout_s: float = 5.0) -> None:
        """Stop the thread and close every socket (idempotent)."""
        self._stop.set()
        self._wake()
        if self._thread is not None:
            self._thread.join(timeout_s)
            self._thread = None
        self._close_links()

    def _close_links(self):
        for link in self._links:
            try:
                link.close()
            except OSError:
                pass
        self._links = []

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    @property
    def ports(self) -> list[int]:
        """Local port of every link, in URL order."""
        return [link.port for link in self._links]

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.stop()

    async def __aenter__(self):
        await asyncio.to_thread(self.start)
        return self

    async def __aexit__(self, *exc):
        await asyncio.to_thread(self.stop)

    # -- public state (thread-safe snapshots) -----------------------------------

    @property
    def sim_time_s(self) -> float:
        with self._lock:
            return self._sim_t

    @property
    def armed(self) -> bool:
        with self._lock:
            return self.state.armed

    @property
    def custom_mode(self) -> int:
        with self._lock:
            return self._custom_mode()

    @property
    def current_index(self) -> int:
        with self._lock:
            return self.nav.current_index

    def mission_items(self) -> list[RawItem]:
        """The stored mission as it reads back (item 0 = home)."""
        with self._lock:
            return list(self._mission)

    def target_enu_m(self) -> np.ndarray:
        """Where the aircraft is flying to now (ENU m)."""
        with self._lock:
            return self.nav.target_enu_m

    # -- fault injection ----------------------------------------------------------

    def drop_mission_item(self, seq: int, times: int = 1) -> None:
        """Lose the uploaded item ``seq`` ``times`` times (-1: every time) as a lossy link would."""
        with self._lock:
            self.faults.drop_items[int(seq)] = int(times)

    def lose_messages(self, probability: float, seed: int = 0) -> None:
        """Lose every MAVLink message, incoming and outgoing, with ``probability`` (0 .. 1), each
        draw from a stream seeded with ``seed``: a congested link, the loss spread over the
        mission protocol, the commands, their acks and the telemetry alike."""
        if not 0.0 <= probability <= 1.0:
            raise ValueError(f"message loss probability must be within 0 .. 1, got {probability}")
        with self._lock:
            self.faults.link_loss = float(probability)
            self.faults.link_loss_rng = random.Random(seed)

    def _lost(self) -> bool:
        """Whether the message being sent or received is lost (Faults.link_loss); under the lock."""
        f = self.faults
        return f.link_loss > 0.0 and f.link_loss_rng.random() < f.link_loss

    def lose_upload_acks(self, times: int = 1) -> None:
        """Lose the final MISSION_ACK of the next ``times`` completed uploads (-1: every one): the
        mission is stored and flown, the client never hears so."""
        with self._lock:
            self.faults.lose_upload_acks = int(times)

    def nack_mission_item(self, seq: int, result: int = M.MAV_MISSION_ERROR) -> None:
        """Refuse the uploaded item ``seq`` with MISSION_ACK ``result`` (the upload ends; what was written before it stays, see ``atomic_upload``)."""
        with self._lock:
            self.faults.nack_items[int(seq)] = int(result)

    def deny_command(self, command: int) -> None:
        """Answer COMMAND_LONG / COMMAND_INT ``command`` (MAV_CMD number) with MAV_RESULT_DENIED."""
        with self._lock:
            self.faults.denied_commands.add(int(command))

    def deny_mode(self, mode: int) -> None:
        """Refuse changes to ``mode`` (custom_mode number) with MAV_RESULT_FAILED."""
        with self._lock:
            self.faults.denied_modes.add(int(mode))

    def pilot_mode(self, mode: int) -> bool:
        """The pilot's mode switch (RC): the mode changes as a ground station's command would change it."""
        with self._lock:
            return self._set_mode(int(mode))

    def turn_on_ground(self, heading_deg: float) -> None:
        """The ground crew turns the disarmed aircraft onto another runway heading [deg, compass]."""
        with self._lock:
            if self.state.armed or not self.state.on_ground:
                raise RuntimeError("turn_on_ground: only a disarmed aircraft on the ground")
            yaw = math.pi / 2 - math.radians(float(heading_deg))
            self.state = self.model.state_on_ground(self.state.pos_enu_m, yaw, armed=False, t_s=self.state.t_s)

    def go_silent(self, duration_s: float) -> None:
        """Send nothing and ignore every input for ``duration_s`` real seconds (the aircraft flies on)."""
        with self._lock:
            self.faults.silent_until_real = max(self.faults.silent_until_real, _now_real() + float(duration_s))
        self._wake()

    def reboot(self, lose_mission: bool = False) -> None:
        """Reboot now: silent for ``options.reboot_s``, then state reset, initialising again; the
        mission kept, as ArduPilot keeps it in storage (``lose_mission``: erased, home only: a
        storage fault, a firmware update that reformats it)."""
        with self._lock:
            if lose_mission:
                self._store_items([self._home_item()])
            self._do_reboot()
        self._wake()

    def other_gcs_upload(self, items) -> None:
        """Another ground station uploads ``items`` (MISSION_ITEM_INT fields: seq, frame, command,
        current, autocontinue, param1-4, x, y, z), completed: stored and flown, as on its final ACK."""
        msgs = [M.MAVLink_mission_item_int_message(1, 1, i.seq, i.frame, i.command, i.current, i.autocontinue,
                                                   i.param1, i.param2, i.param3, i.param4, i.x, i.y, i.z, 0)
                for i in items]
        with self._lock:
            new = [self._convert_item(m, True) for m in msgs]
            new[0] = self._home_item()
            self._set_mission(new)

    def stall_downloads(self, requests: int = -1) -> None:
        """Leave the next ``requests`` download item requests unanswered (-1: every one until cleared)."""
        with self._lock:
            self.faults.ignore_item_requests = int(requests)

    def clear_faults(self) -> None:
        with self._lock:
            self.faults = Faults()

    def _do_reboot(self) -> None:
        self._boot()
        # The autopilot is off until then: silent, and its clock (from boot) does not run.
        self._reboot_until_real = _now_real() + self.options.reboot_s
        self.faults.silent_until_real = max(self.faults.silent_until_real, self._reboot_until_real)

    @property
    def silent(self) -> bool:
        return _now_real() < self.faults.silent_until_real

    # -- thread ------------------------------------------------------------------

    def _wake(self):
        try:
            self._wake_w.send(b"x")
        except OSError:
            pass

    def _run(self) -> None:
        try:
            self._loop()
        except BaseException as exc:  # a crash must not hang the tests: record it and stop
            self.error = exc
            log.exception("emulator thread crashed")

    def _loop(self) -> None:
        dt_sim = 1.0 / self.options.physics_hz
        # Physics tick in real time: at least every 5 ms (batched steps at high speedups).
        tick_real = max(dt_sim / self.speedup, 0.005)
        next_tick = _now_real()
        while not self._stop.is_set():
            now = _now_real()
            with self._lock:
                due = min(next_tick, self._next_stream_due(now), self._upload_due())
            timeout = max(0.0, due - now)
            socks = [self._wake_r]
            for link in self._links:
                socks.extend(link.sockets())
            try:
                ready, _, _ = select.select(socks, [], [], min(timeout, 0.25))
            except (OSError, ValueError):
                ready = []
            if self._wake_r in ready:
                try:
                    while self._wake_r.recv(4096):
                        pass
                except (BlockingIOError, OSError):
                    pass
            incoming = []
            for sock in ready:
                if sock is self._wake_r:
                    continue
                for link in self._links:
                    if sock in link.sockets():
                        for peer, data in link.readable(sock):
                            incoming.append((link, peer, data))
                        break
            with self._lock:
                silent = self.silent
                for link, peer, data in incoming:
                    try:
                        msgs = peer.parser.parse_buffer(data)
                    except Exception:  # robust parsing: a bad packet is not our crash
                        continue
                    if silent or not msgs:
                        continue
                    for msg in msgs:
                        if msg.get_type() == "BAD_DATA" or self._lost():
                            continue
                        self._handle(link, peer, msg)
                now = _now_real()
                if now >= next_tick:
                    self._physics(now, dt_sim)
                    next_tick = now + tick_real
                self._upload_timers(now)
                self._streams(now)

    # -- time and physics --------------------------------------------------------

    def _physics(self, now: float, dt: float) -> None:
        if now < self._reboot_until_real:
            self._real_anchor, self._sim_anchor = now, self._sim_t
            return
        target = self._sim_anchor + (now - self._real_anchor) * self.speedup
        steps = 0
        while self._sim_t + dt <= target + 1e-9:
            if steps >= 200:  # far behind (a stall): let simulated time slip instead of spiralling
                self._sim_anchor, self._real_anchor = self._sim_t, now
                break
            self._step(dt)
            steps += 1
        self._boot_progress()

    def _step(self, dt: float) -> None:
        if self._nav_stale and self._upload is None:
            # An upload ended without its last item (refused, timed out): the navigator flies
            # what storage holds now, half new, half old.  (While one runs it flies its copy:
            # converting the list at every physics step made a 50-item upload 2.5 ms slower.)
            self._nav_stale = False
            self.nav.set_mission(self._nav_items(self._mission))
        st = self.state
        cmd = self.nav.update(st, dt)
        new = self.model.step(st, cmd, dt)
        dpsi = (new.heading_rad - st.heading_rad + math.pi) % (2 * math.pi) - math.pi
        self._yaw_rate = -dpsi / dt  # compass rate: clockwise positive
        self.state = new
        self._sim_t = new.t_s
        for ev in self.nav.drain_events():
            self._nav_event(ev)

    def _initialised(self) -> bool:
        return self._sim_t >= self.options.boot_s

    def _gps_ok(self) -> bool:
        return self._sim_t >= self.options.gps_fix_s

    def _boot_progress(self) -> None:
        if self.silent:
            return
        if self._boot_text_pending:
            self._boot_text_pending = False
            v = ARDUPLANE_VERSION
            self._text(f"ArduPlane V{v[0]}.{v[1]}.{v[2]} (emulated)", M.MAV_SEVERITY_INFO)
        if not self._announced_ready and self._initialised():
            self._announced_ready = True
            self._text("ArduPilot Ready", M.MAV_SEVERITY_INFO)
        if not self._announced_gps and self._gps_ok():
            self._announced_gps = True
            self._text("EKF3 IMU0 is using GPS", M.MAV_SEVERITY_INFO)
            self._broadcast(self._msg_home_position())

    def _nav_event(self, ev) -> None:
        if ev.kind == "started":
            item = self.nav.active_item
            name = _CMD_NAMES.get(item.command, str(item.command)) if item is not None else "?"
            self._text(f"Mission: {ev.index} {name}")
            self._broadcast(self._msg_mission_current())
        elif ev.kind == "reached":
            self.reached.append(ev.index)
            self._broadcast(M.MAVLink_mission_item_reached_message(ev.index))
        elif ev.kind == "text":
            if ev.text:
                self._text(ev.text)
        elif ev.kind == "mode":
            if self._mode_alias is not None and _MODE_FLOWN_AS.get(self._mode_alias) != FlightMode(ev.index):
                self._mode_alias = None
            self._hb_next = 0.0  # ArduPilot sends a heartbeat soon after a mode change

    # -- output helpers ---------------------------------------------------------

    def _broadcast(self, msg) -> None:
        if self.silent:
            return
        for link in self._links:
            if not self._lost():
                link.send(link.pack(msg))

    def _reply(self, link: _Link, peer: _Peer, msg) -> None:
        if self.silent or self._lost():
            return
        link.send(link.pack(msg), peer)

    def _text(self, text: str, severity: int = M.MAV_SEVERITY_INFO) -> None:
        self._broadcast(M.MAVLink_statustext_message(severity, text[:50].encode(), 0, 0))

    def _custom_mode(self) -> int:
        if not self._initialised():
            return MODE_INITIALISING
        if self._mode_alias is not None and _MODE_FLOWN_AS.get(self._mode_alias) == self.nav.mode:
            return self._mode_alias
        return int(self.nav.mode)

    def _geo(self):
        """(lat_deg, lon_deg, alt_above_home_m) of the aircraft, cached per simulated instant."""
        st = self.state
        if self._geo_cache is None or self._geo_cache[0] != st.t_s:
            lat, lon, alt = self.scenario.frame.enu_to_point(st.pos_enu_m)
            self._geo_cache = (st.t_s, lat, lon, alt)
        return self._geo_cache[1:]

    def _boot_ms(self) -> int:
        return int(self._sim_t * 1000.0) & 0xFFFFFFFF

    def _home_item(self) -> RawItem:
        return RawItem(M.MAV_FRAME_GLOBAL, MAV_CMD_NAV_WAYPOINT, 1, 0.0, 0.0, 0.0, 0.0,
                       int(round(self._home_lat * 1e7)), int(round(self._home_lon * 1e7)), float(self._home_alt))

    # -- message builders ---------------------------------------------------------

    def _msg_heartbeat(self):
        mode = self._custom_mode()
        base = M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | M.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED
        if mode in _GUIDED_LIKE:
            base |= M.MAV_MODE_FLAG_GUIDED_ENABLED | M.MAV_MODE_FLAG_STABILIZE_ENABLED
        elif mode != 0 and mode != MODE_INITIALISING:
            base |= M.MAV_MODE_FLAG_STABILIZE_ENABLED
        if self.state.armed:
            base |= M.MAV_MODE_FLAG_SAFETY_ARMED
        if mode == MODE_INITIALISING:
            status = M.MAV_STATE_CALIBRATING
        elif self.state.armed:
            status = M.MAV_STATE_ACTIVE
        else:
            status = M.MAV_STATE_STANDBY
        return M.MAVLink_heartbeat_message(M.MAV_TYPE_FIXED_WING, M.MAV_AUTOPILOT_ARDUPILOTMEGA, base, mode, status, 3)

    def _prearm_ok(self) -> bool:
        return self._initialised() and self._gps_ok()

    def _msg_sys_status(self):
        present = _S_GYRO | _S_ACCEL | _S_MAG | _S_BARO | _S_GPS | _S_RC | _S_AHRS | _S_PREARM
        health = _S_GYRO | _S_ACCEL | _S_MAG | _S_BARO | _S_RC
        if self._initialised():
            health |= _S_AHRS
        if self._gps_ok():
            health |= _S_GPS
        if self._prearm_ok():
            health |= _S_PREARM
        return M.MAVLink_sys_status_message(present, present, health, 250, 12600, 500, 95, 0, 0, 0, 0, 0, 0)

    def _msg_global_position_int(self):
        st = self.state
        if not self._gps_ok():
            return M.MAVLink_global_position_int_message(self._boot_ms(), 0, 0, 0, 0, 0, 0, 0, 65535)
        lat, lon, alt = self._geo()
        v = st.vel_enu_mps
        hdg = int(round(math.degrees(math.pi / 2 - st.heading_rad) % 360.0 * 100)) % 36000
        return M.MAVLink_global_position_int_message(
            self._boot_ms(), int(round(lat * 1e7)), int(round(lon * 1e7)), int(round((self._home_alt + alt) * 1000)),
            int(round(alt * 1000)), int(round(v[1] * 100)), int(round(v[0] * 100)), int(round(-v[2] * 100)), hdg)

    def _msg_attitude(self):
        st = self.state
        yaw = (math.pi / 2 - st.heading_rad + math.pi) % (2 * math.pi) - math.pi
        return M.MAVLink_attitude_message(self._boot_ms(), st.roll_rad, st.flight_path_angle_rad, yaw, 0.0, 0.0,
                                          self._yaw_rate)

    def _msg_vfr_hud(self):
        st = self.state
        hdg = int(round(math.degrees(math.pi / 2 - st.heading_rad))) % 360
        thr = 0 if not st.armed else int(_clamp(40 + 10 * st.climb_rate_mps, 0, 100))
        alt = self._home_alt + float(st.pos_enu_m[2])
        return M.MAVLink_vfr_hud_message(st.airspeed_mps, st.groundspeed_mps, hdg, thr, alt, st.climb_rate_mps)

    def _msg_wind(self):
        # ArduPilot: direction the wind comes from [deg], horizontal speed, vertical (NED z) speed;
        # the emulator's "estimate" is the scenario's steady wind itself.
        w = self.scenario.wind
        return M.MAVLink_wind_message(float(w.from_deg) % 360.0, float(w.speed_mps), 0.0)

    def _msg_gps_raw_int(self):
        st = self.state
        t_us = int((self._unix_at_boot + self._sim_t) * 1e6)
        if not self._gps_ok():
            return M.MAVLink_gps_raw_int_message(t_us, M.GPS_FIX_TYPE_NO_FIX, 0, 0, 0, 65535, 65535, 0, 65535, 0)
        lat, lon, alt = self._geo()
        cog = int(round(math.degrees(math.pi / 2 - st.course_rad) % 360.0 * 100)) % 36000
        return M.MAVLink_gps_raw_int_message(
            t_us, M.GPS_FIX_TYPE_RTK_FIXED, int(round(lat * 1e7)), int(round(lon * 1e7)),
            int(round((self._home_alt + alt) * 1000)), 121, 200, int(round(st.groundspeed_mps * 100)), cog, 10)

    def _msg_ekf_status_report(self):
        flags = _EKF_GOOD if self._gps_ok() else _EKF_NO_GPS
        return M.MAVLink_ekf_status_report_message(flags, 0.02, 0.01, 0.01, 0.02, 0.0, 0.0)

    def _msg_nav_controller_output(self):
        o = self.nav.nav_output
        return M.MAVLink_nav_controller_output_message(
            o.nav_roll_deg, o.nav_pitch_deg, int(round(o.nav_bearing_deg)), int(round(o.target_bearing_deg)),
            int(min(round(o.wp_dist_m), 65535)), o.alt_error_m, o.aspd_error_mps, o.xtrack_error_m)

    def _msg_home_position(self):
        if not self._gps_ok():
            return None
        return M.MAVLink_home_position_message(
            int(round(self._home_lat * 1e7)), int(round(self._home_lon * 1e7)), int(round(self._home_alt * 1000)),
            0.0, 0.0, 0.0, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, int((self._unix_at_boot + self._sim_t) * 1e6))

    def _msg_system_time(self):
        return M.MAVLink_system_time_message(int((self._unix_at_boot + self._sim_t) * 1e6), self._boot_ms())

    def _msg_mission_current(self):
        nav = self.nav
        total = len(self._mission) - 1
        if total <= 0:
            state = M.MISSION_STATE_NO_MISSION
        elif nav.mission_state == MissionState.RUNNING and nav.mode == FlightMode.AUTO:
            state = M.MISSION_STATE_ACTIVE
        elif nav.mission_state == MissionState.COMPLETE:
            state = M.MISSION_STATE_COMPLETE
        elif nav.current_index <= 1 and nav.active_item is None:
            state = M.MISSION_STATE_NOT_STARTED
        else:
            state = M.MISSION_STATE_PAUSED
        return M.MAVLink_mission_current_message(
            nav.current_index, total, state, 1 if nav.mode == FlightMode.AUTO and self._initialised() else 0)

    def _msg_autopilot_version(self):
        v = ARDUPLANE_VERSION
        sw = (v[0] << 24) | (v[1] << 16) | (v[2] << 8) | M.FIRMWARE_VERSION_TYPE_OFFICIAL
        return M.MAVLink_autopilot_version_message(
            CAPABILITIES, sw, sw, 0, 0, b"\0" * 8, b"\0" * 8, b"\0" * 8, 0x1209, 0x5740, 0x0123456789ABCDEF)

    _BUILDERS = {
        M.MAVLINK_MSG_ID_HEARTBEAT: _msg_heartbeat,
        M.MAVLINK_MSG_ID_SYS_STATUS: _msg_sys_status,
        M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: _msg_global_position_int,
        M.MAVLINK_MSG_ID_ATTITUDE: _msg_attitude,
        M.MAVLINK_MSG_ID_VFR_HUD: _msg_vfr_hud,
        M.MAVLINK_MSG_ID_GPS_RAW_INT: _msg_gps_raw_int,
        M.MAVLINK_MSG_ID_EKF_STATUS_REPORT: _msg_ekf_status_report,
        M.MAVLINK_MSG_ID_NAV_CONTROLLER_OUTPUT: _msg_nav_controller_output,
        M.MAVLINK_MSG_ID_HOME_POSITION: _msg_home_position,
        M.MAVLINK_MSG_ID_SYSTEM_TIME: _msg_system_time,
        M.MAVLINK_MSG_ID_MISSION_CURRENT: _msg_mission_current,
        M.MAVLINK_MSG_ID_AUTOPILOT_VERSION: _msg_autopilot_version,
        M.MAVLINK_MSG_ID_WIND: _msg_wind,
    }

    # -- streams --------------------------------------------------------------------

    def _stream_period_real(self, hz: float) -> float:
        return max(1.0 / (hz * self.speedup), 1.0 / self.options.max_stream_hz)

    def _next_stream_due(self, now: float) -> float:
        due = self._hb_next
        for t in self._stream_next.values():
            if t < due:
                due = t
        if not self._stream_next and self.options.streams_hz:
            due = now
        if self.silent:
            due = max(min(due, self.faults.silent_until_real), now + 0.001)
        return due

    def _streams(self, now: float) -> None:
        if self.silent:
            return
        if now >= self._hb_next:
            self._broadcast(self._msg_heartbeat())
            self._hb_next = now + min(1.0, max(1.0 / self.speedup, 0.02))
        nxt = self._stream_next
        for msgid, hz in self.options.streams_hz.items():
            if hz <= 0:
                continue
            t = nxt.get(msgid)
            if t is None or now >= t:
                msg = self._BUILDERS[msgid](self)
                if msg is not None:
                    self._broadcast(msg)
                period = self._stream_period_real(hz)
                # Keep the cadence without bursts after a stall.
                nxt[msgid] = now + period if t is None or now - t > period else t + period
        for msgid in [m for m in nxt if self.options.streams_hz.get(m, 0.0) <= 0]:
            del nxt[msgid]

    # -- incoming ---------------------------------------------------------------------

    def _handle(self, link: _Link, peer: _Peer, msg) -> None:
        name = msg.get_type()
        self.received.append(name)
        if len(self.received) > 2000:
            del self.received[:1000]
        # Only messages for us (or broadcast) matter.
        tgt = getattr(msg, "target_system", 0)
        if tgt not in (0, self.options.sysid):
            return
        h = self._HANDLERS.get(name)
        if h is not None:
            h(self, link, peer, msg)

    def _cmd_ack(self, link, peer, msg, command: int, result: int) -> None:
        self._reply(link, peer, M.MAVLink_command_ack_message(command, result, 0, 0, msg.get_srcSystem(),
                                                              msg.get_srcComponent()))

    def _on_command_long(self, link, peer, msg) -> None:
        p = [msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7]
        frame = M.MAV_FRAME_GLOBAL  # COMMAND_LONG locations: AMSL unless the command says otherwise
        self._command(link, peer, msg, msg.command, p, frame, is_int=False)

    def _on_command_int(self, link, peer, msg) -> None:
        p = [msg.param1, msg.param2, msg.param3, msg.param4, msg.x / 1e7, msg.y / 1e7, msg.z]
        self._command(link, peer, msg, msg.command, p, msg.frame, is_int=True)

    def _command(self, link, peer, msg, command: int, p: list, frame: int, is_int: bool) -> None:
        fn = self._COMMANDS.get(command)
        if command in self.faults.denied_commands:
            result = M.MAV_RESULT_DENIED
        elif fn is None:
            result = M.MAV_RESULT_UNSUPPORTED
        else:
            result = fn(self, link, peer, msg, p, frame)
        if result is not None:
            self._cmd_ack(link, peer, msg, command, result)

    # commands: each returns a MAV_RESULT (or None when it answered itself)

    def _c_arm(self, link, peer, msg, p, frame):
        force = int(round(p[1])) == FORCE_ARM_MAGIC
        if p[0] >= 0.5:
            if self.state.armed:
                return M.MAV_RESULT_ACCEPTED
            if not self._initialised():
                self._text("PreArm: Waiting for INS/AHRS to initialise", M.MAV_SEVERITY_CRITICAL)
                return M.MAV_RESULT_FAILED
            if not force and not self._gps_ok():
                self._text("PreArm: GPS 1: Bad fix", M.MAV_SEVERITY_CRITICAL)
                return M.MAV_RESULT_FAILED
            self.state = dataclasses.replace(self.state, armed=True)
            self._text("Throttle armed", M.MAV_SEVERITY_INFO)
            self._hb_next = 0.0
            return M.MAV_RESULT_ACCEPTED
        if not self.state.armed:
            return M.MAV_RESULT_ACCEPTED
        if not self.state.on_ground and not force:
            self._text("Disarm: flying (use force)", M.MAV_SEVERITY_WARNING)
            return M.MAV_RESULT_FAILED
        self.state = dataclasses.replace(self.state, armed=False)
        self._text("Throttle disarmed", M.MAV_SEVERITY_INFO)
        self._hb_next = 0.0
        return M.MAV_RESULT_ACCEPTED

    def _set_mode(self, mode: int) -> bool:
        """ArduPlane set_mode: False when refused (initialising, unknown mode, denied by a fault)."""
        mode = int(mode)
        if not self._initialised() or mode not in _MODE_FLOWN_AS:
            self._text(f"Mode change to {MODE_NAMES.get(mode, mode)} failed", M.MAV_SEVERITY_WARNING)
            return False
        if mode in self.faults.denied_modes:
            self._text(f"Mode change to {MODE_NAMES.get(mode, mode)} failed: denied", M.MAV_SEVERITY_WARNING)
            return False
        flown = _MODE_FLOWN_AS[mode]
        self._mode_alias = mode if int(flown) != mode else None
        self.nav.set_mode(flown)
        # ArduPlane enters the mode at once: run the entry (and the first item's start) now.
        self._hb_next = 0.0
        return True

    def _c_do_set_mode(self, link, peer, msg, p, frame):
        if not int(p[0]) & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return M.MAV_RESULT_UNSUPPORTED
        return M.MAV_RESULT_ACCEPTED if self._set_mode(int(p[1])) else M.MAV_RESULT_FAILED

    def _on_set_mode(self, link, peer, msg) -> None:
        ok = bool(msg.base_mode & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED) and self._set_mode(msg.custom_mode)
        self._cmd_ack(link, peer, msg, M.MAVLINK_MSG_ID_SET_MODE, M.MAV_RESULT_ACCEPTED if ok else M.MAV_RESULT_FAILED)

    def _c_mission_start(self, link, peer, msg, p, frame):
        if len(self._mission) <= 1 or not self._initialised():
            return M.MAV_RESULT_FAILED
        first = int(p[0]) if 1 <= int(p[0]) < len(self._mission) else 1
        if self.nav.mode == FlightMode.AUTO:
            self.nav.set_current(first)
            return M.MAV_RESULT_ACCEPTED
        self.nav.mission_state = MissionState.STOPPED
        self.nav.set_current(first)
        return M.MAV_RESULT_ACCEPTED if self._set_mode(int(FlightMode.AUTO)) else M.MAV_RESULT_FAILED

    def _c_change_speed(self, link, peer, msg, p, frame):
        speed = float(p[1])
        if speed == -2.0:
            self.nav.new_airspeed_mps = None
            return M.MAV_RESULT_ACCEPTED
        if speed < 0:
            return M.MAV_RESULT_ACCEPTED  # -1: no change
        if int(p[0]) not in (0, 1) or not self.nav.min_airspeed_mps <= speed <= self.nav.max_airspeed_mps:
            return M.MAV_RESULT_FAILED
        self.nav.new_airspeed_mps = speed
        self._text(f"Set airspeed {speed:.0f} m/s")
        return M.MAV_RESULT_ACCEPTED

    def _location_enu(self, lat: float, lon: float, alt: float, frame: int) -> np.ndarray:
        """A command's location -> ENU [m]; a NaN altitude stays NaN (keep the current altitude)."""
        rel = _FRAMES.get(frame, (False, 0))[0]
        if not math.isfinite(alt):
            p = self.scenario.frame.point_to_enu(lat, lon, 0.0)
            p[2] = float("nan")
            return p
        return self.scenario.frame.point_to_enu(lat, lon, alt if rel else alt - self._home_alt)

    def _c_reposition(self, link, peer, msg, p, frame):
        if not self._initialised() or not self.state.armed or self.state.on_ground:
            return M.MAV_RESULT_FAILED
        if self.nav.mode != FlightMode.GUIDED:
            if not int(p[1]) & M.MAV_DO_REPOSITION_FLAGS_CHANGE_MODE:
                return M.MAV_RESULT_FAILED
            if int(FlightMode.GUIDED) in self.faults.denied_modes:
                self._text("Mode change to GUIDED failed: denied", M.MAV_SEVERITY_WARNING)
                return M.MAV_RESULT_FAILED
        lat, lon, alt = p[4], p[5], p[6]
        if not (-90 <= lat <= 90 and -180 <= lon <= 180) or (lat == 0 and lon == 0):
            return M.MAV_RESULT_DENIED
        self._mode_alias = None
        self.nav.reposition(self._location_enu(lat, lon, alt, frame))
        self._hb_next = 0.0
        return M.MAV_RESULT_ACCEPTED

    def _c_rtl(self, link, peer, msg, p, frame):
        return M.MAV_RESULT_ACCEPTED if self._set_mode(int(FlightMode.RTL)) else M.MAV_RESULT_FAILED

    def _c_loiter_unlim(self, link, peer, msg, p, frame):
        return M.MAV_RESULT_ACCEPTED if self._set_mode(int(FlightMode.LOITER)) else M.MAV_RESULT_FAILED

    def _set_current(self, seq: int) -> bool:
        if seq == 0:
            seq = 1  # ArduPilot restarts at the first item
        if not 1 <= seq < len(self._mission):
            return False
        self.nav.set_current(seq)
        self._broadcast(self._msg_mission_current())
        return True

    def _c_set_mission_current(self, link, peer, msg, p, frame):
        return M.MAV_RESULT_ACCEPTED if self._set_current(int(p[0])) else M.MAV_RESULT_FAILED

    def _on_mission_set_current(self, link, peer, msg) -> None:
        if not self._set_current(int(msg.seq)):
            self._text(f"Mission: bad seq {msg.seq}", M.MAV_SEVERITY_WARNING)

    def _c_set_message_interval(self, link, peer, msg, p, frame):
        msgid, interval_us = int(p[0]), float(p[1])
        if msgid == M.MAVLINK_MSG_ID_HEARTBEAT:
            return M.MAV_RESULT_ACCEPTED
        if msgid not in self._BUILDERS or msgid == M.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            return M.MAV_RESULT_FAILED
        streams = self.options.streams_hz
        if interval_us < 0:
            streams[msgid] = 0.0
        elif interval_us == 0:
            streams[msgid] = DEFAULT_STREAMS_HZ.get(msgid, 0.0)
        else:
            streams[msgid] = 1e6 / interval_us
        self._stream_next.pop(msgid, None)
        return M.MAV_RESULT_ACCEPTED

    def _c_get_message_interval(self, link, peer, msg, p, frame):
        msgid = int(p[0])
        hz = self.options.streams_hz.get(msgid, 0.0)
        interval = int(1e6 / hz) if hz > 0 else (1000000 if msgid == M.MAVLINK_MSG_ID_HEARTBEAT else -1)
        self._reply(link, peer, M.MAVLink_message_interval_message(msgid, interval))
        return M.MAV_RESULT_ACCEPTED

    def _c_request_message(self, link, peer, msg, p, frame):
        msgid = int(p[0])
        b = self._BUILDERS.get(msgid)
        if b is None:
            return M.MAV_RESULT_UNSUPPORTED
        out = b(self)
        if out is None:
            return M.MAV_RESULT_FAILED  # e.g. HOME_POSITION before home is set
        self._cmd_ack(link, peer, msg, M.MAV_CMD_REQUEST_MESSAGE, M.MAV_RESULT_ACCEPTED)
        self._reply(link, peer, out)
        return None

    def _c_request_capabilities(self, link, peer, msg, p, frame):
        self._cmd_ack(link, peer, msg, M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, M.MAV_RESULT_ACCEPTED)
        self._reply(link, peer, self._msg_autopilot_version())
        return None

    def _c_reboot(self, link, peer, msg, p, frame):
        if int(p[0]) not in (1, 3):
            return M.MAV_RESULT_UNSUPPORTED
        if self.state.armed:
            self._text("Reboot: disarm first", M.MAV_SEVERITY_WARNING)
            return M.MAV_RESULT_FAILED
        self._cmd_ack(link, peer, msg, M.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN, M.MAV_RESULT_ACCEPTED)
        self._do_reboot()
        return None

    _COMMANDS = {
        M.MAV_CMD_COMPONENT_ARM_DISARM: _c_arm,
        M.MAV_CMD_DO_SET_MODE: _c_do_set_mode,
        M.MAV_CMD_MISSION_START: _c_mission_start,
        M.MAV_CMD_DO_CHANGE_SPEED: _c_change_speed,
        M.MAV_CMD_DO_REPOSITION: _c_reposition,
        M.MAV_CMD_NAV_RETURN_TO_LAUNCH: _c_rtl,
        M.MAV_CMD_NAV_LOITER_UNLIM: _c_loiter_unlim,
        M.MAV_CMD_DO_SET_MISSION_CURRENT: _c_set_mission_current,
        M.MAV_CMD_SET_MESSAGE_INTERVAL: _c_set_message_interval,
        M.MAV_CMD_GET_MESSAGE_INTERVAL: _c_get_message_interval,
        M.MAV_CMD_REQUEST_MESSAGE: _c_request_message,
        M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: _c_request_capabilities,
        M.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN: _c_reboot,
    }

    # -- parameters, time sync --------------------------------------------------------

    def _param_msg(self, name: str, index: int):
        value, ptype = self.params[name]
        return M.MAVLink_param_value_message(name.encode(), float(value), ptype, len(self.params), index)

    def _on_param_request_list(self, link, peer, msg) -> None:
        for i, name in enumerate(self.params):
            self._reply(link, peer, self._param_msg(name, i))

    def _param_name(self, raw) -> str:
        if isinstance(raw, bytes):
            raw = raw.decode(errors="replace")
        return raw.rstrip("\0")

    def _on_param_request_read(self, link, peer, msg) -> None:
        names = list(self.params)
        if msg.param_index >= 0:
            if msg.param_index < len(names):
                self._reply(link, peer, self._param_msg(names[msg.param_index], msg.param_index))
            return
        name = self._param_name(msg.param_id)
        if name in self.params:
            self._reply(link, peer, self._param_msg(name, names.index(name)))
        # Unknown names get no answer, as from ArduPilot.

    def _on_param_set(self, link, peer, msg) -> None:
        name = self._param_name(msg.param_id)
        if name not in self.params:
            return
        self.params[name][0] = float(msg.param_value)
        if name == "WP_RADIUS":
            self.nav.wp_radius_m = float(msg.param_value)  # ArduPlane reads it live
        self._reply(link, peer, self._param_msg(name, list(self.params).index(name)))

    def _on_timesync(self, link, peer, msg) -> None:
        if msg.tc1 == 0:
            self._reply(link, peer, M.MAVLink_timesync_message(time.monotonic_ns(), msg.ts1))

    # -- mission protocol -----------------------------------------------------------

    def _mission_ack(self, link, peer, msg_or_ids, result: int, mission_type: int = 0) -> None:
        if isinstance(msg_or_ids, tuple):
            sysid, compid = msg_or_ids
        else:
            sysid, compid = msg_or_ids.get_srcSystem(), msg_or_ids.get_srcComponent()
        self._reply(link, peer, M.MAVLink_mission_ack_message(sysid, compid, result, mission_type))

    def _request_item(self, up: _Upload, now: float) -> None:
        up.last_req_real = now
        self._reply(up.link, up.peer, M.MAVLink_mission_request_message(up.sysid, up.compid, up.next_seq, 0))

    def _begin_upload(self, link, peer, msg, start: int, end: int, count: int, partial: bool) -> None:
        up = self._upload
        if up is not None and (up.peer is not peer or up.sysid != msg.get_srcSystem()):
            self._mission_ack(link, peer, msg, M.MAV_MISSION_DENIED)
            return
        now = _now_real()
        up = _Upload(link, peer, msg.get_srcSystem(), msg.get_srcComponent(), start, end, count, partial,
                     next_seq=start, last_rx_real=now)
        self._upload = up
        self._request_item(up, now)

    def _on_mission_count(self, link, peer, msg) -> None:
        mtype = getattr(msg, "mission_type", 0)
        if mtype != M.MAV_MISSION_TYPE_MISSION:
            self._mission_ack(link, peer, msg, M.MAV_MISSION_UNSUPPORTED, mtype)
            return
        if msg.count == 0:
            self._upload = None
            result = M.MAV_MISSION_ACCEPTED if self._clear_mission() else M.MAV_MISSION_ERROR
            self._mission_ack(link, peer, msg, result)
            return
        if msg.count > self.options.max_mission_items:
            self._mission_ack(link, peer, msg, M.MAV_MISSION_NO_SPACE)
            return
        self._begin_upload(link, peer, msg, 0, msg.count - 1, msg.count, partial=False)
        if not self.options.atomic_upload and self._upload is not None and msg.count < len(self._mission):
            self._store_items(self._mission[: msg.count])  # AP_Mission::truncate(count)

    def _on_mission_write_partial_list(self, link, peer, msg) -> None:
        mtype = getattr(msg, "mission_type", 0)
        if mtype != M.MAV_MISSION_TYPE_MISSION:
            self._mission_ack(link, peer, msg, M.MAV_MISSION_UNSUPPORTED, mtype)
            return
        n = len(self._mission)
        start, end = int(msg.start_index), int(msg.end_index)
        if end == -1:
            end = start
        if not 0 <= start < n or end < start or end >= n:
            self._mission_ack(link, peer, msg, M.MAV_MISSION_ERROR)
            return
        self._begin_upload(link, peer, msg, start, end, n, partial=True)

    def _on_mission_item(self, link, peer, msg) -> None:
        if getattr(msg, "mission_type", 0) != M.MAV_MISSION_TYPE_MISSION:
            return
        is_int = msg.get_type() == "MISSION_ITEM_INT"
        up = self._upload
        if up is None:
            last = self._last_ack
            if last is not None and last[0] is peer and last[3] == msg.seq:
                # Our final ACK was lost and the client re-sent the last item: ACK again.
                self._mission_ack(link, peer, msg, M.MAV_MISSION_ACCEPTED)
            return
        if up.peer is not peer or up.sysid != msg.get_srcSystem():
            return
        if msg.seq != up.next_seq:
            return  # duplicate or out of order: the re-request will fetch the right one
        times = self.faults.drop_items.get(msg.seq)
        if times is not None and times != 0:
            if times > 0:
                self.faults.drop_items[msg.seq] = times - 1
            return
        now = _now_real()
        up.last_rx_real = now
        nack = self.faults.nack_items.get(msg.seq)
        if nack is not None:
            self._upload = None
            self._mission_ack(link, peer, msg, nack)
            return
        try:
            item = self._convert_item(msg, is_int)
        except MissionItemError as exc:
            self._upload = None
            self._text(f"Mission item {msg.seq}: {exc}", M.MAV_SEVERITY_WARNING)
            self._mission_ack(link, peer, msg, exc.result)
            return
        up.items.append(item)
        if not self.options.atomic_upload and msg.seq > 0:
            # Written at once (replace_item / append_item); item 0 stays home.
            stored = list(self._mission)
            if msg.seq < len(stored):
                stored[msg.seq] = item
            else:
                stored.append(item)
            self._store_items(stored)
        if up.next_seq >= up.end:
            self._upload = None
            self._commit(up)
            self._last_ack = (peer, up.sysid, up.compid, msg.seq, 0)
            if self.faults.lose_upload_acks:
                if self.faults.lose_upload_acks > 0:
                    self.faults.lose_upload_acks -= 1
            else:
                self._mission_ack(link, peer, msg, M.MAV_MISSION_ACCEPTED)
            self._text("Flight plan received")
            return
        up.next_seq += 1
        self._request_item(up, now)

    def _upload_due(self) -> float:
        up = self._upload
        if up is None:
            return math.inf
        return min(up.last_req_real + self.options.mission_retry_s, up.last_rx_real + self.options.mission_timeout_s)

    def _upload_timers(self, now: float) -> None:
        up = self._upload
        if up is None:
            return
        if now - up.last_rx_real >= self.options.mission_timeout_s:
            self._upload = None
            self._mission_ack(up.link, up.peer, (up.sysid, up.compid), M.MAV_MISSION_OPERATION_CANCELLED)
            self._text("Mission upload timed out", M.MAV_SEVERITY_WARNING)
        elif now - up.last_req_real >= self.options.mission_retry_s:
            self._request_item(up, now)

    def _convert_item(self, msg, is_int: bool) -> RawItem:
        """Uploaded MISSION_ITEM(_INT) -> stored RawItem (ArduPilot's mavlink_int_to_mission_cmd checks)."""
        cmd = int(msg.command)
        if cmd not in _KNOWN_CMDS:
            raise MissionItemError(M.MAV_MISSION_UNSUPPORTED, f"unsupported command {cmd}")
        frame = int(msg.frame)
        if frame not in _FRAMES:
            raise MissionItemError(M.MAV_MISSION_UNSUPPORTED_FRAME, f"unsupported frame {frame}")
        for v, code in ((msg.param1, M.MAV_MISSION_INVALID_PARAM1), (msg.param2, M.MAV_MISSION_INVALID_PARAM2),
                        (msg.param3, M.MAV_MISSION_INVALID_PARAM3)):
            if not math.isfinite(v):
                raise MissionItemError(code, "parameter not finite")
        if is_int:
            x, y = int(msg.x), int(msg.y)
        else:
            if not (math.isfinite(msg.x) and math.isfinite(msg.y)):
                raise MissionItemError(M.MAV_MISSION_INVALID_PARAM5_X, "position not finite")
            x, y = int(round(msg.x * 1e7)), int(round(msg.y * 1e7))
        z = float(msg.z)
        p4 = float(msg.param4) if math.isfinite(msg.param4) else 0.0
        if cmd <= MAV_CMD_NAV_LAST:
            if not -900000000 <= x <= 900000000:
                raise MissionItemError(M.MAV_MISSION_INVALID_PARAM5_X, "latitude out of range")
            if not -1800000000 <= y <= 1800000000:
                raise MissionItemError(M.MAV_MISSION_INVALID_PARAM6_Y, "longitude out of range")
            if not math.isfinite(z):
                raise MissionItemError(M.MAV_MISSION_INVALID_PARAM7, "altitude not finite")
            back = _FRAMES[frame][1]
            z = round(z * 100.0) / 100.0  # stored in centimetres
            return RawItem(back, cmd, int(msg.autocontinue), float(msg.param1), float(msg.param2),
                           float(msg.param3), p4, x, y, z)
        # DO / CONDITION commands carry no location in AP_Mission: frame 0, zero position on read-back.
        return RawItem(M.MAV_FRAME_GLOBAL, cmd, int(msg.autocontinue), float(msg.param1), float(msg.param2),
                       float(msg.param3), p4, 0, 0, 0.0)

    def _commit(self, up: _Upload) -> None:
        if up.partial:
            new = list(self._mission)
            new[up.start: up.end + 1] = up.items
        else:
            new = list(up.items)
        new[0] = self._home_item()  # whatever came as item 0, ArduPilot keeps home there
        self._set_mission(new)

    def _set_mission(self, items: list[RawItem]) -> None:
        self._store_items(items)
        self._nav_stale = False
        self.nav.set_mission(self._nav_items(items))
        self._broadcast(self._msg_mission_current())

    def _store_items(self, items: list[RawItem]) -> None:
        """Storage written during an upload: read back at once, flown once the upload has ended."""
        self._mission = items
        self.params["MIS_TOTAL"][0] = float(len(items))
        self._nav_stale = True

    def _clear_mission(self) -> bool:
        nav = self.nav
        if nav.mode == FlightMode.AUTO and nav.mission_state == MissionState.RUNNING:
            return False  # AP_Mission::clear refuses while the mission runs
        self._set_mission([self._home_item()])
        nav.current_index = 0
        nav.active_item = None
        nav.mission_state = MissionState.STOPPED
        self._broadcast(self._msg_mission_current())
        return True

    def _on_mission_clear_all(self, link, peer, msg) -> None:
        mtype = getattr(msg, "mission_type", 0)
        if mtype not in (M.MAV_MISSION_TYPE_MISSION, M.MAV_MISSION_TYPE_ALL):
            self._mission_ack(link, peer, msg, M.MAV_MISSION_ACCEPTED, mtype)  # nothing stored: already clear
            return
        if self._upload is not None:
            self._upload = None
        ok = self._clear_mission()
        self._mission_ack(link, peer, msg, M.MAV_MISSION_ACCEPTED if ok else M.MAV_MISSION_ERROR, mtype)

    def _on_mission_request_list(self, link, peer, msg) -> None:
        mtype = getattr(msg, "mission_type", 0)
        if self._upload is not None:
            # MissionItemProtocol: someone is uploading; no fetching until done or timed out.
            self._mission_ack(link, peer, msg, M.MAV_MISSION_DENIED, mtype)
            return
        count = len(self._mission) if mtype == M.MAV_MISSION_TYPE_MISSION else 0
        self._reply(link, peer, M.MAVLink_mission_count_message(msg.get_srcSystem(), msg.get_srcComponent(), count,
                                                                mtype))

    def _on_mission_request(self, link, peer, msg) -> None:
        mtype = getattr(msg, "mission_type", 0)
        if self._upload is not None:
            self._mission_ack(link, peer, msg, M.MAV_MISSION_DENIED, mtype)  # as MISSION_REQUEST_LIST
            return
        if mtype != M.MAV_MISSION_TYPE_MISSION or not 0 <= msg.seq < len(self._mission):
            self._mission_ack(link, peer, msg, M.MAV_MISSION_INVALID_SEQUENCE, mtype)
            return
        if self.faults.ignore_item_requests:
            if self.faults.ignore_item_requests > 0:  # (-1: every one)
                self.faults.ignore_item_requests -= 1
            return  # lost: the client asks again after its timeout
        it = self._mission[msg.seq]
        current = 1 if msg.seq == self.nav.current_index else 0
        sysid, compid = msg.get_srcSystem(), msg.get_srcComponent()
        if msg.get_type() == "MISSION_REQUEST_INT":
            out = M.MAVLink_mission_item_int_message(sysid, compid, msg.seq, it.frame, it.command, current,
                                                     it.autocontinue, it.param1, it.param2, it.param3, it.param4,
                                                     it.x, it.y, it.z, 0)
        else:
            out = M.MAVLink_mission_item_message(sysid, compid, msg.seq, it.frame, it.command, current,
                                                 it.autocontinue, it.param1, it.param2, it.param3, it.param4,
                                                 it.x / 1e7, it.y / 1e7, it.z, 0)
        self._reply(link, peer, out)

    def _nav_items(self, items: Sequence[RawItem]) -> list[NavItem]:
        """Stored items -> sitl.plane NavItems (ENU through the scenario frame, one vectorised call)."""
        n = len(items)
        lat = np.array([it.x / 1e7 for it in items])
        lon = np.array([it.y / 1e7 for it in items])
        alt = np.array([it.z if _FRAMES[it.frame][0] else it.z - self._home_alt for it in items])
        e, nn, u = self.scenario.frame.to_enu(lat, lon, alt)
        out = []
        for i, it in enumerate(items):
            c = it.command
            if i == 0:
                out.append(NavItem(MAV_CMD_NAV_WAYPOINT, (0.0, 0.0, 0.0)))
                continue
            if c > MAV_CMD_NAV_LAST or c == MAV_CMD_NAV_RETURN_TO_LAUNCH:
                out.append(NavItem(c, None, it.param1, it.param2, it.param3, it.param4))
                continue
            if it.x == 0 and it.y == 0:
                if c != MAV_CMD_NAV_TAKEOFF:
                    out.append(NavItem(c, None, it.param1, it.param2, it.param3, it.param4))  # "here"
                    continue
                pos = (0.0, 0.0, float(alt[i]))  # takeoff: only the altitude counts
            else:
                pos = (float(e[i]), float(nn[i]), float(u[i]))
            out.append(NavItem(c, pos, it.param1, it.param2, it.param3, it.param4))
        assert len(out) == n
        return out

    _HANDLERS = {
        "COMMAND_LONG": _on_command_long,
        "COMMAND_INT": _on_command_int,
        "SET_MODE": _on_set_mode,
        "PARAM_REQUEST_LIST": _on_param_request_list,
        "PARAM_REQUEST_READ": _on_param_request_read,
        "PARAM_SET": _on_param_set,
        "TIMESYNC": _on_timesync,
        "MISSION_COUNT": _on_mission_count,
        "MISSION_WRITE_PARTIAL_LIST": _on_mission_write_partial_list,
        "MISSION_ITEM": _on_mission_item,
        "MISSION_ITEM_INT": _on_mission_item,
        "MISSION_CLEAR_ALL": _on_mission_clear_all,
        "MISSION_REQUEST_LIST": _on_mission_request_list,
        "MISSION_REQUEST": _on_mission_request,
        "MISSION_REQUEST_INT": _on_mission_request,
        "MISSION_SET_CURRENT": _on_mission_set_current,
    }


def _clamp(x: float, lo: float, hi: float) -> float:
    return lo if x < lo else hi if x > hi else x


def free_port(kind: int = socket.SOCK_DGRAM) -> int:
    """A currently free loopback port (UDP by default; socket.SOCK_STREAM for TCP)."""
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]
