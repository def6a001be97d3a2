"""A* over the roadmap with risk and revisit costs, kinematic successors (paper Eq. 15-18).

Cost (a correction of the paper).  Eq. 15-18 write the evaluation function as
f = h + d with h = C_risk + K e^(V_count - 1) and d the Euclidean step: a
greedy rule with no accumulated cost, which is not A* (no optimality, no
consistency).  Here the cost of a path accumulates, per step into node n,

    c(n) = length_m + risk_weight_m * C_risk(n) + revisit(n),
    revisit(n) = 0                          if V_count(n) == 0
               = K * exp(V_count(n) - 1)    otherwise,

where V_count(n) counts how often earlier legs of the tour used node n (the
caller passes the array) and K = ``revisit_penalty``.  The paper's formula
gives K/e (368 with K = 1000) to every never-visited node too: a constant
offset per step that only punishes paths with many nodes and defeats its
purpose of steering the tour off used nodes; the zero case fixes that.  The
heuristic of the plain node search is the Euclidean distance to the goal:
admissible and consistent, because every step costs at least its length (the
added terms are >= 0).  The heading-constrained search below uses the exact
cost to the goal over the roadmap's nodes with the heading constraint dropped
(:func:`node_cost_to_goal`, one Dijkstra from the goal): every flyable path is
a path of that graph and costs at least as much there (the corner term is
>= 0), so it is admissible; it is consistent by the triangle inequality of
shortest paths; and it dominates the Euclidean one.  Where a new obstacle cuts
the straight way it already knows the detour, so the search no longer fans out
over every state cheaper than the straight line (2,500 pops per amendment leg
became tens to hundreds).  With no ties in cost the path found is the same.

Kinematic successors (the paper's "only successors reachable from the current
heading").  The search state is (node, predecessor) so the arrival heading is
known.  A successor m of n reached from p is allowed only when the corner
p -> n -> m is flyable at the turn radius R: with dpsi in [0, pi] the
horizontal heading change, the fillet's tangent length R tan(dpsi / 2) must
fit in half the horizontal length of each of the two segments, so
consecutive fillets never overlap.  (Roadmap edges already respect the climb
limit.)  Equivalently dpsi <= 2 atan(l_h / (2 R)) for both segments, checked
as ``cos(dpsi) >= cos(2 atan(l_h / 2R))`` with the unit heading vectors, so
the inner loop does one dot product.  A reversal (m == p) has dpsi = pi and
is never allowed for R > 0.  With R <= 0 and no start heading the constraint
is void and the search runs over nodes alone (the same optimum, fewer states).

A state-level optimum may pass a node twice (a loop to change heading); that
is a legitimate flyable path.
"""

from __future__ import annotations

import heapq
from bisect import bisect_left, bisect_right
import math
from dataclasses import dataclass

import numpy as np
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra

from .prm import Roadmap

# Slack of the corner test, so a corner exactly at the limit (e.g. a straight line) passes.
_COS_EPS = 1e-12


@dataclass(frozen=True, eq=False)
class SearchResult:
    """Outcome of one A* query.

    ``nodes``: roadmap node indices (M,) from start to goal for
    :func:`astar_roadmap`; cell indices (M, 3) for :func:`astar_grid`; empty
    unless status == "found".  ``cost`` is the accumulated cost (inf when not
    found), ``length_m`` the Euclidean path length.
    """

    status: str  # "found" | "no_path" | "budget"
    nodes: np.ndarray
    cost: float
    length_m: float
    expansions: int
    # With goal_arrivals > 1: the best path of each distinct final edge into the goal,
    # cheapest first (alternatives[0] is ``nodes``).
    alternatives: tuple = ()

    @property
    def found(self) -> bool:
        return self.status == "found"


def revisit_cost(visit_counts, revisit_penalty: float) -> np.ndarray:
    """Corrected Eq. 16: 0 for never-used nodes, K e^(V_count - 1) otherwise (N,)."""
    v = np.asarray(visit_counts, float)
    with np.errstate(over="ignore"):
        return np.where(v <= 0, 0.0, revisit_penalty * np.exp(v - 1.0))


