"""Obstacle detection messages: parsing, validation and encoding.

The wire format is the contract of DESIGN.md ("Zenoh (contract)"): JSON,
UTF-8, on ``uav/<id>/detections``::

    {"schema": 1, "stamp": unix_s, "sensor": str,
     "detections": [{"kind": "cylinder" | "sphere", "lat", "lon",
                     "alt_m" (sphere centre, metres above home),
                     "radius_m", "height_m" (cylinder top, metres above home),
                     "vel_ned_mps": [n, e, d] (optional),
                     "sigma_m" (optional), "id" (optional)}]}

and tracks go out on ``uav/<id>/tracks`` (see :func:`encode_tracks`).

:func:`parse_detections` never raises, whatever the bytes: a message that
does not parse or validate is dropped and counted under one reason, and a
valid message keeps its valid detections while counting each invalid one
under one reason, so that ``kept + sum(detection drops) == len(detections)``.

Forward compatibility: keys this module does not know are ignored, at the
top level and inside detections, and optional fields may be absent or
``null``.  A sphere's ``height_m`` is ignored (a sphere has none); a
cylinder's ``alt_m`` is optional (its base is the ground) and validated when
present.
"""

from __future__ import annotations

import json
import math
import re
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any

import numpy as np

SCHEMA_VERSION = 1
KINDS = ("cylinder", "sphere")

# Message-level drop reasons: the whole message is discarded, counted once.
MESSAGE_REASONS = (
    "not_bytes",
    "too_large",
    "not_utf8",
    "too_deep",
    "not_json",
    "not_object",
    "bad_schema",
    "bad_stamp",
    "stale",
    "future",
    "bad_sensor",
    "bad_detections",
    "too_many_detections",
    "internal_error",  # a parser bug caught by the last line of defence; tests require zero
)
# Detection-level drop reasons: one detection is discarded, the rest are kept.
DETECTION_REASONS = (
    "detection_not_object",
    "detection_bad_kind",
    "detection_bad_latlon",
    "detection_bad_radius",
    "detection_bad_height",
    "detection_bad_alt",
    "detection_bad_velocity",
    "detection_bad_sigma",
    "detection_bad_id",
)


@dataclass(frozen=True)
class MessageLimits:
    """Validation bounds; every length is in characters, every size in bytes.

    ``max_depth`` is the deepest bracket nesting accepted before decoding: the
    schema needs 4 (message > detections > detection > velocity), the rest is
    room for forward-compatible extra keys.  ``max_age_s`` and
    ``max_future_s`` apply only when the caller passes ``now_s``.
    """

    max_bytes: int = 256 * 1024
    max_depth: int = 16
    max_detections: int = 1000
    max_sensor_len: int = 64
    max_id_len: int = 64
    max_stamp_s: float = 1.0e11  # year ~5100: anything later is a unit error (ms, us)
    max_age_s: float = 10.0
    max_future_s: float = 2.0  # clock skew allowed between sensor and daemon
    max_radius_m: float = 5000.0
    max_height_m: float = 20000.0
    min_alt_m: float = -1000.0
    max_alt_m: float = 20000.0
    max_speed_mps: float = 400.0
    max_sigma_m: float = 1000.0


DEFAULT_LIMITS = MessageLimits()


@dataclass(frozen=True)
class Detection:
    """One validated obstacle detection.

    ``alt_m`` is the sphere centre [m above home] (None for a cylinder that
    did not give one); ``height_m`` is the cylinder top [m above home] (None
    for a sphere); ``vel_ned_mps`` is (north, east, down) [m/s] or None;
    ``sigma_m`` is the 1-sigma position error per axis [m] or None.
    """

    kind: str
    lat_deg: float
    lon_deg: float
    alt_m: float | None
    radius_m: float
    height_m: float | None = None
    vel_ned_mps: tuple[float, float, float] | None = None
    sigma_m: float | None = None
    id: str | None = None


@dataclass(frozen=True)
class DetectionMessage:
    """One validated detection message; ``stamp_s`` is unix time [s]."""

    schema: int
    stamp_s: float
    sensor: str
    detections: tuple[Detection, ...]


def _frozen_counts(counts: Mapping[str, int] | None = None) -> Mapping[str, int]:
    return MappingProxyType(dict(counts or {}))


