"""Probabilistic roadmap over safe samples (paper section III-B, Algorithm 1 lines 16-28).

Every sample is joined to its K nearest neighbours (Euclidean kNN, the paper's
K = ``prm_neighbors``, 40-120 in its urban runs) and a candidate edge is kept
only when the straight segment is flyable:

1. climb: its flight-path angle ``atan(|dz| / horizontal length)`` is within
   the vehicle's limits.  An edge is undirected: a climb one way is a descent
   the other way, so the bound is ``min(max_flight_path_angle_rad,
   max_descent_angle_rad)`` on the absolute angle.  (A directed roadmap could
   keep steep descents one way only; A* over an undirected graph cannot.)
   Zero-length edges (duplicate samples) are dropped too: they have no
   heading and no climb angle.
2. fence: the segment stays inside the fence polygon and the altitude band
   (``World.segment_inside``).
3. clearance: the segment keeps at least ``clearance_m`` from every known
   obstacle surface (``World.segment_clearance_m``).

The tests run in that order (cheapest first) over all candidate edges at once;
:class:`EdgeStats` counts how many candidates each test removed among the
survivors of the previous tests.  The roadmap is stored undirected and
deduplicated as symmetric CSR arrays: the neighbours of node i are
``indices[indptr[i]:indptr[i+1]]`` (sorted), with the edge lengths beside them
in ``length_m``; every undirected edge appears once in each direction.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from .scenario import UavLimits
from .world import World

# Segments per vectorised clearance call: bounds the (segments x obstacles) temporaries.
_CHUNK = 20_000
# Shorter edges than this are duplicates of a node, not edges.
_MIN_EDGE_M = 1e-6


@dataclass(frozen=True)
class EdgeStats:
    """Candidate edges and how many each test removed (in test order)."""

    candidates: int = 0  # distinct undirected kNN pairs
    removed_degenerate: int = 0  # zero length (duplicate samples)
    removed_climb: int = 0  # |flight-path angle| above the vehicle's limit
    removed_fence: int = 0  # leaves the fence polygon or the altitude band
    removed_clearance: int = 0  # closer than clearance_m to an obstacle
    kept: int = 0

    def __add__(self, other: "EdgeStats") -> "EdgeStats":
        return EdgeStats(
            *(getattr(self, f) + getattr(other, f) for f in self.__dataclass_fields__)  # type: ignore[arg-type]
        )


@dataclass(frozen=True, eq=False)
class Roadmap:
    """Undirected roadmap in symmetric CSR form (see the module docstring)."""

    points_m: np.ndarray  # (N, 3) ENU node positions [m]
    indptr: np.ndarray  # (N + 1,) int64
    indices: np.ndarray  # (2E,) int64, neighbour node of each directed edge
    length_m: np.ndarray  # (2E,) Euclidean edge length [m]
    stats: EdgeStats = EdgeStats()  # accumulated over build_roadmap and connect_points

    @property
    def n_nodes(self) -> int:
        return len(self.points_m)

    @property
    def n_edges(self) -> int:
        """Undirected edge count E."""
        return len(self.indices) // 2

    def neighbors(self, i: int) -> np.ndarray:
        """Neighbour node indices of node i (sorted)."""
        return self.indices[self.indptr[i] : self.indptr[i + 1]]

    def neighbor_lengths_m(self, i: int) -> np.ndarray:
        return self.length_m[self.indptr[i] : self.indptr[i + 1]]

    def degree(self) -> np.ndarray:
        return np.diff(self.indptr)

    def edge_sources(self) -> np.ndarray:
        """Source node of each directed CSR edge (2E,)."""
        return np.repeat(np.arange(self.n_nodes), self.degree())

    @functools.cached_property
    def search_lists(self) -> tuple[list, list, list, list, list, np.ndarray]:
        """CSR as Python lists for the A* inner loop, computed once per roadmap (memoised, derived data).

        (indptr, indices, length_m, unit heading x, unit heading y) of each directed edge, and the
        edges' horizontal lengths (2E,) [m] as an array.  The search loop runs in plain Python,
        where list indexing is several times faster than numpy scalar access.
        """
        src = self.edge_sources()
        d = self.points_m[self.indices] - self.points_m[src]
        hlen = np.hypot(d[:, 0], d[:, 1])
        safe = np.where(hlen > 0, hlen, 1.0)
        ux = np.where(hlen > 0, d[:, 0] / safe, 0.0)
        uy = np.where(hlen > 0, d[:, 1] / safe, 0.0)
        return (self.indptr.tolist(), self.indices.tolist(), self.length_m.tolist(), ux.tolist(), uy.tolist(), hlen)

    def edges(self) -> np.ndarray:
        """Undirected edges (E, 2), i < j."""
        src = self.edge_sources()
        keep = src < self.indices
        return np.stack([src[keep], self.indices[keep]], axis=1)


def max_edge_angle_rad(uav: UavLimits) -> float:
    """|Flight-path angle| bound of an undirected edge: the tighter of climb and descent [rad]."""
    return min(uav.max_flight_path_angle_rad, uav.max_descent_angle_rad)


def build_roadmap(points_m, world: World, uav: UavLimits, *, k_neighbors: int, clearance_m: float) -> Roadmap:
    """Roadmap over ``points_m`` (N, 3) [m]: kNN candidates filtered by climb, fence and clearance."""
    pts = _as_points(points_m)
    if k_neighbors < 1:
        raise ValueError(f"k_neighbors must be >= 1, got {k_neighbors}")
    n = len(pts)
    empty = np.zeros((0, 2), np.int64)
    pairs = _knn_pairs(pts, pts, 0, k_neighbors) if n > 1 else empty
    kept, stats = _filter_edges(pts, pairs, world, uav, clearance_m)
    return _csr(pts, kept, stats)


def connect_points(
    roadmap: Roadmap, extra_points_m, world: World, uav: UavLimits, k_neighbors: int, clearance_m: float
) -> Roadmap:
    """Add nodes (entry point, a replanning start) without rebuilding the roadmap.

    The new nodes get indices ``N .. N + M - 1``; each is joined to its
    ``k_neighbors`` nearest among all old and new nodes, through the same
    filters as :func:`build_roadmap`.  Edges between old nodes are unchanged.
    """
    extra = _as_points(extra_points_m)
    if len(extra) == 0:
        return roadmap
    n_old = roadmap.n_nodes
    pts = np.vstack([roadmap.points_m, extra])
    pairs = _knn_pairs(pts, extra, n_old, k_neighbors)
    kept, stats = _filter_edges(pts, pairs, world, uav, clearance_m)
    old = roadmap.edges()
    return _csr(pts, np.vstack([old, kept]), roadmap.stats + stats)


def roadmap_from_edges(points_m, edges, stats: EdgeStats = EdgeStats()) -> Roadmap:
    """A roadmap over ``points_m`` with exactly the undirected ``edges`` (E, 2) (e.g. a filtered subset)."""
    return _csr(_as_points(points_m), edges, stats)


# -- internals -------------------------------------------------------------


def _as_points(points_m) -> np.ndarray:
    p = np.asarray(points_m, float).reshape(-1, 3)
    if not np.all(np.isfinite(p)):
        raise ValueError("roadmap points must be finite")
    return p


def _knn_pairs(all_pts: np.ndarray, query_pts: np.ndarray, query_offset: int, k: int) -> np.ndarray:
    """Distinct undirected pairs (P, 2), i < j, joining each query point to its k nearest others."""
    n = len(all_pts)
    kk = min(k + 1, n)  # +1: the point itself is among its own nearest
    if kk < 2:
        return np.zeros((0, 2), np.int64)
    _, nbr = cKDTree(all_pts).query(query_pts, k=kk)
    nbr = np.asarray(nbr, np.int64).reshape(len(query_pts), kk)
    src = np.repeat(np.arange(len(query_pts), dtype=np.int64)[:, None] + query_offset, kk, axis=1)
    # Drop self pairs; with duplicate points the self index may not come first, so keep the
    # first k non-self entries of each row (rows are sorted by distance).
    not_self = nbr != src
    rank = np.cumsum(not_self, axis=1) - 1
    keep = not_self & (rank < k)
    src, dst = src[keep], nbr[keep]
    lo = np.minimum(src, dst)
    hi = np.maximum(src, dst)
    return np.unique(np.stack([lo, hi], axis=1), axis=0)


def _filter_edges(pts, pairs, world: World, uav: UavLimits, clearance_m: float) -> tuple[np.ndarray, EdgeStats]:
    a = pts[pairs[:, 0]]
    b = pts[pairs[:, 1]]
    d = b - a
    horiz = np.hypot(d[:, 0], d[:, 1])
    length = np.linalg.norm(d, axis=1)
    ok = length > _MIN_EDGE_M
    n_degen = int((~ok).sum())
    # Climb bound on |angle|, compared as |dz| <= tan(bound) * horizontal (no division by ~0).
    tan_max = math.tan(max_edge_angle_rad(uav))
    climb_ok = np.abs(d[:, 2]) <= tan_max * horiz + 1e-9
    n_climb = int((ok & ~climb_ok).sum())
    ok &= climb_ok
    idx = np.flatnonzero(ok)
    fence_ok = world.segment_inside(a[idx], b[idx]) if len(idx) else np.zeros(0, bool)
    n_fence = int((~fence_ok).sum())
    idx = idx[fence_ok]
    clear = np.empty(len(idx))
    for s in range(0, len(idx), _CHUNK):
        j = idx[s : s + _CHUNK]
        clear[s : s + _CHUNK] = world.segment_clearance_m(a[j], b[j])
    clear_ok = clear >= clearance_m
    n_clear = int((~clear_ok).sum())
    idx = idx[clear_ok]
    stats = EdgeStats(len(pairs), n_degen, n_climb, n_fence, n_clear, len(idx))
    return pairs[idx], stats


def _csr(pts: np.ndarray, edges: np.ndarray, stats: EdgeStats) -> Roadmap:
    n = len(pts)
    edges = np.asarray(edges, np.int64).reshape(-1, 2)
    rows = np.concatenate([edges[:, 0], edges[:, 1]])
    cols = np.concatenate([edges[:, 1], edges[:, 0]])
    order = np.lexsort((cols, rows))
    rows, cols = rows[order], cols[order]
    indptr = np.zeros(n + 1, np.int64)
    np.cumsum(np.bincount(rows, minlength=n), out=indptr[1:])
    length = np.linalg.norm(pts[cols] - pts[rows], axis=1)
    return Roadmap(pts, indptr, cols, length, stats)
