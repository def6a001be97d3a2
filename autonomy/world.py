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
            d = np.linalg.norm(p[..., None, :] - self.sph_xyz_m, axis=-1) - self.sph_radius_m
            parts.append(d)
        if not parts:
            return np.full(p.shape[:-1] + (0,), np.inf)
        return np.concatenate(parts, axis=-1)

    def signed_distance_m(self, points) -> np.ndarray:
        """Signed distance to the nearest obstacle surface (..., ) [m]; +inf with no obstacles."""
        d = self.signed_distance_each_m(points)
        if d.shape[-1] == 0:
            return np.full(d.shape[:-1], np.inf)
        return d.min(axis=-1)

    def segment_clearance_m(self, a, b, tol_m: float = 0.05) -> np.ndarray:
        """Minimum signed distance along segments a -> b (each (N, 3)) to any obstacle (N,) [m].

        Exact to ``tol_m``: the minimum of a convex function on [0, 1] by
        golden-section search, done only for pairs whose bounding test cannot
        rule out a distance below the current best.
        """
        a = np.atleast_2d(np.asarray(a, float))
        b = np.atleast_2d(np.asarray(b, float))
        n = len(a)
        best = np.full(n, np.inf)
        if self.count == 0 or n == 0:
            return best
        # Pair list: every segment with every obstacle, pruned by a bounding sphere test.
        mid = 0.5 * (a + b)
        half = 0.5 * np.linalg.norm(b - a, axis=1)
        d_mid = self.signed_distance_each_m(mid)  # (N, O)
        # Lower bound of the distance anywhere on the segment (1-Lipschitz).
        lower = d_mid - half[:, None]
        best = np.minimum(best, d_mid.min(axis=1))
        # Endpoints are cheap and often the minimum.
        best = np.minimum(best, self.signed_distance_m(a))
        best = np.minimum(best, self.signed_distance_m(b))
        seg_idx, obs_idx = np.nonzero(lower < best[:, None] - tol_m)
        if len(seg_idx) == 0:
            return best
        pa, pb = a[seg_idx], b[seg_idx]
        lo = np.zeros(len(seg_idx))
        hi = np.ones(len(seg_idx))
        length = np.maximum(np.linalg.norm(pb - pa, axis=1), 1e-9)
        iters = int(np.ceil(np.log(tol_m / max(float(length.max()), tol_m)) / np.log(_GOLDEN))) + 1
        iters = max(iters, 1)

        def f(t):
            pts = pa + t[:, None] * (pb - pa)
            return self._signed_distance_to_obstacle(pts, obs_idx)

        x1 = hi - _GOLDEN * (hi - lo)
        x2 = lo + _GOLDEN * (hi - lo)
        f1, f2 = f(x1), f(x2)
        for _ in range(iters):
            left = f1 < f2
            hi = np.where(left, x2, hi)
            lo = np.where(left, lo, x1)
            x2n = np.where(left, x1, lo + _GOLDEN * (hi - lo))
            x1n = np.where(left, hi - _GOLDEN * (hi - lo), x2)
            f2n = np.where(left, f1, np.nan)
            f1n = np.where(left, np.nan, f2)
            need1 = np.isnan(f1n)
            need2 = np.isnan(f2n)
            if need1.any():
                f1n[need1] = f(x1n)[need1]
            if need2.any():
                f2n[need2] = f(x2n)[need2]
            x1, x2, f1, f2 = x1n, x2n, f1n, f2n
        pair_min = np.minimum(f1, f2)
        np.minimum.at(best, seg_idx, pair_min)
        return best

    def _signed_distance_to_obstacle(self, pts: np.ndarray, obs_idx: np.ndarray) -> np.ndarray:
        """Signed distance of pts[i] to obstacle obs_idx[i] (index over cylinders then spheres)."""
        out = np.empty(len(pts))
        nc = len(self.cyl_radius_m)
        is_cyl = obs_idx < nc
        if is_cyl.any():
            k = obs_idx[is_cyl]
            p = pts[is_cyl]
            out[is_cyl] = _cyl_sd_paired(p, self.cyl_xy_m[k], self.cyl_radius_m[k], self.cyl_height_m[k])
        if (~is_cyl).any():
            k = obs_idx[~is_cyl] - nc
            p = pts[~is_cyl]
            out[~is_cyl] = np.linalg.norm(p - self.sph_xyz_m[k], axis=1) - self.sph_radius_m[k]
        return out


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
    """Signed distance from points (..., 3) to each of C cylinders on the ground: (..., C) [m]."""
    p = np.asarray(points, float)[..., None, :]
    radial = np.linalg.norm(p[..., :2] - xy_m, axis=-1) - radius_m
    z = p[..., 2]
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

    def inside(self, points) -> np.ndarray:
        """Inside the fence polygon and altitude band (..., )."""
        return self.fence.contains(points)

    def segment_inside(self, a, b, step_m: float = 5.0) -> np.ndarray:
        """Whether each segment a -> b stays inside the fence and band (N,).

        The band is convex in z, so the endpoints decide it; the polygon may be
        concave, so the horizontal part is checked against the polygon's edges
        (a segment with both ends inside leaves a simple polygon only by
        crossing an edge).
        """
        a = np.atleast_2d(np.asarray(a, float))
        b = np.atleast_2d(np.asarray(b, float))
        ok = self.inside(a) & self.inside(b)
        if not ok.any():
            return ok
        poly = self.fence.polygon_enu_m
        q1 = poly
        q2 = np.roll(poly, -1, axis=0)
        idx = np.nonzero(ok)[0]
        p1 = a[idx, None, :2]
        p2 = b[idx, None, :2]
        d1 = p2 - p1
        d2 = (q2 - q1)[None]
        denom = d1[..., 0] * d2[..., 1] - d1[..., 1] * d2[..., 0]
        w = q1[None] - p1
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (w[..., 0] * d2[..., 1] - w[..., 1] * d2[..., 0]) / denom
            u = (w[..., 0] * d1[..., 1] - w[..., 1] * d1[..., 0]) / denom
        eps = 1e-9
        proper = (np.abs(denom) > 1e-12) & (t > eps) & (t < 1 - eps) & (u > eps) & (u < 1 - eps)
        crossing = proper.any(axis=1)
        # A segment touching the boundary at a vertex of a concave polygon: check its midpoint too.
        mids = 0.5 * (a[idx] + b[idx])
        mids_ok = self.fence.contains_xy(mids[:, :2])
        ok[idx] = ~crossing & mids_ok
        return ok
