"""Camera coverage and the flight-report metrics (DESIGN.md "Flight report").

Coverage: the nadir camera sees a disc of radius alt_above_home * tan(fov/2)
under the UAV.  The fence polygon is rasterised at ``resolution_m`` (5 m or
finer, the contract); a cell counts as seen when its centre lies inside the
disc at some instant of the flight after entry.  Between two track samples
the disc sweeps a capsule (the segment dilated by the smaller of the two
radii), which is what is marked, so the result does not depend on the
sampling rate of the track.

Interval metrics (collisions, clearance violations, fence breaches) count
separate intervals: a run of consecutive samples with the condition true is
one interval, however long.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field

import numpy as np

from .scenario import Camera, Fence


@dataclass
class CoverageRaster:
    """Which cells of the fence polygon the camera footprint has swept (mutable accumulator).

    ``inside`` marks the cells whose centre lies in the polygon; ``seen`` the
    cells swept so far.  Use :meth:`for_fence` to build one.
    """

    origin_xy_m: np.ndarray  # centre of cell (0, 0)
    resolution_m: float
    inside: np.ndarray  # (nx, ny) bool
    seen: np.ndarray = field(default=None)  # (nx, ny) bool

    def __post_init__(self):
        if self.seen is None:
            self.seen = np.zeros_like(self.inside)

    @staticmethod
    def for_fence(fence: Fence, resolution_m: float = 5.0) -> "CoverageRaster":
        if not 0 < resolution_m <= 5.0:
            raise ValueError("coverage resolution must be in (0, 5] m (the flight report's contract)")
        lo = fence.polygon_enu_m.min(axis=0)
        hi = fence.polygon_enu_m.max(axis=0)
        n = np.maximum(1, np.ceil((hi - lo) / resolution_m).astype(int))
        origin = lo + 0.5 * resolution_m
        xs = origin[0] + resolution_m * np.arange(n[0])
        ys = origin[1] + resolution_m * np.arange(n[1])
        gx, gy = np.meshgrid(xs, ys, indexing="ij")
        inside = fence.contains_xy(np.stack([gx, gy], axis=-1))
        return CoverageRaster(origin, float(resolution_m), inside)

    @property
    def fraction(self) -> float:
        """Seen cells inside the polygon over cells inside the polygon."""
        n = int(self.inside.sum())
        return float((self.seen & self.inside).sum()) / n if n else 0.0

    def sweep(self, p0_xy, p1_xy, radius0_m: float, radius1_m: float) -> None:
        """Mark the cells within the footprint swept from p0 to p1 (capsule of the smaller radius, discs at both ends)."""
        p0 = np.asarray(p0_xy, float)[:2]
        p1 = np.asarray(p1_xy, float)[:2]
        r_max = max(radius0_m, radius1_m)
        if r_max <= 0:
            return
        # The window's bounds in scalar arithmetic and the cell grid as a broadcast column x row
        # (the same operations, element for element, as arrays of two and a meshgrid; this runs
        # once per recorded sample).
        x0, y0 = float(p0[0]), float(p0[1])
        x1, y1 = float(p1[0]), float(p1[1])
        ox, oy = float(self.origin_xy_m[0]), float(self.origin_xy_m[1])
        res = self.resolution_m
        nx, ny = self.inside.shape
        i0x = min(max(math.floor(((x0 if x0 < x1 else x1) - r_max - ox) / res), 0), nx - 1)
        i0y = min(max(math.floor(((y0 if y0 < y1 else y1) - r_max - oy) / res), 0), ny - 1)
        i1x = min(max(math.ceil(((x0 if x0 > x1 else x1) + r_max - ox) / res) + 1, 0), nx)
        i1y = min(max(math.ceil(((y0 if y0 > y1 else y1) + r_max - oy) / res) + 1, 0), ny)
        if i1x <= i0x or i1y <= i0y:
            return
        # Only the cells not seen yet can change (the marking is an OR): consecutive samples'
        # footprints overlap almost entirely, so most of the window is skipped.  Each remaining
        # cell gets the expressions it would get in the whole window (its centre is
        # ox + res * index, as np.arange's element).
        sub = self.seen[i0x:i1x, i0y:i1y]
        ia, ib = np.nonzero(~sub)
        if not ia.size:
            return
        gx = ox + res * (ia + i0x)
        gy = oy + res * (ib + i0y)
        d = p1 - p0
        L2 = float(d @ d)
        dx, dy = float(d[0]), float(d[1])
        if L2 < 1e-12:
            t = np.zeros(ia.size)
        else:
            t = np.clip(((gx - x0) * dx + (gy - y0) * dy) / L2, 0.0, 1.0)
        cx = x0 + t * dx
        cy = y0 + t * dy
        dist2 = (gx - cx) ** 2 + (gy - cy) ** 2
        r_min = min(radius0_m, radius1_m)
        hit = dist2 <= r_min * r_min
        # The end discs at their own radii.
        hit |= (gx - x0) ** 2 + (gy - y0) ** 2 <= radius0_m * radius0_m
        hit |= (gx - x1) ** 2 + (gy - y1) ** 2 <= radius1_m * radius1_m
        sub[ia[hit], ib[hit]] = True

    def sweep_track(self, track_m: np.ndarray, camera: Camera, chunk: int = 16) -> None:
        """Sweep a whole track (N, 3) [m above home]: ``sweep`` of every consecutive pair of samples.

        ``chunk`` segments at a time, in one vectorised pass: the (segment, cell) pairs of each
        segment's window whose cell was not seen before the chunk are evaluated with the
        expressions ``sweep`` gives that cell (the same operands, so the same results; a
        2-vector's ``d @ d`` is the sum of the two products), and the hits are marked.  The
        marking is an OR, so the order of the segments does not matter.  (A cell a chunk marks
        is evaluated again by the chunk's later segments, hence small chunks: on the dtu-paper
        flight 16 was fastest, 40% under the loop over ``sweep``.)
        """
        t = np.asarray(track_m, float)
        r = np.asarray(camera.footprint_radius_m(t[:, 2]), float).reshape(-1)
        for k0 in range(0, len(t) - 1, chunk):
            k1 = min(k0 + chunk, len(t) - 1)
            self._sweep_segments(t[k0:k1, :2], t[k0 + 1:k1 + 1, :2], r[k0:k1], r[k0 + 1:k1 + 1])

    def _sweep_segments(self, p0: np.ndarray, p1: np.ndarray, r0: np.ndarray, r1: np.ndarray) -> None:
        """``sweep`` of the segments p0[k] -> p1[k] (each (K, 2)) with radii r0[k], r1[k] [m]."""
        ox, oy = float(self.origin_xy_m[0]), float(self.origin_xy_m[1])
        res = self.resolution_m
        nx, ny = self.inside.shape
        x0, y0, x1, y1 = p0[:, 0], p0[:, 1], p1[:, 0], p1[:, 1]
        r_max = np.maximum(r0, r1)
        # sweep's window bounds, element for element.
        i0x = np.clip(np.floor((np.minimum(x0, x1) - r_max - ox) / res).astype(int), 0, nx - 1)
        i0y = np.clip(np.floor((np.minimum(y0, y1) - r_max - oy) / res).astype(int), 0, ny - 1)
        i1x = np.clip(np.ceil((np.maximum(x0, x1) + r_max - ox) / res).astype(int) + 1, 0, nx)
        i1y = np.clip(np.ceil((np.maximum(y0, y1) + r_max - oy) / res).astype(int) + 1, 0, ny)
        use = (r_max > 0) & (i1x > i0x) & (i1y > i0y)
        if not use.any():
            return
        if not use.all():
            x0, y0, x1, y1, r0, r1 = x0[use], y0[use], x1[use], y1[use], r0[use], r1[use]
            i0x, i0y, i1x, i1y = i0x[use], i0y[use], i1x[use], i1y[use]
        # The windows padded to the largest; padding cells (index >= i1) are not candidates.
        ax = i0x[:, None] + np.arange(int((i1x - i0x).max()))  # (K, w)
        ay = i0y[:, None] + np.arange(int((i1y - i0y).max()))  # (K, h)
        okx = ax < i1x[:, None]
        oky = ay < i1y[:, None]
        axc = np.minimum(ax, nx - 1)
        ayc = np.minimum(ay, ny - 1)
        cand = ~self.seen[axc[:, :, None], ayc[:, None, :]] & okx[:, :, None] & oky[:, None, :]
        k, a, b = np.nonzero(cand)
        if not k.size:
            return
        ix, iy = ax[k, a], ay[k, b]
        gx = ox + res * ix  # sweep's ox + res * np.arange(i0x, i1x) at this cell
        gy = oy + res * iy
        x0, y0, x1, y1, r0, r1 = x0[k], y0[k], x1[k], y1[k], r0[k], r1[k]
        dx, dy = x1 - x0, y1 - y0
        L2 = dx * dx + dy * dy
        with np.errstate(divide="ignore", invalid="ignore"):
            t = np.clip(((gx - x0) * dx + (gy - y0) * dy) / L2, 0.0, 1.0)
        t = np.where(L2 < 1e-12, 0.0, t)
        cx = x0 + t * dx
        cy = y0 + t * dy
        dist2 = (gx - cx) ** 2 + (gy - cy) ** 2
        r_min = np.minimum(r0, r1)
        hit = dist2 <= r_min * r_min
        hit |= (gx - x0) ** 2 + (gy - y0) ** 2 <= r0 * r0
        hit |= (gx - x1) ** 2 + (gy - y1) ** 2 <= r1 * r1
        self.seen[ix[hit], iy[hit]] = True


def count_intervals(flags) -> int:
    """Number of maximal runs of True in a boolean sequence."""
    f = np.asarray(flags, bool)
    if f.size == 0:
        return 0
    return int(f[0]) + int(np.count_nonzero(f[1:] & ~f[:-1]))


def path_length_m(track_m: np.ndarray) -> float:
    t = np.asarray(track_m, float)
    return float(np.linalg.norm(np.diff(t, axis=0), axis=1).sum()) if len(t) > 1 else 0.0


@dataclass(frozen=True)
class FlightMetrics:
    """Every numeric field of the flight report, computed from a recorded flight."""

    coverage_fraction: float
    path_length_m: float
    flight_time_s: float
    min_separation_m: float
    collisions: int
    clearance_violations: int
    fence_breaches: int


def flight_report(scenario_name: str, completed: bool, metrics: FlightMetrics, replans: dict, plan_time_s: float,
                  **extra) -> dict:
    """The flight report of DESIGN.md (``simulate --json`` / ``sitl --json``), plus extension fields."""
    return {
        "scenario": scenario_name,
        "completed": bool(completed),
        "coverage_fraction": metrics.coverage_fraction,
        "path_length_m": metrics.path_length_m,
        "flight_time_s": metrics.flight_time_s,
        "min_separation_m": metrics.min_separation_m,
        "collisions": metrics.collisions,
        "clearance_violations": metrics.clearance_violations,
        "fence_breaches": metrics.fence_breaches,
        "replans": {k: int(replans.get(k, 0)) for k in ("speed", "local", "global")},
        "plan_time_s": float(plan_time_s),
        **extra,
    }


def finite_or_null(v):
    """``v`` with every float that is not finite (inf, nan) in its dicts, lists and tuples made
    None, for strict JSON: Python's json writes them as ``Infinity`` and ``NaN``, which jq,
    JavaScript and most JSON parsers refuse, or raises with ``allow_nan=False``."""
    if isinstance(v, float) and not math.isfinite(v):
        return None
    if isinstance(v, dict):
        return {k: finite_or_null(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [finite_or_null(x) for x in v]
    return v


def flight_report_json(report: dict) -> str:
    """The flight report as strict JSON (RFC 8259), a number that is not finite as ``null``:
    ``min_separation_m`` of a flight with no obstacle at all is +inf (was written ``Infinity``)."""
    return json.dumps(finite_or_null(report), indent=2, allow_nan=False)


def flight_metrics(
    times_s: np.ndarray,
    track_m: np.ndarray,
    separation_m: np.ndarray,
    fence: Fence,
    camera: Camera,
    safety_clearance_m: float,
    coverage_resolution_m: float = 5.0,
    flight_separation_m: np.ndarray | None = None,
) -> tuple[FlightMetrics, CoverageRaster]:
    """Metrics of a flight (DESIGN.md "Flight report"): ``times_s`` [s], ``track_m`` (n, 3) ENU [m]
    and ``separation_m`` [m] recorded from entry to the end give coverage, path length, flight
    time and fence breaches; the separations, collisions and clearance violations are "over the
    flight", from take-off: ``flight_separation_m`` (default ``separation_m``), so that the climb-out
    and the run-in to the entry are judged too."""
    t = np.asarray(times_s, float)
    x = np.asarray(track_m, float)
    sep = np.asarray(separation_m if flight_separation_m is None else flight_separation_m, float)
    raster = CoverageRaster.for_fence(fence, coverage_resolution_m)
    raster.sweep_track(x, camera)
    outside = ~fence.contains(x)
    return (
        FlightMetrics(
            coverage_fraction=raster.fraction,
            path_length_m=path_length_m(x),
            flight_time_s=float(t[-1] - t[0]) if len(t) else 0.0,
            min_separation_m=float(sep.min()) if len(sep) else math.inf,
            collisions=count_intervals(sep < 0.0),
            clearance_violations=count_intervals(sep < safety_clearance_m),
            fence_breaches=count_intervals(outside),
        ),
        raster,
    )
