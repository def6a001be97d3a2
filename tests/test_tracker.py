"""sensors.tracker: accuracy, association, lifecycle and classification on seeded synthetic scans."""

from __future__ import annotations

import numpy as np
import pytest
from filterpy.kalman import KalmanFilter

from autonomy.geo import LocalFrame
from sensors.messages import Detection
from sensors.tracker import Tracker, TrackerParams, _cv_batch, _cv_blocks, _cv_matrices, kalman_update_batch

FRAME = LocalFrame(55.7838, 12.5186, 30.0)
RATE_HZ = 10.0
DT = 1.0 / RATE_HZ


def det(kind: str, enu, sigma: float | None = 1.0, radius_m: float = 20.0, height_m=None, vel_enu=None) -> Detection:
    """A detection at an ENU point (cylinders: the point's x, y at ground level)."""
    e, n, u = (float(v) for v in enu)
    lat, lon, alt = FRAME.enu_to_point([e, n, u if kind == "sphere" else 0.0])
    vel = None if vel_enu is None else (float(vel_enu[1]), float(vel_enu[0]), -float(vel_enu[2]))
    if kind == "cylinder":
        return Detection("cylinder", lat, lon, None, radius_m, 60.0 if height_m is None else height_m, vel, sigma)
    return Detection("sphere", lat, lon, alt, radius_m, None, vel, sigma)


def noisy(rng, p, sigma=1.0, dims=3):
    out = np.array(p, float).copy()
    out[:dims] += rng.normal(0.0, sigma, dims)
    return out


# ---------------------------------------------------------------------------
# The batched filter is filterpy's filter
# ---------------------------------------------------------------------------


@pytest.mark.parametrize("m, with_vel", [(3, False), (3, True), (2, False), (2, True)])
def test_batched_step_equals_filterpy(m, with_vel):
    rng = np.random.default_rng(4)
    t = 5
    x = rng.normal(size=(t, 2 * m))
    a = rng.normal(size=(t, 2 * m, 2 * m))
    p = a @ a.transpose(0, 2, 1) + np.eye(2 * m)
    dt = rng.uniform(0.01, 1.0, t)
    q = rng.uniform(0.1, 5.0, t)
    f, qq = _cv_batch(_cv_blocks(m), dt, q)
    k = 2 * m if with_vel else m
    h = np.eye(2 * m)[:k]
    z = rng.normal(size=(t, k))
    r = np.array([np.diag(rng.uniform(0.5, 3.0, k)) for _ in range(t)])
    xp = np.einsum("tij,tj->ti", f, x)
    pp = f @ p @ f.transpose(0, 2, 1) + qq
    xu, pu = kalman_update_batch(xp, pp, z, r, h)
    for i in range(t):
        f1, q1 = _cv_matrices(m, dt[i], q[i])
        assert np.allclose(f1, f[i]) and np.allclose(q1, qq[i])
        kf = KalmanFilter(dim_x=2 * m, dim_z=k)
        kf.x = x[i][:, None].copy()
        kf.P = p[i].copy()
        kf.predict(F=f1, Q=q1)
        kf.update(z[i][:, None], R=r[i], H=h)
        assert np.allclose(kf.x[:, 0], xu[i], atol=1e-10)
        assert np.allclose(kf.P, pu[i], atol=1e-10)


def test_white_acceleration_q_is_the_continuous_model():
    f, q = _cv_matrices(1, 0.5, 2.0)
    assert np.allclose(f, [[1, 0.5], [0, 1]])
    assert np.allclose(q, 2.0 * np.array([[0.5**3 / 3, 0.5**2 / 2], [0.5**2 / 2, 0.5]]))


# ---------------------------------------------------------------------------
# Accuracy
# ---------------------------------------------------------------------------


