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
from dataclasses import dataclass, field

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
    # (2E,) extra cost of each directed edge [m] that A* adds to its length (None: 0), e.g. a
    # line integral of C_risk along the edge (see :func:`with_edge_costs`).
    edge_cost_m: np.ndarray | None = None
    # Set by :func:`sub_roadmap`: the unfiltered roadmap this one keeps a subset of the edges of,
    # and which of its directed edges (2E_base,) are kept.  The heading-constrained A* searches
    # the base's adjacency with the other edges blocked (the same search, see autonomy.search),
    # so a filtered roadmap needs no adjacency of its own.
    base: "Roadmap | None" = None
    base_edge_ok: np.ndarray | None = None
    # The Fence object every edge was tested inside (by build_roadmap / connect_points; kept by
    # sub_roadmap), so a filter against the same fence can skip that test; None: not known.
    fence_checked: object | None = None
    # Set by :func:`join_points` for one joined node: the roadmap it was joined to, whose derived
    # data (search lists, reverse map, state adjacency) this one's are spliced from (_Joined).
    joined: "_Joined | None" = None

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
        if self.joined is not None:
            return self.joined.search_lists(self)
        ux, uy, hlen = _edge_headings(self.points_m, self.edge_sources(), self.indices)
        return (self.indptr.tolist(), self.indices.tolist(), self.length_m.tolist(), ux.tolist(), uy.tolist(), hlen)

    @functools.cached_property
    def step_m(self) -> list[float]:
        """The edge-dependent part of the A* step cost of each directed edge [m]: length + edge cost (2E,)."""
        step = self.length_m if self.edge_cost_m is None else self.length_m + self.edge_cost_m
        return step.tolist()

    @functools.cached_property
    def step_and_sources(self) -> tuple[np.ndarray, np.ndarray]:
        """:attr:`step_m` as an array and :meth:`edge_sources` (2E,) each (memoised, derived data)."""
        return np.asarray(self.step_m, float), self.edge_sources()

    @functools.cached_property
    def node_adjacency(self) -> list[list[tuple[int, float]]]:
        """Per node, its out-edges as (neighbour, step [m]) tuples in CSR order (memoised, derived data).

        ``step`` is :attr:`step_m`.  The form the plain A* iterates: ``for v, l in adj[u]`` unpacks
        a tuple per edge instead of indexing three lists, about twice as fast in CPython.
        """
        pairs = list(zip(self.indices.tolist(), self.step_m))
        ptr = self.indptr.tolist()
        return [pairs[a:b] for a, b in zip(ptr[:-1], ptr[1:])]

    def state_adjacency(self, turn_radius_m: float) -> "StateAdjacency":
        """The out-edges of every node arranged for the heading-constrained A* at ``turn_radius_m``
        (memoised per radius, derived data; see :class:`StateAdjacency`)."""
        key = float(turn_radius_m)
        memo = self._state_adjacency_memo
        if key not in memo:
            memo[key] = StateAdjacency.build(self, key) if self.joined is None else self.joined.state_adjacency(self, key)
        return memo[key]

    @functools.cached_property
    def _state_adjacency_memo(self) -> dict:
        return {}

    @functools.cached_property
    def _search_limit_memo(self) -> dict:
        """Per turn radius: the corner limits over the base's edges with this roadmap's others blocked."""
        return {}

    @functools.cached_property
    def _exhausted_memo(self) -> dict:
        """Per (goal, turn radius): closed flags of heading-constrained searches that emptied their
        heap without reaching the goal (autonomy.search: a later search from inside one fails too)."""
        return {}

    @functools.cached_property
    def reverse_edge(self) -> np.ndarray | None:
        """Index of the reverse of each directed edge (2E,) (memoised, derived data); None when the
        CSR holds a pair twice (only :func:`roadmap_from_edges` with repeated edges builds that)."""
        if self.joined is not None and self.joined.parent.reverse_edge is not None:
            return self.joined.reverse_edge()
        if self.base is not None and self.base.reverse_edge is not None:
            # The kept edges in the base's order, each with its reverse: the base's map renumbered.
            rank = np.cumsum(self.base_edge_ok) - 1
            return rank[self.base.reverse_edge[np.flatnonzero(self.base_edge_ok)]]
        n = max(self.n_nodes, 1)
        key = self.edge_sources() * n + self.indices
        if len(key) > 1 and not np.all(np.diff(key) > 0):
            return None
        # The CSR is symmetric and sorted by (source, head): each reverse key is present.
        return np.searchsorted(key, self.indices * n + self.edge_sources())

    @functools.cached_property
    def edge_midpoint_index(self) -> tuple[cKDTree, np.ndarray, np.ndarray]:
        """A k-d tree over the horizontal midpoints of :meth:`edges`, the midpoints (E, 2) [m] and each
        edge's half horizontal length (E,) [m] (memoised, derived data): no point of an edge lies
        horizontally farther from its midpoint than that."""
        e = self.edges()
        a, b = self.points_m[e[:, 0], :2], self.points_m[e[:, 1], :2]
        mid = 0.5 * (a + b)
        return cKDTree(mid), mid, 0.5 * np.hypot(*(b - a).T)

    def edges(self) -> np.ndarray:
        """Undirected edges (E, 2), i < j."""
        src = self.edge_sources()
        keep = src < self.indices
        return np.stack([src[keep], self.indices[keep]], axis=1)


