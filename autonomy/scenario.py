"""Scenario TOML -> validated frozen dataclasses in the local ENU frame.

The format is the contract of DESIGN.md ("Scenario format").  Every problem
raises :class:`ScenarioError` whose ``str`` is one line naming the file, the
key and the problem; the CLI prints it and exits with status 2.

All positions are converted once, here, into the ENU frame whose origin is
``[home]``: x = east, y = north, z = up (metres above home).
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from .geo import LocalFrame

GRAVITY_MPS2 = 9.80665
SCHEMA_VERSION = 1


class ScenarioError(ValueError):
    """A scenario that breaks the format: ``file: key: problem`` on one line."""

    def __init__(self, source: str, key: str, problem: str):
        self.source = source
        self.key = key
        self.problem = problem
        super().__init__(f"{source}: {key}: {problem}")


# ---------------------------------------------------------------------------
# Value types
# ---------------------------------------------------------------------------


@dataclass(frozen=True)
class UavLimits:
    """Vehicle limits (the paper's Table I), SI units.

    ``min_turn_radius_m`` is the radius the planners use: the declared one,
    or the physically possible V^2 / (g tan(max_roll)) when the declared one
    is tighter than the bank limit allows (see ``declared_turn_radius_m``).
    """

    cruise_speed_mps: float
    min_turn_radius_m: float
    max_climb_rate_mps: float
    max_climb_angle_deg: float
    max_roll_deg: float
    max_pitch_deg: float
    min_pitch_deg: float
    l1_damping: float
    l1_period_s: float
    declared_turn_radius_m: float
    airframe_turn_radius_m: float = 0.0  # bank-limited (or declared, if trusted); sets the risk grid
    # During NAV_TAKEOFF an obstacle in the way of the climb breaks the take-off off (the first
    # waypoint set current) only above this height over home [m]: ArduPlane banks freely once out
    # of its take-off stage, and how low that is safe is the airframe's (its span, its stall margin
    # in a turn).  Below it the operator is told.  Optional in [uav]; 30 m by default.
    takeoff_breakoff_min_alt_m: float = 30.0

    @property
    def grid_turn_radius_m(self) -> float:
        """The turning radius Algorithm 1's grid resolution (2 R) is based on: the airframe's."""
        return self.airframe_turn_radius_m or self.min_turn_radius_m

    @property
    def l1_distance_m(self) -> float:
        """ArduPlane's L1 distance at cruise speed, damping * period * V / pi [m] (AP_L1_Control)."""
        return self.l1_damping * self.l1_period_s * self.cruise_speed_mps / math.pi

    @property
    def corner_radius_m(self) -> float:
        """Radius of the turn polygons the missions are flown with [m]: R_min, or the tightest
        circle L1 guidance follows (L1 / 2) when that is larger.  The planners search with R_min
        (what the airframe can turn); the mission's corners are drawn for what the guidance flies."""
        return max(self.min_turn_radius_m, 0.5 * self.l1_distance_m)

    @property
    def wp_radius_m(self) -> float:
        """WP_RADIUS the autonomy flies with [m]: the L1 distance (at least R_min).

        ArduPlane starts a turn min(WP_RADIUS, L1) * angle / 90 before a waypoint.  With
        WP_RADIUS below L1 the aircraft turns late and, pursuing a point L1 ahead on the new
        leg, swings far outside the corner (tens of metres at NAVL1_PERIOD 15); starting the
        turn at L1 keeps the flown track close to the turn polygon (measured in the README)."""
        return max(self.min_turn_radius_m, self.l1_distance_m)

    @property
    def max_climb_angle_rad(self) -> float:
        return math.radians(self.max_climb_angle_deg)

    @property
    def max_roll_rad(self) -> float:
        return math.radians(self.max_roll_deg)

    @property
    def max_flight_path_angle_rad(self) -> float:
        """Steepest climb angle [rad]: the climb-angle, pitch and climb-rate limits together."""
        by_rate = math.asin(min(1.0, self.max_climb_rate_mps / self.cruise_speed_mps))
        return min(self.max_climb_angle_rad, math.radians(self.max_pitch_deg), by_rate)

    @property
    def max_descent_angle_rad(self) -> float:
        """Steepest descent angle [rad] (positive number): pitch-down and climb-angle limits."""
        by_rate = math.asin(min(1.0, self.max_climb_rate_mps / self.cruise_speed_mps))
        return min(self.max_climb_angle_rad, math.radians(-self.min_pitch_deg), by_rate)


def physical_turn_radius_m(speed_mps: float, max_roll_deg: float) -> float:
    """Tightest coordinated-turn radius V^2 / (g tan(phi_max)) [m]."""
    return speed_mps**2 / (GRAVITY_MPS2 * math.tan(math.radians(max_roll_deg)))


def l1_turn_radius_m(speed_mps: float, l1_period_s: float, l1_damping: float) -> float:
    """Tightest circle L1 guidance can track [m]: L1 / 2 with L1 = damping * period * V / pi.

    On a circle of radius R the L1 reference point lies on the path only while L1 <= 2 R;
    tighter, the aircraft flies a wider circle than planned (Park, Deyst & How 2004).
    """
    return l1_damping * l1_period_s * speed_mps / (2.0 * math.pi)


@dataclass(frozen=True)
class Camera:
    fov_deg: float
    survey_alt_m: float

    def footprint_radius_m(self, alt_above_home_m):
        """Radius of the nadir footprint disc, alt * tan(fov / 2) [m]."""
        return np.maximum(np.asarray(alt_above_home_m, float), 0.0) * math.tan(math.radians(self.fov_deg) / 2.0)


@dataclass(frozen=True)
class SensorSpec:
    range_m: float
    rate_hz: float
    position_sigma_m: float


@dataclass(frozen=True)
class PlannerParams:
    """Planner parameters: delta, K (None = "auto"), kNN K, d_buff, revisit K, seed, and extensions."""

    collision_risk_threshold: float
    milestones: int | None
    prm_neighbors: int
    safety_clearance_m: float
    revisit_penalty: float
    seed: int
    # Extensions (optional in the file).
    strategy: str = "prm"  # "prm" (the paper) or "lawnmower" (baseline)
    grid_resolution_m: float | None = None  # None: 2 * R_min (Algorithm 1, line 1)
    samples: int = 600  # safe samples drawn for clustering and the roadmap
    tracking_margin_m: float = 5.0  # planned paths keep safety_clearance + this: room for tracking error
    fence_margin_m: float = 0.0  # planned paths keep this far inside the fence (the autopilot swings wide)
    l1_turn_radius: bool = False  # plan with the tightest circle L1 guidance follows, when larger
    coverage_target: float = 0.90  # milestones = "auto": more milestones until the tour's predicted coverage reaches this

    @property
    def planning_clearance_m(self) -> float:
        """Clearance every planned segment and turn keeps [m]: d_buff plus the tracking margin."""
        return self.safety_clearance_m + self.tracking_margin_m


@dataclass(frozen=True)
class Wind:
    """Steady wind. ``from_deg`` is where it blows from (degrees true)."""

    speed_mps: float = 0.0
    from_deg: float = 0.0

    @property
    def velocity_enu_mps(self) -> np.ndarray:
        """Air-mass velocity over ground, ENU (east, north, up) [m/s]."""
        to_rad = math.radians(self.from_deg + 180.0)
        return np.array([self.speed_mps * math.sin(to_rad), self.speed_mps * math.cos(to_rad), 0.0])

    @classmethod
    def from_velocity_enu(cls, east_mps: float, north_mps: float) -> "Wind":
        """The wind whose air-mass velocity over ground is (east, north) [m/s]: the inverse of
        ``velocity_enu_mps`` (``from_deg`` in [0, 360))."""
        from_deg = math.degrees(math.atan2(-east_mps, -north_mps)) % 360.0
        return cls(math.hypot(east_mps, north_mps), from_deg if from_deg < 360.0 else 0.0)  # -1e-15 % 360 is 360.0


@dataclass(frozen=True)
class Fence:
    """The search area: a simple polygon (ENU, counter-clockwise) and an altitude band."""

    polygon_enu_m: np.ndarray  # (N, 2), counter-clockwise, not closed
    polygon_latlon_deg: tuple[tuple[float, float], ...]
    min_alt_m: float
    max_alt_m: float

    @property
    def area_m2(self) -> float:
        return polygon_area_m2(self.polygon_enu_m)

    def contains_xy(self, xy) -> np.ndarray:
        """Point-in-polygon for (..., 2) points (boundary counts as inside)."""
        return points_in_polygon(np.asarray(xy, float), self.polygon_enu_m)

    def in_band(self, z_m) -> np.ndarray:
        """Altitudes (...,) [m] within [min_alt_m, max_alt_m] (1e-9 m of rounding allowed)."""
        z = np.asarray(z_m, float)
        return (z >= self.min_alt_m - 1e-9) & (z <= self.max_alt_m + 1e-9)

    def contains(self, points_enu) -> np.ndarray:
        """Inside the polygon and within [min_alt_m, max_alt_m] for (..., 3) points."""
        p = np.asarray(points_enu, float)
        return self.in_band(p[..., 2]) & self.contains_xy(p[..., :2])

    def distance_to_edge_m(self, xy) -> np.ndarray:
        """Horizontal distance from points (..., 2) to the polygon boundary [m]."""
        return self.distance_to_each_edge_m(xy).min(axis=-1)

    def distance_to_each_edge_m(self, xy) -> np.ndarray:
        """Horizontal distance from points (..., 2) to each edge (vertex i -> i + 1) [m]: (..., E)."""
        return distance_to_segments_m(np.asarray(xy, float), np.vstack([self.polygon_enu_m, self.polygon_enu_m[:1]]))


@dataclass(frozen=True)
class Cylinder:
    """A building: vertical cylinder from the ground (z = 0) to ``height_m``."""

    center_enu_m: np.ndarray  # (2,) east, north
    radius_m: float
    height_m: float
    known: bool = True
    appears_at_s: float = 0.0
    name: str = ""
    kind: str = field(default="cylinder", init=False)


@dataclass(frozen=True)
class Encounter:
    at_s: float
    range_m: float
    bearing_deg: float


@dataclass(frozen=True)
class Sphere:
    """An aircraft: a sphere flying a polyline, or spawned by an encounter relative to the UAV."""

    radius_m: float
    speed_mps: float
    path_enu_m: np.ndarray | None = None  # (M, 3)
    loop: bool = False
    start_s: float = 0.0
    encounter: Encounter | None = None
    name: str = ""
    kind: str = field(default="sphere", init=False)
    known: bool = field(default=False, init=False)


Obstacle = Cylinder | Sphere


@dataclass(frozen=True)
class Scenario:
    name: str
    source: str
    frame: LocalFrame
    home_lat_deg: float
    home_lon_deg: float
    home_alt_amsl_m: float
    fence: Fence
    entry_enu_m: np.ndarray  # (3,)
    uav: UavLimits
    camera: Camera
    sensor: SensorSpec
    planner: PlannerParams
    wind: Wind
    obstacles: tuple[Obstacle, ...]
    arbiter: str = "mdp"
    warnings: tuple[str, ...] = ()
    # The dotted keys the operator set over the file (``--set``): an explicit choice that nothing
    # tuned replaces (autonomy.mdp.configure keeps a set collision-risk threshold).
    set_keys: frozenset = frozenset()

    @property
    def known_cylinders(self) -> tuple[Cylinder, ...]:
        return tuple(o for o in self.obstacles if isinstance(o, Cylinder) and o.known and o.appears_at_s <= 0.0)

    @property
    def cylinders(self) -> tuple[Cylinder, ...]:
        return tuple(o for o in self.obstacles if isinstance(o, Cylinder))

    @property
    def spheres(self) -> tuple[Sphere, ...]:
        return tuple(o for o in self.obstacles if isinstance(o, Sphere))


# ---------------------------------------------------------------------------
# Polygon helpers (pure)
# ---------------------------------------------------------------------------


def polygon_area_m2(poly: np.ndarray) -> float:
    """Absolute shoelace area of a polygon (N, 2) [m^2]."""
    x, y = poly[:, 0], poly[:, 1]
    return abs(0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))))


