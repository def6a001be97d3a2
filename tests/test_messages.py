"""sensors.messages: every drop reason, partial keeping, round trips, and a fuzz of >= 10,000 malformed inputs."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from autonomy.geo import LocalFrame
from sensors.messages import (
    DETECTION_REASONS,
    MESSAGE_REASONS,
    Detection,
    DetectionMessage,
    DropCounters,
    MessageLimits,
    ParseResult,
    encode_detections,
    encode_tracks,
    parse_detections,
)

NOW = 1_700_000_000.0


def sphere(**kw):
    d = {"kind": "sphere", "lat": 55.78, "lon": 12.52, "alt_m": 120.0, "radius_m": 20.0}
    d.update(kw)
    return d


def cylinder(**kw):
    d = {"kind": "cylinder", "lat": 55.781, "lon": 12.521, "radius_m": 15.0, "height_m": 60.0}
    d.update(kw)
    return d


def message(detections=..., **kw):
    m = {"schema": 1, "stamp": NOW, "sensor": "radar0", "detections": [sphere(), cylinder()] if detections is ... else detections}
    m.update(kw)
    return m


def parse(obj, **kw) -> ParseResult:
    return parse_detections(json.dumps(obj).encode(), now_s=kw.pop("now_s", NOW), **kw)


def check_invariants(result: ParseResult, n_input: int | None = None) -> None:
    """Every outcome is accounted for under a known reason; the counts add up."""
    assert isinstance(result, ParseResult)
    assert all(isinstance(n, int) and n > 0 for n in result.drops.values())
    assert "internal_error" not in result.drops
    if result.message is None:
        assert len(result.drops) == 1 and sum(result.drops.values()) == 1
        assert next(iter(result.drops)) in MESSAGE_REASONS
    else:
        assert set(result.drops) <= set(DETECTION_REASONS)
        if n_input is not None:
            assert result.kept + sum(result.drops.values()) == n_input
        for d in result.message.detections:
            assert d.kind in ("cylinder", "sphere")
            assert -90 <= d.lat_deg <= 90 and -180 <= d.lon_deg <= 180
            assert 0 < d.radius_m <= 5000 and math.isfinite(d.radius_m)
            if d.kind == "cylinder":
                assert d.height_m is not None and 0 < d.height_m <= 20000
            else:
                assert d.height_m is None and d.alt_m is not None and math.isfinite(d.alt_m)


# ---------------------------------------------------------------------------
# Valid messages, partial keeping, round trips
# ---------------------------------------------------------------------------


def test_valid_message_parses_every_field():
    r = parse(message([sphere(vel_ned_mps=[1, -2, 0.5], sigma_m=1.5, id=7, extra={"future": [1, 2]}), cylinder(alt_m=3.0, id="b1")], extra_top=1))
    assert r.ok and r.kept == 2 and dict(r.drops) == {}
    s, c = r.message.detections
    assert s == Detection("sphere", 55.78, 12.52, 120.0, 20.0, None, (1.0, -2.0, 0.5), 1.5, "7")
    assert c == Detection("cylinder", 55.781, 12.521, 3.0, 15.0, 60.0, None, None, "b1")
    assert r.message.sensor == "radar0" and r.message.stamp_s == NOW and r.message.schema == 1


def test_sphere_height_is_ignored_and_null_optionals_are_absent():
    r = parse(message([sphere(height_m=-5, vel_ned_mps=None, sigma_m=None, id=None)]))
    assert r.kept == 1 and r.message.detections[0].height_m is None
    assert r.message.detections[0].vel_ned_mps is None and r.message.detections[0].id is None


def test_partial_keeping_counts_each_bad_detection_once():
    dets = [sphere(), sphere(lat=91), cylinder(height_m=0), "x", sphere(sigma_m=-1), cylinder(), sphere(kind="cube")]
    r = parse(message(dets))
    assert r.ok and r.kept == 2
    assert dict(r.drops) == {
        "detection_bad_latlon": 1,
        "detection_bad_height": 1,
        "detection_not_object": 1,
        "detection_bad_sigma": 1,
        "detection_bad_kind": 1,
    }
    assert r.kept + r.dropped == len(dets)


def test_encode_detections_round_trip():
    msg = DetectionMessage(
        1,
        NOW + 0.25,
        "lidar",
        (
            Detection("sphere", 55.78, 12.52, 150.5, 30.0, None, (15.0, -1.0, 0.2), 1.0, "a7"),
            Detection("cylinder", -33.9, 151.2, None, 12.5, 45.0, None, None, None),
            Detection("cylinder", 0.0, -180.0, 2.0, 5000.0, 20000.0, (0.0, 0.0, 0.0), 1000.0, "x"),
        ),
    )
    back = parse_detections(encode_detections(msg), now_s=NOW)
    assert back.message == msg and dict(back.drops) == {}


@settings(max_examples=200, deadline=None)
@given(
    st.lists(
        st.builds(
            Detection,
            kind=st.just("sphere"),
            lat_deg=st.floats(-90, 90),
            lon_deg=st.floats(-180, 180),
            alt_m=st.floats(-1000, 20000),
            radius_m=st.floats(1e-3, 5000),
            height_m=st.none(),
            vel_ned_mps=st.none() | st.tuples(*[st.floats(-200, 200)] * 3),
            sigma_m=st.none() | st.floats(1e-3, 1000),
            id=st.none() | st.text(st.characters(categories=("L", "N")), min_size=1, max_size=64),
        ),
        max_size=20,
    ),
    st.floats(1.0, 1e10),
)
def test_encode_parse_round_trip_property(dets, stamp):
    msg = DetectionMessage(1, stamp, "s", tuple(dets))
    back = parse_detections(encode_detections(msg))
    assert back.message == msg


def test_encode_tracks_schema_and_round_trip():
    from sensors.tracker import Tracker

    frame = LocalFrame(55.78, 12.52, 10.0)
    tracker = Tracker(frame)
    lat, lon, alt = frame.enu_to_point([120.0, -40.0, 150.0])
    det = Detection("sphere", lat, lon, alt, 25.0, None, (3.0, 4.0, -1.0), 1.0)
    b_lat, b_lon, _ = frame.enu_to_point([-60.0, 80.0, 0.0])
    bld = Detection("cylinder", b_lat, b_lon, None, 15.0, 70.0, None, 1.0)
    tracks = tracker.update(10.0, [det, bld])
    payload = encode_tracks(10.0, tracks, frame)
    obj = json.loads(payload.decode("utf-8"))
    assert obj["schema"] == 1 and obj["stamp"] == 10.0 and len(obj["tracks"]) == 2
    by_kind = {t["kind"]: t for t in obj["tracks"]}
    s = by_kind["sphere"]
    assert {"id", "kind", "lat", "lon", "alt_m", "radius_m", "vel_ned_mps", "sigma_m", "age_s"} <= set(s)
    assert s["lat"] == pytest.approx(lat, abs=1e-9) and s["lon"] == pytest.approx(lon, abs=1e-9)
    assert s["alt_m"] == pytest.approx(alt, abs=1e-6) and s["radius_m"] == 25.0
    assert s["vel_ned_mps"] == pytest.approx([3.0, 4.0, -1.0])  # NED -> ENU -> NED
    assert s["sigma_m"] == pytest.approx(1.0) and s["age_s"] == 0.0
    c = by_kind["cylinder"]
    assert c["height_m"] == 70.0 and c["alt_m"] == pytest.approx(0.0, abs=0.01)  # ground level, Earth curvature aside
    # The published position converts back to the tracked ENU position.
    for t, tr in zip(obj["tracks"], tracks, strict=True):
        assert np.allclose(frame.point_to_enu(t["lat"], t["lon"], t["alt_m"]), tr.pos_enu_m, atol=1e-6)


def test_encoders_refuse_non_finite_numbers():
    msg = DetectionMessage(1, NOW, "s", (Detection("sphere", 0.0, 0.0, float("nan"), 1.0),))
    with pytest.raises(ValueError):
        encode_detections(msg)


# ---------------------------------------------------------------------------
# One test per drop reason
# ---------------------------------------------------------------------------


@pytest.mark.parametrize(
    "payload, reason",
    [
        ("not bytes", "not_bytes"),
        (b" " * (256 * 1024 + 1), "too_large"),
        (b"\xff\xfe{}", "not_utf8"),
        (b"[" * 20 + b"]" * 20, "too_deep"),
        (b'{"schema": 1,', "not_json"),
        (b"1" * 5000, "not_json"),  # beyond Python's int-digits limit
        (b"[1, 2]", "not_object"),
        (b'"text"', "not_object"),
    ],
)
def test_message_reasons_before_the_schema(payload, reason):
    r = parse_detections(payload)
    assert r.message is None and dict(r.drops) == {reason: 1}


def test_memoryview_and_bytearray_are_accepted():
    raw = json.dumps(message()).encode()
    assert parse_detections(memoryview(raw), now_s=NOW).kept == 2
    assert parse_detections(bytearray(raw), now_s=NOW).kept == 2


def test_size_cap_is_checked_before_decoding():
    # Not UTF-8 *and* too large: the cheap size check wins.
    r = parse_detections(b"\xff" * (300 * 1024))
    assert dict(r.drops) == {"too_large": 1}
    assert dict(parse_detections(b"\xff" * 10, limits=MessageLimits(max_bytes=5)).drops) == {"too_large": 1}


def test_brackets_inside_strings_do_not_count_as_nesting():
    r = parse(message(sensor="[" * 50 + "{" * 13))
    assert r.ok


@pytest.mark.parametrize(
    "field, value, reason",
    [
        ("schema", 2, "bad_schema"),
        ("schema", True, "bad_schema"),
        ("schema", 1.0, "bad_schema"),
        ("schema", "1", "bad_schema"),
        ("stamp", "now", "bad_stamp"),
        ("stamp", True, "bad_stamp"),
        ("stamp", -1.0, "bad_stamp"),
        ("stamp", 1.7e12, "bad_stamp"),  # milliseconds by mistake
        ("stamp", NOW - 60.0, "stale"),
        ("stamp", NOW + 60.0, "future"),
        ("sensor", "", "bad_sensor"),
        ("sensor", 3, "bad_sensor"),
        ("sensor", "x" * 65, "bad_sensor"),
        ("sensor", "a\nb", "bad_sensor"),
        ("detections", {"kind": "sphere"}, "bad_detections"),
        ("detections", None, "bad_detections"),
        ("detections", [sphere()] * 1001, "too_many_detections"),
    ],
)
def test_message_level_reasons(field, value, reason):
    r = parse(message(**{field: value}))
    assert r.message is None and dict(r.drops) == {reason: 1}


@pytest.mark.parametrize("missing", ["schema", "stamp", "sensor", "detections"])
def test_missing_top_level_keys(missing):
    m = message()
    del m[missing]
    r = parse(m)
    assert r.message is None and sum(r.drops.values()) == 1


def test_stamp_checks_only_with_now():
    old = message(stamp=1000.0)
    assert parse(old, now_s=None).ok
    assert dict(parse(old).drops) == {"stale": 1}
    assert parse(message(stamp=NOW + 1.5)).ok  # inside the skew allowance


@pytest.mark.parametrize(
    "det, reason",
    [
        (5, "detection_not_object"),
        ([1, 2], "detection_not_object"),
        (sphere(kind="cube"), "detection_bad_kind"),
        (sphere(kind=None), "detection_bad_kind"),
        ({"lat": 1, "lon": 2}, "detection_bad_kind"),
        (sphere(lat=90.5), "detection_bad_latlon"),
        (sphere(lon=-180.01), "detection_bad_latlon"),
        (sphere(lat="55"), "detection_bad_latlon"),
        (sphere(lon=True), "detection_bad_latlon"),
        (sphere(lat=None), "detection_bad_latlon"),
        (sphere(radius_m=0), "detection_bad_radius"),
        (sphere(radius_m=5000.1), "detection_bad_radius"),
        (sphere(radius_m=[1]), "detection_bad_radius"),
        (cylinder(height_m=None), "detection_bad_height"),
        (cylinder(height_m=-3), "detection_bad_height"),
        (cylinder(height_m=20001), "detection_bad_height"),
        (cylinder(alt_m="ground"), "detection_bad_alt"),
        (sphere(alt_m=None), "detection_bad_alt"),
        (sphere(alt_m=-1001), "detection_bad_alt"),
        (sphere(alt_m=1e6), "detection_bad_alt"),
        (sphere(vel_ned_mps=[1, 2]), "detection_bad_velocity"),
        (sphere(vel_ned_mps=[1, 2, "3"]), "detection_bad_velocity"),
        (sphere(vel_ned_mps=[1, 2, False]), "detection_bad_velocity"),
        (sphere(vel_ned_mps=[300, 300, 0]), "detection_bad_velocity"),  # 424 m/s
        (sphere(vel_ned_mps={"n": 1}), "detection_bad_velocity"),
        (sphere(sigma_m=0), "detection_bad_sigma"),
        (sphere(sigma_m=1001), "detection_bad_sigma"),
        (sphere(sigma_m="1"), "detection_bad_sigma"),
        (sphere(id=""), "detection_bad_id"),
        (sphere(id=True), "detection_bad_id"),
        (sphere(id=1.5), "detection_bad_id"),
        (sphere(id="x" * 65), "detection_bad_id"),
        (sphere(id=10**70), "detection_bad_id"),
        (sphere(id=["a"]), "detection_bad_id"),
    ],
)
def test_detection_level_reasons(det, reason):
    r = parse(message([det, sphere()]))
    assert r.ok and r.kept == 1 and dict(r.drops) == {reason: 1}


@pytest.mark.parametrize("token", ["NaN", "Infinity", "-Infinity", "1e400"])
def test_non_finite_numbers_drop_the_detection(token):
    text = json.dumps(message([sphere(), sphere()])).replace('"radius_m": 20.0', f'"radius_m": {token}', 1)
    r = parse_detections(text.encode(), now_s=NOW)
    assert r.kept == 1 and dict(r.drops) == {"detection_bad_radius": 1}


def test_drop_counters_accumulate():
    c = DropCounters()
    c.record(parse(message([sphere(), sphere(lat=100)])))
    c.record(parse_detections(b"junk"))
    c.record(parse(message()))
    c.count("queue_full", 2)
    snap = c.snapshot()
    assert snap == {
        "messages_ok": 2,
        "messages_dropped": 3,
        "detections_kept": 3,
        "detections_dropped": 1,
        "by_reason": {"detection_bad_latlon": 1, "not_json": 1, "queue_full": 2},
    }
    json.dumps(snap)


def test_parse_result_is_immutable():
    r = parse(message([sphere(lat=100)]))
    with pytest.raises(TypeError):
        r.drops["x"] = 1  # type: ignore[index]


# ---------------------------------------------------------------------------
# Fuzz: 10,340 malformed inputs over six strategies; nothing escapes
# ---------------------------------------------------------------------------

def fuzz(n: int):
    return settings(
        max_examples=n,
        deadline=None,
        suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
        database=None,
    )

json_values = st.recursive(
    st.none()
    | st.booleans()
    | st.integers()
    | st.floats(allow_nan=True, allow_infinity=True)
    | st.text(max_size=20),
    lambda children: st.lists(children, max_size=5) | st.dictionaries(st.text(max_size=10), children, max_size=5),
    max_leaves=8,
)


VALID_BYTES = json.dumps(message([sphere(vel_ned_mps=[1, 2, 3], id=1), cylinder()])).encode()


@fuzz(4000)
@given(st.binary(max_size=512) | st.builds(lambda cut, junk: VALID_BYTES[:cut] + junk, st.integers(0, len(VALID_BYTES)), st.binary(max_size=8)))
def test_fuzz_random_bytes(raw):
    check_invariants(parse_detections(raw, now_s=NOW))


@fuzz(2000)
@given(json_values)
def test_fuzz_random_json_values(value):
    check_invariants(parse_detections(json.dumps(value).encode(), now_s=NOW))


DETECTION_FIELDS = ["kind", "lat", "lon", "alt_m", "radius_m", "height_m", "vel_ned_mps", "sigma_m", "id"]
TOP_FIELDS = ["schema", "stamp", "sensor", "detections"]


@fuzz(2800)
@given(
    n=st.integers(1, 8),
    which=st.integers(0, 7),
    field=st.sampled_from(DETECTION_FIELDS + TOP_FIELDS + ["<delete>", "<replace>"]),
    value=json_values,
    data=st.data(),
)
def test_fuzz_near_valid_one_field_corrupted(n, which, field, value, data):
    dets = [sphere(vel_ned_mps=[1.0, 2.0, 0.0], sigma_m=2.0, id=i) if i % 2 else cylinder(id=f"c{i}") for i in range(n)]
    msg = message(dets)
    target = which % n
    if field in TOP_FIELDS:
        msg[field] = value
    elif field == "<delete>":
        key = data.draw(st.sampled_from(DETECTION_FIELDS))
        dets[target].pop(key, None)
    elif field == "<replace>":
        dets[target] = value
    else:
        dets[target][field] = value
    r = parse_detections(json.dumps(msg).encode(), now_s=NOW)
    check_invariants(r, n_input=len(msg["detections"]) if type(msg["detections"]) is list else None)
    if r.ok and field not in TOP_FIELDS:
        # Only the corrupted detection may be dropped.
        assert r.kept >= n - 1


@fuzz(300)
@given(depth=st.integers(1, 50_000), opener=st.sampled_from(["[", '{"a":']), inside=st.booleans())
def test_fuzz_deep_nesting(depth, opener, inside):
    closer = "]" if opener == "[" else "}"
    nested = opener * depth + "1" + closer * depth
    text = json.dumps(message([sphere()]))[:-1] + ', "extra": ' + nested + "}" if inside else nested
    r = parse_detections(text.encode(), now_s=NOW)
    check_invariants(r)
    if depth > 20:
        assert dict(r.drops) == {"too_large" if len(text) > 256 * 1024 else "too_deep": 1}
    elif inside and depth <= 10:
        assert r.kept == 1


@fuzz(40)
@given(n=st.integers(1001, 100_000), element=st.sampled_from(["0", "{}", "null", '"x"', json.dumps(sphere())]))
def test_fuzz_huge_arrays(n, element):
    text = '{"schema":1,"stamp":%r,"sensor":"s","detections":[%s]}' % (NOW, ",".join([element] * n))
    r = parse_detections(text.encode(), now_s=NOW)
    check_invariants(r)
    expected = "too_large" if len(text) > 256 * 1024 else "too_many_detections"
    assert dict(r.drops) == {expected: 1}


@fuzz(1200)
@given(st.text(max_size=300))
def test_fuzz_random_text(text):
    check_invariants(parse_detections(text.encode("utf-8", "surrogatepass"), now_s=NOW))