@dataclass(frozen=True, eq=False)
class StateAdjacency:
    """A roadmap's out-edges arranged for the heading-constrained A* at one turn radius.

    Rows are (edge, head node, step [m], unit heading x, unit heading y, corner limit) tuples
    (step: :attr:`Roadmap.step_m`),
    the corner limit being cos of the largest heading change the edge's horizontal length allows
    at either end (``autonomy.search.corner_limits``).  Per directed edge e (2E,): ``cmin[e]``,
    ``theta[e]`` its horizontal heading [rad] in [-pi, pi] and ``half[e]`` = acos(cmin[e]) plus
    a rounding pad [rad], the half-width of the cone of headings a successor must lie in.

    ``rows[u]``: every out-edge of u in CSR order.  ``cone_rows[u]``: the out-edges of u with a
    horizontal extent, sorted by heading and listed twice, with ``cone_theta[u]`` their headings
    (the second copy + 2 pi): the successors of an arrival in heading theta form one contiguous
    slice ``bisect`` finds, so the search visits only the edges inside its cone instead of all.
    (Edges without horizontal extent have no heading; at R > 0 no corner into or out of one is
    flyable, and at R <= 0 every cone is the full circle, where ``rows`` is used.)
    """

    rows: "_NodeRows"  # per node, made on first access (as the two below)
    cone_rows: list
    cone_theta: list
    cmin: list
    theta: list
    half: list
    # The edge ids of ``cone_rows[u]``'s first copy: cone_order[cone_ptr[u]:cone_ptr[u + 1]].
    cone_order: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    cone_ptr: np.ndarray = field(default_factory=lambda: np.zeros(1, np.int64))
    # Searches run on this adjacency during one planning call (autonomy.search memoises a leg
    # search whose outcome a changed set of blocked edges provably cannot change).
    searches: dict = field(default_factory=dict)
    theta_a: np.ndarray = field(default_factory=lambda: np.zeros(0))  # ``theta`` as an array

    @staticmethod
    def build(roadmap: "Roadmap", turn_radius_m: float) -> "StateAdjacency":
        _, indices, _, ux, uy, hlen = roadmap.search_lists
        length = roadmap.step_m
        cmin, theta, half = _corner_arrays(np.asarray(ux), np.asarray(uy), hlen, turn_radius_m)
        src = roadmap.edge_sources()
        has_dir = hlen > 0
        # Directed edges with a heading, grouped by source node, sorted by heading within a node.
        order = np.lexsort((theta, src))
        order = order[has_dir[order]]
        counts = np.bincount(src[order], minlength=roadmap.n_nodes)
        cptr = np.zeros(roadmap.n_nodes + 1, np.int64)
        np.cumsum(counts, out=cptr[1:])
        return StateAdjacency.assemble(indices, length, ux, uy, cmin.tolist(), theta, half.tolist(),
                                       roadmap.indptr.tolist(), order, cptr)

    @staticmethod
    def assemble(indices: list, length: list, ux: list, uy: list, cmin_l: list, theta: np.ndarray, half_l: list,
                 indptr_l: list, order: np.ndarray, cptr: np.ndarray, theta_l: list | None = None) -> "StateAdjacency":
        """The adjacency from its per-edge lists, ``theta`` (2E,) (``theta_l``: as a list, if made) and
        the heading order (see :meth:`build`)."""
        # A search touches a few hundred of the thousands of nodes: their rows are made when first
        # asked for (an amendment's new roadmap spent ~30 ms building every row of every node).
        node_rows = _NodeRows(indices, length, ux, uy, cmin_l, indptr_l, order.tolist(), cptr.tolist(),
                              theta[order].tolist())
        return StateAdjacency(node_rows, node_rows.cone, node_rows.cone_theta, cmin_l,
                              theta.tolist() if theta_l is None else theta_l, half_l, order, cptr, theta_a=theta)


