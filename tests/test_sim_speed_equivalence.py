"""The simulator's optimised geometry gives the numbers the plain forms gave, to the bit.

* ``cylinder_signed_distance_m`` (scalar path for one point, split components
  for arrays) against the plain array form it replaced, on random cylinders
  and points (on the ground, at roof height, exactly on axes and walls,
  signed zeros, NaN);
* ``CoverageRaster.sweep`` / ``sweep_track`` (only unseen cells evaluated,
  scalar window bounds) against the plain meshgrid form it replaced;
* ``TruthWorld`` (memoised cylinders and spheres, scalar sphere distances, no
  draws for an empty scan) against a frozen record of the sensor and
  separation answers of the TruthWorld at commit 83d30d5, before the speed
  work (``tests/data/truth_reference.npz``: a SHA-256 digest per query).
  Regenerate only on purpose, from that commit's code:
  ``python -m tests.test_sim_speed_equivalence --record``.
"""

from __future__ import annotations

import hashlib
import math
import sys
from pathlib import Path

import numpy as np

from autonomy.coverage import CoverageRaster
from autonomy.scenario import builtin_scenario_path, load_scenario
from autonomy.world import cylinder_signed_distance_m

DATA = Path(__file__).resolve().parent / "data" / "truth_reference.npz"


def _plain_cylinder_sd(points, xy_m, radius_m, height_m):
    """The form before the speed work (autonomy/world.py at 83d30d5)."""
    p = np.asarray(points, float)[..., None, :]
    radial = np.linalg.norm(p[..., :2] - xy_m, axis=-1) - radius_m
    z = p[..., 2]
    axial = np.maximum(z - height_m, -z)
    outside = np.hypot(np.maximum(radial, 0.0), np.maximum(axial, 0.0))
    inside = np.minimum(np.maximum(radial, axial), 0.0)
    return outside + inside


def _same(a, b) -> bool:
    a, b = np.asarray(a), np.asarray(b)
    return a.shape == b.shape and np.array_equal(a, b, equal_nan=True) and np.array_equal(np.signbit(a), np.signbit(b))


def test_cylinder_signed_distance_is_the_plain_form():
    rng = np.random.default_rng(1)
    for trial in range(3000):
        c = int(rng.integers(0, 7))
        xy = rng.uniform(-100, 100, (c, 2))
        r = rng.uniform(1, 40, c)
        h = rng.uniform(5, 80, c)
        if c and trial % 5 == 0:
            xy, r, h = np.round(xy), np.round(r), np.round(h)
        shape = [(3,), (1, 3), (50, 3), (4, 6, 3)][trial % 4]
        p = rng.uniform(-150, 150, shape)
        p[..., 2] = rng.uniform(-5, 100, shape[:-1])
        if trial % 3 == 0:
            p[..., 2] = 0.0
        if trial % 7 == 0 and c:
            p[..., 2] = h[0]
        if trial % 11 == 0 and c:
            p = np.round(p)
        if trial % 17 == 0 and c:  # on the axis, on the wall
            p[..., :2] = xy[0] + (trial % 2) * np.array([r[0], 0.0])
        if trial % 13 == 0:
            p = -0.0 * p
        assert _same(cylinder_signed_distance_m(p, xy, r, h), _plain_cylinder_sd(p, xy, r, h)), trial
    one = np.array([math.nan, 0.0, 0.0])
    assert _same(cylinder_signed_distance_m(one, np.zeros((1, 2)), np.ones(1), np.ones(1)),
                 _plain_cylinder_sd(one, np.zeros((1, 2)), np.ones(1), np.ones(1)))


def _plain_sweep(raster: CoverageRaster, p0_xy, p1_xy, radius0_m: float, radius1_m: float) -> None:
    """CoverageRaster.sweep before the speed work (autonomy/coverage.py at 83d30d5)."""
    self = raster
    p0 = np.asarray(p0_xy, float)[:2]
    p1 = np.asarray(p1_xy, float)[:2]
    r_max = max(radius0_m, radius1_m)
    if r_max <= 0:
        return
    lo = np.minimum(p0, p1) - r_max
    hi = np.maximum(p0, p1) + r_max
    i0 = np.clip(np.floor((lo - self.origin_xy_m) / self.resolution_m).astype(int), 0, np.array(self.inside.shape) - 1)
    i1 = np.clip(np.ceil((hi - self.origin_xy_m) / self.resolution_m).astype(int) + 1, 0, np.array(self.inside.shape))
    if np.any(i1 <= i0):
        return
    xs = self.origin_xy_m[0] + self.resolution_m * np.arange(i0[0], i1[0])
    ys = self.origin_xy_m[1] + self.resolution_m * np.arange(i0[1], i1[1])
    gx, gy = np.meshgrid(xs, ys, indexing="ij")
    d = p1 - p0
    L2 = float(d @ d)
    if L2 < 1e-12:
        t = np.zeros_like(gx)
    else:
        t = np.clip(((gx - p0[0]) * d[0] + (gy - p0[1]) * d[1]) / L2, 0.0, 1.0)
    cx = p0[0] + t * d[0]
    cy = p0[1] + t * d[1]
    dist2 = (gx - cx) ** 2 + (gy - cy) ** 2
    r_min = min(radius0_m, radius1_m)
    hit = dist2 <= r_min * r_min
    hit |= (gx - p0[0]) ** 2 + (gy - p0[1]) ** 2 <= radius0_m * radius0_m
    hit |= (gx - p1[0]) ** 2 + (gy - p1[1]) ** 2 <= radius1_m * radius1_m
    self.seen[i0[0]:i1[0], i0[1]:i1[1]] |= hit


