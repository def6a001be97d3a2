"""The optimised dodge planners reproduce the reference outputs recorded from the unoptimised code.

tests/data/dodge_reference.npz was written by ``python tests/test_local_speed_equivalence.py --record``
with autonomy/local.py as of the commit before the speed-up (issue 3, "bench dodge").  Each case is a
seeded encounter: dynamic dodges (benchmark-like encounters, with and without a world of buildings
and a fence band, both ``prefer_side`` values, covariance, static spheres through ``dodge``) and
static dodges (lone buildings, clusters that force a merge, start or target inside the buffer, a low
ceiling).  The outcome (kind, side, delta, length, dodge points, or the InfeasibleDodgeError message)
must match: points to 1e-9 m, angles and lengths to 1e-9.  Also a few direct calls of
turn_then_straight_m.
"""

from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np
import pytest

from autonomy.errors import InfeasibleDodgeError
from autonomy.local import Conflict, MovingObstacle, dodge, plan_dynamic_dodge, plan_static_dodge, turn_then_straight_m
from autonomy.scenario import Cylinder, Fence, builtin_scenario_path, load_scenario
from autonomy.world import ObstacleSet, World

DATA = Path(__file__).parent / "data" / "dodge_reference.npz"
UAV = load_scenario(builtin_scenario_path("dtu-paper")).uav
START = np.array([0.0, 0.0, 180.0])
BIG = 5000.0
N_DYN, N_STA, N_TTS = 120, 100, 6


def _fence(lo, hi):
    return Fence(np.array([[-BIG, -BIG], [BIG, -BIG], [BIG, BIG], [-BIG, BIG]]), (), lo, hi)


def _dynamic_cases():
    rng = np.random.default_rng(20240603)
    for i in range(N_DYN):
        heading = math.pi / 2 + rng.uniform(-0.3, 0.3)
        target = np.array([rng.uniform(-100, 100), rng.uniform(400, 800), 180.0 + rng.uniform(-20, 20)])
        meet = rng.uniform(60, 160)
        speed = rng.uniform(0.0, 25.0)
        course = rng.uniform(-math.pi, math.pi)
        vel = speed * np.array([math.cos(course), math.sin(course), rng.uniform(-1.0, 1.0) * (i % 3 == 0)])
        pos = np.array([0.0, meet, 180.0 + rng.uniform(-10, 10)]) - vel * meet / 30.0
        if i % 10 == 9:  # already inside / right on top of the aircraft: infeasible or degenerate
            pos = START + np.array([rng.uniform(-5, 5), rng.uniform(5, 20), 0.0])
        radius = rng.uniform(10.0, 35.0)
        cov = np.eye(3) * (rng.uniform(0.0, 30.0) if i % 4 else 1.0)
        prefer = (None, -1, 1)[i % 3]
        world = None
        if i % 2:  # a fence band and a few buildings (checked on the polyline)
            cyls = [Cylinder(np.array([rng.uniform(-250, 250), rng.uniform(0, 700)]), rng.uniform(10, 40),
                             rng.uniform(100, 400)) for _ in range(int(rng.integers(0, 4)))]
            lo, hi = (60.0, 300.0) if i % 5 else (170.0, 195.0)
            world = World(_fence(lo, hi), ObstacleSet.from_obstacles(cyls))
        horizon = (20.0, 20.0, 12.0, 30.0)[i % 4]
        vspeed = (30.0, 30.0, 22.0)[i % 3]
        yield dict(heading=heading, target=target, pos=pos, vel=vel, radius=radius, cov=cov,
                   prefer=prefer, world=world, horizon=horizon, speed=vspeed, sphere=(i % 15 == 7))


