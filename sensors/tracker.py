"""Multi-target obstacle tracker in the local ENU frame.

Each track owns a :class:`filterpy.kalman.KalmanFilter` holding its state
``x`` and covariance ``P`` (with ``F``, ``Q``, ``H``, ``R`` set to the
model).  The filter equations are those of ``KalmanFilter.predict`` and
``KalmanFilter.update`` (Joseph form), but the tracker runs them stacked over
all tracks of a kind with numpy (:func:`kalman_update_batch`): one filterpy
``update`` call costs ~50 us, which alone would exceed the 1 ms budget for
20 tracks.  A test checks the batched step against filterpy's own.

Constant-velocity model driven by continuous white-noise acceleration of
power spectral density q [m^2/s^3] per axis:

    F(dt) = [[I, dt I], [0, I]],   Q(dt) = q [[dt^3/3 I, dt^2/2 I], [dt^2/2 I, dt I]].

Manoeuvres (adjustable process noise): each track keeps a running mean of
its position NIS; while it exceeds ``manoeuvre_nis_ratio`` times its
expectation (or a confirmed track misses) the track's q is multiplied by
``q_scale_step`` up to ``max_q_scale``, and relaxed back once the
innovations are consistent.  A low q keeps straight-flight estimates smooth;
the raised q keeps a turning aircraft inside its gate.

Spheres (aircraft) are tracked in 3D, state [x y z vx vy vz] (x east,
y north, z up, metres above home).  Cylinders (buildings, ground to
``height_m``) have no meaningful vertical position, so they are tracked in
2D, state [x y vx vy]; their reported ``pos_enu_m`` is (x, y, 0) with zero
vertical variance, and their top is the smoothed ``height_m``.

Each scan (one :meth:`Tracker.update` call):

1. every track is predicted to the scan time;
2. per kind (a cylinder detection never meets a sphere track), the gated
   cost of each track-detection pair is the negative log-likelihood of the
   position innovation, d^2 + ln|S| with d^2 = y^T S^-1 y and
   S = H P H^T + sigma^2 I; pairs with d^2 above the chi-square quantile
   (``gate_probability``, 3 dof for spheres, 2 for cylinders) are excluded;
   ln|S| keeps a coasting track with a large covariance from winning pairs
   that a well-known track explains better;
3. global nearest neighbour: ``scipy.optimize.linear_sum_assignment`` on
   that cost, confirmed tracks first and tentative tracks on the detections
   left over (so a newborn's wide gate never steals a confirmed track's
   detection); assigned tracks are updated (position, plus the detection's
   velocity when it has one, converted NED -> ENU as (e, n, -d));
   unassigned detections start tentative tracks;
4. lifecycle: a tentative track is confirmed after ``confirm_hits`` hits
   within its first ``confirm_window`` scans and deleted as soon as it can no
   longer make it; a confirmed track coasts when missed and is deleted after
   ``max_misses`` consecutive misses or ``max_coast_s`` without an update;
5. static/dynamic with hysteresis: static once the speed's upper bound
   |v| + k sigma_v is below ``static_speed_mps``, dynamic again once the
   lower bound |v| - k sigma_v exceeds ``dynamic_speed_mps`` (sigma_v is the
   square root of the largest eigenvalue of the velocity covariance).  New
   tracks start dynamic, the cautious assumption for a planner, and only a
   confirmed track can become static (before that its velocity is the prior).

Radius and height are smoothed by exponential averaging.  Scans older than
the last one are dropped and counted; a scan at the same stamp (a second
sensor at the same instant) is processed with dt = 0.  Detections are taken
as validated by :func:`sensors.messages.parse_detections`.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from filterpy.kalman import KalmanFilter
from scipy.optimize import linear_sum_assignment
from scipy.stats import chi2

from autonomy.geo import LocalFrame

from .messages import Detection

try:
    # The gufuncs np.linalg.solve / eigh / eigvalsh call, without the wrappers' argument checks and
    # errstate context (10-12 us of a 4 us call on these 2x2 - 6x6 stacks): the same LAPACK
    # routines on the same arrays, so the same numbers.  The inputs are always real symmetric
    # positive definite float64 stacks here.
    from numpy.linalg import _umath_linalg as _ul

    def _solve(a, b):
        return _ul.solve(a, b, signature="dd->d")

    def _eigh(a):
        return _ul.eigh_lo(a, signature="d->dd")

    def _eigvalsh(a):
        return _ul.eigvalsh_lo(a, signature="d->d")
except (ImportError, AttributeError):  # a numpy without the private module: the public wrappers
    _solve = np.linalg.solve
    _eigh = np.linalg.eigh
    _eigvalsh = np.linalg.eigvalsh

_DIMS = {"sphere": 3, "cylinder": 2}  # position dimensions tracked per kind
_BIG_COST = 1.0e9  # excluded pairs: finite so that linear_sum_assignment never sees an infeasible matrix


@dataclass(frozen=True)
class TrackerParams:
    """Tracker tuning; SI units in the names.

    ``*_accel_psd_m2ps3`` is the white-acceleration power spectral density q
    per axis.  Buildings get a tiny q and a tight initial velocity prior
    (they do not move), aircraft a q that allows manoeuvres and a wide prior.
    ``default_sigma_m`` is used for detections without ``sigma_m``;
    ``velocity_sigma_mps`` is the 1-sigma error per axis assumed for a
    detection's reported velocity.
    """

    sphere_accel_psd_m2ps3: float = 1.0
    cylinder_accel_psd_m2ps3: float = 1.0e-3
    sphere_init_vel_sigma_mps: float = 30.0
    cylinder_init_vel_sigma_mps: float = 2.0
    default_sigma_m: float = 5.0
    velocity_sigma_mps: float = 2.0
    use_detection_velocity: bool = True
    gate_probability: float = 0.997
    confirm_hits: int = 3
    confirm_window: int = 5
    max_misses: int = 30
    max_coast_s: float = 3.0
    static_speed_mps: float = 2.5
    dynamic_speed_mps: float = 3.5
    static_confidence_sigmas: float = 1.0
    nis_alpha: float = 0.3
    manoeuvre_nis_ratio: float = 2.0
    q_scale_step: float = 3.0
    max_q_scale: float = 50.0
    radius_alpha: float = 0.2
    height_alpha: float = 0.2
    max_tracks: int = 500

    def __post_init__(self) -> None:
        positive = (
            "sphere_accel_psd_m2ps3",
            "cylinder_accel_psd_m2ps3",
            "sphere_init_vel_sigma_mps",
            "cylinder_init_vel_sigma_mps",
            "default_sigma_m",
            "velocity_sigma_mps",
            "max_coast_s",
            "static_speed_mps",
        )
        for name in positive:
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0.0):
                raise ValueError(f"TrackerParams.{name} must be finite and > 0, got {v!r}")
        if not (0.0 < self.gate_probability < 1.0):
            raise ValueError(f"TrackerParams.gate_probability must be in (0, 1), got {self.gate_probability!r}")
        if not (1 <= self.confirm_hits <= self.confirm_window <= 62):
            raise ValueError("TrackerParams needs 1 <= confirm_hits <= confirm_window <= 62")
        if self.max_misses < 1 or self.max_tracks < 1:
            raise ValueError("TrackerParams.max_misses and max_tracks must be >= 1")
        if not (self.dynamic_speed_mps >= self.static_speed_mps):
            raise ValueError("TrackerParams.dynamic_speed_mps must be >= static_speed_mps (hysteresis)")
        if not (self.static_confidence_sigmas >= 0.0):
            raise ValueError("TrackerParams.static_confidence_sigmas must be >= 0")
        for name in ("radius_alpha", "height_alpha"):
            v = getattr(self, name)
            if not (0.0 < v <= 1.0):
                raise ValueError(f"TrackerParams.{name} must be in (0, 1], got {v!r}")


@dataclass(frozen=True, eq=False, slots=True)
class Track:
    """A track as seen by its consumers; arrays are read-only copies.

    ``pos_enu_m`` (3,) [m] and ``vel_enu_mps`` (3,) [m/s] are the state at
    ``stamp_s`` (the last scan; a coasting track is predicted to it);
    ``pos_cov``/``vel_cov`` (3, 3) [m^2, m^2/s^2].  Cylinders have z = 0,
    zero vertical velocity and zero vertical variance.  ``age_s`` is the time
    since the first detection; ``hits`` counts updates, ``misses`` the
    consecutive scans without one.
    """

    id: str
    kind: str
    pos_enu_m: np.ndarray
    vel_enu_mps: np.ndarray
    pos_cov: np.ndarray
    radius_m: float
    height_m: float | None
    age_s: float
    last_update_s: float
    hits: int
    misses: int
    confirmed: bool
    static: bool
    stamp_s: float
    vel_cov: np.ndarray


class _TrackState:
    """Mutable per-track bookkeeping, private to one Tracker."""

    __slots__ = (
        "id", "kind", "kf", "t_s", "birth_s", "last_update_s", "hits", "misses",
        "scans", "window", "confirmed", "static", "radius_m", "height_m", "nis", "q_scale",
    )  # fmt: skip

    def __init__(self, ident: str, kind: str, kf: KalmanFilter, t_s: float, radius_m: float, height_m):
        self.id = ident
        self.kind = kind
        self.kf = kf
        self.t_s = t_s
        self.birth_s = t_s
        self.last_update_s = t_s
        self.hits = 1
        self.misses = 0
        self.scans = 1  # scans seen since birth, the birth scan included
        self.window = 1  # bit i set: hit i scans ago
        self.confirmed = False
        self.static = False
        self.radius_m = radius_m
        self.height_m = height_m
        self.nis = float(_DIMS[kind])  # running mean of the position NIS; its expectation is m
        self.q_scale = 1.0  # process-noise multiplier raised while a manoeuvre is detected


def _cv_matrices(m: int, dt: float, q: float) -> tuple[np.ndarray, np.ndarray]:
    """F(dt), Q(dt) of the constant-velocity model in m dimensions (white acceleration, PSD q)."""
    eye = np.eye(m)
    a = abs(dt)  # a backward prediction still adds uncertainty
    f = np.kron(np.array([[1.0, dt], [0.0, 1.0]]), eye)
    qb = q * np.array([[a**3 / 3.0, a**2 / 2.0], [a**2 / 2.0, a]])
    return f, np.kron(qb, eye)


def _cv_blocks(m: int) -> tuple[np.ndarray, ...]:
    """Constant block matrices of F and Q in m dimensions (kept per tracker to avoid rebuilding them)."""
    eye = np.eye(m)
    return tuple(
        np.kron(np.array(b, dtype=float), eye)
        for b in ([[0, 1], [0, 0]], [[1, 0], [0, 0]], [[0, 1], [1, 0]], [[0, 0], [0, 1]])
    )


def _cv_batch(blocks: tuple[np.ndarray, ...], dt: np.ndarray, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """F, Q of shape (T, 2m, 2m) for arrays of dt [s] and q [m^2/s^3] (same model as ``_cv_matrices``)."""
    up, kpp, kpv, kvv = blocks
    a = np.abs(dt)[:, None, None]
    f = np.eye(up.shape[0]) + dt[:, None, None] * up
    qq = q[:, None, None] * (a**3 / 3.0 * kpp + a**2 / 2.0 * kpv + a * kvv)
    return f, qq


@functools.cache
def _arange(n: int) -> np.ndarray:
    """np.arange(n), made once (read-only: shared)."""
    a = np.arange(n)
    a.setflags(write=False)
    return a


@functools.cache
def _eye(n: int) -> np.ndarray:
    """np.eye(n), made once (read-only: shared)."""
    e = np.eye(n)
    e.setflags(write=False)
    return e


def kalman_update_batch(
    x: np.ndarray, p: np.ndarray, z: np.ndarray, r: np.ndarray, h: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """The Kalman correction of ``KalmanFilter.update`` for T filters at once.

    x (T, n), p (T, n, n), z (T, k), r (T, k, k), h (k, n).  Joseph form,
    P = (I - KH) P (I - KH)^T + K R K^T, as filterpy does, which stays
    symmetric positive definite under rounding.
    """
    pht = p @ h.T  # (T, n, k)
    s = h @ pht + r  # (T, k, k)
    k_gain = _solve(s, pht.transpose(0, 2, 1)).transpose(0, 2, 1)  # P H^T S^-1 (S symmetric)
    y = z - x @ h.T
    x_new = x + np.einsum("tnk,tk->tn", k_gain, y)
    i_kh = _eye(p.shape[-1]) - k_gain @ h
    p_new = i_kh @ p @ i_kh.transpose(0, 2, 1) + k_gain @ r @ k_gain.transpose(0, 2, 1)
    return x_new, p_new


class Tracker:
    """Multi-target tracker; see the module docstring for the method.

    ``frame`` converts detection lat/lon/alt to ENU.  Not thread-safe: one
    owner calls :meth:`update`.  ``counters`` holds running totals (scans,
    dropped scans, tracks created/confirmed/deleted).
    """

    def __init__(self, frame: LocalFrame, params: TrackerParams = TrackerParams()):
        self.frame = frame
        self.params = params
        self._tracks: dict[str, _TrackState] = {}
        self._next_id = 1
        self._last_scan_s: float | None = None
        self._snapshots: tuple[Track, ...] = ()
        self._gate = {k: float(chi2.ppf(params.gate_probability, m)) for k, m in _DIMS.items()}
        self._q = {"sphere": params.sphere_accel_psd_m2ps3, "cylinder": params.cylinder_accel_psd_m2ps3}
        self._init_vel_sigma = {
            "sphere": params.sphere_init_vel_sigma_mps,
            "cylinder": params.cylinder_init_vel_sigma_mps,
        }
        self._h_pos = {k: np.hstack([np.eye(m), np.zeros((m, m))]) for k, m in _DIMS.items()}
        self._h_full = {k: np.eye(2 * m) for k, m in _DIMS.items()}
        self._blocks = {k: _cv_blocks(m) for k, m in _DIMS.items()}
        self._fq_cache: dict[tuple, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
        # Per kind, the tracks of the last write-back and the stacked x (T, n) and P (T, n, n) whose
        # rows their filters' x and P are views of: the same numbers np.array would stack again.
        self._stacks: dict[str, tuple[list, np.ndarray, np.ndarray]] = {}
        self.counters: dict[str, int] = {
            "scans": 0,
            "stale_scans": 0,
            "bad_stamp_scans": 0,
            "tracks_created": 0,
            "tracks_confirmed": 0,
            "tracks_deleted": 0,
            "track_limit_drops": 0,
        }

    # ------------------------------------------------------------------ API

    def update(self, stamp_s: float, detections: Sequence[Detection]) -> tuple[Track, ...]:
        """Process one scan taken at ``stamp_s`` [s]; returns every live track.

        A scan older than the previous one (or with a non-finite stamp) is
        dropped, counted in ``counters``, and the current tracks returned.
        """
        if not math.isfinite(stamp_s):
            self.counters["bad_stamp_scans"] += 1
            return self._snapshots
        if self._last_scan_s is not None and stamp_s < self._last_scan_s:
            self.counters["stale_scans"] += 1
            return self._snapshots
        self._last_scan_s = stamp_s
        self.counters["scans"] += 1

        if detections:
            z_all, vel_all, r2_all = self._detections_enu(detections)
            kinds = [d.kind for d in detections]
        updated: set[str] = set()
        born: list[tuple[str, int]] = []
        for kind, m in _DIMS.items():
            trs = [tr for tr in self._tracks.values() if tr.kind == kind]
            det_list = [j for j, k in enumerate(kinds) if k == kind] if detections else []
            if not trs:
                born.extend((kind, j) for j in det_list)
                continue
            det_idx = np.array(det_list, dtype=np.intp)
            assigned = np.zeros(det_idx.size, dtype=bool)
            if trs:
                x, p = self._predict_batch(trs, stamp_s, m)
                # Confirmed tracks choose first; tentative ones share what is left.  In one
                # pass a newborn's wide covariance (small d^2) can outbid a confirmed track
                # whose detection fell slightly off its prediction, leaving a confirmed
                # phantom coasting beside a duplicate.
                confirmed = np.fromiter((tr.confirmed for tr in trs), bool, len(trs))
                n_conf = int(np.count_nonzero(confirmed))
                for first, stage in ((True, confirmed), (False, ~confirmed)):
                    n_stage = n_conf if first else len(trs) - n_conf
                    free = det_idx if first else det_idx[~assigned]  # nothing is assigned before the first
                    if not (free.size and n_stage):
                        continue
                    if n_stage == len(trs):  # the whole stack takes part: no copies to select it
                        ti, xs, ps = _arange(len(trs)), x, p
                    else:
                        ti = np.flatnonzero(stage)
                        xs, ps = x[ti], p[ti]
                    rows, cols, d2 = self._associate(xs, ps, z_all[free, :m], r2_all[free], m, self._gate[kind])
                    if not rows.size:
                        continue
                    rows = ti[rows]
                    dets = free[cols]
                    assigned[np.searchsorted(det_idx, dets)] = True
                    x, p = self._correct_batch(x, p, rows, dets, z_all, vel_all, r2_all, m)
                    for i, j, nis in zip(rows.tolist(), dets.tolist(), d2.tolist(), strict=True):
                        self._on_hit(trs[i], detections[j], stamp_s, nis)
                        updated.add(trs[i].id)
                for i, tr in enumerate(trs):
                    tr.kf.x = x[i][:, None]
                    tr.kf.P = p[i]
                self._stacks[kind] = (trs, x, p)
            born.extend((kind, j) for j in det_idx[~assigned].tolist())
        born_ids = set()
        for kind, j in born:
            tr = self._birth(kind, z_all[j], vel_all[j], r2_all[j], detections[j], stamp_s)
            if tr is not None:
                born_ids.add(tr.id)

        self._lifecycle(stamp_s, updated, born_ids)
        self._snapshots = self._classify_and_snapshot()
        return self._snapshots

    def tracks(self) -> tuple[Track, ...]:
        """Every live track (tentative and confirmed) as of the last scan, oldest first."""
        return self._snapshots

    def confirmed_tracks(self) -> tuple[Track, ...]:
        """The confirmed live tracks as of the last scan, oldest first."""
        return tuple(t for t in self._snapshots if t.confirmed)

    def predict(self, track_id: str, t_s: float) -> tuple[np.ndarray, np.ndarray]:
        """Constant-velocity prediction of a track to ``t_s`` [s]: (pos_enu_m (3,), cov (3, 3)).

        Does not change the track.  Raises KeyError for an unknown id.
        """
        tr = self._tracks[track_id]
        m = _DIMS[tr.kind]
        f, q = _cv_matrices(m, t_s - tr.t_s, self._q[tr.kind] * tr.q_scale)
        x = f @ tr.kf.x[:, 0]
        cov = f @ tr.kf.P @ f.T + q
        pos = np.zeros(3)
        pos[:m] = x[:m]
        pc = np.zeros((3, 3))
        pc[:m, :m] = cov[:m, :m]
        return pos, pc

    def __len__(self) -> int:
        return len(self._tracks)

    # ------------------------------------------------------------ internals

    def _detections_enu(self, detections: Sequence[Detection]):
        """Positions (n, 3) ENU [m], velocities (n, 3) ENU [m/s] (NaN rows when absent), sigma^2 (n,) [m^2]."""
        n = len(detections)
        default = self.params.default_sigma_m
        use_vel = self.params.use_detection_velocity
        nan = math.nan
        lat, lon, alt, sig, vel = [], [], [], [], []
        for d in detections:  # one pass over the detections, one array per column
            lat.append(d.lat_deg)
            lon.append(d.lon_deg)
            # A cylinder's centre is taken at ground level; its height is a separate attribute.
            alt.append(d.alt_m if d.kind == "sphere" else 0.0)
            sig.append(default if d.sigma_m is None else d.sigma_m)
            if use_vel and d.vel_ned_mps is not None:
                vn, ve, vd = d.vel_ned_mps
                vel.append((ve, vn, -vd))  # NED -> ENU
            else:
                vel.append((nan, nan, nan))
        e, nn, u = self.frame.to_enu(np.array(lat, float), np.array(lon, float), np.array(alt, float))
        sig = np.array(sig, float)
        return np.column_stack([e, nn, u]), np.array(vel, float).reshape(n, 3), sig * sig

    def _stacked(self, trs: list[_TrackState]) -> tuple[np.ndarray, np.ndarray]:
        """x (T, n) and P (T, n, n) of these tracks' filters (not to be written into)."""
        kind = trs[0].kind
        st = self._stacks.get(kind)
        if st is not None:
            old, x, p = st
            if len(old) == len(trs) and all(a is b for a, b in zip(old, trs)):
                k = len(trs) - 1
                if trs[0].kf.x.base is x and trs[k].kf.x.base is x and trs[0].kf.P.base is p and trs[k].kf.P.base is p:
                    return x, p
            del self._stacks[kind]
        return np.array([tr.kf.x[:, 0] for tr in trs]), np.array([tr.kf.P for tr in trs])

    def _predict_batch(self, trs: list[_TrackState], t_s: float, m: int) -> tuple[np.ndarray, np.ndarray]:
        """x = F x, P = F P F^T + Q for every track of one kind, to the scan time."""
        x, p = self._stacked(trs)
        dt = t_s - np.fromiter((tr.t_s for tr in trs), float, len(trs))
        for tr in trs:
            tr.t_s = t_s
        if not dt.any():
            return x.copy(), p.copy()
        kind = trs[0].kind
        q_psd = self._q[kind] * np.fromiter((tr.q_scale for tr in trs), float, len(trs))
        # F, F^T and Q depend on (dt, q) alone: the scans come at the sensor's rate and q moves in
        # steps, so the same few stacks recur (same inputs, same arrays).
        key = (kind, dt.tobytes(), q_psd.tobytes())
        fq = self._fq_cache.get(key)
        if fq is None:
            f, q = _cv_batch(self._blocks[kind], dt, q_psd)
            fq = (f, f.transpose(0, 2, 1), q)
            if len(self._fq_cache) >= 256:
                self._fq_cache.clear()
            self._fq_cache[key] = fq
        f, ft, q = fq
        x = np.einsum("tij,tj->ti", f, x)
        p = f @ p @ ft + q
        return x, p

    @staticmethod
    def _associate(x: np.ndarray, p: np.ndarray, z: np.ndarray, r2: np.ndarray, m: int, gate: float):
        """Gated GNN on d^2 + ln|S|: (track rows, detection cols) of the accepted pairs."""
        # S_td = P_t + r2_d I shares P_t's eigenvectors: with P_t = U diag(lam) U^T,
        # d^2 = sum_k (U^T y)_k^2 / (lam_k + r2_d) and ln|S| = sum_k ln(lam_k + r2_d),
        # so one eigh per track replaces T * D solves and determinants.
        lam, u = _eigh(p[:, :m, :m])  # (T, m), (T, m, m)
        y = z[None, :, :] - x[:, None, :m]  # (T, D, m)
        w = np.einsum("tki,tdk->tdi", u, y)  # U^T y
        denom = np.maximum(lam, 0.0)[:, None, :] + r2[None, :, None]  # (T, D, m)
        d2 = np.sum(w * w / denom, axis=-1)
        ok = d2 <= gate
        rows, cols = np.nonzero(ok)
        if not rows.size:
            return rows, cols, np.zeros(0)
        if np.bincount(rows).max() > 1 or np.bincount(cols).max() > 1:
            # Some track gates several detections or a detection several tracks: the assignment
            # decides.  (Otherwise the gated pairs are a matching, and the assignment, which
            # pays _BIG_COST for each excluded pair it takes, takes exactly them: every other
            # assignment of as many pairs has fewer gated ones.  Its rows come sorted, as
            # np.nonzero's do.)
            cost = np.where(ok, d2 + np.sum(np.log(denom), axis=-1), _BIG_COST)
            rows, cols = linear_sum_assignment(cost)
            keep = ok[rows, cols]
            rows, cols = rows[keep], cols[keep]
        return rows, cols, d2[rows, cols]

    def _correct_batch(self, x, p, rows, dets, z_all, vel_all, r2_all, m):
        """Kalman correction of the assigned tracks: position only, or position + velocity."""
        with_vel = ~np.isnan(vel_all[dets, 0])
        sv2 = self.params.velocity_sigma_mps**2
        kind = "sphere" if m == 3 else "cylinder"
        n_vel = int(np.count_nonzero(with_vel))
        x = x.copy()
        p = p.copy()
        for use_vel in (False, True):
            n_sel = n_vel if use_vel else len(dets) - n_vel
            if not n_sel:
                continue
            if n_sel == len(dets):  # all of them: no selection to make
                ri, dj = rows, dets
            else:
                sel = with_vel == use_vel
                ri, dj = rows[sel], dets[sel]
            r2 = r2_all[dj]
            if use_vel:
                z = np.hstack([z_all[dj, :m], vel_all[dj, :m]])
                diag = np.hstack([np.repeat(r2[:, None], m, axis=1), np.full((dj.size, m), sv2)])
                h = self._h_full[kind]
                r = diag[:, :, None] * _eye(diag.shape[1])
            else:
                z = z_all[dj, :m]
                h = self._h_pos[kind]
                r = r2[:, None, None] * _eye(m)  # = diag(r2, ..., r2) per row, element for element
            if len(ri) == len(x) and (ri == _arange(len(x))).all():
                x, p = kalman_update_batch(x, p, z, r, h)  # every track, in order
            else:
                x[ri], p[ri] = kalman_update_batch(x[ri], p[ri], z, r, h)
        return x, p

    def _on_hit(self, tr: _TrackState, d: Detection, t_s: float, nis: float) -> None:
        p = self.params
        # Manoeuvre detection (adjustable process noise): a running NIS well above its
        # expectation m means the constant-velocity model lags, so q is raised until
        # the innovations are consistent again, then relaxed back.
        m = _DIMS[tr.kind]
        tr.nis += p.nis_alpha * (nis - tr.nis)
        if tr.nis > p.manoeuvre_nis_ratio * m:
            tr.q_scale = min(tr.q_scale * p.q_scale_step, p.max_q_scale)
        elif tr.nis < m:
            tr.q_scale = max(tr.q_scale / p.q_scale_step**0.5, 1.0)
        tr.last_update_s = t_s
        tr.hits += 1
        tr.misses = 0
        tr.radius_m += p.radius_alpha * (d.radius_m - tr.radius_m)
        if d.height_m is not None:
            tr.height_m = d.height_m if tr.height_m is None else tr.height_m + p.height_alpha * (d.height_m - tr.height_m)

    def _birth(self, kind: str, z: np.ndarray, vel_enu: np.ndarray, r2: float, d: Detection, t_s: float):
        p = self.params
        if len(self._tracks) >= p.max_tracks:
            self.counters["track_limit_drops"] += 1
            return None
        m = _DIMS[kind]
        kf = KalmanFilter(dim_x=2 * m, dim_z=m)
        x = np.zeros(2 * m)
        x[:m] = z[:m]
        var_v = self._init_vel_sigma[kind] ** 2
        if not np.isnan(vel_enu[0]):
            x[m:] = vel_enu[:m]
            var_v = min(var_v, p.velocity_sigma_mps**2)
        kf.x = x[:, None]
        kf.P = np.diag(np.r_[np.full(m, r2), np.full(m, var_v)])
        kf.H = self._h_pos[kind]
        kf.R = r2 * np.eye(m)
        kf.F, kf.Q = _cv_matrices(m, 0.0, self._q[kind])
        ident = f"T{self._next_id}"
        self._next_id += 1
        tr = _TrackState(ident, kind, kf, t_s, d.radius_m, d.height_m if kind == "cylinder" else None)
        self._tracks[ident] = tr
        self.counters["tracks_created"] += 1
        return tr

    def _lifecycle(self, t_s: float, updated: set[str], born: set[str]) -> None:
        p = self.params
        n_win = p.confirm_window
        mask = (1 << n_win) - 1
        dead = []
        for tr in self._tracks.values():
            if tr.id in born:
                continue  # its birth detection is the first hit of its window
            tr.scans += 1
            hit = tr.id in updated
            tr.window = ((tr.window << 1) | int(hit)) & mask
            if not hit:
                tr.misses += 1
                # A confirmed track that misses has most likely manoeuvred out of its gate.
                if tr.confirmed:
                    tr.q_scale = min(tr.q_scale * p.q_scale_step, p.max_q_scale)
            if tr.confirmed:
                if tr.misses >= p.max_misses or t_s - tr.last_update_s > p.max_coast_s:
                    dead.append(tr.id)
                continue
            hits = tr.window.bit_count()
            if tr.scans <= n_win and hits >= p.confirm_hits:
                tr.confirmed = True
                self.counters["tracks_confirmed"] += 1
            elif tr.scans >= n_win or hits + (n_win - tr.scans) < p.confirm_hits:
                dead.append(tr.id)  # can no longer reach M hits in its first N scans
        for ident in dead:
            del self._tracks[ident]
        self.counters["tracks_deleted"] += len(dead)

    def _classify_and_snapshot(self) -> tuple[Track, ...]:
        """Static/dynamic hysteresis, then read-only Track values, built per kind with numpy."""
        p = self.params
        k = p.static_confidence_sigmas
        out: dict[str, Track] = {}
        for kind, m in _DIMS.items():
            trs = [tr for tr in self._tracks.values() if tr.kind == kind]
            if not trs:
                continue
            n = len(trs)
            x, cov = self._stacked(trs)
            v = x[:, m:]
            speed = np.sqrt(np.add.reduce(v * v, axis=1))  # np.linalg.norm(v, axis=1), without its wrapper
            sigma_v = np.sqrt(np.maximum(_eigvalsh(cov[:, m:, m:])[:, -1], 0.0))
            to_static = (speed + k * sigma_v < p.static_speed_mps).tolist()
            to_dynamic = (speed - k * sigma_v > p.dynamic_speed_mps).tolist()
            pos = np.zeros((n, 3))
            vel = np.zeros((n, 3))
            pc = np.zeros((n, 3, 3))
            vc = np.zeros((n, 3, 3))
            pos[:, :m] = x[:, :m]
            vel[:, :m] = x[:, m:]
            pc[:, :m, :m] = cov[:, :m, :m]
            vc[:, :m, :m] = cov[:, m:, m:]
            for a in (pos, vel, pc, vc):
                a.setflags(write=False)
            for i, tr in enumerate(trs):
                # A tentative track has too few hits for its velocity to mean anything beyond the prior.
                if tr.static and to_dynamic[i]:
                    tr.static = False
                elif not tr.static and tr.confirmed and to_static[i]:
                    tr.static = True
                out[tr.id] = Track(
                    tr.id,
                    kind,
                    pos[i],
                    vel[i],
                    pc[i],
                    float(tr.radius_m),
                    None if tr.height_m is None else float(tr.height_m),
                    tr.t_s - tr.birth_s,
                    tr.last_update_s,
                    tr.hits,
                    tr.misses,
                    tr.confirmed,
                    tr.static,
                    tr.t_s,
                    vc[i],
                )
        return tuple(out[i] for i in self._tracks)
