"""The EKF steps of ch. 4.5: discretisation (4.34)-(4.37), noise matrices (D.1)-(D.4) and the
update with the cross-covariance of input and measurement noise (4.38)-(4.40)."""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from evade.jit import kernel
from evade.linalg import matmul_small, solve_spd_right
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
    return np.eye(NX) + ad + 0.5 * matmul_small(ad, ad)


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
    """EKF update with cross-covariance S_k = E[w v^T] of input and measurement noise (4.38)-(4.40)."""
    gs = matmul_small(g, s)
    ht = h.T.copy()
    k_num = matmul_small(p, ht) + gs
    hgs = matmul_small(h, gs)
    s_innov = matmul_small(matmul_small(h, p), ht) + r + hgs + hgs.T
    s_innov = 0.5 * (s_innov + s_innov.T)
    k = solve_spd_right(k_num, s_innov)                      # (4.38)
    x_new = x + matmul_small(k, innov.reshape(-1, 1))[:, 0]            # (4.39)
    p_new = matmul_small(np.eye(x.shape[0]) - matmul_small(k, h), p) - matmul_small(k, gs.T.copy())   # (4.40)
    p_new = 0.5 * (p_new + p_new.T)
    return x_new, p_new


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
