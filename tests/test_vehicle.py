"""Vehicle models (2.1)-(2.7), (2.34)-(2.35): closed-form steady states and limiting cases."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from evade import vehicle as V
from evade.tyre import slip_angle_front_single_track, slip_angle_rear_single_track

M, JZ, LF, LR, TWF, TWR = 2098.0, 3639.3, 1.35, 1.36, 1.55, 1.56
CF, CR = 100e3, 100e3       # axle cornering stiffness (Table B.1)


def _linear_single_track(t, x, delta, hold_speed=True):
    v_x, v_y, r = x
    f_y_f = CF * slip_angle_front_single_track(v_x, v_y, r, delta, LF)
    f_y_r = CR * slip_angle_rear_single_track(v_x, v_y, r, LR)
    d = V.single_track_derivatives(v_x, v_y, r, delta, 0.0, f_y_f, 0.0, f_y_r, M, JZ, LF, LR)
    # steady-state cornering at constant speed (a speed controller balances the steering drag)
    return (0.0 if hold_speed else d[0], d[1], d[2])


@pytest.mark.parametrize("v", [10.0, 20.0, 30.0])
def test_single_track_steady_state_cornering_matches_closed_form(v):
    """Linear-tyre steady state: psi' = v delta / (l + EG v^2), EG = m (l_r c_r - l_f c_f) / (l c_f c_r)."""
    delta = 0.005
    l = LF + LR
    sol = solve_ivp(_linear_single_track, (0, 20.0), [v, 0.0, 0.0], args=(delta,), rtol=1e-10, atol=1e-12)
    v_x, v_y, r = sol.y[:, -1]
    eg = M * (LR * CR - LF * CF) / (l * CF * CR)
    r_closed = v_x * delta / (l + eg * v_x**2)
    beta_closed = r_closed * (LR / v_x - M * LF * v_x / (l * CR))     # v_y / v_x at steady state
    assert v_x == v
    assert r == pytest.approx(r_closed, rel=1e-3)                 # atan and cos(delta) vs. linear
    assert v_y / v_x == pytest.approx(beta_closed, rel=2e-3, abs=1e-6)
    assert np.linalg.norm(_linear_single_track(0, sol.y[:, -1], delta)[1:]) < 1e-7
    # without the speed held, the steering resistance (2.1) decelerates the car
    assert _linear_single_track(0, sol.y[:, -1], delta, hold_speed=False)[0] < 0.0


def test_two_track_reduces_to_single_track():
    """Equal forces split over both wheels of an axle and delta applied: same derivatives."""
    rng = np.random.default_rng(1)
    for _ in range(20):
        v_x, v_y, r, d = 20 * rng.random() + 5, rng.normal(), rng.normal(0, 0.5), rng.normal(0, 0.1)
        fxf, fyf, fxr, fyr = rng.normal(0, 3000, 4)
        st = V.single_track_derivatives(v_x, v_y, r, d, fxf, fyf, fxr, fyr, M, JZ, LF, LR)
        tt = V.two_track_derivatives(v_x, v_y, r, d, fxf / 2, fxf / 2, fxr / 2, fxr / 2,
                                     fyf / 2, fyf / 2, fyr / 2, fyr / 2, M, JZ, LF, LR, TWF, TWR)
        np.testing.assert_allclose(tt, st, rtol=1e-12, atol=1e-12)


def test_two_track_yaw_moment_is_cross_product_of_wheel_forces():
    """(2.7) corrected (ERRATA): M_z = sum r_i x F_i with each wheel force rotated by its steer angle."""
    rng = np.random.default_rng(2)
    pos = V.wheel_positions(LF, LR, TWF, TWR)
    for _ in range(20):
        d = rng.normal(0, 0.2)
        fx, fy = rng.normal(0, 3000, 4), rng.normal(0, 3000, 4)
        steer = np.array([d, d, 0.0, 0.0])
        bx = fx * np.cos(steer) - fy * np.sin(steer)
        by = fx * np.sin(steer) + fy * np.cos(steer)
        mz = np.sum(pos[:, 0] * by - pos[:, 1] * bx)
        assert V.two_track_yaw_moment(d, *fx, *fy, LF, LR, TWF, TWR) == pytest.approx(mz, rel=1e-12, abs=1e-9)
        fxb, fyb = V.two_track_body_forces(d, *fx, *fy)
        assert fxb == pytest.approx(bx.sum()) and fyb == pytest.approx(by.sum())


def test_free_motion_is_a_rotation_of_the_velocity():
    """No forces: |v| is conserved and the velocity vector turns at -psi' in the body frame."""
    d = V.two_track_derivatives(10.0, 2.0, 0.5, 0.0, *([0.0] * 8), M, JZ, LF, LR, TWF, TWR)
    assert d[0] * 10.0 + d[1] * 2.0 == pytest.approx(0.0)
    assert d[2] == 0.0


def test_actuator_lags():
    assert V.steer_lag_derivative(0.0, 0.1, 0.15) == pytest.approx(0.1 / 0.15)
    assert V.accel_lag_derivative(-2.0, -6.0, 0.15) == pytest.approx(-4.0 / 0.15)
    # exact step: after one time constant 63.2 % of the step
    assert V.first_order_lag_step(0.0, 1.0, 0.15, 0.15) == pytest.approx(1 - np.exp(-1))
    sol = solve_ivp(lambda t, y: [V.steer_lag_derivative(y[0], 0.2, 0.15)], (0, 0.3), [0.0], rtol=1e-10)
    assert sol.y[0, -1] == pytest.approx(V.first_order_lag_step(0.0, 0.2, 0.15, 0.3), rel=1e-6)