def test_coverage_sweep_is_the_plain_form():
    rng = np.random.default_rng(2)
    for name in ("dtu-paper", "wide-834x577"):
        s = load_scenario(builtin_scenario_path(name))
        lo = s.fence.polygon_enu_m.min(axis=0)
        hi = s.fence.polygon_enu_m.max(axis=0)
        for trial in range(6):
            n = 150
            # A wandering track at 3 m steps (the recorder's spacing), climbing and descending,
            # with repeated samples, a jump far outside the raster and on to the ground.
            steps = rng.normal(0.0, 1.0, (n, 2))
            steps = 3.0 * steps / np.linalg.norm(steps, axis=1, keepdims=True)
            xy = rng.uniform(lo, hi) + np.cumsum(steps, axis=0)
            z = np.clip(40.0 + np.cumsum(rng.normal(0, 2.0, n)), 0.0, None)
            track = np.column_stack([xy, z])
            track[10:13] = track[10]
            track[40] = (hi[0] + 500.0, hi[1] + 500.0, 50.0)
            if trial % 2:
                track[60:70, 2] = 0.0
            ref = CoverageRaster.for_fence(s.fence)
            r = s.camera.footprint_radius_m(track[:, 2])
            for k in range(n - 1):
                _plain_sweep(ref, track[k], track[k + 1], float(r[k]), float(r[k + 1]))
            new = CoverageRaster.for_fence(s.fence)
            new.sweep_track(track, s.camera)
            assert np.array_equal(new.seen, ref.seen), (name, trial)
            one = CoverageRaster.for_fence(s.fence, 2.5)
            one_ref = CoverageRaster.for_fence(s.fence, 2.5)
            for k in range(0, n - 1, 7):
                one.sweep(track[k], track[k + 1], float(r[k]) * 0.3, float(r[k + 1]))
                _plain_sweep(one_ref, track[k], track[k + 1], float(r[k]) * 0.3, float(r[k + 1]))
            assert np.array_equal(one.seen, one_ref.seen), (name, trial)


def _truth_digests() -> np.ndarray:
    """Sensor scans and separations of TruthWorld along a synthetic flight over each built-in scenario
    (plus a copy with late buildings and encounter aircraft), one SHA-256 per query."""
    import dataclasses

    from autonomy.scenario import Cylinder, Encounter, Sphere
    from sitl.truth import TruthWorld

    out = []
    for name in ("dtu-paper", "wide-834x577"):
        s = load_scenario(builtin_scenario_path(name))
        extra = (
            Cylinder(np.array([30.0, 40.0]), 12.0, 35.0, known=False, appears_at_s=20.0, name="late"),
            Sphere(8.0, 20.0, encounter=Encounter(at_s=15.0, range_m=250.0, bearing_deg=10.0), name="enc"),
            Sphere(6.0, 15.0, path_enu_m=np.array([[-100.0, -50.0, 40.0], [120.0, 30.0, 45.0], [0.0, 150.0, 50.0]]),
                   loop=True, start_s=5.0, name="loop"),
        )
        variants = (s, dataclasses.replace(s, obstacles=tuple(s.obstacles) + extra))
        for v, sc in enumerate(variants):
            truth = TruthWorld(sc, seed=3 + v)
            c = sc.fence.polygon_enu_m.mean(axis=0)
            for k in range(600):
                t = 0.1 * k
                ang = 0.02 * k
                pos = np.array([c[0] + 150.0 * math.cos(ang), c[1] + 150.0 * math.sin(ang), min(5.0 + k, 45.0)])
                vel = np.array([-3.0 * math.sin(ang), 3.0 * math.cos(ang), 0.0]) * 10.0
                if 100 <= k < 150:
                    pos = pos + 5000.0  # out of range of everything: empty scans, then the draws go on
                truth.advance(t, pos, vel)
                h = hashlib.sha256()
                msg = truth.sense(t, pos)
                h.update(repr((msg.stamp_s, msg.detections)).encode())
                sep, ident = truth.separation_m(t, pos)
                h.update(repr((sep, ident)).encode())
                sph = truth.sphere_states(t)
                h.update(repr(sph.ids).encode() + np.ascontiguousarray(sph.pos_enu_m).tobytes())
                out.append(np.frombuffer(h.digest(), np.uint8))
    return np.array(out)


def _record() -> None:
    np.savez_compressed(DATA, digests=_truth_digests())
    print(f"recorded -> {DATA}")


def test_truth_world_is_bit_identical_to_the_reference():
    ref = np.load(DATA)["digests"]
    got = _truth_digests()
    assert got.shape == ref.shape
    bad = np.flatnonzero((got != ref).any(axis=1))
    assert bad.size == 0, f"{bad.size} queries differ, first at {bad[0]}"


if __name__ == "__main__" and "--record" in sys.argv:
    _record()