def corner_cos_limit(horizontal_length_m, turn_radius_m: float) -> np.ndarray:
    """cos of the largest heading change a segment allows at each of its ends (...,).

    The tangent R tan(dpsi/2) fits in half of a segment of horizontal length l when
    dpsi <= 2 atan(l / 2R); cos(2 atan x) = (1 - x^2) / (1 + x^2).  R <= 0: -1 (any turn).
    """
    l = np.asarray(horizontal_length_m, float)
    if turn_radius_m <= 0:
        return np.full(l.shape, -1.0)
    x2 = (l / (2.0 * turn_radius_m)) ** 2
    with np.errstate(invalid="ignore"):
        c = np.where(np.isinf(x2), -1.0, (1.0 - x2) / (1.0 + x2))
    return c


def corner_limits(horizontal_length_m, turn_radius_m: float) -> np.ndarray:
    """The search's per-edge corner test bound: :func:`corner_cos_limit` minus the slack ``_COS_EPS`` (...,)."""
    return corner_cos_limit(horizontal_length_m, turn_radius_m) - _COS_EPS


def corner_ok(heading_in_rad: float, len_in_m: float, heading_out_rad: float, len_out_m: float, turn_radius_m: float) -> bool:
    """Reference (scalar) form of the corner rule: R tan(dpsi/2) <= l/2 for both horizontal lengths."""
    dpsi = abs((heading_out_rad - heading_in_rad + math.pi) % (2.0 * math.pi) - math.pi)
    if turn_radius_m <= 0:
        return True
    if dpsi >= math.pi - 1e-12:
        return False
    t = turn_radius_m * math.tan(0.5 * dpsi)
    return t <= 0.5 * len_in_m + 1e-9 and t <= 0.5 * len_out_m + 1e-9


