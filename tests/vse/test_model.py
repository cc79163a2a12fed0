"""Estimator model (4.6)-(4.28): analytic Jacobians against finite differences; update and
observability algebra against independent formulations."""

from __future__ import annotations

import numpy as np
import pytest

from evade import vse
from evade.profile import defaults

# accel_without_angular_acceleration = true: h_1, h_2 include -psi'' x r
PROF = defaults().overlay({"vse": {"accel_without_angular_acceleration": True}}, "test")
PROF_CG = defaults()    # the default: (4.23)-(4.24) as printed

# (x, u) operating points: x = [v_x, v_y, psi', theta_Fx, theta_Fy], u = [delta, v^w x4, a_x, a_y]
LINEAR = [
    ([20.0, 0.1, 0.05, 1.0, 1.0], [0.01, 20.05, 20.1, 20.0, 20.1, 0.2, 1.0]),
    ([15.0, -0.2, -0.1, 0.9, 1.1], [-0.02, 15.0, 14.9, 15.1, 15.05, -0.5, -1.5]),
]
SATURATED = [   # slip angles and slip ratios beyond alpha_max = 7 deg and lambda_max = 0.2
    ([18.0, -1.0, 0.8, 1.0, 0.8], [0.25, 18.0, 19.0, 23.0, 24.0, 3.0, 9.5]),
    ([25.0, 3.0, -0.4, 1.1, 0.6], [-0.1, 19.0, 18.5, 19.5, 19.0, -9.0, -9.0]),
]


def _stack(m):
    return np.vstack([np.hstack([m["A"], m["B"]]), np.hstack([m["H"], m["D"]])])


def _fd_jacobian(x, u, prof=PROF):
    z = np.concatenate([x, u]).astype(float)
    cols = []
    for j in range(z.size):
        h = 1e-6 * max(1.0, abs(z[j]))
        zp, zm = z.copy(), z.copy()
        zp[j] += h
        zm[j] -= h
        a, b = vse.estimator_model(zp[:5], zp[5:], prof), vse.estimator_model(zm[:5], zm[5:], prof)
        cols.append((np.concatenate([a["f"], a["h"]]) - np.concatenate([b["f"], b["h"]])) / (2 * h))
    return np.array(cols).T


@pytest.mark.parametrize("prof", [PROF, PROF_CG], ids=["h_with_tangential", "h_as_printed"])
@pytest.mark.parametrize("x,u", LINEAR + SATURATED)
def test_jacobians_match_finite_differences(x, u, prof):
    m = vse.estimator_model(x, u, prof)
    jac, fd = _stack(m), _fd_jacobian(x, u, prof)
    np.testing.assert_allclose(jac, fd, rtol=1e-5, atol=1e-6 * np.abs(fd).max())


def test_measurement_model_adds_the_missing_tangential_acceleration():
    """h_2(with) - h_2(as printed) = -r_x psi'' with psi'' = f_3 (IMU behind CG, r_x = 1.44 m)."""
    x, u = SATURATED[0]
    with_t, as_printed = vse.estimator_model(x, u, PROF), vse.estimator_model(x, u, PROF_CG)
    r = PROF["mounting"]["r_imu_cg_b_m"]
    assert with_t["h"][1] - as_printed["h"][1] == pytest.approx(-r[0] * as_printed["f"][2])
    assert with_t["h"][0] - as_printed["h"][0] == pytest.approx(-r[1] * as_printed["f"][2])
    np.testing.assert_array_equal(with_t["f"], as_printed["f"])


def test_operating_points_cover_both_tyre_regions():
    alpha_max, lambda_max = PROF["tyre"]["alpha_max_rad"], PROF["tyre"]["lambda_max"]
    for x, u in LINEAR:
        m = vse.estimator_model(x, u, PROF)
        assert np.all(np.abs(m["alpha"]) < 0.3 * alpha_max) and np.all(np.abs(m["lambda"]) < 0.3 * lambda_max)
    sat = [vse.estimator_model(x, u, PROF) for x, u in SATURATED]
    assert any(np.any(np.abs(m["alpha"]) > alpha_max) for m in sat)
    assert any(np.any(np.abs(m["lambda"]) > lambda_max) for m in sat)


