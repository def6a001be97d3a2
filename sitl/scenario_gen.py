"""Random scenarios in the contract format, for success rates, Monte Carlo and policy training.

A generated scenario is a plain mapping in the TOML layout of DESIGN.md and
goes through the same validating parser as a file (``scenario_from_dict``),
so nothing generated can be something a user could not have written.  It can
be written out with :func:`toml_dumps` to reproduce a failure.

Shape, as in the paper's 44 runs: 3-6 buildings of radius 20-40 m (most
taller than the ceiling, some low enough to fly over, some unknown and
popping up in flight), 1-3 aircraft (on fixed routes across the area, or
head-on encounters), a convex or rectangular fence of 400-900 m, anywhere on
Earth (both hemispheres, both sides of the antimeridian).
"""

from __future__ import annotations

import json
import math
from typing import Any

import numpy as np

from autonomy.geo import LocalFrame
from autonomy.scenario import Scenario, scenario_from_dict

_UAV = {
    "cruise_speed_mps": 30.0,
    "min_turn_radius_m": 22.0,
    "max_climb_rate_mps": 8.0,
    "max_climb_angle_deg": 30.0,
    "max_roll_deg": 65.0,
    "max_pitch_deg": 25.0,
    "min_pitch_deg": -20.0,
    "l1_damping": 0.75,
    "l1_period_s": 15.0,
}


