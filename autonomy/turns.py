"""Sharp corners as flyable turn polygons: the mission the autopilot actually flies.

ArduPlane starts a turn ``turn_distance = min(WP_RADIUS, L1) * angle / 90``
(capped at 90 deg) before a waypoint; a fillet at R_min needs a tangent of
R tan(angle / 2), which for sharp corners (120 deg: 1.73 R) is far beyond
what L1 gives, so the aircraft swings wide of the planned corner.  Every
corner turning more than ``max_turn_rad`` is therefore replaced by the
vertices of the circumscribed polygon of its fillet arc: each new corner
turns at most ``max_turn_rad``, for which ArduPlane's turn distance and the
fillet tangent nearly agree (30 deg at WP_RADIUS = R_min: 14.3 m vs
0.27 R_min = 11.5 m), and the polygon lies between the fillet and the
corner, where the plan's invariants were checked.  The mission made this way
is validated again as a whole before it is flown.
"""

from __future__ import annotations

import math

import numpy as np

DEFAULT_MAX_TURN_RAD = math.radians(30.0)


def turn_angles_rad(points_m) -> np.ndarray:
    """Horizontal turn angle [rad] at every point of a polyline (N,) (0 at the ends and at
    repeated points)."""
    p = np.asarray(points_m, float)[:, :2]
    out = np.zeros(len(p))
    if len(p) < 3:
        return out
    u = p[1:-1] - p[:-2]
    v = p[2:] - p[1:-1]
    nu, nv = np.linalg.norm(u, axis=1), np.linalg.norm(v, axis=1)
    ok = (nu > 1e-9) & (nv > 1e-9)
    cos = np.einsum("ij,ij->i", u, v) / np.where(ok, nu * nv, 1.0)
    out[1:-1] = np.where(ok, np.arccos(np.clip(cos, -1.0, 1.0)), 0.0)
    return out


def corner_radii_m(points_m, min_radius_m: float, max_radius_m: float, max_turn_rad: float = DEFAULT_MAX_TURN_RAD,
                   first: int = 1) -> np.ndarray:
    """Per corner, the largest fillet radius in [min_radius_m, max_radius_m] whose tangents fit (N,) [m].

    Corners that stay as they are (turning <= ``max_turn_rad``, or before ``first``) keep their
    R_min tangent; where the fillets at ``max_radius_m`` would overlap on a segment, the
    replaced corners share what the plain ones leave in proportion to what each needs, so a
    polyline that is flyable at ``min_radius_m`` stays so.
    """
    p = np.asarray(points_m, float)
    n = len(p)
    ang = turn_angles_rad(p)
    half_tan = np.tan(np.minimum(ang, math.pi - 1e-6) / 2.0)
    replaced = (ang > max_turn_rad + 1e-9) & (ang < math.pi - 1e-9) & (np.arange(n) >= max(first, 1))
    want = np.where(replaced, max_radius_m, min_radius_m) * half_tan
    radii = np.where(replaced, max_radius_m, min_radius_m).astype(float)
    if n < 3:
        return radii
    seg = np.linalg.norm(np.diff(p[:, :2], axis=0), axis=1)
    # Per segment: the plain corners at its ends keep their whole R_min tangent; the replaced
    # ones share what is left in proportion to what each would take at max_radius_m.
    fixed = np.where(replaced, 0.0, want)
    flex = np.where(replaced, want, 0.0)
    left = np.maximum(seg - fixed[:-1] - fixed[1:], 0.0)
    flex_need = flex[:-1] + flex[1:]
    share = np.where(flex_need > left, left / np.maximum(flex_need, 1e-12), 1.0)
    share_in = np.concatenate([[1.0], share])  # the segment before each point (none before the first)
    share_out = np.concatenate([share, [1.0]])
    allowed = np.minimum(share_in, share_out) * flex
    with np.errstate(divide="ignore", invalid="ignore"):
        fit = np.where(half_tan > 1e-12, allowed / half_tan, max_radius_m)
    radii = np.where(replaced, np.clip(fit, min_radius_m, max_radius_m), min_radius_m)
    return radii


def densify_corners(points_m, radius_m, max_turn_rad: float = DEFAULT_MAX_TURN_RAD, *, first: int = 1,
                    last: int | None = None):
    """Replace the corners ``first`` .. ``last`` (inclusive; default every interior corner) of a
    polyline (N, 3) that turn more than ``max_turn_rad`` with circumscribed fillet polygons.
    ``radius_m``: one fillet radius [m], or one per point (N,) (see ``corner_radii_m``).

    Returns (points (M, 3), origin (M,) int): ``origin[k]`` is the input index each output
    point stands for (the polygon vertices of corner i all carry i; ``middle`` marks, for each
    replaced corner, the output index of its middle vertex, which carries the corner's role).
    """
    p = np.asarray(points_m, float)
    n = len(p)
    last = n - 2 if last is None else min(last, n - 2)
    radii = np.broadcast_to(np.asarray(radius_m, float), (n,))
    out: list[np.ndarray] = []
    origin: list[int] = []
    middle: dict[int, int] = {}
    for i in range(n):
        if i < max(first, 1) or i > last:
            out.append(p[i])
            origin.append(i)
            continue
        a, b, c = p[i - 1], p[i], p[i + 1]
        u = (b - a)[:2]
        v = (c - b)[:2]
        lu, lv = float(np.linalg.norm(u)), float(np.linalg.norm(v))
        if lu < 1e-9 or lv < 1e-9:
            out.append(b)
            origin.append(i)
            continue
        u /= lu
        v /= lv
        ang = math.acos(max(-1.0, min(1.0, float(u @ v))))
        if ang <= max_turn_rad + 1e-9 or ang >= math.pi - 1e-9:
            out.append(b)
            origin.append(i)
            continue
        radius = float(radii[i])
        k = int(math.ceil(ang / max_turn_rad - 1e-9))
        d = ang / k
        t = radius * math.tan(ang / 2.0)
        if t > min(lu, lv) + 1e-6:
            # The fillet does not fit its segments (a near-reversal: R tan(angle / 2) grows
            # without bound): its polygon would reach far beyond them.  The corner stays as
            # it is, for the checks (validation, the predicted flight) to judge.
            out.append(b)
            origin.append(i)
            continue
        t1 = b[:2] - t * u
        side = 1.0 if (u[0] * v[1] - u[1] * v[0]) > 0 else -1.0
        normal = np.array([-u[1], u[0]]) * side
        centre = t1 + radius * normal
        a0 = math.atan2(t1[1] - centre[1], t1[0] - centre[0])
        rv = radius / math.cos(d / 2.0)
        # Altitude: along the corner, linear between the tangent points' altitudes.
        z_in = b[2] + (a[2] - b[2]) * min(1.0, t / lu)
        z_out = b[2] + (c[2] - b[2]) * min(1.0, t / lv)
        for j in range(k):
            ang_j = a0 + side * (j + 0.5) * d
            xy = centre + rv * np.array([math.cos(ang_j), math.sin(ang_j)])
            z = z_in + (z_out - z_in) * (j + 0.5) / k
            if j == k // 2:
                middle[i] = len(out)
            out.append(np.array([xy[0], xy[1], z]))
            origin.append(i)
    return np.array(out).reshape(-1, 3), np.array(origin, int), middle