def astar_roadmap(
    roadmap: Roadmap,
    start: int,
    goal: int,
    *,
    node_risk,
    visit_counts,
    revisit_penalty: float,
    risk_weight_m: float,
    turn_radius_m: float,
    start_heading_rad: float | None = None,
    start_straight_m: float = math.inf,
    max_expansions: int = 2_000_000,
    goal_arrivals: int = 1,
    turn_weight_m: float = 0.0,
) -> SearchResult:
    """A* from node ``start`` to node ``goal`` (see the module docstring for cost and successors).

    ``goal_arrivals`` > 1 keeps the search going after the first arrival, for
    the best paths that reach the goal by up to that many distinct final edges
    (returned in ``alternatives``, cheapest first): the heading the aircraft
    arrives with decides whether the next leg is flyable, so a tour planner
    chains legs by trying them in turn.  The extra search is bounded by
    ``4 x`` the expansions of the first arrival (plus 200).

    ``turn_weight_m`` > 0 adds ``turn_weight_m * (1 - cos dpsi)`` at every corner: an
    aircraft on L1 guidance swings wide of sharp corners (tens of metres at the paper's
    NAVL1_PERIOD), so among paths of similar length the gentler one is the one flown as planned.

    The step along a roadmap edge also carries the roadmap's own ``edge_cost_m`` (0 unless set
    with :func:`autonomy.prm.with_edge_costs`).

    ``node_risk`` (N,) is C_risk (Eq. 12) at each node, ``visit_counts`` (N,)
    V_count.  ``start_heading_rad`` (ENU, from +x counter-clockwise) is the
    heading the aircraft arrives at ``start`` with, on a straight of
    horizontal length ``start_straight_m`` (pass the full length of the
    previous leg's last segment; the rule uses half of it); None leaves the
    first heading free.  The goal heading is free.  No path is a status, not
    an exception: the caller raises NoPathError with the milestone index.
    """
    n_nodes = roadmap.n_nodes
    if not (0 <= start < n_nodes and 0 <= goal < n_nodes):
        raise ValueError(f"start {start} / goal {goal} outside the roadmap (N = {n_nodes})")
    risk = np.asarray(node_risk, float).reshape(-1)
    visits = np.asarray(visit_counts).reshape(-1)
    if len(risk) != n_nodes or len(visits) != n_nodes:
        raise ValueError("node_risk and visit_counts must have one entry per roadmap node")
    if start == goal:
        return SearchResult("found", np.array([start], np.int64), 0.0, 0.0, 0)

    pts = roadmap.points_m
    node_cost_a = risk_weight_m * risk + revisit_cost(visits, revisit_penalty)
    node_cost = node_cost_a.tolist()
    h = np.linalg.norm(pts - pts[goal], axis=1).tolist()

    if turn_radius_m <= 0 and start_heading_rad is None:
        # All node costs zero (e.g. the risk is in the roadmap's edge costs): one lookup less per edge.
        nc = node_cost if any(node_cost) else None
        return _astar_nodes(start, goal, roadmap.node_adjacency, nc, h, pts, max_expansions)

    # Per directed edge: the corner limit of the segment (depends on the turn radius; memoised per
    # roadmap).  A filtered roadmap (prm.sub_roadmap) is searched on its base's adjacency with the
    # edges it lacks blocked: the same search (see _astar_states), no adjacency of its own to build.
    base = roadmap.base if roadmap.base is not None else roadmap
    adj = base.state_adjacency(turn_radius_m)
    limits, kept = adj.cmin, None
    if roadmap.base is not None:
        kept = roadmap.base_edge_ok
        memo = roadmap._search_limit_memo
        key = float(turn_radius_m)
        if key not in memo:
            memo[key] = np.where(kept, np.asarray(adj.cmin), _BLOCKED).tolist()
        limits = memo[key]
    start_dir = None  # free first heading
    if start_heading_rad is not None:
        start_c = float(corner_limits(start_straight_m, turn_radius_m))
        start_dir = (math.cos(start_heading_rad), math.sin(start_heading_rad), start_c)
    arrivals = max(1, int(goal_arrivals))
    # A search that emptied its heap without reaching the goal closed every state reachable from
    # its start (each popped state is expanded, its successors pushed): from a start whose first
    # states all lie among those, no search reaches the goal either, whatever the node costs, and
    # it would explore the same states again (tens of thousands, ~90 ms, when the way back to the
    # entry is cut and the tour tries it from every milestone and arrival in turn).
    exhausted = roadmap._exhausted_memo.setdefault((goal, float(turn_radius_m)), [])
    if exhausted:
        first = np.asarray([row[0] for row in _first_rows(adj.rows[start], limits, start_dir)], np.int64)
        if any(bool(c[first].all()) for c in exhausted):
            return _fail("no_path", 0)
    # A search run earlier in this planning call (the memo lives on the base roadmap's adjacency)
    # with the same inputs would repeat itself step by step if no edge it popped is blocked now
    # and no edge it examined while blocked is kept now (see _search_repeats): reuse its outcome.
    # The heuristic depends on this roadmap's edges too (not only the base's): it is part of the key.
    h_graph = node_cost_to_goal(roadmap, goal, node_cost_a)
    if h_graph is not None:
        if not math.isfinite(h_graph[start]):
            return _fail("no_path", 0)  # not even without the heading constraint
        h = h_graph.tolist()
    key = (start, goal, start_dir, arrivals, float(turn_weight_m), max_expansions,
           np.asarray(node_cost).tobytes(), h_graph.tobytes() if h_graph is not None else None)
    earlier = adj.searches.setdefault(key, [])
    for old in earlier:
        if _search_repeats(adj, base, old, kept):
            return _copy_result(old["result"])
    _, indices, _, ux, uy, _ = base.search_lists
    record: list = []
    closed_out: list = []
    res = _astar_states(
        start, goal, adj, indices, ux, uy, node_cost, h, start_dir, pts, max_expansions,
        arrivals, float(turn_weight_m), limits, record, closed_out,
    )
    earlier.append({"result": res, "record": record, "closed": closed_out[0], "kept": kept, "examined": None,
                    "popped": None})
    if res.status == "no_path":
        exhausted.append(np.frombuffer(closed_out[0], np.uint8)[:-1].astype(bool))
    return _copy_result(res)


