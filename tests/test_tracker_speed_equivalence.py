"""The optimised tracker tracks exactly what the tracker before the speed work tracked.

``tests/data/tracker_reference.npz`` is a frozen record of
``sensors.tracker.Tracker`` as it was at commit 83d30d5 (before the
simulate speed work): the detection scans the closed-loop simulator fed it
on dtu-paper and wide-834x577 (sensor seed 0; buildings and aircraft), and a
seeded synthetic clutter sequence (many buildings and aircraft, misses,
false alarms, manoeuvres, duplicate and out-of-order stamps), with, after
every scan, a SHA-256 digest of every live track (id, kind, position,
velocity, both covariances, radius, height, age, hits, misses, confirmed,
static, stamps) and the full state after the last scan.  The digests demand
bit-identical numbers: the tracks feed the autonomy's decisions, whose
records (with their Situations) are part of the flight report.

The record was made by numpy's AVX2 loops (its X86_V3 dispatch target).
Its AVX-512 loops (X86_V4 and above) round some results differently in the
last bits: on a machine that has them (an AMD EPYC Zen 4 gave 227 of 3,952
scans different, the final states still identical), the comparison runs in a
child process with those targets disabled (``NPY_DISABLE_CPU_FEATURES``), so
the same code runs the same instructions as when it was recorded.  A machine
without AVX2 cannot reproduce the record's bits and skips the test.

The inputs are stored next to the outputs, so the test does not depend on
the simulator or on today's random generator.  Regenerate only on purpose
(the point of the file is that it does not change):
``python -m tests.test_tracker_speed_equivalence --record`` (needs the
simulator; takes ~20 s).
"""

from __future__ import annotations

import hashlib
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from autonomy.geo import LocalFrame
from sensors.messages import Detection
from sensors.tracker import Tracker

DATA = Path(__file__).resolve().parent / "data" / "tracker_reference.npz"
_KINDS = ("cylinder", "sphere")


def _encode(sequences):
    """Scans [(frame, [(stamp, detections)])] -> flat arrays (one row per detection)."""
    rows, stamps = [], []
    for s, (frame, scans) in enumerate(sequences):
        for k, (stamp, dets) in enumerate(scans):
            stamps.append((s, k, stamp, len(dets)))
            for d in dets:
                nan = float("nan")
                v = d.vel_ned_mps or (nan, nan, nan)
                rows.append((s, k, _KINDS.index(d.kind), d.lat_deg, d.lon_deg, nan if d.alt_m is None else d.alt_m,
                             d.radius_m, nan if d.height_m is None else d.height_m, *v,
                             nan if d.sigma_m is None else d.sigma_m, 0.0 if d.vel_ned_mps is None else 1.0))
    ids = [d.id or "" for _, scans in sequences for _, dets in scans for d in dets]
    frames = np.array([(f.origin_lat_deg, f.origin_lon_deg, f.origin_alt_amsl_m) for f, _ in sequences], float)
    return frames, np.array(stamps, float).reshape(-1, 4), np.array(rows, float).reshape(-1, 13), np.array(ids)


def _decode(frames, stamps, rows, ids):
    out = []
    r = 0
    for s in range(len(frames)):
        frame = LocalFrame(*frames[s])
        scans = []
        for _, _, stamp, n in stamps[stamps[:, 0] == s]:
            dets = []
            for j in range(int(n)):
                row = rows[r]
                ident = str(ids[r])
                r += 1

                def opt(v):
                    return None if np.isnan(v) else float(v)

                dets.append(Detection(_KINDS[int(row[2])], float(row[3]), float(row[4]), opt(row[5]), float(row[6]),
                                      opt(row[7]), (float(row[8]), float(row[9]), float(row[10])) if row[12] else None,
                                      opt(row[11]), ident or None))
            scans.append((float(stamp), tuple(dets)))
        out.append((frame, scans))
    return out


def _digest(tracks) -> bytes:
    h = hashlib.sha256()
    for t in tracks:
        h.update(f"{t.id}|{t.kind}|{t.hits}|{t.misses}|{t.confirmed}|{t.static}|".encode())
        h.update(np.array([t.radius_m, np.nan if t.height_m is None else t.height_m, t.age_s, t.last_update_s,
                           t.stamp_s], float).tobytes())
        for a in (t.pos_enu_m, t.vel_enu_mps, t.pos_cov, t.vel_cov):
            h.update(np.ascontiguousarray(a, float).tobytes())
    return h.digest()


def _final(tracks) -> np.ndarray:
    return np.array([np.concatenate([t.pos_enu_m, t.vel_enu_mps, np.ravel(t.pos_cov), np.ravel(t.vel_cov),
                                     [t.radius_m, np.nan if t.height_m is None else t.height_m]]) for t in tracks]
                    ).reshape(-1, 26)


def _run(sequences):
    digests, finals = [], []
    for frame, scans in sequences:
        tr = Tracker(frame)
        tracks = ()
        for stamp, dets in scans:
            tracks = tr.update(stamp, dets)
            digests.append(np.frombuffer(_digest(tracks), np.uint8))
        finals.append(_final(tracks))
    return np.array(digests), finals