def fly_straight(seed: int, with_velocity: bool, duration_s: float = 30.0):
    """A 15 m/s sphere climbing gently, seen at 10 Hz with sigma = 1 m; errors after confirmation."""
    rng = np.random.default_rng(seed)
    tracker = Tracker(FRAME)
    p0 = np.array([-250.0, -120.0, 140.0])
    v = np.array([12.0, 9.0, 0.5])  # |v| = 15.0 m/s
    confirmed_at = None
    samples = []
    for k in range(int(duration_s * RATE_HZ)):
        t = 1000.0 + k * DT
        truth = p0 + v * (t - 1000.0)
        vel = noisy(rng, v, 1.0) if with_velocity else None
        tracks = tracker.update(t, [det("sphere", noisy(rng, truth), 1.0, vel_enu=vel)])
        assert len(tracks) <= 2
        conf = [tr for tr in tracks if tr.confirmed]
        if conf:
            confirmed_at = t if confirmed_at is None else confirmed_at
            (tr,) = conf
            samples.append((t - confirmed_at, np.sum((tr.pos_enu_m - truth) ** 2), np.sum((tr.vel_enu_mps - v) ** 2)))
    s = np.array(samples)
    return s, tracker


def rmse(samples, after_s=0.0):
    s = samples[samples[:, 0] >= after_s]
    return float(np.sqrt(s[:, 1].mean())), float(np.sqrt(s[:, 2].mean()))


@pytest.mark.parametrize("seed", range(5))
def test_straight_sphere_rmse_position_only(seed):
    samples, tracker = fly_straight(seed, with_velocity=False)
    assert samples[0, 0] == 0.0 and len(samples) >= 295  # confirmed on the third scan, never lost
    # The first second after confirmation is the velocity estimate's start-up (three 1 m
    # points 0.2 s apart give ~7 m/s per axis); it is excluded from the steady-state RMSE.
    pos, vel = rmse(samples, after_s=1.0)
    assert pos <= 1.0 and vel <= 1.0, (pos, vel)
    assert tracker.counters["tracks_confirmed"] == 1


@pytest.mark.parametrize("seed", range(5))
def test_straight_sphere_rmse_with_detection_velocity(seed):
    samples, _ = fly_straight(seed, with_velocity=True)
    pos, vel = rmse(samples, after_s=0.0)  # every sample from confirmation on
    assert pos <= 1.0 and vel <= 1.0, (pos, vel)


@pytest.mark.parametrize("seed", range(4))
def test_turning_sphere_stays_covered(seed):
    """30-degree bank at 15 m/s (5.7 m/s^2) with no velocity in the detections.

    The adaptive q keeps a confirmed track on the target at every scan.  A
    constant-velocity filter still hands over to a new track now and then
    (about one 30 s run in three); an IMM would remove that.
    """
    rng = np.random.default_rng(seed)
    tracker = Tracker(FRAME)
    w = 5.7 / 15.0
    radius = 15.0 / w
    for k in range(300):
        t = k * DT
        truth = np.array([radius * np.cos(w * t), radius * np.sin(w * t), 150.0])
        tracker.update(t, [det("sphere", noisy(rng, truth))])
        if k > 20:
            conf = tracker.confirmed_tracks()
            assert min(np.linalg.norm(tr.pos_enu_m - truth) for tr in conf) < 6.0, k
    assert tracker.counters["tracks_confirmed"] <= 3


# ---------------------------------------------------------------------------
# Association
# ---------------------------------------------------------------------------


def test_crossing_targets_keep_their_ids():
    rng = np.random.default_rng(3)
    tracker = Tracker(FRAME)
    a0, va = np.array([-150.0, 0.0, 120.0]), np.array([15.0, 0.0, 0.0])
    b0, vb = np.array([0.0, -150.0, 120.0]), np.array([0.0, 15.0, 0.0])  # both at the origin at t = 10 s
    ids = None
    for k in range(200):
        t = k * DT
        pa, pb = a0 + va * t, b0 + vb * t
        dets = [det("sphere", noisy(rng, pa)), det("sphere", noisy(rng, pb))]
        if k % 2:
            dets.reverse()  # order in the message must not matter
        tracks = tracker.update(t, dets)
        conf = {tr.id: tr for tr in tracks if tr.confirmed}
        if k == 50:
            ids = {
                "a": min(conf, key=lambda i: np.linalg.norm(conf[i].pos_enu_m - pa)),
                "b": min(conf, key=lambda i: np.linalg.norm(conf[i].pos_enu_m - pb)),
            }
            assert ids["a"] != ids["b"]
        if ids and k > 50:
            assert np.linalg.norm(conf[ids["a"]].pos_enu_m - pa) < 5.0, k
            assert np.linalg.norm(conf[ids["b"]].pos_enu_m - pb) < 5.0, k
    assert len(tracker.confirmed_tracks()) == 2


