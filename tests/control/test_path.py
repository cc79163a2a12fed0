import math

import numpy as np
import pytest

from evade.control.path import (TablePath, curvature, lateral_displacement, path_from_profile,
                                plan, predicted_curvature, project_perpendicular, relative_yaw)
from evade.errors import ProfileError
from evade.profile import defaults

P = defaults()
PATH = path_from_profile(P)


def test_double_lane_change_geometry_with_errata():
    x = np.linspace(0.0, 80.0, 8001)
    y = PATH.y(x)
    assert abs(y[0]) < 0.02 and abs(y[-1]) < 0.02           # starts and ends in the lane
    assert 3.0 < y.max() < 3.5           # one 3.5 m lane change (not 7 m); the second starts early
    # peak lateral acceleration following the path at 15.5 m/s ~ 7 m/s^2 (ERRATA 6.1)
    assert 6.0 < 15.5 ** 2 * np.abs(curvature(PATH, x)).max() < 8.0


def test_path_derivatives_against_finite_differences():
    x = np.linspace(0.0, 70.0, 141)
    h = 1e-5
    np.testing.assert_allclose(PATH.dy(x), (PATH.y(x + h) - PATH.y(x - h)) / (2 * h), atol=1e-8)
    np.testing.assert_allclose(PATH.d2y(x), (PATH.dy(x + h) - PATH.dy(x - h)) / (2 * h), atol=1e-7)


def test_one_station_gives_what_the_array_gives():
    """The planner evaluates the path one float at a time (the math module), the figures and the
    curvature vector over arrays (numpy): the same (6.1) and its derivatives, to rounding."""
    x = np.linspace(-10.0, 90.0, 1001)
    for f in (PATH.y, PATH.dy, PATH.d2y):
        one = np.array([f(float(v)) for v in x])
        assert all(isinstance(f(float(v)), float) for v in x[:3])
        np.testing.assert_allclose(one, f(x), rtol=1e-13, atol=1e-15)
    assert isinstance(PATH.dy(np.float64(20.0)), float)       # numpy's scalar is a float too
    assert PATH.dy(np.array([20.0])).shape == (1,)


def test_table_path_circle_curvature_and_errors():
    r = 100.0
    xs = np.linspace(0.0, 60.0, 241)
    path = TablePath(xs, r - np.sqrt(r * r - xs ** 2))
    xm = np.linspace(5.0, 50.0, 10)
    np.testing.assert_allclose(curvature(path, xm), 1.0 / r, rtol=1e-3)
    with pytest.raises(ProfileError, match="strictly increasing"):
        TablePath([0.0, 1.0, 1.0, 2.0], [0.0, 0.0, 0.0, 0.0])


@pytest.mark.parametrize("yaw", [0.0, 0.2, -0.35])
def test_projection_is_perpendicular_to_the_vehicle_axis(yaw):
    x, y = 22.0, 1.0
    xb, yb, it = project_perpendicular(PATH, x, y, yaw)
    assert yb == pytest.approx(float(PATH.y(xb)), abs=1e-12)
    # p - p_bar is orthogonal to the vehicle axis [cos psi, sin psi]
    assert (x - xb) * math.cos(yaw) + (y - yb) * math.sin(yaw) == pytest.approx(0.0, abs=1e-9)
    assert it < 10
    dy = lateral_displacement(x, y, xb, yb)
    assert np.sign(dy) == np.sign(y - yb)


def test_straight_path_displacement_and_relative_yaw():
    path = TablePath([0, 10, 20, 30, 40], [0, 0, 0, 0, 0])
    out = plan(path, 5.0, -0.4, 0.1, 15.0, 0.02, 50)
    # vehicle yawed by 0.1 rad: the perpendicular to its axis meets y = 0 at distance 0.4 / cos(0.1)
    assert out.dy == pytest.approx(-0.4 / math.cos(0.1), rel=1e-9)
    assert out.dpsi == pytest.approx(0.1)
    assert relative_yaw(PATH, 20.0, 0.0) == pytest.approx(-math.atan(float(PATH.dy(20.0))))


def test_predicted_curvature_steps_along_the_arc():
    v, ts, hp = 15.5, 0.02, 50
    kap = predicted_curvature(PATH, 15.0, v, ts, hp)
    assert kap[0] == pytest.approx(float(curvature(PATH, 15.0)))
    # the x positions of (5.70)-(5.71) advance by v T_s along the arc
    xs = [15.0]
    for _ in range(hp - 1):
        d = float(PATH.dy(xs[-1]))
        xs.append(xs[-1] + v * ts / math.sqrt(1 + d * d))
    np.testing.assert_allclose(kap, curvature(PATH, np.array(xs)))
    seg = np.hypot(np.diff(xs), np.diff(PATH.y(np.array(xs))))
    np.testing.assert_allclose(seg, v * ts, rtol=2e-3)
