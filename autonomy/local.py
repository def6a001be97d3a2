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
target is clear (the paper's termination rule).  The answer is that of
predicting every candidate at every time sample, but the work is lazy (see
_dynamic_sequence): candidates visited cheapest first, one violated sample
proves a candidate blocked, closed-form bounds of the straight part's
closest approach clear or prune runs of samples.  Of the two planes the
pitch one is computed first; the yaw one is followed only while it can
still win.  The static dodge likewise decides segment clearance from
closed-form bounds and leaves only close calls to the exact checks.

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

import bisect
import math
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np

from .errors import InfeasibleDodgeError
from .scenario import Cylinder, Fence, UavLimits
from .validate import _EPS_M as _CHECK_EPS_M
from .validate import arcs_clearance_inside, check_path, fillet_arcs_m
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
    return World(_UNBOUNDED_FENCE, obstacles)


_UNBOUNDED_BIG_M = 1e7
_UNBOUNDED_FENCE = Fence(np.array([[-_UNBOUNDED_BIG_M, -_UNBOUNDED_BIG_M], [_UNBOUNDED_BIG_M, -_UNBOUNDED_BIG_M],
                                   [_UNBOUNDED_BIG_M, _UNBOUNDED_BIG_M], [-_UNBOUNDED_BIG_M, _UNBOUNDED_BIG_M]]), (), -1e9, 1e9)
_UNBOUNDED_FENCE.polygon_enu_m.flags.writeable = False


# -- clearance decided from bounds ------------------------------------------------------------
# ObstacleSet.segment_clearance_m runs a golden-section search for every segment-cylinder pair it
# has no closed form for.  Most questions a dodge asks are far from their threshold; they are
# answered here from closed-form bounds on the same quantity, and only the close calls go to
# segment_clearance_m itself, so the answers are the same.
#   lower: the signed distance to a cylinder is >= max(radial, axial) at every point, so its minimum
#          along a segment is >= max(min radial, min axial) >= max(d_2D - r, z_lo - h, -z_hi);
#   upper: segment_clearance_m returns at most its values at the ends and the middle, and at most
#          the true minimum + its tolerance (convex function, golden section exact to tol).
_SEG_TOL_M = 0.05  # ObstacleSet.segment_clearance_m's default tolerance
_DECIDE_M = 1e-7  # a bound must clear the threshold by this much (rounding: ~1e-13 m)


def _cyl_sd(px, py, pz, cx, cy, r, h):
    radial = np.sqrt((px - cx) ** 2 + (py - cy) ** 2) - r
    axial = np.maximum(pz - h, -pz)
    return np.hypot(np.maximum(radial, 0.0), np.maximum(axial, 0.0)) + np.minimum(np.maximum(radial, axial), 0.0)


def _cyl_sd_scalar(px, py, pz, cx, cy, r, h):
    radial = math.hypot(px - cx, py - cy) - r
    axial = max(pz - h, -pz)
    return math.hypot(max(radial, 0.0), max(axial, 0.0)) + min(max(radial, axial), 0.0)


def _clearance_bounds_scalar(obstacles: ObstacleSet, a, b):
    """(lower, upper) bounds of segment_clearance_m per segment, in scalar arithmetic (few pairs)."""
    lows, highs = [], []
    cyls = list(zip(obstacles.cyl_xy_m[:, 0].tolist(), obstacles.cyl_xy_m[:, 1].tolist(),
                    obstacles.cyl_radius_m.tolist(), obstacles.cyl_height_m.tolist()))
    sphs = list(zip(obstacles.sph_xyz_m.tolist(), obstacles.sph_radius_m.tolist()))
    for (ax, ay, az), (bx, by, bz) in zip(a, b):
        ex, ey, ez = bx - ax, by - ay, bz - az
        lo = hi = math.inf
        for (sx, sy, sz), sr in sphs:
            l2 = ex * ex + ey * ey + ez * ez
            tt = min(max(((sx - ax) * ex + (sy - ay) * ey + (sz - az) * ez) / (l2 if l2 > 0.0 else 1.0), 0.0), 1.0)
            dd = math.sqrt((ax + tt * ex - sx) ** 2 + (ay + tt * ey - sy) ** 2 + (az + tt * ez - sz) ** 2) - sr
            lo, hi = min(lo, dd - 1e-9), min(hi, dd + 1e-9)
        z_lo, z_hi = min(az, bz), max(az, bz)
        l2 = ex * ex + ey * ey
        for cx, cy, r, h in cyls:
            tt = min(max(((cx - ax) * ex + (cy - ay) * ey) / (l2 if l2 > 0.0 else 1.0), 0.0), 1.0)
            qx, qy, qz = ax + tt * ex, ay + tt * ey, az + tt * ez
            d2 = math.hypot(qx - cx, qy - cy) - r
            lo = min(lo, max(d2, z_lo - h, -z_hi) - 1e-9)
            if z_lo >= 0.0 and z_hi <= h and d2 >= 1e-6:
                hi = min(hi, d2 + 1e-9)
            else:
                hi = min(hi, _cyl_sd_scalar(ax, ay, az, cx, cy, r, h), _cyl_sd_scalar(bx, by, bz, cx, cy, r, h),
                         _cyl_sd_scalar(ax + 0.5 * ex, ay + 0.5 * ey, az + 0.5 * ez, cx, cy, r, h),
                         _cyl_sd_scalar(qx, qy, qz, cx, cy, r, h) + (_SEG_TOL_M + 1e-3))
        lows.append(lo)
        highs.append(hi)
    return lows, highs


def _clearance_verdict(obstacles: ObstacleSet, a, b, thr):
    """Whether obstacles.segment_clearance_m(a, b) >= thr for every segment (thr scalar or (N,)):
    True / False when the bounds decide it, None for a close call (ask segment_clearance_m)."""
    n = len(a)
    if n == 0:
        return True
    n_obst = len(obstacles.cyl_radius_m) + len(obstacles.sph_radius_m)
    if n * n_obst <= 24:
        a = a.tolist() if isinstance(a, np.ndarray) else a
        b = b.tolist() if isinstance(b, np.ndarray) else b
        if not all(map(math.isfinite, (v for q in (*a, *b) for v in q))):
            return None
        thr_l = thr.tolist() if isinstance(thr, np.ndarray) else (list(thr) if isinstance(thr, (list, tuple)) else [float(thr)] * n)
        if n_obst == 0:
            return all(math.inf >= t_ for t_ in thr_l)
        lows, highs = _clearance_bounds_scalar(obstacles, a, b)
        if all(lo >= t + _DECIDE_M for lo, t in zip(lows, thr_l)):
            return True
        if any(hi < t - _DECIDE_M for hi, t in zip(highs, thr_l)):
            return False
        return None
    a = np.asarray(a, float)
    b = np.asarray(b, float)
    if not (np.isfinite(a).all() and np.isfinite(b).all()):
        return None
    thr = np.asarray(thr, float)
    if n_obst == 0:
        return bool(np.all(np.inf >= thr))
    lo = np.full(n, np.inf)
    hi = np.full(n, np.inf)
    if len(obstacles.sph_radius_m):
        ab = b - a
        l2 = np.einsum("nk,nk->n", ab, ab)[:, None]
        w = obstacles.sph_xyz_m[None] - a[:, None]
        tt = np.clip(np.einsum("nmk,nk->nm", w, ab) / np.where(l2 > 0.0, l2, 1.0), 0.0, 1.0)
        ds = np.linalg.norm(w - tt[..., None] * ab[:, None], axis=-1) - obstacles.sph_radius_m
        lo = np.minimum(lo, ds.min(axis=1) - 1e-9)
        hi = np.minimum(hi, ds.min(axis=1) + 1e-9)
    if len(obstacles.cyl_radius_m):
        cx, cy = obstacles.cyl_xy_m[:, 0], obstacles.cyl_xy_m[:, 1]
        r, h = obstacles.cyl_radius_m, obstacles.cyl_height_m
        ax, ay, az = a[:, :1], a[:, 1:2], a[:, 2:3]
        ex, ey, ez = b[:, :1] - ax, b[:, 1:2] - ay, b[:, 2:3] - az
        l2 = ex * ex + ey * ey
        tt = np.clip(((cx - ax) * ex + (cy - ay) * ey) / np.where(l2 > 0.0, l2, 1.0), 0.0, 1.0)  # (N, C)
        qx, qy = ax + tt * ex, ay + tt * ey
        d2 = np.sqrt((qx - cx) ** 2 + (qy - cy) ** 2) - r
        z_lo = np.minimum(az, az + ez)
        z_hi = np.maximum(az, az + ez)
        lo = np.minimum(lo, np.maximum(np.maximum(d2, z_lo - h), -z_hi).min(axis=1) - 1e-9)
        if (lo >= thr + _DECIDE_M).all():
            return True
        beside = (z_lo >= 0.0) & (z_hi <= h) & (d2 >= 1e-6)  # segment_clearance_m's closed form: d2 itself
        up = np.minimum(np.minimum(_cyl_sd(ax, ay, az, cx, cy, r, h), _cyl_sd(ax + ex, ay + ey, az + ez, cx, cy, r, h)),
                        _cyl_sd(ax + 0.5 * ex, ay + 0.5 * ey, az + 0.5 * ez, cx, cy, r, h))
        up = np.minimum(up, _cyl_sd(qx, qy, az + tt * ez, cx, cy, r, h) + (_SEG_TOL_M + 1e-3))
        hi = np.minimum(hi, np.where(beside, d2 + 1e-9, up).min(axis=1))
    if (lo >= thr + _DECIDE_M).all():
        return True
    if (hi < thr - _DECIDE_M).any():
        return False
    return None


def _segments_clear(world: World, a, b, thr) -> bool:
    """= not (world.segment_clearance_m(a, b) < thr).any()."""
    verdict = _clearance_verdict(world.obstacles, a, b, thr)
    if verdict is None:
        verdict = not bool((world.segment_clearance_m(a, b) < thr).any())
    return verdict


def _path_ok(waypoints_m, world: World, uav: UavLimits, clearance_m: float) -> bool:
    """= not check_path(waypoints_m, world, uav, clearance_m).

    The same tests in scalar arithmetic, cheapest first, stopping at the first violation; the
    clearance of segments and fillet chords from closed-form bounds (_clearance_verdict).  Any
    test that comes within rounding distance of its threshold is a close call: then check_path
    itself answers.
    """
    w = np.asarray(waypoints_m, float)
    if w.ndim != 2 or w.shape[1] != 3 or len(w) < 2:
        return False
    pts = w.tolist()
    if not all(map(math.isfinite, (v for q in pts for v in q))):
        return False
    exact = lambda: not check_path(w, world, uav, clearance_m)  # noqa: E731
    radius = uav.min_turn_radius_m
    climb_max = math.tan(uav.max_flight_path_angle_rad)
    descent_max = math.tan(uav.max_descent_angle_rad)
    lh, units = [], []
    for (ax, ay, az), (bx, by, bz) in zip(pts[:-1], pts[1:]):
        dx, dy = bx - ax, by - ay
        l = math.sqrt(dx * dx + dy * dy)
        if l < 1e-9:
            return False  # no horizontal extent
        slope = (bz - az) / l
        if slope > climb_max + 1e-9 or -slope > descent_max + 1e-9:
            return False
        lh.append(l)
        m = max(l, 1e-12)
        units.append((dx / m, dy / m))
    # Fillet tangent lengths R tan(dpsi / 2) and the turn rule t_i + t_i+1 <= L_h.
    tan_len = [0.0]
    dpsi = []
    for (ux1, uy1), (ux2, uy2) in zip(units[:-1], units[1:]):
        ang = math.acos(min(max(ux1 * ux2 + uy1 * uy2, -1.0), 1.0))
        dpsi.append(ang)
        tan_len.append(radius * math.tan(ang / 2.0) if ang < math.pi - 1e-9 else math.inf)
    tan_len.append(0.0)
    for i, l in enumerate(lh):
        over = tan_len[i] + tan_len[i + 1] - (l + 1e-6)
        if abs(over) < 1e-7:
            return exact()
        if over > 0.0:
            return False
    far_inside = world.fence is _UNBOUNDED_FENCE and max(abs(v) for q in pts for v in q) <= 1e6
    a, b = w[:-1], w[1:]
    if not far_inside and not (world.inside(w).all() and world.segment_inside(a, b).all()):
        return False
    verdict = _clearance_verdict(world.obstacles, a, b, clearance_m - _CHECK_EPS_M)
    if verdict is None:
        return exact()
    if not verdict:
        return False
    if len(pts) > 2:
        # Fillet arcs as validate.fillet_arcs_m builds them (chords every <= 10 deg).
        ca, cb, thr = [], [], []
        step = math.radians(10.0)
        for k, ang in enumerate(dpsi):
            i = k + 1
            if ang < 1e-9 or ang >= math.pi - 1e-9:
                continue
            t = radius * math.tan(ang / 2.0)
            (ux1, uy1), (ux2, uy2) = units[k], units[k + 1]
            px_, py_, pz_ = pts[i]
            t1x, t1y = px_ - t * ux1, py_ - t * uy1
            t2x, t2y = px_ + t * ux2, py_ + t * uy2
            sgn = 1.0 if ux1 * uy2 - uy1 * ux2 > 0 else -1.0
            cx, cy = t1x + radius * (-uy1 * sgn), t1y + radius * (ux1 * sgn)
            a0 = math.atan2(t1y - cy, t1x - cx)
            a1 = math.atan2(t2y - cy, t2x - cx)
            sweep = (a1 - a0 + math.pi) % (2 * math.pi) - math.pi
            n = max(2, int(math.ceil(abs(sweep) / step)) + 1)
            z_in = pz_ + (pts[i - 1][2] - pz_) * (t / max(lh[k], 1e-12))
            z_out = pz_ + (pts[i + 1][2] - pz_) * (t / max(lh[k + 1], 1e-12))
            sag = radius * (1.0 - math.cos(abs(sweep) / (n - 1) / 2.0))
            arc = [(cx + radius * math.cos(a0 + sweep * q / (n - 1)), cy + radius * math.sin(a0 + sweep * q / (n - 1)),
                    z_in + (z_out - z_in) * q / (n - 1)) for q in range(n)]
            ca.extend(arc[:-1])
            cb.extend(arc[1:])
            thr.extend([(clearance_m - _CHECK_EPS_M) + sag] * (n - 1))
        if ca:
            # An arc's clearance is its chords' minimum less its sagitta.
            verdict = _clearance_verdict(world.obstacles, ca, cb, thr)
            if verdict is None:
                return exact()
            if not verdict:
                return False
            if not (far_inside and max(abs(v) for q in ca for v in q[:2]) <= 1e6):
                arcs = fillet_arcs_m(w, radius)
                if not arcs_clearance_inside(arcs, world)[2].all():
                    return False
    return True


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
    # Obstacles the track cannot come within the buffer of are left out (they would give no
    # conflict): the track stays within `reach` of its first point (the triangle inequality).
    reach = float(np.sqrt(((pts - pts[0]) ** 2).sum(axis=1)).max()) if len(t) else 0.0
    if static.count and len(t):
        # The distance to a building is at least the horizontal distance to its axis less its radius.
        n_cyl = len(static.cyl_radius_m)
        kc = (np.sqrt(((static.cyl_xy_m - pts[0, :2]) ** 2).sum(axis=1)) - reach - static.cyl_radius_m
              < buffer_m + 1e-6)
        ks = (np.sqrt(((static.sph_xyz_m - pts[0]) ** 2).sum(axis=1)) - reach - static.sph_radius_m
              < buffer_m + 1e-6)
        if not (kc.all() and ks.all()):
            ids = [ids[j] for j in np.flatnonzero(kc)] + [ids[n_cyl + j] for j in np.flatnonzero(ks)]
            static = ObstacleSet(static.cyl_xy_m[kc], static.cyl_radius_m[kc], static.cyl_height_m[kc],
                                 static.sph_xyz_m[ks], static.sph_radius_m[ks])
        if static.count:
            d = static.signed_distance_each_m(pts)
            _collect(out, d, d, buffer_m, t, pts, idx, ids, "static")
    if moving and len(t):
        pos = np.array([m.pos_m for m in moving], float)
        vel = np.array([m.vel_mps for m in moving], float)
        rad = np.array([m.radius_m for m in moving], float)
        # An aircraft stays within |v| t_max of where it is, and its inflation is largest at t_max
        # (1e-6 m of slack for rounding).  Most tracks of a busy sky are far away.
        t_abs = float(np.abs(t).max())
        # (an upper bound of the inflation: Gershgorin's bound of the largest eigenvalue of the
        # symmetrised 2x2 covariance, no eigvalsh for obstacles that are far anyway)
        cov = np.array([np.asarray(m.pos_cov, float)[:2, :2] for m in moving]).reshape(-1, 2, 2)
        off = 0.5 * np.abs(cov[:, 0, 1] + cov[:, 1, 0])
        lam = np.maximum(np.abs(cov[:, 0, 0]), np.abs(cov[:, 1, 1])) + off
        sig_end = np.sqrt(lam + PROCESS_NOISE_M2PS * t_abs)
        lower = (np.sqrt(((pos - pts[0]) ** 2).sum(axis=1)) - reach - np.sqrt((vel ** 2).sum(axis=1)) * t_abs
                 - rad - K_SIGMA * sig_end)
        near = lower < buffer_m + 1e-6
        if not near.all():
            moving = [m for m, k in zip(moving, near) if k]
            if not moving:
                return tuple(sorted(out, key=lambda c: c.t_s))
            pos, vel, rad = pos[near], vel[near], rad[near]
        sig = _sigma_h_m(moving, t)
        centres = pos[None] + t[:, None, None] * vel[None]
        d = np.linalg.norm(pts[:, None, :] - centres, axis=-1) - rad
        _collect(out, d - K_SIGMA * sig, d, buffer_m, t, pts, idx, [m.id for m in moving], "dynamic")
    return tuple(sorted(out, key=lambda c: c.t_s))


def _sigma_h_m(moving: Sequence[MovingObstacle], t_s: np.ndarray) -> np.ndarray:
    """(T, M): ``MovingObstacle.sigma_h_m`` of every obstacle at the times ``t_s``, with one batched
    eigvalsh over the obstacles' 2x2 covariances (the same LAPACK routine per matrix, the same
    elementwise operations: equal to the per-obstacle calls, which cost most of a step with 20
    tracks)."""
    cov = np.array([np.asarray(m.pos_cov, float)[:2, :2] for m in moving]).reshape(-1, 2, 2)
    var0 = np.zeros(len(cov))
    nonzero = np.any(cov.reshape(len(cov), -1) != 0.0, axis=1)
    if nonzero.any():
        sym = 0.5 * (cov[nonzero] + np.swapaxes(cov[nonzero], 1, 2))
        var0[nonzero] = np.linalg.eigvalsh(sym).max(axis=1)
    grow = PROCESS_NOISE_M2PS * np.maximum(np.asarray(t_s, float), 0.0)
    return np.sqrt(np.maximum(var0, 0.0)[None, :] + grow[:, None])


def _collect(out, d_check, d_mean, buffer_m, t, pts, idx, ids, kind):
    bad = d_check < buffer_m
    for j in np.nonzero(bad.any(axis=0))[0]:
        first = int(np.argmax(bad[:, j]))
        k = int(np.argmin(d_mean[:, j]))
        out.append(Conflict(ids[j], kind, float(t[first]), float(t[k]), float(d_mean[k, j]), int(idx[first]), pts[first].copy()))


# -- static dodge ---------------------------------------------------------------------------


def _tangent_pair(px, py, cx, cy, r):
    """tangent_points_m for one point in scalar arithmetic (the same operations): ((left x, y), (right x, y))."""
    dx, dy = px - cx, py - cy
    l = math.sqrt(dx * dx + dy * dy)
    m = max(l, 1e-12)
    ux, uy = dx / m, dy / m
    nx, ny = -uy, ux
    ca = r / l if l else (math.inf if r else math.nan)
    q = 1.0 - ca * ca
    sa = math.sqrt(q) if q >= 0.0 else math.nan
    rca, rsa = r * ca, r * sa
    bx, by = cx + rca * ux, cy + rca * uy
    return (bx - rsa * nx, by - rsa * ny), (bx + rsa * nx, by + rsa * ny)


def _yaw_candidate(p, heading_rad, f, centre, radius_m, side, uav):
    """Circumscribed-polygon dodge around (centre, radius) passing with the obstacle on ``side``.

    side +1: the aircraft circulates counter-clockwise (obstacle on its left,
    passes right of it); -1 clockwise.  Returns points (K,3) or None.
    Scalar arithmetic (a handful of points: numpy's per-call cost dominated).
    """
    rmin = uav.min_turn_radius_m
    r = radius_m
    ccx, ccy = float(centre[0]), float(centre[1])
    px, py, fx, fy = float(p[0]), float(p[1]), float(f[0]), float(f[1])
    dp = np.array([px - ccx, py - ccy])
    df = np.array([fx - ccx, fy - ccy])
    lp = math.sqrt(float(dp.dot(dp)))  # = np.linalg.norm
    lf = math.sqrt(float(df.dot(df)))
    xy = None
    for _ in range(4):
        r_use = min(r, lp, lf)
        tp = _tangent_pair(px, py, ccx, ccy, r_use)
        tf = _tangent_pair(fx, fy, ccx, ccy, r_use)
        # Circulating clockwise (side -1): left of the ray p->c at the start, right of ray f->c at the target.
        ts = tp[0] if side < 0 else tp[1]
        te = tf[1] if side < 0 else tf[0]
        bs = math.atan2(ts[1] - ccy, ts[0] - ccx)
        be = math.atan2(te[1] - ccy, te[0] - ccx)
        phi = ((be - bs) * side) % (2.0 * math.pi)
        if phi > math.pi + 1e-9 or not all(map(math.isfinite, (*ts, *te))):
            return None
        k = max(1, int(math.ceil(phi / _MAX_ARC_PIECE_RAD - 1e-9)))
        rv = r_use / math.cos(phi / (2 * k))
        angs = [bs + side * (i + 0.5) * phi / k for i in range(k)]
        xy = [(ccx + rv * math.cos(a), ccy + rv * math.sin(a)) for a in angs]
        # Initial-turn transient: turning at R_min onto the new bearing ends R_min (1 - cos delta) inside it.
        b0 = math.atan2(xy[0][1] - py, xy[0][0] - px)
        delta0 = abs((b0 - heading_rad + math.pi) % (2.0 * math.pi) - math.pi)
        grow = rmin * (1.0 - math.cos(min(delta0, math.pi / 2)))
        if r >= radius_m + grow - 1e-6 or r_use < r:
            break
        r = radius_m + grow
    # Altitude interpolated along the horizontal polyline p -> corners -> f.
    seg, prev = [], (px, py)
    for q in (*xy, (fx, fy)):
        ex, ey = q[0] - prev[0], q[1] - prev[1]
        seg.append(math.sqrt(ex * ex + ey * ey))
        prev = q
    cum, acc = [], 0.0
    for v in seg:
        acc += v
        cum.append(acc)
    pz, dz, total = float(p[2]), float(f[2]) - float(p[2]), max(cum[-1], 1e-12)
    return np.array([(x_, y_, pz + dz * s_ / total) for (x_, y_), s_ in zip(xy, cum)], float)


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
    if world is not None:
        checker = world.with_obstacles([obstacle])
    else:  # = _unbounded_world(ObstacleSet()).with_obstacles([obstacle])
        checker = World(_UNBOUNDED_FENCE, ObstacleSet(
            c.reshape(1, 2).copy(), np.array([float(obstacle.radius_m)]), np.array([float(obstacle.height_m)]),
            np.zeros((0, 3)), np.zeros(0)))
    ceiling = world.fence.max_alt_m if world is not None else math.inf
    r_obst, h_obst = float(obstacle.radius_m), float(obstacle.height_m)
    tall = h_obst + d_buff_m
    for name, q in (("start", p), ("target", f)):
        if np.linalg.norm(q[:2] - c) < r_obst + d_buff_m - 1e-9 and q[2] < tall - 1e-9:
            raise InfeasibleDodgeError(f"{name} {q.round(1).tolist()} is inside the {d_buff_m:g} m buffer of the obstacle at {c.round(1).tolist()}")
    direct = np.vstack([p, f])
    verdict = _clearance_verdict(checker.obstacles, p[None], f[None], d_buff_m)
    if verdict is None:
        verdict = bool(checker.segment_clearance_m(p[None], f[None])[0] >= d_buff_m)
    if verdict:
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
            if _path_ok(poly, checker, uav, d_buff_m):  # = not check_path(poly, checker, uav, d_buff_m)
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
    uniform = np.ptp(gamma) == 0.0
    if uniform:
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
    if uniform:
        z = np.minimum(np.maximum(p0[2] + (speed_mps * math.sin(float(gamma[0, 0]))) * t, z_band[0]), z_band[1])
    else:
        z = np.minimum(np.maximum(p0[2] + (speed_mps * np.sin(gamma)) * t, z_band[0]), z_band[1])
    return (x, y, z), t_turn[:, 0]


_GRID_CACHE: dict = {}
# Candidate offsets from the target bearing (yaw plane), candidate 0 the bearing itself: on the first
# dodge point the whole fan, after it only the courses within 90 deg of the target.
_YAW_OFFS = np.arange(-math.pi + _DYN_YAW_STEP_RAD, math.pi, _DYN_YAW_STEP_RAD)
_YAW_DEV = (np.concatenate([[0.0], _YAW_OFFS]), np.concatenate([[0.0], _YAW_OFFS[np.abs(_YAW_OFFS) <= math.pi / 2]]))
_YAW_ABS_DEV = tuple(np.abs(d) for d in _YAW_DEV)
for _a in (_YAW_OFFS, *_YAW_DEV, *_YAW_ABS_DEV):
    _a.flags.writeable = False
_CERTIFY_M = 1e-6  # a clearance bound must exceed the inflated radius by this much (rounding: ~1e-10 m)
_YAW_LOSES = "loses"  # _dynamic_sequence's answer when the yaw sequence cannot beat a given delta


_PITCH_FANS: dict = {}


def _pitch_fan(fpa_dn, fpa_up) -> list:
    """np.linspace(-fpa_dn, fpa_up, _DYN_PITCH_STEPS) as a list (cached)."""
    key = (fpa_dn, fpa_up)
    fan = _PITCH_FANS.get(key)
    if fan is None:
        fan = np.linspace(-fpa_dn, fpa_up, _DYN_PITCH_STEPS).tolist()
        if len(_PITCH_FANS) < 64:
            _PITCH_FANS[key] = fan
    return fan


def _initial_variance(moving: MovingObstacle) -> float:
    """float(moving.sigma_h_m(0.0)) ** 2 without the eigen-solver when the horizontal covariance is
    diagonal (then LAPACK's eigenvalues are the diagonal itself, unscaled in this range)."""
    p = moving.pos_cov
    if isinstance(p, np.ndarray) and p.shape == (3, 3) and p.dtype == np.float64:
        a, bb, c, d = p[0, 0], p[0, 1], p[1, 0], p[1, 1]
        if bb == 0.0 and c == 0.0 and np.isfinite(a) and np.isfinite(d):
            var0 = float(max(a, d))
            if a == 0.0 and d == 0.0 or 1e-100 < abs(var0) < 1e100:
                return math.sqrt(max(var0, 0.0) + PROCESS_NOISE_M2PS * 0.0) ** 2
    return float(moving.sigma_h_m(0.0)) ** 2


def _time_grid(horizon_s):
    """The dynamic dodge's time samples for a horizon, each sample's step, and the samples as a list (cached)."""
    key = float(horizon_s)
    grid = _GRID_CACHE.get(key)
    if grid is None:
        # Fine while the encounter is near, coarser later; each sample's step sets its margin.
        t_rel = np.concatenate([np.arange(0.0, 8.0, _DYN_DT_S), np.arange(8.0, horizon_s + 1e-9, 2 * _DYN_DT_S)])
        gaps = np.diff(t_rel)
        dt_rel = np.maximum(np.concatenate([gaps[:1], gaps]), np.concatenate([gaps, gaps[-1:]]))
        t_rel.flags.writeable = False
        dt_rel.flags.writeable = False
        grid = (t_rel, dt_rel, t_rel.tolist())
        if len(_GRID_CACHE) < 64:
            _GRID_CACHE[key] = grid
    return grid


def _dynamic_sequence(p, psi, speed, target, moving, d_buff_m, uav, z_band, horizon_s, mode, prefer_side,
                      var0=None, fpa_limits=None, beat_delta=None):
    """Dodge points for one plane ("yaw" | "pitch"); returns (points, delta, side) or None if it does not converge.

    Each step predicts the candidate courses (turn at R_min onto the course, then straight:
    turn_then_straight_m) against the obstacle on the time grid and takes the cheapest whose
    predicted margin stays >= 0 at every sample.  The answer is that of predicting the whole fan
    at every sample, found with much less work:

    * the cost does not depend on the prediction, so the candidates are visited cheapest first
      (stable sort: np.argmin's first-index tie-break) and the first clear one is taken;
    * a candidate is first probed at the sample nearest its straight-line closest approach: one
      violated sample proves it blocked;
    * the direct course (is the target clear?) is first bounded in closed form: the samples of
      the turn exactly, then the straight part's horizontal distance to the obstacle's track
      against the largest inflated radius;
    * only the candidate taken (and a direct course the bound cannot clear) is predicted at every
      sample, in numpy.
    Every sample is computed with turn_then_straight_m's floating-point operations (scalar or
    vectorised), so the points are the same.

    ``beat_delta`` (yaw only): the sequence is only wanted if its first dodge point's deviation
    is <= beat_delta; returns _YAW_LOSES as soon as that is impossible.
    """
    R = uav.min_turn_radius_m
    if fpa_limits is None:
        fpa_limits = (uav.max_flight_path_angle_rad, uav.max_descent_angle_rad)
    fpa_up, fpa_dn = fpa_limits
    w = np.asarray(moving.vel_mps, float)
    o0 = np.asarray(moving.pos_m, float)
    ox, oy, oz = float(o0[0]), float(o0[1]), float(o0[2])
    wx, wy, wz = float(w[0]), float(w[1]), float(w[2])
    t_rel, dt_rel, t_list = _time_grid(horizon_s)
    if var0 is None:
        var0 = float(moving.sigma_h_m(0.0)) ** 2
    v_rel = speed + math.sqrt(float(w.dot(w)))  # = np.linalg.norm
    sample_margin_all = (v_rel * dt_rel / 2.0) ** 2 / (2.0 * (moving.radius_m + d_buff_m))
    sm_list = sample_margin_all.tolist()
    r_base = moving.radius_m + d_buff_m
    z_lo, z_hi = z_band
    px, py, pz = float(p[0]), float(p[1]), float(p[2])
    tx, ty, tz = float(target[0]), float(target[1]), float(target[2])
    sqrt, sin, cos = math.sqrt, math.sin, math.cos
    t_abs = 0.0
    points = []
    first_delta = None
    first_side = 0
    yaw = mode == "yaw"
    if yaw:
        bias = RIGHT_BIAS_RAD if prefer_side is None else math.pi / 2
        want = -1 if prefer_side is None else prefer_side
    else:
        gam = _pitch_fan(fpa_dn, fpa_up)

    def margin_at(i, cd):
        """The predicted margin at sample i of candidate cd (turn_then_straight_m's operations)."""
        t_turn, omega, s_end, c_end, sR, vh, cp, sp, vz = cd
        t = t_list[i]
        if t < t_turn:
            a = omega * t
            sa, ca, run = sin(a), cos(a), (t - t) * vh
        else:
            sa, ca, run = s_end, c_end, (t - t_turn) * vh
        along = R * sa
        across = sR * (1.0 - ca)
        ta = t_abs + t
        dx = px + along * c0 - across * s0 + run * cp - (ox + ta * wx)
        dy = py + along * s0 + across * c0 + run * sp - (oy + ta * wy)
        z = pz + vz * t
        z = z_lo if z < z_lo else z
        z = z_hi if z > z_hi else z
        dz = z - (oz + ta * wz)
        return sqrt(dx * dx + dy * dy + dz * dz) - (r_base + K_SIGMA * sqrt(var0 + PROCESS_NOISE_M2PS * ta) + sm_list[i])

    def closest(cd):
        """Straight part of cd relative to the obstacle: D(t) = A + (t - t_turn) U (A, U 3D, z unclipped)."""
        t_turn, omega, s_end, c_end, sR, vh, cp, sp, vz = cd
        along, across = R * s_end, sR * (1.0 - c_end)
        ta = t_abs + t_turn
        return (px + along * c0 - across * s0 - (ox + ta * wx), py + along * s0 + across * c0 - (oy + ta * wy),
                pz + vz * t_turn - (oz + ta * wz), vh * cp - wx, vh * sp - wy, vz - wz)

    hint = [0]  # the sample that last proved a candidate blocked: the next one is probed there first

    def probe_blocked(cd, n_t):
        """True if a sample near cd's closest approach (or the last violated one) is violated: then cd is
        blocked, exactly."""
        h0 = hint[0]
        if h0 < n_t and margin_at(h0, cd) < 0.0:
            return True
        ax, ay, az, ux, uy, uz = closest(cd)
        uu = ux * ux + uy * uy
        t_star = cd[0] + (-(ax * ux + ay * uy) / uu if uu > 0.0 else 0.0)
        i0 = min(bisect.bisect_left(t_list, t_star, 0, n_t), n_t - 1)
        for i in (i0, i0 - 1, i0 + 1):
            if 0 <= i < n_t and i != h0 and margin_at(i, cd) < 0.0:
                hint[0] = i
                return True
        return False

    def certified_clear(cd, n_t, budget=24):
        """True if every sample of cd is clear, False if one is not (both exact), None when undecided within
        the budget.  The samples of the turn are evaluated; on the straight part the relative motion is
        linear, so an interval of samples is clear when the closest approach over it exceeds the inflated
        radius at its end (the largest: it only grows along the samples) -- horizontal distance, or 3D
        while the altitude stays inside the band; intervals that do not pass are halved, down to samples."""
        t_turn = cd[0]
        i_turn = bisect.bisect_left(t_list, t_turn, 0, n_t)  # samples [0, i_turn) are in the turn
        for i in range(i_turn):
            if margin_at(i, cd) < 0.0:
                return False
        if i_turn >= n_t:
            return True
        ax, ay, az, ux, uy, uz = closest(cd)
        vz = cd[8]
        stack = [(i_turn, n_t - 1)]
        while stack:
            i_a, i_b = stack.pop()
            if i_b - i_a <= 1:
                for i in range(i_a, i_b + 1):
                    if margin_at(i, cd) < 0.0:
                        return False
                continue
            s_a, s_b = t_list[i_a] - t_turn, t_list[i_b] - t_turn
            za, zb = pz + vz * t_list[i_a], pz + vz * t_list[i_b]
            in_band = min(za, zb) >= z_lo + 1e-6 and max(za, zb) <= z_hi - 1e-6
            uz_, az_ = (uz, az) if in_band else (0.0, 0.0)
            uu = ux * ux + uy * uy + uz_ * uz_
            s = -(ax * ux + ay * uy + az_ * uz_) / uu if uu > 0.0 else 0.0
            s = min(max(s, s_a), s_b)
            ex, ey, ez = ax + s * ux, ay + s * uy, az_ + s * uz_
            r_max = r_base + K_SIGMA * sqrt(var0 + PROCESS_NOISE_M2PS * (t_abs + t_list[i_b])) + sm_list[i_b]
            if sqrt(ex * ex + ey * ey + ez * ez) - r_max >= _CERTIFY_M:
                continue
            budget -= 1
            if budget < 0:
                return None
            mid = (i_a + i_b) // 2
            stack.append((mid + 1, i_b))
            stack.append((i_a, mid))
        return True

    def search(cd, n_t, budget=24):
        """(True, first index of the smallest margin) if every sample of cd is clear, (False, a violated
        sample) if not -- both exact -- or (None, None) when undecided within the budget.  Branch and
        bound: the turn's samples and those around the straight part's closest approach are evaluated;
        an interval of the straight part whose lower bound (as in certified_clear) exceeds the smallest
        margin found can hold neither the minimum nor a violation; the others are halved."""
        t_turn = cd[0]
        i_turn = bisect.bisect_left(t_list, t_turn, 0, n_t)
        best_v, best_i = math.inf, -1
        seeds = list(range(i_turn))
        if i_turn < n_t:
            ax, ay, az, ux, uy, uz = closest(cd)
            vz = cd[8]
            uu = ux * ux + uy * uy
            s_free_h = -(ax * ux + ay * uy) / uu if uu > 0.0 else 0.0
            i0 = min(max(bisect.bisect_left(t_list, t_turn + s_free_h, 0, n_t), i_turn), n_t - 1)
            seeds += [i for i in (i0 - 1, i0, i0 + 1) if i_turn <= i < n_t]
        for i in seeds:
            v = margin_at(i, cd)
            if v < 0.0:
                return False, i
            if v < best_v or (v == best_v and i < best_i):
                best_v, best_i = v, i
        if i_turn >= n_t:
            return True, best_i
        stack = [(i_turn, n_t - 1)]
        while stack:
            i_a, i_b = stack.pop()
            if i_b - i_a <= 1:
                for i in range(i_a, i_b + 1):
                    v = margin_at(i, cd)
                    if v < 0.0:
                        return False, i
                    if v < best_v or (v == best_v and i < best_i):
                        best_v, best_i = v, i
                continue
            s_a, s_b = t_list[i_a] - t_turn, t_list[i_b] - t_turn
            za, zb = pz + vz * t_list[i_a], pz + vz * t_list[i_b]
            in_band = min(za, zb) >= z_lo + 1e-6 and max(za, zb) <= z_hi - 1e-6
            uz_, az_ = (uz, az) if in_band else (0.0, 0.0)
            uu = ux * ux + uy * uy + uz_ * uz_
            s = -(ax * ux + ay * uy + az_ * uz_) / uu if uu > 0.0 else 0.0
            s = min(max(s, s_a), s_b)
            ex, ey, ez = ax + s * ux, ay + s * uy, az_ + s * uz_
            r_max = r_base + K_SIGMA * sqrt(var0 + PROCESS_NOISE_M2PS * (t_abs + t_list[i_b])) + sm_list[i_b]
            if sqrt(ex * ex + ey * ey + ez * ez) - r_max > best_v + _CERTIFY_M:
                continue
            budget -= 1
            if budget < 0:
                return None, None
            mid = (i_a + i_b) // 2
            stack.append((mid + 1, i_b))
            stack.append((i_a, mid))
        return True, best_i

    def full_margins(cd, n_t):
        """The margins at every sample of cd (numpy; the same operations)."""
        t_turn, omega, s_end, c_end, sR, vh, cp, sp, vz = cd
        t = t_rel[:n_t]
        ta = t_abs + t
        r_eff = r_base + K_SIGMA * np.sqrt(var0 + PROCESS_NOISE_M2PS * ta)
        r_eff = r_eff + sample_margin_all[:n_t]
        in_turn = t < t_turn
        ang = omega * t
        sa = np.where(in_turn, np.sin(ang), s_end)
        ca = np.where(in_turn, np.cos(ang), c_end)
        along = R * sa
        across = sR * (1.0 - ca)
        run = (t - np.minimum(t, t_turn)) * vh
        x = px + along * c0 - across * s0 + run * cp
        y = py + along * s0 + across * c0 + run * sp
        z = np.minimum(np.maximum(pz + vz * t, z_lo), z_hi)
        return np.sqrt((x - (ox + ta * wx)) ** 2 + (y - (oy + ta * wy)) ** 2 + (z - (oz + ta * wz)) ** 2) - r_eff

    def point_at(i, cd):
        t_turn, omega, s_end, c_end, sR, vh, cp, sp, vz = cd
        t = t_list[i]
        if t < t_turn:
            a = omega * t
            sa, ca, run = sin(a), cos(a), (t - t) * vh
        else:
            sa, ca, run = s_end, c_end, (t - t_turn) * vh
        along, across = R * sa, sR * (1.0 - ca)
        z = pz + vz * t
        z = z_lo if z < z_lo else z
        z = z_hi if z > z_hi else z
        return px + along * c0 - across * s0 + run * cp, py + along * s0 + across * c0 + run * sp, z

    for k in range(_DYN_MAX_POINTS + 1):
        b = math.atan2(ty - py, tx - px)
        dxy = np.array([tx - px, ty - py])
        dist_h = math.sqrt(float(dxy.dot(dxy)))  # = np.linalg.norm
        g_t = min(max(math.atan2(tz - pz, max(dist_h, 1e-9)), -fpa_dn), fpa_up)
        n_keep = bisect.bisect_right(t_list, horizon_s - t_abs + 1e-9)
        if n_keep < 2:
            return None
        # Do not look beyond reaching the target on the direct course.
        n_t = min(max(bisect.bisect_left(t_list, dist_h / speed + 1e-9, 0, n_keep) + 1, 2), n_keep)
        c0, s0 = cos(psi), sin(psi)
        if yaw:
            dev = _YAW_DEV[0 if k == 0 else 1]
            vh_y = speed * cos(g_t)
            omega_y, r_over_vh, vz_y = vh_y / R, R / vh_y, speed * sin(g_t)

            def cand(j, d_j, psi_j):
                t_turn = abs(d_j) * r_over_vh
                a = omega_y * t_turn
                sgn = (d_j > 0.0) - (d_j < 0.0)
                return (t_turn, omega_y, sin(a), cos(a), sgn * R, vh_y, cos(psi_j), sin(psi_j), vz_y)

            d0 = (b + 0.0 - psi + math.pi) % (2.0 * math.pi) - math.pi
            cd0 = cand(0, d0, b + 0.0)
        else:
            gamma_c = [g_t, *gam]
            d0 = (b - psi + math.pi) % (2.0 * math.pi) - math.pi
            sgn0 = (d0 > 0.0) - (d0 < 0.0)
            cb, sb = cos(b), sin(b)

            def cand(j, d_j=d0, psi_j=b):
                g = gamma_c[j]
                vh = speed * cos(g)
                t_turn = abs(d_j) * (R / vh)
                omega = vh / R
                a = t_turn * omega
                return (t_turn, omega, sin(a), cos(a), sgn0 * R, vh, cb, sb, speed * sin(g))

            cd0 = cand(0)
        # The direct course (candidate 0): clear -> the target is reachable from here.
        if k == 0 and probe_blocked(cd0, n_t):
            clear0 = False
        else:
            clear0 = certified_clear(cd0, n_t)
            if clear0 is None:
                clear0 = bool(full_margins(cd0, n_t).min() >= 0.0)
        if clear0:
            break  # the course from here to the target is clear of the predicted obstacle
        if k == _DYN_MAX_POINTS:
            return None
        if margin_at(0, cd0) < 0.0:
            # At t = 0 every candidate is here: all are blocked.
            return _YAW_LOSES if (yaw and k == 0 and beat_delta is not None) else None
        if yaw:
            psi_c = b + dev
            d = (psi_c - psi + math.pi) % (2.0 * math.pi) - math.pi
            cost = _YAW_ABS_DEV[0 if k == 0 else 1] + np.where(np.sign(d) == want, 0.0, bias)
            order = np.argsort(cost, kind="stable").tolist()
            d_l, psi_l, cost_l, dev_l = d.tolist(), psi_c.tolist(), cost.tolist(), dev.tolist()
            # Only a first deviation <= beat_delta is wanted: its cost is <= beat_delta + bias.
            cost_cap = beat_delta + bias if (beat_delta is not None and k == 0) else math.inf
        else:
            dev_l = [g - g_t for g in gamma_c]
            order = np.argsort(np.abs(np.array(dev_l)), kind="stable").tolist()
        j = cdj = None
        for jj in order:
            if jj == 0:
                continue  # not clear
            if yaw:
                if cost_l[jj] > cost_cap:
                    return _YAW_LOSES
                cd = cand(jj, d_l[jj], psi_l[jj])
            else:
                cd = cand(jj)
            if probe_blocked(cd, n_t):
                continue
            clear, i_ca = search(cd, n_t)
            if clear is None:
                m = full_margins(cd, n_t)
                i_ca = int(np.argmin(m))
                clear = bool(m[i_ca] >= 0.0)
            if clear:
                j, cdj = jj, cd
                break
            hint[0] = i_ca
        if j is None:
            return _YAW_LOSES if (yaw and k == 0 and beat_delta is not None) else None
        if first_delta is None:
            first_delta = float(abs(dev_l[j]))
            if beat_delta is not None and first_delta > beat_delta:
                return _YAW_LOSES
            first_side = ((d_l[j] > 0.0) - (d_l[j] < 0.0)) if yaw else 0
        # Next dodge point: where the candidate passes the obstacle, on its straight part.
        t_turn_j = cdj[0]
        i_min = bisect.bisect_left(t_list, t_turn_j + 0.5, 0, n_t)
        i = min(max(i_ca, i_min, 1), n_t - 1)
        t_i = t_list[i]
        if yaw:
            psi_j, sgn_j, g_j = psi_l[j], (d_l[j] > 0.0) - (d_l[j] < 0.0), g_t
        else:
            psi_j, sgn_j, g_j = b, sgn0, gamma_c[j]
        x_i, y_i, z_i = point_at(i, cdj)
        psi = float(psi_j) if t_i >= t_turn_j else float(psi + float(sgn_j) * speed * cos(g_j) * t_i / R)
        px, py, pz = x_i, y_i, z_i
        points.append((px, py, pz))
        t_abs += t_i
    pts = np.array(points, float).reshape(-1, 3)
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

    Of the valid sequences the one with the smaller first deviation wins, yaw on a tie.  The
    pitch sequence is computed first: when it is valid, the yaw sequence is followed only while
    its first deviation can still be <= the pitch one (the same choice, less work).
    """
    p = np.asarray(start_m, float)
    f = np.asarray(target_m, float)
    z_band = (world.fence.min_alt_m, world.fence.max_alt_m) if world is not None else (-math.inf, math.inf)
    var0 = _initial_variance(moving)
    fpa = (uav.max_flight_path_angle_rad, uav.max_descent_angle_rad)
    static_world = None

    def valid(poly):
        nonlocal static_world
        if world is None:
            return True
        if static_world is None:
            o = world.obstacles
            static_world = World(world.fence, ObstacleSet(o.cyl_xy_m, o.cyl_radius_m, o.cyl_height_m))
        a, b = poly[:-1], poly[1:]
        return _segments_clear(static_world, a, b, d_buff_m) and bool(static_world.segment_inside(a, b).all())

    args = (p, heading_rad, speed_mps, f, moving, d_buff_m, uav, z_band, horizon_s)
    pitch = _dynamic_sequence(*args, "pitch", prefer_side, var0, fpa)
    # Both planes start with the same direct course: clear for one, clear for the other.
    if pitch is not None and len(pitch[0]) == 0:
        return DodgeResult("ok", "none", pitch[0], 0.0, _polyline_length_m(np.vstack([p, f])))
    pitch_ok = None
    if pitch is not None:
        poly = np.vstack([p, pitch[0], f])
        if valid(poly):
            pitch_ok = ("pitch", pitch[0], pitch[1], _polyline_length_m(poly), pitch[2])
    yaw = _dynamic_sequence(*args, "yaw", prefer_side, var0, fpa, pitch_ok[2] if pitch_ok else None)
    if yaw is not None and yaw is not _YAW_LOSES:
        pts, delta, side = yaw
        poly = np.vstack([p, pts, f])
        if len(pts) == 0:
            return DodgeResult("ok", "none", pts, 0.0, _polyline_length_m(poly))
        if (pitch_ok is None or delta <= pitch_ok[2]) and valid(poly):
            return DodgeResult("ok", "yaw", pts, float(delta), _polyline_length_m(poly), int(side))
    if pitch_ok is not None:
        kind, pts, delta, length, side = pitch_ok
        return DodgeResult("ok", kind, pts, float(delta), float(length), int(side))
    raise InfeasibleDodgeError(
        f"no yaw or pitch dodge sequence clears the moving obstacle {moving.id!r} within {horizon_s:g} s"
    )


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