def node_cost_to_goal(roadmap: Roadmap, goal: int, node_cost) -> np.ndarray | None:
    """Cheapest cost [m] from every node to ``goal`` over the roadmap's edges, heading constraint
    dropped: a step u -> v costs ``step_m`` + ``node_cost[v]`` as in the search (inf: no path).

    One Dijkstra from the goal over the reversed edges (the reverse of edge u -> v costs what
    v -> u costs).  None when the roadmap holds an edge twice (no reverse map): the caller keeps
    the Euclidean heuristic.
    """
    rev = roadmap.reverse_edge
    if rev is None:
        return None
    step, src = roadmap.step_and_sources
    n = roadmap.n_nodes
    graph = csr_matrix((step[rev] + np.asarray(node_cost, float)[src], roadmap.indices, roadmap.indptr), shape=(n, n))
    return dijkstra(graph, directed=True, indices=goal)


def _first_rows(rows, limits, start_dir) -> list:
    """The rows of the directed edges a heading-constrained search from this node's ``rows``
    pushes first (its start expansion): not blocked, and flyable from ``start_dir`` if given."""
    out = []
    for row in rows:
        e, _v, _length, x, y, _c = row
        c = limits[e]
        if c >= _BLOCKED:
            continue
        if start_dir is not None:
            dot = start_dir[0] * x + start_dir[1] * y
            if dot < start_dir[2] or dot < c:
                continue
        out.append(row)
    return out


_BLOCKED = 2.0  # corner limit of an edge a filtered roadmap lacks: no dot product reaches it


def _copy_result(r: SearchResult) -> SearchResult:
    return SearchResult(r.status, r.nodes.copy(), r.cost, r.length_m, r.expansions, tuple(a.copy() for a in r.alternatives))


def _search_repeats(adj, base: Roadmap, old: dict, kept) -> bool:
    """Whether the earlier search ``old`` would run step by step the same with the edges ``kept`` now.

    An edge blocked then and kept now matters if it was examined at all.  An edge kept then and
    blocked now matters only if it was popped then: one only pushed and never popped was never
    the heap's minimum, so without it every pop is the same (a total order on (f, state)), its
    own g and parent are never read, and the search ends at the same step (it ends only at a
    pop or an empty heap, and a heap holding only such edges would have popped one).  Neither
    kind: the same pops, pushes and result.
    """
    if old["kept"] is None and kept is None:
        return True
    n = len(adj.cmin)
    if old["popped"] is None:
        old["popped"] = np.flatnonzero(np.frombuffer(old.pop("closed"), np.uint8)[:n])
    if kept is not None and not kept[old["popped"]].all():
        return False
    if old["kept"] is None:
        return True  # nothing was blocked then
    if old["examined"] is None:
        old["examined"] = _examined_edges(adj, base, old["record"])
        old["record"] = None
    ex = old["examined"]
    now = np.ones(len(ex), bool) if kept is None else kept[ex]
    return not bool(np.any(~old["kept"][ex] & now))


def _examined_edges(adj, base: Roadmap, record: list) -> np.ndarray:
    """The directed edge ids in the row slices a search recorded as (node, i, j) (i < 0: all out-edges)."""
    if not record:
        return np.zeros(0, np.int64)
    rec = np.asarray(record, np.int64).reshape(-1, 3)
    u, i, j = rec[:, 0], rec[:, 1], rec[:, 2]
    full = i < 0
    # Every out-edge, CSR order.
    lo_f, hi_f = base.indptr[u[full]], base.indptr[u[full] + 1]
    # A cone slice of the doubled, heading-sorted list: position k is cone_order[ptr + k mod count].
    cnt = (adj.cone_ptr[u + 1] - adj.cone_ptr[u])[~full]
    ptr = adj.cone_ptr[u][~full]
    lo_c, hi_c = i[~full], j[~full]
    parts = []
    for lo, hi, wrap, off in ((lo_f, hi_f, None, None), (lo_c, hi_c, cnt, ptr)):
        n = hi - lo
        if not len(n) or n.sum() == 0:
            continue
        start = np.repeat(lo, n)
        k = start + (np.arange(n.sum()) - np.repeat(np.cumsum(n) - n, n))
        if wrap is None:
            parts.append(k)
        else:
            parts.append(adj.cone_order[np.repeat(off, n) + k % np.repeat(wrap, n)])
    return np.concatenate(parts) if parts else np.zeros(0, np.int64)  # (repeats do no harm)