class _NodeRows:
    """``StateAdjacency.rows`` (``rows[u]``: the (edge, head, step, ux, uy, corner limit) tuples of
    u's out-edges in CSR order), with ``cone`` and ``cone_theta`` (the same tuples of the edges with
    a heading, sorted by heading and listed twice, and their headings, the second copy + 2 pi),
    each node's made on first access and kept."""

    __slots__ = ("_cols", "_ptr", "_order", "_cptr", "_theta", "_rows", "cone", "cone_theta")

    def __init__(self, indices, step, ux, uy, cmin, ptr, order, cptr, theta_sorted):
        self._cols = (indices, step, ux, uy, cmin)
        self._ptr, self._order, self._cptr, self._theta = ptr, order, cptr, theta_sorted
        n = len(ptr) - 1
        self._rows = _Lazy(n, self._rows_of)
        self.cone = _Lazy(n, self._cone_of)
        self.cone_theta = _Lazy(n, self._cone_theta_of)

    def __len__(self) -> int:
        return len(self._rows)

    def __getitem__(self, u: int) -> list:
        return self._rows[u]

    def _row(self, e: int) -> tuple:
        indices, step, ux, uy, cmin = self._cols
        return (e, indices[e], step[e], ux[e], uy[e], cmin[e])

    def _rows_of(self, u: int) -> list:
        return [self._row(e) for e in range(self._ptr[u], self._ptr[u + 1])]

    def _cone_of(self, u: int) -> list:
        r = [self._row(e) for e in self._order[self._cptr[u]:self._cptr[u + 1]]]
        return r + r

    def _cone_theta_of(self, u: int) -> list:
        th = self._theta[self._cptr[u]:self._cptr[u + 1]]
        tau = 2.0 * math.pi
        return th + [t + tau for t in th]


class _Lazy:
    """A per-node list whose items are made by ``make(u)`` on first access."""

    __slots__ = ("_items", "_make")

    def __init__(self, n: int, make):
        self._items = [None] * n
        self._make = make

    def __len__(self) -> int:
        return len(self._items)

    def __getitem__(self, u: int):
        v = self._items[u]
        if v is None:
            v = self._items[u] = self._make(u)
        return v


def _edge_headings(points_m: np.ndarray, src: np.ndarray, head: np.ndarray):
    """Unit horizontal heading (x, y) and horizontal length [m] of directed edges src -> head (0, 0 without extent)."""
    d = points_m[head] - points_m[src]
    hlen = np.hypot(d[:, 0], d[:, 1])
    safe = np.where(hlen > 0, hlen, 1.0)
    return np.where(hlen > 0, d[:, 0] / safe, 0.0), np.where(hlen > 0, d[:, 1] / safe, 0.0), hlen


