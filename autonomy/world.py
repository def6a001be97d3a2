"""Obstacle geometry and the validity / clearance interface the planners see.

Planners never look at obstacle storage: they ask a :class:`World` for the
signed clearance of points and segments and for fence containment (the role
of OMPL's StateValidityChecker).  Geometry is vectorised over arrays.

Signed distance conventions: positive outside an obstacle, negative inside,
in metres, to the obstacle's surface.  A cylinder is a building standing on
the ground (z = 0) up to ``height_m``; a sphere is an aircraft.

Segment clearance is exact up to a tolerance: the signed distance to a convex
body is a convex function along a segment, so its minimum is found by
golden-section search (vectorised over every segment-obstacle pair), after a
cheap bounding test discards the pairs that cannot come near.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field

import numpy as np

from .scenario import Fence, Scenario

_GOLDEN = (np.sqrt(5.0) - 1.0) / 2.0


@dataclass(frozen=True)
class ObstacleSet:
    """Cylinders and spheres as arrays (the form the vectorised queries use)."""

    cyl_xy_m: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))  # (C, 2)
    cyl_radius_m: np.ndarray = field(default_factory=lambda: np.zeros(0))  # (C,)
    cyl_height_m: np.ndarray = field(default_factory=lambda: np.zeros(0))  # (C,)
    sph_xyz_m: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))  # (S, 3)
    sph_radius_m: np.ndarray = field(default_factory=lambda: np.zeros(0))  # (S,)

    @staticmethod
    def from_obstacles(cylinders=(), spheres_xyz_radius=()) -> "ObstacleSet":
        cyl = list(cylinders)
        sph = list(spheres_xyz_radius)
        return ObstacleSet(
            cyl_xy_m=np.array([c.center_enu_m for c in cyl], float).reshape(-1, 2),
            cyl_radius_m=np.array([c.radius_m for c in cyl], float),
            cyl_height_m=np.array([c.height_m for c in cyl], float),
            sph_xyz_m=np.array([s[0] for s in sph], float).reshape(-1, 3),
            sph_radius_m=np.array([s[1] for s in sph], float),
        )

    @property
    def count(self) -> int:
        return len(self.cyl_radius_m) + len(self.sph_radius_m)

    def inflated(self, margin_m: float) -> "ObstacleSet":
        """The same obstacles grown by ``margin_m`` (radius, and height for cylinders)."""
        return ObstacleSet(
            self.cyl_xy_m, self.cyl_radius_m + margin_m, self.cyl_height_m + margin_m, self.sph_xyz_m, self.sph_radius_m + margin_m
        )

    def signed_distance_each_m(self, points) -> np.ndarray:
        """Signed distance from points (..., 3) to each obstacle: (..., C + S) [m]."""
        p = np.asarray(points, float)
        parts = []
        if len(self.cyl_radius_m):
            parts.append(cylinder_signed_distance_m(p, self.cyl_xy_m, self.cyl_radius_m, self.cyl_height_m))
        if len(self.sph_radius_m):
            w = p[..., None, :] - self.sph_xyz_m
            parts.append(np.sqrt(np.add.reduce(w * w, axis=-1)) - self.sph_radius_m)  # = np.linalg.norm
        if not parts:
            return np.full(p.shape[:-1] + (0,), np.inf)
        return parts[0] if len(parts) == 1 else np.concatenate(parts, axis=-1)

    def signed_distance_m(self, points) -> np.ndarray:
        """Signed distance to the nearest obstacle surface (..., ) [m]; +inf with no obstacles."""
        d = self.signed_distance_each_m(points)
        if d.shape[-1] == 0:
            return np.full(d.shape[:-1], np.inf)
        return d.min(axis=-1)

    def segment_clearance_m(self, a, b, tol_m: float = 0.05) -> np.ndarray:
        """Minimum signed distance along segments a -> b (each (N, 3)) to any obstacle (N,) [m].

        Closed form where the geometry allows (a sphere: point-segment distance; a
        cylinder whose height range contains the whole segment and which the
        segment's horizontal projection does not enter: 2D point-segment distance
        minus the radius), exact; every other segment-cylinder pair by
        golden-section search, exact to ``tol_m``, done only for pairs whose
        bounding test cannot rule out a distance below the current best.
        """
        a = np.atleast_2d(np.asarray(a, float))
        b = np.atleast_2d(np.asarray(b, float))
        n = len(a)
        best = np.full(n, np.inf)
        if self.count == 0 or n == 0:
            return best
        if len(self.sph_radius_m):
            d = _point_segment_distance(self.sph_xyz_m, a, b) - self.sph_radius_m  # (N, S)
            best = np.minimum(best, d.min(axis=1))
        if not len(self.cyl_radius_m):
            return best
        # Cylinders: the horizontal distance from each axis to each segment's projection.
        d2 = _point_segment_distance(self.cyl_xy_m, a[:, :2], b[:, :2]) - self.cyl_radius_m  # (N, C)
        z_lo = np.minimum(a[:, 2], b[:, 2])[:, None]
        z_hi = np.maximum(a[:, 2], b[:, 2])[:, None]
        # Within [0, h] along the whole segment the axial term is <= 0, so outside the side
        # the signed distance is exactly the radial one.
        exact = (z_lo >= 0.0) & (z_hi <= self.cyl_height_m) & (d2 >= 0.0)
        best = np.minimum(best, np.where(exact, d2, np.inf).min(axis=1))
        if exact.all():
            return best
        seg_idx, obs_idx = np.nonzero(~exact)
        pa, pb = a[seg_idx], b[seg_idx]
        xy, r, h = self.cyl_xy_m[obs_idx], self.cyl_radius_m[obs_idx], self.cyl_height_m[obs_idx]

        def f(t):
            return _cyl_sd_paired(pa + t[:, None] * (pb - pa), xy, r, h)

        # Values at the ends and the middle are upper bounds; the middle one minus half the
        # length is a lower bound (1-Lipschitz).
        one, half_t = np.ones(len(seg_idx)), np.full(len(seg_idx), 0.5)
        d_mid = f(half_t)
        np.minimum.at(best, seg_idx, np.minimum(np.minimum(f(0.0 * one), f(one)), d_mid))
        length = np.linalg.norm(pb - pa, axis=1)
        need = d_mid - 0.5 * length < best[seg_idx] - tol_m
        if not need.any():
            return best
        seg_idx, pa, pb = seg_idx[need], pa[need], pb[need]
        xy, r, h, length = xy[need], r[need], h[need], length[need]
        lo = np.zeros(len(seg_idx))
        hi = np.ones(len(seg_idx))
        length = np.maximum(length, 1e-9)
        iters = int(np.ceil(np.log(tol_m / max(float(length.max()), tol_m)) / np.log(_GOLDEN))) + 1
        iters = max(iters, 1)
        x1 = hi - _GOLDEN * (hi - lo)
        x2 = lo + _GOLDEN * (hi - lo)
        f1, f2 = f(x1), f(x2)
        for _ in range(iters):
            # One new evaluation per pair and step: the kept interior point carries over.
            left = f1 < f2
            hi = np.where(left, x2, hi)
            lo = np.where(left, lo, x1)
            x_new = np.where(left, hi - _GOLDEN * (hi - lo), lo + _GOLDEN * (hi - lo))
            f_new = f(x_new)
            x1, x2 = np.where(left, x_new, x2), np.where(left, x1, x_new)
            f1, f2 = np.where(left, f_new, f2), np.where(left, f1, f_new)
        np.minimum.at(best, seg_idx, np.minimum(f1, f2))
        return best


def _even_odd(xy: np.ndarray, edges: tuple) -> np.ndarray:
    """The even-odd part of ``scenario.points_in_polygon`` (the same formula) for points (N, 2),
    with the polygon's edges as ``World._fence_edges`` holds them."""
    x, y = xy[:, 0:1], xy[:, 1:2]
    _, _, _, ax, ay, bx, by, dx = edges
    crosses = (ay > y) != (by > y)
    with np.errstate(divide="ignore", invalid="ignore"):
        x_int = ax + (y - ay) * dx / (by - ay)
    return np.count_nonzero(crosses & (x < x_int), axis=1) % 2 == 1


