"""INS mechanisation (ch. 3.4): bias-compensated IMU, quaternion attitude, velocity and position
on the WGS84 ellipsoid with earth rate, transport rate and normal gravity, integrated by RK4.

State vector (3.20)-(3.22), packed into one float array ``x`` of length 16::

    x[I_POS:I_POS + 3]   lat, lon [rad], height [m, ellipsoid, up]   p^e (3.21; height up, see evade.geo)
    x[I_VEL:I_VEL + 3]   v_eb^n [m/s, NED]
    x[6:10]  q_b^n [a, b, c, d]
    x[10:13] b_a [m/s^2, b-frame]
    x[13:16] b_omega [rad/s, b-frame]
    x[16]    s_w     rear-axle wheel-speed scale factor, measured = (1 + s_w) true [-]; only with
             nav.wheel_aiding (evade.nav.aid): the state then has N_STATE + 1 entries, which the
             mechanisation carries unchanged (a random walk)
    x[17:20] s_a     accelerometer scale-factor errors (diagonal of E_a) [-]     | only with
    x[20:23] s_w     gyro scale-factor errors (diagonal of E_w) [-]              | nav.imu_error_states
    x[23:26] m_a     accelerometer non-orthogonality (symmetric off-diagonal of E_a) [rad] | (docs/nav.md
    x[26:32] m_w     gyro misalignment (off-diagonal of E_w) [rad]               | "IMU error model")
    x[32:35] d_r_A   correction of the lever arm IMU -> GNSS antenna, b-frame [m] | (= "all")
    x[35]    dt_G    IMU-GNSS time offset: a GNSS solution stamped t_valid is valid at   | (= "all_time_offset")
                     t_valid + dt_G on the IMU's clock [s]                               |

The IMU error states come after the wheel-speed slot, which is then always present (unobserved
without nav.wheel_aiding): the state has 16, 17, 23 (scale factors), 32 (scale factors and
misalignment) or 35 (and the antenna lever arm, added to mounting.r_imu_antenna_b_m) entries and every kernel reads the layout from its length. With them the IMU is
compensated as f* = (I - E_a)(f~ - b_a), w* = (I - E_w)(w~ - b_w) (the first-order inverse of the
sensor model f~ = (I + E_a) f + b_a + n_a), E = diag(s) + the off-diagonal m: for the gyro all six
entries in the order xy, xz, yx, yz, zx, zy (:data:`MIS_ROW`, :data:`MIS_COL`), for the
accelerometer the symmetric non-orthogonality E_xy = E_yx, E_xz = E_zx, E_yz = E_zy
(:data:`SYM_ROW`, :data:`SYM_COL`): the accelerometer triad defines the b-frame, since a common
rotation of both triads is the attitude itself (with six accelerometer entries attitude and
misalignment would share three unobservable directions).

IMU samples are point samples of specific force and rate; between two samples the input is taken
linear in time (first-order hold), which RK4 integrates at the start, middle and end of the step.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from evade.geo import (dcm_from_quat, dcm_from_quat_into, earth_rate_n, earth_rate_n_into, mat_t_vec3_into,
                       normal_gravity, quat_from_rotvec_into, quat_mul, quat_mul_into, quat_normalise_inplace,
                       radii_of_curvature, transport_rate_n, transport_rate_n_into)
from evade.jit import kernel
from evade.linalg import copy_vector_into

# offsets into x (module docstring); a block is x[I_VEL:I_VEL + 3], the quaternion x[I_Q:I_Q + 4]
N_STATE = 16
I_POS, I_VEL, I_Q, I_BA, I_BW = 0, 3, 6, 10, 13
I_SW = 16                 # the wheel-speed scale factor, when the state has it
I_SFA, I_SFW = 17, 20     # accelerometer / gyro scale-factor errors (nav.imu_error_states)
I_MA, I_MW = 23, 26       # accelerometer / gyro misalignment (nav.imu_error_states = "scale_misalignment")
I_LA = 32                 # correction of the GNSS antenna lever arm (nav.imu_error_states = "all")
I_TO = 35                 # IMU-GNSS time offset (nav.imu_error_states = "all_time_offset")
N_STATE_SCALE, N_STATE_FULL, N_STATE_ALL = 23, 32, 35   # state sizes: scale factors / + misalignment / + lever arm
# (row, column) of E for the gyro misalignment entries m[0..5] = xy, xz, yx, yz, zx, zy
MIS_ROW = (0, 0, 1, 1, 2, 2)
MIS_COL = (1, 2, 0, 2, 0, 1)
# (row, column) of the accelerometer's symmetric entries m[0..2] = xy (= yx), xz (= zx), yz (= zy)
SYM_ROW = (0, 0, 1)
SYM_COL = (1, 2, 2)
I_LAT, I_LON, I_HEIGHT = I_POS, I_POS + 1, I_POS + 2
# offsets into a raw IMU sample u = [f_b, w_b] (specific force, angular rate; b-frame)
N_U = 6
U_F, U_W = 0, 3


@kernel
def imu_error_matrix(x: np.ndarray, i_scale: int, i_mis: int) -> np.ndarray:
    """E = diag(s) + off-diagonal m of one triad (module docstring: symmetric for the
    accelerometer, i_mis = I_MA); zero without the states, the off-diagonal zero without the
    misalignment states."""
    e = np.zeros((3, 3))
    if x.shape[0] > I_SFA:
        for i in range(3):
            e[i, i] = x[i_scale + i]
    if x.shape[0] > I_MA and i_mis == I_MA:
        for k in range(3):
            e[SYM_ROW[k], SYM_COL[k]] = x[i_mis + k]
            e[SYM_COL[k], SYM_ROW[k]] = x[i_mis + k]
    elif x.shape[0] > I_MA:
        for k in range(6):
            e[MIS_ROW[k], MIS_COL[k]] = x[i_mis + k]
    return e


@kernel
def apply_error_matrix(e: np.ndarray, v: np.ndarray) -> np.ndarray:
    """(I - E) v: the scale-factor and misalignment compensation of one bias-free triad sample."""
    out = v.copy()
    for i in range(3):
        for j in range(3):
            out[i] -= e[i, j] * v[j]
    return out


@kernel(inline="always")
def compensate_imu_into(f_b: np.ndarray, w_b: np.ndarray, x: np.ndarray, f_s: np.ndarray, w_s: np.ndarray) -> None:
    """f_s, w_s = the compensated specific force and rate f* = f~ - b_a, w* = w~ - b_w ((3.10),
    (3.11), (3.61), (3.62)); with the IMU error states f* = (I - E_a)(f~ - b_a),
    w* = (I - E_w)(w~ - b_w)."""
    for i in range(3):
        f_s[i] = f_b[i] - x[I_BA + i]
        w_s[i] = w_b[i] - x[I_BW + i]
    if x.shape[0] > I_SFA:
        compensate_imu_errors_into(x, f_s, w_s)


@kernel(refcounted=True)     # allocates; called by compensate_imu_into in the NRT-free propagation step
def compensate_imu_errors_into(x: np.ndarray, f_s: np.ndarray, w_s: np.ndarray) -> None:
    """f_s, w_s (bias-free) = (I - E_a) f_s, (I - E_w) w_s: the IMU error states' part of
    :func:`compensate_imu_into` ((3.61), (3.62))."""
    f_s[:] = apply_error_matrix(imu_error_matrix(x, I_SFA, I_MA), f_s)
    w_s[:] = apply_error_matrix(imu_error_matrix(x, I_SFW, I_MW), w_s)


@kernel
def compensate_imu(f_b: np.ndarray, w_b: np.ndarray, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Compensated specific force and rate (f*, w*) (:func:`compensate_imu_into`)."""
    f_s, w_s = np.empty(3), np.empty(3)
    compensate_imu_into(f_b, w_b, x, f_s, w_s)
    return f_s, w_s


