"""WGS84 geometry and rotation algebra against closed forms and scipy's Rotation as an oracle."""

from __future__ import annotations

import math

import numpy as np
import pytest
from numba import njit
from scipy.spatial.transform import Rotation

from evade import geo


def test_radii_closed_forms():
    a, e2 = geo.WGS84_A_M, geo.WGS84_E2
    r_n, r_e = geo.radii_of_curvature(0.0)
    assert r_e == pytest.approx(a, rel=1e-15)
    assert r_n == pytest.approx(a * (1 - e2), rel=1e-15)
    r_n, r_e = geo.radii_of_curvature(math.pi / 2)
    assert r_n == pytest.approx(a / math.sqrt(1 - e2), rel=1e-12)
    assert r_e == pytest.approx(a / math.sqrt(1 - e2), rel=1e-12)
    lat = np.radians([0.0, 45.0, 89.0])
    rn_arr, re_arr = geo.radii_of_curvature(lat)
    assert rn_arr.shape == (3,) and np.all(rn_arr <= re_arr)


def test_normal_gravity_reference_values():
    assert geo.normal_gravity(0.0, 0.0) == pytest.approx(9.7803253359, abs=1e-9)
    assert geo.normal_gravity(math.pi / 2, 0.0) == pytest.approx(9.8321849378, abs=1e-8)
    # free-air gradient about -3.086e-6 1/s^2 at mid latitude, and consistent with the derivative
    lat = math.radians(45.0)
    assert geo.normal_gravity_dh(lat, 0.0) == pytest.approx(-3.086e-6, rel=3e-3)
    h = 200.0
    fd = (geo.normal_gravity(lat, h + 1.0) - geo.normal_gravity(lat, h - 1.0)) / 2.0
    assert geo.normal_gravity_dh(lat, h) == pytest.approx(fd, rel=1e-6)


def test_earth_and_transport_rate():
    lat = math.radians(50.0)
    w = geo.earth_rate_n(lat)
    assert np.linalg.norm(w) == pytest.approx(geo.OMEGA_IE_RAD_S)
    assert w[2] < 0  # NED: the earth's axis points up out of the northern hemisphere
    v = np.array([10.0, 20.0, 0.0])
    r_n, r_e = geo.radii_of_curvature(lat)
    w_en = geo.transport_rate_n(lat, 100.0, v)
    np.testing.assert_allclose(w_en, [20.0 / (r_e + 100), -10.0 / (r_n + 100), -20.0 * math.tan(lat) / (r_e + 100)])


def test_skew_is_cross_product():
    a, b = np.array([1.0, -2.0, 3.0]), np.array([0.5, 4.0, -1.0])
    np.testing.assert_allclose(geo.skew(a) @ b, np.cross(a, b))


@pytest.mark.parametrize("euler", [(0.1, -0.2, 2.5), (-1.0, 0.7, -3.0), (0.0, 0.0, 0.3)])
def test_dcm_from_euler_matches_scipy_zyx(euler):
    roll, pitch, yaw = euler
    expected = Rotation.from_euler("ZYX", [yaw, pitch, roll]).as_matrix()
    r = geo.dcm_from_euler(roll, pitch, yaw)
    np.testing.assert_allclose(r, expected, atol=1e-14)
    np.testing.assert_allclose(geo.euler_from_dcm(r), euler, atol=1e-12)
    q = geo.quat_from_dcm(r)
    np.testing.assert_allclose(geo.dcm_from_quat(q), r, atol=1e-14)
    np.testing.assert_allclose(geo.dcm_from_quat(geo.quat_from_euler(roll, pitch, yaw)), r, atol=1e-14)


def test_quaternion_product_composes_rotations():
    rng = np.random.default_rng(0)
    for _ in range(20):
        q1 = geo.quat_normalise(rng.normal(size=4))
        q2 = geo.quat_normalise(rng.normal(size=4))
        np.testing.assert_allclose(geo.dcm_from_quat(geo.quat_mul(q1, q2)),
                                   geo.dcm_from_quat(q1) @ geo.dcm_from_quat(q2), atol=1e-14)


def test_quat_from_rotvec_is_rodrigues():
    for sigma in (np.array([0.3, -0.2, 1.1]), np.array([1e-10, 0.0, -2e-10]), np.zeros(3)):
        q = geo.quat_from_rotvec(sigma)
        assert abs(np.linalg.norm(q) - 1.0) < 1e-15
        np.testing.assert_allclose(geo.dcm_from_quat(q), Rotation.from_rotvec(sigma).as_matrix(), atol=1e-14)


def test_ned_offset_and_geodetic_add_are_inverse():
    lat0, lon0, h0 = math.radians(50.78), math.radians(6.07), 200.0
    d = np.array([120.0, -80.0, 3.0])
    lat, lon, h = geo.geodetic_add_ned(lat0, lon0, h0, d)
    np.testing.assert_allclose(geo.ned_offset(lat, lon, h, lat0, lon0, h0), d, atol=1e-9)


WRAP_CASES = [(math.pi, math.pi), (-math.pi, math.pi), (3 * math.pi, math.pi), (-3 * math.pi, math.pi),
              (5 * math.pi, math.pi), (0.0, 0.0), (2 * math.pi, 0.0), (-2 * math.pi, 0.0),
              (np.nextafter(-math.pi, 0.0), np.nextafter(-math.pi, 0.0)), (0.1, 0.1), (-0.1, -0.1),
              (2 * math.pi + 0.1, 0.1), (-2 * math.pi - 0.1, -0.1), (3.0 * math.pi / 2.0, -math.pi / 2.0)]


@njit
def _wrap_in_kernel(a):
    return geo.wrap_pi(a)


@pytest.mark.parametrize("a, expected", WRAP_CASES)
def test_wrap_interval_is_minus_pi_exclusive_pi_inclusive(a, expected):
    """(-pi, pi] as the docs say: +-pi and every odd multiple of pi give +pi, never -pi; the same
    in a numba kernel, for a Python float and elementwise for arrays."""
    for got in (geo.wrap_pi(a), _wrap_in_kernel(a), geo.wrap_angle(a), geo.wrap_angle(np.array([a]))[0]):
        assert -math.pi < got <= math.pi
        assert got == pytest.approx(expected, abs=1e-12)


def test_wrap_angle_keeps_shape_and_nan():
    a = np.array([[math.pi, -math.pi, np.nan], [7.0, -7.0, 0.5]])
    w = geo.wrap_angle(a)
    assert w.shape == a.shape and np.isnan(w[0, 2])
    np.testing.assert_allclose(w[[0, 0, 1, 1, 1], [0, 1, 0, 1, 2]], [math.pi, math.pi, 7.0 - 2 * math.pi,
                                                                     2 * math.pi - 7.0, 0.5], atol=1e-15)
    np.testing.assert_allclose(geo.wrap_angle([0.1, 2 * math.pi + 0.1, -0.1]), [0.1, 0.1, -0.1])
    assert isinstance(geo.wrap_angle(4.0), float) and geo.wrap_angle(np.zeros(0)).shape == (0,)
    s = np.random.default_rng(1).normal(0.0, 20.0, 1000)[::3]        # non-contiguous input
    w = geo.wrap_angle(s)
    assert ((w > -math.pi) & (w <= math.pi)).all()
    np.testing.assert_allclose(np.cos(w), np.cos(s), atol=1e-12)
    np.testing.assert_allclose(np.sin(w), np.sin(s), atol=1e-12)