def _point_segment_distance(p, a, b) -> np.ndarray:
    """Distance from each point p (M, D) to each segment a -> b (each (N, D)): (N, M) [m]."""
    ab = b - a
    l2 = np.einsum("nk,nk->n", ab, ab)
    w = p[None, :, :] - a[:, None, :]  # (N, M, D)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.einsum("nmk,nk->nm", w, ab) / l2[:, None]
    t = np.clip(np.where(l2[:, None] > 0.0, t, 0.0), 0.0, 1.0)
    diff = w - t[..., None] * ab[:, None, :]
    return np.sqrt(np.einsum("nmk,nmk->nm", diff, diff))


def _cyl_sd_paired(p, xy, r, h):
    """Signed distance of points p (N, 3) to cylinders paired one to one (N,)."""
    radial = np.linalg.norm(p[:, :2] - xy, axis=1) - r  # >0 outside the side
    z = p[:, 2]
    above = z - h  # >0 above the top
    below = -z  # >0 below the ground (not a real place, but keeps the function convex)
    axial = np.maximum(above, below)
    outside = np.hypot(np.maximum(radial, 0.0), np.maximum(axial, 0.0))
    inside = np.minimum(np.maximum(radial, axial), 0.0)
    return outside + inside


def cylinder_signed_distance_m(points, xy_m, radius_m, height_m) -> np.ndarray:
    """Signed distance from points (..., 3) to each of C cylinders on the ground: (..., C) [m].

    One point (3,) in scalar arithmetic (the sensor and the clearance checks ask for one at a
    time, where numpy's per-call cost is most of the time), else vectorised; both evaluate the
    same IEEE operations as the plain array form
    ``r = |p_xy - c| - radius; a = max(z - h, -z); hypot(max(r, 0), max(a, 0)) + min(max(r, a), 0)``
    and give the same numbers to the bit: |p_xy - c| as sqrt(dx^2 + dy^2) is what
    np.linalg.norm sums for two components, max / min keep numpy's choice between equal
    operands (signed zeros included), and hypot(x, 0) = |x| exactly, so only a point both
    beside and above a cylinder needs np.hypot (math.hypot rounds differently).
    """
    p = np.asarray(points, float)
    if p.ndim == 1:
        x, y, z = p.tolist()
        if math.isfinite(x + y + z):  # NaN / inf: the array form below, as numpy propagates them
            out = []
            sqrt = math.sqrt
            hypot = np.hypot
            for (cx, cy), r, h in zip(np.asarray(xy_m, float).tolist(), np.asarray(radius_m, float).tolist(),
                                      np.asarray(height_m, float).tolist()):
                dx, dy = x - cx, y - cy
                radial = sqrt(dx * dx + dy * dy) - r
                a1, a2 = z - h, -z
                axial = a1 if a1 >= a2 else a2
                ro = radial if radial >= 0.0 else 0.0
                ao = axial if axial >= 0.0 else 0.0
                outside = float(hypot(ro, ao)) if ro > 0.0 and ao > 0.0 else ro + ao
                m = radial if radial >= axial else axial
                out.append(outside + (m if m <= 0.0 else 0.0))
            return np.array(out, float)
    xy_m = np.asarray(xy_m, float)
    dx = p[..., 0, None] - xy_m[:, 0]
    dy = p[..., 1, None] - xy_m[:, 1]
    radial = np.sqrt(dx * dx + dy * dy) - radius_m
    z = p[..., 2, None]
    axial = np.maximum(z - height_m, -z)
    outside = np.hypot(np.maximum(radial, 0.0), np.maximum(axial, 0.0))
    inside = np.minimum(np.maximum(radial, axial), 0.0)
    return outside + inside


