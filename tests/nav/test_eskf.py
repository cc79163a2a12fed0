"""Error-state model against finite differences of the mechanisation and measurement functions.

This pins the signs of the garbled (3.26)/(C.11)/(C.12)/(C.15) blocks for the error definition
'estimate = truth + error' (ch. 3.6.1 subtracts the estimated error)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from evade.geo import dcm_from_euler, dcm_from_quat, quat_from_dcm, radii_of_curvature
from evade.nav.eskf import (antenna_position_residual, antenna_velocity_residual, correct_state,
                            course_jacobian, course_residual, error_state_matrix, innovation_nis, kalman_update,
                            position_jacobian, propagate_covariance, noise_input_matrix, velocity_jacobian)
from evade.nav.ins import state_derivative

R_ANT = np.array([0.28, 0.19, -0.88])


def make_state(lat=math.radians(60.0), vel=(30.0, -40.0, 1.5), euler=(0.1, -0.15, 2.2),
               b_a=(0.05, -0.02, 0.1), b_w=(0.001, -0.002, 0.003)):
    x = np.zeros(16)
    x[0:3] = lat, math.radians(6.0), 150.0
    x[3:6] = vel
    x[6:10] = quat_from_dcm(dcm_from_euler(*euler))
    x[10:13] = b_a
    x[13:16] = b_w
    return x


def inject(x, dx):
    """Estimate x^ = truth x with error dx (the module's error definition)."""
    r_n, r_e = radii_of_curvature(x[0])
    out = x.copy()
    out[0] = x[0] + dx[0] / (r_n + x[2])
    out[1] = x[1] + dx[1] / ((r_e + x[2]) * math.cos(x[0]))
    out[2] = x[2] - dx[2]
    out[3:6] = x[3:6] + dx[3:6]
    r_hat = Rotation.from_rotvec(dx[6:9]).as_matrix() @ dcm_from_quat(x[6:10])
    out[6:10] = quat_from_dcm(r_hat)
    out[10:13] = x[10:13] + dx[9:12]
    out[13:16] = x[13:16] + dx[12:15]
    return out


def error_of(x_hat, x):
    """Inverse of inject, with the radii at the truth."""
    r_n, r_e = radii_of_curvature(x[0])
    d = np.zeros(15)
    d[0] = (x_hat[0] - x[0]) * (r_n + x[2])
    d[1] = (x_hat[1] - x[1]) * (r_e + x[2]) * math.cos(x[0])
    d[2] = -(x_hat[2] - x[2])
    d[3:6] = x_hat[3:6] - x[3:6]
    d[6:9] = Rotation.from_matrix(dcm_from_quat(x_hat[6:10]) @ dcm_from_quat(x[6:10]).T).as_rotvec()
    d[9:12] = x_hat[10:13] - x[10:13]
    d[12:15] = x_hat[13:16] - x[13:16]
    return d


def error_rate(x, dx, f_meas, w_meas, h=0.05):
    """d/dt of the error when truth and estimate are driven by the same IMU measurement."""
    xh = inject(x, dx)
    fx, fxh = state_derivative(x, f_meas, w_meas), state_derivative(xh, f_meas, w_meas)
    e_p = error_of(xh + h * fxh, x + h * fx)
    e_m = error_of(xh - h * fxh, x - h * fx)
    return (e_p - e_m) / (2 * h)


STEPS = np.array([10.0] * 3 + [1.0] * 3 + [1e-3] * 3 + [0.1] * 3 + [1e-3] * 3)


@pytest.mark.parametrize("case", [
    dict(),
    dict(lat=math.radians(-35.0), vel=(-12.0, 5.0, -0.5), euler=(-0.05, 0.3, -1.0)),
])
def test_error_state_matrix_matches_finite_differences(case):
    x = make_state(**case)
    f_true = np.array([1.5, -6.0, -9.7])
    w_true = np.array([0.05, -0.1, 0.4])
    f_meas = f_true + x[10:13]
    w_meas = w_true + x[13:16]
    F = error_state_matrix(x, f_true, w_true)
    Fn = np.zeros((15, 15))
    for j in range(15):
        d = np.zeros(15)
        d[j] = STEPS[j]
        Fn[:, j] = (error_rate(x, d, f_meas, w_meas) - error_rate(x, -d, f_meas, w_meas)) / (2 * STEPS[j])
    # absolute tolerance per entry: 2 % of the entry plus a floor far below every coupling that
    # matters (earth rate 7e-5 1/s, transport rate ~1e-5 1/s, Coriolis terms)
    tol = 0.02 * np.abs(F) + 2e-7
    bad = np.argwhere(np.abs(F - Fn) > tol)
    assert len(bad) == 0, "F differs at " + ", ".join(f"{i},{j}: {F[i, j]:.3e} vs {Fn[i, j]:.3e}" for i, j in bad)
    # sanity: the finite differences resolved the small blocks (not all zero)
    assert abs(Fn[3, 4]) > 1e-5 and abs(Fn[6, 7]) > 1e-6


def test_sign_of_garbled_blocks_explicitly():
    """The couplings named in ERRATA: dv_dot = -R db_a, deps_dot = -R db_w, F_vv has -2[w_ie x]."""
    x = make_state()
    F = error_state_matrix(x, np.array([0.0, 0.0, -9.8]), np.zeros(3))
    R = dcm_from_quat(x[6:10])
    np.testing.assert_allclose(F[3:6, 9:12], -R)
    np.testing.assert_allclose(F[6:9, 12:15], -R)
    np.testing.assert_allclose(F[0:3, 3:6], np.eye(3))


def residual_all(x, lat_a, lon_a, h_a, v_meas, course, w_meas):
    w_s = w_meas - x[13:16]
    return np.concatenate([
        antenna_position_residual(x, R_ANT, lat_a, lon_a, h_a, np.zeros(3), 0.0),
        antenna_velocity_residual(x, w_s, R_ANT, v_meas, np.zeros(3), 0.0),
        [course_residual(x, course)]])


def test_measurement_jacobians_match_finite_differences():
    x = make_state(euler=(0.05, 0.12, 1.0))
    w_meas = np.array([0.2, -0.3, 0.5]) + x[13:16]
    lat_a, lon_a, h_a = x[0] + 1e-7, x[1] - 2e-7, x[2] + 0.5
    v_meas = x[3:6] + np.array([0.1, -0.2, 0.05])
    course = 1.01
    w_s = w_meas - x[13:16]
    H = np.vstack([position_jacobian(x, R_ANT), velocity_jacobian(x, w_s, R_ANT), course_jacobian(x)])
    y0 = residual_all(x, lat_a, lon_a, h_a, v_meas, course, w_meas)
    Hn = np.zeros_like(H)
    for j in range(15):
        d = np.zeros(15)
        d[j] = STEPS[j] * 1e-2
        yp = residual_all(inject(x, d), lat_a, lon_a, h_a, v_meas, course, w_meas)
        ym = residual_all(inject(x, -d), lat_a, lon_a, h_a, v_meas, course, w_meas)
        Hn[:, j] = (yp - ym) / (2 * d[j])
    np.testing.assert_allclose(H, Hn, atol=2e-6, rtol=1e-4)
    assert np.isfinite(y0).all()
    # the course row is (3.50) [0 0 1] for a level car
    xl = make_state(euler=(0.0, 0.0, 1.0))
    np.testing.assert_allclose(course_jacobian(xl)[0, 6:9], [0.0, 0.0, 1.0], atol=1e-12)


def test_correction_removes_injected_error():
    x = make_state()
    dx = np.array([3.0, -2.0, 1.0, 0.2, -0.1, 0.05, 0.01, -0.02, 0.03, 0.01, 0.02, -0.01, 1e-4, 2e-4, -3e-4])
    xc = correct_state(inject(x, dx), dx)
    e = error_of(xc, x)
    assert np.abs(e[0:3]).max() < 1e-5           # m, second-order terms of the radii only
    assert np.abs(e[3:15]).max() < 1e-6
    assert abs(np.linalg.norm(xc[6:10]) - 1.0) < 1e-14


def test_covariance_propagation_is_phi_p_phit_plus_gqgt():
    x = make_state()
    rng = np.random.default_rng(1)
    A = rng.normal(size=(15, 15))
    P = A @ A.T * 1e-2 + np.eye(15) * 1e-3
    f, w = np.array([1.0, -2.0, -9.8]), np.array([0.1, 0.0, 0.3])
    F = error_state_matrix(x, f, w)
    G = noise_input_matrix(x)
    q = rng.uniform(1e-6, 1e-2, 12)
    dt = 0.01
    phi = np.eye(15) + F * dt
    expected = phi @ P @ phi.T + (G * dt) @ np.diag(q / dt) @ (G * dt).T      # Q_k = Q / T_s
    got = propagate_covariance(P, F, G, q, np.zeros(6), dt)
    np.testing.assert_allclose(got, expected, rtol=1e-12, atol=1e-15)


def test_joseph_update_equals_standard_form_and_stays_spd():
    rng = np.random.default_rng(2)
    A = rng.normal(size=(15, 15))
    P = A @ A.T + np.eye(15)
    H = rng.normal(size=(7, 15))
    R = np.diag(rng.uniform(0.1, 1.0, 7))
    dy = rng.normal(size=7)
    dx, Pn = kalman_update(P, H, R, dy, P)
    K = P @ H.T @ np.linalg.inv(H @ P @ H.T + R)                  # (3.39)
    np.testing.assert_allclose(dx, K @ dy, rtol=1e-9)             # (3.40)
    np.testing.assert_allclose(Pn, (np.eye(15) - K @ H) @ P, rtol=1e-8, atol=1e-10)   # (3.41)
    assert np.array_equal(Pn, Pn.T)
    assert np.linalg.eigvalsh(Pn).min() > 0


@pytest.mark.parametrize("m, n", [(1, 16), (3, 16), (7, 16), (3, 35)])
def test_update_loops_equal_the_dense_joseph_form_with_a_sparse_h_and_a_delayed_c(m, n):
    """kalman_update and innovation_nis are written as loops over the few rows of H (skipping its
    zeros) and P - K (H P), A + (K R - A H^T) K^T: the same numbers as numpy's dense products of
    (3.39)-(3.41) in Joseph form, also for the delayed form with C != P (3.43)-(3.45)."""
    rng = np.random.default_rng(m * 100 + n)
    A = rng.normal(size=(n, n))
    P = A @ A.T + np.eye(n)
    C = P + 0.1 * np.diag(rng.uniform(0.0, 1.0, n))        # a covariance other than P (3.46)
    H = rng.normal(size=(m, n)) * (rng.uniform(size=(m, n)) < 0.4)   # sparse, as the Jacobians are
    H[:, 0] += 1.0
    R = np.diag(rng.uniform(0.1, 1.0, m))
    dy = rng.normal(size=m)
    for c in (P, C):
        S = H @ c @ H.T + R
        K = c @ H.T @ np.linalg.inv(S)
        ikh = np.eye(n) - K @ H
        dx, Pn = kalman_update(P, H, R, dy, c)
        np.testing.assert_allclose(dx, K @ dy, rtol=1e-10, atol=1e-13)
        np.testing.assert_allclose(Pn, ikh @ P @ ikh.T + K @ R @ K.T, rtol=1e-10, atol=1e-12)
        assert np.array_equal(Pn, Pn.T)
        assert innovation_nis(c, H, R, dy) == pytest.approx(float(dy @ np.linalg.solve(S, dy)), rel=1e-12)


@pytest.mark.parametrize("m", [1, 2, 3])
def test_the_update_in_the_leading_rows_of_a_larger_scratch_equals_its_own(m):
    """The vehicle and GNSS updates run kalman_update_into and innovation_nis_into in the leading
    rows of one scratch for the most rows (UpdateWork of 7 rows here): the same bits as a scratch
    of exactly m rows (the wrappers), and the dense Joseph form; the scratch's stale contents from
    an earlier, larger update do not leak in."""
    from evade.nav.eskf import innovation_nis_into, kalman_update_into, update_work
    n = 16
    rng = np.random.default_rng(m)
    A = rng.normal(size=(n, n))
    P = A @ A.T + np.eye(n)
    H = rng.normal(size=(m, n)) * (rng.uniform(size=(m, n)) < 0.4)
    H[:, 0] += 1.0
    R = np.diag(rng.uniform(0.1, 1.0, m))
    dy = rng.normal(size=m)
    w = update_work(7, n)
    H7, R7 = rng.normal(size=(7, n)), np.diag(rng.uniform(0.1, 1.0, 7))
    kalman_update_into(P, H7, R7, rng.normal(size=7), P, np.empty(n), np.empty((n, n)), w)   # stale rows
    dx, Pn = np.empty(n), np.empty((n, n))
    kalman_update_into(P, H, R, dy, P, dx, Pn, w)
    dx_own, Pn_own = kalman_update(P, H, R, dy, P)
    assert np.array_equal(dx, dx_own) and np.array_equal(Pn, Pn_own)
    assert innovation_nis_into(P, H, R, dy, w) == innovation_nis(P, H, R, dy)
    S = H @ P @ H.T + R
    K = P @ H.T @ np.linalg.inv(S)
    ikh = np.eye(n) - K @ H
    np.testing.assert_allclose(Pn, ikh @ P @ ikh.T + K @ R @ K.T, rtol=1e-10, atol=1e-12)
    assert innovation_nis_into(P, H, R, dy, w) == pytest.approx(float(dy @ np.linalg.solve(S, dy)), rel=1e-12)