@dataclass(frozen=True)
class ParseResult:
    """Outcome of :func:`parse_detections`.

    ``message`` is None when the whole message was dropped; then ``drops``
    holds exactly one message-level reason with count 1.  Otherwise ``drops``
    holds only detection-level reasons (possibly none).
    """

    message: DetectionMessage | None
    drops: Mapping[str, int] = field(default_factory=_frozen_counts)

    @property
    def ok(self) -> bool:
        return self.message is not None

    @property
    def kept(self) -> int:
        """Number of detections kept."""
        return 0 if self.message is None else len(self.message.detections)

    @property
    def dropped(self) -> int:
        """Total number of drops counted (messages or detections)."""
        return sum(self.drops.values())


def _reject(reason: str) -> ParseResult:
    return ParseResult(None, _frozen_counts({reason: 1}))


# A JSON string literal, unrolled-loop form: linear time, no catastrophic backtracking.
_JSON_STRING_RE = re.compile(r'"[^"\\]*(?:\\.[^"\\]*)*"', re.DOTALL)
_OPEN = np.zeros(256, dtype=np.int8)
_OPEN[[ord("["), ord("{")]] = 1
_OPEN[[ord("]"), ord("}")]] = -1
_OPEN.setflags(write=False)


def _nesting_too_deep(text: str, max_depth: int) -> bool:
    """True when the bracket nesting of ``text`` exceeds ``max_depth``.

    Cheap: when there are at most ``max_depth`` opening brackets nothing can
    be deeper; otherwise strings are blanked (brackets inside them do not
    nest) and the depth is a cumulative sum over the bytes.  An unterminated
    string can only over-estimate the depth, and such text is not JSON anyway.
    """
    if text.count("[") + text.count("{") <= max_depth:
        return False
    stripped = _JSON_STRING_RE.sub('""', text)
    codes = np.frombuffer(stripped.encode("utf-8", "surrogatepass"), dtype=np.uint8)
    depth = np.cumsum(_OPEN[codes], dtype=np.int64)
    return bool(depth.size) and int(depth.max()) > max_depth


def _number(x: Any) -> float | None:
    """A finite float from a JSON number; None for bool, NaN, inf, overflow or non-numbers."""
    t = type(x)
    if t is float:
        return x if math.isfinite(x) else None
    if t is int:  # excludes bool, whose type is bool
        try:
            return float(x)
        except OverflowError:
            return None
    return None


def _short_string(x: Any, max_len: int) -> str | None:
    if type(x) is str and 0 < len(x) <= max_len and x.isprintable():
        return x
    return None


def _parse_detection(d: Any, lim: MessageLimits) -> Detection | str:
    """One detection, or the drop reason (str) of the first field that fails."""
    if type(d) is not dict:
        return "detection_not_object"
    kind = d.get("kind")
    if type(kind) is not str or kind not in KINDS:
        return "detection_bad_kind"
    lat = _number(d.get("lat"))
    lon = _number(d.get("lon"))
    if lat is None or lon is None or not (-90.0 <= lat <= 90.0) or not (-180.0 <= lon <= 180.0):
        return "detection_bad_latlon"
    radius = _number(d.get("radius_m"))
    if radius is None or not (0.0 < radius <= lim.max_radius_m):
        return "detection_bad_radius"
    height: float | None = None
    alt_raw = d.get("alt_m")
    if kind == "cylinder":
        height = _number(d.get("height_m"))
        if height is None or not (0.0 < height <= lim.max_height_m):
            return "detection_bad_height"
        if alt_raw is None:
            alt = None
        else:
            alt = _number(alt_raw)
            if alt is None or not (lim.min_alt_m <= alt <= lim.max_alt_m):
                return "detection_bad_alt"
    else:
        alt = _number(alt_raw)
        if alt is None or not (lim.min_alt_m <= alt <= lim.max_alt_m):
            return "detection_bad_alt"
    vel: tuple[float, float, float] | None = None
    vel_raw = d.get("vel_ned_mps")
    if vel_raw is not None:
        if type(vel_raw) is not list or len(vel_raw) != 3:
            return "detection_bad_velocity"
        comps = [_number(c) for c in vel_raw]
        if any(c is None for c in comps):
            return "detection_bad_velocity"
        vn, ve, vd = comps  # type: ignore[misc]
        if not (math.hypot(vn, ve, vd) <= lim.max_speed_mps):
            return "detection_bad_velocity"
        vel = (vn, ve, vd)
    sigma: float | None = None
    sigma_raw = d.get("sigma_m")
    if sigma_raw is not None:
        sigma = _number(sigma_raw)
        if sigma is None or not (0.0 < sigma <= lim.max_sigma_m):
            return "detection_bad_sigma"
    ident: str | None = None
    id_raw = d.get("id")
    if id_raw is not None:
        if type(id_raw) is int:  # integer ids are accepted and carried as text
            id_raw = str(id_raw) if abs(id_raw) < 10**lim.max_id_len else None
        ident = _short_string(id_raw, lim.max_id_len)
        if ident is None:
            return "detection_bad_id"
    return Detection(kind, lat, lon, alt, radius, height, vel, sigma, ident)


