"""Global planner, first half: safe samples, milestones, tour order.

Paper section III-B, Algorithm 1 lines 13-15:

1. draw random samples in the cells of the risk grid whose collision risk is
   below the threshold delta (:func:`draw_safe_samples`);
2. choose the number of milestones K from the camera footprint (Eq. 14,
   :func:`milestone_count_heuristic`);
3. cluster the samples flown at survey altitude with K-medoids (Eq. 13,
   FasterPAM from the ``kmedoids`` package, :func:`cluster_milestones`); the
   medoids are the milestones and their Voronoi cells tessellate the survey
   area (:func:`voronoi_labels`, :func:`voronoi_polygons`);
4. order the milestones into a tour from the start: greedy nearest
   neighbour, then 2-opt and Or-opt until no move improves it
   (:func:`order_tour`).

All functions are pure and deterministic for a given seed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import kmedoids
import numpy as np
from scipy.spatial.distance import cdist

from .errors import NoSafeSamplesError
from .risk import RiskGrid
from .world import World

# Rejection sampling: rounds of vectorised batches.  A round draws the number
# still missing divided by the acceptance rate seen so far, with a margin,
# so most requests fill in one or two rounds; batches are bounded so a
# region where almost everything is rejected costs bounded work.
_MAX_ROUNDS = 16
_BATCH_MARGIN = 1.25
_MIN_BATCH = 64
# Total candidates per requested sample (at least _MIN_BUDGET): an acceptance
# rate below about 1 / _BUDGET_PER_SAMPLE gives up with what it has.
_BUDGET_PER_SAMPLE = 50
_MIN_BUDGET = 5000
# Above this many points FasterPAM runs on random subsets of this size
# (CLARA) and every initialisation is scored on all points: the N x N
# dissimilarity matrix and each FasterPAM pass grow as N^2 (about 0.25 s a
# run at 2000 points, 0.6 s at 3000 on this machine's class of CPU).
_MAX_PAM_POINTS = 2000
# BUILD initialisation costs O(N^2 k) (2 s at 3000 points, k = 14), so it is
# used as the first initialisation only up to this many points.
_MAX_BUILD_POINTS = 1000
# Improvements smaller than this [m] are not moves: it guarantees that the
# local search terminates on floating-point ties.
_TOUR_EPS_M = 1e-9


# ---------------------------------------------------------------------------
# Safe samples (Algorithm 1, line 13)
# ---------------------------------------------------------------------------


@dataclass(frozen=True)
class SafeSamples:
    """Random valid points in safe cells (C_risk < delta), ENU metres.

    ``is_survey`` marks the samples at exactly the survey altitude (the
    milestone candidates); the others are spread through the 3D safe cells
    and give the roadmap its connectivity.  ``n_requested`` is what was asked
    for; fewer are returned only when rejection kept failing
    (``len(points_m) < n_requested``: the safe region is mostly invalid).
    """

    points_m: np.ndarray  # (N, 3)
    risk: np.ndarray  # (N,) C_risk of each sample's cell, < threshold
    is_survey: np.ndarray  # (N,) bool
    n_requested: int = 0
    n_candidates: int = 0  # candidates drawn in total (accepted, rejected, or surplus of a batch)

    def __len__(self) -> int:
        return len(self.points_m)

    @property
    def survey_points_m(self) -> np.ndarray:
        return self.points_m[self.is_survey]


def draw_safe_samples(
    grid: RiskGrid,
    world: World,
    *,
    threshold: float,
    n_samples: int,
    survey_alt_m: float,
    min_clearance_m: float,
    seed: int,
    survey_fraction: float = 0.5,
) -> SafeSamples:
    """Uniform random valid points in the cells with C_risk < ``threshold``.

    ``round(survey_fraction * n_samples)`` samples lie at z = ``survey_alt_m``
    in the safe cells of the grid layer containing that altitude, the rest
    uniformly in the union of all safe cells (every cell has the same volume,
    so a uniform cell then a uniform point in it is uniform over the union).
    A candidate is kept only if it lies inside the fence polygon and band,
    has obstacle clearance >= ``min_clearance_m``, and its cell is safe.
    Rejected candidates are redrawn in vectorised batches, for at most
    ``_MAX_ROUNDS`` rounds and ``_BUDGET_PER_SAMPLE`` candidates per
    requested sample; if that runs out, fewer samples are returned.

    Raises :class:`NoSafeSamplesError` if no cell is below the threshold, if
    survey samples are asked for and no cell of the survey layer is safe, or
    if no valid sample of a requested kind could be drawn.
    """
    if n_samples < 1:
        raise ValueError(f"n_samples must be >= 1, got {n_samples}")
    if not 0.0 <= survey_fraction <= 1.0:
        raise ValueError(f"survey_fraction must be in [0, 1], got {survey_fraction}")
    rng = np.random.default_rng(seed)
    safe = grid.risk < threshold
    n_safe = int(np.count_nonzero(safe))
    if n_safe == 0:
        raise NoSafeSamplesError(
            f"no risk-grid cell has C_risk below the threshold {threshold:g} (0 of {safe.size} cells); raise the threshold"
        )
    n_survey = int(round(survey_fraction * n_samples))
    n_free = n_samples - n_survey

    res = grid.resolution_m
    corner0 = grid.origin_m - 0.5 * res  # low corner of cell (0, 0, 0)
    all_cells = np.argwhere(safe)  # (M, 3)

    def accept(p: np.ndarray) -> np.ndarray:
        ok = world.inside(p)
        ok &= world.clearance_m(p) >= min_clearance_m
        # Guards the float rounding of lo + u * res onto the next cell's face.
        ok &= grid.risk_at(p) < threshold
        return ok

    def draw(cells: np.ndarray, count: int, fixed_z: float | None) -> tuple[np.ndarray, int]:
        kept: list[np.ndarray] = []
        have = 0
        drawn = 0
        rate = 1.0  # acceptance rate seen so far; sizes the next batch
        budget = max(_MIN_BUDGET, _BUDGET_PER_SAMPLE * count)
        for _ in range(_MAX_ROUNDS):
            if have >= count or drawn >= budget:
                break
            want = math.ceil(_BATCH_MARGIN * (count - have) / rate)
            m = int(min(budget - drawn, max(_MIN_BATCH, want)))
            c = cells[rng.integers(len(cells), size=m)]
            p = corner0 + (c + rng.random((m, 3))) * res
            if fixed_z is not None:
                p[:, 2] = fixed_z
            drawn += m
            ok = accept(p)
            p = p[ok]
            kept.append(p[: count - have])
            have += len(kept[-1])
            rate = max(float(np.count_nonzero(ok)) / m, 1.0 / budget)
        out = np.concatenate(kept) if kept else np.zeros((0, 3))
        return out, drawn

    survey = np.zeros((0, 3))
    drawn_total = 0
    if n_survey:
        iz = int(np.floor((survey_alt_m - corner0[2]) / res))
        layer_cells = all_cells[all_cells[:, 2] == iz] if 0 <= iz < grid.shape[2] else all_cells[:0]
        if len(layer_cells) == 0:
            raise NoSafeSamplesError(
                f"no cell at the survey altitude {survey_alt_m:g} m has C_risk below the threshold {threshold:g} "
                f"({n_safe} of {safe.size} cells below it elsewhere)"
            )
        survey, d = draw(layer_cells, n_survey, float(survey_alt_m))
        drawn_total += d
        if len(survey) == 0:
            raise NoSafeSamplesError(
                f"no valid survey sample in the {len(layer_cells)} safe cells at {survey_alt_m:g} m "
                f"(threshold {threshold:g}, clearance {min_clearance_m:g} m, {d} candidates rejected)"
            )
    free = np.zeros((0, 3))
    if n_free:
        free, d = draw(all_cells, n_free, None)
        drawn_total += d
        if len(free) == 0:
            raise NoSafeSamplesError(
                f"no valid sample in the {n_safe} cells below the threshold {threshold:g} "
                f"(clearance {min_clearance_m:g} m, {d} candidates rejected)"
            )
    points = np.concatenate([survey, free])
    is_survey = np.zeros(len(points), dtype=bool)
    is_survey[: len(survey)] = True
    return SafeSamples(points, grid.risk_at(points), is_survey, int(n_samples), int(drawn_total))


# ---------------------------------------------------------------------------
# Number of milestones (Eq. 14)
# ---------------------------------------------------------------------------


def milestone_count_heuristic(area_m2: float, survey_alt_m: float, fov_deg: float) -> int:
    """Eq. 14: K = A / (pi h^2 tan^2(fov / 2)), rounded to nearest, at least 1.

    The denominator is the area of the camera's nadir footprint disc at
    height h [m] with full field of view ``fov_deg``; A is the survey area
    [m^2].  E.g. 834 m x 577 m at h = 180 m, fov = 60 deg gives 14.
    """
    if not (np.isfinite(area_m2) and area_m2 >= 0):
        raise ValueError(f"area_m2 must be finite and >= 0, got {area_m2}")
    if not (np.isfinite(survey_alt_m) and survey_alt_m > 0):
        raise ValueError(f"survey_alt_m must be > 0, got {survey_alt_m}")
    if not 0.0 < fov_deg < 180.0:
        raise ValueError(f"fov_deg must be in (0, 180), got {fov_deg}")
    footprint_m2 = math.pi * (survey_alt_m * math.tan(math.radians(fov_deg) / 2.0)) ** 2
    return max(1, int(round(area_m2 / footprint_m2)))


# ---------------------------------------------------------------------------
# K-medoids (Eq. 13)
# ---------------------------------------------------------------------------


@dataclass(frozen=True)
class Clustering:
    """K-medoids result: indices into the clustered points."""

    medoid_indices: np.ndarray  # (k,) int
    labels: np.ndarray  # (N,) int in [0, k): index into medoid_indices
    objective: float  # Eq. 13 [m]: sum of member-to-medoid distances
    n_init: int = 1


def _pairwise_m(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Euclidean distance matrix (len(a), len(b)) [m], without an (N, M, d) temporary."""
    return cdist(a, b)