def _synthetic(seed: int = 7, n_scans: int = 600):
    """Clutter: 12 buildings (3 pop up late), 6 aircraft (2 turning, 1 with no velocity), misses (p = 0.15),
    false alarms near the aircraft, a repeated stamp and an out-of-order stamp."""
    rng = np.random.default_rng(seed)
    frame = LocalFrame(55.7838, 12.5186, 30.0)
    bld = rng.uniform(-400, 400, (12, 2))
    bld_r = rng.uniform(8, 30, 12)
    bld_h = rng.uniform(20, 80, 12)
    ac0 = rng.uniform(-300, 300, (6, 3))
    ac0[:, 2] = rng.uniform(30, 90, 6)
    ac_v = rng.normal(0, 12, (6, 3))
    ac_v[:, 2] *= 0.1
    scans = []
    t = 0.0
    for k in range(n_scans):
        t = t + 0.1 if k not in (200, 201) else t  # scans 200 and 201 at the same stamp
        stamp = t - 0.5 if k == 350 else t  # one scan from the past (dropped)
        dets = []
        for b in range(12):
            if (b >= 9 and k < 250) or rng.random() < 0.15:
                continue
            e, n = bld[b] + rng.normal(0, 2.0, 2)
            lat, lon, _ = frame.enu_to_point([e, n, 0.0])
            dets.append(Detection("cylinder", lat, lon, None, float(bld_r[b]), float(bld_h[b]), None,
                                  None if b % 4 == 0 else 2.0, f"b{b}"))
        for a in range(6):
            if rng.random() < 0.15:
                continue
            w = 0.3 if a < 2 else 0.0  # turning
            ang = w * t
            v = ac_v[a].copy()
            if w:
                c, s = np.cos(ang), np.sin(ang)
                v[:2] = (c * ac_v[a][0] - s * ac_v[a][1], s * ac_v[a][0] + c * ac_v[a][1])
            p = ac0[a] + ac_v[a] * t if not w else ac0[a] + np.array([np.sin(ang), 1 - np.cos(ang), t * 0.01]) * 40.0
            p = p + rng.normal(0, 3.0, 3)
            lat, lon, alt = frame.enu_to_point(p)
            vel = None if a == 5 else tuple(float(x) for x in (v[1], v[0], -v[2]) + rng.normal(0, 0.5, 3))
            dets.append(Detection("sphere", lat, lon, float(alt), 5.0 + a, None, vel, 3.0, f"a{a}"))
            if rng.random() < 0.05:  # a false alarm next to it
                lat, lon, alt = frame.enu_to_point(p + rng.normal(0, 30.0, 3))
                dets.append(Detection("sphere", lat, lon, float(alt), 5.0, None, None, 3.0, None))
        scans.append((stamp, tuple(dets)))
    return frame, scans


def _record() -> None:
    import sensors.tracker as trk
    from autonomy.scenario import builtin_scenario_path, load_scenario
    from sitl.simulate import run_simulation

    sequences = []
    for name in ("dtu-paper", "wide-834x577"):
        rec = []
        orig = trk.Tracker.update

        def upd(self, stamp, dets, _o=orig, _r=rec):
            _r.append((stamp, tuple(dets)))
            return _o(self, stamp, dets)

        trk.Tracker.update = upd
        try:
            s = load_scenario(builtin_scenario_path(name))
            run_simulation(s)
        finally:
            trk.Tracker.update = orig
        sequences.append((s.frame, rec))
    sequences.append(_synthetic())
    frames, stamps, rows, ids = _encode(sequences)
    digests, finals = _run(_decode(frames, stamps, rows, ids))
    np.savez_compressed(DATA, frames=frames, stamps=stamps, rows=rows, ids=ids, digests=digests,
                        **{f"final{i}": f for i, f in enumerate(finals)})
    print(f"recorded {len(stamps)} scans, {len(rows)} detections -> {DATA}")


def _check_against_the_reference() -> None:
    ref = np.load(DATA)
    sequences = _decode(ref["frames"], ref["stamps"], ref["rows"], ref["ids"])
    digests, finals = _run(sequences)
    assert len(digests) == len(ref["digests"])
    bad = np.flatnonzero((digests != ref["digests"]).any(axis=1))
    for i, f in enumerate(finals):
        np.testing.assert_array_equal(f, ref[f"final{i}"])
    assert bad.size == 0, f"{bad.size} scans differ, first at scan {bad[0]}"


def _dispatch_targets_above_the_record() -> tuple[list[str], bool]:
    """(numpy's dispatch targets this CPU has beyond X86_V3 = AVX2 + FMA3, whether it has AVX2)."""
    try:
        from numpy._core._multiarray_umath import __cpu_dispatch__, __cpu_features__
    except ImportError:  # numpy 1.x (its targets are named AVX2, AVX512F, AVX512_SKX, ...)
        from numpy.core._multiarray_umath import __cpu_dispatch__, __cpu_features__

    above = [t for t in __cpu_dispatch__ if t == "X86_V4" or t.startswith("AVX512")]
    has_avx2 = bool(__cpu_features__.get("X86_V3") or __cpu_features__.get("AVX2"))
    return [t for t in above if __cpu_features__.get(t)], has_avx2


def test_tracker_is_bit_identical_to_the_reference():
    above, has_avx2 = _dispatch_targets_above_the_record()
    if not has_avx2:
        pytest.skip("the reference was recorded with numpy's AVX2 loops, which this CPU does not have")
    if not above:
        _check_against_the_reference()
        return
    env = dict(os.environ, NPY_DISABLE_CPU_FEATURES=" ".join(above))
    child = subprocess.run([sys.executable, "-m", "tests.test_tracker_speed_equivalence", "--check"], env=env,
                           cwd=Path(__file__).resolve().parent.parent, capture_output=True, text=True, timeout=300)
    assert child.returncode == 0, f"with {above} disabled:\n{child.stdout[-3000:]}{child.stderr[-3000:]}"


if __name__ == "__main__" and "--record" in sys.argv:
    _record()
elif __name__ == "__main__" and "--check" in sys.argv:
    _check_against_the_reference()
    print("identical")