def test_adaptation_states_scale_the_forces(slip_wheel_speeds):
    x = [20.0, 0.3, 0.3, 1.0, 1.0]
    u = [0.1, *slip_wheel_speeds(x, 0.1, [0.0] * 4, PROF), 0.0, 6.0]     # lambda = 0: F_x = 0
    m1 = vse.estimator_model(x, u, PROF_CG)
    m2 = vse.estimator_model([*x[:3], 1.0, 0.5], u, PROF_CG)
    assert abs(m1["h"][1]) > 3.0
    assert m2["h"][1] == pytest.approx(0.5 * m1["h"][1], rel=1e-12)      # (4.14), (4.24)
    u2 = [0.1, *slip_wheel_speeds(x, 0.1, [0.05] * 4, PROF), 0.0, 6.0]
    m3 = vse.estimator_model(x, u2, PROF_CG)
    m4 = vse.estimator_model([*x[:3], 0.5, 1.0], u2, PROF_CG)
    # theta_Fx scales the longitudinal forces only (4.9); the ellipse (4.15) uses f_x, not F_x:
    # h_1 is affine in theta_Fx
    m0 = vse.estimator_model([*x[:3], 0.0, 1.0], u2, PROF_CG)
    assert abs(m3["h"][0] - m0["h"][0]) > 1.0
    assert m4["h"][0] == pytest.approx(0.5 * (m3["h"][0] + m0["h"][0]), rel=1e-12)


def test_rk4_converges_with_fourth_order():
    x = np.array([20.0, 0.5, 0.3, 1.0, 1.0])
    u = np.array([0.05, 20.2, 20.6, 20.1, 20.5, 0.5, 6.0])
    par, tp = vse.pack_parameters(PROF)
    ref = x.copy()
    for _ in range(1000):
        ref = vse.rk4_step(ref, u, par, tp, 1e-4)
    errs = []
    for n in (5, 10):
        y = x.copy()
        for _ in range(n):
            y = vse.rk4_step(y, u, par, tp, 0.1 / n)
        errs.append(np.abs(y - ref).max())
    assert errs[0] / errs[1] == pytest.approx(16.0, rel=0.3)