def test_sphere_track_never_takes_a_cylinder_detection():
    rng = np.random.default_rng(5)
    tracker = Tracker(FRAME)
    p = np.array([40.0, 60.0, 0.0])  # a hovering sphere right where a building will be reported
    for k in range(10):
        tracker.update(k * DT, [det("sphere", noisy(rng, p), radius_m=10.0)])
    (sph,) = tracker.confirmed_tracks()
    for k in range(10, 16):
        tracks = tracker.update(k * DT, [det("cylinder", noisy(rng, p, dims=2), radius_m=30.0)])
    by_id = {tr.id: tr for tr in tracks}
    assert by_id[sph.id].kind == "sphere" and by_id[sph.id].misses == 6 and by_id[sph.id].hits == sph.hits
    cyl = [tr for tr in tracks if tr.kind == "cylinder"]
    assert len(cyl) == 1 and cyl[0].confirmed and cyl[0].hits == 6 and cyl[0].height_m == 60.0
    assert cyl[0].pos_enu_m[2] == 0.0 and cyl[0].pos_cov[2, 2] == 0.0


def test_clutter_creates_no_confirmed_track():
    """One uniform false detection per scan over a 600 m box for 60 s, alternating kinds."""
    rng = np.random.default_rng(11)
    tracker = Tracker(FRAME)
    for k in range(int(60 * RATE_HZ)):
        p = rng.uniform([-300.0, -300.0, 0.0], [300.0, 300.0, 600.0])
        kind = "sphere" if k % 2 else "cylinder"
        tracks = tracker.update(k * DT, [det(kind, p, 1.0)])
        assert not any(tr.confirmed for tr in tracks), k
        assert len(tracks) <= 5  # tentative tracks die within their 5-scan window
    assert tracker.counters["tracks_created"] == 600 and tracker.counters["tracks_confirmed"] == 0


def test_target_in_clutter_is_tracked_alone():
    rng = np.random.default_rng(12)
    tracker = Tracker(FRAME)
    p0, v = np.array([-200.0, 50.0, 100.0]), np.array([15.0, 0.0, 0.0])
    for k in range(300):
        t = k * DT
        clutter = rng.uniform([-300.0, -300.0, 0.0], [300.0, 300.0, 600.0])
        dets = [det("sphere", noisy(rng, p0 + v * t)), det("sphere", clutter)]
        tracker.update(t, dets)
    (tr,) = tracker.confirmed_tracks()
    assert np.linalg.norm(tr.pos_enu_m - (p0 + v * 299 * DT)) < 3.0


# ---------------------------------------------------------------------------
# Lifecycle
# ---------------------------------------------------------------------------


def test_m_of_n_confirmation():
    p = np.array([0.0, 0.0, 100.0])
    hits_pattern = [1, 0, 1, 0, 1]  # 3 of 5: confirmed on the fifth scan
    tracker = Tracker(FRAME)
    for k, hit in enumerate(hits_pattern):
        tracks = tracker.update(k * DT, [det("sphere", p)] if hit else [])
        assert all(not tr.confirmed for tr in tracks) or k == 4
    assert len(tracker.confirmed_tracks()) == 1

    tracker = Tracker(FRAME)
    for k, hit in enumerate([1, 0, 0, 1, 0]):  # 2 of 5: deleted once 3 of 5 is out of reach
        tracks = tracker.update(k * DT, [det("sphere", p)] if hit else [])
        if k < 4:
            (tr,) = tracks
            assert not tr.confirmed and tr.id == "T1" and tr.hits == (2 if k == 3 else 1)
        else:
            assert tracks == ()
    assert tracker.confirmed_tracks() == () and tracker.counters["tracks_confirmed"] == 0