def polygon_signed_area_m2(poly: np.ndarray) -> float:
    x, y = poly[:, 0], poly[:, 1]
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))


def points_in_polygon(points: np.ndarray, poly: np.ndarray) -> np.ndarray:
    """Even-odd point-in-polygon, vectorised over points (..., 2); boundary points count as inside."""
    pts = np.asarray(points, float)
    shape = pts.shape[:-1]
    p = pts.reshape(-1, 2)
    x, y = p[:, 0:1], p[:, 1:2]
    a = poly
    b = np.roll(poly, -1, axis=0)
    ax, ay, bx, by = a[:, 0], a[:, 1], b[:, 0], b[:, 1]
    crosses = (ay > y) != (by > y)
    with np.errstate(divide="ignore", invalid="ignore"):
        x_int = ax + (y - ay) * (bx - ax) / (by - ay)
    inside = np.count_nonzero(crosses & (x < x_int), axis=1) % 2 == 1
    on_edge = distance_to_polyline_m(p, np.vstack([poly, poly[:1]])) < 1e-6
    return (inside | on_edge).reshape(shape)


def distance_to_polyline_m(points: np.ndarray, polyline: np.ndarray) -> np.ndarray:
    """Distance from points (..., 2) to a polyline (M, 2) [m]."""
    return distance_to_segments_m(points, polyline).min(axis=-1)