@kernel(inline="always")
def position_velocity_rate(height: float, v: np.ndarray, r_b_n: np.ndarray, f_s: np.ndarray,
                           r_n: float, r_e: float, tan_lat: float, cos_lat: float, w_ie: np.ndarray,
                           g: float, kp: np.ndarray, kv: np.ndarray) -> None:
    """Position and velocity rates into kp, kv, for radii, earth rate and gravity given.

    kp = (lat_dot, lon_dot, height_dot) (3.17)-(3.19) (height up);
    kv = R_b^n f* - (2 omega_ie^n + omega_en^n) x v^n + g^n (3.16), omega_en^n of (C.21).
    """
    rn = r_n + height
    re = r_e + height
    kp[0] = v[0] / rn                                   # (3.17)
    kp[1] = v[1] / (re * cos_lat)                       # (3.18)
    kp[2] = -v[2]                                       # (3.19), height up
    w0 = 2.0 * w_ie[0] + v[1] / re                      # 2 w_ie + w_en (C.20), (C.21)
    w1 = 2.0 * w_ie[1] - v[0] / rn
    w2 = 2.0 * w_ie[2] - v[1] * tan_lat / re
    for i in range(3):
        kv[i] = r_b_n[i, 0] * f_s[0] + r_b_n[i, 1] * f_s[1] + r_b_n[i, 2] * f_s[2]
    kv[0] -= w1 * v[2] - w2 * v[1]                      # (3.16)
    kv[1] -= w2 * v[0] - w0 * v[2]
    kv[2] -= w0 * v[1] - w1 * v[0]
    kv[2] += g