def _static_cases():
    rng = np.random.default_rng(777)
    for i in range(N_STA):
        heading = math.pi / 2 + rng.uniform(-0.5, 0.5)
        target = np.array([rng.uniform(-120, 120), rng.uniform(400, 800), rng.uniform(150, 210)])
        r_obst = rng.uniform(5.0, 60.0)
        centre = np.array([rng.uniform(-60, 60), rng.uniform(150, 350)])
        height = (400.0, 400.0, rng.uniform(120.0, 190.0))[i % 3]
        if i % 17 == 5:  # target inside the buffer
            centre = target[:2] + rng.uniform(-5, 5, 2)
        if i % 19 == 11:  # start inside the buffer
            centre = START[:2] + np.array([rng.uniform(-5, 5), rng.uniform(5, 10)])
        cyl = Cylinder(centre, r_obst, height)
        world = None
        if i % 2:
            others = []
            for _ in range(int(rng.integers(0, 4))):
                # Neighbours close to the main building, so that yaw candidates run into them (merge).
                ang = rng.uniform(0, 2 * math.pi)
                dist = r_obst + rng.uniform(10, 120)
                others.append(Cylinder(centre + dist * np.array([math.cos(ang), math.sin(ang)]),
                                       rng.uniform(5, 40), rng.uniform(100, 400)))
            hi = 300.0 if i % 7 else 200.0
            world = World(_fence(60.0, hi), ObstacleSet.from_obstacles([cyl, *others]))
        d_buff = (3.0, 5.0, 13.0, 28.0)[i % 4]
        yield dict(heading=heading, target=target, cyl=cyl, world=world, d_buff=d_buff)


def _tts_cases():
    rng = np.random.default_rng(5)
    for i in range(N_TTS):
        n = int(rng.integers(1, 40))
        psi0 = rng.uniform(-math.pi, math.pi)
        psi_c = psi0 + rng.uniform(-math.pi, math.pi, n)
        gam = np.full(n, rng.uniform(-0.2, 0.2)) if i % 2 else rng.uniform(-0.2, 0.2, n)
        t = np.sort(rng.uniform(0, 20, int(rng.integers(2, 60))))
        band = (-math.inf, math.inf) if i % 3 == 0 else (170.0, 190.0)
        yield dict(p0=rng.uniform(-100, 100, 3) + [0, 0, 180], psi0=psi0, psi_c=psi_c, gamma=gam, t=t, band=band)


def run_dynamic(c):
    m = MovingObstacle(c["pos"], c["vel"], c["radius"], c["cov"], id=3)
    try:
        if c["sphere"]:  # a static sphere goes through dodge() as a zero-velocity moving obstacle
            static = ObstacleSet.from_obstacles((), [(tuple(c["pos"]), c["radius"])])
            conf = Conflict(0, "static", 1.0, 2.0, 0.0, 0, START.copy())
            return dodge(conf, START, c["heading"], c["speed"], c["target"], static=static, d_buff_m=3.0,
                         uav=UAV, world=c["world"], horizon_s=c["horizon"], prefer_side=c["prefer"])
        return plan_dynamic_dodge(START, c["heading"], c["speed"], c["target"], m, d_buff_m=3.0, uav=UAV,
                                  world=c["world"], horizon_s=c["horizon"], prefer_side=c["prefer"])
    except InfeasibleDodgeError as e:
        return str(e)


def run_static(c):
    try:
        return plan_static_dodge(START, c["heading"], c["target"], c["cyl"], d_buff_m=c["d_buff"], uav=UAV,
                                 world=c["world"])
    except InfeasibleDodgeError as e:
        return str(e)


def _outcomes(results):
    kinds, errors, scal, pts, offs = [], [], [], [], [0]
    for r in results:
        if isinstance(r, str):
            kinds.append("infeasible")
            errors.append(r)
            scal.append([np.nan, np.nan, np.nan])
            offs.append(offs[-1])
        else:
            kinds.append(r.kind)
            errors.append("")
            scal.append([r.delta_angle_rad, r.length_m, r.side])
            pts.append(np.asarray(r.points_m, float).reshape(-1, 3))
            offs.append(offs[-1] + len(pts[-1]))
    return dict(kinds=np.array(kinds), errors=np.array(errors), scalars=np.array(scal, float),
                points=np.vstack(pts) if pts else np.zeros((0, 3)), offsets=np.array(offs))


def _tts_outputs():
    out = []
    for c in _tts_cases():
        (x, y, z), t_turn = turn_then_straight_m(c["p0"], c["psi0"], 30.0, UAV.min_turn_radius_m, c["psi_c"],
                                                 c["gamma"], c["t"], c["band"])
        out.append(np.concatenate([np.ravel(x), np.ravel(y), np.ravel(np.broadcast_to(z, np.shape(x))), t_turn]))
    return np.concatenate(out)


def record(path=DATA):
    dyn = _outcomes([run_dynamic(c) for c in _dynamic_cases()])
    sta = _outcomes([run_static(c) for c in _static_cases()])
    arrays = {f"dyn_{k}": v for k, v in dyn.items()} | {f"sta_{k}": v for k, v in sta.items()}
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(path, tts=_tts_outputs(), **arrays)
    return dyn, sta


