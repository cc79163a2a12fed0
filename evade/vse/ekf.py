"""The EKF steps of ch. 4.5: discretisation (4.34)-(4.37), noise matrices (D.1)-(D.4) and the
update with the cross-covariance of input and measurement noise (4.38)-(4.40)."""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from evade.jit import kernel
from evade.linalg import leading_block, matmul_abt_into, matmul_small_into, solve_spd_right_into, symmetrise
from evade.vse.layout import (NU, NW, NX, NY, W_AX, W_AY, W_STEER, W_THETA_FX, W_THETA_FY, X_THETA_FX,
                              X_THETA_FY, Y_AX, Y_AY, Z_U)


class NoiseMatrices(NamedTuple):
    """Continuous Q (D.1), R (D.2) diagonal and the cross-covariance S per unit 1/sqrt(T_s) (D.3)-(D.4)."""

    q_c: np.ndarray        # (NW, NW), rows/columns in the W_* layout
    r_diag: np.ndarray     # (NY,), Y_* layout
    s_unit: np.ndarray     # (NW, NY)

class PredictionScratch(NamedTuple):
    """The intermediate matrices of one prediction (4.34)-(4.37) (new_prediction_scratch)."""

    ad: np.ndarray         # (NX, NX) A T_s of (4.34)
    q_k: np.ndarray        # (NW, NW) Q_k = Q / T_s
    fp: np.ndarray         # (NX, NX) F P
    gq: np.ndarray         # (NX, NW) G Q_k
    gqg: np.ndarray        # (NX, NX) G Q_k G^T


@kernel
def new_prediction_scratch():
    return PredictionScratch(np.empty((NX, NX)), np.empty((NW, NW)), np.empty((NX, NX)), np.empty((NX, NW)),
                             np.empty((NX, NX)))


class UpdateScratch(NamedTuple):
    """Room for the intermediate matrices of one update (4.38)-(4.40) of n states with up to m_max
    rows (new_update_scratch); kalman_update_cross_into takes the leading n x m of the flat ones
    (linalg.leading_block: C-contiguous like the arrays they replace)."""

    gs: np.ndarray         # (n m_max,) G S_k, n x m
    k_num: np.ndarray      # (n m_max,) P H^T + G S_k, n x m
    hgs: np.ndarray        # (m_max^2,) H G S_k, m x m
    hp: np.ndarray         # (m_max, n) H P
    s_innov: np.ndarray    # (m_max^2,) the innovation covariance, m x m
    low: np.ndarray        # (m_max^2,) its Cholesky factor, m x m
    z: np.ndarray          # (m_max,)
    gain: np.ndarray       # (n m_max,) K, n x m
    ikh: np.ndarray        # (n, n) I - K H
    p_new: np.ndarray      # (n, n)
    kgs: np.ndarray        # (n, n) K (G S_k)^T


@kernel
def new_update_scratch(n, m_max):
    return UpdateScratch(np.empty(n * m_max), np.empty(n * m_max), np.empty(m_max * m_max), np.empty((m_max, n)),
                         np.empty(m_max * m_max), np.empty(m_max * m_max), np.empty(m_max), np.empty(n * m_max),
                         np.empty((n, n)), np.empty((n, n)), np.empty((n, n)))


@kernel(refcounted=False)
def discrete_transition_into(a_c, dt, ad, out):
    """out <- F_k = I + A T_s + (A T_s)^2 / 2 of the linearised model (4.34); ``ad`` (n, n) scratch
    receives A T_s."""
    n = a_c.shape[0]
    for i in range(n):
        for j in range(n):
            ad[i, j] = a_c[i, j] * dt
    matmul_small_into(ad, ad, out)
    for i in range(n):
        for j in range(n):
            out[i, j] = ((1.0 if i == j else 0.0) + ad[i, j]) + 0.5 * out[i, j]


@kernel
def discrete_transition(a_c, dt):
    """F_k = I + A T_s + (A T_s)^2 / 2 of the linearised model (4.34) (discrete_transition_into
    into a new array)."""
    n = a_c.shape[0]
    f = np.empty((n, n))
    discrete_transition_into(a_c, dt, np.empty((n, n)), f)
    return f