def _corner_arrays(ux: np.ndarray, uy: np.ndarray, hlen: np.ndarray, turn_radius_m: float):
    """Per directed edge: the corner limit, the heading [rad] and the cone half-width [rad] (see StateAdjacency)."""
    from .search import corner_limits  # search imports this module

    cmin = corner_limits(hlen, turn_radius_m)
    theta = np.arctan2(uy, ux)
    # acos(cmin) + pad >= the angle between unit vectors whose float dot product is >= cmin.
    half = np.where(cmin <= -1.0, math.inf, np.arccos(np.clip(cmin, -1.0, 1.0)) + 1e-6)
    return cmin, theta, half


class _Joined:
    """How a roadmap with one joined node (the last, N) extends the roadmap it was joined to.

    Its CSR is the parent's with the edge u -> N appended to each neighbour u's row and N's own
    row last, so every derived per-edge list is the parent's (memoised there, once per plan) with
    those few entries spliced in, instead of computed again over all ~20,000 directed edges
    (an amendment's base took ~12 ms to derive; the derived data equal, tested)."""

    __slots__ = ("parent", "nbrs", "at", "_old_pos")

    def __init__(self, parent: Roadmap, nbrs: np.ndarray):
        self.parent = parent
        self.nbrs = nbrs  # (m,) ascending neighbours of N
        self.at = parent.indptr[nbrs + 1]  # where each u -> N enters the parent's edge order
        self._old_pos = None

    def old_pos(self) -> np.ndarray:
        """Position in the joined roadmap of each parent edge (2E,)."""
        if self._old_pos is None:
            e = np.arange(len(self.parent.indices))
            self._old_pos = e + np.searchsorted(self.at, e, side="right")
        return self._old_pos

    def new_pos(self) -> tuple[np.ndarray, np.ndarray]:
        """Positions of the edges u -> N and N -> u (m,) each."""
        m = len(self.nbrs)
        e2 = len(self.parent.indices)
        return self.at + np.arange(m), e2 + m + np.arange(m)

    def splice(self, parent_list: list, to_n: list, from_n: list) -> list:
        """The parent's per-edge list with u -> N's values inserted and N -> u's appended."""
        out: list = []
        prev = 0
        for a, v in zip(self.at.tolist(), to_n):
            out.extend(parent_list[prev:a])
            out.append(v)
            prev = a
        out.extend(parent_list[prev:])
        out.extend(from_n)
        return out

    def _new_edges(self, roadmap: Roadmap):
        """(src, head) of u -> N and N -> u, and their heading columns (ux, uy, hlen) each."""
        n = self.parent.n_nodes
        to_src, to_head = self.nbrs, np.full(len(self.nbrs), n)
        to = _edge_headings(roadmap.points_m, to_src, to_head)
        fr = _edge_headings(roadmap.points_m, to_head, to_src)
        return to, fr

    def search_lists(self, roadmap: Roadmap):
        _, p_idx, p_len, p_ux, p_uy, p_hlen = self.parent.search_lists
        (tux, tuy, th), (fux, fuy, fh) = self._new_edges(roadmap)
        n = self.parent.n_nodes
        to_pos, from_pos = self.new_pos()
        length = roadmap.length_m
        hlen = np.empty(len(roadmap.indices))
        hlen[self.old_pos()] = p_hlen
        hlen[to_pos], hlen[from_pos] = th, fh
        return (roadmap.indptr.tolist(), self.splice(p_idx, [n] * len(self.nbrs), self.nbrs.tolist()),
                self.splice(p_len, length[to_pos].tolist(), length[from_pos].tolist()),
                self.splice(p_ux, tux.tolist(), fux.tolist()), self.splice(p_uy, tuy.tolist(), fuy.tolist()), hlen)

    def reverse_edge(self) -> np.ndarray:
        pos = self.old_pos()
        to_pos, from_pos = self.new_pos()
        rev = np.empty(len(pos) + 2 * len(self.nbrs), np.int64)
        rev[pos] = pos[self.parent.reverse_edge]
        rev[to_pos], rev[from_pos] = from_pos, to_pos
        return rev

    def state_adjacency(self, roadmap: Roadmap, turn_radius_m: float) -> "StateAdjacency":
        pa = self.parent.state_adjacency(turn_radius_m)
        _, indices, _, ux, uy, hlen = roadmap.search_lists
        step = roadmap.step_m
        to_pos, from_pos = self.new_pos()
        new = np.concatenate([to_pos, from_pos])
        (tux, tuy, th), (fux, fuy, fh) = self._new_edges(roadmap)
        cmin_n, theta_n, half_n = _corner_arrays(np.concatenate([tux, fux]), np.concatenate([tuy, fuy]),
                                                 np.concatenate([th, fh]), turn_radius_m)
        m = len(self.nbrs)
        theta = np.empty(len(hlen))
        theta[self.old_pos()] = pa.theta_a
        theta[new] = theta_n
        # The heading order: the parent's (renumbered), each u -> N placed among u's edges by heading
        # (after equal ones: the lexsort is stable and u -> N is the last of u's row), N's row last.
        pos = self.old_pos()
        order = pos[pa.cone_order]
        has_to = hlen[to_pos] > 0
        ins, ids = [], []
        cptr_p = pa.cone_ptr
        for k in np.flatnonzero(has_to).tolist():
            u = int(self.nbrs[k])
            lo, hi = int(cptr_p[u]), int(cptr_p[u + 1])
            ins.append(lo + int(np.searchsorted(theta[order[lo:hi]], theta[to_pos[k]], side="right")))
            ids.append(int(to_pos[k]))
        order = np.insert(order, np.asarray(ins, np.int64), np.asarray(ids, np.int64))
        own = from_pos[hlen[from_pos] > 0]
        order = np.concatenate([order, own[np.argsort(theta[own], kind="stable")]])
        counts = np.diff(cptr_p)
        counts = np.concatenate([counts, [len(own)]])
        np.add.at(counts, self.nbrs[has_to], 1)
        cptr = np.zeros(roadmap.n_nodes + 1, np.int64)
        np.cumsum(counts, out=cptr[1:])
        return StateAdjacency.assemble(indices, step, ux, uy, self.splice(pa.cmin, cmin_n[:m].tolist(), cmin_n[m:].tolist()),
                                       theta, self.splice(pa.half, half_n[:m].tolist(), half_n[m:].tolist()),
                                       roadmap.search_lists[0], order, cptr,
                                       self.splice(pa.theta, theta_n[:m].tolist(), theta_n[m:].tolist()))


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
    return _csr(pts, kept, stats, fence=world.fence)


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
    fence = world.fence if roadmap.fence_checked is world.fence else None
    return _csr(pts, np.vstack([old, kept]), roadmap.stats + stats, fence=fence)