def _astar_nodes(start, goal, adj, node_cost, h, pts, max_expansions) -> SearchResult:
    """Plain A* over nodes (heading constraint void); ``adj[u]`` = [(v, step), ...]; ``node_cost`` None: all 0.

    No closed test on successors: the heuristic is consistent (every step costs at least its
    length, h is the straight-line distance), so a closed node's g is final and ``ng < g[v]``
    already rejects it; stale heap entries are skipped when popped.
    """
    n = len(h)
    inf = math.inf
    g = [inf] * n
    parent = [-1] * n
    closed = bytearray(n)
    g[start] = 0.0
    heap = [(h[start], start)]
    pop, push = heapq.heappop, heapq.heappush
    expansions = 0
    while heap:
        _, u = pop(heap)
        if closed[u]:
            continue
        if u == goal:
            path = _unwind(parent, u)
            return SearchResult("found", np.array(path, np.int64), g[u], _polyline_length(pts[path]), expansions)
        closed[u] = 1
        expansions += 1
        if expansions > max_expansions:
            return _fail("budget", expansions)
        gu = g[u]
        if node_cost is None:
            for v, length in adj[u]:
                ng = gu + length
                if ng < g[v]:
                    g[v] = ng
                    parent[v] = u
                    push(heap, (ng + h[v], v))
        else:
            for v, length in adj[u]:
                ng = gu + length + node_cost[v]
                if ng < g[v]:
                    g[v] = ng
                    parent[v] = u
                    push(heap, (ng + h[v], v))
    return _fail("no_path", expansions)


