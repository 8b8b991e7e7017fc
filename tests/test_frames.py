"""Geodesy against published reference values (GeographicLib CartConvert(1) examples)."""

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from skyfix.errors import GeometryError
from skyfix.frames import (Geodetic, Runway, az_el_to_unit_enu, body_axes, ecef_to_enu,
                           ecef_to_geodetic, enu_to_ecef, enu_to_geodetic, enu_to_runway,
                           geodetic_to_ecef, geodetic_to_enu, runway_to_enu, unit_enu_to_az_el)

MM = 1e-3


def test_geodetic_to_ecef_matches_geographiclib_cartconvert_example():
    # `echo 33.3 44.4 6000 | CartConvert` => 3816209.60 3737108.55 3485109.57
    xyz = geodetic_to_ecef(33.3, 44.4, 6000.0)
    np.testing.assert_allclose(xyz, [3816209.60, 3737108.55, 3485109.57], atol=10 * MM)


def test_geodetic_to_enu_matches_geographiclib_local_cartesian_example():
    # `echo 33.3 44.4 6000 | CartConvert -l 33 44 20` => 37288.97 33374.29 5783.64
    enu = geodetic_to_enu(33.3, 44.4, 6000.0, Geodetic(33.0, 44.0, 20.0))
    np.testing.assert_allclose(enu, [37288.97, 33374.29, 5783.64], atol=10 * MM)


def test_wgs84_defining_constants():
    np.testing.assert_allclose(geodetic_to_ecef(0.0, 0.0, 0.0), [6378137.0, 0, 0], atol=MM)
    # polar radius b = a (1 - f), f = 1/298.257223563
    np.testing.assert_allclose(geodetic_to_ecef(90.0, 0.0, 0.0)[2], 6356752.314245, atol=MM)


@given(st.floats(-89, 89), st.floats(-180, 180), st.floats(-100, 5000),
       st.floats(-3000, 3000), st.floats(-3000, 3000), st.floats(-50, 3000))
def test_enu_round_trips(lat0, lon0, h0, e, n, u):
    o = Geodetic(lat0, lon0, h0)
    lat, lon, alt = enu_to_geodetic(np.array([e, n, u]), o)
    np.testing.assert_allclose(geodetic_to_enu(lat, lon, alt, o), [e, n, u], atol=MM)
    x = enu_to_ecef(np.array([e, n, u]), o)
    np.testing.assert_allclose(ecef_to_enu(x, o), [e, n, u], atol=MM)
    la, lo, al = ecef_to_geodetic(x)
    np.testing.assert_allclose([la, lo, al], [lat, lon, alt], atol=1e-6)


@given(st.floats(0, 359.99), st.floats(-89.9, 89.9))
def test_az_el_round_trip(az, el):
    a, e = unit_enu_to_az_el(az_el_to_unit_enu(np.radians(az), np.radians(el)))
    assert abs((np.degrees(a) - az + 180) % 360 - 180) < 1e-9
    assert abs(np.degrees(e) - el) < 1e-9


def test_runway_frame_axes():
    rwy = Runway((100.0, 200.0, 5.0), heading_deg=10.0)
    # a point 1 km along the runway heading is at x = 1000
    h = np.radians(10.0)
    p = np.array([100 + 1000 * np.sin(h), 200 + 1000 * np.cos(h), 5.0])
    np.testing.assert_allclose(enu_to_runway(p, rwy), [1000, 0, 0], atol=1e-9)
    # y is to the left: for heading 0, west
    rwy0 = Runway((0.0, 0.0, 0.0), heading_deg=0.0)
    np.testing.assert_allclose(enu_to_runway(np.array([-1.0, 0, 2.0]), rwy0), [0, 1, 2], atol=1e-12)
    q = np.random.default_rng(1).normal(size=(10, 3)) * 500
    np.testing.assert_allclose(runway_to_enu(enu_to_runway(q, rwy), rwy), q, atol=1e-9)


def test_bad_inputs_are_refused():
    with pytest.raises(GeometryError):
        Geodetic(91.0, 0.0, 0.0)
    with pytest.raises(GeometryError, match=r"\(\.\.\., 3\)"):
        enu_to_runway(np.zeros((4, 2)), Runway((0, 0, 0), 0))


@given(st.floats(0, 359.99), st.floats(-60, 60), st.floats(1, 300))
def test_body_axes_are_a_level_rotation_along_the_velocity(heading_deg, climb_deg, speed_mps):
    """Forward is the velocity's direction, left is horizontal (no bank), the axes are a
    right-handed rotation; and body up has a positive up component."""
    h, g = np.radians(heading_deg), np.radians(climb_deg)
    v = speed_mps * np.array([np.cos(g) * np.sin(h), np.cos(g) * np.cos(h), np.sin(g)])
    (R,) = body_axes(v[None])
    assert np.allclose(R.T @ R, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0)
    assert np.allclose(R[:, 0], v / speed_mps, atol=1e-12)
    assert abs(R[2, 1]) < 1e-12 and R[2, 2] > 0