def random_scenario_dict(seed: int, *, n_buildings: tuple[int, int] = (3, 6), n_aircraft: tuple[int, int] = (1, 3),
                         unknown_fraction: float = 0.25, milestones: int | str = 10) -> dict[str, Any]:
    """A random scenario mapping (deterministic for ``seed``)."""
    rng = np.random.default_rng(seed)
    lat0 = float(rng.uniform(-60.0, 60.0))
    lon0 = float(rng.uniform(-180.0, 180.0))
    frame = LocalFrame(lat0, lon0, 0.0)
    width = float(rng.uniform(450.0, 900.0))
    height = float(rng.uniform(400.0, 800.0))
    rot = float(rng.uniform(0, math.pi))
    if rng.random() < 0.5:
        corners = np.array([[0, 0], [width, 0], [width, height], [0, height]], float)
    else:  # a convex pentagon / hexagon inscribed in the box
        n = int(rng.integers(5, 7))
        ang = np.sort(rng.uniform(0, 2 * math.pi, n))
        ang = np.linspace(0, 2 * math.pi, n, endpoint=False) + rng.uniform(-0.2, 0.2, n)
        corners = np.column_stack([width / 2 * (1 + np.cos(ang)), height / 2 * (1 + np.sin(ang))])
    c, s = math.cos(rot), math.sin(rot)
    corners = corners - corners.mean(axis=0)
    corners = corners @ np.array([[c, s], [-s, c]])
    # Entry: inside, 40-80 m in from the first edge's midpoint (where a UAV arrives from outside).
    a, b = corners[0], corners[1]
    mid = (a + b) / 2
    inward = corners.mean(axis=0) - mid
    inward /= np.linalg.norm(inward)
    entry = mid + inward * float(rng.uniform(40.0, 80.0))
    # Home is the entry's ground point (the UAV takes off there).
    home_lat, home_lon, _ = frame.to_geodetic(entry[0], entry[1], 0.0)
    home = LocalFrame(float(home_lat), float(home_lon), 0.0)
    corners_h = corners - entry

    def geo(x, y, z=0.0):
        la, lo, _ = home.to_geodetic(x, y, z)
        return float(la), float(lo)

    poly = [list(geo(x, y)) for x, y in corners_h]
    obstacles: list[dict[str, Any]] = []
    placed: list[tuple[float, float, float]] = []
    nb = int(rng.integers(n_buildings[0], n_buildings[1] + 1))
    from autonomy.scenario import points_in_polygon

    tries = 0
    while len(placed) < nb and tries < 500:
        tries += 1
        r = float(rng.uniform(20.0, 40.0))
        x, y = rng.uniform(corners_h.min(axis=0), corners_h.max(axis=0))
        if not points_in_polygon(np.array([x, y]), corners_h):
            continue
        if math.hypot(x, y) < r + 90.0:  # keep the entry and its climb-out clear
            continue
        if any(math.hypot(x - px, y - py) < r + pr + 60.0 for px, py, pr in placed):
            continue
        placed.append((float(x), float(y), r))
        la, lo = geo(x, y)
        tall = rng.random() < 0.8
        ob = {"kind": "cylinder", "lat": la, "lon": lo, "radius_m": round(r, 1),
              "height_m": 400.0 if tall else float(rng.uniform(120.0, 190.0))}
        if rng.random() < unknown_fraction:
            ob["known"] = False
            ob["appears_at_s"] = float(rng.uniform(0.0, 120.0))
        obstacles.append(ob)
    na = int(rng.integers(n_aircraft[0], n_aircraft[1] + 1))
    for _ in range(na):
        if rng.random() < 0.35:
            obstacles.append({"kind": "sphere", "radius_m": float(rng.uniform(10.0, 30.0)),
                              "speed_mps": float(rng.uniform(10.0, 20.0)),
                              "encounter": {"at_s": float(rng.uniform(40.0, 200.0)), "range_m": float(rng.uniform(250.0, 400.0)),
                                            "bearing_deg": float(rng.uniform(-30.0, 30.0))}})
        else:
            k = rng.choice(len(corners_h), size=2, replace=False)
            p0 = corners_h[k[0]] * 0.9
            p1 = corners_h[k[1]] * 0.9
            alt0, alt1 = float(rng.uniform(150.0, 210.0)), float(rng.uniform(150.0, 210.0))
            obstacles.append({"kind": "sphere", "radius_m": float(rng.uniform(10.0, 30.0)),
                              "speed_mps": float(rng.uniform(10.0, 20.0)),
                              "path": [[*geo(*p0), alt0], [*geo(*p1), alt1]], "loop": True,
                              "start_s": float(rng.uniform(0.0, 120.0))})
    return {
        "schema": 1,
        "name": f"random-{seed}",
        "home": {"lat": float(home_lat), "lon": float(home_lon), "alt_amsl_m": float(rng.uniform(0.0, 1500.0))},
        "geofence": {"polygon": poly, "min_alt_m": 60.0, "max_alt_m": 300.0},
        "entry": {"lat": float(home_lat), "lon": float(home_lon), "alt_m": 180.0},
        "uav": dict(_UAV),
        "camera": {"fov_deg": 60.0, "survey_alt_m": 180.0},
        "sensor": {"range_m": 300.0, "rate_hz": 10.0, "position_sigma_m": 1.0},
        "planner": {"collision_risk_threshold": 0.5, "milestones": milestones, "prm_neighbors": 60,
                    "safety_clearance_m": 3.0, "revisit_penalty": 1000.0, "seed": int(seed)},
        "wind": {"speed_mps": float(rng.uniform(0.0, 6.0)), "from_deg": float(rng.uniform(0.0, 360.0))},
        "obstacle": obstacles,
    }


def random_scenario(seed: int, **kw) -> Scenario:
    """A validated random Scenario (see :func:`random_scenario_dict`)."""
    return scenario_from_dict(random_scenario_dict(seed, **kw), source=f"random-{seed}")


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{k} = {_toml_value(x)}" for k, x in v.items()) + "}"
    raise TypeError(f"cannot write {type(v).__name__} as TOML")


def toml_dumps(data: dict) -> str:
    """Write a scenario-shaped mapping as TOML (top-level keys, tables, arrays of tables)."""

    def is_table_array(v):
        return isinstance(v, list) and v and all(isinstance(x, dict) for x in v)

    lines = [f"{k} = {_toml_value(v)}" for k, v in data.items() if not isinstance(v, dict) and not is_table_array(v)]
    for k, v in data.items():
        if isinstance(v, dict):
            lines.append(f"\n[{k}]")
            lines.extend(f"{kk} = {_toml_value(vv)}" for kk, vv in v.items())
    for k, v in data.items():
        if is_table_array(v):
            for item in v:
                lines.append(f"\n[[{k}]]")
                lines.extend(f"{kk} = {_toml_value(vv)}" for kk, vv in item.items())
    return "\n".join(lines) + "\n"