def _astar_states(start, goal, adj, node_of, hx_of, hy_of, node_cost, h, start_dir, pts, max_expansions,
                  goal_arrivals=1, turn_w=0.0, limits=None, record=None, closed_out=None):
    """A* over (node, predecessor) states; state e < 2E is the directed edge arrived by, 2E the start.

    ``limits`` (2E,): each edge's corner limit as a successor (default ``adj.cmin``); an edge with
    ``_BLOCKED`` is never taken, which searches a filtered roadmap on its base's adjacency.  That
    is the same search as over the filtered roadmap's own adjacency: its edge ids are the base's
    kept ones in the same order (the heap's tie-break on state ids and every row's order agree),
    and a cone slice holds the same kept edges.  ``record`` (a list) receives (node, i, j) per
    scanned row slice (i < 0: all of the node's out-edges), the edges the search examined;
    ``closed_out`` (a list) receives the search's closed flags (per state; when it returns, 1 for
    every state it popped, the one it stopped at included).

    ``adj`` is the roadmap's :class:`~autonomy.prm.StateAdjacency` at the turn radius; per edge
    e, ``node_of[e]`` is its head node and ``hx_of[e], hy_of[e]`` its unit horizontal heading.
    A state's successors are looked up in the cone of headings its corner limit allows (a
    superset by a rounding pad; the dot-product test below decides, exactly as over all
    out-edges).  No closed test on successors: as in :func:`_astar_nodes` the heuristic is
    consistent (the corner cost is >= 0 too).
    """
    rows_of, cone_rows, cone_theta = adj.rows, adj.cone_rows, adj.cone_theta
    cmin, theta, half = adj.cmin, adj.theta, adj.half
    limit = cmin if limits is None else limits
    rec = record.append if record is not None else (lambda _: None)
    pi, tau = math.pi, 2.0 * math.pi
    n_states = len(cmin) + 1
    s0 = n_states - 1
    inf = math.inf
    g = [inf] * n_states
    parent = [-1] * n_states
    closed = bytearray(n_states)
    g[s0] = 0.0
    closed[s0] = 1
    if closed_out is not None:
        closed_out.append(closed)
    pop, push = heapq.heappop, heapq.heappush
    # Expand the start state here: its incoming heading may be free (start_dir None), which the
    # main loop's dot-product test cannot express.
    heap = []
    rec((start, -1, -1))
    for e, v, length, _x, _y, _c in _first_rows(rows_of[start], limit, start_dir):
        ng = length + node_cost[v]
        g[e] = ng
        parent[e] = s0
        push(heap, (ng + h[v], e))
    expansions = 1
    found: list[tuple[list[int], float]] = []
    extra_budget = math.inf

    def result(exp):
        path0, cost0 = found[0]
        alts = tuple(np.array(p, np.int64) for p, _ in found)
        return SearchResult("found", alts[0], cost0, _polyline_length(pts[path0]), exp, alts)

    while heap:
        _, s = pop(heap)
        if closed[s]:
            continue
        u = node_of[s]
        if u == goal:
            # Goal states are terminal: never expanded, so each one found is a distinct final edge.
            closed[s] = 1
            states = _unwind(parent, s)
            found.append(([start] + [node_of[t] for t in states[1:]], g[s]))
            if len(found) >= goal_arrivals:
                return result(expansions)
            if len(found) == 1:
                extra_budget = expansions + 4 * expansions + 200
            continue
        if expansions > extra_budget:
            closed[s] = 1  # (popped: recorded for the search memo; the search ends here)
            return result(expansions)
        closed[s] = 1
        expansions += 1
        if expansions > max_expansions:
            return result(expansions) if found else _fail("budget", expansions)
        gs = g[s]
        hx, hy, cl = hx_of[s], hy_of[s], cmin[s]
        a = half[s]
        if a >= pi:
            rows = rows_of[u]
            rec((u, -1, -1))
        else:
            lo = theta[s] - a
            if lo < -pi:
                lo += tau
            ths = cone_theta[u]
            i = bisect_left(ths, lo)
            j = bisect_right(ths, lo + a + a, i)
            rows = cone_rows[u][i:j]
            rec((u, i, j))
        if limits is None:
            for e, v, length, x, y, c in rows:
                dot = hx * x + hy * y
                if dot < cl or dot < c:
                    continue
                ng = gs + length + node_cost[v] + turn_w * (1.0 - dot)
                if ng < g[e]:
                    g[e] = ng
                    parent[e] = s
                    push(heap, (ng + h[v], e))
        else:  # the same loop with the per-search limits (blocked edges)
            for e, v, length, x, y, c in rows:
                dot = hx * x + hy * y
                if dot < cl or dot < limit[e]:
                    continue
                ng = gs + length + node_cost[v] + turn_w * (1.0 - dot)
                if ng < g[e]:
                    g[e] = ng
                    parent[e] = s
                    push(heap, (ng + h[v], e))
    return result(expansions) if found else _fail("no_path", expansions)


# -- grid baseline (Table II) ---------------------------------------------------