def join_points(roadmap: Roadmap, extra_points_m, uav: UavLimits, k_neighbors: int) -> Roadmap:
    """:func:`connect_points` without the tests that need a world: the new nodes joined to their
    ``k_neighbors`` nearest by every edge with a length and within the climb limit.

    A base for :func:`sub_roadmap`: the world's tests (:func:`edges_valid_in`) then pick the edges
    of each world it is planned in, and every one of those roadmaps is searched on this one's
    adjacency (an amendment plans its retries from one aircraft position in grown worlds)."""
    extra = _as_points(extra_points_m)
    if len(extra) == 0:
        return roadmap
    pts = np.vstack([roadmap.points_m, extra])
    pairs = _knn_pairs(pts, extra, roadmap.n_nodes, k_neighbors)
    idx, n_degen, n_climb = _shape_ok(pts, pairs, uav)
    stats = EdgeStats(len(pairs), n_degen, n_climb, 0, 0, len(idx))
    if len(extra) > 1 or roadmap.edge_cost_m is not None:
        return _csr(pts, np.vstack([roadmap.edges(), pairs[idx]]), roadmap.stats + stats)
    # One node: the parent's CSR with u -> N appended to each neighbour's row and N's row last,
    # exactly what _csr sorts into (its derived data spliced from the parent's, see _Joined).
    n = roadmap.n_nodes
    nbrs = pairs[idx, 0]  # ascending (_knn_pairs sorts its pairs), all < n
    joined = _Joined(roadmap, nbrs)
    to_pos, from_pos = joined.new_pos()
    total = len(roadmap.indices) + 2 * len(nbrs)
    indices = np.empty(total, np.int64)
    indices[joined.old_pos()] = roadmap.indices
    indices[to_pos], indices[from_pos] = n, nbrs
    degree = np.concatenate([roadmap.degree(), [len(nbrs)]])
    degree[nbrs] += 1
    indptr = np.zeros(n + 2, np.int64)
    np.cumsum(degree, out=indptr[1:])
    length = np.empty(total)
    length[joined.old_pos()] = roadmap.length_m
    seg = np.concatenate([pts[[n] * len(nbrs)] - pts[nbrs], pts[nbrs] - pts[[n] * len(nbrs)]])
    new_len = np.linalg.norm(seg, axis=1)
    length[to_pos], length[from_pos] = new_len[:len(nbrs)], new_len[len(nbrs):]
    return Roadmap(pts, indptr, indices, length, roadmap.stats + stats, joined=joined)


