"""Local planner: conflict detection along the flown path and dodge points (paper, "Obstacle Path Adjustment").

Conventions: local ENU metres (x east, y north, z up), yaw counter-clockwise
from east (as in autonomy.dubins), times in seconds from "now".

Conflict detection
------------------
The aircraft's future track is the polyline position -> path[0] -> path[1] ...
flown at ``speed_mps`` and sampled in time (``step_s``).  Static obstacles
(an ObstacleSet: buildings, incl. newly detected ones) conflict where the
sampled track comes within ``buffer_m`` of their surface.  A moving obstacle
(sphere) is propagated at constant velocity; its radius is inflated by
``K_SIGMA`` standard deviations of its horizontal position, the variance
growing with a random-walk process noise: sigma^2(t) = lambda_max(P_xy) + Q t.

Static dodge (Eq. 22-31), in vector form
----------------------------------------
Yaw option: the tangent points from a point p to the circle of radius
R_buff = R_obst + d_buff (Eq. 27; raised to R_min, as the paper does, so that
the R_min fillet flown at a dodge corner stays outside the buffer circle) are
T = c + R (cos(a) u +/- sin(a) n), u = (p - c)/|p - c|, n = u rotated by +90 deg,
cos(a) = R / |p - c| -- no slopes.  A single tangent point is not a dodge:
the segment from it to a target behind the obstacle re-enters the circle.
The dodge points are the corners of the polygon circumscribing the arc of the
buffer circle between the start's tangent point and the target's tangent
point on the same side (one corner -- the intersection of the two tangents --
when the arc is <= 90 deg, more otherwise), so every segment is tangent to
or outside the buffer circle.  The aircraft cannot take the new bearing
instantly: turning at R_min through delta off its heading ends
R_min (1 - cos delta) inside the new line, toward the obstacle, so the circle
is grown by that transient (fixed-point iteration).
Pitch option: over the top at z_dodge = h_obst + d_buff (Eq. 30), from the
entry to the exit of the start->target line's horizontal chord through the
circle R_obst + d_buff; feasible when the climb fits max_flight_path_angle,
the descent after it fits max_descent_angle and z_dodge is under the fence
ceiling.  The feasible option with the smaller angle change from the direct
start->target line wins (Eq. 24, 28), a tie goes to yaw.  Every candidate is
checked with autonomy.validate.check_path (fence, clearance of every segment
and fillet arc to every obstacle of ``world``, the fillet rule at R_min, the
climb limits).  When a candidate hits another building, the buildings are
merged into one enclosing circle and the dodge is recomputed (overlapping
buildings).

Dynamic dodge (Eq. 32-35)
-------------------------
The aircraft is modelled as flying toward each dodge point the way a point
mass pursues it at R_min: turn at R_min from the current heading onto the
bearing, then straight.  Each step evaluates, vectorised, a fan of candidate
bearings (yaw plane) or flight-path angles (pitch plane, altitude clipped to
the fence band) against the obstacle predicted forward at constant velocity
with the inflated radius, keeps those whose predicted clearance stays >=
d_buff, and takes the one closest to the bearing of the target (right turn
preferred by ``RIGHT_BIAS_RAD``, as pilots do, so head-on encounters resolve
consistently; ``prefer_side`` keeps the side of a previous solution).  The
next dodge point is where that candidate passes closest to the obstacle;
dodge points are added until the direct course from the last one to the
target is clear (the paper's termination rule).

Errors found in the paper's geometry
------------------------------------
* The appendix's tangency condition: for y = m x + c through (x_i, y_i) to
  touch the circle, (m X - Y)^2 = R^2 (1 + m^2), i.e.
  m^2 (X^2 - R^2) - 2 m X Y + Y^2 - R^2 = 0.  The paper's quadratic
  m^2 (R^2 - X^2) - 2 m X Y - Y^2 + R^2 = 0 flips the sign of the linear
  term relative to the others, so its roots (and m_p = -1/m, Eq. 29) are the
  mirror images of the true slopes: the "tangent points" it yields are not on
  tangent lines (checked numerically in tests/test_local.py).
* Eq. 25-26 take cos/sin(atan(m_p)), which loses the quadrant: the dodge point
  always has x >= x_o, so a tangent point west of the obstacle is never
  produced; atan(m_p) is undefined when the radius to the tangent point is
  vertical (denominator 0) and m is infinite when the tangent is vertical
  (X^2 = R^2): north-south geometry breaks down.  Eq. 33-35 (m_q) repeat the
  same form in the pitch plane.
* Eq. 22 (psi = pi/2 - atan(dy/dx)) and Eq. 25 (cot^-1) also lose the
  quadrant and divide by zero for x_f = x_i; Eq. 23 and 31 measure the
  flight-path angle against the north difference y_f - y_i instead of the
  horizontal distance; Eq. 31's y_dodge = y_o - R_buff assumes an approach
  from the south along the y axis.
* Typographical: "R{buff}", "R_{buff)^2}" and an unbalanced parenthesis in
  Eq. 29, "y_{dogde}" in Eq. 35; theta_init / theta_initial and psi_iniital
  are the same quantities under different names.
* The tangent point alone is not a dodge (see above): the segment from it to
  the target crosses the buffer circle whenever the target is behind the
  obstacle, which is the only case that needs a dodge.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np

from .errors import InfeasibleDodgeError
from .scenario import Cylinder, Fence, UavLimits
from .validate import check_path
from .world import ObstacleSet, World

K_SIGMA = 3.0  # inflation of a moving obstacle's radius [standard deviations]
PROCESS_NOISE_M2PS = 1.0  # random-walk growth of the position variance [m^2/s]
RIGHT_BIAS_RAD = math.radians(5.0)  # preference for a right (clockwise) dodge
_MAX_ARC_PIECE_RAD = math.pi / 2.0  # largest arc one dodge corner may circumscribe
_DYN_YAW_STEP_RAD = math.radians(4.0)
_DYN_PITCH_STEPS = 13
_DYN_DT_S = 0.25
_DYN_MAX_POINTS = 6


@dataclass(frozen=True)
class MovingObstacle:
    """A tracked aircraft: sphere at ``pos_m`` moving at ``vel_mps`` with position covariance ``pos_cov`` [m^2]."""

    pos_m: np.ndarray
    vel_mps: np.ndarray
    radius_m: float
    pos_cov: np.ndarray = field(default_factory=lambda: np.zeros((3, 3)))
    id: int | str = 0

    def sigma_h_m(self, t_s) -> np.ndarray:
        """Horizontal position std after ``t_s`` seconds of prediction [m]."""
        p = np.asarray(self.pos_cov, float)[:2, :2]
        var0 = float(np.linalg.eigvalsh(0.5 * (p + p.T)).max()) if np.any(p) else 0.0
        return np.sqrt(max(var0, 0.0) + PROCESS_NOISE_M2PS * np.maximum(np.asarray(t_s, float), 0.0))


@dataclass(frozen=True)
class Conflict:
    """A predicted violation of the buffer around one obstacle.

    ``miss_distance_m`` is the predicted minimum surface distance of the track
    to the obstacle's mean position (radius not inflated); ``path_index`` is
    the index into ``path_m`` of the waypoint being flown toward at ``t_s``.
    """

    obstacle_id: int | str
    kind: str  # "static" | "dynamic"
    t_s: float
    t_closest_s: float
    miss_distance_m: float
    path_index: int
    point_m: np.ndarray


@dataclass(frozen=True)
class DodgeResult:
    """Dodge points to insert before the target; ``side`` +1 left (ccw), -1 right, 0 none / pitch."""

    status: str  # "ok"
    kind: str  # "yaw" | "pitch" | "none" (direct course already clear)
    points_m: np.ndarray  # (K, 3)
    delta_angle_rad: float
    length_m: float
    side: int = 0


# -- geometry helpers -----------------------------------------------------------------------


def _wrap(a):
    return (np.asarray(a, float) + math.pi) % (2.0 * math.pi) - math.pi


def tangent_points_m(p_xy, centre_xy, radius_m) -> np.ndarray:
    """Tangent points from p to the circle (centre, radius): (..., 2, 2) [m], vector form (no slopes).

    Row 0 lies left of the ray p -> centre, row 1 right.  A point on the circle
    is its own (double) tangent point; a point inside has none (NaN).
    """
    p = np.asarray(p_xy, float)
    c = np.asarray(centre_xy, float)
    d = p - c
    l = np.linalg.norm(d, axis=-1)[..., None]
    u = d / np.maximum(l, 1e-12)
    n = np.stack([-u[..., 1], u[..., 0]], axis=-1)
    r = np.asarray(radius_m, float)[..., None] if np.ndim(radius_m) else radius_m
    with np.errstate(invalid="ignore"):
        ca = r / l
        sa = np.sqrt(1.0 - ca**2)
    base = c + r * ca * u
    # Ray p -> centre is -u; its left normal is -n.
    return np.stack([base - r * sa * n, base + r * sa * n], axis=-2)


def segment_circle_clear(a_xy, b_xy, centre_xy, radius_m) -> bool:
    """Whether the segment a -> b stays outside (or on) the circle."""
    a, b, c = (np.asarray(v, float) for v in (a_xy, b_xy, centre_xy))
    ab = b - a
    t = np.clip(np.dot(c - a, ab) / max(np.dot(ab, ab), 1e-12), 0.0, 1.0)
    return float(np.linalg.norm(a + t * ab - c)) >= radius_m - 1e-9


def _enclose(c1, r1, c2, r2):
    """Smallest circle enclosing two circles (centre, radius)."""
    d = float(np.linalg.norm(c2 - c1))
    if d + r2 <= r1:
        return c1, r1
    if d + r1 <= r2:
        return c2, r2
    big = 0.5 * (d + r1 + r2)
    return c1 + (big - r1) * (c2 - c1) / d, big


def _unbounded_world(obstacles: ObstacleSet) -> World:
    big = 1e7
    poly = np.array([[-big, -big], [big, -big], [big, big], [-big, big]])
    return World(Fence(poly, (), -1e9, 1e9), obstacles)


def _polyline_length_m(points) -> float:
    return float(np.linalg.norm(np.diff(points, axis=0), axis=1).sum())


# -- conflict detection ---------------------------------------------------------------------


def track_samples(position_m, path_m, speed_mps: float, horizon_s: float, step_s: float = 0.25):
    """The time-parametrised track position -> path[0] -> ...: (times (T,), points (T,3), path_index (T,))."""
    poly = np.vstack([np.asarray(position_m, float)[None], np.asarray(path_m, float).reshape(-1, 3)])
    seg = np.linalg.norm(np.diff(poly, axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    t = np.arange(0.0, horizon_s + 1e-9, step_s)
    s = speed_mps * t
    keep = s <= cum[-1] + 1e-9
    t, s = t[keep], s[keep]
    pts = np.column_stack([np.interp(s, cum, poly[:, k]) for k in range(3)])
    idx = np.clip(np.searchsorted(cum, s, side="right") - 1, 0, max(len(seg) - 1, 0))
    return t, pts, idx


def detect_conflicts(
    position_m,
    velocity_mps,
    path_m,
    speed_mps: float | None,
    static: ObstacleSet,
    moving: Sequence[MovingObstacle] = (),
    buffer_m: float = 3.0,
    horizon_s: float = 20.0,
    *,
    step_s: float = 0.25,
    static_ids: Sequence | None = None,
) -> tuple[Conflict, ...]:
    """Predicted buffer violations along the track, sorted by time of first violation.

    ``path_m`` (M, 3): the remaining waypoints, path[0] the active target.
    ``speed_mps``: ground speed along the track (None: |velocity_mps|).
    Static ids default to the index in ``static`` (cylinders, then spheres);
    moving obstacles are identified by their ``id``.  Vectorised over time
    samples x obstacles.
    """
    v = float(np.linalg.norm(velocity_mps)) if speed_mps is None else float(speed_mps)
    if v <= 0 or len(np.asarray(path_m).reshape(-1, 3)) == 0:
        return ()
    t, pts, idx = track_samples(position_m, path_m, v, horizon_s, step_s)
    if len(t) == 0:
        return ()
    out: list[Conflict] = []
    ids = list(static_ids) if static_ids is not None else list(range(static.count))
    if static.count:
        d = static.signed_distance_each_m(pts)  # (T, O)
        _collect(out, d, d, buffer_m, t, pts, idx, ids, "static")
    if moving:
        pos = np.array([m.pos_m for m in moving], float)  # (S, 3)
        vel = np.array([m.vel_mps for m in moving], float)
        rad = np.array([m.radius_m for m in moving], float)
        sig = np.stack([m.sigma_h_m(t) for m in moving], axis=1)  # (T, S)
        centres = pos[None] + t[:, None, None] * vel[None]  # (T, S, 3)
        d = np.linalg.norm(pts[:, None, :] - centres, axis=-1) - rad  # mean surface distance
        _collect(out, d - K_SIGMA * sig, d, buffer_m, t, pts, idx, [m.id for m in moving], "dynamic")
    return tuple(sorted(out, key=lambda c: c.t_s))


def conflicts_on_track(
    t_s,
    pos_m,
    index,
    static: ObstacleSet,
    moving: Sequence[MovingObstacle] = (),
    buffer_m: float = 3.0,
    *,
    static_ids: Sequence | None = None,
) -> tuple[Conflict, ...]:
    """Buffer violations along a sampled track (e.g. a predicted flight), sorted by time.

    ``t_s`` (T,) seconds from now, ``pos_m`` (T, 3), ``index`` (T,) the path waypoint flown
    toward at each sample (becomes Conflict.path_index).  Same semantics as detect_conflicts,
    which samples the ideal polyline instead.
    """
    t = np.asarray(t_s, float)
    pts = np.asarray(pos_m, float)
    idx = np.asarray(index, int)
    out: list[Conflict] = []
    ids = list(static_ids) if static_ids is not None else list(range(static.count))
    if static.count and len(t):
        d = static.signed_distance_each_m(pts)
        _collect(out, d, d, buffer_m, t, pts, idx, ids, "static")
    if moving and len(t):
        pos = np.array([m.pos_m for m in moving], float)
        vel = np.array([m.vel_mps for m in moving], float)
        rad = np.array([m.radius_m for m in moving], float)
        sig = np.stack([m.sigma_h_m(t) for m in moving], axis=1)
        centres = pos[None] + t[:, None, None] * vel[None]
        d = np.linalg.norm(pts[:, None, :] - centres, axis=-1) - rad
        _collect(out, d - K_SIGMA * sig, d, buffer_m, t, pts, idx, [m.id for m in moving], "dynamic")
    return tuple(sorted(out, key=lambda c: c.t_s))


def _collect(out, d_check, d_mean, buffer_m, t, pts, idx, ids, kind):
    bad = d_check < buffer_m
    for j in np.nonzero(bad.any(axis=0))[0]:
        first = int(np.argmax(bad[:, j]))
        k = int(np.argmin(d_mean[:, j]))
        out.append(Conflict(ids[j], kind, float(t[first]), float(t[k]), float(d_mean[k, j]), int(idx[first]), pts[first].copy()))


# -- static dodge ---------------------------------------------------------------------------


def _yaw_candidate(p, heading_rad, f, centre, radius_m, side, uav):
    """Circumscribed-polygon dodge around (centre, radius) passing with the obstacle on ``side``.

    side +1: the aircraft circulates counter-clockwise (obstacle on its left,
    passes right of it); -1 clockwise.  Returns points (K,3) or None.
    """
    rmin = uav.min_turn_radius_m
    r = radius_m
    lp = float(np.linalg.norm(p[:2] - centre))
    lf = float(np.linalg.norm(f[:2] - centre))
    pts = None
    for _ in range(4):
        r_use = min(r, lp, lf)
        tp = tangent_points_m(p[:2], centre, r_use)
        tf = tangent_points_m(f[:2], centre, r_use)
        # Circulating clockwise (side -1): left of the ray p->c at the start, right of ray f->c at the target.
        ts = tp[0] if side < 0 else tp[1]
        te = tf[1] if side < 0 else tf[0]
        bs = math.atan2(ts[1] - centre[1], ts[0] - centre[0])
        be = math.atan2(te[1] - centre[1], te[0] - centre[0])
        phi = ((be - bs) * side) % (2.0 * math.pi)
        if phi > math.pi + 1e-9 or not np.all(np.isfinite(ts)) or not np.all(np.isfinite(te)):
            return None
        k = max(1, int(math.ceil(phi / _MAX_ARC_PIECE_RAD - 1e-9)))
        ang = bs + side * (np.arange(k) + 0.5) * phi / k
        rv = r_use / math.cos(phi / (2 * k))
        xy = centre + rv * np.column_stack([np.cos(ang), np.sin(ang)])
        # Initial-turn transient: turning at R_min onto the new bearing ends R_min (1 - cos delta) inside it.
        b0 = math.atan2(xy[0, 1] - p[1], xy[0, 0] - p[0])
        delta0 = abs(float(_wrap(b0 - heading_rad)))
        grow = rmin * (1.0 - math.cos(min(delta0, math.pi / 2)))
        pts = xy
        if r >= radius_m + grow - 1e-6 or r_use < r:
            break
        r = radius_m + grow
    poly_xy = np.vstack([p[:2], pts, f[:2]])
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(poly_xy, axis=0), axis=1))])
    z = p[2] + (f[2] - p[2]) * s[1:-1] / max(s[-1], 1e-12)
    return np.column_stack([pts, z])


def _pitch_candidate(p, f, centre, radius_m, top_m, uav, ceiling_m):
    """Over-the-top dodge at ``top_m`` across the horizontal chord of the start->target line; None if unfit."""
    dh = f[:2] - p[:2]
    L = float(np.linalg.norm(dh))
    if L < 1e-9:
        return None
    u = dh / L
    w = centre - p[:2]
    along = float(w @ u)
    perp2 = float(w @ w) - along**2
    if perp2 >= radius_m**2:
        return np.zeros((0, 3))
    half = math.sqrt(radius_m**2 - perp2)
    s_in, s_out = along - half, along + half
    if top_m > ceiling_m + 1e-9 or s_in <= 1e-6 or s_out >= L - 1e-6:
        return None
    if top_m - p[2] > s_in * math.tan(uav.max_flight_path_angle_rad) + 1e-9:
        return None
    if top_m - f[2] > (L - s_out) * math.tan(uav.max_descent_angle_rad) + 1e-9:
        return None
    zs = max(top_m, p[2] + (f[2] - p[2]) * s_in / L)
    return np.array([[*(p[:2] + s_in * u), zs], [*(p[:2] + s_out * u), max(top_m, p[2] + (f[2] - p[2]) * s_out / L)]])


def _flight_path_angle(a, b) -> float:
    return math.atan2(b[2] - a[2], float(np.linalg.norm(b[:2] - a[:2])))


def plan_static_dodge(
    start_m,
    heading_rad: float,
    target_m,
    obstacle: Cylinder,
    *,
    d_buff_m: float,
    uav: UavLimits,
    world: World | None = None,
) -> DodgeResult:
    """Dodge points around a building between ``start_m`` and ``target_m`` (Eq. 22-31, vector form).

    Returns kind "none" with no points when the direct line already clears
    R_obst + d_buff (and the top).  Target or start closer than R_obst + d_buff
    to the building (horizontally, below its top + d_buff) raises
    InfeasibleDodgeError: no dodge can keep the buffer there; the global
    planner must amend the path.  When either is between R_obst + d_buff and
    R_min, the dodge circle is shrunk to pass through it (the fillet rule then
    decides).
    """
    p = np.asarray(start_m, float)
    f = np.asarray(target_m, float)
    c = np.asarray(obstacle.center_enu_m, float)
    checker = world if world is not None else _unbounded_world(ObstacleSet())
    checker = checker.with_obstacles([obstacle])
    ceiling = world.fence.max_alt_m if world is not None else math.inf
    r_obst, h_obst = float(obstacle.radius_m), float(obstacle.height_m)
    tall = h_obst + d_buff_m
    for name, q in (("start", p), ("target", f)):
        if np.linalg.norm(q[:2] - c) < r_obst + d_buff_m - 1e-9 and q[2] < tall - 1e-9:
            raise InfeasibleDodgeError(f"{name} {q.round(1).tolist()} is inside the {d_buff_m:g} m buffer of the obstacle at {c.round(1).tolist()}")
    direct = np.vstack([p, f])
    if checker.segment_clearance_m(p[None], f[None])[0] >= d_buff_m:
        return DodgeResult("ok", "none", np.zeros((0, 3)), 0.0, _polyline_length_m(direct))

    bearing_direct = math.atan2(f[1] - p[1], f[0] - p[0])
    fpa_direct = _flight_path_angle(p, f)
    candidates = []  # (delta, kind_rank, length, kind, points, side)
    cluster = [(c, r_obst, h_obst)]
    centre, radius, top = c, r_obst, h_obst
    for _merge in range(4):
        # Geometry of every option first (cheap); then validate in order of preference, stop at the first valid.
        r_buff = max(radius + d_buff_m, uav.min_turn_radius_m)
        options = []
        for side in (-1, +1):
            pts = _yaw_candidate(p, heading_rad, f, centre, r_buff, side, uav)
            if pts is not None and len(pts):
                delta = abs(float(_wrap(math.atan2(pts[0, 1] - p[1], pts[0, 0] - p[0]) - bearing_direct)))
                options.append((delta, 0, _polyline_length_m(np.vstack([p, pts, f])), "yaw", pts, side))
        pts = _pitch_candidate(p, f, centre, radius + d_buff_m, top + d_buff_m, uav, ceiling)
        if pts is not None and len(pts):
            delta = abs(_flight_path_angle(p, pts[0]) - fpa_direct)
            options.append((delta, 1, _polyline_length_m(np.vstack([p, pts, f])), "pitch", pts, 0))
        options.sort(key=lambda x: (round(x[0], 9), x[1], x[2]))
        hit_others = []
        for opt in options:
            poly = np.vstack([p, opt[4], f])
            if not check_path(poly, checker, uav, d_buff_m):
                candidates.append(opt)
                break
            if opt[3] == "yaw":
                hit_others.append(poly)
        if candidates or not hit_others or not len(checker.obstacles.cyl_radius_m):
            break
        # Merge the buildings the yaw candidates ran into with the cluster and try again.
        o = checker.obstacles
        added = False
        for poly in hit_others:
            samples = _densify(poly, 2.0)
            d = o.signed_distance_each_m(samples)[:, : len(o.cyl_radius_m)].min(axis=0)
            for j in np.nonzero(d < d_buff_m - 1e-6)[0]:
                key = (tuple(o.cyl_xy_m[j]), float(o.cyl_radius_m[j]))
                if any(tuple(cc) == key[0] and rr == key[1] for cc, rr, _ in cluster):
                    continue
                cluster.append((o.cyl_xy_m[j].copy(), float(o.cyl_radius_m[j]), float(o.cyl_height_m[j])))
                added = True
        if not added:
            break
        centre, radius = cluster[0][0], cluster[0][1]
        for cc, rr, _ in cluster[1:]:
            centre, radius = _enclose(centre, radius, cc, rr)
        top = max(h for _, _, h in cluster)
    if not candidates:
        raise InfeasibleDodgeError(
            f"no yaw or pitch dodge around the obstacle at {c.round(1).tolist()} fits R_min, the climb limit and the fence"
        )
    delta, _, length, kind, pts, side = min(candidates, key=lambda x: (round(x[0], 9), x[1], x[2]))
    return DodgeResult("ok", kind, pts, float(delta), float(length), int(side))


def _densify(poly, step_m):
    out = []
    for a, b in zip(poly[:-1], poly[1:]):
        n = max(2, int(math.ceil(np.linalg.norm(b - a) / step_m)) + 1)
        out.append(a + np.linspace(0.0, 1.0, n)[:, None] * (b - a))
    return np.vstack(out)


# -- dynamic dodge --------------------------------------------------------------------------


def turn_then_straight_m(p0, psi0, speed_mps, radius_m, psi_c, gamma_c, t_s, z_band=(-math.inf, math.inf)):
    """Positions of a point mass turning at ``radius_m`` from ``psi0`` onto each ``psi_c``, then straight.

    Returns (x, y, z), each (N, T) [m] (z (1, T) when every gamma is equal),
    and the turn durations (N,) [s].  The
    horizontal speed is V cos(gamma), the altitude changes at V sin(gamma)
    clipped to the band.  This is exactly the path of a point mass pursuing a
    point on the final straight line at a bounded turn rate.
    """
    psi_c = np.asarray(psi_c, float)[:, None]
    gamma = np.asarray(gamma_c, float)[:, None]
    t = np.asarray(t_s, float)[None, :]
    d = (psi_c - psi0 + math.pi) % (2.0 * math.pi) - math.pi
    s = np.sign(d)
    cos_g = np.cos(gamma)
    vh = speed_mps * cos_g
    t_turn = np.abs(d) * (radius_m / vh)
    tt = np.minimum(t, t_turn)
    # Arc about the centre p0 + s R n(psi0): displacement along / across (left +) the initial heading.
    # (A straight start has t_turn = 0, so tt = 0 and the arc terms vanish.)
    if np.ptp(gamma) == 0.0:
        # One turn rate for all: trig of the time grid and of the turn ends only (T + N evaluations, not N T).
        omega = float(vh[0, 0]) / radius_m
        in_turn = t < t_turn
        sin_a = np.where(in_turn, np.sin(omega * t), np.sin(omega * t_turn))
        cos_a = np.where(in_turn, np.cos(omega * t), np.cos(omega * t_turn))
    else:
        ang = tt * (vh / radius_m)
        sin_a, cos_a = np.sin(ang), np.cos(ang)
    along = radius_m * sin_a
    across = (s * radius_m) * (1.0 - cos_a)
    run = (t - tt) * vh
    c0, s0 = math.cos(psi0), math.sin(psi0)
    x = p0[0] + along * c0 - across * s0 + run * np.cos(psi_c)
    y = p0[1] + along * s0 + across * c0 + run * np.sin(psi_c)
    if np.ptp(gamma) == 0.0:
        z = np.minimum(np.maximum(p0[2] + (speed_mps * math.sin(float(gamma[0, 0]))) * t, z_band[0]), z_band[1])
    else:
        z = np.minimum(np.maximum(p0[2] + (speed_mps * np.sin(gamma)) * t, z_band[0]), z_band[1])
    return (x, y, z), t_turn[:, 0]


def _dynamic_sequence(p, psi, speed, target, moving, d_buff_m, uav, z_band, horizon_s, mode, prefer_side):
    """Dodge points for one plane ("yaw" | "pitch"); returns (points, delta, side) or None if it does not converge."""
    R = uav.min_turn_radius_m
    fpa_up, fpa_dn = uav.max_flight_path_angle_rad, uav.max_descent_angle_rad
    o0 = np.asarray(moving.pos_m, float)
    w = np.asarray(moving.vel_mps, float)
    # Time samples: fine while the encounter is near, coarser later; each sample's step sets its margin.
    t_rel = np.concatenate([np.arange(0.0, 8.0, _DYN_DT_S), np.arange(8.0, horizon_s + 1e-9, 2 * _DYN_DT_S)])
    gaps = np.diff(t_rel)
    dt_rel = np.maximum(np.concatenate([gaps[:1], gaps]), np.concatenate([gaps, gaps[-1:]]))
    var0 = float(moving.sigma_h_m(0.0)) ** 2
    v_rel = speed + float(np.linalg.norm(w))
    sample_margin_all = (v_rel * dt_rel / 2.0) ** 2 / (2.0 * (moving.radius_m + d_buff_m))
    p = p.copy()
    t_abs = 0.0
    points = []
    first_delta = None
    first_side = 0
    if mode == "yaw":
        offs = np.arange(-math.pi + _DYN_YAW_STEP_RAD, math.pi, _DYN_YAW_STEP_RAD)
    else:
        gam = np.linspace(-fpa_dn, fpa_up, _DYN_PITCH_STEPS)
    for k in range(_DYN_MAX_POINTS + 1):
        b = math.atan2(target[1] - p[1], target[0] - p[0])
        dist_h = float(np.linalg.norm(target[:2] - p[:2]))
        g_t = float(np.clip(math.atan2(target[2] - p[2], max(dist_h, 1e-9)), -fpa_dn, fpa_up))
        if mode == "yaw":
            # After the first dodge point, courses more than 90 deg off the target are not worth evaluating.
            fan = offs if k == 0 else offs[np.abs(offs) <= math.pi / 2]
            psi_c = np.concatenate([[b], b + fan])
            gamma_c = np.full(len(psi_c), g_t)
            dev = np.concatenate([[0.0], fan])
        else:
            psi_c = np.full(len(gam) + 1, b)
            gamma_c = np.concatenate([[g_t], gam])
            dev = gamma_c - g_t
        keep = t_rel <= horizon_s - t_abs + 1e-9
        t = t_rel[keep]
        sample_margin = sample_margin_all[keep]
        if len(t) < 2:
            return None
        reach = int(np.searchsorted(t, dist_h / speed + 1e-9)) + 1
        t = t[: max(reach, 2)]  # do not look beyond reaching the target on the direct course
        sample_margin = sample_margin[: len(t)]
        (x, y, z), t_turn = turn_then_straight_m(p, psi, speed, R, psi_c, gamma_c, t, z_band)
        ta = t_abs + t
        r_eff = moving.radius_m + d_buff_m + K_SIGMA * np.sqrt(var0 + PROCESS_NOISE_M2PS * ta)
        # Sampling in time can miss the true minimum by at most (v_rel dt / 2)^2 / (2 r): add it.
        r_eff = r_eff + sample_margin
        margin = np.sqrt((x - (o0[0] + ta * w[0])) ** 2 + (y - (o0[1] + ta * w[1])) ** 2 + (z - (o0[2] + ta * w[2])) ** 2) - r_eff
        clear = margin.min(axis=1) >= 0.0
        if clear[0]:
            break  # the course from here to the target is clear of the predicted obstacle
        if k == _DYN_MAX_POINTS:
            return None
        cost = np.abs(dev)
        if mode == "yaw":
            turn_dir = np.sign(_wrap(psi_c - psi))
            bias = RIGHT_BIAS_RAD if prefer_side is None else math.pi / 2
            want = -1 if prefer_side is None else prefer_side
            cost = cost + np.where(turn_dir == want, 0.0, bias)
        cost = np.where(clear, cost, np.inf)
        j = int(np.argmin(cost))
        if not np.isfinite(cost[j]):
            return None
        # Next dodge point: where the candidate passes the obstacle, on its straight part.
        i_ca = int(np.argmin(margin[j]))
        i_min = int(np.searchsorted(t, t_turn[j] + 0.5))
        i = min(max(i_ca, i_min, 1), len(t) - 1)
        if first_delta is None:
            first_delta = float(abs(dev[j]))
            first_side = int(np.sign(_wrap(psi_c[j] - psi))) if mode == "yaw" else 0
        p = np.array([x[j, i], y[j, i], z[min(j, len(z) - 1), i]])
        points.append(p)
        psi = float(psi_c[j]) if t[i] >= t_turn[j] else float(psi + np.sign(_wrap(psi_c[j] - psi)) * speed * math.cos(gamma_c[j]) * t[i] / R)
        t_abs += float(t[i])
    pts = np.array(points).reshape(-1, 3)
    return pts, (first_delta or 0.0), first_side


def plan_dynamic_dodge(
    start_m,
    heading_rad: float,
    speed_mps: float,
    target_m,
    moving: MovingObstacle,
    *,
    d_buff_m: float,
    uav: UavLimits,
    world: World | None = None,
    horizon_s: float = 20.0,
    prefer_side: int | None = None,
) -> DodgeResult:
    """A sequence of dodge points around a moving sphere (Eq. 32-35), yaw or pitch plane.

    ``prefer_side`` (+1 left, -1 right) keeps the side of a previous solution
    as the daemon recomputes every step; None prefers right.  Kind "none"
    means the course to the target is already clear.  Static obstacles and
    the fence of ``world`` are checked on the resulting polyline.  Raises
    InfeasibleDodgeError when neither plane gives a clear sequence.
    """
    p = np.asarray(start_m, float)
    f = np.asarray(target_m, float)
    z_band = (world.fence.min_alt_m, world.fence.max_alt_m) if world is not None else (-math.inf, math.inf)
    static_world = None
    if world is not None:
        o = world.obstacles
        static_world = World(world.fence, ObstacleSet(o.cyl_xy_m, o.cyl_radius_m, o.cyl_height_m))
    results = []
    for rank, mode in enumerate(("yaw", "pitch")):
        r = _dynamic_sequence(p, heading_rad, speed_mps, f, moving, d_buff_m, uav, z_band, horizon_s, mode, prefer_side)
        if r is None:
            continue
        pts, delta, side = r
        poly = np.vstack([p, pts, f])
        if len(pts) == 0:
            return DodgeResult("ok", "none", pts, 0.0, _polyline_length_m(poly))
        if static_world is not None:
            a, b = poly[:-1], poly[1:]
            if (static_world.segment_clearance_m(a, b) < d_buff_m).any() or not static_world.segment_inside(a, b).all():
                continue
        results.append((delta, rank, _polyline_length_m(poly), mode, pts, side))
    if not results:
        raise InfeasibleDodgeError(
            f"no yaw or pitch dodge sequence clears the moving obstacle {moving.id!r} within {horizon_s:g} s"
        )
    delta, _, length, kind, pts, side = min(results, key=lambda x: (x[0], x[1], x[2]))
    return DodgeResult("ok", kind, pts, float(delta), float(length), int(side))


def dodge(
    conflict: Conflict,
    position_m,
    heading_rad: float,
    speed_mps: float,
    target_m,
    *,
    static: ObstacleSet,
    moving: Sequence[MovingObstacle] = (),
    d_buff_m: float,
    uav: UavLimits,
    world: World | None = None,
    horizon_s: float = 20.0,
    prefer_side: int | None = None,
) -> DodgeResult:
    """Dispatch a conflict from detect_conflicts (default ids) to the static or the dynamic dodge."""
    if conflict.kind == "dynamic":
        m = next(x for x in moving if x.id == conflict.obstacle_id)
        return plan_dynamic_dodge(
            position_m, heading_rad, speed_mps, target_m, m, d_buff_m=d_buff_m, uav=uav, world=world,
            horizon_s=horizon_s, prefer_side=prefer_side,
        )
    j = int(conflict.obstacle_id)
    nc = len(static.cyl_radius_m)
    if j < nc:
        cyl = Cylinder(static.cyl_xy_m[j].copy(), float(static.cyl_radius_m[j]), float(static.cyl_height_m[j]))
        return plan_static_dodge(position_m, heading_rad, target_m, cyl, d_buff_m=d_buff_m, uav=uav, world=world)
    # A static sphere: the dynamic dodge with zero velocity.
    m = MovingObstacle(static.sph_xyz_m[j - nc].copy(), np.zeros(3), float(static.sph_radius_m[j - nc]), id=j)
    return plan_dynamic_dodge(
        position_m, heading_rad, speed_mps, target_m, m, d_buff_m=d_buff_m, uav=uav, world=world,
        horizon_s=horizon_s, prefer_side=prefer_side,
    )