@pytest.fixture(scope="module")
def ref():
    with np.load(DATA) as z:
        return {k: z[k] for k in z.files}


def _compare(ref, prefix, got):
    assert list(got["kinds"]) == list(ref[f"{prefix}_kinds"])
    assert list(got["errors"]) == list(ref[f"{prefix}_errors"])
    np.testing.assert_array_equal(got["offsets"], ref[f"{prefix}_offsets"])
    np.testing.assert_allclose(got["scalars"], ref[f"{prefix}_scalars"], rtol=0, atol=1e-9, equal_nan=True)
    np.testing.assert_allclose(got["points"], ref[f"{prefix}_points"], rtol=0, atol=1e-9)


def test_reference_covers_every_outcome(ref):
    kinds = set(ref["dyn_kinds"]) | {f"s-{k}" for k in ref["sta_kinds"]}
    assert {"yaw", "pitch", "none", "infeasible", "s-yaw", "s-pitch", "s-none", "s-infeasible"} <= kinds


def test_dynamic_dodge_matches_reference(ref):
    _compare(ref, "dyn", _outcomes([run_dynamic(c) for c in _dynamic_cases()]))


def test_static_dodge_matches_reference(ref):
    _compare(ref, "sta", _outcomes([run_static(c) for c in _static_cases()]))


def test_turn_then_straight_matches_reference(ref):
    np.testing.assert_allclose(_tts_outputs(), ref["tts"], rtol=0, atol=1e-9)


if __name__ == "__main__" and "--record" in sys.argv:
    d, s = record()
    for name, o in (("dynamic", d), ("static", s)):
        k, n = np.unique(o["kinds"], return_counts=True)
        print(name, dict(zip(k.tolist(), n.tolist())))


# -- the shortcuts against what they stand for ---------------------------------------------------

def _random_polylines(rng, n):
    for _ in range(n):
        k = int(rng.integers(2, 6))
        pts = np.column_stack([rng.uniform(-300, 300, k), rng.uniform(-300, 300, k), rng.uniform(60, 260, k)])
        yield pts


def _random_world(rng, bounded):
    cyls = [Cylinder(rng.uniform(-250, 250, 2), rng.uniform(5, 60), rng.uniform(50, 300)) for _ in range(int(rng.integers(1, 5)))]
    sph = [(tuple(rng.uniform(-250, 250, 2).tolist() + [rng.uniform(60, 260)]), rng.uniform(5, 30))
           for _ in range(int(rng.integers(0, 3)))]
    from autonomy import local as L
    fence = _fence(60.0, 250.0) if bounded else L._UNBOUNDED_FENCE
    return World(fence, ObstacleSet.from_obstacles(cyls, sph))


def test_path_ok_is_check_path():
    from autonomy import local as L
    from autonomy.validate import check_path

    rng = np.random.default_rng(11)
    n_ok = 0
    for i, poly in enumerate(_random_polylines(rng, 400)):
        world = _random_world(rng, bounded=i % 2 == 0)
        clearance = float(rng.choice([0.0, 3.0, 15.0]))
        ok = L._path_ok(poly, world, UAV, clearance)
        assert ok == (not check_path(poly, world, UAV, clearance)), (i, poly)
        n_ok += ok
    assert 20 < n_ok < 380  # both answers exercised


def test_clearance_verdict_agrees_with_segment_clearance():
    from autonomy import local as L

    rng = np.random.default_rng(12)
    decided = 0
    for i in range(600):
        world = _random_world(rng, bounded=False)
        n = int(rng.integers(1, 30)) if i % 2 else int(rng.integers(1, 4))
        a = np.column_stack([rng.uniform(-300, 300, n), rng.uniform(-300, 300, n), rng.uniform(0, 350, n)])
        b = a + rng.normal(0, 120, (n, 3))
        exact = world.segment_clearance_m(a, b)
        # Thresholds far from, near and exactly at the true values.
        for thr in (float(exact.min()), float(exact.min()) + 1e-3, float(exact.min()) - 0.2, 3.0, float(rng.uniform(-20, 40))):
            v = L._clearance_verdict(world.obstacles, a, b, thr)
            if v is not None:
                decided += 1
                assert v == bool((exact >= thr).all()), (i, thr)
    assert decided > 1000