def parse_detections(
    payload: bytes, *, now_s: float | None = None, limits: MessageLimits = DEFAULT_LIMITS
) -> ParseResult:
    """Parse and validate one detection message; never raises.

    ``payload`` is the raw message (bytes, bytearray or memoryview).  The size
    cap is checked before decoding and the nesting depth before JSON parsing.
    ``now_s`` [unix s], when given, rejects messages older than
    ``limits.max_age_s`` ("stale") or ahead by more than
    ``limits.max_future_s`` ("future").  Unknown keys are ignored.
    """
    try:
        return _parse(payload, now_s, limits)
    except Exception:  # noqa: BLE001 - last line of defence: a message never crashes the daemon
        return _reject("internal_error")


def _parse(payload: Any, now_s: float | None, lim: MessageLimits) -> ParseResult:
    if isinstance(payload, memoryview):
        if payload.nbytes > lim.max_bytes:
            return _reject("too_large")
        payload = payload.tobytes()
    elif isinstance(payload, bytearray):
        payload = bytes(payload)
    if not isinstance(payload, bytes):
        return _reject("not_bytes")
    if len(payload) > lim.max_bytes:
        return _reject("too_large")
    try:
        text = payload.decode("utf-8")
    except UnicodeDecodeError:
        return _reject("not_utf8")
    if _nesting_too_deep(text, lim.max_depth):
        return _reject("too_deep")
    try:
        obj = json.loads(text)
    except (ValueError, RecursionError):  # JSONDecodeError is a ValueError; so is the int-digits limit
        return _reject("not_json")
    if type(obj) is not dict:
        return _reject("not_object")
    schema = obj.get("schema")
    if type(schema) is not int or schema != SCHEMA_VERSION:
        return _reject("bad_schema")
    stamp = _number(obj.get("stamp"))
    if stamp is None or not (0.0 < stamp <= lim.max_stamp_s):
        return _reject("bad_stamp")
    if now_s is not None and math.isfinite(now_s):
        if now_s - stamp > lim.max_age_s:
            return _reject("stale")
        if stamp - now_s > lim.max_future_s:
            return _reject("future")
    sensor = _short_string(obj.get("sensor"), lim.max_sensor_len)
    if sensor is None:
        return _reject("bad_sensor")
    raw = obj.get("detections")
    if type(raw) is not list:
        return _reject("bad_detections")
    if len(raw) > lim.max_detections:
        return _reject("too_many_detections")
    kept: list[Detection] = []
    drops: dict[str, int] = {}
    for d in raw:
        r = _parse_detection(d, lim)
        if type(r) is str:
            drops[r] = drops.get(r, 0) + 1
        else:
            kept.append(r)
    return ParseResult(DetectionMessage(schema, stamp, sensor, tuple(kept)), _frozen_counts(drops))


class DropCounters:
    """Running totals of parse outcomes, for the daemon's status.

    Mutable on purpose: one instance belongs to one feed; it is not module
    state.  ``record`` takes a :class:`ParseResult`; ``count`` takes a reason
    the caller decides itself (e.g. a full queue).
    """

    def __init__(self) -> None:
        self.messages_ok = 0
        self.messages_dropped = 0
        self.detections_kept = 0
        self.detections_dropped = 0
        self.by_reason: dict[str, int] = {}

    def record(self, result: ParseResult) -> None:
        if result.message is None:
            self.messages_dropped += 1
        else:
            self.messages_ok += 1
            self.detections_kept += len(result.message.detections)
            self.detections_dropped += sum(result.drops.values())
        for reason, n in result.drops.items():
            self.by_reason[reason] = self.by_reason.get(reason, 0) + n

    def count(self, reason: str, n: int = 1) -> None:
        """Count ``n`` whole messages dropped for ``reason`` outside the parser."""
        self.messages_dropped += n
        self.by_reason[reason] = self.by_reason.get(reason, 0) + n

    def snapshot(self) -> dict[str, Any]:
        """A JSON-ready copy of the counters."""
        return {
            "messages_ok": self.messages_ok,
            "messages_dropped": self.messages_dropped,
            "detections_kept": self.detections_kept,
            "detections_dropped": self.detections_dropped,
            "by_reason": dict(sorted(self.by_reason.items())),
        }