@kernel(inline="always")
def navigation_frame_rate_b_into(r_b_n: np.ndarray, lat: float, height: float, vel_n: np.ndarray,
                                 out: np.ndarray, w_ie: np.ndarray, w_en: np.ndarray) -> None:
    """out = rotation rate of the n-frame in body axes, R_b^n,T (omega_ie^n + omega_en^n) (3.12);
    w_ie, w_en: scratch for the two rates."""
    earth_rate_n_into(lat, w_ie)
    transport_rate_n_into(lat, height, vel_n, w_en)
    for i in range(3):
        w_ie[i] += w_en[i]
    mat_t_vec3_into(r_b_n, w_ie, out)


@kernel(inline="always")
def attitude_increment_into(w_in_b: np.ndarray, w0_star: np.ndarray, w1_star: np.ndarray, dt: float,
                            d: np.ndarray) -> None:
    """Orientation-vector increment over one step (3.13) for a rate linear in time, into d.

    Integral of w* (trapezoid, exact for the linear rate) plus the coning term (w0 x w1) dt^2/12 of
    Bortz's equation, minus the rotation of the n-frame w_in_b dt (3.12).
    """
    for i in range(3):
        d[i] = (0.5 * (w0_star[i] + w1_star[i]) - w_in_b[i]) * dt
    k = dt * dt / 12.0
    d[0] += (w0_star[1] * w1_star[2] - w0_star[2] * w1_star[1]) * k
    d[1] += (w0_star[2] * w1_star[0] - w0_star[0] * w1_star[2]) * k
    d[2] += (w0_star[0] * w1_star[1] - w0_star[1] * w1_star[0]) * k


@kernel(inline="always")
def attitude_update_into(q0: np.ndarray, d: np.ndarray, r: np.ndarray, q: np.ndarray) -> None:
    """q = q0 o r(d), normalised ((3.14), (3.15)); r is scratch for the increment quaternion."""
    quat_from_rotvec_into(d, r)
    quat_mul_into(q0, r, q)
    quat_normalise_inplace(q)


class MechaniseWork(NamedTuple):
    """Scratch arrays of :func:`mechanise_into` (:func:`mechanise_work`), reused from step to step."""

    f_star: np.ndarray    # (3, 3): f0*, f_mid*, f1* (3.10)
    w_star: np.ndarray    # (3, 3): w0*, w1*, w_mid* (3.11)
    q: np.ndarray         # (4, 4): the attitude at the start, middle and end of the step; the increment's quaternion
    r: np.ndarray         # (3, 3, 3): their DCMs
    k_pos: np.ndarray     # (4, 3): RK4 stage rates of the position
    k_vel: np.ndarray     # (4, 3): and of the velocity
    vec: np.ndarray       # (6, 3): stage position, stage velocity, w_in^b, increment, two rates


@kernel
def mechanise_work() -> MechaniseWork:
    return MechaniseWork(np.empty((3, 3)), np.empty((3, 3)), np.empty((4, 4)), np.empty((3, 3, 3)),
                         np.empty((4, 3)), np.empty((4, 3)), np.empty((6, 3)))


