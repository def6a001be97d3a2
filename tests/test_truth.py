"""sitl.truth: obstacles in time, encounter spawn geometry, the sensor and its messages."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from autonomy.scenario import scenario_from_dict
from sensors.messages import encode_detections, parse_detections
from sitl.truth import MIN_TRACK_SPEED_MPS, TruthWorld, encounter_spawn
from tests.tomlw import scenario_dict

DTU = scenario_from_dict(scenario_dict("dtu-paper"))


def _with_obstacles(obstacles, **overrides):
    d = scenario_dict("dtu-paper")
    d["obstacle"] = obstacles
    return scenario_from_dict(d, overrides=overrides)


def _latlon_path(enu_points):
    """ENU points [m] -> scenario path [[lat, lon, alt_m], ...] in the dtu-paper frame."""
    p = np.asarray(enu_points, float)
    lat, lon, alt = DTU.frame.to_geodetic(p[:, 0], p[:, 1], p[:, 2])
    return [[float(a), float(b), float(c)] for a, b, c in zip(lat, lon, alt)]


def _enu_of(det, frame):
    alt = det.alt_m if det.alt_m is not None else 0.0
    return frame.point_to_enu(det.lat_deg, det.lon_deg, alt)


# -- cylinders -----------------------------------------------------------------


def test_pop_up_cylinder_does_not_exist_before_appears_at():
    tw = TruthWorld(DTU, seed=0)
    assert tw.obstacles_at(59.9).count == 4
    assert "cylinder-4" not in tw.ids_at(59.9)
    assert tw.obstacles_at(60.0).count == 5
    assert tw.ids_at(60.0)[-1] == "cylinder-4"
    # Separation from a point beside the pop-up building changes when it appears.
    c = DTU.obstacles[4].center_enu_m
    p = np.array([c[0] + 40.0, c[1], 100.0])
    before, _ = tw.separation_m(59.0, p)
    after, ident = tw.separation_m(61.0, p)
    assert ident == "cylinder-4"
    assert after == pytest.approx(40.0 - 32.0, abs=1e-6)
    assert before > 100.0


def test_separation_is_signed_and_names_the_obstacle():
    tw = TruthWorld(DTU, seed=0)
    c = DTU.obstacles[1].center_enu_m
    inside, ident = tw.separation_m(0.0, [c[0] + 10.0, c[1], 50.0])
    assert ident == "cylinder-1" and inside == pytest.approx(-25.0, abs=1e-6)
    empty = TruthWorld(_with_obstacles([]), seed=0)
    assert empty.separation_m(0.0, [0, 0, 0]) == (math.inf, None)
    assert empty.separation_by_kind_m(0.0, [0, 0, 0]) == (math.inf, math.inf)


def test_separation_by_kind_splits_buildings_from_aircraft():
    """The head-on sphere of dtu-paper spawned next to the UAV: the aircraft distance is the
    sphere's, the buildings' the nearest cylinder's, and their minimum is separation_m's."""
    tw = TruthWorld(DTU, seed=0)
    rng = np.random.default_rng(3)
    uav = np.array([0.0, 0.0, 180.0])
    tw.advance(150.0, uav, np.array([0.0, 30.0, 0.0]))  # spawns the encounter 105 m ahead
    for _ in range(50):
        p = uav + rng.uniform([-300, -300, -50], [300, 300, 50])
        b, a = tw.separation_by_kind_m(150.0, p)
        d, ident = tw.separation_m(150.0, p)
        assert min(b, a) == d
        assert (b <= a) == ident.startswith("cylinder")
        cyl = [o for o in DTU.obstacles if o.kind == "cylinder"]  # all exist at 150 s, all tall
        assert b == pytest.approx(min(np.hypot(*(p[:2] - o.center_enu_m)) - o.radius_m for o in cyl), abs=1e-9)


# -- the sensor ------------------------------------------------------------------


def test_sensor_at_home_sees_exactly_the_two_buildings_within_range():
    tw = TruthWorld(DTU, seed=3)
    d_each = tw.obstacles_at(0.0).signed_distance_each_m(np.zeros(3))
    expected = {tw.ids_at(0.0)[k] for k in np.nonzero(d_each <= 300.0)[0]}
    assert expected == {"cylinder-0", "cylinder-1"}
    for t in (0.0, 10.0, 59.9):
        msg = tw.sense(t, np.zeros(3))
        assert {d.id for d in msg.detections} == expected
        assert all(d.kind == "cylinder" and d.height_m == 400.0 and d.sigma_m == 1.0 for d in msg.detections)
    # The pop-up building is 181 m from home: seen once it exists.
    assert {d.id for d in tw.sense(60.0, np.zeros(3)).detections} == expected | {"cylinder-4"}


def test_range_limit_is_to_the_surface():
    sc = _with_obstacles(
        [{"kind": "cylinder", "lat": DTU.home_lat_deg, "lon": DTU.home_lon_deg, "radius_m": 20.0, "height_m": 50.0}],
        **{"sensor.position_sigma_m": 0.0},
    )
    tw = TruthWorld(sc, seed=0)
    c = sc.obstacles[0].center_enu_m
    assert len(tw.sense(0.0, [c[0] + 20.0 + 299.0, c[1], 10.0]).detections) == 1
    assert len(tw.sense(0.0, [c[0] + 20.0 + 301.0, c[1], 10.0]).detections) == 0
    # Above the roof the distance is 3D: 299 m over the top is in range, 301 m is not.
    assert len(tw.sense(0.0, [c[0], c[1], 50.0 + 299.0]).detections) == 1
    assert len(tw.sense(0.0, [c[0], c[1], 50.0 + 301.0]).detections) == 0
    # sigma 0: exact centre and no sigma field.
    det = tw.sense(0.0, [c[0] + 100.0, c[1], 10.0]).detections[0]
    assert det.sigma_m is None
    np.testing.assert_allclose(_enu_of(det, sc.frame)[:2], c, atol=1e-6)


def test_noise_statistics_are_gaussian_with_the_scenario_sigma_and_seeded():
    sigma = 2.0
    sc = _with_obstacles(
        [
            {"kind": "cylinder", "lat": DTU.home_lat_deg, "lon": DTU.home_lon_deg, "radius_m": 20.0, "height_m": 50.0},
            {"kind": "sphere", "radius_m": 5.0, "speed_mps": 0.001, "path": _latlon_path([[50, 50, 100], [50, 51, 100]])},
        ],
        **{"sensor.position_sigma_m": sigma},
    )
    n = 2000
    tw = TruthWorld(sc, seed=42, velocity_sigma_mps=0.5)
    cyl_err, sph_err, vel_err = [], [], []
    sph_truth = tw.sphere_states(0.0)
    for k in range(n):
        msg = tw.sense(0.0, [0.0, 0.0, 100.0])
        cyl, sph = msg.detections
        cyl_err.append(_enu_of(cyl, sc.frame)[:2] - sc.obstacles[0].center_enu_m)
        sph_err.append(_enu_of(sph, sc.frame) - sph_truth.pos_enu_m[0])
        vn, ve, vd = sph.vel_ned_mps
        vel_err.append(np.array([ve, vn, -vd]) - sph_truth.vel_enu_mps[0])
    for err, s in ((np.array(cyl_err), sigma), (np.array(sph_err), sigma), (np.array(vel_err), 0.5)):
        # Mean within 4 standard errors of 0; standard deviation within 6 % (~4 standard errors).
        assert np.all(np.abs(err.mean(axis=0)) < 4 * s / math.sqrt(n))
        np.testing.assert_allclose(err.std(axis=0, ddof=1), s, rtol=0.06)
    # Same seed, same calls: identical messages; another seed: different.
    a = [TruthWorld(sc, seed=7).sense(0.0, [0, 0, 100]) for _ in range(2)]
    b = TruthWorld(sc, seed=8).sense(0.0, [0, 0, 100])
    assert a[0] == a[1] and a[0] != b


def test_messages_round_trip_through_the_parser():
    tw = TruthWorld(DTU, seed=5)
    tw.advance(150.0, [0.0, 0.0, 180.0], [30.0, 0.0, 0.0])
    msg = tw.sense(151.0, [30.0, 0.0, 180.0], stamp_s=1.7e9)
    kinds = sorted(d.kind for d in msg.detections)
    assert kinds == ["cylinder", "cylinder", "cylinder", "sphere"]  # two near home, the pop-up, the encounter
    res = parse_detections(encode_detections(msg), now_s=1.7e9)
    assert res.ok and not res.drops
    assert res.message == msg
    # The default stamp is the fixed epoch + mission time, always a valid stamp.
    assert parse_detections(encode_detections(tw.sense(0.0, [0, 0, 0]))).ok


# -- spheres on paths ---------------------------------------------------------------


def _square(side_m=200.0, z=120.0):
    return [[0, 0, z], [side_m, 0, z], [side_m, side_m, z], [0, side_m, z]]


def test_loop_path_closes_back_to_the_start_and_repeats_continuously():
    speed = 20.0
    sc = _with_obstacles(
        [{"kind": "sphere", "radius_m": 10.0, "speed_mps": speed, "path": _latlon_path(_square()), "loop": True, "start_s": 5.0}]
    )
    tw = TruthWorld(sc, seed=0)
    start = sc.obstacles[0].path_enu_m[0]
    assert tw.sphere_states(4.9).ids == ()  # not yet in the area
    perimeter = 800.0  # closed square: the fourth side flies back to the start
    for lap in (1, 2, 3):
        s = tw.sphere_states(5.0 + lap * perimeter / speed)
        np.testing.assert_allclose(s.pos_enu_m[0], start, atol=0.05)
    # Continuous: consecutive positions 0.1 s apart are at most speed * 0.1 apart, velocity has |v| = speed.
    ts = np.arange(5.0, 5.0 + 2 * perimeter / speed, 0.1)
    pos = np.array([tw.sphere_states(t).pos_enu_m[0] for t in ts])
    step = np.linalg.norm(np.diff(pos, axis=0), axis=1)
    assert step.max() <= speed * 0.1 + 1e-3
    vel = tw.sphere_states(5.0 + 35.0).vel_enu_mps[0]  # 700 m along: on the closing side, heading south
    np.testing.assert_allclose(vel, [0.0, -speed, 0.0], atol=0.05)


def test_open_path_despawns_at_the_end():
    speed = 10.0
    sc = _with_obstacles(
        [{"kind": "sphere", "radius_m": 10.0, "speed_mps": speed, "path": _latlon_path([[0, 0, 100], [100, 0, 100]])}]
    )
    tw = TruthWorld(sc, seed=0)
    mid = tw.sphere_states(5.0)
    np.testing.assert_allclose(mid.pos_enu_m[0], [50.0, 0.0, 100.0], atol=0.05)
    np.testing.assert_allclose(mid.vel_enu_mps[0], [speed, 0.0, 0.0], atol=0.01)
    assert tw.sphere_states(9.99).ids == ("sphere-0",)
    assert tw.sphere_states(10.1).ids == ()
    assert tw.obstacles_at(10.1).count == 0


# -- encounters -------------------------------------------------------------------


@settings(max_examples=300, deadline=None)
@given(
    x=st.floats(-500, 500), y=st.floats(-500, 500), z=st.floats(50, 300),
    course=st.floats(-math.pi, math.pi), ground=st.floats(MIN_TRACK_SPEED_MPS + 0.1, 60), climb=st.floats(-5, 5),
    rng=st.floats(20, 2000), bearing=st.floats(-360, 360), speed=st.floats(1, 80),
)
def test_encounter_spawn_geometry(x, y, z, course, ground, climb, rng, bearing, speed):
    uav = np.array([x, y, z])
    vel = np.array([ground * math.cos(course), ground * math.sin(course), climb])
    pos, v, track = encounter_spawn(uav, vel, rng, bearing, speed)
    rel = pos - uav
    assert rel[2] == pytest.approx(0.0, abs=1e-9)  # at the UAV's altitude
    assert np.linalg.norm(rel) == pytest.approx(rng, rel=1e-9)
    # Bearing clockwise from the track: angle from the track to the spawn direction, clockwise.
    cw = math.degrees(math.atan2(rel[0] * vel[1] - rel[1] * vel[0], rel[0] * vel[0] + rel[1] * vel[1]))
    assert math.remainder(cw - bearing, 360.0) == pytest.approx(0.0, abs=1e-6)
    # Head-on: velocity straight at the UAV's position at spawn, at speed_mps.
    assert np.linalg.norm(v) == pytest.approx(speed, rel=1e-9)
    np.testing.assert_allclose(np.cross(v, -rel), 0.0, atol=1e-6 * rng * speed)
    assert np.dot(v, -rel) > 0
    assert track == pytest.approx(course, abs=1e-9)


def test_encounter_with_a_slow_uav_uses_north():
    pos, _, track = encounter_spawn([0, 0, 100], [0.1, 0.0, 0.0], 100.0, 90.0, 10.0)
    assert track == pytest.approx(math.pi / 2)
    np.testing.assert_allclose(pos, [100.0, 0.0, 100.0], atol=1e-9)  # 90 deg right of north = east


def test_encounter_spawns_once_at_at_s_and_flies_head_on():
    tw = TruthWorld(DTU, seed=0)  # encounter: at 150 s, 105 m dead ahead, 15 m/s
    uav, vel = np.array([10.0, 20.0, 180.0]), np.array([0.0, -30.0, 0.0])  # flying south
    assert tw.advance(149.9, uav, vel) == ()
    assert tw.sphere_states(149.9).ids == ()
    assert tw.advance(150.0, uav, vel) == ("sphere-5",)
    assert tw.advance(150.5, uav + [0, -15, 0], vel) == ()  # spawns once
    s = tw.sphere_states(150.0)
    np.testing.assert_allclose(s.pos_enu_m[0], uav + [0.0, -105.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(s.vel_enu_mps[0], [0.0, 15.0, 0.0], atol=1e-9)
    # Against a UAV held still at the spawn point, separation shrinks at 15 m/s to contact.
    for dt in (0.0, 2.0, 4.0):
        d, ident = tw.separation_m(150.0 + dt, uav)
        assert ident == "sphere-5" and d == pytest.approx(105.0 - 15.0 * dt - 30.0, abs=1e-6)
    with pytest.raises(ValueError):
        tw.advance(100.0, uav, vel)


def test_an_adopted_encounter_spawn_is_the_one_judged_and_never_spawned_again():
    """The runner judges a whole-stack flight against the feed's spawn (sitl.feed.TruthLog): the
    same scenario spawned from its own sample of the UAV would put the sphere elsewhere."""
    feed = TruthWorld(DTU, seed=0)
    uav, vel = np.array([10.0, 20.0, 180.0]), np.array([0.0, -30.0, 0.0])
    feed.advance(150.03, uav, vel)
    (spawn,) = feed.spawns.values()
    judge = TruthWorld(DTU, seed=0)
    judge.adopt_spawn("sphere-5", spawn)
    # The judge's own sample comes 0.1 s later, turning: it must not spawn again from there.
    assert judge.advance(150.13, uav + [0.3, -3.0, 0.0], np.array([5.0, -29.5, 0.0])) == ()
    for t in (150.5, 152.0):
        np.testing.assert_array_equal(judge.sphere_states(t).pos_enu_m, feed.sphere_states(t).pos_enu_m)
        assert judge.separation_m(t, uav) == feed.separation_m(t, uav)
    with pytest.raises(ValueError, match="no encounter sphere 'cylinder-0'"):
        judge.adopt_spawn("cylinder-0", spawn)
