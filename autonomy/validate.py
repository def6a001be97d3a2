"""Plan invariants: the one checker every planner's output passes before it may fly.

A planned path is a polyline of waypoints (ENU metres) that the aircraft flies
with a turn of at least R_min at each corner (the fillet).  The checks:

* fence / band: every waypoint, every segment and every fillet inside the
  polygon and the altitude band;
* clearance: every segment and every fillet keeps >= clearance_m from every
  obstacle of the world it is checked against;
* turns: at each corner the fillet's tangent length R tan(dpsi / 2) and the
  next corner's fit on the segment between them (t_i + t_{i+1} <= L_h);
  a reversal (dpsi = pi) or a vertical segment never fits;
* climb: every segment's flight-path angle within the climb / descent limit;
* milestone order: the milestones appear among the waypoints in tour order.

The planner raises PlanValidationError when its own output breaks one; the
tests use the same function, so a planner and its tests cannot disagree on
what "valid" means.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .errors import PlanValidationError
from .scenario import UavLimits
from .world import World

_EPS_M = 1e-6


@dataclass(frozen=True)
class Violation:
    kind: str  # "fence" | "clearance" | "turn" | "climb" | "order" | "shape"
    index: int  # waypoint (corner) or segment index
    detail: str

    def __str__(self) -> str:
        return f"{self.kind} at {self.index}: {self.detail}"


def corner_geometry(waypoints_m: np.ndarray):
    """Per interior corner: horizontal turn angle dpsi [rad] (0..pi), and unit headings in/out."""
    d = np.diff(waypoints_m[:, :2], axis=0)
    lh = np.linalg.norm(d, axis=1)
    u = d / np.maximum(lh, 1e-12)[:, None]
    if len(u) < 2:
        return np.zeros(0), u, lh
    cosang = np.clip(np.einsum("ij,ij->i", u[:-1], u[1:]), -1.0, 1.0)
    return np.arccos(cosang), u, lh


def fillet_tangent_lengths_m(waypoints_m: np.ndarray, radius_m: float) -> np.ndarray:
    """Tangent length R tan(dpsi/2) at each waypoint (0 at both ends) (N,) [m]."""
    dpsi, _, _ = corner_geometry(waypoints_m)
    t = np.zeros(len(waypoints_m))
    if len(dpsi):
        with np.errstate(over="ignore"):
            t[1:-1] = np.where(dpsi < math.pi - 1e-9, radius_m * np.tan(dpsi / 2.0), np.inf)
    return t


def fillet_arcs_m(waypoints_m: np.ndarray, radius_m: float, max_step_rad: float = math.radians(10.0)):
    """Chord polylines approximating each corner's fillet arc, and each chord's sagitta [m].

    Returns a list of (corner_index, points (M,3), sagitta_m).  z varies
    linearly along the arc between the two tangent points.
    """
    dpsi, u, lh = corner_geometry(waypoints_m)
    arcs = []
    # Scalar geometry in Python floats (the same IEEE operations as on numpy pairs, without
    # numpy's per-call overhead); only the arc samples are arrays.
    wp = np.asarray(waypoints_m, float).tolist()
    ul, lhl = u.tolist(), lh.tolist()
    for k, ang in enumerate(dpsi.tolist()):
        i = k + 1
        if ang < 1e-9 or ang >= math.pi - 1e-9:
            continue
        t = radius_m * math.tan(ang / 2.0)
        px, py, pz = wp[i]
        (u1x, u1y), (u2x, u2y) = ul[k], ul[k + 1]
        t1x, t1y = px - t * u1x, py - t * u1y
        t2x, t2y = px + t * u2x, py + t * u2y
        cross = u1x * u2y - u1y * u2x
        sign = 1.0 if cross > 0 else -1.0
        cx, cy = t1x + radius_m * (-u1y * sign), t1y + radius_m * (u1x * sign)
        a0 = math.atan2(t1y - cy, t1x - cx)
        a1 = math.atan2(t2y - cy, t2x - cx)
        sweep = (a1 - a0 + math.pi) % (2 * math.pi) - math.pi
        n = max(2, int(math.ceil(abs(sweep) / max_step_rad)) + 1)
        angles = a0 + np.linspace(0.0, sweep, n)
        # Altitude at the tangent points, interpolated on the adjacent segments.
        z_in = pz + (wp[i - 1][2] - pz) * (t / max(lhl[k], 1e-12))
        z_out = pz + (wp[i + 1][2] - pz) * (t / max(lhl[k + 1], 1e-12))
        pts = np.empty((n, 3))
        pts[:, 0] = cx + radius_m * np.cos(angles)
        pts[:, 1] = cy + radius_m * np.sin(angles)
        pts[:, 2] = np.linspace(z_in, z_out, n)
        sag = radius_m * (1.0 - math.cos(abs(sweep) / (n - 1) / 2.0))
        arcs.append((i, pts, sag))
    return arcs


def arcs_clearance_inside(arcs, world: World) -> tuple[list[int], np.ndarray, np.ndarray]:
    """For fillet arcs as :func:`fillet_arcs_m` gives them: (corner indices, clearance of each arc
    (its chords' minimum less the sagitta) [m], whether it stays inside the fence and band).

    All chords of all arcs go through one clearance and one containment query instead of one
    per arc (numpy's per-call overhead dominated); the values are per chord, so the results are
    those of per-arc queries.
    """
    pts = [p for _, p, _ in arcs]
    a = np.concatenate([p[:-1] for p in pts])
    b = np.concatenate([p[1:] for p in pts])
    n_chords = np.array([len(p) - 1 for p in pts])
    first = np.concatenate([[0], np.cumsum(n_chords)[:-1]])
    sag = np.array([s for _, _, s in arcs], float)
    clear = np.minimum.reduceat(world.segment_clearance_m(a, b), first) - sag
    # Every arc point is a chord end, and segment_inside demands both ends inside: the chords
    # staying inside is the whole test.
    inside = np.logical_and.reduceat(world.segment_inside(a, b), first)
    return [i for i, _, _ in arcs], clear, inside


def check_path(
    waypoints_m,
    world: World,
    uav: UavLimits,
    clearance_m: float,
    *,
    milestones_m=None,
    check_fillets: bool = True,
) -> tuple[Violation, ...]:
    """All invariant violations of a waypoint path (empty tuple when valid). See the module docstring."""
    w = np.asarray(waypoints_m, float)
    out: list[Violation] = []
    if w.ndim != 2 or w.shape[1] != 3 or len(w) < 2:
        return (Violation("shape", 0, f"need an (N>=2, 3) array of waypoints, got shape {w.shape}"),)
    if not np.all(np.isfinite(w)):
        return (Violation("shape", int(np.argmax(~np.isfinite(w).all(axis=1))), "non-finite waypoint"),)
    a, b = w[:-1], w[1:]
    radius = uav.min_turn_radius_m

    inside = world.inside(w)
    for i in np.nonzero(~inside)[0]:
        out.append(Violation("fence", int(i), f"waypoint {w[i].round(1).tolist()} outside the fence or band"))
    seg_in = world.segment_inside(a, b)
    for i in np.nonzero(~seg_in & inside[:-1] & inside[1:])[0]:
        out.append(Violation("fence", int(i), "segment leaves the fence polygon"))

    clear = world.segment_clearance_m(a, b)
    for i in np.nonzero(clear < clearance_m - _EPS_M)[0]:
        out.append(Violation("clearance", int(i), f"segment clearance {clear[i]:.2f} m < {clearance_m:.2f} m"))

    lh = np.linalg.norm(b[:, :2] - a[:, :2], axis=1)
    dz = b[:, 2] - a[:, 2]
    climb_max = math.tan(uav.max_flight_path_angle_rad)
    descent_max = math.tan(uav.max_descent_angle_rad)
    for i in range(len(lh)):
        if lh[i] < 1e-9:
            # A fixed-wing aircraft cannot fly a vertical (or zero-length) segment.
            out.append(Violation("climb", i, "segment has no horizontal extent"))
            continue
        slope = dz[i] / lh[i]
        if slope > climb_max + 1e-9:
            out.append(Violation("climb", i, f"climb {math.degrees(math.atan(slope)):.1f} deg > limit"))
        if -slope > descent_max + 1e-9:
            out.append(Violation("climb", i, f"descent {math.degrees(math.atan(-slope)):.1f} deg > limit"))

    t = fillet_tangent_lengths_m(w, radius)
    need = t[:-1] + t[1:]
    for i in np.nonzero(need > lh + 1e-6)[0]:
        out.append(
            Violation("turn", int(i), f"fillets need {need[i]:.1f} m on a {lh[i]:.1f} m segment at R = {radius:.1f} m")
        )

    if check_fillets and len(w) > 2:
        # Already a turn violation: the arc is not meaningful.
        arcs = [(i, pts, sag) for i, pts, sag in fillet_arcs_m(w, radius)
                if np.isfinite(t[i]) and t[i] <= min(lh[i - 1], lh[i]) + 1e-6]
        checked = arcs_clearance_inside(arcs, world) if arcs else ((), (), ())
        for i, c, arc_in in zip(*checked):
            if c < clearance_m - _EPS_M:
                out.append(Violation("clearance", int(i), f"turn arc clearance {c:.2f} m < {clearance_m:.2f} m"))
            if not arc_in:
                out.append(Violation("fence", int(i), "turn arc leaves the fence or band"))

    if milestones_m is not None and len(milestones_m):
        m = np.asarray(milestones_m, float)
        pos = 0
        for k, ms in enumerate(m):
            hits = np.nonzero(np.linalg.norm(w[pos:] - ms, axis=1) < 1e-3)[0]
            if len(hits) == 0:
                out.append(Violation("order", k, f"milestone {k} not visited in tour order"))
                continue
            pos += int(hits[0])
    return tuple(out)


def require_valid(waypoints_m, world: World, uav: UavLimits, clearance_m: float, *, what: str = "plan", **kw) -> None:
    """Raise PlanValidationError (one line, the first few violations) if the path breaks an invariant."""
    raise_violations(check_path(waypoints_m, world, uav, clearance_m, **kw), what)


def raise_violations(v: tuple[Violation, ...], what: str) -> None:
    """Raise PlanValidationError for the violations ``v`` of ``what`` (nothing when empty)."""
    if v:
        more = f" (+{len(v) - 3} more)" if len(v) > 3 else ""
        raise PlanValidationError(f"{what} is not flyable: " + "; ".join(str(x) for x in v[:3]) + more, v)
