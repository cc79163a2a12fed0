import math

import numpy as np
import pytest

from evade.control.disturbance import DisturbanceEstimator, relative_kinematics_jacobian, relative_kinematics_rhs
from evade.control.speed_profile import SpeedProfile
from evade.profile import defaults

P = defaults()


def test_disturbance_jacobian_against_finite_differences():
    x, u = np.array([0.05, 0.3, -0.2]), np.array([15.0, 0.4, 0.1, 0.01])
    j = relative_kinematics_jacobian(x, u)
    h = 1e-6
    num = np.column_stack([(relative_kinematics_rhs(x + h * e, u) - relative_kinematics_rhs(x - h * e, u)) / (2 * h)
                           for e in np.eye(3)])
    np.testing.assert_allclose(j, num, atol=1e-8)


def test_estimator_finds_a_constant_lateral_velocity_disturbance():
    """A yaw offset of the navigation solution acts as d_dy (ch. 5.6.1): the EKF recovers it."""
    de = DisturbanceEstimator.from_profile(P)
    rng = np.random.default_rng(0)
    v, bias, ts = 15.0, 0.02, de.ts
    dpsi_true, dy_true = 0.0, 0.0
    for k in range(4000):   # Table E.1 tuning: time constant ~10 s
        # truth drives straight along the path; the measured yaw carries the bias
        u = np.array([v, 0.0, 0.0, 0.0])
        y = np.array([dpsi_true + bias + rng.normal(0, 2e-5), dy_true + rng.normal(0, 1e-4)])
        de.step(u, y)
    # d_dy cancels v sin(bias): the predicted dy stays at the measured one
    assert de.x[2] == pytest.approx(-v * math.sin(bias), rel=0.01)
    assert abs(de.x[1]) < 5e-3
    p = de.p
    np.testing.assert_allclose(p, p.T)
    assert np.all(np.linalg.eigvalsh(p) > 0)


def test_speed_profile_phases_and_stop_logic():
    sp = SpeedProfile.from_profile(P, 20.0)
    assert sp.raw(0.8) == pytest.approx(16.0)
    assert sp.raw(1.3) == pytest.approx(15.25)
    assert sp.raw(3.0) == pytest.approx(15.25)
    assert sp.raw(5.0) == pytest.approx(11.25)
    t_stop = 5.0 + 11.25 / 8.0
    assert sp.raw(t_stop + 0.5) == 0.0
    assert sp.reference(t_stop + 0.5) == pytest.approx(1.0)   # saturated at v_floor
    assert not sp.standstill_in_horizon(5.0, 0.04, 25)
    assert sp.standstill_in_horizon(t_stop - 0.5, 0.04, 25)
    h = sp.horizon(0.0, 0.04, 25)
    assert h[0] == pytest.approx(20.0 - 5.0 * 0.04) and h.size == 25
