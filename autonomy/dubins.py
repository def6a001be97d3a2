"""2D Dubins paths and 3D Dubins-airplane paths for a fixed-wing UAV.

Conventions
-----------
A 2D configuration is ``(x_m, y_m, yaw_rad)`` in the local ENU frame, yaw
counter-clockwise from east (+x) -- the convention of OMPL's
``DubinsStateSpace`` (theta from the x axis).  A 3D configuration is
``(x_m, y_m, z_m, yaw_rad)`` with z up.  "L" is a left (counter-clockwise)
turn, "R" a right turn, "S" a straight segment; segment lengths are in metres
of horizontal arc length.

2D Dubins paths
---------------
The shortest path of bounded curvature (radius ``radius_m``) between two
configurations is one of the six words LSL, RSR, LSR, RSL (CSC) or RLR, LRL
(CCC) (Dubins 1957).  The closed-form segment lengths below follow the
normalised formulation and the word classification of Shkel & Lumelsky,
"Classification of the Dubins set", Robotics and Autonomous Systems 34 (2001):
the problem is moved to a frame where the start is at the origin and the goal
at ``(d, 0)`` with ``d = distance / radius``; ``alpha`` and ``beta`` are the
start and goal headings relative to the start->goal direction.  Every word is
computed, the infeasible ones (LSR/RSL when the turning circles overlap,
CCC when the circles are more than 4 radii apart) are dropped, and the
shortest is taken.

3D Dubins-airplane paths
------------------------
Following Owen, Beard & McLain, "Implementing Dubins Airplane Paths on
Fixed-wing UAVs" (Handbook of Unmanned Aerial Vehicles, 2014) and Beard &
McLain, "Small Unmanned Aircraft" (2012), ch. 11, the horizontal path is a
Dubins path (possibly lengthened) and the altitude changes linearly with
horizontal arc length at one constant flight-path angle ``gamma``:

* low altitude: ``|dz| <= L tan(gamma_max)`` with ``L`` the 2D Dubins length:
  fly the 2D Dubins path, ``tan(gamma) = dz / L``;
* medium altitude: ``L tan(gamma_max) < |dz| <= (L + 2 pi R) tan(gamma_max)``:
  an extra turn of angle ``phi`` (at the minimum radius) is inserted at the
  start (climb) or end (descent), followed (preceded) by a Dubins word from
  the intermediate configuration; ``phi`` (and the word) are found by a
  grid-seeded bracketing root finder so that the horizontal length is
  ``|dz| / tan(gamma_max)``;
* high altitude: ``k = floor((|dz|/tan(gamma_max) - L) / (2 pi R))`` full
  helix loops are flown at the start (climb) or end (descent), and the radius
  of the whole path is enlarged to ``R' >= R`` (root finding again) so that
  ``(L(R') + 2 pi k R') tan(gamma_max) = |dz|`` (where that root finder
  lands on a jump of ``L(R')``, k loops at the minimum radius plus an extra
  turn as in the medium case are tried instead).

The root finders keep a bracket and return its feasible side, so the flight
path angle never exceeds the limit even where the Dubins length is
discontinuous in the configuration (then the path is slightly longer than
needed and ``gamma`` slightly below the limit).

Why not two independent 2D Dubins curves?  The paper decomposes the 3D path
into a horizontal and a vertical 2D Dubins curve computed independently.
The two curves have different arc lengths and no common parametrisation, so
the resulting climb gradient ``dz/ds_horizontal`` is unbounded wherever the
horizontal curve turns while the vertical one climbs: the climb limit (and
the turn radius, which a climbing turn shrinks in projection) is not
respected.  The Dubins-airplane path couples altitude to horizontal arc
length, so both limits hold everywhere by construction.

Everything here is pure: scalar ``math`` for single queries (one
``dubins_shortest`` call is a few tens of microseconds), numpy for sampling
and for the batch length query.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

TWO_PI = 2.0 * math.pi
_ANGLE_SNAP_RAD = 1e-10  # normalised segment angles this close to 2 pi are 0 (round-off)
_FEASIBLE_EPS = 1e-10  # tolerance on squared normalised distances / acos arguments
_CONCENTRIC_EPS = 1e-13  # normalised centre distance below which LSL/RSR circles coincide
_PHI_GRID = 33  # grid seeding the extra-turn root finder (medium altitude)
_WORDS = ("LSL", "RSR", "LSR", "RSL", "RLR", "LRL")

__all__ = [
    "DubinsPath",
    "HorizontalPath",
    "DubinsAirplanePath",
    "dubins_shortest",
    "dubins_all",
    "dubins_length_batch_m",
    "dubins_airplane",
    "wrap_angle_rad",
]


def wrap_angle_rad(a):
    """Wrap angle(s) [rad] to [-pi, pi)."""
    return (np.asarray(a, float) + math.pi) % TWO_PI - math.pi


def _mod2pi(x: float) -> float:
    r = x % TWO_PI
    return 0.0 if r > TWO_PI - _ANGLE_SNAP_RAD else r


# ---------------------------------------------------------------------------
# Normalised word formulas (Shkel & Lumelsky 2001), unit radius.
# Each returns (t, p, q) in units of radius (angles for arcs) or None.
# ---------------------------------------------------------------------------


# For LSL / RSR the straight segment joins the two circle centres, so p is the
# centre distance; computing it with hypot (not the expanded p^2 of the
# textbook, which cancels to ~1e-16 absolute and so gives p to only ~1e-8)
# keeps a tiny offset from being mistaken for concentric circles.


def _lsl(a, b, d, sa, ca, sb, cb, cab):
    vx, vy = d + sa - sb, cb - ca
    p = math.hypot(vx, vy)
    if p < _CONCENTRIC_EPS:  # circles concentric: a pure left arc
        return _mod2pi(b - a), 0.0, 0.0
    tmp = math.atan2(vy, vx)
    return _mod2pi(tmp - a), p, _mod2pi(b - tmp)


def _rsr(a, b, d, sa, ca, sb, cb, cab):
    vx, vy = d - sa + sb, ca - cb
    p = math.hypot(vx, vy)
    if p < _CONCENTRIC_EPS:
        return _mod2pi(a - b), 0.0, 0.0
    tmp = math.atan2(vy, vx)
    return _mod2pi(a - tmp), p, _mod2pi(tmp - b)


def _lsr(a, b, d, sa, ca, sb, cb, cab):
    p2 = -2.0 + d * d + 2.0 * cab + 2.0 * d * (sa + sb)
    if p2 < -_FEASIBLE_EPS:
        return None
    p = math.sqrt(max(p2, 0.0))
    tmp = math.atan2(-ca - cb, d + sa + sb) - math.atan2(-2.0, p)
    return _mod2pi(tmp - a), p, _mod2pi(tmp - b)


def _rsl(a, b, d, sa, ca, sb, cb, cab):
    p2 = d * d - 2.0 + 2.0 * cab - 2.0 * d * (sa + sb)
    if p2 < -_FEASIBLE_EPS:
        return None
    p = math.sqrt(max(p2, 0.0))
    tmp = math.atan2(ca + cb, d - sa - sb) - math.atan2(2.0, p)
    return _mod2pi(a - tmp), p, _mod2pi(b - tmp)


# CCC: the textbook middle arc is 2 pi - acos((6 - d^2 + ...) / 8), and that
# argument is 1 - D^2 / 8 with D the distance between the outer circles'
# centres; acos near 1 loses half the digits, so use the equal 2 asin(D / 4)
# (feasible when D <= 4, the middle circle touching both).


def _rlr(a, b, d, sa, ca, sb, cb, cab):
    vx, vy = d - sa + sb, ca - cb
    h = 0.25 * math.hypot(vx, vy)
    if h > 1.0 + _FEASIBLE_EPS:
        return None
    p = _mod2pi(TWO_PI - 2.0 * math.asin(min(1.0, h)))
    t = _mod2pi(a - math.atan2(vy, vx) + 0.5 * p)
    return t, p, _mod2pi(a - b - t + p)


def _lrl(a, b, d, sa, ca, sb, cb, cab):
    vx, vy = d + sa - sb, cb - ca
    h = 0.25 * math.hypot(vx, vy)
    if h > 1.0 + _FEASIBLE_EPS:
        return None
    p = _mod2pi(TWO_PI - 2.0 * math.asin(min(1.0, h)))
    t = _mod2pi(-a + math.atan2(vy, vx) + 0.5 * p)
    return t, p, _mod2pi(b - a - t + p)


_WORD_FUNCS = (_lsl, _rsr, _lsr, _rsl, _rlr, _lrl)


def _normalised(start, goal, radius_m):
    x0, y0, th0 = start
    dx, dy = goal[0] - x0, goal[1] - y0
    d = math.hypot(dx, dy) / radius_m
    theta = math.atan2(dy, dx) if d > 0.0 else 0.0
    a = _mod2pi(th0 - theta)
    b = _mod2pi(goal[2] - theta)
    sa, ca, sb, cb = math.sin(a), math.cos(a), math.sin(b), math.cos(b)
    return a, b, d, sa, ca, sb, cb, math.cos(a - b)


def _check_radius(radius_m: float) -> float:
    r = float(radius_m)
    if not (r > 0.0 and math.isfinite(r)):
        raise ValueError(f"turn radius must be a positive finite number of metres, got {radius_m!r}")
    return r


def _check_config(c, n: int, name: str) -> tuple:
    t = tuple(float(v) for v in c)
    if len(t) != n or not all(math.isfinite(v) for v in t):
        raise ValueError(f"{name} must be {n} finite numbers, got {c!r}")
    return t


def _all_words(start, goal, radius_m):
    """[(length_norm, word, (t, p, q))] of the feasible words, unit radius."""
    args = _normalised(start, goal, radius_m)
    out = []
    for word, fn in zip(_WORDS, _WORD_FUNCS):
        r = fn(*args)
        if r is not None:
            out.append((r[0] + r[1] + r[2], word, r))
    return out


def _word_length_m(start, goal, radius_m, w: int) -> float:
    r = _WORD_FUNCS[w](*_normalised(start, goal, radius_m))
    return math.inf if r is None else radius_m * (r[0] + r[1] + r[2])


def _shortest_length_m(start, goal, radius_m) -> float:
    return radius_m * min(w[0] for w in _all_words(start, goal, radius_m))


# ---------------------------------------------------------------------------
# Arc chains: a start configuration, a word over {L, S, R} and lengths.
# ---------------------------------------------------------------------------


def _segment_end(x, y, th, kind, length_m, radius_m):
    if kind == "S":
        return x + length_m * math.cos(th), y + length_m * math.sin(th), th
    k = (1.0 if kind == "L" else -1.0) / radius_m
    th1 = th + k * length_m
    return x + (math.sin(th1) - math.sin(th)) / k, y - (math.cos(th1) - math.cos(th)) / k, th1


def _chain_eval(start, word, lengths_m, radius_m, s_m: np.ndarray) -> np.ndarray:
    """Configurations (N, 3) at horizontal arc lengths ``s_m`` (clipped to the chain)."""
    s = np.asarray(s_m, float)
    n = len(word)
    bounds = np.concatenate([[0.0], np.cumsum(lengths_m)])
    s = np.clip(s, 0.0, bounds[-1])
    seg_x, seg_y, seg_th = np.empty(n), np.empty(n), np.empty(n)
    x, y, th = start
    for i, (kind, length) in enumerate(zip(word, lengths_m)):
        seg_x[i], seg_y[i], seg_th[i] = x, y, th
        x, y, th = _segment_end(x, y, th, kind, length, radius_m)
    curv = np.array([{"L": 1.0, "S": 0.0, "R": -1.0}[c] for c in word]) / radius_m
    idx = np.clip(np.searchsorted(bounds, s, side="right") - 1, 0, n - 1)
    ds = s - bounds[idx]
    th0, k = seg_th[idx], curv[idx]
    th1 = th0 + k * ds
    straight = k == 0.0
    safe_k = np.where(straight, 1.0, k)
    px = np.where(straight, ds * np.cos(th0), (np.sin(th1) - np.sin(th0)) / safe_k)
    py = np.where(straight, ds * np.sin(th0), -(np.cos(th1) - np.cos(th0)) / safe_k)
    return np.stack([seg_x[idx] + px, seg_y[idx] + py, wrap_angle_rad(th1)], axis=-1)


def _sample_count(length_m: float, step_m: float) -> int:
    if not (step_m > 0.0 and math.isfinite(step_m)):
        raise ValueError(f"sampling step must be a positive finite number of metres, got {step_m!r}")
    return max(2, int(math.ceil(length_m / step_m - 1e-9)) + 1)


class _ChainMethods:
    """Length, sampling and point queries shared by the 2D path types."""

    word: str
    segment_lengths_m: tuple
    radius_m: float
    start: tuple
    goal: tuple

    @property
    def length_m(self) -> float:
        """Horizontal length [m]."""
        return float(sum(self.segment_lengths_m))

    def sample_at(self, s_m) -> np.ndarray:
        """Configurations (N, 3) ``[x_m, y_m, yaw_rad]`` at arc lengths ``s_m`` [m] (clipped to the path).

        Yaw is wrapped to [-pi, pi); ``s = length_m`` gives the goal exactly.
        """
        s = np.atleast_1d(np.asarray(s_m, float))
        out = _chain_eval(self.start, self.word, self.segment_lengths_m, self.radius_m, s)
        at_end = s >= self.length_m
        if at_end.any():
            out[at_end] = (self.goal[0], self.goal[1], float(wrap_angle_rad(self.goal[2])))
        return out

    def sample(self, step_m: float) -> np.ndarray:
        """Configurations (N, 3) every <= ``step_m`` [m], both endpoints included exactly."""
        n = _sample_count(self.length_m, step_m)
        out = self.sample_at(np.linspace(0.0, self.length_m, n))
        out[0] = (self.start[0], self.start[1], float(wrap_angle_rad(self.start[2])))
        return out

    def point_at(self, s_m: float) -> tuple[float, float, float]:
        """Configuration ``(x_m, y_m, yaw_rad)`` at arc length ``s_m`` [m] (clipped)."""
        x, y, yaw = self.sample_at([s_m])[0]
        return float(x), float(y), float(yaw)


@dataclass(frozen=True)
class DubinsPath(_ChainMethods):
    """A 2D Dubins path: ``word`` in LSL, RSR, LSR, RSL, RLR, LRL.

    ``segment_lengths_m`` are the three horizontal segment lengths [m] (an arc
    of angle phi at radius r has length r * phi); ``start``/``goal`` are the
    ``(x_m, y_m, yaw_rad)`` configurations it joins.
    """

    word: str
    segment_lengths_m: tuple[float, float, float]
    radius_m: float
    start: tuple[float, float, float]
    goal: tuple[float, float, float]


@dataclass(frozen=True)
class HorizontalPath(_ChainMethods):
    """The horizontal projection of a Dubins-airplane path: any word over {L, S, R}.

    A Dubins word, possibly with an extra turn before (climb) or after
    (descent) it ("medium" altitude, e.g. "RLSL"), or with helix loops folded
    into its first (climb) or last (descent) arc ("high" altitude: that arc is
    then longer than 2 pi ``radius_m``).  ``radius_m`` is the radius of every
    arc [m] (enlarged above the minimum in the high-altitude case).
    """

    word: str
    segment_lengths_m: tuple[float, ...]
    radius_m: float
    start: tuple[float, float, float]
    goal: tuple[float, float, float]


def _make_path(start, goal, radius_m, word, tpq) -> DubinsPath:
    return DubinsPath(word, (tpq[0] * radius_m, tpq[1] * radius_m, tpq[2] * radius_m), radius_m, start, goal)


def dubins_all(start, goal, radius_m: float) -> list[DubinsPath]:
    """Every feasible Dubins word from ``start`` to ``goal``, shortest first.

    ``start``, ``goal``: ``(x_m, y_m, yaw_rad)``; ``radius_m``: minimum turn
    radius [m].  CSC words are always feasible except LSR/RSL when the
    turning circles intersect; CCC words need the circles within 4 radii.
    Raises ValueError on a non-positive radius or non-finite input.
    """
    r = _check_radius(radius_m)
    s = _check_config(start, 3, "start")
    g = _check_config(goal, 3, "goal")
    paths = [_make_path(s, g, r, word, tpq) for _, word, tpq in _all_words(s, g, r)]
    return sorted(paths, key=lambda p: p.length_m)


def dubins_shortest(start, goal, radius_m: float) -> DubinsPath:
    """The shortest Dubins path from ``start`` to ``goal`` (Shkel & Lumelsky 2001).

    ``start``, ``goal``: ``(x_m, y_m, yaw_rad)`` in ENU, yaw counter-clockwise
    from east; ``radius_m``: minimum turn radius [m].  Coincident
    configurations give a zero-length path; a coincident position with a
    different heading gives the shortest loop.  Raises ValueError on a
    non-positive radius or non-finite input.
    """
    r = _check_radius(radius_m)
    s = _check_config(start, 3, "start")
    g = _check_config(goal, 3, "goal")
    best = min(_all_words(s, g, r), key=lambda w: w[0])
    return _make_path(s, g, r, best[1], best[2])


def dubins_length_batch_m(starts, goals, radius_m: float) -> np.ndarray:
    """Shortest Dubins lengths [m] for arrays of configurations (N, 3) -> (N,).

    The vectorised twin of ``dubins_shortest(...).length_m`` (same formulas),
    for roadmap edge costs.
    """
    r = _check_radius(radius_m)
    p0 = np.atleast_2d(np.asarray(starts, float))
    p1 = np.atleast_2d(np.asarray(goals, float))
    if not (np.isfinite(p0).all() and np.isfinite(p1).all()):
        raise ValueError("configurations must be finite")
    return np.min(_word_lengths_batch_m(p0, p1, r), axis=0)


def _word_lengths_batch_m(p0: np.ndarray, p1: np.ndarray, r: float) -> np.ndarray:
    """Length [m] of each word (rows in ``_WORDS`` order, inf if infeasible): (6, N)."""
    p0, p1 = np.broadcast_arrays(p0, p1)
    dx, dy = p1[:, 0] - p0[:, 0], p1[:, 1] - p0[:, 1]
    d = np.hypot(dx, dy) / r
    theta = np.where(d > 0.0, np.arctan2(dy, dx), 0.0)

    def m2p(x):
        x = np.mod(x, TWO_PI)
        return np.where(x > TWO_PI - _ANGLE_SNAP_RAD, 0.0, x)

    a, b = m2p(p0[:, 2] - theta), m2p(p1[:, 2] - theta)
    sa, ca, sb, cb, cab = np.sin(a), np.cos(a), np.sin(b), np.cos(b), np.cos(a - b)
    inf = np.full_like(d, np.inf)
    cands = []
    # LSL / RSR (always feasible; concentric circles -> pure arc)
    for sgn in (1.0, -1.0):
        vx, vy = d + sgn * (sa - sb), sgn * (cb - ca)
        p = np.hypot(vx, vy)
        tmp = np.arctan2(vy, vx)
        full = m2p(sgn * (tmp - a)) + p + m2p(sgn * (b - tmp))
        cands.append(np.where(p < _CONCENTRIC_EPS, m2p(sgn * (b - a)), full))
    # LSR
    p2 = -2.0 + d * d + 2.0 * cab + 2.0 * d * (sa + sb)
    p = np.sqrt(np.maximum(p2, 0.0))
    tmp = np.arctan2(-ca - cb, d + sa + sb) - np.arctan2(-2.0, p)
    cands.append(np.where(p2 < -_FEASIBLE_EPS, inf, m2p(tmp - a) + p + m2p(tmp - b)))
    # RSL
    p2 = d * d - 2.0 + 2.0 * cab - 2.0 * d * (sa + sb)
    p = np.sqrt(np.maximum(p2, 0.0))
    tmp = np.arctan2(ca + cb, d - sa - sb) - np.arctan2(2.0, p)
    cands.append(np.where(p2 < -_FEASIBLE_EPS, inf, m2p(a - tmp) + p + m2p(b - tmp)))
    # RLR / LRL
    for sgn in (1.0, -1.0):  # RLR, LRL (centre vectors of RSR, LSL)
        vx, vy = d - sgn * (sa - sb), sgn * (ca - cb)
        h = 0.25 * np.hypot(vx, vy)
        p = m2p(TWO_PI - 2.0 * np.arcsin(np.minimum(h, 1.0)))
        t = m2p(sgn * (a - np.arctan2(vy, vx)) + 0.5 * p)
        q = m2p(sgn * (a - b) - t + p)
        cands.append(np.where(h > 1.0 + _FEASIBLE_EPS, inf, t + p + q))
    return r * np.stack(cands)


# ---------------------------------------------------------------------------
# Dubins-airplane paths (Owen, Beard & McLain 2014)
# ---------------------------------------------------------------------------


@dataclass(frozen=True)
class DubinsAirplanePath:
    """A 3D Dubins-airplane path at one constant flight-path angle.

    ``category``: "low" | "medium" | "high" (see the module docstring).
    ``horizontal``: its projection on the ground plane (a :class:`HorizontalPath`).
    ``flight_path_angle_rad``: signed (positive climbing), constant along the
    path; ``|tan(gamma)| = |dz| / length_2d_m <= tan(gamma_max)``.
    ``extra_turn_rad``: signed angle of the inserted turn (medium; + left).
    ``helix_turns``: number of full loops (high).
    ``min_radius_m``: the requested minimum turn radius [m].
    ``start``/``goal``: ``(x_m, y_m, z_m, yaw_rad)``.
    """

    category: str
    horizontal: HorizontalPath
    flight_path_angle_rad: float
    start: tuple[float, float, float, float]
    goal: tuple[float, float, float, float]
    min_radius_m: float
    extra_turn_rad: float = 0.0
    helix_turns: int = 0

    @property
    def length_2d_m(self) -> float:
        """Horizontal length [m]."""
        return self.horizontal.length_m

    @property
    def length_m(self) -> float:
        """3D length [m]: ``hypot(length_2d_m, dz)``."""
        return math.hypot(self.length_2d_m, self.goal[2] - self.start[2])

    def sample_at(self, s_m) -> np.ndarray:
        """Configurations (N, 4) ``[x_m, y_m, z_m, yaw_rad]`` at 3D arc lengths ``s_m`` [m] (clipped)."""
        s = np.clip(np.atleast_1d(np.asarray(s_m, float)), 0.0, self.length_m)
        total = self.length_m
        frac = s / total if total > 0.0 else np.zeros_like(s)
        xy = self.horizontal.sample_at(frac * self.length_2d_m)
        z = self.start[2] + frac * (self.goal[2] - self.start[2])
        out = np.column_stack([xy[:, 0], xy[:, 1], z, xy[:, 2]])
        at_end = s >= total
        if at_end.any():
            out[at_end] = (self.goal[0], self.goal[1], self.goal[2], float(wrap_angle_rad(self.goal[3])))
        return out

    def sample(self, step_m: float) -> np.ndarray:
        """Configurations (N, 4) every <= ``step_m`` [m] of 3D arc length, both endpoints exact."""
        n = _sample_count(self.length_m, step_m)
        out = self.sample_at(np.linspace(0.0, self.length_m, n))
        out[0] = (self.start[0], self.start[1], self.start[2], float(wrap_angle_rad(self.start[3])))
        return out

    def point_at(self, s_m: float) -> tuple[float, float, float, float]:
        """Configuration ``(x_m, y_m, z_m, yaw_rad)`` at 3D arc length ``s_m`` [m] (clipped)."""
        x, y, z, yaw = self.sample_at([s_m])[0]
        return float(x), float(y), float(z), float(yaw)


def _solve_bracket(f, a: float, b: float, fa: float, fb: float, xtol: float, ftol: float):
    """Root of ``f`` in [a, b] with ``fa < 0 <= fb``; returns ``(x, f(x))`` with ``f(x) >= 0``.

    Illinois regula falsi with a bisection every third step (so the bracket
    shrinks even at a discontinuity); the bracket's feasible side is returned.
    """
    side = 0
    for i in range(200):
        if abs(b - a) <= xtol or fb <= ftol:
            break
        secant = i % 3 != 2 and math.isfinite(fb) and fb != fa
        c = b - fb * (b - a) / (fb - fa) if secant else 0.5 * (a + b)
        if not (min(a, b) < c < max(a, b)):
            c = 0.5 * (a + b)
        fc = f(c)
        if fc >= 0.0:
            b, fb = c, fc
            if side == 1:
                fa *= 0.5
            side = 1
        else:
            a, fa = c, fc
            if side == -1:
                fb *= 0.5
            side = -1
    return b, f(b)


def _turned(start, kind: str, phi_rad: float, radius_m: float):
    return _segment_end(start[0], start[1], start[2], kind, phi_rad * radius_m, radius_m)


def _extra_turn(start, goal, radius_m, l_fill_m, ftol):
    """Best ``(excess_m, kind, phi_rad, word_index)`` so that
    ``radius*phi + L_word(turn(start, phi), goal) >= l_fill_m`` as tightly as possible.

    The shortest Dubins length jumps (by up to a circle) as the intermediate
    configuration moves, and a jump can step over ``l_fill_m``; each word's
    own length is continuous between its wraps and feasibility limits.  So a
    coarse grid over phi in [0, 2 pi], on each side (left, right) and for each
    of the six words, seeds every bracket where the horizontal length crosses
    ``l_fill_m``; the first exact fit wins (excess 0: flown at the limit),
    else the tightest.  A full circle then the shortest word always fits.
    """
    phis = np.linspace(0.0, TWO_PI, _PHI_GRID)
    best = (math.inf, "L", TWO_PI, None)  # fallback: a full circle then the shortest word
    for sign, kind in ((1.0, "L"), (-1.0, "R")):
        th = start[2] + sign * phis
        mids = np.column_stack(
            [
                start[0] + sign * radius_m * (np.sin(th) - math.sin(start[2])),
                start[1] - sign * radius_m * (np.cos(th) - math.cos(start[2])),
                th,
            ]
        )
        words = _word_lengths_batch_m(mids, np.array([goal], float), radius_m)
        # rows: the six words, then the shortest (index len(_WORDS)), whose
        # crossings at a jump are still the tightest fit in some cases
        fvals = radius_m * phis + np.vstack([words, words.min(axis=0)]) - l_fill_m
        fvals[-1, -1] = max(fvals[-1, -1], 0.0)  # a full circle is above the need by construction
        rows = range(fvals.shape[0])
        brackets = [(j, w) for w in rows for j in np.flatnonzero((fvals[w, :-1] < 0.0) & (fvals[w, 1:] >= 0.0))]
        for j, w in sorted(brackets):

            def f(phi, kind=kind, w=w):
                mid = _turned(start, kind, phi, radius_m)
                if w == len(_WORDS):
                    return radius_m * phi + _shortest_length_m(mid, goal, radius_m) - l_fill_m
                return radius_m * phi + _word_length_m(mid, goal, radius_m, w) - l_fill_m

            phi, excess = _solve_bracket(f, phis[j], phis[j + 1], fvals[w, j], fvals[w, j + 1], 1e-13, ftol)
            excess = max(excess, 0.0)
            if excess < best[0]:
                best = (excess, kind, phi, None if w == len(_WORDS) else w)
            if best[0] <= ftol:
                return best
    return best


def _climb_path(start, goal, radius_m, l_req_m, l0_m):
    """Horizontal chain (word, lengths, radius, extra_turn, loops) for a climb needing ``l_req_m``.

    ``start``/``goal`` are 2D configurations; ``l0_m`` the 2D Dubins length.
    The extra turn / loops go at the start.
    """
    ftol = 1e-12 * max(l_req_m, radius_m)

    def with_turn(loops: int):
        # `loops` full circles at the minimum radius, then a turn phi, then Dubins.
        excess, kind, phi, w = _extra_turn(start, goal, radius_m, l_req_m - TWO_PI * loops * radius_m, ftol)
        sign = 1.0 if kind == "L" else -1.0
        mid = _turned(start, kind, phi, radius_m)
        if w is None:
            dp = dubins_shortest(mid, goal, radius_m)
            excess = radius_m * phi + dp.length_m - (l_req_m - TWO_PI * loops * radius_m)
        else:
            dp = _make_path(mid, goal, radius_m, _WORDS[w], _WORD_FUNCS[w](*_normalised(mid, goal, radius_m)))
        word, lengths = kind + dp.word, ((phi + TWO_PI * loops) * radius_m,) + dp.segment_lengths_m
        if dp.word[0] == kind:  # merge the extra turn into the first arc
            word, lengths = dp.word, (lengths[0] + lengths[1],) + lengths[2:]
        return excess, word, lengths, sign * phi

    if l_req_m <= l0_m + TWO_PI * radius_m:
        _, word, lengths, phi = with_turn(0)
        return "medium", word, lengths, radius_m, phi, 0
    # High: k full loops, radius enlarged so that the climb fits exactly.
    k = int(math.floor((l_req_m - l0_m) / (TWO_PI * radius_m)))

    def g(r):
        return _shortest_length_m(start, goal, r) + TWO_PI * k * r - l_req_m

    lo, flo = radius_m, l0_m + TWO_PI * k * radius_m - l_req_m
    hi = radius_m * 2.0
    fhi = g(hi)
    while fhi < 0.0:
        lo, flo, hi = hi, fhi, hi * 2.0
        fhi = g(hi)
    r, excess = (lo, flo) if flo >= 0.0 else _solve_bracket(g, lo, hi, flo, fhi, 1e-13 * radius_m, ftol)
    if excess > ftol:
        # The enlarged-radius length jumped over the need (a discontinuity of
        # the Dubins length in the radius): k loops at the minimum radius plus
        # an extra turn may fit better.
        alt = with_turn(k)
        if alt[0] < excess:
            return "high", alt[1], alt[2], radius_m, alt[3], k
    dp = dubins_shortest(start, goal, r)
    lengths = (dp.segment_lengths_m[0] + TWO_PI * k * r,) + dp.segment_lengths_m[1:]
    return "high", dp.word, lengths, r, 0.0, k


def _reverse_chain(word, lengths):
    """The same curve flown backwards: order reversed, L and R swapped."""
    swap = {"L": "R", "R": "L", "S": "S"}
    return "".join(swap[c] for c in reversed(word)), tuple(reversed(lengths))


def dubins_airplane(
    start4,
    goal4,
    radius_m: float,
    max_climb_angle_rad: float,
    max_descent_angle_rad: float | None = None,
) -> DubinsAirplanePath:
    """The Dubins-airplane path from ``start4`` to ``goal4`` (Owen, Beard & McLain 2014).

    ``start4``, ``goal4``: ``(x_m, y_m, z_m, yaw_rad)`` in ENU; ``radius_m``:
    minimum horizontal turn radius [m]; ``max_climb_angle_rad``: flight-path
    angle limit when climbing (0 < gamma < pi/2); ``max_descent_angle_rad``:
    the limit when descending, as a positive magnitude (default: the climb
    limit).  Raises ValueError on invalid limits or non-finite input.
    """
    r = _check_radius(radius_m)
    s = _check_config(start4, 4, "start")
    g = _check_config(goal4, 4, "goal")
    climb = float(max_climb_angle_rad)
    descent = climb if max_descent_angle_rad is None else abs(float(max_descent_angle_rad))
    for name, ang in (("max_climb_angle_rad", climb), ("max_descent_angle_rad", descent)):
        if not (0.0 < ang < 0.5 * math.pi):
            raise ValueError(f"{name} must be in (0, pi/2), got {ang!r}")
    dz = g[2] - s[2]
    s2, g2 = (s[0], s[1], s[3]), (g[0], g[1], g[3])
    base = dubins_shortest(s2, g2, r)
    l0 = base.length_m
    tan_max = math.tan(climb if dz > 0.0 else descent)
    l_req = abs(dz) / tan_max
    if l_req <= l0:
        horiz = HorizontalPath(base.word, base.segment_lengths_m, r, s2, g2)
        cat, extra, loops = "low", 0.0, 0
    elif dz > 0.0:
        cat, word, lengths, rr, extra, loops = _climb_path(s2, g2, r, l_req, l0)
        horiz = HorizontalPath(word, lengths, rr, s2, g2)
    else:
        # Descent: solve the climb from the goal flown backwards (heading + pi)
        # so the extra turn / loops end up at the goal, then reverse the curve.
        rs = (g2[0], g2[1], g2[2] + math.pi)
        rg = (s2[0], s2[1], s2[2] + math.pi)
        cat, word, lengths, rr, extra, loops = _climb_path(rs, rg, r, l_req, l0)
        word, lengths = _reverse_chain(word, lengths)
        extra = -extra
        horiz = HorizontalPath(word, lengths, rr, s2, g2)
    l_h = horiz.length_m
    gamma = math.atan2(dz, l_h) if l_h > 0.0 else 0.0
    return DubinsAirplanePath(cat, horiz, gamma, s, g, r, extra, loops)
