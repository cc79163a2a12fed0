"""The EKF steps of ch. 4.5: discretisation (4.34)-(4.37), noise matrices (D.1)-(D.4) and the
update with the cross-covariance of input and measurement noise (4.38)-(4.40)."""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from evade.jit import kernel
from evade.linalg import matmul_abt, matmul_small, solve_spd_right, symmetrise_in_place
from evade.vse.layout import (NU, NW, NX, NY, W_AX, W_AY, W_STEER, W_THETA_FX, W_THETA_FY, X_THETA_FX,
                              X_THETA_FY, Y_AX, Y_AY, Z_U)


class NoiseMatrices(NamedTuple):
    """Continuous Q (D.1), R (D.2) diagonal and the cross-covariance S per unit 1/sqrt(T_s) (D.3)-(D.4)."""

    q_c: np.ndarray        # (NW, NW), rows/columns in the W_* layout
    r_diag: np.ndarray     # (NY,), Y_* layout
    s_unit: np.ndarray     # (NW, NY)

@kernel
def discrete_transition(a_c, dt):
    """F_k = I + A T_s + (A T_s)^2 / 2 of the linearised model (4.34)."""
    ad = a_c * dt
    f = matmul_small(ad, ad)
    for i in range(NX):
        for j in range(NX):
            f[i, j] = ((1.0 if i == j else 0.0) + ad[i, j]) + 0.5 * f[i, j]
    return f


@kernel
def noise_input_matrix(dfz, dt, theta_per_step):
    """G_k of (4.34): T_s df/du for the input noise (4.31), and for the random walks (4.16)-(4.17)
    either T_s (continuous white noise: theta variance T_s sigma^2 per step with Q_k = Q/T_s) or
    sqrt(T_s) (``theta_per_step``: sigma_Q,theta is the std of the random walk per step)."""
    g = np.zeros((NX, NW))
    for a in range(NX):
        for j in range(NU):
            g[a, W_STEER + j] = dfz[a, Z_U + j] * dt
    g_theta = math.sqrt(dt) if theta_per_step else dt
    g[X_THETA_FX, W_THETA_FX] = g_theta
    g[X_THETA_FY, W_THETA_FY] = g_theta
    return g


@kernel
def kalman_update_cross(x, p, innov, h, r, g, s):
    """EKF update with cross-covariance S_k = E[w v^T] of input and measurement noise (4.38)-(4.40).

    Written for few temporaries (the estimator runs it at every step): the same sums in the same
    order as the plain expressions in the comments, so the same bits."""
    n, m = x.shape[0], h.shape[0]
    gs = matmul_small(g, s)
    k_num = matmul_abt(p, h)                                 # P H^T + G S_k
    for i in range(n):
        for j in range(m):
            k_num[i, j] += gs[i, j]
    hgs = matmul_small(h, gs)
    s_innov = matmul_abt(matmul_small(h, p), h)              # H P H^T + R + H G S_k + (H G S_k)^T
    for i in range(m):
        for j in range(m):
            s_innov[i, j] = ((s_innov[i, j] + r[i, j]) + hgs[i, j]) + hgs[j, i]
    symmetrise_in_place(s_innov)
    k = solve_spd_right(k_num, s_innov)                      # (4.38)
    x_new = np.empty(n)
    for i in range(n):                                       # (4.39) x + K innov
        acc = 0.0
        for j in range(m):
            kij = k[i, j]
            if kij != 0.0:
                acc += kij * innov[j]
        x_new[i] = x[i] + acc
    ikh = matmul_small(k, h)                                 # (4.40) (I - K H) P - K (G S_k)^T
    for i in range(n):
        for j in range(n):
            ikh[i, j] = (1.0 if i == j else 0.0) - ikh[i, j]
    p_new = matmul_small(ikh, p)
    kgs = matmul_abt(k, gs)
    for i in range(n):
        for j in range(n):
            p_new[i, j] -= kgs[i, j]
    return x_new, symmetrise_in_place(p_new)


def noise_matrices(profile) -> NoiseMatrices:
    """Continuous Q (D.1), R (D.2) diagonal and the cross-covariance S (D.3)-(D.4) of Table D.1.

    S is returned per unit 1/sqrt(T_s): with Q_k = Q/T_s, sigma_Qk = sigma_Q / sqrt(T_s), so
    S_k = S / sqrt(T_s) (see :func:`cross_covariance`).
    """
    c = profile["vse"]
    sq = np.array([c["sigma_q_steer_rad"]] + [c["sigma_q_wheel_speed_mps"]] * 4
                  + [c["sigma_q_a_x_mps2"], c["sigma_q_a_y_mps2"], c["sigma_q_theta_fx"], c["sigma_q_theta_fy"]])
    sr = np.array([c["sigma_r_a_x_mps2"], c["sigma_r_a_y_mps2"], c["sigma_r_yaw_rate_radps"],
                   c["sigma_r_v_cg_mps"], c["sigma_r_theta_fx"], c["sigma_r_theta_fy"]])
    s = np.zeros((NW, NY))
    s[W_AX, Y_AX] = sq[W_AX] * sr[Y_AX]      # (D.3) without the 1/sqrt(T_s) of sigma_Qk
    s[W_AY, Y_AY] = sq[W_AY] * sr[Y_AY]      # (D.4)
    return NoiseMatrices(np.diag(sq**2), sr**2, s)


@kernel
def cross_covariance(s_unit: np.ndarray, dt: float) -> np.ndarray:
    """S_k = E[w_k v_k^T] with sigma_Qk = sigma_Q / sqrt(T_s), sigma_Rk = sigma_R (D.3)-(D.4)."""
    return s_unit / math.sqrt(dt)