def _assign(points: np.ndarray, medoids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Nearest medoid label and distance of each point; chunked to bound memory."""
    n = len(points)
    labels = np.empty(n, dtype=np.int64)
    dist = np.empty(n)
    step = max(1, 2_000_000 // max(1, len(medoids)))
    for s in range(0, n, step):
        d = _pairwise_m(points[s : s + step], medoids)
        labels[s : s + step] = np.argmin(d, axis=1)
        dist[s : s + step] = d[np.arange(len(d)), labels[s : s + step]]
    return labels, dist


def objective(points, medoid_indices) -> float:
    """Eq. 13: sum over clusters of the distances of members to their medoid [m].

    Members are assigned to their nearest medoid (the assignment that
    minimises Eq. 13 for the given medoids); Euclidean in the points' own
    dimension.
    """
    p = np.asarray(points, float)
    m = p[np.asarray(medoid_indices, dtype=np.int64)]
    _, d = _assign(p, m)
    return float(d.sum())


def _complete_medoids(points: np.ndarray, medoids: np.ndarray, k: int) -> np.ndarray:
    """Pad to k distinct medoids with the farthest points (never raises Eq. 13).

    FasterPAM's BUILD returns fewer than k medoids when points coincide
    (every further medoid would gain nothing); a caller asking for k
    milestones gets k distinct sample indices anyway.
    """
    med = list(dict.fromkeys(int(i) for i in medoids))
    if len(med) >= k:
        return np.array(med[:k], dtype=np.int64)
    _, d = _assign(points, points[med])
    d[med] = -1.0
    while len(med) < k:
        j = int(np.argmax(d))
        med.append(j)
        d = np.minimum(d, np.linalg.norm(points - points[j], axis=1))
        d[med] = -1.0
    return np.array(med, dtype=np.int64)


def cluster_milestones(points_m, k: int, *, seed: int, n_init: int = 8) -> Clustering:
    """K-medoids (FasterPAM) on Euclidean distance, best of ``n_init`` initialisations.

    Pass the survey samples' xy to cluster on horizontal distance, as the
    paper does.  The first initialisation is BUILD (deterministic, usually
    good; up to ``_MAX_BUILD_POINTS`` points), the others random with seeds
    drawn from ``seed``; the one with the smallest Eq. 13 objective is kept.
    Above ``_MAX_PAM_POINTS`` points each run clusters a random subset
    (CLARA) and is scored on all points.

    Raises :class:`NoSafeSamplesError` if there are fewer points than ``k``.
    """
    p = np.asarray(points_m, float)
    if p.ndim != 2:
        raise ValueError(f"points_m must be (N, d), got shape {p.shape}")
    if k < 1:
        raise ValueError(f"k must be >= 1, got {k}")
    if n_init < 1:
        raise ValueError(f"n_init must be >= 1, got {n_init}")
    n = len(p)
    if k > n:
        raise NoSafeSamplesError(f"only {n} safe samples for {k} milestones; lower K or raise the threshold")
    rng = np.random.default_rng(seed)
    seeds = rng.integers(0, 2**31 - 1, size=n_init)
    subset = n > _MAX_PAM_POINTS
    diss = None if subset else _pairwise_m(p, p)
    best: tuple[float, np.ndarray] | None = None
    for r in range(n_init):
        if subset:
            idx = np.sort(rng.choice(n, size=_MAX_PAM_POINTS, replace=False))
            d = _pairwise_m(p[idx], p[idx])
        else:
            idx = None
            d = diss
        init = "build" if r == 0 and len(d) <= _MAX_BUILD_POINTS else "random"
        res = kmedoids.fasterpam(d, k, init=init, random_state=int(seeds[r]), n_cpu=1)
        med = np.asarray(res.medoids, dtype=np.int64)
        if idx is not None:
            med = idx[med]
        med = _complete_medoids(p, med, k)
        obj = objective(p, med)
        if best is None or obj < best[0] - 1e-12:
            best = (obj, med)
    assert best is not None
    med = best[1]
    labels, dist = _assign(p, p[med])
    return Clustering(med, labels, float(dist.sum()), n_init)


# ---------------------------------------------------------------------------
# Voronoi tessellation of the survey area
# ---------------------------------------------------------------------------


def voronoi_labels(medoids_xy, points_xy) -> np.ndarray:
    """Index of the nearest medoid for each point (...,): the Voronoi cell it lies in."""
    m = np.asarray(medoids_xy, float).reshape(-1, 2)
    p = np.asarray(points_xy, float)
    shape = p.shape[:-1]
    labels, _ = _assign(p.reshape(-1, 2), m)
    return labels.reshape(shape)


def _clip_halfplane(poly: np.ndarray, normal: np.ndarray, offset: float) -> np.ndarray:
    """Sutherland-Hodgman: the part of a convex polygon with normal . x <= offset."""
    if len(poly) == 0:
        return poly
    s = poly @ normal - offset  # <= 0 inside
    inside = s <= 0
    if inside.all():
        return poly
    if not inside.any():
        return poly[:0]
    nxt = np.roll(np.arange(len(poly)), -1)
    out = []
    for i in range(len(poly)):
        j = nxt[i]
        if inside[i]:
            out.append(poly[i])
        if inside[i] != inside[j]:
            t = s[i] / (s[i] - s[j])
            out.append(poly[i] + t * (poly[j] - poly[i]))
    return np.array(out).reshape(-1, 2)


def voronoi_polygons(medoids_xy, bbox) -> list[np.ndarray]:
    """Voronoi cell of each medoid, clipped to ``bbox`` = (xmin, ymin, xmax, ymax) [m].

    Each cell is the box cut by the bisector half-planes of the other
    medoids (exact for any k, including 1, 2 and collinear medoids); a list
    of counter-clockwise (M, 2) vertex arrays, empty (0, 2) for a medoid
    whose cell misses the box.  Coincident medoids share one cell.
    """
    m = np.asarray(medoids_xy, float).reshape(-1, 2)
    xmin, ymin, xmax, ymax = (float(v) for v in bbox)
    if not (xmax > xmin and ymax > ymin):
        raise ValueError(f"bbox must be (xmin, ymin, xmax, ymax) with positive extent, got {bbox}")
    box = np.array([[xmin, ymin], [xmax, ymin], [xmax, ymax], [xmin, ymax]])
    cells = []
    for i in range(len(m)):
        d = np.linalg.norm(m - m[i], axis=1)
        poly = box
        # Nearest first: a bisector half as far as the farthest vertex cannot cut, nor can any farther one.
        for j in np.argsort(d, kind="stable"):
            if j == i or d[j] < 1e-12:
                continue
            if len(poly) == 0 or 0.5 * d[j] >= np.linalg.norm(poly - m[i], axis=1).max():
                break
            normal = m[j] - m[i]
            poly = _clip_halfplane(poly, normal, 0.5 * float(m[j] @ m[j] - m[i] @ m[i]))
        cells.append(poly)
    return cells


# ---------------------------------------------------------------------------
# Tour order (greedy nearest neighbour + 2-opt + Or-opt)
# ---------------------------------------------------------------------------


@dataclass(frozen=True)
class TourOrder:
    """Visiting order of the milestones (indices into the milestone array)."""

    order: np.ndarray  # (k,) int, improved
    greedy_order: np.ndarray  # (k,) int, nearest neighbour from the start
    greedy_length_m: float
    improved_length_m: float
    return_to_start: bool = True
    n_moves: int = 0  # improving 2-opt / Or-opt moves applied


def _path_length(dist: np.ndarray, path: np.ndarray) -> float:
    return float(dist[path[:-1], path[1:]].sum())


def _best_two_opt(dist: np.ndarray, path: np.ndarray) -> tuple[float, int, int]:
    """Best reversal of path[i..j], 1 <= i < j <= n - 2 (ends fixed): (delta, i, j)."""
    n = len(path)
    i, j = np.triu_indices(n - 2, k=1)
    i = i + 1
    j = j + 1
    if len(i) == 0:
        return 0.0, 0, 0
    a, b, c, d = path[i - 1], path[i], path[j], path[j + 1]
    delta = dist[a, c] + dist[b, d] - dist[a, b] - dist[c, d]
    t = int(np.argmin(delta))
    return float(delta[t]), int(i[t]), int(j[t])


def _best_or_opt(dist: np.ndarray, path: np.ndarray, max_len: int = 3) -> tuple[float, int, int, int, bool]:
    """Best move of an interior segment of 1..max_len nodes into another edge, maybe reversed.

    Returns (delta, s, length, t, reversed): the segment path[s:s+length]
    goes between path[t] and path[t+1] (an edge not touching the segment).
    """
    n = len(path)
    best = (0.0, 0, 0, 0, False)
    t_all = np.arange(n - 1)  # edges (t, t+1)
    for seg_len in range(1, max_len + 1):
        s = np.arange(1, n - seg_len)  # segment inside positions 1..n-2
        if len(s) == 0:
            break
        first, last = path[s], path[s + seg_len - 1]
        prev, nxt = path[s - 1], path[s + seg_len]
        gain = dist[prev, first] + dist[last, nxt] - dist[prev, nxt]  # (S,)
        u, v = path[t_all], path[t_all + 1]  # (T,)
        base = -dist[u, v][None, :]
        fwd = dist[u[None, :], first[:, None]] + dist[last[:, None], v[None, :]] + base
        rev = dist[u[None, :], last[:, None]] + dist[first[:, None], v[None, :]] + base
        # Edges from s-1 to s+seg_len-1 touch the segment (or are inside it).
        touching = (t_all[None, :] >= (s - 1)[:, None]) & (t_all[None, :] <= (s + seg_len - 1)[:, None])
        for cost, is_rev in ((fwd, False), (rev, True)):
            if seg_len == 1 and is_rev:
                continue  # a single node reversed is the same move
            delta = np.where(touching, np.inf, cost - gain[:, None])
            r, c = np.unravel_index(int(np.argmin(delta)), delta.shape)
            if delta[r, c] < best[0]:
                best = (float(delta[r, c]), int(s[r]), seg_len, int(c), is_rev)
    return best


def _apply_or_opt(path: np.ndarray, s: int, seg_len: int, t: int, is_rev: bool) -> np.ndarray:
    seg = path[s : s + seg_len]
    if is_rev:
        seg = seg[::-1]
    rest = np.concatenate([path[:s], path[s + seg_len :]])
    # Edge (t, t+1) of the old path: position of path[t] in rest.
    pos = t if t < s else t - seg_len
    return np.concatenate([rest[: pos + 1], seg, rest[pos + 1 :]])


def order_tour(start_m, milestones_m, *, return_to_start: bool = True) -> TourOrder:
    """Visit order of the milestones from a fixed start; Euclidean 3D distances [m].

    Greedy nearest neighbour from the start (the paper), then best-improvement
    local search with 2-opt (segment reversal) and Or-opt (moving a segment
    of 1-3 milestones elsewhere, either way round) until no move shortens
    the tour by more than ``_TOUR_EPS_M``.  The tour returns to the start
    unless ``return_to_start`` is false (then it ends at the last milestone).
    The improved length is never above the greedy one: only improving moves
    are applied.
    """
    s0 = np.asarray(start_m, float).reshape(3)
    m = np.asarray(milestones_m, float).reshape(-1, 3)
    k = len(m)
    empty = np.zeros(0, dtype=np.int64)
    if k == 0:
        return TourOrder(empty, empty, 0.0, 0.0, return_to_start)
    # Nodes: 0 = start, 1..k = milestones, k+1 = the end (the start again, or
    # a free end at zero distance from everything).  The path runs 0 -> ... ->
    # k+1 with both ends fixed, so one code serves the closed and open tours.
    pts = np.vstack([s0, m])
    dist = np.zeros((k + 2, k + 2))
    dist[: k + 1, : k + 1] = _pairwise_m(pts, pts)
    if return_to_start:
        dist[k + 1, : k + 1] = dist[0, : k + 1]
        dist[: k + 1, k + 1] = dist[: k + 1, 0]

    # Greedy nearest neighbour.
    visited = np.zeros(k + 1, dtype=bool)
    visited[0] = True
    greedy = [0]
    for _ in range(k):
        d = np.where(visited, np.inf, dist[greedy[-1], : k + 1])
        nxt = int(np.argmin(d))
        visited[nxt] = True
        greedy.append(nxt)
    greedy_path = np.array(greedy + [k + 1])
    greedy_len = _path_length(dist, greedy_path)

    path = greedy_path.copy()
    length = greedy_len
    moves = 0
    # Each move shortens the tour by > eps, so this bound is never the reason to stop in practice.
    for _ in range(50 * (k + 2) ** 2):
        d2, i, j = _best_two_opt(dist, path)
        d3, s, seg_len, t, is_rev = _best_or_opt(dist, path)
        if min(d2, d3) >= -_TOUR_EPS_M:
            break
        if d2 <= d3:
            path = np.concatenate([path[:i], path[i : j + 1][::-1], path[j + 1 :]])
        else:
            path = _apply_or_opt(path, s, seg_len, t, is_rev)
        moves += 1
        length = _path_length(dist, path)
    return TourOrder(
        order=path[1:-1] - 1,
        greedy_order=greedy_path[1:-1] - 1,
        greedy_length_m=greedy_len,
        improved_length_m=length,
        return_to_start=return_to_start,
        n_moves=moves,
    )
