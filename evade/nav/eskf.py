"""Loosely coupled error-state Kalman filter (ch. 3.5, 3.6, app. C.4).

Error state (3.27), 15 entries::

    E_POS  dx[0:3]   delta p^n   position error in the local n-frame, NED [m]    (3.24)
    E_VEL  dx[3:6]   delta v^n   velocity error, NED [m/s]
    E_ATT  dx[6:9]   delta eps   attitude error [rad]                           (3.25)
    E_BA   dx[9:12]  delta b_a   accelerometer bias error [m/s^2]
    E_BW   dx[12:15] delta b_w   gyro bias error [rad/s]
    E_SW   dx[15]    delta s_w   rear-axle wheel-speed scale-factor error [-]  (only with
                                 nav.wheel_aiding; evade.nav.aid, not in the thesis)
    E_SFA  dx[16:19] delta s_a   accelerometer scale-factor errors [-]          | only with
    E_SFW  dx[19:22] delta s_w   gyro scale-factor errors [-]                   | nav.imu_error_states
    E_MA   dx[22:25] delta m_a   accelerometer non-orthogonality [rad]          | (evade.nav.ins,
    E_MW   dx[25:31] delta m_w   gyro misalignment [rad]                        | docs/nav.md)
    E_LA   dx[31:34] delta r_A   GNSS antenna lever-arm correction [m]          | (= "all")
    E_TO   dx[34]    delta t_G   IMU-GNSS time offset [s]                       | (= "all_time_offset")

The filter runs with 15 entries (the thesis' filter) or, with the wheel-speed scale factor, 16,
or with the IMU error states 22 (scale factors), 31 (and misalignment) or 34 (and lever arm; the wheel-speed slot is
then always there): every kernel takes the size from its arrays (``n_err_of(x) = len(x) - 1``, the quaternion holding
four numbers for three errors), so the 15-state filter is the thesis' one exactly.

The covariance P and the Jacobians use the same offsets (``P[E_VEL:E_VEL + 3, E_ATT:E_ATT + 3]``);
the full state x uses those of evade.nav.ins (``I_*``).

Error definition (fixed by the correction of ch. 3.6.1, which *subtracts* the estimate):
estimate = truth + error, i.e. ``lat^ = lat + dp_n/(R_n+h)``, ``lon^ = lon + dp_e/((R_e+h)cos lat)``,
``h^ = h - dp_d`` (height up), ``v^ = v + dv``, ``R^_b^n = (I + [d eps x]) R_b^n`` (so that
(3.56)-(3.58) remove it), ``b^ = b + db``. The blocks of the garbled (3.26)/(C.11)/(C.12)/(C.15)
follow from this definition; tests/nav/test_eskf.py checks every block against finite
differences of the mechanisation (evade.nav.ins.state_derivative).

Process noise w = [n_a, n_w, n_ba, n_bw] (3.28) with the continuous covariance Q of Table C.1.
Discretisation as in the thesis: F_k = I + F T_s, G_k = G T_s and Q_k = Q / T_s (3.38, C.5), so
that G_k Q_k G_k^T = G Q G^T T_s, i.e. the table's standard deviations are noise densities
(per sqrt(Hz)). The noise vector's offsets are W_ACC, W_GYRO, W_BA, W_BW, and for the states after
E_SW one random walk each (W = N_NOISE + E - N_ERR).

Gauss-Markov biases (nav.bias_model = "gauss_markov", not in the thesis): each bias obeys
b_dot = -b / tau + w, E[w w^T] = q_c = 2 sigma_b^2 / tau, stationary standard deviation sigma_b
(the bias instability). Its exact discretisation, phi = exp(-T_s/tau) and
Q_d = sigma_b^2 (1 - exp(-2 T_s/tau)) (:func:`gauss_markov_transition`,
:func:`gauss_markov_variance`), replaces the bias rows of F_k and G_k Q_k G_k^T; tau -> infinity
with q_c fixed gives the random walk (Q_d = q_c T_s). The kernels take the rates 1/tau as
``bias_rate_per_s`` (6,) = [accelerometer x, y, z, gyro x, y, z], 0 for a random walk; the
nominal bias estimate decays with the same phi (estimate and truth follow the same mean).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from evade.geo import (OMEGA_IE_RAD_S, dcm_from_quat, dcm_from_quat_into, earth_rate_n_into, mat_mul3_into,
                       mat_vec3, mat_vec3_into, normal_gravity_dh, quat_from_rotvec, quat_mul, quat_normalise,
                       radii_of_curvature, skew, skew_into, transport_rate_n_into, wrap_pi)
from evade.nav.ins import (I_BA, I_BW, I_HEIGHT, I_LA, I_LAT, I_LON, I_MA, I_MW, I_Q, I_SFA, I_SFW, I_SW, I_TO, I_VEL,
                           MIS_COL, MIS_ROW, N_U, SYM_COL, SYM_ROW, U_F, U_W, MechaniseWork, compensate_imu,
                           compensate_imu_into, imu_error_matrix, mechanise_into, mechanise_work)
from evade.jit import kernel
from evade.linalg import (copy_matrix_into, copy_vector_into, matmul_abt_into, matmul_small_into, solve_spd_right_into,
                          symmetrise)

# offsets into the error state dx, the rows/columns of P and the columns of H (module docstring)
N_ERR = 15
E_POS, E_VEL, E_ATT, E_BA, E_BW = 0, 3, 6, 9, 12
E_SW = 15                 # the wheel-speed scale factor, when the state has it (N_ERR + 1 entries)
E_SFA, E_SFW = 16, 19     # accelerometer / gyro scale-factor errors (nav.imu_error_states)
E_MA, E_MW = 22, 25       # accelerometer (3, symmetric) / gyro (6) misalignment errors
E_LA = 31                 # antenna lever-arm correction (nav.imu_error_states = "all")
E_TO = 34                 # IMU-GNSS time offset (nav.imu_error_states = "all_time_offset")
N_ERR_SCALE, N_ERR_FULL, N_ERR_ALL, N_ERR_TIME = 22, 31, 34, 35
N_NAV_ERR = E_BA          # position, velocity and attitude: the error blocks with non-zero rows of F
# offsets into the process noise w = [n_a, n_w, n_ba, n_bw] (3.28) and the diagonal of Q
N_NOISE = 12
W_ACC, W_GYRO, W_BA, W_BW = 0, 3, 6, 9
W_SW = 12                 # the scale factor's random walk, when q_psd has N_NOISE + 1 entries
W_SFA, W_SFW, W_MA, W_MW = 13, 16, 19, 22   # the IMU error states' random walks (W = N_NOISE + E - N_ERR)


@kernel
def n_err_of(x: np.ndarray) -> int:
    """Error-state size for a full state x: 15, 16 with the wheel-speed scale factor, 22 or 34 with
    the IMU error states (the quaternion holds four numbers for three errors)."""
    return x.shape[0] - 1


@kernel(inline="always")
def position_error_matrix_into(lat: float, height: float, vel_n: np.ndarray, f: np.ndarray) -> None:
    """f = F_p,p (C.13), completed with the v_d and meridian-convergence terms of the same order.

    (C.13) keeps d(dp_n)/d(dp_d) = v_n/(R_n+h), d(dp_e)/d(dp_n) = v_e tan/(R_n+h) and
    d(dp_e)/d(dp_d) = v_e/(R_e+h); the terms -v_d/(R_n+h), -v_d/(R_e+h) - v_n tan/(R_n+h) that
    come from differentiating the radii-scaled position error are added (a few 1e-6 1/s).
    """
    r_n, r_e = radii_of_curvature(lat)
    rn, re = r_n + height, r_e + height
    t = math.tan(lat)
    f[:, :] = 0.0
    f[0, 0] = -vel_n[2] / rn
    f[0, 2] = vel_n[0] / rn
    f[1, 0] = vel_n[1] * t / rn
    f[1, 1] = -vel_n[2] / re - vel_n[0] * t / rn
    f[1, 2] = vel_n[1] / re


@kernel(inline="always")
def earth_rate_lat_matrix_into(lat: float, f: np.ndarray) -> None:
    """f = F_1 = d omega_ie^n / d(lat, lon, h) (C.22)."""
    f[:, :] = 0.0
    f[0, 0] = -OMEGA_IE_RAD_S * math.sin(lat)
    f[2, 0] = -OMEGA_IE_RAD_S * math.cos(lat)


@kernel(inline="always")
def transport_rate_pos_matrix_into(lat: float, height: float, vel_n: np.ndarray, f: np.ndarray) -> None:
    """f = F_2 = d omega_en^n / d(lat, lon, h) (C.23, garbled in the text; height up).

    The radii are held constant (their latitude derivative is of order e^2 and is dropped as in [28]).
    """
    r_n, r_e = radii_of_curvature(lat)
    rn, re = r_n + height, r_e + height
    c = math.cos(lat)
    f[:, :] = 0.0
    f[0, 2] = -vel_n[1] / (re * re)
    f[1, 2] = vel_n[0] / (rn * rn)
    f[2, 0] = -vel_n[1] / (re * c * c)
    f[2, 2] = vel_n[1] * math.tan(lat) / (re * re)


@kernel(inline="always")
def geodetic_rate_matrices_into(lat: float, height: float, f3: np.ndarray, f4: np.ndarray) -> None:
    """f3, f4 = (F_3, F_4): F_3 = d(lat, lon, h) / d(dp^n) (C.24), third entry -1 because evade's
    height points up, and F_4 = d omega_en^n / d v^n (C.25); both scale with the same radii at height."""
    r_n, r_e = radii_of_curvature(lat)
    f3[:, :] = 0.0
    f3[0, 0] = 1.0 / (r_n + height)
    f3[1, 1] = 1.0 / ((r_e + height) * math.cos(lat))
    f3[2, 2] = -1.0
    f4[:, :] = 0.0
    f4[0, 1] = 1.0 / (r_e + height)
    f4[1, 0] = -1.0 / (r_n + height)
    f4[2, 1] = -math.tan(lat) / (r_e + height)


@kernel(inline="always")
def _put3(F: np.ndarray, i0: int, j0: int, m: np.ndarray, scale: float) -> None:
    for i in range(3):
        for j in range(3):
            F[i0 + i, j0 + j] = scale * m[i, j]


class ErrorMatrixWork(NamedTuple):
    """Scratch arrays of :func:`error_state_matrix_into` (:func:`error_matrix_work`)."""

    mat: np.ndarray    # (9, 3, 3): R_b^n, F_1, F_2, F_3, F_4, [v x], three products
    vec: np.ndarray    # (3, 3): omega_ie^n, omega_en^n, one more vector


@kernel
def error_matrix_work() -> ErrorMatrixWork:
    return ErrorMatrixWork(np.empty((9, 3, 3)), np.empty((3, 3)))


@kernel(inline="always")
def error_state_matrix_into(F: np.ndarray, x: np.ndarray, f_star_b: np.ndarray, w_star_b: np.ndarray,
                            work: ErrorMatrixWork) -> None:
    """F = system matrix of the continuous error model (3.26), (C.11)-(C.25) (every entry written).

    Rows/blocks (error definition in the module docstring):
      dp_dot   = F_pp dp + dv                                                     (C.13)
      dv_dot   = F_vp dp + F_vv dv - [R f* x] deps - R db_a                      (C.14)-(C.16)
      deps_dot = F_ep dp + F_ev dv + F_ee deps - R db_w                          (C.17)-(C.19)
    with F_vv = -(2[w_ie x] + [w_en x]) + [v x] F_4 (ERRATA for C.15), F_vp = [v x](2F_1+F_2)F_3
    plus the vertical gravity gradient (not in C.14; -2g/R for the height channel).
    """
    lat, height = x[I_LAT], x[I_HEIGHT]
    v = x[I_VEL:I_VEL + 3]
    m = work.mat
    r, f1, f2, f3, f4, sv, a, b, c = m[0], m[1], m[2], m[3], m[4], m[5], m[6], m[7], m[8]
    w_ie, w_en, w = work.vec[0], work.vec[1], work.vec[2]
    dcm_from_quat_into(x[I_Q:I_Q + 4], r)
    earth_rate_n_into(lat, w_ie)
    transport_rate_n_into(lat, height, v, w_en)
    earth_rate_lat_matrix_into(lat, f1)
    transport_rate_pos_matrix_into(lat, height, v, f2)
    geodetic_rate_matrices_into(lat, height, f3, f4)
    skew_into(v, sv)
    F[:, :] = 0.0                  # the scale factor E_SW, when present, is a random walk: zero row
    position_error_matrix_into(lat, height, v, a)
    _put3(F, E_POS, E_POS, a, 1.0)                                                      # (C.13)
    for i in range(3):
        F[E_POS + i, E_VEL + i] = 1.0
    for i in range(3):
        for j in range(3):
            a[i, j] = 2.0 * f1[i, j] + f2[i, j]
    mat_mul3_into(a, f3, b)
    mat_mul3_into(sv, b, c)
    _put3(F, E_VEL, E_POS, c, 1.0)                                                      # (C.14)
    F[E_VEL + 2, E_POS + 2] += -normal_gravity_dh(lat, height)   # dg_d = dg/dh * dh, dh = -dp_d
    skew_into(w_ie, a)
    skew_into(w_en, b)
    mat_mul3_into(sv, f4, c)
    for i in range(3):
        for j in range(3):
            F[E_VEL + i, E_VEL + j] = -(2.0 * a[i, j] + b[i, j]) + c[i, j]             # (C.15), ERRATA
    mat_vec3_into(r, f_star_b, w)
    skew_into(w, a)
    _put3(F, E_VEL, E_ATT, a, -1.0)                                                     # (C.16)
    _put3(F, E_VEL, E_BA, r, -1.0)
    for i in range(3):
        for j in range(3):
            a[i, j] = f1[i, j] + f2[i, j]
    mat_mul3_into(a, f3, b)
    _put3(F, E_ATT, E_POS, b, -1.0)                                                     # (C.17)
    _put3(F, E_ATT, E_VEL, f4, -1.0)                                                    # (C.18)
    for i in range(3):
        w[i] = w_ie[i] + w_en[i]
    skew_into(w, a)
    _put3(F, E_ATT, E_ATT, a, -1.0)                                                     # (C.19)
    _put3(F, E_ATT, E_BW, r, -1.0)
    if F.shape[0] > E_SFA:
        imu_error_columns(F, x, r, f_star_b, w_star_b)


@kernel
def error_state_matrix(x: np.ndarray, f_star_b: np.ndarray, w_star_b: np.ndarray) -> np.ndarray:
    """System matrix F of the continuous error model (3.26) (:func:`error_state_matrix_into`)."""
    n = n_err_of(x)
    F = np.empty((n, n))
    error_state_matrix_into(F, x, f_star_b, w_star_b, error_matrix_work())
    return F


@kernel
def raw_rate_of(x: np.ndarray, i_scale: int, i_mis: int, v_star: np.ndarray) -> np.ndarray:
    """The bias-free raw sample u = f~ - b_a (or w~ - b_w) behind a compensated one,
    v* = (I - E) u (evade.nav.ins.compensate_imu) solved for u."""
    a = np.eye(3) - imu_error_matrix(x, i_scale, i_mis)
    return np.linalg.solve(a, v_star)


@kernel
def compensation_jacobian(x: np.ndarray, v_star: np.ndarray, accel: bool) -> np.ndarray:
    """d v* / d dx (3 x n_err) of the compensated specific force (``accel``) or rate: with
    v* = (I - E)(v~ - b), estimate = truth + error, dv* = -(I - E^) db - dE u (u = v~ - b^),
    i.e. the bias block -(I - E^) and for the entry E_ij the column -e_i u_j (for the
    accelerometer's symmetric entry E_ij = E_ji: -e_i u_j - e_j u_i). Without the IMU error states
    only the bias block, -I."""
    n = n_err_of(x)
    J = np.zeros((3, n))
    eb = E_BA if accel else E_BW
    if n <= E_SFA:
        for i in range(3):
            J[i, eb + i] = -1.0
        return J
    i_s, i_m = (I_SFA, I_MA) if accel else (I_SFW, I_MW)
    e_s, e_m = (E_SFA, E_MA) if accel else (E_SFW, E_MW)
    e = imu_error_matrix(x, i_s, i_m)
    u = raw_rate_of(x, i_s, i_m, v_star)
    for i in range(3):
        for j in range(3):
            J[i, eb + j] = -((1.0 if i == j else 0.0) - e[i, j])
        J[i, e_s + i] = -u[i]                            # scale factor: E_ii
    if n > E_MA and accel:
        for k in range(3):                               # non-orthogonality: E_ij = E_ji
            J[SYM_ROW[k], e_m + k] = -u[SYM_COL[k]]
            J[SYM_COL[k], e_m + k] = -u[SYM_ROW[k]]
    elif n > E_MA:
        for k in range(6):
            J[MIS_ROW[k], e_m + k] = -u[MIS_COL[k]]      # misalignment: E_ij, i != j
    return J


@kernel(refcounted=True)      # allocates; called by error_state_matrix_into in the NRT-free step
def imu_error_columns(F: np.ndarray, x: np.ndarray, r: np.ndarray, f_star_b: np.ndarray,
                      w_star_b: np.ndarray) -> None:
    """The velocity and attitude rows of F for the IMU error states (docs/nav.md "IMU error model"):
    dv_dot contains R df*, deps_dot contains R dw* (the bias blocks -R db of (C.14), (C.17) are the
    special case dv* = -db), with df*, dw* of :func:`compensation_jacobian`. Overwrites the bias
    blocks (which become -R (I - E^))."""
    for blk in range(2):
        row = E_VEL if blk == 0 else E_ATT
        J = compensation_jacobian(x, f_star_b if blk == 0 else w_star_b, blk == 0)
        c0 = E_BA if blk == 0 else E_BW
        cols = [c0, c0 + 1, c0 + 2]
        e0 = E_SFA if blk == 0 else E_SFW
        for k in range(3):
            cols.append(e0 + k)
        if F.shape[0] > E_MA:
            m0 = E_MA if blk == 0 else E_MW
            for k in range(3 if blk == 0 else 6):
                cols.append(m0 + k)
        for c in cols:
            for i in range(3):
                s = 0.0
                for k in range(3):
                    s += r[i, k] * J[k, c]
                F[row + i, c] = s


# ---------------------------------------------------------------- Gauss-Markov biases

@kernel(inline="always")
def gauss_markov_transition(rate_per_s: float, dt: float) -> float:
    """phi = exp(-dt / tau) of a first-order Gauss-Markov process (rate = 1/tau; 1 for a random walk)."""
    return math.exp(-rate_per_s * dt)


@kernel(inline="always")
def gauss_markov_variance(q_c: float, rate_per_s: float, dt: float) -> float:
    """Q_d = integral_0^dt phi(s)^2 q_c ds = q_c (1 - exp(-2 dt/tau)) tau / 2 of a first-order
    Gauss-Markov process with driving-noise PSD q_c (= sigma_b^2 (1 - phi^2) for q_c = 2 sigma_b^2
    / tau); q_c dt for rate 0 (the random walk, its limit)."""
    if rate_per_s == 0.0:
        return q_c * dt
    return -q_c * math.expm1(-2.0 * rate_per_s * dt) / (2.0 * rate_per_s)


def gauss_markov_psd(sigma_b: float, tau_s: float) -> float:
    """Driving-noise PSD q_c = 2 sigma_b^2 / tau of a first-order Gauss-Markov process with the
    stationary standard deviation sigma_b (bias instability) and correlation time tau."""
    return 2.0 * sigma_b * sigma_b / tau_s


@kernel(inline="always")
def decay_biases(x: np.ndarray, bias_rate_per_s: np.ndarray, dt: float) -> None:
    """Nominal Gauss-Markov biases over dt, in place: b <- phi b (the mean of b_dot = -b/tau)."""
    for i in range(6):
        if bias_rate_per_s[i] != 0.0:
            x[I_BA + i] *= gauss_markov_transition(bias_rate_per_s[i], dt)


@kernel
def discrete_transition(F: np.ndarray, bias_rate_per_s: np.ndarray, dt: float) -> np.ndarray:
    """F_k = I + F dt (3.38) with the bias rows of the Gauss-Markov biases scaled by phi (exactly
    the transition :func:`propagate_covariance_rot` applies; the RTS smoother's Phi)."""
    n = F.shape[0]
    Fk = np.eye(n) + F * dt
    for i in range(6):
        if bias_rate_per_s[i] != 0.0:
            Fk[E_BA + i, :] *= gauss_markov_transition(bias_rate_per_s[i], dt)
    return Fk


@kernel
def noise_input_matrix(x: np.ndarray) -> np.ndarray:
    """G of (3.26)/(3.36): maps w = [n_a, n_w, n_ba, n_bw] (3.28) into the error rates."""
    r = dcm_from_quat(x[I_Q:I_Q + 4].copy())
    n = n_err_of(x)
    G = np.zeros((n, N_NOISE + n - N_ERR))
    G[E_VEL:E_VEL + 3, W_ACC:W_ACC + 3] = r
    G[E_ATT:E_ATT + 3, W_GYRO:W_GYRO + 3] = r
    G[E_BA:E_BA + 3, W_BA:W_BA + 3] = np.eye(3)
    G[E_BW:E_BW + 3, W_BW:W_BW + 3] = np.eye(3)
    for e in range(N_ERR, n):          # the wheel-speed scale factor and the IMU error states
        G[e, N_NOISE + e - N_ERR] = 1.0
    return G


@kernel
def propagate_covariance(P: np.ndarray, F: np.ndarray, G: np.ndarray, q_psd: np.ndarray,
                         bias_rate_per_s: np.ndarray, dt: float) -> np.ndarray:
    """P_k^- = F_k P F_k^T + G_k Q_k G_k^T (3.38) with F_k = I + F dt, G_k = G dt, Q_k = Q/dt.

    G is that of :func:`noise_input_matrix` (rotations for the IMU noise, identities for the bias
    noise), whose rotation blocks are passed on to :func:`propagate_covariance_rot`.
    """
    return propagate_covariance_rot(P, F, G[E_VEL:E_VEL + 3, W_ACC:W_ACC + 3].copy(),
                                    G[E_ATT:E_ATT + 3, W_GYRO:W_GYRO + 3].copy(), q_psd, bias_rate_per_s, dt)


@kernel(inline="always")
def propagate_covariance_rot_into(P: np.ndarray, F: np.ndarray, r_acc: np.ndarray, r_gyro: np.ndarray,
                                  q_psd: np.ndarray, bias_rate_per_s: np.ndarray, dt: float, fp: np.ndarray,
                                  fpf: np.ndarray, out: np.ndarray) -> None:
    """out = P_k^- of (3.38), written out as P + dt (F P + P F^T) + dt^2 F P F^T + dt G Q G^T, using
    that only the first N_NAV_ERR rows of F (position, velocity, attitude) are non-zero (the biases,
    the scale factor and the IMU error states are random walks), skipping its zero entries, and
    G = blockdiag(0, r_acc, r_gyro, I, I[, 1, I]); symmetrised. The size n comes from P (module
    docstring); fp (N_NAV_ERR x n) and fpf (N_NAV_ERR x N_NAV_ERR) are scratch, ``out`` must not
    alias P. Gauss-Markov biases (``bias_rate_per_s`` != 0): their rows and columns scaled by
    phi and Q_d of :func:`gauss_markov_variance` (module docstring), i.e. F_k of
    :func:`discrete_transition`.
    """
    n = P.shape[0]
    m = N_NAV_ERR
    fp[:, :] = 0.0                             # F P, rows of the position, velocity, attitude errors
    for i in range(m):
        for k in range(n):
            a = F[i, k]
            if a != 0.0:
                for j in range(n):
                    fp[i, j] += a * P[k, j]
    fpf[:, :] = 0.0                            # F P F^T
    for j in range(m):
        for k in range(n):
            a = F[j, k]
            if a != 0.0:
                for i in range(m):
                    fpf[i, j] += fp[i, k] * a
    copy_matrix_into(P, out)
    for i in range(m):
        for j in range(n):
            out[i, j] += dt * fp[i, j]
            out[j, i] += dt * fp[i, j]
        for j in range(m):
            out[i, j] += dt * dt * fpf[i, j]
    for blk in range(2):                       # G Q G^T of the IMU noise: velocity, then attitude
        r = r_acc if blk == 0 else r_gyro
        r0 = E_VEL if blk == 0 else E_ATT
        c0 = W_ACC if blk == 0 else W_GYRO
        for i in range(3):
            for j in range(3):
                s = 0.0
                for k in range(3):
                    s += r[i, k] * q_psd[c0 + k] * r[j, k]
                out[r0 + i, r0 + j] += s * dt
    for i in range(6):                         # biases: E_BA, E_BW <- W_BA, W_BW
        e = E_BA + i
        rate = bias_rate_per_s[i]
        if rate != 0.0:                        # Gauss-Markov: phi on the bias row and column
            phi = gauss_markov_transition(rate, dt)
            for j in range(n):
                out[e, j] *= phi
                out[j, e] *= phi
        out[e, e] += gauss_markov_variance(q_psd[W_BA + i], rate, dt)
    for e in range(N_ERR, n):                  # random walks of the scale factor and IMU error states
        out[e, e] += q_psd[N_NOISE + e - N_ERR] * dt
    symmetrise(out)


@kernel
def propagate_covariance_rot(P: np.ndarray, F: np.ndarray, r_acc: np.ndarray, r_gyro: np.ndarray,
                             q_psd: np.ndarray, bias_rate_per_s: np.ndarray, dt: float) -> np.ndarray:
    """P_k^- of (3.38) as a new matrix (:func:`propagate_covariance_rot_into`)."""
    n = P.shape[0]
    out = np.empty((n, n))
    propagate_covariance_rot_into(P, F, r_acc, r_gyro, q_psd, bias_rate_per_s, dt, np.empty((N_NAV_ERR, n)),
                                  np.empty((N_NAV_ERR, N_NAV_ERR)), out)
    return out


# ---------------------------------------------------------------- measurements (3.29)-(3.35), (3.47)-(3.51)

@kernel
def antenna_position_residual(x: np.ndarray, r_imu_ant_b: np.ndarray, lat_a: float, lon_a: float,
                              height_a: float, vel_ant_n: np.ndarray, tau_s: float) -> np.ndarray:
    """Position residual dp_A^n = (IMU position - measured antenna position) in NED + R_b^n r_A (3.34).

    ``tau_s`` = t_valid - t_k >= 0 extrapolates the prediction from the filter step t_k to the
    measurement's validity time with the antenna velocity (refinement of the thesis: without it
    the mean half-step mismatch is 0.07 m at 14 m/s).
    """
    lat, lon, height = x[I_LAT], x[I_LON], x[I_HEIGHT]
    r_n, r_e = radii_of_curvature(lat)
    r = dcm_from_quat(x[I_Q:I_Q + 4].copy())
    d = np.empty(3)
    d[0] = (lat - lat_a) * (r_n + height)
    d[1] = (lon - lon_a) * (r_e + height) * math.cos(lat)
    d[2] = -(height - height_a)
    return d + r @ lever_arm_b(x, r_imu_ant_b) + vel_ant_n * tau_s


@kernel
def lever_arm_b(x: np.ndarray, r_imu_ant_b: np.ndarray) -> np.ndarray:
    """The antenna lever arm the state holds: the profile's, plus the estimated correction x[I_LA:]
    with nav.imu_error_states = "all" (docs/nav.md "IMU error model")."""
    if x.shape[0] > I_LA:
        return r_imu_ant_b + x[I_LA:I_LA + 3]
    return r_imu_ant_b


@kernel
def time_offset_of(x: np.ndarray) -> float:
    """The state's IMU-GNSS time offset dt_G [s] (0 without the state): a GNSS solution stamped
    t_valid is valid at t_valid + dt_G on the IMU's clock."""
    return x[I_TO] if x.shape[0] > I_TO else 0.0


@kernel
def time_offset_columns(H_pos: np.ndarray, H_vel: np.ndarray, vel_ant_n: np.ndarray, acc_n: np.ndarray) -> None:
    """The time offset's column of the position and velocity rows, in place: the prediction is
    extrapolated by v_A (tau + dt_G) and a^n (tau + dt_G), so d dp_A / d ddt_G = v_A and
    d dv_A / d ddt_G = a^n (estimate = truth + error). Nothing without the state."""
    if H_pos.shape[1] > E_TO:
        for i in range(3):
            H_pos[i, E_TO] = vel_ant_n[i]
            H_vel[i, E_TO] = acc_n[i]


@kernel
def antenna_velocity(x: np.ndarray, w_star_b: np.ndarray, r_imu_ant_b: np.ndarray) -> np.ndarray:
    """Antenna velocity v^n + R_b^n (w* x r_A) (3.35)."""
    r = dcm_from_quat(x[I_Q:I_Q + 4].copy())
    return x[I_VEL:I_VEL + 3] + r @ np.cross(w_star_b, lever_arm_b(x, r_imu_ant_b))


@kernel
def antenna_velocity_residual(x: np.ndarray, w_star_b: np.ndarray, r_imu_ant_b: np.ndarray,
                              vel_meas_n: np.ndarray, acc_n: np.ndarray, tau_s: float) -> np.ndarray:
    """Velocity residual dv_A^n = v^n + R_b^n (w* x r_A) - v~_A^n (3.35), extrapolated by acc*tau."""
    return antenna_velocity(x, w_star_b, r_imu_ant_b) + acc_n * tau_s - vel_meas_n


@kernel
def yaw_of(x: np.ndarray) -> float:
    r = dcm_from_quat(x[I_Q:I_Q + 4].copy())
    return math.atan2(r[1, 0], r[0, 0])


@kernel
def course_residual(x: np.ndarray, course: float) -> float:
    """Yaw residual d psi = psi^ - psi~_course (3.51), wrapped to (-pi, pi]."""
    return wrap_pi(yaw_of(x) - course)


@kernel
def position_jacobian(x: np.ndarray, r_imu_ant_b: np.ndarray) -> np.ndarray:
    """Rows of H for the antenna position: [I 0 H_p,eps 0 0], H_p,eps = -[R r_A x] (3.31), (C.26);
    with the lever-arm correction state H_p,r = R."""
    r = dcm_from_quat(x[I_Q:I_Q + 4].copy())
    H = np.zeros((3, n_err_of(x)))
    H[:, E_POS:E_POS + 3] = np.eye(3)
    H[:, E_ATT:E_ATT + 3] = -skew(r @ lever_arm_b(x, r_imu_ant_b))
    if H.shape[1] > E_LA:
        H[:, E_LA:E_LA + 3] = r
    return H


@kernel
def velocity_jacobian(x: np.ndarray, w_star_b: np.ndarray, r_imu_ant_b: np.ndarray) -> np.ndarray:
    """Rows of H for the antenna velocity: [0 I H_v,eps 0 H_v,bw] (3.31), (C.27)-(C.29); with the
    lever-arm correction state H_v,r = R [w* x]."""
    r = dcm_from_quat(x[I_Q:I_Q + 4].copy())
    r_a = lever_arm_b(x, r_imu_ant_b)
    H = np.zeros((3, n_err_of(x)))
    H[:, E_VEL:E_VEL + 3] = np.eye(3)
    H[:, E_ATT:E_ATT + 3] = -skew(r @ np.cross(w_star_b, r_a))
    H[:, E_BW:E_BW + 3] = r @ skew(r_a)
    if H.shape[1] > E_SFA:       # IMU error model: d(R (w* x r_A)) = -R [r_A x] dw*, dw* = J_w dx
        J = compensation_jacobian(x, w_star_b, False)
        H[:, E_BW:E_SW] = -(r @ skew(r_a)) @ np.ascontiguousarray(J[:, E_BW:E_SW])
        H[:, E_SFW:E_SFW + 3] = -(r @ skew(r_a)) @ np.ascontiguousarray(J[:, E_SFW:E_SFW + 3])
        if H.shape[1] > E_MW:
            H[:, E_MW:E_MW + 6] = -(r @ skew(r_a)) @ np.ascontiguousarray(J[:, E_MW:E_MW + 6])
    if H.shape[1] > E_LA:
        H[:, E_LA:E_LA + 3] = r @ skew(w_star_b)
    return H


@kernel
def course_jacobian(x: np.ndarray) -> np.ndarray:
    """Row of H for the course-aided yaw (3.49), (3.50).

    (3.50) gives [0 0 1] for the attitude error; with the n-frame attitude error the exact
    derivative of the yaw is [tan(theta)cos(psi), tan(theta)sin(psi), 1], which reduces to it for
    a level car and is used here.
    """
    r = dcm_from_quat(x[I_Q:I_Q + 4].copy())
    c2 = r[0, 0] ** 2 + r[1, 0] ** 2
    H = np.zeros((1, n_err_of(x)))
    H[0, E_ATT] = -r[2, 0] * r[0, 0] / c2
    H[0, E_ATT + 1] = -r[2, 0] * r[1, 0] / c2
    H[0, E_ATT + 2] = 1.0
    return H


@kernel
def innovation_covariance(C: np.ndarray, H: np.ndarray, R: np.ndarray) -> np.ndarray:
    """S = H C H^T + R (3.40), with explicit loops that skip the zero entries of H."""
    m = H.shape[0]
    HC = np.empty((m, C.shape[0]))
    S = np.empty((m, m))
    matmul_small_into(H, C, HC)
    innovation_covariance_into(HC, H, R, S)
    return S


@kernel(inline="always")
def innovation_covariance_into(HC: np.ndarray, H: np.ndarray, R: np.ndarray, S: np.ndarray) -> None:
    """S = (H C) H^T + R (3.40) from the product H C."""
    matmul_abt_into(HC, H, S)
    for i in range(S.shape[0]):
        for j in range(S.shape[1]):
            S[i, j] = S[i, j] + R[i, j]


@kernel
def innovation_nis(P: np.ndarray, H: np.ndarray, R: np.ndarray, dy: np.ndarray) -> float:
    """Normalised innovation squared dy^T (H P H^T + R)^-1 dy, the chi-square gate statistic
    (:func:`innovation_nis_into` in a scratch of its own)."""
    return innovation_nis_into(P, H, R, dy, update_work(dy.shape[0], P.shape[0]))


@kernel(refcounted=True)       # numpy's general solve allocates; the NRT-free NIS's rare branch
def general_nis(S: np.ndarray, dy: np.ndarray) -> float:
    """dy^T S^-1 dy by numpy's general solve (S not positive definite)."""
    return float(dy @ np.linalg.solve(S, dy))


@kernel(refcounted=False)
def innovation_nis_into(P: np.ndarray, H: np.ndarray, R: np.ndarray, dy: np.ndarray, w: UpdateWork) -> float:
    """Normalised innovation squared dy^T (H P H^T + R)^-1 dy, the chi-square gate statistic, in the
    leading rows of the scratch ``w`` (:class:`UpdateWork` for at least len(dy) rows): S of
    :func:`innovation_covariance`, dy^T S^-1 by Cholesky. Allocates nothing."""
    m = dy.shape[0]
    HC, S = w.HC[:m], w.S[:m, :m]
    matmul_small_into(H, P, HC)
    innovation_covariance_into(HC, H, R, S)             # (3.40)
    for i in range(m):
        w.b[0, i] = dy[i]
    solve_spd_right_into(w.b[:, :m], S, w.low[:m, :m], w.z[:m], w.bs[:, :m])   # dy^T S^-1 (Cholesky)
    if not np.isfinite(w.bs[0, 0]):                     # S not positive definite: the general solve
        return general_nis(S, dy)
    nis = 0.0
    for i in range(m):
        nis += w.bs[0, i] * dy[i]
    return nis


class UpdateWork(NamedTuple):
    """Scratch arrays of :func:`kalman_update_into` for m rows and n error states
    (:func:`update_work`)."""

    HC: np.ndarray     # (m, n) H C
    S: np.ndarray      # (m, m) H C H^T + R
    K: np.ndarray      # (n, m) the gain
    low: np.ndarray    # (m, m) Cholesky factor of S
    z: np.ndarray      # (m,)
    HP: np.ndarray     # (m, n) H P, then H A^T
    A: np.ndarray      # (n, n) K H P, then (I - K H) P
    KR: np.ndarray     # (n, m) K R, then K R - A H^T
    BK: np.ndarray     # (n, n) (K R - A H^T) K^T
    b: np.ndarray      # (1, m) dy^T (innovation_nis_into)
    bs: np.ndarray     # (1, m) dy^T S^-1


@kernel
def update_work(m: int, n: int) -> UpdateWork:
    return UpdateWork(np.empty((m, n)), np.empty((m, m)), np.empty((n, m)), np.empty((m, m)), np.empty(m),
                      np.empty((m, n)), np.empty((n, n)), np.empty((n, m)), np.empty((n, n)), np.empty((1, m)),
                      np.empty((1, m)))


@kernel
def kalman_update(P: np.ndarray, H: np.ndarray, R: np.ndarray, dy: np.ndarray,
                  C: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Measurement update (3.39)-(3.41) in Joseph form as new arrays (dx, P+)
    (:func:`kalman_update_into`)."""
    n = P.shape[0]
    dx = np.empty(n)
    P_out = np.empty((n, n))
    kalman_update_into(P, H, R, dy, C, dx, P_out, update_work(H.shape[0], n))
    return dx, P_out


@kernel(refcounted=True)       # numpy's general solve allocates; called on the NRT-free update's rare branch
def general_gain_into(S: np.ndarray, HC: np.ndarray, K: np.ndarray) -> None:
    """K = C H^T S^-1 by numpy's general solve (S symmetric, not positive definite)."""
    K[:, :] = np.linalg.solve(S, HC).T


@kernel(refcounted=False)
def kalman_update_into(P: np.ndarray, H: np.ndarray, R: np.ndarray, dy: np.ndarray, C: np.ndarray,
                       dx: np.ndarray, P_out: np.ndarray, w: UpdateWork) -> None:
    """Measurement update (3.39)-(3.41) in Joseph form into dx, P_out (not aliasing P or C), in the
    scratch ``w``; with C != P the delayed form (3.43)-(3.45).

    K = C H^T (H C H^T + R)^-1, dx = K dy, P+ = (I - K H) P (I - K H)^T + K R K^T, symmetrised.
    For C = P this is (3.39)-(3.41); the sub-optimal delayed update passes C = P (3.46) as well but
    H and dy from the validity time. Written for a few rows m and n ~ 16-35 states: with
    A = (I - K H) P = P - K (H P), P+ = A - A H^T K^T + K R K^T = A + (K R - A H^T) K^T (about
    3 m n^2 multiplications instead of the 2 n^3 of the dense products), the gain by a Cholesky
    solve with S. ``w``: an :class:`UpdateWork` for at least m rows (its leading rows are used).
    Allocates nothing (no reference counting).
    """
    m, n = H.shape
    HC, S, K, HP, KR = w.HC[:m], w.S[:m, :m], w.K[:, :m], w.HP[:m], w.KR[:, :m]
    matmul_small_into(H, C, HC)
    innovation_covariance_into(HC, H, R, S)                     # (3.40)
    solve_spd_right_into(HC.T, S, w.low[:m, :m], w.z[:m], K)    # C H^T S^-1 (C symmetric)
    if not np.isfinite(K[0, 0]):                                # S not positive definite: the general solve
        general_gain_into(S, HC, K)
    for i in range(n):                                          # (3.41)
        acc = 0.0
        for p in range(m):
            acc += K[i, p] * dy[p]
        dx[i] = acc
    matmul_small_into(H, P, HP)
    matmul_small_into(K, HP, w.A)
    for i in range(n):                                          # (I - K H) P
        for j in range(n):
            w.A[i, j] = P[i, j] - w.A[i, j]
    matmul_small_into(K, R, KR)
    matmul_small_into(H, w.A.T, HP)
    for i in range(n):                                          # K R - A H^T
        for j in range(m):
            KR[i, j] = KR[i, j] - HP[j, i]
    matmul_abt_into(KR, K, w.BK)
    for i in range(n):                                          # A (I - K H)^T + K R K^T = A + B K^T
        for j in range(n):
            P_out[i, j] = w.A[i, j] + w.BK[i, j]
    symmetrise(P_out)


@kernel
def correct_state(x: np.ndarray, dx: np.ndarray) -> np.ndarray:
    """A posteriori state from the estimated error (3.52)-(3.60) (height up: h+ = h- + dp_d)."""
    out = x.copy()
    lat, height = x[I_LAT], x[I_HEIGHT]
    r_n, r_e = radii_of_curvature(lat)
    out[I_LAT] = lat - dx[E_POS] / (r_n + height)                                  # (3.52)
    out[I_LON] = x[I_LON] - dx[E_POS + 1] / ((r_e + height) * math.cos(lat))      # (3.53)
    out[I_HEIGHT] = height + dx[E_POS + 2]                                         # (3.54), height up
    out[I_VEL:I_VEL + 3] = x[I_VEL:I_VEL + 3] - dx[E_VEL:E_VEL + 3]               # (3.55)
    qc = quat_from_rotvec(-dx[E_ATT:E_ATT + 3])                                    # (3.56), (3.57)
    out[I_Q:I_Q + 4] = quat_normalise(quat_mul(qc, x[I_Q:I_Q + 4].copy()))       # (3.58)
    out[I_BA:I_BA + 3] = x[I_BA:I_BA + 3] - dx[E_BA:E_BA + 3]                    # (3.59)
    out[I_BW:I_BW + 3] = x[I_BW:I_BW + 3] - dx[E_BW:E_BW + 3]                    # (3.60)
    for i in range(I_SW, x.shape[0]):     # scale factors, IMU error states: like (3.59); E = I - 1
        out[i] = x[i] - dx[i - 1]
    return out


# ---------------------------------------------------------------- the propagation loop

class StepWork(NamedTuple):
    """Scratch arrays of one propagation step (:func:`nav_step_into`), allocated once per block
    of samples (:func:`step_work`) instead of per sample: the replay's hot loop."""

    F: np.ndarray          # (n, n) error-state system matrix
    fp: np.ndarray         # (N_NAV_ERR, n) F P
    fpf: np.ndarray        # (N_NAV_ERR, N_NAV_ERR) F P F^T
    r: np.ndarray          # (3, 3) R_b^n
    u_star: np.ndarray     # (2, 3) compensated f*, w*
    u_sub: np.ndarray      # (2, N_U) the interpolated inputs of a sub-step
    x_sub: np.ndarray      # (2, n_state) and the states
    P_sub: np.ndarray      # (2, n, n) and covariances between sub-steps
    q: np.ndarray          # (len(q_psd),) the interval's noise PSD (gap_noise_psd_into)
    mech: MechaniseWork
    err: ErrorMatrixWork


@kernel
def step_work(n_state: int, n_noise: int) -> StepWork:
    n = n_state - 1
    return StepWork(np.empty((n, n)), np.empty((N_NAV_ERR, n)), np.empty((N_NAV_ERR, N_NAV_ERR)), np.empty((3, 3)),
                    np.empty((2, 3)), np.empty((2, N_U)), np.empty((2, n_state)), np.empty((2, n, n)),
                    np.empty(n_noise), mechanise_work(), error_matrix_work())


@kernel(refcounted=False)
def nav_step_into(x: np.ndarray, P: np.ndarray, u0: np.ndarray, u1: np.ndarray, dt: float,
                  q_psd: np.ndarray, bias_rate_per_s: np.ndarray, x_out: np.ndarray, P_out: np.ndarray,
                  work: StepWork) -> None:
    """INS step (ch. 3.4) and covariance prediction (3.38) from sample u0 to u1 (u = [f_b, w_b])
    into x_out, P_out (which must not alias x, P); Gauss-Markov biases decay over the step
    (module docstring)."""
    f_s, w_s = work.u_star[0], work.u_star[1]
    compensate_imu_into(u0[U_F:U_F + 3], u0[U_W:U_W + 3], x, f_s, w_s)
    error_state_matrix_into(work.F, x, f_s, w_s, work.err)
    dcm_from_quat_into(x[I_Q:I_Q + 4], work.r)    # G of noise_input_matrix: blockdiag(0, R, R, I, I)
    propagate_covariance_rot_into(P, work.F, work.r, work.r, q_psd, bias_rate_per_s, dt, work.fp, work.fpf, P_out)
    mechanise_into(x, u0[U_F:U_F + 3], u0[U_W:U_W + 3], u1[U_F:U_F + 3], u1[U_W:U_W + 3], dt, x_out, work.mech)
    decay_biases(x_out, bias_rate_per_s, dt)


# An IMU interval longer than this many nominal periods is a gap (at least two samples missing, not
# timestamp jitter): counted by propagate_block, its Q grown by gap_noise_psd, a fault event each
GAP_MIN_PERIODS = 2.5


@kernel(inline="always")
def gap_noise_psd_into(q_psd: np.ndarray, dt: float, dt_nominal: float, gap_var: np.ndarray, q: np.ndarray) -> None:
    """q = Q of (C.30) over an IMU interval; over a gap (at least two samples missing) the
    accelerometer and gyro rows also carry the unknown input of the missed samples, which the
    linear interpolation of nav_interval_into cannot know. An input error of standard deviation
    sigma held over the whole gap T grows the attitude variance by sigma^2 T^2, as white noise of
    PSD sigma^2 T does over T: gap_var = [sigma_f^2, sigma_w^2] (nav.imu_gap_sigma_acc_mps2,
    nav.imu_gap_sigma_gyro_radps; evade's addition, docs/nav.md "IMU gaps")."""
    for i in range(q_psd.shape[0]):
        q[i] = q_psd[i]
    if dt <= GAP_MIN_PERIODS * dt_nominal:
        return
    for a in range(3):
        q[a] += gap_var[0] * dt
        q[3 + a] += gap_var[1] * dt


@kernel
def gap_noise_psd(q_psd: np.ndarray, dt: float, dt_nominal: float, gap_var: np.ndarray) -> np.ndarray:
    """Q of (C.30) over an IMU interval as a new array (:func:`gap_noise_psd_into`)."""
    q = np.empty_like(q_psd)
    gap_noise_psd_into(q_psd, dt, dt_nominal, gap_var, q)
    return q


@kernel(refcounted=False)
def nav_interval_into(x: np.ndarray, P: np.ndarray, u0: np.ndarray, u1: np.ndarray, dt: float,
                      q_psd: np.ndarray, bias_rate_per_s: np.ndarray, dt_nominal: float,
                      gap_var: np.ndarray, x_out: np.ndarray, P_out: np.ndarray, work: StepWork) -> None:
    """Propagate over one IMU interval into x_out, P_out (not aliasing x, P); an interval longer
    than 1.5 nominal periods (a small IMU gap) is split into nominal sub-steps with the input
    interpolated linearly, and the noise of a gap grown by the unknown input (gap_noise_psd).
    Allocates nothing (the scratch is ``work``), so it runs without reference counting."""
    n_sub = 1
    if dt > 1.5 * dt_nominal:
        n_sub = int(math.ceil(dt / dt_nominal - 1e-9))
    h = dt / n_sub
    q = work.q
    gap_noise_psd_into(q_psd, dt, dt_nominal, gap_var, q)
    xa, Pa, ua = x, P, u0
    for s in range(n_sub):
        ub = work.u_sub[s % 2]
        for i in range(N_U):
            ub[i] = u0[i] + (u1[i] - u0[i]) * ((s + 1.0) / n_sub)
        last = s == n_sub - 1
        xb = x_out if last else work.x_sub[s % 2]
        Pb = P_out if last else work.P_sub[s % 2]
        nav_step_into(xa, Pa, ua, ub, h, q, bias_rate_per_s, xb, Pb, work)
        xa, Pa, ua = xb, Pb, ub


@kernel
def propagate_block(x: np.ndarray, P: np.ndarray, u_prev: np.ndarray, t_prev: float,
                    t: np.ndarray, u: np.ndarray, q_psd: np.ndarray, bias_rate_per_s: np.ndarray,
                    dt_nominal: float, gap_var: np.ndarray, gap_max_s: float, k0: int, buf_t: np.ndarray,
                    buf_x: np.ndarray, buf_P: np.ndarray, buf_u: np.ndarray, out_x: np.ndarray,
                    out_sig: np.ndarray) -> tuple[int, int]:
    """Run the filter over IMU samples t[i], u[i] (i = 0..n-1), starting from state (x, P) at
    t_prev with input u_prev. x and P are updated in place; each sample's state, covariance and
    input go into the ring buffer slot (k0 + i) % len(buf_t), its state and sigmas into out_x/out_sig.
    Each step reads the previous sample's slot and writes its own (the buffer holds at least two).

    Returns (n_done, n_gaps): stops before a sample whose interval is <= 0 (skipped by the caller)
    or > gap_max_s (re-initialisation), n_gaps counts the small gaps (>= 2 missing samples)
    bridged by sub-steps.
    """
    return _propagate_steps(x, P, u_prev.copy(), t_prev, t, u, q_psd, bias_rate_per_s, dt_nominal, gap_var,
                            gap_max_s, k0, buf_t, buf_x, buf_P, buf_u, out_x, out_sig,
                            step_work(x.shape[0], q_psd.shape[0]))


@kernel(refcounted=False)
def _propagate_steps(x: np.ndarray, P: np.ndarray, u_prev: np.ndarray, t_prev: float,
                     t: np.ndarray, u: np.ndarray, q_psd: np.ndarray, bias_rate_per_s: np.ndarray,
                     dt_nominal: float, gap_var: np.ndarray, gap_max_s: float, k0: int, buf_t: np.ndarray,
                     buf_x: np.ndarray, buf_P: np.ndarray, buf_u: np.ndarray, out_x: np.ndarray,
                     out_sig: np.ndarray, work: StepWork) -> tuple[int, int]:
    """propagate_block's loop in the scratch ``work``, from a copy ``u_prev`` of the input (the
    buffer slot it came from may be overwritten). It allocates nothing, so it runs without
    reference counting: each array view and NamedTuple field would otherwise cost an atomic
    increment and decrement (more than half of a step's time, docs/performance.md)."""
    n = t.shape[0]
    nb = buf_t.shape[0]
    tp = t_prev
    gaps = 0
    i = 0
    slot = -1
    while i < n:
        dt = t[i] - tp
        if dt <= 0.0 or dt > gap_max_s:
            break
        if dt > GAP_MIN_PERIODS * dt_nominal:        # at least two samples missing (not timestamp jitter)
            gaps += 1
        s = (k0 + i) % nb
        if slot < 0:
            nav_interval_into(x, P, u_prev, u[i], dt, q_psd, bias_rate_per_s, dt_nominal, gap_var, buf_x[s],
                              buf_P[s], work)
        else:
            nav_interval_into(buf_x[slot], buf_P[slot], buf_u[slot], u[i], dt, q_psd, bias_rate_per_s, dt_nominal,
                              gap_var, buf_x[s], buf_P[s], work)
        slot = s
        buf_t[slot] = t[i]
        copy_vector_into(u[i], buf_u[slot])
        copy_vector_into(buf_x[slot], out_x[i])
        for j in range(buf_P.shape[1]):
            out_sig[i, j] = math.sqrt(max(buf_P[slot, j, j], 0.0))
        tp = t[i]
        i += 1
    if i:
        copy_vector_into(buf_x[slot], x)
        copy_matrix_into(buf_P[slot], P)
    return i, gaps


@kernel
def repropagate(k_from: int, k_to: int, q_psd: np.ndarray, bias_rate_per_s: np.ndarray, dt_nominal: float,
                gap_var: np.ndarray, buf_t: np.ndarray, buf_x: np.ndarray, buf_P: np.ndarray, buf_u: np.ndarray) -> None:
    """Full reprocessing (ch. 3.5.2.1): re-run mechanisation and covariance prediction from the
    (updated) ring-buffer slot k_from to k_to with the stored IMU samples, overwriting the buffer."""
    _repropagate_steps(k_from, k_to, q_psd, bias_rate_per_s, dt_nominal, gap_var, buf_t, buf_x, buf_P, buf_u,
                       step_work(buf_x.shape[1], q_psd.shape[0]))


@kernel(refcounted=False)
def _repropagate_steps(k_from: int, k_to: int, q_psd: np.ndarray, bias_rate_per_s: np.ndarray, dt_nominal: float,
                       gap_var: np.ndarray, buf_t: np.ndarray, buf_x: np.ndarray, buf_P: np.ndarray,
                       buf_u: np.ndarray, work: StepWork) -> None:
    """repropagate's loop in the scratch ``work``; allocates nothing (no reference counting)."""
    nb = buf_t.shape[0]
    for k in range(k_from + 1, k_to + 1):
        sp = (k - 1) % nb
        s = k % nb
        nav_interval_into(buf_x[sp], buf_P[sp], buf_u[sp], buf_u[s], buf_t[s] - buf_t[sp],
                          q_psd, bias_rate_per_s, dt_nominal, gap_var, buf_x[s], buf_P[s], work)


# ---------------------------------------------------------------- one GNSS epoch

# offsets into a GNSS measurement (GnssEpoch.meas) and the innovations of an epoch (GnssUpdate.innov)
N_MEAS = 7
M_LAT, M_LON, M_HEIGHT, M_VEL, M_COURSE = 0, 1, 2, 3, 6
# the measurement blocks, in the order of GnssUpdate.nis_blocks and GnssUpdate.accepted
B_POS, B_VEL, B_COURSE = 0, 1, 2


class GnssEpoch(NamedTuple):
    """One GNSS epoch as :func:`gnss_update` uses it (numba passes it as a typed tuple)."""

    meas: np.ndarray           # [lat, lon, height, v_n, v_e, v_d, course] (offsets M_*) [rad, m, m/s, rad]
    sig_pos_m: np.ndarray      # position noise sigma, NED (R_nom or R_lw, Table C.2)
    sig_vel_mps: np.ndarray    # velocity noise sigma, NED
    sig_course_rad: float      # course noise sigma
    tau_s: float               # t_valid - t_k >= 0: extrapolation of the prediction to the validity time
    gravity_mps2: float        # normal gravity at the state, for the extrapolation of the velocity
    course_on: bool            # course aiding allowed for this epoch (profile, straight driving)
    force_pos: bool            # accept the position block whatever its NIS (nav.gate_max_consecutive)


class AidingSetup(NamedTuple):
    """What :func:`gnss_update` needs of the profile and the mounting; fixed for a filter."""

    r_ant_b_m: np.ndarray             # lever arm IMU -> GNSS antenna, b-frame
    gate_1dof: float                  # chi-square gate of the 1-dof course block
    gate_3dof: float                  # chi-square gate of the 3-dof position and velocity blocks
    course_yaw_rate_max_rad_s: float  # straight driving (3.47)
    course_speed_min_mps: float       # fast enough for the course (3.48)


class GnssUpdate(NamedTuple):
    """Result of :func:`gnss_update`."""

    dx: np.ndarray             # error-state estimate (N_ERR,), zero when no block is used
    P: np.ndarray              # a-posteriori covariance (the given C when no block is used)
    innov: np.ndarray          # (N_MEAS,) innovations, offsets M_*; NaN for blocks not formed
    nis_blocks: np.ndarray     # (3,) NIS per block, offsets B_*; NaN for blocks not formed
    accepted: np.ndarray       # (3,) 1 where the block passed the gate (int)
    nis: float                 # NIS of the update over all rows used (NaN when none)
    n_used: int                # number of measurement rows used
    nis_formed: float          # NIS of every block formed, accepted or rejected, on the full innovation
                               # covariance H C H^T + R of all their rows (the consistency figure; NaN when none)
    n_formed: int              # number of measurement rows formed (its chi-square degrees of freedom)


@kernel
def _course_usable(x_v: np.ndarray, r_bn: np.ndarray, w_s: np.ndarray, setup: AidingSetup) -> bool:
    """Course aiding condition (3.47)-(3.48): straight driving, fast enough, forward."""
    yaw_rate_n = r_bn[2, 0] * w_s[0] + r_bn[2, 1] * w_s[1] + r_bn[2, 2] * w_s[2]
    v_n, v_e, v_d = x_v[I_VEL], x_v[I_VEL + 1], x_v[I_VEL + 2]
    v_hor = math.sqrt(v_n ** 2 + v_e ** 2)                                           # (3.48)
    v_fwd = r_bn[0, 0] * v_n + r_bn[1, 0] * v_e + r_bn[2, 0] * v_d
    return (abs(yaw_rate_n) <= setup.course_yaw_rate_max_rad_s and v_hor >= setup.course_speed_min_mps
            and v_fwd > 0.0)


@kernel
def _stack_rows(H_all: np.ndarray, R_all: np.ndarray, dy_all: np.ndarray, m: int, H: np.ndarray,
                var: np.ndarray, dy: np.ndarray) -> int:
    """Append an accepted block's rows of H, diag(R) and dy at row m; returns the new row count."""
    k = dy.shape[0]
    H_all[m:m + k] = H
    R_all[m:m + k] = var
    dy_all[m:m + k] = dy
    return m + k


def gnss_update(x_v: np.ndarray, C: np.ndarray, u_v: np.ndarray, epoch: GnssEpoch,
                setup: AidingSetup) -> GnssUpdate:
    """One GNSS epoch's update (_gnss_update) as a GnssUpdate; the kernel returns a plain tuple,
    for the reason evade.nav.aid.vehicle_update gives (numba's NamedTuple boxing and Ctrl-C)."""
    return GnssUpdate(*_gnss_update(x_v, C, u_v, epoch, setup))


@kernel
def _gnss_update(x_v: np.ndarray, C: np.ndarray, u_v: np.ndarray, epoch: GnssEpoch, setup: AidingSetup):
    """Residuals, Jacobians, chi-square gate and the Joseph update of one GNSS epoch.

    ``x_v``, ``u_v``: state and raw IMU sample at the filter step the measurement refers to;
    ``C``: the covariance used for gain and update (P_k-n for reprocess/ignore, P_k for the
    sub-optimal update (3.46)). Blocks: antenna position (3.34), antenna velocity (3.35), course
    (3.47)-(3.51) when driving straight. Each block whose NIS exceeds its gate is rejected (the
    position block is accepted anyway when ``epoch.force_pos``).
    """
    meas, r_ant_b = epoch.meas, setup.r_ant_b_m
    tau_s = epoch.tau_s + time_offset_of(x_v)     # to the validity time on the IMU's clock
    f_s, w_s = compensate_imu(u_v[U_F:U_F + 3].copy(), u_v[U_W:U_W + 3].copy(), x_v)
    r_bn = dcm_from_quat(x_v[I_Q:I_Q + 4].copy())
    v_ant = antenna_velocity(x_v, w_s, r_ant_b)
    acc_n = mat_vec3(r_bn, f_s)
    acc_n[2] += epoch.gravity_mps2
    innov = np.full(N_MEAS, np.nan)
    nis_b = np.full(3, np.nan)
    acc = np.zeros(3, np.int64)
    H_all = np.zeros((N_MEAS, C.shape[0]))
    R_all = np.zeros(N_MEAS)
    dy_all = np.zeros(N_MEAS)
    m = 0
    H_f = np.zeros((N_MEAS, C.shape[0]))     # every formed row, accepted or not (nis_formed)
    R_f = np.zeros(N_MEAS)
    dy_f = np.zeros(N_MEAS)
    m_f = 0
    w = update_work(N_MEAS, C.shape[0])      # the blocks' NIS and the update, in its leading rows
    # position (3.34), (C.26)
    dy = antenna_position_residual(x_v, r_ant_b, meas[M_LAT], meas[M_LON], meas[M_HEIGHT], v_ant, tau_s)
    H = position_jacobian(x_v, r_ant_b)
    H_v = velocity_jacobian(x_v, w_s, r_ant_b)
    time_offset_columns(H, H_v, v_ant, acc_n)
    var = epoch.sig_pos_m * epoch.sig_pos_m
    innov[M_LAT:M_LAT + 3] = dy
    nis_b[B_POS] = innovation_nis_into(C, H, np.diag(var), dy, w)
    m_f = _stack_rows(H_f, R_f, dy_f, m_f, H, var, dy)
    if nis_b[B_POS] <= setup.gate_3dof or epoch.force_pos:
        acc[B_POS] = 1
        m = _stack_rows(H_all, R_all, dy_all, m, H, var, dy)
    # velocity (3.35), (C.27)-(C.29)
    dy = antenna_velocity_residual(x_v, w_s, r_ant_b, meas[M_VEL:M_VEL + 3].copy(), acc_n, tau_s)
    H = H_v
    var = epoch.sig_vel_mps * epoch.sig_vel_mps
    innov[M_VEL:M_VEL + 3] = dy
    nis_b[B_VEL] = innovation_nis_into(C, H, np.diag(var), dy, w)
    m_f = _stack_rows(H_f, R_f, dy_f, m_f, H, var, dy)
    if nis_b[B_VEL] <= setup.gate_3dof:
        acc[B_VEL] = 1
        m = _stack_rows(H_all, R_all, dy_all, m, H, var, dy)
    # course (3.47)-(3.51): straight driving, fast enough, forward
    if epoch.course_on and np.isfinite(meas[M_COURSE]) and _course_usable(x_v, r_bn, w_s, setup):
        dy = np.array([course_residual(x_v, meas[M_COURSE])])
        H = course_jacobian(x_v)
        var = np.array([epoch.sig_course_rad * epoch.sig_course_rad])
        innov[M_COURSE] = dy[0]
        nis_b[B_COURSE] = innovation_nis_into(C, H, np.diag(var), dy, w)
        m_f = _stack_rows(H_f, R_f, dy_f, m_f, H, var, dy)
        if nis_b[B_COURSE] <= setup.gate_1dof:
            acc[B_COURSE] = 1
            m = _stack_rows(H_all, R_all, dy_all, m, H, var, dy)
    nis_f = innovation_nis_into(C, H_f[0:m_f].copy(), np.diag(R_f[0:m_f].copy()), dy_f[0:m_f].copy(), w)
    if m == 0:
        return np.zeros(C.shape[0]), C.copy(), innov, nis_b, acc, np.nan, 0, nis_f, m_f
    Hm = H_all[0:m].copy()
    Rm = np.diag(R_all[0:m].copy())
    dym = dy_all[0:m].copy()
    nis = innovation_nis_into(C, Hm, Rm, dym, w)
    dx, Pn = np.empty(C.shape[0]), np.empty(C.shape)
    kalman_update_into(C, Hm, Rm, dym, C, dx, Pn, w)
    return dx, Pn, innov, nis_b, acc, nis, m, nis_f, m_f
