"""Speed rewrites inside Autonomy.step give the numbers of the code they replaced, bit for bit."""

import numpy as np

from autonomy.local import MovingObstacle, _sigma_h_m


def test_batched_sigma_equals_the_per_obstacle_sigma():
    rng = np.random.default_rng(7)
    t = np.concatenate([[-0.5, 0.0], np.sort(rng.uniform(0.0, 25.0, 240))])
    for n in (1, 3, 20):
        moving = []
        for k in range(n):
            a = rng.normal(size=(3, 3)) * rng.uniform(0.0, 3.0)
            cov = a @ a.T if k % 4 else np.zeros((3, 3))  # some tracks without a covariance
            if k % 5 == 1:
                cov[0, 1] += 0.3  # not quite symmetric, as a filter's covariance can be
            moving.append(MovingObstacle(rng.normal(size=3), rng.normal(size=3), 10.0, cov, k))
        want = np.stack([m.sigma_h_m(t) for m in moving], axis=1)
        assert np.array_equal(_sigma_h_m(moving, t), want)


def _plain_conflicts(t, pts, idx, static, moving, buffer_m, ids):
    """conflicts_on_track as it was before far obstacles were left out (the plain form)."""
    from autonomy.local import K_SIGMA, _collect

    out = []
    if static.count and len(t):
        d = static.signed_distance_each_m(pts)
        _collect(out, d, d, buffer_m, t, pts, idx, list(ids), "static")
    if moving and len(t):
        pos = np.array([m.pos_m for m in moving], float)
        vel = np.array([m.vel_mps for m in moving], float)
        rad = np.array([m.radius_m for m in moving], float)
        sig = np.stack([m.sigma_h_m(t) for m in moving], axis=1)
        centres = pos[None] + t[:, None, None] * vel[None]
        d = np.linalg.norm(pts[:, None, :] - centres, axis=-1) - rad
        _collect(out, d - K_SIGMA * sig, d, buffer_m, t, pts, idx, [m.id for m in moving], "dynamic")
    return tuple(sorted(out, key=lambda c: c.t_s))


def test_conflicts_with_far_obstacles_left_out_equal_the_plain_form():
    from autonomy.local import conflicts_on_track
    from autonomy.world import ObstacleSet

    rng = np.random.default_rng(11)
    for case in range(200):
        n = int(rng.integers(2, 250))
        t = np.arange(n) * 0.1
        heading = rng.uniform(-np.pi, np.pi)
        turn = rng.uniform(-0.3, 0.3)
        psi = heading + turn * t
        step = 30.0 * 0.1 * np.column_stack([np.cos(psi), np.sin(psi), rng.uniform(-0.1, 0.1, n)])
        pts = np.cumsum(step, axis=0) + np.array([0.0, 0.0, 150.0])
        idx = (np.arange(n) // 40).astype(int)
        spread = float(rng.choice([100.0, 400.0, 1500.0]))
        nc, ns = int(rng.integers(0, 12)), int(rng.integers(0, 3))
        static = ObstacleSet(rng.uniform(-spread, spread, (nc, 2)), rng.uniform(5.0, 60.0, nc),
                             rng.uniform(50.0, 400.0, nc), rng.uniform(-spread, spread, (ns, 3)) + [0, 0, 150],
                             rng.uniform(5.0, 40.0, ns))
        ids = [f"s{k}" for k in range(nc + ns)]
        moving = []
        for k in range(int(rng.integers(0, 12))):
            a = rng.normal(size=(3, 3)) * rng.uniform(0.0, 4.0)
            moving.append(MovingObstacle(rng.uniform(-spread, spread, 3) + [0, 0, 150], rng.normal(0, 12, 3),
                                         float(rng.uniform(5.0, 30.0)), a @ a.T if k % 3 else np.zeros((3, 3)), f"m{k}"))
        buf = float(rng.uniform(0.0, 20.0))
        got = conflicts_on_track(t, pts, idx, static, moving, buf, static_ids=ids)
        want = _plain_conflicts(t, pts, idx, static, moving, buf, ids)
        assert len(got) == len(want), case
        for g, w in zip(got, want):
            assert g.obstacle_id == w.obstacle_id and g.kind == w.kind and g.path_index == w.path_index
            assert (g.t_s, g.t_closest_s, g.miss_distance_m) == (w.t_s, w.t_closest_s, w.miss_distance_m)
            assert np.array_equal(g.point_m, w.point_m)
