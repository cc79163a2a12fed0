"""INS mechanisation (ch. 3.4): bias-compensated IMU, quaternion attitude, velocity and position
on the WGS84 ellipsoid with earth rate, transport rate and normal gravity, integrated by RK4.

State vector (3.20)-(3.22), packed into one float array ``x`` of length 16::

    x[0:3]   lat, lon [rad], height [m, ellipsoid, up]   p^e (3.21; height up, see evade.geo)
    x[3:6]   v_eb^n [m/s, NED]
    x[6:10]  q_b^n [a, b, c, d]
    x[10:13] b_a [m/s^2, b-frame]
    x[13:16] b_omega [rad/s, b-frame]

IMU samples are point samples of specific force and rate; between two samples the input is taken
linear in time (first-order hold), which RK4 integrates at the start, middle and end of the step.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from evade.geo import (dcm_from_quat, earth_rate_n, mat_t_vec3, mat_vec3, normal_gravity, quat_from_rotvec,
                       quat_mul, quat_normalise, radii_of_curvature, transport_rate_n)

N_STATE = 16
I_POS, I_VEL, I_Q, I_BA, I_BW = 0, 3, 6, 10, 13


@njit(cache=True)
def compensate_imu(f_b: np.ndarray, w_b: np.ndarray, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Bias-compensated specific force and rate f* = f~ - b_a, w* = w~ - b_w ((3.10), (3.11), (3.61), (3.62))."""
    return f_b - x[10:13], w_b - x[13:16]


@njit(cache=True)
def position_rate(lat: float, height: float, vel_n: np.ndarray) -> np.ndarray:
    """(lat_dot, lon_dot, height_dot) from the NED velocity ((3.17)-(3.19), height up)."""
    r_n, r_e = radii_of_curvature(lat)
    out = np.empty(3)
    out[0] = vel_n[0] / (r_n + height)
    out[1] = vel_n[1] / ((r_e + height) * math.cos(lat))
    out[2] = -vel_n[2]
    return out


@njit(cache=True)
def velocity_rate(lat: float, height: float, vel_n: np.ndarray, r_b_n: np.ndarray,
                  f_star_b: np.ndarray) -> np.ndarray:
    """v_dot^n = R_b^n f* - (2 omega_ie^n + omega_en^n) x v^n + g^n (3.16)."""
    w = 2.0 * earth_rate_n(lat) + transport_rate_n(lat, height, vel_n)
    a = mat_vec3(r_b_n, f_star_b)
    a[0] -= w[1] * vel_n[2] - w[2] * vel_n[1]
    a[1] -= w[2] * vel_n[0] - w[0] * vel_n[2]
    a[2] -= w[0] * vel_n[1] - w[1] * vel_n[0]
    a[2] += normal_gravity(lat, height)
    return a


@njit(cache=True)
def navigation_frame_rate_b(r_b_n: np.ndarray, lat: float, height: float, vel_n: np.ndarray) -> np.ndarray:
    """Rotation rate of the n-frame in body axes, R_b^n,T (omega_ie^n + omega_en^n) (3.12)."""
    return mat_t_vec3(r_b_n, earth_rate_n(lat) + transport_rate_n(lat, height, vel_n))


@njit(cache=True)
def attitude_increment(w_in_b: np.ndarray, w0_star: np.ndarray, w1_star: np.ndarray, dt: float) -> np.ndarray:
    """Orientation-vector increment over one step (3.13) for a rate linear in time.

    Integral of w* (trapezoid, exact for the linear rate) plus the coning term (w0 x w1) dt^2/12 of
    Bortz's equation, minus the rotation of the n-frame w_in_b dt (3.12).
    """
    d = np.empty(3)
    for i in range(3):
        d[i] = (0.5 * (w0_star[i] + w1_star[i]) - w_in_b[i]) * dt
    k = dt * dt / 12.0
    d[0] += (w0_star[1] * w1_star[2] - w0_star[2] * w1_star[1]) * k
    d[1] += (w0_star[2] * w1_star[0] - w0_star[0] * w1_star[2]) * k
    d[2] += (w0_star[0] * w1_star[1] - w0_star[1] * w1_star[0]) * k
    return d


@njit(cache=True)
def _pv_rate(lat: float, height: float, v: np.ndarray, r_b_n: np.ndarray, f_s: np.ndarray,
             r_n: float, r_e: float, tan_lat: float, cos_lat: float, w_ie: np.ndarray, g: float,
             kp: np.ndarray, kv: np.ndarray) -> None:
    """(3.16)-(3.19) into kp, kv with the step's radii, earth rate and gravity held fixed."""
    rn = r_n + height
    re = r_e + height
    kp[0] = v[0] / rn                                   # (3.17)
    kp[1] = v[1] / (re * cos_lat)                       # (3.18)
    kp[2] = -v[2]                                       # (3.19), height up
    w0 = 2.0 * w_ie[0] + v[1] / re                      # 2 w_ie + w_en (C.20), (C.21)
    w1 = -v[0] / rn
    w2 = 2.0 * w_ie[2] - v[1] * tan_lat / re
    for i in range(3):
        kv[i] = r_b_n[i, 0] * f_s[0] + r_b_n[i, 1] * f_s[1] + r_b_n[i, 2] * f_s[2]
    kv[0] -= w1 * v[2] - w2 * v[1]                      # (3.16)
    kv[1] -= w2 * v[0] - w0 * v[2]
    kv[2] -= w0 * v[1] - w1 * v[0]
    kv[2] += g


