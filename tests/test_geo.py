"""Geodesy: pyproj ENU frame vs the paper's closed form (Eq. 1-9), round trips."""

import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from autonomy.geo import (
    LocalFrame,
    bearing_to_enu_yaw_rad,
    ecef_to_enu_closed_form,
    ecef_to_geodetic_closed_form,
    enu_to_ecef_closed_form,
    enu_yaw_to_bearing_deg,
    geodetic_to_ecef_closed_form,
    geodetic_to_ecef_pyproj,
)

# Origins across both hemispheres and both sides of the antimeridian; the poles are left out
# of the ENU tests (a local frame at the pole has no defined east).
origin_lat = st.floats(-85.0, 85.0)
origin_lon = st.floats(-180.0, 180.0)
origin_alt = st.floats(-400.0, 5000.0)
offset = st.floats(-10_000.0, 10_000.0)


def _offset_geodetic(frame: LocalFrame, e, n, u):
    return frame.to_geodetic(e, n, u)


@settings(max_examples=300, deadline=None)
@given(origin_lat, origin_lon, origin_alt, offset, offset, st.floats(-500.0, 3000.0))
def test_enu_round_trip_is_sub_micrometre(lat0, lon0, alt0, e, n, u):
    frame = LocalFrame(lat0, lon0, alt0)
    lat, lon, alt = frame.to_geodetic(e, n, u)
    e2, n2, u2 = frame.to_enu(lat, lon, alt)
    assert math.dist((e, n, u), (float(e2), float(n2), float(u2))) <= 1e-6


@settings(max_examples=300, deadline=None)
@given(origin_lat, origin_lon, origin_alt, offset, offset, st.floats(-500.0, 3000.0))
def test_closed_form_agrees_with_pyproj_within_10_km(lat0, lon0, alt0, e, n, u):
    """Eq. 1-4 (geodetic -> ECEF) + rotation -> ENU agrees with pyproj's topocentric frame to 1 mm."""
    frame = LocalFrame(lat0, lon0, alt0)
    lat, lon, alt = frame.to_geodetic(e, n, u)
    x, y, z = geodetic_to_ecef_closed_form(lat, lon, alt + alt0)
    e_ref, n_ref, u_ref = ecef_to_enu_closed_form(x, y, z, lat0, lon0, alt0)
    assert math.dist((e, n, u), (float(e_ref), float(n_ref), float(u_ref))) <= 1e-3


@settings(max_examples=300, deadline=None)
@given(st.floats(-89.9, 89.9), st.floats(-180.0, 180.0), st.floats(-1000.0, 10_000.0))
def test_closed_form_ecef_matches_pyproj(lat, lon, h):
    x, y, z = geodetic_to_ecef_closed_form(lat, lon, h)
    xr, yr, zr = geodetic_to_ecef_pyproj(lat, lon, h)
    assert math.dist((float(x), float(y), float(z)), (float(xr), float(yr), float(zr))) <= 1e-3


@settings(max_examples=300, deadline=None)
@given(st.floats(-90.0, 90.0), st.floats(-180.0, 180.0), st.floats(-1000.0, 10_000.0))
def test_closed_form_inverse_eq5_to_9(lat, lon, h):
    """Eq. 5-9 (corrected: atan2, e'^2, N at the latitude, pole branch) invert Eq. 1-3 to 1 mm."""
    x, y, z = geodetic_to_ecef_pyproj(lat, lon, h)
    lat2, lon2, h2 = ecef_to_geodetic_closed_form(x, y, z)
    x2, y2, z2 = geodetic_to_ecef_closed_form(lat2, lon2, h2)
    assert math.dist((float(x), float(y), float(z)), (float(x2), float(y2), float(z2))) <= 1e-3
    assert abs(float(h2) - h) <= 1e-3


def test_enu_closed_form_rotation_round_trip():
    e, n, u = 123.4, -567.8, 90.1
    x, y, z = enu_to_ecef_closed_form(e, n, u, -33.9, 151.2, 40.0)
    e2, n2, u2 = ecef_to_enu_closed_form(x, y, z, -33.9, 151.2, 40.0)
    assert math.dist((e, n, u), (e2, n2, u2)) < 1e-6


def test_antimeridian_neighbours_are_close_in_enu():
    frame = LocalFrame(-17.0, 179.999, 0.0)
    e, n, _ = frame.to_enu(-17.0, -179.999, 0.0)
    # 0.002 deg of longitude at 17 S is about 213 m east.
    assert 200.0 < float(e) < 225.0 and abs(float(n)) < 1.0
    lat, lon, _ = frame.to_geodetic(e, n, 0.0)
    assert abs(float(lon) - (-179.999)) < 1e-9


def test_known_point_north_and_up():
    frame = LocalFrame(28.752088, 77.116211, 215.0)
    e, n, u = frame.to_enu(28.752088 + 0.001, 77.116211, 100.0)
    assert abs(float(e)) < 1e-3
    assert 110.0 < float(n) < 111.5  # one milli-degree of latitude
    assert abs(float(u) - 100.0) < 0.01  # curvature drop over 111 m is ~1 mm


def test_paper_symbol_swap_is_documented_and_longitude_quadrants_correct():
    # A point in the lon > 90 deg quadrant: the paper's plain arctan(Y/X) would give the wrong longitude.
    x, y, z = geodetic_to_ecef_closed_form(10.0, 120.0, 0.0)
    lat, lon, h = ecef_to_geodetic_closed_form(x, y, z)
    assert abs(float(lon) - 120.0) < 1e-9 and abs(float(lat) - 10.0) < 1e-9 and abs(float(h)) < 1e-6


@given(st.floats(0.0, 359.999))
def test_bearing_yaw_conversion_round_trip(b):
    assert abs(((enu_yaw_to_bearing_deg(bearing_to_enu_yaw_rad(b)) - b) + 180) % 360 - 180) < 1e-9


def test_vectorised_over_arrays():
    frame = LocalFrame(45.0, 7.0, 300.0)
    e = np.linspace(-1000, 1000, 11)
    lat, lon, alt = frame.to_geodetic(e, e * 0.5, np.full_like(e, 50.0))
    assert lat.shape == (11,)
    e2, n2, u2 = frame.to_enu(lat, lon, alt)
    assert np.allclose(e2, e, atol=1e-6) and np.allclose(u2, 50.0, atol=1e-6)
