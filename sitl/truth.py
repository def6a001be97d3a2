"""Ground truth of the simulated world: the scenario's obstacles in time, and the sensor.

:class:`TruthWorld` holds every ``[[obstacle]]`` of a scenario and answers,
for a mission time ``t_s`` [s], what exists and where:

* **cylinders** (buildings) exist from ``appears_at_s`` on (a cylinder does
  not exist before then); ``known`` only matters to the planner's a-priori
  map -- the sensor sees known buildings too;
* **path spheres** fly their polyline at ``speed_mps`` from ``start_s``.
  Before ``start_s`` the aircraft does not exist (it has not entered the
  area).  ``loop = true``: the polyline is closed -- from the last vertex the
  sphere flies back to the first and repeats, so its position stays
  continuous (no jump back a tracker would read as a new target).
  ``loop = false``: at the end of the polyline it despawns (it has left).
* **encounter spheres** spawn at the first :meth:`TruthWorld.advance` with
  ``t_s >= at_s``: ``range_m`` from the UAV at ``bearing_deg`` clockwise
  from the UAV's *track* (ground course, from its ground velocity; north when
  the UAV is slower than ``MIN_TRACK_SPEED_MPS``), at the UAV's altitude,
  flying straight at ``speed_mps`` towards where the UAV was at that instant,
  and on in a straight line forever after.  The sphere starts moving at the
  spawn call's time, so a coarse caller step delays the spawn by at most one
  step but never moves the sphere retroactively.

Everything is pure given the times and UAV states passed in, except the
sensor noise, which comes from a ``numpy`` Generator seeded at construction
(same seed + same calls = same detections).

The sensor (:meth:`TruthWorld.sense`) is omnidirectional with no occlusion:
an obstacle is detected when the 3D distance from the UAV to its surface is
at most ``[sensor] range_m`` (for a building, the distance to the finite
cylinder: horizontal to the wall beside it, slanted to the roof edge above
it).  Each detection reports the centre with Gaussian noise of
``position_sigma_m`` per axis (cylinders east/north, spheres east/north/up),
the exact radius (and height for buildings), a sphere's velocity with
Gaussian noise ``velocity_sigma_mps`` per axis, ``sigma_m =
position_sigma_m`` and a stable id per obstacle.  How often it is called is
the caller's business (``[sensor] rate_hz``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from autonomy.scenario import Cylinder, Scenario, Sphere
from autonomy.world import ObstacleSet, cylinder_signed_distance_m
from sensors.messages import Detection, DetectionMessage, SCHEMA_VERSION

MIN_TRACK_SPEED_MPS = 0.5
DEFAULT_EPOCH_UNIX_S = 1.0e9  # 2001-09-09: any positive epoch keeps message stamps valid
SENSOR_NAME = "sitl.truth"


@dataclass(frozen=True)
class SphereStates:
    """Spheres existing at one time: ids (S,), position (S, 3) ENU [m], velocity (S, 3) ENU [m/s], radius (S,) [m]."""

    ids: tuple[str, ...]
    pos_enu_m: np.ndarray
    vel_enu_mps: np.ndarray
    radius_m: np.ndarray


@dataclass(frozen=True)
class _PathSphere:
    id: str
    radius_m: float
    speed_mps: float
    start_s: float
    loop: bool
    vertices_m: np.ndarray  # (M, 3), closed (first vertex repeated) when loop
    cum_m: np.ndarray  # (M,) cumulative length along vertices_m

    @property
    def length_m(self) -> float:
        return float(self.cum_m[-1])

    def state(self, t_s: float) -> tuple[np.ndarray, np.ndarray] | None:
        """(position, velocity) at t_s, or None when it does not exist."""
        if t_s < self.start_s:
            return None
        s = self.speed_mps * (t_s - self.start_s)
        total = self.length_m
        if total <= 0.0:  # one vertex: a stationary aircraft (degenerate, but legal)
            return self.vertices_m[0].copy(), np.zeros(3)
        if self.loop:
            s = math.fmod(s, total)
        elif s > total:
            return None  # flown off the end: despawned
        k = int(np.searchsorted(self.cum_m, s, side="right")) - 1
        k = min(max(k, 0), len(self.cum_m) - 2)
        seg = self.vertices_m[k + 1] - self.vertices_m[k]
        seg_len = float(self.cum_m[k + 1] - self.cum_m[k])
        if seg_len <= 0.0:
            return self.vertices_m[k].copy(), np.zeros(3)
        u = seg / seg_len
        return self.vertices_m[k] + u * (s - float(self.cum_m[k])), u * self.speed_mps


@dataclass(frozen=True)
class _EncounterSphere:
    id: str
    radius_m: float
    speed_mps: float
    at_s: float
    range_m: float
    bearing_deg: float


@dataclass(frozen=True)
class Spawn:
    """Where and when an encounter sphere was spawned (ENU, mission time)."""

    t_s: float
    pos_enu_m: np.ndarray
    vel_enu_mps: np.ndarray
    uav_pos_enu_m: np.ndarray
    track_rad: float  # the UAV's ENU course angle used (counter-clockwise from east)


def encounter_spawn(
    uav_pos_enu_m, uav_vel_enu_mps, range_m: float, bearing_deg: float, speed_mps: float
) -> tuple[np.ndarray, np.ndarray, float]:
    """Spawn position, velocity and the track angle used for an encounter.

    ``bearing_deg`` is clockwise from the UAV's ground track (0 = dead ahead,
    90 = to the right); the sphere is at the UAV's altitude and flies at
    ``speed_mps`` towards the UAV's position at spawn.  Returns (pos (3,) [m],
    vel (3,) [m/s], track angle [rad, ENU, counter-clockwise from east]).
    """
    p = np.asarray(uav_pos_enu_m, float)[:3]
    v = np.asarray(uav_vel_enu_mps, float)[:3]
    ground = math.hypot(v[0], v[1])
    track = math.atan2(v[1], v[0]) if ground >= MIN_TRACK_SPEED_MPS else math.pi / 2.0
    # Clockwise bearing: subtract from the counter-clockwise ENU angle.
    ang = track - math.radians(bearing_deg)
    d = np.array([math.cos(ang), math.sin(ang), 0.0])
    pos = p + range_m * d
    vel = -d * speed_mps  # straight at the UAV (same altitude, so horizontal)
    return pos, vel, track


def runway_heading_rad(scenario) -> float:
    """The simulated aircraft's take-off heading (ENU yaw, rad): away from the fence's centroid,
    so that the climb-out stays clear of the buildings (a real aircraft takes off along its
    runway; the simulator and the emulator choose this one, the same for both)."""
    centroid = np.asarray(scenario.fence.polygon_enu_m, float).mean(axis=0)
    out = -centroid if np.linalg.norm(centroid) > 1e-6 else np.array([1.0, 0.0])
    return math.atan2(float(out[1]), float(out[0]))


class TruthWorld:
    """The scenario's obstacles in time plus the range-limited noisy sensor.

    Call :meth:`advance` once per simulation step (mission time ``t_s``
    non-decreasing) with the UAV state, which spawns encounter spheres; the
    queries take any ``t_s`` and do not change state.
    """

    def __init__(
        self,
        scenario: Scenario,
        seed: int = 0,
        *,
        velocity_sigma_mps: float = 0.5,
        epoch_unix_s: float = DEFAULT_EPOCH_UNIX_S,
    ):
        self.scenario = scenario
        self.frame = scenario.frame
        self.range_m = float(scenario.sensor.range_m)
        self.position_sigma_m = float(scenario.sensor.position_sigma_m)
        self.velocity_sigma_mps = float(velocity_sigma_mps)
        self.epoch_unix_s = float(epoch_unix_s)
        self._rng = np.random.default_rng(seed)
        self._last_t_s = -math.inf
        cyl_ids, xy, r, h, appear = [], [], [], [], []
        self._paths: list[_PathSphere] = []
        self._encounters: list[_EncounterSphere] = []
        used: set[str] = set()
        for i, o in enumerate(scenario.obstacles):
            ident = _unique_id((o.name or f"{o.kind}-{i}")[:56], used)  # ids <= 64 chars (messages limit)
            if isinstance(o, Cylinder):
                cyl_ids.append(ident)
                xy.append(np.asarray(o.center_enu_m, float)[:2])
                r.append(o.radius_m)
                h.append(o.height_m)
                appear.append(o.appears_at_s)
            elif isinstance(o, Sphere) and o.encounter is not None:
                e = o.encounter
                self._encounters.append(_EncounterSphere(ident, o.radius_m, o.speed_mps, e.at_s, e.range_m, e.bearing_deg))
            elif isinstance(o, Sphere):
                verts = np.asarray(o.path_enu_m, float).reshape(-1, 3)
                if o.loop and len(verts) > 1 and np.linalg.norm(verts[-1] - verts[0]) > 1e-9:
                    verts = np.vstack([verts, verts[:1]])
                cum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(verts, axis=0), axis=1))])
                self._paths.append(_PathSphere(ident, o.radius_m, o.speed_mps, o.start_s, bool(o.loop), verts, cum))
        self._cyl_ids = tuple(cyl_ids)
        self._cyl_xy = np.array(xy, float).reshape(-1, 2)
        self._cyl_r = np.array(r, float)
        self._cyl_h = np.array(h, float)
        self._cyl_appear = np.array(appear, float)
        self._spawns: dict[str, Spawn] = {}
        # Derived data, memoised (the simulator asks at every step, the answers change rarely):
        # the cylinders existing for a given appearance mask, and the spheres at the last time
        # asked (valid while no encounter spawns).
        self._cyl_cache: dict[bytes, tuple] = {}
        self._sph_cache: tuple | None = None

    # -- state ---------------------------------------------------------------
    def advance(self, t_s: float, uav_pos_enu_m, uav_vel_enu_mps) -> tuple[str, ...]:
        """Move to mission time ``t_s`` with the UAV state; returns ids of spheres spawned now."""
        t_s = float(t_s)
        if t_s < self._last_t_s:
            raise ValueError(f"TruthWorld.advance: time went backwards ({t_s} < {self._last_t_s})")
        self._last_t_s = t_s
        spawned = []
        for e in self._encounters:
            if e.id in self._spawns or t_s < e.at_s:
                continue
            pos, vel, track = encounter_spawn(uav_pos_enu_m, uav_vel_enu_mps, e.range_m, e.bearing_deg, e.speed_mps)
            self._spawns[e.id] = Spawn(t_s, pos, vel, np.asarray(uav_pos_enu_m, float)[:3].copy(), track)
            spawned.append(e.id)
        return tuple(spawned)

    def adopt_spawn(self, sphere_id: str, spawn: Spawn) -> None:
        """Take an encounter spawn made by another TruthWorld of the same scenario (the sensor
        feed's, in another process): :meth:`advance` then never spawns that sphere itself.

        Whoever judges a flight must judge it against the encounter the sensor saw; spawning it
        again from its own sample of the UAV's state (another instant, another heading) puts
        the sphere metres away from the one the aircraft avoided.  Raises ``ValueError`` for an
        id that is no encounter sphere of this scenario.
        """
        if sphere_id not in {e.id for e in self._encounters}:
            raise ValueError(f"no encounter sphere {sphere_id!r} in scenario {self.scenario.name!r}")
        self._spawns[sphere_id] = spawn
        self._sph_cache = None

    @property
    def spawns(self) -> dict[str, Spawn]:
        """Encounter spawns so far, by sphere id (a copy)."""
        return dict(self._spawns)

    @property
    def cylinder_ids(self) -> tuple[str, ...]:
        return self._cyl_ids

    # -- queries -------------------------------------------------------------
    def _cylinders_mask(self, t_s: float) -> np.ndarray:
        return self._cyl_appear <= t_s

    def sphere_states(self, t_s: float) -> SphereStates:
        """Spheres that exist at ``t_s`` (path spheres first, then spawned encounters).

        The arrays are read-only: the value at the last time asked is memoised (the simulator
        asks the sensor, the separation and its recorder at the same time)."""
        c = self._sph_cache
        if c is not None and c[0] == t_s and c[1] == len(self._spawns):
            return c[2]
        sph = self._sphere_states(t_s)
        for a in (sph.pos_enu_m, sph.vel_enu_mps, sph.radius_m):
            a.setflags(write=False)
        self._sph_cache = (t_s, len(self._spawns), sph)
        return sph

    def _sphere_states(self, t_s: float) -> SphereStates:
        ids, pos, vel, rad = [], [], [], []
        for p in self._paths:
            st = p.state(t_s)
            if st is not None:
                ids.append(p.id)
                pos.append(st[0])
                vel.append(st[1])
                rad.append(p.radius_m)
        for e in self._encounters:
            sp = self._spawns.get(e.id)
            if sp is None or t_s < sp.t_s:
                continue
            ids.append(e.id)
            pos.append(sp.pos_enu_m + sp.vel_enu_mps * (t_s - sp.t_s))
            vel.append(sp.vel_enu_mps.copy())
            rad.append(e.radius_m)
        return SphereStates(
            tuple(ids), np.array(pos, float).reshape(-1, 3), np.array(vel, float).reshape(-1, 3), np.array(rad, float)
        )

    def _cylinders_at(self, t_s: float) -> tuple:
        """The cylinders existing at ``t_s``: (ids, xy (C, 2), radius (C,), height (C,), centres at
        z = 0 (C, 3), zero velocities (C, 3)), read-only arrays memoised per appearance mask."""
        m = self._cylinders_mask(t_s)
        key = m.tobytes()
        c = self._cyl_cache.get(key)
        if c is None:
            xy, r, h = self._cyl_xy[m], self._cyl_r[m], self._cyl_h[m]
            nc = len(r)
            c = (tuple(i for i, keep in zip(self._cyl_ids, m) if keep), xy, r, h,
                 np.column_stack([xy, np.zeros(nc)]), np.zeros((nc, 3)))
            for a in c[1:]:
                a.setflags(write=False)
            self._cyl_cache[key] = c
        return c

    def _snapshot(self, t_s: float) -> tuple[ObstacleSet, tuple[str, ...], SphereStates]:
        cyl_ids, xy, r, h = self._cylinders_at(t_s)[:4]
        sph = self.sphere_states(t_s)
        obs = ObstacleSet(cyl_xy_m=xy, cyl_radius_m=r, cyl_height_m=h, sph_xyz_m=sph.pos_enu_m,
                          sph_radius_m=sph.radius_m)
        return obs, cyl_ids + sph.ids, sph

    def _distances(self, cyl: tuple, sph: SphereStates, p: np.ndarray) -> np.ndarray:
        """Signed distance [m] from the point p (3,) to each cylinder of ``cyl`` and each sphere of ``sph``
        (ObstacleSet.signed_distance_each_m's formulas; the sphere norms in scalar arithmetic, which
        is what np.linalg.norm sums for 3 components)."""
        parts = []
        if len(cyl[2]):
            parts.append(cylinder_signed_distance_m(p, cyl[1], cyl[2], cyl[3]))
        if len(sph.ids):
            px, py, pz = float(p[0]), float(p[1]), float(p[2])
            sqrt = math.sqrt
            d = []
            for (x, y, z), r in zip(sph.pos_enu_m.tolist(), sph.radius_m.tolist()):
                dx, dy, dz = px - x, py - y, pz - z
                d.append(sqrt(dx * dx + dy * dy + dz * dz) - r)
            parts.append(np.array(d))
        return parts[0] if len(parts) == 1 else np.concatenate(parts)

    def obstacles_at(self, t_s: float) -> ObstacleSet:
        """Every obstacle that exists at ``t_s`` (cylinders, then spheres)."""
        return self._snapshot(t_s)[0]

    def ids_at(self, t_s: float) -> tuple[str, ...]:
        """Ids in the order of :meth:`obstacles_at` (cylinders, then spheres)."""
        return self._snapshot(t_s)[1]

    def separation_m(self, t_s: float, pos_enu_m) -> tuple[float, str | None]:
        """Minimum signed distance [m] from ``pos_enu_m`` (3,) to any existing obstacle surface, and its id.

        Negative inside an obstacle; (+inf, None) when nothing exists.
        """
        cyl = self._cylinders_at(t_s)
        sph = self.sphere_states(t_s)
        if not (cyl[0] or sph.ids):
            return math.inf, None
        d = self._distances(cyl, sph, np.asarray(pos_enu_m, float)[:3])
        k = int(np.argmin(d))
        return float(d[k]), (cyl[0] + sph.ids)[k]

    def separation_by_kind_m(self, t_s: float, pos_enu_m) -> tuple[float, float]:
        """(buildings, aircraft): the minimum signed distance [m] from ``pos_enu_m`` (3,) to the
        surface of any existing building, and of any aircraft (+inf where none exists).  Their
        minimum is :meth:`separation_m`'s distance."""
        cyl = self._cylinders_at(t_s)
        sph = self.sphere_states(t_s)
        if not (cyl[0] or sph.ids):
            return math.inf, math.inf
        d = self._distances(cyl, sph, np.asarray(pos_enu_m, float)[:3])
        nc = len(cyl[2])
        return (float(d[:nc].min()) if nc else math.inf), (float(d[nc:].min()) if len(d) > nc else math.inf)

    # -- sensor --------------------------------------------------------------
    def sense(self, t_s: float, uav_pos_enu_m, *, stamp_s: float | None = None) -> DetectionMessage:
        """One sensor scan at ``t_s`` from ``uav_pos_enu_m``: a schema-1 detection message.

        ``stamp_s`` is the message's unix time (the feed passes the wall
        clock); by default ``epoch_unix_s + t_s``.  Draws from the seeded rng.
        """
        cyl = self._cylinders_at(t_s)
        sph = self.sphere_states(t_s)
        stamp = self.epoch_unix_s + float(t_s) if stamp_s is None else float(stamp_s)
        cyl_ids, cyl_xy, cyl_r, cyl_h, cyl_centres, cyl_vel = cyl
        ids = cyl_ids + sph.ids
        if not ids:
            return DetectionMessage(SCHEMA_VERSION, stamp, SENSOR_NAME, ())
        d = self._distances(cyl, sph, np.asarray(uav_pos_enu_m, float)[:3])
        range_m = self.range_m
        seen = [j for j, dj in enumerate(d.tolist()) if dj <= range_m]  # ascending, as a mask selects
        nc = len(cyl_r)
        sigma = self.position_sigma_m
        vsig = self.velocity_sigma_mps
        if not seen:
            # Nothing in range: no detection.  The draws below would be of size 0, which leave
            # the generator as it is, so skipping them keeps every later draw.
            return DetectionMessage(SCHEMA_VERSION, stamp, SENSOR_NAME, ())
        n_sph = len(sph.ids)
        all_cyl = seen[-1] < nc
        sel = np.array(seen)
        # Centres: cylinders at mid-height only for the lat/lon conversion (alt is not reported).
        centres = (np.concatenate([cyl_centres, sph.pos_enu_m]) if n_sph else cyl_centres)[sel]
        kinds_cyl = [j < nc for j in seen]
        noise = self._rng.normal(0.0, sigma, size=centres.shape) if sigma > 0 else np.zeros_like(centres)
        # A building's base is the ground: no vertical noise to report.
        if all_cyl:
            noise[:, 2] = 0.0
        else:
            noise[np.array(kinds_cyl), 2] = 0.0
        noisy = centres + noise
        lat, lon, alt = self.frame.to_geodetic(noisy[:, 0], noisy[:, 1], noisy[:, 2])
        vel_all = (np.concatenate([cyl_vel, sph.vel_enu_mps]) if n_sph else cyl_vel)[sel]
        vnoise = self._rng.normal(0.0, vsig, size=vel_all.shape) if vsig > 0 else np.zeros_like(vel_all)
        vel_noisy = vel_all + vnoise
        radius_all = cyl_r.tolist() + sph.radius_m.tolist()
        heights_all = cyl_h.tolist() + [0.0] * n_sph
        out = []
        sig = sigma if sigma > 0 else None
        # Python floats in one conversion per array (the same values float() gives element-wise).
        lat, lon, alt = lat.tolist(), lon.tolist(), alt.tolist()
        vel_noisy = vel_noisy.tolist()
        for j, i in enumerate(seen):
            if kinds_cyl[j]:
                out.append(Detection("cylinder", lat[j], lon[j], None, radius_all[i], heights_all[i], None, sig, ids[i]))
            else:
                ve, vn, vu = vel_noisy[j]
                out.append(Detection("sphere", lat[j], lon[j], alt[j], radius_all[i], None, (vn, ve, -vu), sig, ids[i]))
        return DetectionMessage(SCHEMA_VERSION, stamp, SENSOR_NAME, tuple(out))


def _unique_id(base: str, used: set[str]) -> str:
    ident, k = base, 1
    while ident in used:
        k += 1
        ident = f"{base}-{k}"
    used.add(ident)
    return ident