def edges_valid_in(points_m: np.ndarray, edges: np.ndarray, world: World, clearance_m: float) -> np.ndarray:
    """Which undirected ``edges`` (E, 2) over ``points_m`` pass :func:`connect_points`' world tests:
    inside the fence and band, at least ``clearance_m`` from every obstacle (E,) bool."""
    return _world_ok(points_m, np.asarray(edges, np.int64).reshape(-1, 2), world, clearance_m)[0]


def with_edge_costs(roadmap: Roadmap, edge_cost_m) -> Roadmap:
    """The same roadmap with an extra A* cost per directed edge, ``edge_cost_m`` (2E,) [m] >= 0 in CSR
    order (e.g. a line integral of C_risk along each edge; the two directions of an edge may differ)."""
    c = np.asarray(edge_cost_m, float).reshape(-1)
    if len(c) != len(roadmap.indices):
        raise ValueError(f"edge_cost_m must have one entry per directed edge ({len(roadmap.indices)}), got {len(c)}")
    if not np.all(np.isfinite(c)) or np.any(c < 0):
        raise ValueError("edge costs must be finite and >= 0 (A*'s straight-line heuristic needs cost >= length)")
    return Roadmap(roadmap.points_m, roadmap.indptr, roadmap.indices, roadmap.length_m, roadmap.stats, c,
                   fence_checked=roadmap.fence_checked)