@kernel(inline="always")
def mechanise_into(x: np.ndarray, f0_b: np.ndarray, w0_b: np.ndarray, f1_b: np.ndarray,
                   w1_b: np.ndarray, dt: float, out: np.ndarray, work: MechaniseWork) -> None:
    """One INS step from t to t+dt with raw IMU samples (f0, w0) at t and (f1, w1) at t+dt, into
    ``out`` (which must not alias x).

    Attitude by (3.13)-(3.15): q_k = q_{k-1} o r_k with r_k from the orientation-vector increment;
    velocity and position by classical RK4 of (3.16)-(3.19) with the attitude at the start, middle
    and end of the step. Biases (and the IMU error states) are constant over the step (3.8), (3.9); a
    Gauss-Markov bias's decay is applied by evade.nav.eskf.nav_step_into. The radii,
    earth rate and gravity are evaluated once per step (their change over 10 ms is below 1e-9
    relative); the transport rate follows the velocity of each RK stage. Written with the scratch
    arrays of ``work`` (no temporaries): this is the hot loop of the replay.
    """
    fs, ws, q, R = work.f_star, work.w_star, work.q, work.r
    p, v, w_in_b, d, w_a, w_b = work.vec[0], work.vec[1], work.vec[2], work.vec[3], work.vec[4], work.vec[5]
    compensate_imu_into(f0_b, w0_b, x, fs[0], ws[0])
    compensate_imu_into(f1_b, w1_b, x, fs[2], ws[1])
    for i in range(3):
        ws[2, i] = 0.5 * (ws[0, i] + ws[1, i])
        fs[1, i] = 0.5 * (fs[0, i] + fs[2, i])
    lat, height = x[I_LAT], x[I_HEIGHT]
    r_n, r_e = radii_of_curvature(lat)
    tan_lat, cos_lat = math.tan(lat), math.cos(lat)
    earth_rate_n_into(lat, w_a)
    g = normal_gravity(lat, height)
    # attitude at the start, middle and end of the step (3.13)-(3.15)
    for i in range(4):
        q[0, i] = x[I_Q + i]
    dcm_from_quat_into(q[0], R[0])
    navigation_frame_rate_b_into(R[0], lat, height, x[I_VEL:I_VEL + 3], w_in_b, w_b, p)
    attitude_increment_into(w_in_b, ws[0], ws[2], 0.5 * dt, d)
    attitude_update_into(q[0], d, q[3], q[1])
    attitude_increment_into(w_in_b, ws[0], ws[1], dt, d)
    attitude_update_into(q[0], d, q[3], q[2])
    dcm_from_quat_into(q[1], R[1])
    dcm_from_quat_into(q[2], R[2])
    # RK4 of position and velocity (3.16)-(3.19); stage inputs: start, mid, mid, end
    kp, kv = work.k_pos, work.k_vel
    for i in range(3):
        p[i] = x[I_POS + i]
        v[i] = x[I_VEL + i]
    for st in range(4):
        k = 0 if st == 0 else (2 if st == 3 else 1)
        position_velocity_rate(p[2], v, R[k], fs[k], r_n, r_e, tan_lat, cos_lat, w_a, g, kp[st], kv[st])
        if st < 3:
            h = dt if st == 2 else 0.5 * dt
            for i in range(3):
                p[i] = x[I_POS + i] + h * kp[st, i]
                v[i] = x[I_VEL + i] + h * kv[st, i]
    copy_vector_into(x, out)
    for i in range(3):
        out[I_POS + i] = x[I_POS + i] + dt / 6.0 * (kp[0, i] + 2.0 * kp[1, i] + 2.0 * kp[2, i] + kp[3, i])
        out[I_VEL + i] = x[I_VEL + i] + dt / 6.0 * (kv[0, i] + 2.0 * kv[1, i] + 2.0 * kv[2, i] + kv[3, i])
    for i in range(4):
        out[I_Q + i] = q[2, i]


@kernel
def mechanise(x: np.ndarray, f0_b: np.ndarray, w0_b: np.ndarray, f1_b: np.ndarray,
              w1_b: np.ndarray, dt: float) -> np.ndarray:
    """One INS step (:func:`mechanise_into`), as a new state."""
    out = np.empty_like(x)
    mechanise_into(x, f0_b, w0_b, f1_b, w1_b, dt, out, mechanise_work())
    return out


@kernel
def state_derivative(x: np.ndarray, f_b: np.ndarray, w_b: np.ndarray) -> np.ndarray:
    """Continuous-time derivative of the full state for a constant raw input ((3.12), (3.16)-(3.19)).

    The quaternion rate is q_dot = 1/2 q o [0, w*] - 1/2 [0, omega_in^n] o q, the differential
    form of (3.12)-(3.15). Used by the tests (finite-difference Jacobians), not by the filter loop.
    """
    fs, ws = compensate_imu(f_b, w_b, x)
    lat, height = x[I_LAT], x[I_HEIGHT]
    v = x[I_VEL:I_VEL + 3].copy()
    q = x[I_Q:I_Q + 4].copy()
    r = dcm_from_quat(q)
    r_n, r_e = radii_of_curvature(lat)
    out = np.zeros(x.shape[0])
    kp = np.empty(3)
    kv = np.empty(3)
    position_velocity_rate(height, v, r, fs, r_n, r_e, math.tan(lat), math.cos(lat), earth_rate_n(lat),
                           normal_gravity(lat, height), kp, kv)
    out[I_POS:I_POS + 3] = kp
    out[I_VEL:I_VEL + 3] = kv
    w_in = earth_rate_n(lat) + transport_rate_n(lat, height, v)
    qw = np.zeros(4)
    qw[1:4] = ws
    qn = np.zeros(4)
    qn[1:4] = w_in
    out[I_Q:I_Q + 4] = 0.5 * quat_mul(q, qw) - 0.5 * quat_mul(qn, q)
    return out