def test_stale_tracks_are_deleted():
    rng = np.random.default_rng(2)
    tracker = Tracker(FRAME, TrackerParams(max_coast_s=2.05, max_misses=1000))  # off the 0.1 s grid
    p0, v = np.array([0.0, 0.0, 100.0]), np.array([10.0, 0.0, 0.0])
    for k in range(20):
        tracker.update(k * DT, [det("sphere", noisy(rng, p0 + v * k * DT))])
    (tr,) = tracker.confirmed_tracks()
    last = 19 * DT
    for k in range(20, 60):
        t = k * DT
        tracks = tracker.update(t, [])
        if t - last < 2.05:
            (coast,) = tracks
            assert coast.id == tr.id and coast.last_update_s == pytest.approx(last)
            # Coasting: predicted along its velocity, covariance growing.
            assert coast.pos_enu_m[0] == pytest.approx(tr.pos_enu_m[0] + 10.0 * (t - last), abs=1.0)
            assert np.trace(coast.pos_cov) > np.trace(tr.pos_cov)
        else:
            assert tracks == ()
    assert tracker.counters["tracks_deleted"] == 1

    tracker = Tracker(FRAME, TrackerParams(max_misses=5, max_coast_s=100.0))
    for k in range(10):
        tracker.update(k * DT, [det("sphere", p0)])
    for k in range(10, 14):
        assert len(tracker.update(k * DT, [])) == 1
    assert tracker.update(14 * DT, []) == ()


def test_out_of_order_and_duplicate_stamps():
    tracker = Tracker(FRAME)
    p = np.array([10.0, 20.0, 100.0])
    for k in range(5):
        tracker.update(10.0 + k * DT, [det("sphere", p)])
    before = tracker.tracks()
    after = tracker.update(10.0, [det("sphere", p + 50.0)])  # older than the last scan
    assert after == before and tracker.counters["stale_scans"] == 1
    assert tracker.update(float("nan"), [det("sphere", p)]) == before
    assert tracker.counters["bad_stamp_scans"] == 1
    # The same stamp again (a second sensor at the same instant) is processed with dt = 0.
    again = tracker.update(10.4, [det("sphere", p)])
    assert len(again) == 1 and again[0].hits == before[0].hits + 1
    assert again[0].age_s == pytest.approx(0.4)


# ---------------------------------------------------------------------------
# Classification, smoothing, prediction
# ---------------------------------------------------------------------------


@pytest.mark.parametrize("seed", range(8))
def test_static_building_classified_within_one_second(seed):
    rng = np.random.default_rng(seed)
    tracker = Tracker(FRAME)
    centre = np.array([120.0, -80.0, 0.0])
    static_at = None
    for k in range(31):
        t = k * DT
        tracks = tracker.update(t, [det("cylinder", noisy(rng, centre, dims=2), radius_m=25.0)])
        (tr,) = tracks
        if tr.static and static_at is None:
            static_at = t
        if static_at is not None:
            assert tr.static  # hysteresis: it stays static
    assert static_at is not None and static_at <= 1.0 + 1e-9
    assert static_at >= 2 * DT - 1e-9  # not before confirmation: the prior alone says nothing


def test_moving_sphere_is_never_static():
    rng = np.random.default_rng(9)
    tracker = Tracker(FRAME)
    for k in range(100):
        t = k * DT
        tracks = tracker.update(t, [det("sphere", noisy(rng, [0.0, 15.0 * t, 150.0]))])
        assert not any(tr.static for tr in tracks)