# ---------------------------------------------------------------------------
# Encoding (publishers)
# ---------------------------------------------------------------------------


def _dumps(obj: Any) -> bytes:
    # allow_nan=False: NaN/inf are not JSON and a receiver would drop the field.
    return json.dumps(obj, separators=(",", ":"), allow_nan=False, ensure_ascii=False).encode("utf-8")


def detection_to_dict(d: Detection) -> dict[str, Any]:
    """A detection as its wire dict (optional fields omitted when None)."""
    out: dict[str, Any] = {"kind": d.kind, "lat": float(d.lat_deg), "lon": float(d.lon_deg)}
    if d.alt_m is not None:
        out["alt_m"] = float(d.alt_m)
    out["radius_m"] = float(d.radius_m)
    if d.height_m is not None:
        out["height_m"] = float(d.height_m)
    if d.vel_ned_mps is not None:
        out["vel_ned_mps"] = [float(v) for v in d.vel_ned_mps]
    if d.sigma_m is not None:
        out["sigma_m"] = float(d.sigma_m)
    if d.id is not None:
        out["id"] = d.id
    return out


def encode_detections(message: DetectionMessage) -> bytes:
    """A :class:`DetectionMessage` as wire bytes; raises ValueError on non-finite numbers."""
    return _dumps(
        {
            "schema": SCHEMA_VERSION,
            "stamp": float(message.stamp_s),
            "sensor": message.sensor,
            "detections": [detection_to_dict(d) for d in message.detections],
        }
    )


def encode_tracks(stamp_s: float, tracks: Iterable[Any], frame: Any) -> bytes:
    """Tracks as the ``uav/<id>/tracks`` payload.

    ``tracks`` are :class:`sensors.tracker.Track` values (duck-typed: ``id``,
    ``kind``, ``pos_enu_m``, ``vel_enu_mps``, ``pos_cov``, ``radius_m``,
    ``height_m``, ``age_s``, ``confirmed``, ``static``); ``frame`` is the
    :class:`autonomy.geo.LocalFrame` they live in.  Per track: ``alt_m`` is
    the sphere centre or the cylinder base [m above home]; ``vel_ned_mps`` is
    (north, east, down) = (v_n, v_e, -v_u); ``sigma_m`` is the square root of
    the largest eigenvalue of the position covariance (a conservative 1-sigma
    radius).  ``height_m``, ``confirmed`` and ``static`` extend the contract
    compatibly (new keys only).
    """
    tracks = list(tracks)
    out = []
    if tracks:
        pos = np.array([np.asarray(t.pos_enu_m, float)[:3] for t in tracks])
        lat, lon, alt = frame.to_geodetic(pos[:, 0], pos[:, 1], pos[:, 2])
        for i, t in enumerate(tracks):
            v = np.asarray(t.vel_enu_mps, float)
            cov = np.asarray(t.pos_cov, float)
            sigma = math.sqrt(max(0.0, float(np.linalg.eigvalsh(cov).max())))
            item: dict[str, Any] = {
                "id": str(t.id),
                "kind": t.kind,
                "lat": float(lat[i]),
                "lon": float(lon[i]),
                "alt_m": float(alt[i]),
                "radius_m": float(t.radius_m),
                "vel_ned_mps": [float(v[1]), float(v[0]), -float(v[2])],
                "sigma_m": sigma,
                "age_s": float(t.age_s),
            }
            if t.height_m is not None:
                item["height_m"] = float(t.height_m)
            item["confirmed"] = bool(t.confirmed)
            item["static"] = bool(t.static)
            out.append(item)
    return _dumps({"schema": SCHEMA_VERSION, "stamp": float(stamp_s), "tracks": out})