@kernel(refcounted=False)
def noise_input_matrix_into(dfz, dt, theta_per_step, g):
    """g <- G_k of (4.34): T_s df/du for the input noise (4.31), and for the random walks
    (4.16)-(4.17) either T_s (continuous white noise: theta variance T_s sigma^2 per step with
    Q_k = Q/T_s) or sqrt(T_s) (``theta_per_step``: sigma_Q,theta is the std of the random walk per
    step)."""
    g[:, :] = 0.0
    for a in range(NX):
        for j in range(NU):
            g[a, W_STEER + j] = dfz[a, Z_U + j] * dt
    g_theta = math.sqrt(dt) if theta_per_step else dt
    g[X_THETA_FX, W_THETA_FX] = g_theta
    g[X_THETA_FY, W_THETA_FY] = g_theta


@kernel
def noise_input_matrix(dfz, dt, theta_per_step):
    """G_k of (4.34) (noise_input_matrix_into into a new array)."""
    g = np.empty((NX, NW))
    noise_input_matrix_into(dfz, dt, theta_per_step, g)
    return g


@kernel(refcounted=False)
def kalman_update_cross_into(x, p, innov, h, r, g, s, sc):
    """EKF update with cross-covariance S_k = E[w v^T] of input and measurement noise (4.38)-(4.40),
    x and p updated in place, the intermediates in ``sc`` (new_update_scratch, at least m = rows of
    h); the same sums in the same order as the plain expressions in the comments, so the same bits."""
    n, m = x.shape[0], h.shape[0]
    gs = leading_block(sc.gs, n, m)
    k_num = leading_block(sc.k_num, n, m)
    hgs = leading_block(sc.hgs, m, m)
    hp = sc.hp[:m]
    s_innov = leading_block(sc.s_innov, m, m)
    k = leading_block(sc.gain, n, m)
    matmul_small_into(g, s, gs)
    matmul_abt_into(p, h, k_num)                             # P H^T + G S_k
    for i in range(n):
        for j in range(m):
            k_num[i, j] += gs[i, j]
    matmul_small_into(h, gs, hgs)
    matmul_small_into(h, p, hp)
    matmul_abt_into(hp, h, s_innov)                          # H P H^T + R + H G S_k + (H G S_k)^T
    for i in range(m):
        for j in range(m):
            s_innov[i, j] = ((s_innov[i, j] + r[i, j]) + hgs[i, j]) + hgs[j, i]
    symmetrise(s_innov)
    solve_spd_right_into(k_num, s_innov, leading_block(sc.low, m, m), sc.z[:m], k)   # (4.38)
    for i in range(n):                                       # (4.39) x + K innov
        acc = 0.0
        for j in range(m):
            kij = k[i, j]
            if kij != 0.0:
                acc += kij * innov[j]
        x[i] = x[i] + acc
    ikh = sc.ikh
    matmul_small_into(k, h, ikh)                             # (4.40) (I - K H) P - K (G S_k)^T
    for i in range(n):
        for j in range(n):
            ikh[i, j] = (1.0 if i == j else 0.0) - ikh[i, j]
    p_new = sc.p_new
    matmul_small_into(ikh, p, p_new)
    kgs = sc.kgs
    matmul_abt_into(k, gs, kgs)
    for i in range(n):
        for j in range(n):
            p[i, j] = p_new[i, j] - kgs[i, j]
    symmetrise(p)


@kernel
def kalman_update_cross(x, p, innov, h, r, g, s):
    """EKF update with cross-covariance (4.38)-(4.40) (kalman_update_cross_into on copies):
    returns the posterior x, P."""
    x_new = x.copy()
    p_new = p.copy()
    kalman_update_cross_into(x_new, p_new, innov, h, r, g, s, new_update_scratch(x.shape[0], h.shape[0]))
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


@kernel(refcounted=False)
def cross_covariance_into(s_unit, dt, out):
    """out <- S_k = E[w_k v_k^T] with sigma_Qk = sigma_Q / sqrt(T_s), sigma_Rk = sigma_R (D.3)-(D.4)."""
    sq = math.sqrt(dt)
    for i in range(s_unit.shape[0]):
        for j in range(s_unit.shape[1]):
            out[i, j] = s_unit[i, j] / sq


@kernel
def cross_covariance(s_unit: np.ndarray, dt: float) -> np.ndarray:
    """S_k of (D.3)-(D.4) (cross_covariance_into into a new array)."""
    out = np.empty(s_unit.shape)
    cross_covariance_into(s_unit, dt, out)
    return out