def test_static_then_dynamic_with_hysteresis():
    rng = np.random.default_rng(1)
    tracker = Tracker(FRAME)
    p = np.array([0.0, 0.0, 100.0])
    for k in range(100):
        tracks = tracker.update(k * DT, [det("sphere", noisy(rng, p))])
    assert tracks[0].static
    for k in range(100, 200):
        p = p + np.array([12.0, 0.0, 0.0]) * DT
        tracks = tracker.update(k * DT, [det("sphere", noisy(rng, p))])
    conf = tracker.confirmed_tracks()
    assert conf and not any(tr.static for tr in conf)


def test_radius_and_height_are_smoothed():
    rng = np.random.default_rng(6)
    tracker = Tracker(FRAME)
    for k in range(100):
        tracks = tracker.update(
            k * DT, [det("cylinder", [0.0, 0.0, 0.0], radius_m=30.0 + rng.normal(0, 3), height_m=80.0 + rng.normal(0, 4))]
        )
    (tr,) = tracks
    assert tr.radius_m == pytest.approx(30.0, abs=2.0) and tr.height_m == pytest.approx(80.0, abs=3.0)


def test_predict_extrapolates_and_does_not_change_the_track():
    rng = np.random.default_rng(8)
    tracker = Tracker(FRAME)
    p0, v = np.array([0.0, 0.0, 100.0]), np.array([3.0, -4.0, 1.0])
    for k in range(50):
        tracks = tracker.update(k * DT, [det("sphere", noisy(rng, p0 + v * k * DT))])
    (tr,) = tracks
    pos, cov = tracker.predict(tr.id, tr.stamp_s + 2.0)
    assert np.allclose(pos, tr.pos_enu_m + 2.0 * tr.vel_enu_mps)
    assert np.all(np.linalg.eigvalsh(cov - tr.pos_cov) > 0)  # uncertainty grows
    pos0, cov0 = tracker.predict(tr.id, tr.stamp_s)
    assert np.allclose(pos0, tr.pos_enu_m) and np.allclose(cov0, tr.pos_cov)
    assert np.allclose(tracker.tracks()[0].pos_enu_m, tr.pos_enu_m)
    with pytest.raises(KeyError):
        tracker.predict("nope", 0.0)


def test_track_values_are_read_only_and_ned_velocity_is_used():
    tracker = Tracker(FRAME)
    (tr,) = tracker.update(0.0, [det("sphere", [5.0, 6.0, 70.0], vel_enu=[1.0, 2.0, -0.5])])
    assert np.allclose(tr.vel_enu_mps, [1.0, 2.0, -0.5])  # NED (2, 1, 0.5) -> ENU
    assert np.allclose(tr.pos_enu_m, [5.0, 6.0, 70.0], atol=1e-6)
    with pytest.raises(ValueError):
        tr.pos_enu_m[0] = 1.0
    with pytest.raises(AttributeError):
        tr.radius_m = 3.0  # type: ignore[misc]


def test_default_sigma_is_used_when_absent():
    tracker = Tracker(FRAME, TrackerParams(default_sigma_m=4.0))
    (tr,) = tracker.update(0.0, [det("sphere", [0.0, 0.0, 50.0], sigma=None)])
    assert np.allclose(np.diag(tr.pos_cov), 16.0)


@pytest.mark.parametrize(
    "kw",
    [
        {"gate_probability": 1.0},
        {"confirm_hits": 6, "confirm_window": 5},
        {"default_sigma_m": 0.0},
        {"sphere_accel_psd_m2ps3": float("nan")},
        {"static_speed_mps": 4.0, "dynamic_speed_mps": 3.0},
        {"radius_alpha": 0.0},
        {"max_misses": 0},
    ],
)
def test_params_are_validated(kw):
    with pytest.raises(ValueError):
        TrackerParams(**kw)


def test_track_limit_is_enforced_and_counted():
    tracker = Tracker(FRAME, TrackerParams(max_tracks=3))
    tracks = tracker.update(0.0, [det("sphere", [100.0 * i, 0.0, 100.0]) for i in range(5)])
    assert len(tracks) == 3 and tracker.counters["track_limit_drops"] == 2