def distance_to_segments_m(points: np.ndarray, polyline: np.ndarray) -> np.ndarray:
    """Distance from points (..., 2) to each segment of a polyline (M, 2): (..., M - 1) [m]."""
    pts = np.asarray(points, float)
    shape = pts.shape[:-1]
    p = pts.reshape(-1, 1, 2)
    a = polyline[:-1][None, :, :]
    ab = (polyline[1:] - polyline[:-1])[None, :, :]
    denom = np.maximum(np.einsum("...k,...k->...", ab, ab), 1e-300)
    t = np.clip(np.einsum("...k,...k->...", p - a, ab) / denom, 0.0, 1.0)
    closest = a + t[..., None] * ab
    return np.linalg.norm(p - closest, axis=-1).reshape(shape + (len(polyline) - 1,))


def _orient(ax, ay, bx, by, cx, cy) -> np.ndarray:
    """Sign of the turn a -> b -> c (1 left, -1 right, 0 within 1e-9 m^2: collinear), elementwise."""
    v = (bx - ax) * (cy - ay) - (by - ay) * (cx - ax)
    return np.where(np.abs(v) < 1e-9, 0.0, np.sign(v))


def _within_box(ax, ay, bx, by, cx, cy) -> np.ndarray:
    """Whether c lies in the bounding box of segment a-b (1e-9 m slack), elementwise."""
    return ((np.minimum(ax, bx) - 1e-9 <= cx) & (cx <= np.maximum(ax, bx) + 1e-9)
            & (np.minimum(ay, by) - 1e-9 <= cy) & (cy <= np.maximum(ay, by) + 1e-9))


def _segment_crosses(p1, p2, q1: np.ndarray, q2: np.ndarray) -> np.ndarray:
    """Whether segment p1-p2 meets each segment q1[k]-q2[k] (touching and collinear overlap count) (K,)."""
    ax, ay, bx, by = p1[0], p1[1], p2[0], p2[1]
    cx, cy, dx, dy = q1[:, 0], q1[:, 1], q2[:, 0], q2[:, 1]
    o1, o2 = _orient(ax, ay, bx, by, cx, cy), _orient(ax, ay, bx, by, dx, dy)
    o3, o4 = _orient(cx, cy, dx, dy, ax, ay), _orient(cx, cy, dx, dy, bx, by)
    return (((o1 != o2) & (o3 != o4))
            | ((o1 == 0) & _within_box(ax, ay, bx, by, cx, cy))
            | ((o2 == 0) & _within_box(ax, ay, bx, by, dx, dy))
            | ((o3 == 0) & _within_box(cx, cy, dx, dy, ax, ay))
            | ((o4 == 0) & _within_box(cx, cy, dx, dy, bx, by)))


def inset_polygon(poly: np.ndarray, distance_m) -> np.ndarray | None:
    """The polygon (N, 2), counter-clockwise, with edge i (vertex i -> i+1) moved ``distance_m``
    (a number, or one per edge) inward, corners mitred.

    None when the result is degenerate (the inset swallows the polygon or turns it inside out,
    as it can for deep concave notches): the caller must then refuse, not fly a wrong fence.
    """
    p = np.asarray(poly, float)
    n = len(p)
    dist = np.broadcast_to(np.asarray(distance_m, float), (n,)).copy()
    if np.all(dist <= 0):
        return p.copy()
    dist = np.maximum(dist, 0.0)
    q = np.roll(p, -1, axis=0)
    d = q - p
    length = np.linalg.norm(d, axis=1)
    inward = np.column_stack([-d[:, 1], d[:, 0]]) / length[:, None]  # left normal: inside for CCW
    a = p + dist[:, None] * inward  # offset edge i: a[i] + t d[i]
    out = np.empty_like(p)
    for i in range(n):
        j = (i - 1) % n  # edges j (ending at vertex i) and i (starting there)
        den = d[j, 0] * d[i, 1] - d[j, 1] * d[i, 0]
        if abs(den) < 1e-9 * length[i] * length[j]:
            out[i] = p[i] + max(dist[i], dist[j]) * inward[i]  # collinear edges
            continue
        w = a[i] - a[j]
        t = (w[0] * d[i, 1] - w[1] * d[i, 0]) / den
        out[i] = a[j] + t * d[j]
    if polygon_problem(out) is not None or polygon_signed_area_m2(out) <= 1.0:
        return None
    # An offset edge pointing against its original has been turned inside out.
    if np.any(np.einsum("ij,ij->i", np.roll(out, -1, axis=0) - out, d) <= 0):
        return None
    # Every vertex must have moved inward: an edge flipped by the offset would put it outside.
    if not np.all(points_in_polygon(out, p)):
        return None
    return out