def astar_grid(
    risk,
    resolution_m: float,
    start,
    goal,
    *,
    risk_weight_m: float,
    blocked_threshold: float = 1.0,
    visit_counts=None,
    revisit_penalty: float = 0.0,
    max_expansions: int = 20_000_000,
) -> SearchResult:
    """A* over every cell of a risk grid (nx, ny, nz), 26-connected: the Table II baseline.

    The step into cell c costs ``step length + risk_weight_m * C_risk(c) +
    revisit(c)`` (the same cost as :func:`astar_roadmap`); cells with
    ``risk >= blocked_threshold`` are impassable; heuristic: Euclidean
    distance.  No heading constraint (a 26-connected lattice cannot honour a
    turn radius above the cell size without a (cell, direction) state; see
    sitl/bench_table2.py).  ``nodes`` of the result are cell indices (M, 3).
    """
    r = np.asarray(risk, float)
    if r.ndim != 3:
        raise ValueError(f"risk must be (nx, ny, nz), got shape {r.shape}")
    nx, ny, nz = r.shape
    s = tuple(int(v) for v in start)
    t = tuple(int(v) for v in goal)
    for name, c in (("start", s), ("goal", t)):
        if len(c) != 3 or not all(0 <= c[i] < r.shape[i] for i in range(3)):
            raise ValueError(f"{name} {c} outside the grid {r.shape}")
    # Pad by one blocked cell on every side so neighbour offsets never leave the array.
    py, pz = ny + 2, nz + 2
    cost = risk_weight_m * r
    if visit_counts is not None:
        cost = cost + revisit_cost(np.asarray(visit_counts).reshape(r.shape), revisit_penalty)
    blocked = np.ones((nx + 2, ny + 2, nz + 2), bool)
    blocked[1:-1, 1:-1, 1:-1] = r >= blocked_threshold
    cost_p = np.zeros(blocked.shape)
    cost_p[1:-1, 1:-1, 1:-1] = cost
    flat = lambda c: ((c[0] + 1) * py + (c[1] + 1)) * pz + (c[2] + 1)  # noqa: E731
    fs, ft = flat(s), flat(t)
    if blocked.flat[fs] or blocked.flat[ft]:
        return _fail("no_path", 0)
    if fs == ft:
        return SearchResult("found", np.array([s], np.int64), 0.0, 0.0, 0)
    ii, jj, kk = np.meshgrid(*(np.arange(m) - 1 for m in blocked.shape), indexing="ij", sparse=True)
    hgrid = resolution_m * np.sqrt((ii - t[0]) ** 2 + (jj - t[1]) ** 2 + (kk - t[2]) ** 2)
    h = hgrid.ravel().tolist()
    node_cost = cost_p.ravel().tolist()
    closed = bytearray(blocked.ravel().astype(np.uint8).tobytes())  # blocked cells count as closed
    offsets = []
    steps = []
    for di in (-1, 0, 1):
        for dj in (-1, 0, 1):
            for dk in (-1, 0, 1):
                if di or dj or dk:
                    offsets.append((di * py + dj) * pz + dk)
                    steps.append(resolution_m * math.sqrt(di * di + dj * dj + dk * dk))
    moves = list(zip(offsets, steps))
    size = len(h)
    inf = math.inf
    g = [inf] * size
    parent = [-1] * size
    g[fs] = 0.0
    heap = [(h[fs], fs)]
    pop, push = heapq.heappop, heapq.heappush
    expansions = 0
    while heap:
        _, u = pop(heap)
        if closed[u]:
            continue
        if u == ft:
            path = _unwind(parent, u)
            cells = np.array([np.unravel_index(p, blocked.shape) for p in path], np.int64) - 1
            length = _polyline_length(cells * resolution_m)
            return SearchResult("found", cells, g[u], length, expansions)
        closed[u] = 1
        expansions += 1
        if expansions > max_expansions:
            return _fail("budget", expansions)
        gu = g[u]
        for off, step in moves:
            v = u + off
            if closed[v]:
                continue
            ng = gu + step + node_cost[v]
            if ng < g[v]:
                g[v] = ng
                parent[v] = u
                push(heap, (ng + h[v], v))
    return _fail("no_path", expansions)


# -- helpers -------------------------------------------------------------------


def _unwind(parent: list, s: int) -> list:
    out = [s]
    while parent[s] != -1:
        s = parent[s]
        out.append(s)
    out.reverse()
    return out


def _polyline_length(p: np.ndarray) -> float:
    p = np.asarray(p, float)
    return float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum()) if len(p) > 1 else 0.0


def _fail(status: str, expansions: int) -> SearchResult:
    return SearchResult(status, np.zeros(0, np.int64), math.inf, math.inf, expansions)
