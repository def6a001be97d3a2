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