def polygon_problem(poly: np.ndarray) -> str | None:
    """Why a polygon (N, 2) is not a simple polygon, or None."""
    n = len(poly)
    if n < 3:
        return f"needs at least 3 points, got {n}"
    edges = np.linalg.norm(np.roll(poly, -1, axis=0) - poly, axis=1)
    if np.any(edges < 1e-6):
        i = int(np.argmin(edges))
        return f"points {i} and {(i + 1) % n} coincide"
    if polygon_area_m2(poly) < 1.0:
        return "has no area (collinear points)"
    # Each edge against every later edge but its neighbours, one row at a time (vectorised: a
    # 3000-point fence took 20 s pair by pair); the first crossing pair in (i, j) order is named.
    nxt = np.roll(poly, -1, axis=0)
    for i in range(n - 2):
        last = n - 1 if i == 0 else n  # edge n-1 closes the ring onto edge 0
        j = np.arange(i + 2, last)
        if not len(j):
            continue
        hit = _segment_crosses(poly[i], nxt[i], poly[j], nxt[j])
        if hit.any():
            k = int(j[int(np.argmax(hit))])
            return f"self-intersects (edge {i}-{(i + 1) % n} crosses edge {k}-{(k + 1) % n})"
    return None


# ---------------------------------------------------------------------------
# Parsing
# ---------------------------------------------------------------------------

_TABLE_KEYS: dict[str, dict[str, tuple[str, bool]]] = {
    # table -> key -> (type, required)
    "home": {"lat": ("lat", True), "lon": ("lon", True), "alt_amsl_m": ("float", True)},
    "geofence": {"polygon": ("polygon", True), "min_alt_m": ("float", True), "max_alt_m": ("float", True)},
    "entry": {"lat": ("lat", True), "lon": ("lon", True), "alt_m": ("float", True)},
    "uav": {
        "cruise_speed_mps": ("pos", True),
        "min_turn_radius_m": ("pos", True),
        "max_climb_rate_mps": ("pos", True),
        "max_climb_angle_deg": ("angle_pos", True),
        "max_roll_deg": ("roll", True),
        "max_pitch_deg": ("angle_pos", True),
        "min_pitch_deg": ("angle_neg", True),
        "l1_damping": ("pos", True),
        "l1_period_s": ("pos", True),
        "takeoff_breakoff_min_alt_m": ("nonneg", False),
    },
    "camera": {"fov_deg": ("fov", True), "survey_alt_m": ("pos", True)},
    "sensor": {"range_m": ("pos", True), "rate_hz": ("pos", True), "position_sigma_m": ("nonneg", True)},
    "planner": {
        "collision_risk_threshold": ("unit_open", True),
        "milestones": ("milestones", True),
        "prm_neighbors": ("pos_int", True),
        "safety_clearance_m": ("nonneg", True),
        "revisit_penalty": ("nonneg", True),
        "seed": ("nonneg_int", True),
        "strategy": ("strategy", False),
        "grid_resolution_m": ("pos", False),
        "samples": ("pos_int", False),
        "tracking_margin_m": ("nonneg", False),
        "fence_margin_m": ("nonneg", False),
        "l1_turn_radius": ("bool", False),
        "coverage_target": ("unit_open", False),
    },
    "wind": {"speed_mps": ("nonneg", True), "from_deg": ("float", True)},
}
_REQUIRED_TABLES = ("home", "geofence", "entry", "uav", "camera", "sensor", "planner")
_TOP_KEYS = {"schema", "name", "obstacle", "arbiter", *_TABLE_KEYS}
_CYLINDER_KEYS = {"kind", "lat", "lon", "radius_m", "height_m", "known", "appears_at_s", "name"}
_SPHERE_KEYS = {"kind", "radius_m", "speed_mps", "path", "loop", "start_s", "encounter", "name"}
_ENCOUNTER_KEYS = {"at_s", "range_m", "bearing_deg"}
STRATEGIES = ("prm", "lawnmower")
ARBITERS = ("rules", "mdp")
# Physical sanity bounds: a typo of a few orders of magnitude must not pass.
_MAX_DISTANCE_M = 100_000.0
_MAX_ALT_M = 10_000.0  # the top of the altitude band, above home
# Memory and time bounds of what a scenario makes the planner and the flight report allocate (a
# 0.01 m grid asked for 643 TiB; 2 m on dtu-paper ran out of 4 GB): the risk grid (~2 s to build at
# the bound) and the 5 m coverage raster (the bound: a 20 x 20 km box).
MAX_RISK_GRID_CELLS = 2_000_000
MAX_COVERAGE_CELLS = 16_000_000


