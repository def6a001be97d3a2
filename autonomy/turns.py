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


def densify_corners(points_m, radius_m: float, max_turn_rad: float = DEFAULT_MAX_TURN_RAD, *, first: int = 1,
                    last: int | None = None):
    """Replace the corners ``first`` .. ``last`` (inclusive; default every interior corner) of a
    polyline (N, 3) that turn more than ``max_turn_rad`` with circumscribed fillet polygons.

    Returns (points (M, 3), origin (M,) int): ``origin[k]`` is the input index each output
    point stands for (the polygon vertices of corner i all carry i; ``middle`` marks, for each
    replaced corner, the output index of its middle vertex, which carries the corner's role).
    """
    p = np.asarray(points_m, float)
    n = len(p)
    last = n - 2 if last is None else min(last, n - 2)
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
        k = int(math.ceil(ang / max_turn_rad - 1e-9))
        d = ang / k
        t = radius_m * math.tan(ang / 2.0)
        t1 = b[:2] - t * u
        side = 1.0 if (u[0] * v[1] - u[1] * v[0]) > 0 else -1.0
        normal = np.array([-u[1], u[0]]) * side
        centre = t1 + radius_m * normal
        a0 = math.atan2(t1[1] - centre[1], t1[0] - centre[0])
        rv = radius_m / math.cos(d / 2.0)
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