def sub_roadmap(roadmap: Roadmap, keep) -> Roadmap:
    """The roadmap with only the undirected edges ``keep`` (E,) bool over :meth:`Roadmap.edges`.

    The same CSR arrays as ``roadmap_from_edges(points, edges()[keep], stats)`` (edge costs kept),
    made by masking instead of re-sorting, and linked to the unfiltered roadmap (``base``) so the
    heading-constrained A* reuses its adjacency.
    """
    keep = np.asarray(keep, bool).reshape(-1)
    rev = roadmap.reverse_edge
    if rev is None:  # repeated edges: no base link (and, as roadmap_from_edges does, no edge costs)
        return roadmap_from_edges(roadmap.points_m, roadmap.edges()[keep], roadmap.stats)
    src = roadmap.edge_sources()
    directed = np.zeros(len(roadmap.indices), bool)
    directed[np.flatnonzero(src < roadmap.indices)] = keep
    directed |= directed[rev]
    if roadmap.base is None:
        base, base_ok = roadmap, directed
    else:
        base = roadmap.base
        base_ok = np.zeros(len(base.indices), bool)
        base_ok[np.flatnonzero(roadmap.base_edge_ok)] = directed
    indptr = np.zeros(roadmap.n_nodes + 1, np.int64)
    np.cumsum(np.bincount(src[directed], minlength=roadmap.n_nodes), out=indptr[1:])
    cost = None if roadmap.edge_cost_m is None else roadmap.edge_cost_m[directed]
    return Roadmap(roadmap.points_m, indptr, roadmap.indices[directed], roadmap.length_m[directed], roadmap.stats,
                   cost, base, base_ok, roadmap.fence_checked)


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
    # Distinct pairs in (lo, hi) lexicographic order: one int64 key lo * n + hi, sorted, repeats
    # dropped (what a row-wise unique gives, much faster; np.unique's hash path is slower too).
    key = np.sort(lo * n + hi)
    key = key[np.concatenate([[True], key[1:] != key[:-1]])] if len(key) else key
    return np.stack([key // n, key % n], axis=1)


def _filter_edges(pts, pairs, world: World, uav: UavLimits, clearance_m: float) -> tuple[np.ndarray, EdgeStats]:
    idx, n_degen, n_climb = _shape_ok(pts, pairs, uav)
    ok, n_fence, n_clear = _world_ok(pts, pairs[idx], world, clearance_m)
    idx = idx[ok]
    stats = EdgeStats(len(pairs), n_degen, n_climb, n_fence, n_clear, len(idx))
    return pairs[idx], stats


def _shape_ok(pts, pairs, uav: UavLimits) -> tuple[np.ndarray, int, int]:
    """Indices of the ``pairs`` with a length and within the climb limit (the tests that need no
    world), and how many each removed: (indices, degenerate, climb)."""
    d = pts[pairs[:, 1]] - pts[pairs[:, 0]]
    horiz = np.hypot(d[:, 0], d[:, 1])
    length = np.linalg.norm(d, axis=1)
    ok = length > _MIN_EDGE_M
    n_degen = int((~ok).sum())
    # Climb bound on |angle|, compared as |dz| <= tan(bound) * horizontal (no division by ~0).
    tan_max = math.tan(max_edge_angle_rad(uav))
    climb_ok = np.abs(d[:, 2]) <= tan_max * horiz + 1e-9
    n_climb = int((ok & ~climb_ok).sum())
    return np.flatnonzero(ok & climb_ok), n_degen, n_climb


def _world_ok(pts, pairs, world: World, clearance_m: float) -> tuple[np.ndarray, int, int]:
    """Which ``pairs`` (P, 2) lie inside ``world``'s fence and band and at least ``clearance_m``
    from its obstacles (P,), and how many each test removed: (ok, fence, clearance)."""
    a = pts[pairs[:, 0]]
    b = pts[pairs[:, 1]]
    ok = world.segment_inside(a, b) if len(pairs) else np.zeros(0, bool)
    n_fence = int((~ok).sum())
    idx = np.flatnonzero(ok)
    clear = np.empty(len(idx))
    for s in range(0, len(idx), _CHUNK):
        j = idx[s : s + _CHUNK]
        clear[s : s + _CHUNK] = world.segment_clearance_m(a[j], b[j])
    clear_ok = clear >= clearance_m
    ok[idx[~clear_ok]] = False
    return ok, n_fence, int((~clear_ok).sum())


def _csr(pts: np.ndarray, edges: np.ndarray, stats: EdgeStats, fence=None) -> Roadmap:
    n = len(pts)
    edges = np.asarray(edges, np.int64).reshape(-1, 2)
    rows = np.concatenate([edges[:, 0], edges[:, 1]])
    cols = np.concatenate([edges[:, 1], edges[:, 0]])
    # Sorted by (row, col): a stable sort on the key row * n + col is that order (lexsort's).
    order = np.argsort(rows * max(n, 1) + cols, kind="stable")
    rows, cols = rows[order], cols[order]
    indptr = np.zeros(n + 1, np.int64)
    np.cumsum(np.bincount(rows, minlength=n), out=indptr[1:])
    length = np.linalg.norm(pts[cols] - pts[rows], axis=1)
    return Roadmap(pts, indptr, cols, length, stats, fence_checked=fence)