@dataclass(frozen=True)
class World:
    """What the planners may know: the fence, its band, and a set of obstacles (static snapshot)."""

    fence: Fence
    obstacles: ObstacleSet

    @staticmethod
    def known_from(scenario: Scenario) -> "World":
        """The planner's a-priori map: buildings marked known and present from the start."""
        return World(scenario.fence, ObstacleSet.from_obstacles(scenario.known_cylinders))

    def with_obstacles(self, cylinders=(), spheres_xyz_radius=()) -> "World":
        """This world plus the given cylinders and (centre (3,), radius) spheres.

        The last answer for buildings alone is memoised by the identity of the cylinder objects
        (kept referenced with it, so no identity is reused while it is): the autonomy asks at
        every step with the same buildings found so far, and a World is an immutable value.
        """
        cylinders = list(cylinders)
        if spheres_xyz_radius:
            return self._with_obstacles(cylinders, spheres_xyz_radius)
        last = self.__dict__.get("_with_last")
        key = tuple(map(id, cylinders))
        if last is not None and last[0] == key:
            return last[2]
        w = self._with_obstacles(cylinders, ())
        self.__dict__["_with_last"] = (key, cylinders, w)
        return w

    def _with_obstacles(self, cylinders, spheres_xyz_radius) -> "World":
        extra = ObstacleSet.from_obstacles(cylinders, spheres_xyz_radius)
        o = self.obstacles
        return World(
            self.fence,
            ObstacleSet(
                np.vstack([o.cyl_xy_m, extra.cyl_xy_m]),
                np.concatenate([o.cyl_radius_m, extra.cyl_radius_m]),
                np.concatenate([o.cyl_height_m, extra.cyl_height_m]),
                np.vstack([o.sph_xyz_m, extra.sph_xyz_m]),
                np.concatenate([o.sph_radius_m, extra.sph_radius_m]),
            ),
        )

    # -- validity interface ------------------------------------------------
    def clearance_m(self, points) -> np.ndarray:
        """Signed distance to the nearest obstacle (..., ) [m]."""
        return self.obstacles.signed_distance_m(points)

    def segment_clearance_m(self, a, b) -> np.ndarray:
        """Minimum signed obstacle distance along each segment a -> b (N,) [m]."""
        return self.obstacles.segment_clearance_m(a, b)

    @functools.cached_property
    def _fence_edges(self) -> tuple:
        """The fence polygon's edges as the containment tests use them (memoised, derived data):
        starts (E, 2), ends (E, 2), directions (1, E, 2), and start/end x, y and their differences."""
        q1 = self.fence.polygon_enu_m
        q2 = np.roll(q1, -1, axis=0)
        return (q1, q2, (q2 - q1)[None], q1[:, 0], q1[:, 1], q2[:, 0], q2[:, 1], q2[:, 0] - q1[:, 0])

    def deep_inside_xy(self, xy, margin_m) -> np.ndarray:
        """Whether each point (N, 2) lies inside the fence polygon farther than ``margin_m`` (N,)
        [m] from the line of every polygon edge (N,): then farther than that from the boundary
        (a line is never farther than its segment), for a concave polygon too; False says nothing."""
        xy = np.asarray(xy, float).reshape(-1, 2)
        q1, _, d, *_ = self._fence_edges
        d = d[0]
        length = np.hypot(d[:, 0], d[:, 1])
        safe = np.where(length > 0, length, 1.0)
        # |cross(edge direction, p - q1)| / |edge| for every point and edge: (N, E).
        w0 = xy[:, 0:1] - q1[:, 0]
        w1 = xy[:, 1:2] - q1[:, 1]
        line = np.abs(d[:, 0] * w1 - d[:, 1] * w0) / safe
        margin = np.asarray(margin_m, float).reshape(-1, 1)
        return _even_odd(xy, self._fence_edges) & np.all((line > margin) & (length > 0), axis=1)

    def inside(self, points) -> np.ndarray:
        """Inside the fence polygon and altitude band (..., ): ``Fence.contains``.

        The points its even-odd and band tests alone accept are accepted here with the same
        formulas, without its boundary-distance pass (the costly part, which can only add
        points); only the rest go through ``Fence.contains`` itself.
        """
        p = np.asarray(points, float)
        flat = p.reshape(-1, 3)
        fence = self.fence
        z = flat[:, 2]
        ok = fence.in_band(z) & _even_odd(flat[:, :2], self._fence_edges)
        rest = np.flatnonzero(~ok)
        if len(rest):
            ok[rest] = fence.contains(flat[rest])
        return ok.reshape(p.shape[:-1])

    def segment_inside(self, a, b, step_m: float = 5.0) -> np.ndarray:
        """Whether each segment a -> b stays inside the fence and band (N,).

        The band is convex in z, so the endpoints decide it; the polygon may be
        concave, so the horizontal part is checked against the polygon's edges
        (a segment with both ends inside leaves a simple polygon only by
        crossing an edge).
        """
        a = np.atleast_2d(np.asarray(a, float))
        b = np.atleast_2d(np.asarray(b, float))
        n = len(a)
        # Ends and midpoints in one containment call (a midpoint's z lies between its ends',
        # also in floating point, so its band test is implied by theirs).
        inside = self.inside(np.concatenate([a, b, 0.5 * (a + b)]))
        ok = inside[:n] & inside[n : 2 * n]
        if not ok.any():
            return ok
        q1, _, d2 = self._fence_edges[:3]
        idx = np.nonzero(ok)[0]
        p1 = a[idx, None, :2]
        p2 = b[idx, None, :2]
        d1 = p2 - p1
        denom = d1[..., 0] * d2[..., 1] - d1[..., 1] * d2[..., 0]
        w = q1[None] - p1
        # Parallel edges (denom 0) and near-parallel ones (|t| or |u| beyond the float range, inf)
        # are no proper crossing either way: both are filtered below, so their warnings say nothing.
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            t = (w[..., 0] * d2[..., 1] - w[..., 1] * d2[..., 0]) / denom
            u = (w[..., 0] * d1[..., 1] - w[..., 1] * d1[..., 0]) / denom
        eps = 1e-9
        proper = (np.abs(denom) > 1e-12) & (t > eps) & (t < 1 - eps) & (u > eps) & (u < 1 - eps)
        crossing = proper.any(axis=1)
        # A segment touching the boundary at a vertex of a concave polygon: check its midpoint too.
        ok[idx] = ~crossing & inside[2 * n :][idx]
        return ok