def test_cross_covariance_update_is_gaussian_conditioning():
    """(4.38)-(4.40) equal conditioning the joint Gaussian of (x_k, y_k) when w_(k-1) and v_k
    are correlated: Cov(x, y) = P H^T + G S, Cov(y) = H P H^T + R + H G S + S^T G^T H^T."""
    rng = np.random.default_rng(3)
    for m in (4, 5, 6):
        a = rng.normal(size=(5, 5))
        p = a @ a.T + 0.1 * np.eye(5)
        h = rng.normal(size=(m, 5))
        g = rng.normal(size=(5, 9)) * 0.1
        r = np.diag(rng.uniform(0.5, 2.0, m))
        s = np.zeros((9, m))
        s[5, 0], s[6, 1] = 0.3, -0.2
        x = rng.normal(size=5)
        innov = rng.normal(size=m)
        cxy = p @ h.T + g @ s
        cyy = h @ p @ h.T + r + h @ g @ s + s.T @ g.T @ h.T
        x_ref = x + cxy @ np.linalg.solve(cyy, innov)
        p_ref = p - cxy @ np.linalg.solve(cyy, cxy.T)
        x_new, p_new = vse.kalman_update_cross(x, p, innov, h, r, g, s)
        np.testing.assert_allclose(x_new, x_ref, rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(p_new, p_ref, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(p_new, p_new.T)


def test_noise_matrices_follow_table_d1():
    q, r, s = vse.noise_matrices(PROF)
    assert q.shape == (9, 9) and r.shape == (6,) and s.shape == (9, 6)
    assert np.sqrt(q[8, 8]) == pytest.approx(1e-2) and np.sqrt(r[3]) == pytest.approx(1e-2)
    sk = vse.cross_covariance(s, 0.01)
    # (D.3): sigma_Qk,ax sigma_Rk,ax with Q_k = Q/T_s
    assert sk[5, 0] == pytest.approx(0.5 / np.sqrt(0.01) * 0.5)
    assert np.count_nonzero(sk) == 2


def test_observability_condition_matches_svd():
    x, u = [20.0, 0.4, 0.3, 1.0, 1.0], [0.05, 20.3, 20.8, 20.6, 21.2, 1.2, 6.0]
    m = vse.estimator_model(x, u, PROF)
    f = vse.discrete_transition(m["A"], 0.01)
    for rows in ([0, 1, 2, 3], [0, 1, 2, 3, 5], [0, 1, 2, 3, 4]):
        h = m["H"][rows]
        o = np.vstack([h @ np.linalg.matrix_power(f, j) for j in range(5)])      # (4.42)
        assert vse.observability_condition(np.ascontiguousarray(h), f) == pytest.approx(np.linalg.cond(o), rel=1e-6)


def test_jacobi_of_a_stack_gives_the_bits_of_one_matrix_at_a_time():
    """The observability test rotates its three Gramians in turn (eigenvalue_extremes_of_stack_in_place)
    on the promise of the same rotations, so the same bits, as one call per matrix; here on
    Gramians of condition up to 1e12, one already diagonal (converged before the first sweep)."""
    from evade.vse.observability import eigenvalue_extremes_in_place, eigenvalue_extremes_of_stack_in_place

    rng = np.random.default_rng(11)
    for scale in (0.0, 3.0, 6.0, 12.0):
        stack = np.empty((3, 5, 5))
        for b in range(3):
            q, _ = np.linalg.qr(rng.normal(size=(5, 5)))
            stack[b] = (q * 10.0 ** rng.uniform(-scale, 0.0, 5)) @ q.T
            stack[b] = 0.5 * (stack[b] + stack[b].T)
        stack[2] = np.diag(rng.uniform(1.0, 2.0, 5))
        want = [eigenvalue_extremes_in_place(stack[b].copy()) for b in range(3)]
        lo, hi = np.empty(3), np.empty(3)
        eigenvalue_extremes_of_stack_in_place(stack, lo, hi)
        assert [(lo[b], hi[b]) for b in range(3)] == want


def test_theta_fx_unobservable_without_longitudinal_force(slip_wheel_speeds):
    """No longitudinal slip: the theta_Fx column of O vanishes and (4.44), (4.46) fail; with
    drive slip the same operating point has theta_Fx observable."""
    x = np.array([20.0, 0.4, 0.3, 1.0, 1.0])
    c = PROF["vse"]
    for lam, expect_fx in ((0.0, False), (0.04, True)):
        vw = slip_wheel_speeds(x, 0.05, [lam] * 4, PROF)
        m = vse.estimator_model(x, [0.05, *vw, 1.0, 6.0], PROF)
        assert np.allclose(m["lambda"], lam, atol=1e-12)
        f = vse.discrete_transition(m["A"], 0.01)
        obs_fx, obs_fy, n_fxfy, n_fx, n_fy = vse.assess_observability(
            m["H"].copy(), f, c["cond_threshold_fxfy"], c["cond_threshold_fx"], c["cond_threshold_fy"])
        assert obs_fx is expect_fx
        if not expect_fx:
            assert n_fx > 1e3 and n_fxfy > 1e3


@pytest.mark.parametrize("x, u", LINEAR + SATURATED)
def test_angular_term_adds_yaw_acceleration_times_the_lever_arm(x, u):
    """h_1, h_2 with the psi'' x r coefficients (ModelParams.tan_ax_m, tan_ay_m, switched per step
    by with_angular_term) differ from (4.23)-(4.24) by exactly -(psi'' e_z x r_IMU,CG) with
    psi'' = f_3, and the named rows of the layout are the ones that change."""
    from evade.vse.layout import X_YAW_RATE, Y_AX, Y_AY, Y_V_CG, Y_YAW_RATE
    from evade.vse.model import new_workspace, model_eval, with_angular_term
    par, tp = vse.pack_parameters(PROF, angular_term=True)
    r_b = np.asarray(PROF["mounting"]["r_imu_cg_b_m"], float)
    assert (par.tan_ax_m, par.tan_ay_m) == (-r_b[1], -r_b[0])       # psi'' (r_y, -r_x), r in FLU
    outs = []
    for scale in (0.0, 1.0):
        f, h = np.empty(vse.NX), np.empty(vse.NY)
        model_eval(np.asarray(x, float), np.asarray(u, float), with_angular_term(par, scale), tp, False, f, h,
                   np.empty((1, 1)), np.empty((1, 1)), np.empty(4), np.empty(4), new_workspace())
        outs.append((f, h))
    (f0, h0), (f1, h1) = outs
    np.testing.assert_array_equal(f0, f1)
    assert h1[Y_AX] - h0[Y_AX] == pytest.approx(par.tan_ax_m * f0[X_YAW_RATE], rel=1e-12, abs=1e-12)
    assert h1[Y_AY] - h0[Y_AY] == pytest.approx(par.tan_ay_m * f0[X_YAW_RATE], rel=1e-12, abs=1e-12)
    np.testing.assert_array_equal(h1[[Y_YAW_RATE, Y_V_CG]], h0[[Y_YAW_RATE, Y_V_CG]])


def test_discrete_transition_is_the_second_order_series_of_the_matrix_exponential():
    """(4.34): F_k = I + A T_s + (A T_s)^2 / 2, against numpy on the model's A, and within the
    third-order term of expm(A T_s) (a factor or sign wrong in either term fails both)."""
    from scipy.linalg import expm
    x, u = [20.0, 0.4, 0.3, 1.0, 1.0], [0.05, 20.3, 20.8, 20.6, 21.2, 1.2, 6.0]
    a = np.ascontiguousarray(vse.estimator_model(x, u, PROF)["A"])
    for dt in (0.01, 0.05):
        ad = a * dt
        np.testing.assert_allclose(vse.discrete_transition(a, dt), np.eye(5) + ad + 0.5 * ad @ ad, rtol=1e-14, atol=1e-15)
        third = np.abs(np.linalg.matrix_power(ad, 3)).max()
        assert np.abs(vse.discrete_transition(a, dt) - expm(ad)).max() < third