class _Reader:
    def __init__(self, source: str):
        self.source = source

    def fail(self, key: str, problem: str) -> ScenarioError:
        return ScenarioError(self.source, key, problem)

    def number(self, key: str, value: Any) -> float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise self.fail(key, f"expected a number, got {type(value).__name__} {value!r}")
        v = float(value)
        if not math.isfinite(v):
            raise self.fail(key, f"must be finite, got {value!r}")
        if abs(v) > 1e9:
            raise self.fail(key, f"out of range: {value!r}")
        return v

    def integer(self, key: str, value: Any) -> int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise self.fail(key, f"expected an integer, got {type(value).__name__} {value!r}")
        return int(value)

    def boolean(self, key: str, value: Any) -> bool:
        if not isinstance(value, bool):
            raise self.fail(key, f"expected true or false, got {value!r}")
        return value

    def typed(self, key: str, kind: str, value: Any):
        if kind == "float":
            return self.number(key, value)
        if kind == "lat":
            v = self.number(key, value)
            if not -90.0 <= v <= 90.0:
                raise self.fail(key, f"latitude must be within [-90, 90], got {v}")
            return v
        if kind == "lon":
            v = self.number(key, value)
            if not -180.0 <= v <= 180.0:
                raise self.fail(key, f"longitude must be within [-180, 180], got {v}")
            return v
        if kind == "pos":
            v = self.number(key, value)
            if v <= 0.0:
                raise self.fail(key, f"must be > 0, got {v}")
            if v > _MAX_DISTANCE_M:
                raise self.fail(key, f"implausibly large: {v}")
            return v
        if kind == "nonneg":
            v = self.number(key, value)
            if v < 0.0:
                raise self.fail(key, f"must be >= 0, got {v}")
            return v
        if kind == "angle_pos":
            v = self.number(key, value)
            if not 0.0 < v < 90.0:
                raise self.fail(key, f"must be within (0, 90) degrees, got {v}")
            return v
        if kind == "angle_neg":
            v = self.number(key, value)
            if not -90.0 < v < 0.0:
                raise self.fail(key, f"must be within (-90, 0) degrees, got {v}")
            return v
        if kind == "roll":
            v = self.number(key, value)
            if not 0.0 < v < 85.0:
                raise self.fail(key, f"must be within (0, 85) degrees, got {v}")
            return v
        if kind == "fov":
            v = self.number(key, value)
            if not 0.0 < v < 180.0:
                raise self.fail(key, f"must be within (0, 180) degrees, got {v}")
            return v
        if kind == "unit_open":
            v = self.number(key, value)
            if not 0.0 < v < 1.0:
                raise self.fail(key, f"must be within (0, 1), got {v}")
            return v
        if kind == "int":
            return self.integer(key, value)
        if kind == "nonneg_int":
            v = self.integer(key, value)
            if v < 0:
                raise self.fail(key, f"must be >= 0, got {v}")
            return v
        if kind == "pos_int":
            v = self.integer(key, value)
            if v <= 0:
                raise self.fail(key, f"must be a positive integer, got {v}")
            return v
        if kind == "milestones":
            if value == "auto":
                return None
            if isinstance(value, str):
                raise self.fail(key, f'expected a positive integer or "auto", got {value!r}')
            v = self.integer(key, value)
            if v <= 0:
                raise self.fail(key, f"must be a positive integer or \"auto\", got {v}")
            return v
        if kind == "bool":
            return self.boolean(key, value)
        if kind == "strategy":
            if value not in STRATEGIES:
                raise self.fail(key, f"must be one of {', '.join(STRATEGIES)}, got {value!r}")
            return value
        if kind == "polygon":
            if not isinstance(value, list):
                raise self.fail(key, "expected a list of [lat, lon] pairs")
            if len(value) > 10_000:
                raise self.fail(key, "too many points (> 10000)")
            pts = []
            for i, pair in enumerate(value):
                if not isinstance(pair, list) or len(pair) != 2:
                    raise self.fail(f"{key}[{i}]", f"expected [lat, lon], got {pair!r}")
                pts.append((self.typed(f"{key}[{i}]", "lat", pair[0]), self.typed(f"{key}[{i}]", "lon", pair[1])))
            if len(pts) < 3:
                raise self.fail(key, f"needs at least 3 points, got {len(pts)}")
            return pts
        raise AssertionError(kind)

    def table(self, name: str, data: Any, required: bool = True) -> dict[str, Any] | None:
        spec = _TABLE_KEYS[name]
        if data is None:
            if required:
                raise self.fail(f"[{name}]", "missing table")
            return None
        if not isinstance(data, dict):
            raise self.fail(name, f"expected a table, got {type(data).__name__}")
        for k in data:
            if k not in spec:
                raise self.fail(f"{name}.{k}", f"unknown key (expected one of: {', '.join(spec)})")
        out: dict[str, Any] = {}
        for k, (kind, req) in spec.items():
            if k not in data:
                if req:
                    raise self.fail(f"{name}.{k}", "missing key")
                continue
            out[k] = self.typed(f"{name}.{k}", kind, data[k])
        return out


BUILTIN_SCENARIOS_DIR = Path(__file__).resolve().parent / "data" / "scenarios"
DEFAULT_SCENARIO = "dtu-paper"


def builtin_scenario_path(name: str = DEFAULT_SCENARIO) -> Path:
    """Path of a scenario shipped with the package (``dtu-paper``, ``wide-834x577``)."""
    return BUILTIN_SCENARIOS_DIR / f"{name}.toml"


def resolve_scenario_path(arg: str | None) -> Path:
    """A command-line scenario argument: a file path, or the name of a built-in scenario, or None for the default."""
    if arg is None:
        return builtin_scenario_path()
    p = Path(arg)
    if p.exists() or p.suffix == ".toml":
        return p
    builtin = builtin_scenario_path(arg)
    return builtin if builtin.exists() else p


def load_scenario(path: str | Path, overrides: dict[str, Any] | None = None, trust_turn_radius: bool = False) -> Scenario:
    """Read, validate and convert a scenario file. Raises ScenarioError (one line) on any problem."""
    p = Path(path)
    source = str(path)
    try:
        raw = p.read_bytes()
    except OSError as exc:
        raise ScenarioError(source, "-", f"cannot read file: {exc.strerror or exc}") from None
    try:
        text = raw.decode("utf-8-sig")  # a byte-order mark (Windows editors write one) is not TOML
    except UnicodeDecodeError:
        raise ScenarioError(source, "-", "not UTF-8 text") from None
    return parse_scenario(text, source=source, overrides=overrides, trust_turn_radius=trust_turn_radius)


def parse_scenario(
    text: str,
    source: str = "<scenario>",
    overrides: dict[str, Any] | None = None,
    trust_turn_radius: bool = False,
) -> Scenario:
    """Parse scenario TOML text; ``overrides`` maps dotted keys ("planner.seed") to values."""
    r = _Reader(source)
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(source, "-", f"not valid TOML: {exc}") from None
    for dotted, value in (overrides or {}).items():
        apply_override(data, dotted, value, r)
    return _build(data, r, trust_turn_radius, frozenset(overrides or ()))


