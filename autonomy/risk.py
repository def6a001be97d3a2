"""The 3D collision-risk grid (paper Algorithm 1, lines 1-12; Eq. 10-12).

Layout: cubic cells of side ``resolution_m`` (default 2 R_min, Algorithm 1
line 1) over the fence's bounding box horizontally and the altitude band
vertically; the band is centred in a whole number of cells, so the cells
stick out of it by the same amount at the top and the bottom.

Scores, per cell:

* global (Eq. 10): 1 where the cell overlaps an obstacle or its centre lies
  outside the fence polygon or the altitude band; elsewhere the mean over the
  k obstacles of ``min(1, distance_unit_m / d_i)``, d_i being the distance
  from the cell centre to obstacle i's surface (the paper's D_i - R_i) in
  metres (``distance_unit_m`` = 1).  The cap at 1 bounds the term as
  d_i -> 0, where the paper's 1 / (D_i - R_i) diverges: a cell centre that
  close to a surface overlaps the obstacle anyway, which scores 1 too.
  Measured in metres the term is small beyond a few metres, so the global
  score is nearly binary, as the paper remarks ("coarse"); the local score
  supplies the gradient.  (Measuring d_i in cells instead was tried: with
  cells of 2 R_min = 86 m the term is 0.3 - 0.8 everywhere, and no
  threshold in the paper's range 0.2 - 0.8 leaves a survey area.)  With no
  obstacles the term is 0.
* local (Eq. 11): the *mean* of the global score over the 3x3x3
  neighbourhood (the paper's text says mean, its formula writes a sum, which
  would exceed 1).  Neighbours beyond the grid count as 1: they are outside
  the fence or the band.
* C_risk (Eq. 12): the maximum of the two.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from .world import World


@dataclass(frozen=True)
class RiskGrid:
    """Cell-centred 3D grid in ENU metres; arrays are indexed [ix, iy, iz]."""

    origin_m: np.ndarray  # (3,) ENU of the centre of cell (0, 0, 0)
    resolution_m: float
    global_score: np.ndarray  # (nx, ny, nz) Eq. 10
    local_score: np.ndarray  # (nx, ny, nz) Eq. 11 (mean)
    risk: np.ndarray  # (nx, ny, nz) Eq. 12, C_risk in [0, 1]

    @property
    def shape(self) -> tuple[int, int, int]:
        return tuple(self.risk.shape)  # type: ignore[return-value]

    def centers_m(self) -> np.ndarray:
        """Cell centres (nx, ny, nz, 3) [m]."""
        return cell_centers_m(self.origin_m, self.resolution_m, self.shape)

    def cell_of(self, points_m) -> tuple[np.ndarray, np.ndarray]:
        """Integer cell indices (..., 3) of points, and whether each lies inside the grid."""
        p = np.asarray(points_m, float)
        idx = np.floor((p - (self.origin_m - 0.5 * self.resolution_m)) / self.resolution_m).astype(np.int64)
        inside = np.all((idx >= 0) & (idx < np.array(self.shape)), axis=-1)
        return idx, inside

    def risk_at(self, points_m) -> np.ndarray:
        """C_risk of the cell containing each point (..., ); 1 outside the grid."""
        idx, inside = self.cell_of(points_m)
        out = np.ones(idx.shape[:-1])
        if np.any(inside):
            i = idx[inside]
            out[inside] = self.risk[i[:, 0], i[:, 1], i[:, 2]]
        return out

    def cell_center_m(self, index) -> np.ndarray:
        return self.origin_m + np.asarray(index, float) * self.resolution_m

    def cell_bounds_m(self, index) -> tuple[np.ndarray, np.ndarray]:
        c = self.cell_center_m(index)
        h = 0.5 * self.resolution_m
        return c - h, c + h


def cell_centers_m(origin_m: np.ndarray, resolution_m: float, shape: tuple[int, int, int]) -> np.ndarray:
    ix, iy, iz = np.meshgrid(*(np.arange(n) for n in shape), indexing="ij")
    return origin_m + resolution_m * np.stack([ix, iy, iz], axis=-1).astype(float)


def grid_layout(world: World, resolution_m: float) -> tuple[np.ndarray, tuple[int, int, int]]:
    """Origin (centre of cell 0,0,0) and shape covering the fence box and band."""
    if not np.isfinite(resolution_m) or resolution_m <= 0:
        raise ValueError(f"resolution_m must be > 0, got {resolution_m}")
    poly = world.fence.polygon_enu_m
    lo_xy = poly.min(axis=0)
    hi_xy = poly.max(axis=0)
    span = np.array([hi_xy[0] - lo_xy[0], hi_xy[1] - lo_xy[1], world.fence.max_alt_m - world.fence.min_alt_m])
    shape = tuple(int(max(1, np.ceil(s / resolution_m - 1e-9))) for s in span)
    lo = np.array([lo_xy[0], lo_xy[1], world.fence.min_alt_m])
    # Centre the covered box on the fence box and band.
    lo = lo - 0.5 * (np.array(shape) * resolution_m - span)
    origin = lo + 0.5 * resolution_m
    return origin, shape  # type: ignore[return-value]


def cells_overlapping_obstacles(world: World, centers_m: np.ndarray, resolution_m: float) -> np.ndarray:
    """Whether each cell box (given by its centre) intersects any obstacle (..., )."""
    h = 0.5 * resolution_m
    o = world.obstacles
    overlap = np.zeros(centers_m.shape[:-1], dtype=bool)
    lo = centers_m - h
    hi = centers_m + h
    if len(o.cyl_radius_m):
        # Closest point of the cell's xy rectangle to each axis, vs radius; z: cell bottom below the top.
        cx = np.clip(o.cyl_xy_m[:, 0], lo[..., 0:1], hi[..., 0:1])
        cy = np.clip(o.cyl_xy_m[:, 1], lo[..., 1:2], hi[..., 1:2])
        d2 = (cx - o.cyl_xy_m[:, 0]) ** 2 + (cy - o.cyl_xy_m[:, 1]) ** 2
        z_ok = (lo[..., 2:3] < o.cyl_height_m) & (hi[..., 2:3] > 0.0)
        overlap |= np.any((d2 < o.cyl_radius_m**2) & z_ok, axis=-1)
    if len(o.sph_radius_m):
        c = np.clip(o.sph_xyz_m, lo[..., None, :], hi[..., None, :])
        d2 = np.sum((c - o.sph_xyz_m) ** 2, axis=-1)
        overlap |= np.any(d2 < o.sph_radius_m**2, axis=-1)
    return overlap


def build_risk_grid(world: World, resolution_m: float, distance_unit_m: float = 1.0) -> RiskGrid:
    """Compute Eq. 10-12 over the whole grid (vectorised); see the module docstring for the scaling."""
    origin, shape = grid_layout(world, resolution_m)
    centers = cell_centers_m(origin, resolution_m, shape)
    outside = ~world.fence.contains(centers)
    overlap = cells_overlapping_obstacles(world, centers, resolution_m)
    d = world.obstacles.signed_distance_each_m(centers)  # (nx, ny, nz, k)
    if d.shape[-1]:
        with np.errstate(divide="ignore"):
            inv = np.where(d > 0, np.minimum(1.0, distance_unit_m / np.maximum(d, 1e-12)), 1.0)
        proximity = inv.mean(axis=-1)
    else:
        proximity = np.zeros(shape)
    global_score = np.where(outside | overlap, 1.0, proximity)
    local_score = ndimage.uniform_filter(global_score, size=3, mode="constant", cval=1.0)
    risk = np.maximum(global_score, local_score)
    return RiskGrid(origin, float(resolution_m), global_score, local_score, risk)
