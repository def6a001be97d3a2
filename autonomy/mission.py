"""Planned path -> mission items, and the exports: contract JSON, QGC .plan, .waypoints, GeoJSON.

Mission layout, ArduPilot conventions (MissionRaw):

* item 0 is home (frame 0 = GLOBAL, absolute altitude AMSL): ArduPilot
  replaces whatever is uploaded there with its home;
* item 1 is NAV_TAKEOFF to the entry altitude (when the aircraft starts on
  the ground), then one NAV_WAYPOINT per planned waypoint in frame 3
  (GLOBAL_RELATIVE_ALT, metres above home), then NAV_RETURN_TO_LAUNCH;
* the autonomy's flown mission ends instead with its hold (role "hold",
  :mod:`autonomy.hold`): NAV_LOITER_UNLIM (param3 = radius, positive =
  clockwise), after which nothing follows (the aircraft circles in AUTO until
  the operator takes it).

These functions are pure: they return strings / dicts; the caller writes files.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass

import numpy as np

from .hold import DEFAULT_LOITER_RADIUS_M
from .scenario import Cylinder, Scenario

MAV_FRAME_GLOBAL = 0
MAV_FRAME_GLOBAL_RELATIVE_ALT = 3
MAV_FRAME_GLOBAL_RELATIVE_ALT_INT = 6
MAV_CMD_NAV_WAYPOINT = 16
MAV_CMD_NAV_LOITER_UNLIM = 17
MAV_CMD_NAV_RETURN_TO_LAUNCH = 20
MAV_CMD_NAV_TAKEOFF = 22
MAV_CMD_DO_CHANGE_SPEED = 178

ROLES = ("entry", "path", "milestone", "return")


@dataclass(frozen=True)
class MissionItem:
    """One MISSION_ITEM(_INT) in float form: lat/lon in degrees, z in metres (frame-dependent)."""

    seq: int
    frame: int
    command: int
    current: int
    autocontinue: int
    param1: float
    param2: float
    param3: float
    param4: float
    lat_deg: float
    lon_deg: float
    z_m: float
    mission_type: int = 0


@dataclass(frozen=True)
class Waypoint:
    lat_deg: float
    lon_deg: float
    alt_m: float  # above home
    role: str


def waypoints_geodetic(scenario: Scenario, waypoints_m: np.ndarray, roles) -> list[Waypoint]:
    """ENU waypoints (N,3) -> geodetic Waypoints with their roles."""
    w = np.asarray(waypoints_m, float)
    lat, lon, alt = scenario.frame.to_geodetic(w[:, 0], w[:, 1], w[:, 2])
    return [Waypoint(float(a), float(b), float(c), r) for a, b, c, r in zip(lat, lon, alt, roles)]


def mission_items(scenario: Scenario, waypoints: list[Waypoint], *, takeoff: bool = True, rtl: bool = True,
                  loiter_radius_m: float | None = None) -> list[MissionItem]:
    """ArduPilot mission: home, [takeoff], waypoints (relative alt), [RTL].  A last waypoint of role
    "hold" becomes NAV_LOITER_UNLIM of ``loiter_radius_m`` (negative: counter-clockwise; default: the
    hold module's 60 m clockwise) and
    no RTL follows it."""
    items = [
        MissionItem(0, MAV_FRAME_GLOBAL, MAV_CMD_NAV_WAYPOINT, 1, 1, 0, 0, 0, 0,
                    scenario.home_lat_deg, scenario.home_lon_deg, scenario.home_alt_amsl_m)
    ]
    if takeoff:
        # Climb-out pitch (param1) as ArduPlane reads it, to the entry altitude.
        items.append(MissionItem(len(items), MAV_FRAME_GLOBAL_RELATIVE_ALT, MAV_CMD_NAV_TAKEOFF, 0, 1,
                                 15.0, 0, 0, 0, scenario.home_lat_deg, scenario.home_lon_deg, float(scenario.entry_enu_m[2])))
    hold = bool(waypoints) and waypoints[-1].role == "hold"
    for k, wp in enumerate(waypoints):
        if hold and k == len(waypoints) - 1:
            r = float(loiter_radius_m) if loiter_radius_m else DEFAULT_LOITER_RADIUS_M
            items.append(MissionItem(len(items), MAV_FRAME_GLOBAL_RELATIVE_ALT, MAV_CMD_NAV_LOITER_UNLIM, 0, 1,
                                     0, 0, r, 0, wp.lat_deg, wp.lon_deg, wp.alt_m))
            continue
        items.append(MissionItem(len(items), MAV_FRAME_GLOBAL_RELATIVE_ALT, MAV_CMD_NAV_WAYPOINT, 0, 1,
                                 0, 0, 0, 0, wp.lat_deg, wp.lon_deg, wp.alt_m))
    if rtl and not hold:
        items.append(MissionItem(len(items), MAV_FRAME_GLOBAL_RELATIVE_ALT, MAV_CMD_NAV_RETURN_TO_LAUNCH, 0, 1,
                                 0, 0, 0, 0, 0.0, 0.0, 0.0))
    return items


def plan_json(waypoints: list[Waypoint], milestones: list[tuple[float, float, float]], length_m: float, plan_time_s: float,
              extra: dict | None = None) -> dict:
    """The contract of DESIGN.md (`plan --format json`), plus optional extra fields."""
    out = {
        "waypoints": [{"lat": w.lat_deg, "lon": w.lon_deg, "alt_m": w.alt_m, "role": w.role} for w in waypoints],
        "milestones": [{"lat": a, "lon": b, "alt_m": c} for a, b, c in milestones],
        "length_m": float(length_m),
        "plan_time_s": float(plan_time_s),
    }
    if extra:
        out.update(extra)
    return out


def qgc_plan(scenario: Scenario, items: list[MissionItem]) -> dict:
    """QGroundControl .plan (JSON, version 1; mission version 2; ArduPilot fixed wing)."""
    qitems = []
    for it in items[1:]:  # home goes into plannedHomePosition
        qitems.append({
            "type": "SimpleItem",
            "autoContinue": bool(it.autocontinue),
            "command": it.command,
            "doJumpId": it.seq,
            "frame": it.frame,
            "params": [it.param1, it.param2, it.param3, None if it.command == MAV_CMD_NAV_WAYPOINT else it.param4,
                       it.lat_deg, it.lon_deg, it.z_m],
            "AMSLAltAboveTerrain": None,
            "Altitude": it.z_m,
            "AltitudeMode": 1,
        })
    return {
        "fileType": "Plan",
        "version": 1,
        "groundStation": "uav-survey",
        "mission": {
            "version": 2,
            "firmwareType": 3,  # MAV_AUTOPILOT_ARDUPILOTMEGA
            "vehicleType": 1,  # MAV_TYPE_FIXED_WING
            "cruiseSpeed": scenario.uav.cruise_speed_mps,
            "hoverSpeed": 0,
            "plannedHomePosition": [scenario.home_lat_deg, scenario.home_lon_deg, scenario.home_alt_amsl_m],
            "items": qitems,
        },
        "geoFence": {
            "version": 2,
            "polygons": [{"inclusion": True, "polygon": [[a, b] for a, b in scenario.fence.polygon_latlon_deg], "version": 1}],
            "circles": [],
        },
        "rallyPoints": {"version": 2, "points": []},
    }


def _fmt(v: float) -> str:
    return f"{v:.8f}" if abs(v) < 1000 else f"{v:.6f}"


def waypoints_file(items: list[MissionItem]) -> str:
    """Mission Planner / QGC WPL 110 text: item 0 = home, tab-separated, 12 columns."""
    lines = ["QGC WPL 110"]
    for it in items:
        lines.append("\t".join([
            str(it.seq), str(1 if it.seq == 0 else 0), str(it.frame), str(it.command),
            _fmt(it.param1), _fmt(it.param2), _fmt(it.param3), _fmt(it.param4),
            f"{it.lat_deg:.8f}", f"{it.lon_deg:.8f}", f"{it.z_m:.6f}", str(it.autocontinue),
        ]))
    return "\n".join(lines) + "\n"


def parse_waypoints_file(text: str) -> list[MissionItem]:
    """Read QGC WPL 110 text back (for round-trip tests and for loading operator missions)."""
    lines = [ln for ln in text.splitlines() if ln.strip()]
    if not lines or not lines[0].startswith("QGC WPL 110"):
        raise ValueError("not a QGC WPL 110 file (first line must be 'QGC WPL 110')")
    out = []
    for n, ln in enumerate(lines[1:], start=2):
        f = ln.split("\t")
        if len(f) != 12:
            raise ValueError(f"line {n}: expected 12 tab-separated fields, got {len(f)}")
        out.append(MissionItem(int(f[0]), int(f[2]), int(f[3]), int(f[1]), int(f[11]),
                               float(f[4]), float(f[5]), float(f[6]), float(f[7]), float(f[8]), float(f[9]), float(f[10])))
    return out


def _circle_ring(scenario: Scenario, center_enu, radius_m, n=48):
    ang = np.linspace(0, 2 * math.pi, n + 1)
    e = center_enu[0] + radius_m * np.cos(ang)
    nn = center_enu[1] + radius_m * np.sin(ang)
    lat, lon, _ = scenario.frame.to_geodetic(e, nn, np.zeros_like(e))
    return [[float(b), float(a)] for a, b in zip(lat, lon)]


def geojson(scenario: Scenario, waypoints: list[Waypoint], milestones: list[tuple[float, float, float]]) -> dict:
    """GeoJSON FeatureCollection: fence, obstacles (circles), tour (3D LineString), milestones."""
    ring = [[b, a] for a, b in scenario.fence.polygon_latlon_deg]
    ring.append(ring[0])
    feats = [{
        "type": "Feature",
        "properties": {"kind": "geofence", "min_alt_m": scenario.fence.min_alt_m, "max_alt_m": scenario.fence.max_alt_m},
        "geometry": {"type": "Polygon", "coordinates": [ring]},
    }]
    for o in scenario.obstacles:
        if isinstance(o, Cylinder):
            feats.append({
                "type": "Feature",
                "properties": {"kind": "cylinder", "name": o.name, "radius_m": o.radius_m, "height_m": o.height_m,
                               "known": o.known, "appears_at_s": o.appears_at_s},
                "geometry": {"type": "Polygon", "coordinates": [_circle_ring(scenario, o.center_enu_m, o.radius_m)]},
            })
    feats.append({
        "type": "Feature",
        "properties": {"kind": "tour", "roles": [w.role for w in waypoints]},
        "geometry": {"type": "LineString", "coordinates": [[w.lon_deg, w.lat_deg, w.alt_m] for w in waypoints]},
    })
    for k, (a, b, c) in enumerate(milestones):
        feats.append({"type": "Feature", "properties": {"kind": "milestone", "order": k},
                      "geometry": {"type": "Point", "coordinates": [b, a, c]}})
    return {"type": "FeatureCollection", "features": feats}


def dumps(obj: dict) -> str:
    return json.dumps(obj, indent=2) + "\n"
