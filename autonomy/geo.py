"""Geodesy: WGS84 geodetic <-> ECEF <-> local East-North-Up (ENU).

The production path goes through pyproj (PROJ's ``cart`` and ``topocentric``
operations), one Transformer per frame, vectorised over arrays.  The paper's
closed-form equations (Eq. 1-9) are kept as a reference implementation that
the tests compare with pyproj.

Corrections to the paper's Eq. 1-9 (checked against pyproj):

* Eq. 1-4 use lambda for *latitude* and phi for *longitude*; Eq. 5-7 swap
  them (lambda = atan(Y/X) is the longitude, phi is the latitude).  Here
  ``lat`` and ``lon`` are named explicitly throughout.
* Eq. 5 and 6 must use the quadrant-aware ``atan2``; a plain arctan of the
  ratio gives the wrong longitude in two quadrants (|lon| > 90 deg) and
  cannot place the latitude on the right side of the equator for X < 0.
* Eq. 6 (Bowring) needs the second eccentricity e'^2 = (a^2 - b^2) / b^2,
  which the paper leaves undefined; Eq. 7 needs N evaluated at the latitude
  just found, N(phi), and is singular at the poles (|lat| -> 90 deg), where
  h = |Z| / sin(phi) - N (1 - e^2) is used instead.

Heights: scenario altitudes are metres above home. AMSL and ellipsoidal
height differ by the geoid undulation, which is constant to centimetres over
a survey area, so the origin is placed at ``alt_amsl_m`` treated as an
ellipsoidal height and every altitude above home maps to ENU up through the
exact transform (Earth curvature included).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from pyproj import Transformer

# WGS84 defining constants.
WGS84_A_M = 6378137.0
WGS84_F = 1.0 / 298.257223563
WGS84_B_M = WGS84_A_M * (1.0 - WGS84_F)
WGS84_E2 = WGS84_F * (2.0 - WGS84_F)  # first eccentricity squared
WGS84_EP2 = (WGS84_A_M**2 - WGS84_B_M**2) / WGS84_B_M**2  # second eccentricity squared


@dataclass(frozen=True)
class LocalFrame:
    """A local ENU frame with its origin at (origin_lat_deg, origin_lon_deg, origin_alt_amsl_m).

    ``to_enu`` takes altitudes above the origin (``alt_m``), as the scenario
    format does; ``to_geodetic`` returns them the same way.
    """

    origin_lat_deg: float
    origin_lon_deg: float
    origin_alt_amsl_m: float
    _fwd: Transformer = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        pipeline = (
            "+proj=pipeline +step +proj=axisswap +order=2,1 +step +proj=unitconvert +xy_in=deg +xy_out=rad "
            "+step +proj=cart +ellps=WGS84 "
            f"+step +proj=topocentric +ellps=WGS84 +lat_0={self.origin_lat_deg!r} "
            f"+lon_0={self.origin_lon_deg!r} +h_0={self.origin_alt_amsl_m!r}"
        )
        object.__setattr__(self, "_fwd", Transformer.from_pipeline(pipeline))

    def to_enu(self, lat_deg, lon_deg, alt_m):
        """Geodetic (deg, deg, m above origin) -> ENU (e_m, n_m, u_m); arrays broadcast."""
        lat = np.asarray(lat_deg, dtype=float)
        lon = np.asarray(lon_deg, dtype=float)
        h = np.asarray(alt_m, dtype=float) + self.origin_alt_amsl_m
        lat, lon, h = np.broadcast_arrays(lat, lon, h)
        e, n, u = self._fwd.transform(lat, lon, h)
        return np.asarray(e, float), np.asarray(n, float), np.asarray(u, float)

    def to_geodetic(self, e_m, n_m, u_m):
        """ENU (m) -> geodetic (lat_deg, lon_deg, alt_m above origin); longitude in [-180, 180)."""
        e, n, u = np.broadcast_arrays(
            np.asarray(e_m, dtype=float), np.asarray(n_m, dtype=float), np.asarray(u_m, dtype=float)
        )
        lat, lon, h = self._fwd.transform(e, n, u, direction="INVERSE")
        lon = (np.asarray(lon, float) + 180.0) % 360.0 - 180.0
        return np.asarray(lat, float), lon, np.asarray(h, float) - self.origin_alt_amsl_m

    def point_to_enu(self, lat_deg: float, lon_deg: float, alt_m: float) -> np.ndarray:
        """One geodetic point -> ENU vector of shape (3,) [m]."""
        e, n, u = self.to_enu(lat_deg, lon_deg, alt_m)
        return np.array([float(e), float(n), float(u)])

    def enu_to_point(self, enu_m) -> tuple[float, float, float]:
        """One ENU vector [m] -> (lat_deg, lon_deg, alt_m)."""
        v = np.asarray(enu_m, dtype=float)
        lat, lon, alt = self.to_geodetic(v[0], v[1], v[2] if v.shape[0] > 2 else 0.0)
        return float(lat), float(lon), float(alt)


def geodetic_to_ecef_pyproj(lat_deg, lon_deg, h_m):
    """Geodetic (ellipsoidal height h_m) -> ECEF (X, Y, Z) [m] through pyproj (EPSG:4979 -> EPSG:4978)."""
    t = Transformer.from_crs("EPSG:4979", "EPSG:4978", always_xy=False)
    x, y, z = t.transform(np.asarray(lat_deg, float), np.asarray(lon_deg, float), np.asarray(h_m, float))
    return np.asarray(x, float), np.asarray(y, float), np.asarray(z, float)


# ---------------------------------------------------------------------------
# The paper's closed form (reference implementation, corrected as noted above)
# ---------------------------------------------------------------------------


def prime_vertical_radius_m(lat_rad):
    """N(lat) = a / sqrt(1 - e^2 sin^2 lat) [m] (paper Eq. 4)."""
    s = np.sin(lat_rad)
    return WGS84_A_M / np.sqrt(1.0 - WGS84_E2 * s * s)


def geodetic_to_ecef_closed_form(lat_deg, lon_deg, h_m):
    """Paper Eq. 1-3: geodetic (deg, deg, ellipsoidal m) -> ECEF (X, Y, Z) [m]."""
    lat = np.radians(np.asarray(lat_deg, float))
    lon = np.radians(np.asarray(lon_deg, float))
    h = np.asarray(h_m, float)
    n = prime_vertical_radius_m(lat)
    x = (n + h) * np.cos(lat) * np.cos(lon)
    y = (n + h) * np.cos(lat) * np.sin(lon)
    z = (n * (1.0 - WGS84_E2) + h) * np.sin(lat)
    return x, y, z


def ecef_to_geodetic_closed_form(x_m, y_m, z_m):
    """Paper Eq. 5-9 (Bowring's single step): ECEF [m] -> (lat_deg, lon_deg, h_m).

    Accurate to well under a millimetre for heights within +-10 km of the
    ellipsoid; see the module docstring for the corrections.
    """
    x = np.asarray(x_m, float)
    y = np.asarray(y_m, float)
    z = np.asarray(z_m, float)
    lon = np.arctan2(y, x)  # Eq. 5
    p = np.hypot(x, y)  # Eq. 8
    omega = np.arctan2(z * WGS84_A_M, p * WGS84_B_M)  # Eq. 9 (parametric latitude)
    lat = np.arctan2(
        z + WGS84_EP2 * WGS84_B_M * np.sin(omega) ** 3,
        p - WGS84_E2 * WGS84_A_M * np.cos(omega) ** 3,
    )  # Eq. 6
    n = prime_vertical_radius_m(lat)
    cos_lat = np.cos(lat)
    sin_lat = np.sin(lat)
    near_pole = np.abs(cos_lat) < 1e-3
    with np.errstate(divide="ignore", invalid="ignore"):
        h_eq = p / cos_lat - n  # Eq. 7
        h_pole = np.abs(z) / np.abs(sin_lat) - n * (1.0 - WGS84_E2)
    h = np.where(near_pole, h_pole, h_eq)
    return np.degrees(lat), np.degrees(lon), h


def ecef_to_enu_closed_form(x_m, y_m, z_m, origin_lat_deg, origin_lon_deg, origin_h_m):
    """ECEF [m] -> ENU [m] about a geodetic origin (standard rotation)."""
    x0, y0, z0 = geodetic_to_ecef_closed_form(origin_lat_deg, origin_lon_deg, origin_h_m)
    lat0 = np.radians(origin_lat_deg)
    lon0 = np.radians(origin_lon_deg)
    dx = np.asarray(x_m, float) - x0
    dy = np.asarray(y_m, float) - y0
    dz = np.asarray(z_m, float) - z0
    sl, cl = np.sin(lon0), np.cos(lon0)
    sp, cp = np.sin(lat0), np.cos(lat0)
    e = -sl * dx + cl * dy
    n = -sp * cl * dx - sp * sl * dy + cp * dz
    u = cp * cl * dx + cp * sl * dy + sp * dz
    return e, n, u


def enu_to_ecef_closed_form(e_m, n_m, u_m, origin_lat_deg, origin_lon_deg, origin_h_m):
    """ENU [m] -> ECEF [m]: the transpose of ``ecef_to_enu_closed_form``'s rotation."""
    x0, y0, z0 = geodetic_to_ecef_closed_form(origin_lat_deg, origin_lon_deg, origin_h_m)
    lat0 = np.radians(origin_lat_deg)
    lon0 = np.radians(origin_lon_deg)
    e = np.asarray(e_m, float)
    n = np.asarray(n_m, float)
    u = np.asarray(u_m, float)
    sl, cl = np.sin(lon0), np.cos(lon0)
    sp, cp = np.sin(lat0), np.cos(lat0)
    dx = -sl * e - sp * cl * n + cp * cl * u
    dy = cl * e - sp * sl * n + cp * sl * u
    dz = cp * n + sp * u
    return x0 + dx, y0 + dy, z0 + dz


def wrap_pi(angle_rad):
    """Wrap an angle (or array) into [-pi, pi)."""
    return (np.asarray(angle_rad) + np.pi) % (2.0 * np.pi) - np.pi


def bearing_to_enu_yaw_rad(bearing_deg):
    """Compass bearing (deg clockwise from north) -> ENU yaw (rad counter-clockwise from east)."""
    return np.pi / 2.0 - np.radians(bearing_deg)


def enu_yaw_to_bearing_deg(yaw_rad):
    """ENU yaw (rad counter-clockwise from east) -> compass bearing in [0, 360) deg."""
    return (90.0 - np.degrees(yaw_rad)) % 360.0