def scenario_from_dict(
    data: dict, source: str = "<scenario>", overrides: dict[str, Any] | None = None, trust_turn_radius: bool = False
) -> Scenario:
    """Validate and convert an already-parsed scenario mapping (as tomllib returns it)."""
    import copy

    d = copy.deepcopy(data)
    r = _Reader(source)
    for dotted, value in (overrides or {}).items():
        apply_override(d, dotted, value, r)
    return _build(d, r, trust_turn_radius, frozenset(overrides or ()))


def parse_override(text: str) -> tuple[str, Any]:
    """``KEY=VALUE`` from the command line; VALUE parsed as TOML when it can be, else a string."""
    if "=" not in text:
        raise ScenarioError("--set", text, "expected KEY=VALUE")
    key, _, value = text.partition("=")
    key = key.strip()
    if not key:
        raise ScenarioError("--set", text, "empty key")
    try:
        parsed = tomllib.loads(f"v = {value.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        parsed = value.strip()
    return key, parsed


def apply_override(data: dict, dotted: str, value: Any, r: _Reader | None = None) -> None:
    r = r or _Reader("--set")
    parts = dotted.split(".")
    if parts[0] not in _TOP_KEYS or parts[0] == "obstacle":
        raise r.fail(dotted, "unknown key for --set")
    node = data
    for part in parts[:-1]:
        nxt = node.get(part)
        if nxt is None:
            nxt = node[part] = {}
        if not isinstance(nxt, dict):
            raise r.fail(dotted, "cannot set a key inside a non-table")
        node = nxt
    node[parts[-1]] = value


def _build(data: dict, r: _Reader, trust_turn_radius: bool, set_keys: frozenset = frozenset()) -> Scenario:
    for k in data:
        if k not in _TOP_KEYS:
            raise r.fail(k, f"unknown key (expected one of: {', '.join(sorted(_TOP_KEYS))})")
    if "schema" not in data:
        raise r.fail("schema", "missing key")
    schema = r.integer("schema", data["schema"])
    if schema != SCHEMA_VERSION:
        raise r.fail("schema", f"unsupported schema version {schema} (this program reads {SCHEMA_VERSION})")
    if "name" not in data:
        raise r.fail("name", "missing key")
    if not isinstance(data["name"], str) or not data["name"].strip():
        raise r.fail("name", "expected a non-empty string")
    arbiter = data.get("arbiter", "mdp")
    if arbiter not in ARBITERS:
        raise r.fail("arbiter", f"must be one of {', '.join(ARBITERS)}, got {arbiter!r}")

    tables = {name: r.table(name, data.get(name), required=name in _REQUIRED_TABLES) for name in _TABLE_KEYS}
    home, fence_t, entry_t = tables["home"], tables["geofence"], tables["entry"]
    frame = LocalFrame(home["lat"], home["lon"], home["alt_amsl_m"])

    # Fence polygon in ENU, counter-clockwise.
    latlon = fence_t["polygon"]
    lats = np.array([p[0] for p in latlon])
    lons = np.array([p[1] for p in latlon])
    e, n, _ = frame.to_enu(lats, lons, np.zeros_like(lats))
    poly = np.column_stack([e, n])
    if len(poly) > 3 and np.linalg.norm(poly[0] - poly[-1]) < 1e-6:
        poly = poly[:-1]  # an explicitly closed ring is accepted
        latlon = latlon[:-1]
    if np.max(np.linalg.norm(poly, axis=1)) > _MAX_DISTANCE_M:
        raise r.fail("geofence.polygon", f"lies more than {_MAX_DISTANCE_M / 1000:.0f} km from home")
    problem = polygon_problem(poly)
    if problem:
        raise r.fail("geofence.polygon", problem)
    if polygon_signed_area_m2(poly) < 0:
        poly = poly[::-1].copy()
        latlon = latlon[::-1]
    if fence_t["min_alt_m"] >= fence_t["max_alt_m"]:
        raise r.fail("geofence.min_alt_m", f"must be below max_alt_m ({fence_t['min_alt_m']} >= {fence_t['max_alt_m']})")
    if fence_t["min_alt_m"] < 0:
        raise r.fail("geofence.min_alt_m", f"must be >= 0 (metres above home), got {fence_t['min_alt_m']}")
    if fence_t["max_alt_m"] > _MAX_ALT_M:
        raise r.fail("geofence.max_alt_m", f"implausibly high: {fence_t['max_alt_m']:g} m above home (at most {_MAX_ALT_M:g})")
    span = np.ptp(poly, axis=0)
    cells = float(np.prod(np.maximum(1.0, np.ceil(span / 5.0))))
    if cells > MAX_COVERAGE_CELLS:
        raise r.fail("geofence.polygon", f"spans {span[0] / 1000:.1f} x {span[1] / 1000:.1f} km: its 5 m coverage raster "
                     f"would hold {cells:.3g} cells, at most {MAX_COVERAGE_CELLS:.3g} (about 20 x 20 km)")
    fence = Fence(poly, tuple((float(a), float(b)) for a, b in latlon), fence_t["min_alt_m"], fence_t["max_alt_m"])

    entry = frame.point_to_enu(entry_t["lat"], entry_t["lon"], entry_t["alt_m"])
    if not fence.contains_xy(entry[:2]):
        raise r.fail("entry", f"lies outside the geofence polygon (by {float(fence.distance_to_edge_m(entry[:2])):.3g} m)")
    if not fence.min_alt_m <= entry_t["alt_m"] <= fence.max_alt_m:
        raise r.fail("entry.alt_m", f"{entry_t['alt_m']} is outside the altitude band [{fence.min_alt_m}, {fence.max_alt_m}]")

    u = tables["uav"]
    warnings: list[str] = []
    physical = physical_turn_radius_m(u["cruise_speed_mps"], u["max_roll_deg"])
    radius = u["min_turn_radius_m"]
    if radius < physical - 1e-6:
        if trust_turn_radius:
            warnings.append(
                f"uav.min_turn_radius_m = {radius:g} m is tighter than {physical:.1f} m, the radius "
                f"{u['cruise_speed_mps']:g} m/s at {u['max_roll_deg']:g} deg of bank allows; trusted as given (--trust-turn-radius)"
            )
        else:
            warnings.append(
                f"uav.min_turn_radius_m = {radius:g} m is tighter than {physical:.1f} m, the radius "
                f"{u['cruise_speed_mps']:g} m/s at {u['max_roll_deg']:g} deg of bank allows; planning with {physical:.1f} m "
                "(pass --trust-turn-radius to keep the declared value)"
            )
            radius = physical
    airframe_radius = radius
    guidance = l1_turn_radius_m(u["cruise_speed_mps"], u["l1_period_s"], u["l1_damping"])
    use_l1 = bool((data.get("planner") or {}).get("l1_turn_radius", False))
    if not trust_turn_radius and guidance > radius + 1e-6 and not use_l1:
        warnings.append(
            f"L1 guidance with l1_period_s = {u['l1_period_s']:g} follows no circle tighter than {guidance:.1f} m at "
            f"{u['cruise_speed_mps']:g} m/s: the autopilot flies the planned {radius:.1f} m turns wider (set "
            "planner.l1_turn_radius = true to plan with it)"
        )
    if not trust_turn_radius and guidance > radius + 1e-6 and use_l1:
        warnings.append(
            f"planning with a turn radius of {guidance:.1f} m: the tightest circle L1 guidance with "
            f"l1_period_s = {u['l1_period_s']:g} and l1_damping = {u['l1_damping']:g} can follow at "
            f"{u['cruise_speed_mps']:g} m/s (its reference point must reach the path: L1 <= 2 R)"
        )
        radius = guidance
    uav = UavLimits(
        cruise_speed_mps=u["cruise_speed_mps"],
        min_turn_radius_m=radius,
        max_climb_rate_mps=u["max_climb_rate_mps"],
        max_climb_angle_deg=u["max_climb_angle_deg"],
        max_roll_deg=u["max_roll_deg"],
        max_pitch_deg=u["max_pitch_deg"],
        min_pitch_deg=u["min_pitch_deg"],
        l1_damping=u["l1_damping"],
        l1_period_s=u["l1_period_s"],
        declared_turn_radius_m=u["min_turn_radius_m"],
        airframe_turn_radius_m=airframe_radius,
        takeoff_breakoff_min_alt_m=u.get("takeoff_breakoff_min_alt_m", UavLimits.takeoff_breakoff_min_alt_m),
    )
    if u["max_climb_rate_mps"] >= u["cruise_speed_mps"]:
        raise r.fail("uav.max_climb_rate_mps", "must be below cruise_speed_mps")

    cam_t = tables["camera"]
    camera = Camera(cam_t["fov_deg"], cam_t["survey_alt_m"])
    if not fence.min_alt_m <= camera.survey_alt_m <= fence.max_alt_m:
        raise r.fail(
            "camera.survey_alt_m", f"{camera.survey_alt_m} is outside the altitude band [{fence.min_alt_m}, {fence.max_alt_m}]"
        )
    s = tables["sensor"]
    sensor = SensorSpec(s["range_m"], s["rate_hz"], s["position_sigma_m"])
    pl = tables["planner"]
    planner = PlannerParams(
        collision_risk_threshold=pl["collision_risk_threshold"],
        milestones=pl["milestones"],
        prm_neighbors=pl["prm_neighbors"],
        safety_clearance_m=pl["safety_clearance_m"],
        revisit_penalty=pl["revisit_penalty"],
        seed=pl["seed"],
        strategy=pl.get("strategy", "prm"),
        grid_resolution_m=pl.get("grid_resolution_m"),
        samples=pl.get("samples", 600),
        tracking_margin_m=pl.get("tracking_margin_m", 5.0),
        fence_margin_m=pl.get("fence_margin_m", 0.0),
        l1_turn_radius=pl.get("l1_turn_radius", False),
        coverage_target=pl.get("coverage_target", 0.90),
    )
    if planner.milestones is not None and planner.milestones > 500:
        raise r.fail("planner.milestones", f"at most 500, got {planner.milestones}")
    if planner.prm_neighbors > 1000:
        raise r.fail("planner.prm_neighbors", f"at most 1000, got {planner.prm_neighbors}")
    if planner.samples > 20_000:
        raise r.fail("planner.samples", f"at most 20000, got {planner.samples}")
    _check_risk_grid(r, fence, planner, uav)
    w = tables["wind"]
    wind = Wind(w["speed_mps"], w["from_deg"]) if w else Wind()
    if wind.speed_mps >= uav.cruise_speed_mps:
        raise r.fail("wind.speed_mps", "must be below uav.cruise_speed_mps (the aircraft could not make headway)")

    obstacles = _obstacles(data.get("obstacle", []), r, frame)
    return Scenario(
        name=data["name"],
        source=r.source,
        frame=frame,
        home_lat_deg=home["lat"],
        home_lon_deg=home["lon"],
        home_alt_amsl_m=home["alt_amsl_m"],
        fence=fence,
        entry_enu_m=entry,
        uav=uav,
        camera=camera,
        sensor=sensor,
        planner=planner,
        wind=wind,
        obstacles=obstacles,
        arbiter=arbiter,
        warnings=tuple(warnings),
        set_keys=set_keys,
    )


def _check_risk_grid(r: _Reader, fence: Fence, planner: PlannerParams, uav: UavLimits) -> None:
    """The risk grid the planner will build (autonomy.risk.grid_layout: cubes of the resolution over
    the fence's box and altitude band) within MAX_RISK_GRID_CELLS, named by the key that sets it."""
    resolution = planner.grid_resolution_m or 2.0 * uav.grid_turn_radius_m
    span = np.append(np.ptp(fence.polygon_enu_m, axis=0), fence.max_alt_m - fence.min_alt_m)
    shape = np.maximum(1.0, np.ceil(span / resolution - 1e-9))
    cells = float(np.prod(shape))
    if cells <= MAX_RISK_GRID_CELLS:
        return
    coarsest = float((np.prod(span) / MAX_RISK_GRID_CELLS) ** (1.0 / 3.0))
    key = "planner.grid_resolution_m" if planner.grid_resolution_m else "geofence"
    raise r.fail(key, f"a {resolution:g} m risk grid over this fence and altitude band has {cells:.3g} cells "
                 f"({' x '.join(str(int(k)) for k in shape)}), at most {MAX_RISK_GRID_CELLS:.3g}: "
                 f"a resolution of {math.ceil(coarsest * 10.5) / 10:g} m or coarser")


def _obstacles(raw: Any, r: _Reader, frame: LocalFrame) -> tuple[Obstacle, ...]:
    if not isinstance(raw, list):
        raise r.fail("obstacle", "expected an array of tables ([[obstacle]])")
    if len(raw) > 10_000:
        raise r.fail("obstacle", "too many obstacles (> 10000)")
    out: list[Obstacle] = []
    for i, ob in enumerate(raw):
        key = f"obstacle[{i}]"
        if not isinstance(ob, dict):
            raise r.fail(key, "expected a table")
        kind = ob.get("kind")
        if kind is None:
            raise r.fail(f"{key}.kind", "missing key")
        name = ob.get("name", f"{kind}-{i}")
        if not isinstance(name, str):
            raise r.fail(f"{key}.name", "expected a string")
        if kind == "cylinder":
            for k in ob:
                if k not in _CYLINDER_KEYS:
                    raise r.fail(f"{key}.{k}", f"unknown key for a cylinder (expected one of: {', '.join(sorted(_CYLINDER_KEYS))})")
            for k in ("lat", "lon", "radius_m", "height_m"):
                if k not in ob:
                    raise r.fail(f"{key}.{k}", "missing key")
            lat = r.typed(f"{key}.lat", "lat", ob["lat"])
            lon = r.typed(f"{key}.lon", "lon", ob["lon"])
            radius = r.typed(f"{key}.radius_m", "pos", ob["radius_m"])
            height = r.typed(f"{key}.height_m", "pos", ob["height_m"])
            known = r.boolean(f"{key}.known", ob.get("known", True))
            appears = r.typed(f"{key}.appears_at_s", "nonneg", ob.get("appears_at_s", 0.0))
            e, n, _ = frame.to_enu(lat, lon, 0.0)
            center = np.array([float(e), float(n)])
            if np.linalg.norm(center) > _MAX_DISTANCE_M:
                raise r.fail(key, f"lies more than {_MAX_DISTANCE_M / 1000:.0f} km from home")
            out.append(Cylinder(center, radius, height, known, appears, name))
        elif kind == "sphere":
            for k in ob:
                if k not in _SPHERE_KEYS:
                    raise r.fail(f"{key}.{k}", f"unknown key for a sphere (expected one of: {', '.join(sorted(_SPHERE_KEYS))})")
            for k in ("radius_m", "speed_mps"):
                if k not in ob:
                    raise r.fail(f"{key}.{k}", "missing key")
            radius = r.typed(f"{key}.radius_m", "pos", ob["radius_m"])
            speed = r.typed(f"{key}.speed_mps", "nonneg", ob["speed_mps"])
            has_path, has_enc = "path" in ob, "encounter" in ob
            if has_path == has_enc:
                raise r.fail(key, "a sphere needs exactly one of path or encounter")
            if has_path:
                if "encounter" in ob:
                    raise r.fail(f"{key}.encounter", "not allowed with path")
                path_raw = ob["path"]
                if not isinstance(path_raw, list) or len(path_raw) < 1 or len(path_raw) > 10_000:
                    raise r.fail(f"{key}.path", "expected a list of 1 to 10000 [lat, lon, alt_m] points")
                pts = []
                for j, pt in enumerate(path_raw):
                    pk = f"{key}.path[{j}]"
                    if not isinstance(pt, list) or len(pt) != 3:
                        raise r.fail(pk, f"expected [lat, lon, alt_m], got {pt!r}")
                    pts.append(
                        (r.typed(pk, "lat", pt[0]), r.typed(pk, "lon", pt[1]), r.typed(pk, "float", pt[2]))
                    )
                arr = np.array(pts)
                e, n, u = frame.to_enu(arr[:, 0], arr[:, 1], arr[:, 2])
                path = np.column_stack([e, n, u])
                loop = r.boolean(f"{key}.loop", ob.get("loop", False))
                start = r.typed(f"{key}.start_s", "nonneg", ob.get("start_s", 0.0))
                out.append(Sphere(radius, speed, path_enu_m=path, loop=loop, start_s=start, name=name))
            else:
                for k in ("loop", "start_s"):
                    if k in ob:
                        raise r.fail(f"{key}.{k}", "only allowed with path")
                enc = ob["encounter"]
                if not isinstance(enc, dict):
                    raise r.fail(f"{key}.encounter", "expected a table {at_s, range_m, bearing_deg}")
                for k in enc:
                    if k not in _ENCOUNTER_KEYS:
                        raise r.fail(f"{key}.encounter.{k}", "unknown key (expected at_s, range_m, bearing_deg)")
                for k in _ENCOUNTER_KEYS:
                    if k not in enc:
                        raise r.fail(f"{key}.encounter.{k}", "missing key")
                encounter = Encounter(
                    r.typed(f"{key}.encounter.at_s", "nonneg", enc["at_s"]),
                    r.typed(f"{key}.encounter.range_m", "pos", enc["range_m"]),
                    r.typed(f"{key}.encounter.bearing_deg", "float", enc["bearing_deg"]),
                )
                out.append(Sphere(radius, speed, encounter=encounter, name=name))
        else:
            raise r.fail(f"{key}.kind", f'must be "cylinder" or "sphere", got {kind!r}')
    return tuple(out)


def with_planner(scenario: Scenario, **changes: Any) -> Scenario:
    """A copy of the scenario with planner parameters changed (for sweeps and tests)."""
    return replace(scenario, planner=replace(scenario.planner, **changes))