@njit(cache=True)
def mechanise(x: np.ndarray, f0_b: np.ndarray, w0_b: np.ndarray, f1_b: np.ndarray,
              w1_b: np.ndarray, dt: float) -> np.ndarray:
    """One INS step from t to t+dt with raw IMU samples (f0, w0) at t and (f1, w1) at t+dt.

    Attitude by (3.13)-(3.15): q_k = q_{k-1} o r_k with r_k from the orientation-vector increment;
    velocity and position by classical RK4 of (3.16)-(3.19) with the attitude at the start, middle
    and end of the step. Biases are random walks (3.8), (3.9): constant over the step. The radii,
    earth rate and gravity are evaluated once per step (their change over 10 ms is below 1e-9
    relative); the transport rate follows the velocity of each RK stage.
    """
    f0s, w0s = compensate_imu(f0_b, w0_b, x)
    f1s, w1s = compensate_imu(f1_b, w1_b, x)
    fms = 0.5 * (f0s + f1s)
    wms = 0.5 * (w0s + w1s)
    lat, height = x[0], x[2]
    r_n, r_e = radii_of_curvature(lat)
    tan_lat, cos_lat = math.tan(lat), math.cos(lat)
    w_ie = earth_rate_n(lat)
    g = normal_gravity(lat, height)
    v0 = x[3:6].copy()
    q0 = x[6:10].copy()
    r0 = dcm_from_quat(q0)
    # attitude at mid-step and end of step (3.13)-(3.15)
    w_in_b = navigation_frame_rate_b(r0, lat, height, v0)
    q_mid = quat_normalise(quat_mul(q0, quat_from_rotvec(attitude_increment(w_in_b, w0s, wms, 0.5 * dt))))
    q1 = quat_normalise(quat_mul(q0, quat_from_rotvec(attitude_increment(w_in_b, w0s, w1s, dt))))
    r_mid = dcm_from_quat(q_mid)
    r1 = dcm_from_quat(q1)
    # RK4 of position and velocity
    p0 = x[0:3].copy()
    kp = np.empty((4, 3))
    kv = np.empty((4, 3))
    p = p0.copy()
    v = v0.copy()
    for stage in range(4):
        if stage == 0:
            r, fs = r0, f0s
        elif stage == 3:
            r, fs = r1, f1s
        else:
            r, fs = r_mid, fms
        _pv_rate(p[0], p[2], v, r, fs, r_n, r_e, tan_lat, cos_lat, w_ie, g, kp[stage], kv[stage])
        h = dt if stage == 2 else 0.5 * dt
        if stage < 3:
            for i in range(3):
                p[i] = p0[i] + h * kp[stage, i]
                v[i] = v0[i] + h * kv[stage, i]
    out = x.copy()
    for i in range(3):
        out[i] = p0[i] + dt / 6.0 * (kp[0, i] + 2.0 * kp[1, i] + 2.0 * kp[2, i] + kp[3, i])
        out[3 + i] = v0[i] + dt / 6.0 * (kv[0, i] + 2.0 * kv[1, i] + 2.0 * kv[2, i] + kv[3, i])
    out[6:10] = q1
    return out


@njit(cache=True)
def state_derivative(x: np.ndarray, f_b: np.ndarray, w_b: np.ndarray) -> np.ndarray:
    """Continuous-time derivative of the full state for a constant raw input ((3.12), (3.16)-(3.19)).

    The quaternion rate is q_dot = 1/2 q o [0, w*] - 1/2 [0, omega_in^n] o q, the differential
    form of (3.12)-(3.15). Used by the tests (finite-difference Jacobians), not by the filter loop.
    """
    fs, ws = compensate_imu(f_b, w_b, x)
    lat, height = x[0], x[2]
    v = x[3:6].copy()
    q = x[6:10].copy()
    r = dcm_from_quat(q)
    out = np.zeros(16)
    out[0:3] = position_rate(lat, height, v)
    out[3:6] = velocity_rate(lat, height, v, r, fs)
    w_in = earth_rate_n(lat) + transport_rate_n(lat, height, v)
    qw = np.zeros(4)
    qw[1:4] = ws
    qn = np.zeros(4)
    qn[1:4] = w_in
    out[6:10] = 0.5 * quat_mul(q, qw) - 0.5 * quat_mul(qn, q)
    return out
