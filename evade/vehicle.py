"""Vehicle models of ch. 2.1.1 and 4.3.1: single-track and two-track, and the actuator lags (2.34)-(2.35).

Vehicle frame at CG, forward-left-up; v_x, v_y at CG [m/s], yaw rate psi' positive to the left
[rad/s], wheel steering angle delta positive to the left [rad]; tyre forces in the wheel frames
[N] (F_x along the wheel, F_y to its left). Wheel order fl, fr, rl, rr.

The models are written over forces, so any tyre model can drive them (ch. 4 uses the Pacejka
model of :mod:`evade.tyre` with the adaptation states, ch. 5 the lateral axle forces only).
Pure functions over floats or numpy arrays, compiled with numba. Signatures are stable: the MPC
(evade.control) uses the single-track functions and the actuator lags.
"""

from __future__ import annotations

import numpy as np

from evade.jit import kernel


# --------------------------------------------------------------------------------------------
# Single-track model (2.1)-(2.3)
# --------------------------------------------------------------------------------------------

@kernel
def single_track_forces_body(delta, f_x_f, f_y_f, f_x_r, f_y_r):
    """Resultant force (F_x, F_y) on the body and the front lateral force in the body frame.

    Returns (sum F_x, sum F_y, front force along body y) from the right-hand sides of (2.1)-(2.3).
    """
    c, s = np.cos(delta), np.sin(delta)
    f_x = f_x_f * c + f_x_r - f_y_f * s                  # (2.1)
    f_y_front = f_y_f * c + f_x_f * s
    f_y = f_y_front + f_y_r                              # (2.2)
    return f_x, f_y, f_y_front


@kernel
def single_track_derivatives(v_x, v_y, yaw_rate, delta, f_x_f, f_y_f, f_x_r, f_y_r,
                             mass, yaw_inertia, l_f, l_r):
    """(v_x', v_y', psi'') of the single-track model (2.1)-(2.3).

    (2.2) is printed as m(v_y' + psi v_x); the physically right form m(v_y' + psi' v_x) is used
    (ERRATA.md).
    """
    f_x, f_y, f_y_front = single_track_forces_body(delta, f_x_f, f_y_f, f_x_r, f_y_r)
    dv_x = yaw_rate * v_y + f_x / mass                    # (2.1)
    dv_y = -yaw_rate * v_x + f_y / mass                   # (2.2), corrected
    dyaw_rate = (f_y_front * l_f - f_y_r * l_r) / yaw_inertia   # (2.3)
    return dv_x, dv_y, dyaw_rate


# --------------------------------------------------------------------------------------------
# Two-track model (2.5)-(2.7) = (4.6)-(4.8)
# --------------------------------------------------------------------------------------------

@kernel
def two_track_body_forces(delta, f_x_fl, f_x_fr, f_x_rl, f_x_rr, f_y_fl, f_y_fr, f_y_rl, f_y_rr):
    """Resultant body forces (sum F_x, sum F_y) of (2.5)-(2.6) = (4.6)-(4.7).

    Their quotients by m are also the acceleration measurement models h_1, h_2 (4.23)-(4.24).
    (4.7) is garbled in the text; the form of (2.6) is used (ERRATA.md).
    """
    c, s = np.cos(delta), np.sin(delta)
    f_x = (f_x_fl + f_x_fr) * c - (f_y_fl + f_y_fr) * s + f_x_rl + f_x_rr     # (2.5), (4.6)
    f_y = (f_y_fl + f_y_fr) * c + (f_x_fl + f_x_fr) * s + f_y_rl + f_y_rr     # (2.6), (4.7)
    return f_x, f_y


@kernel
def two_track_yaw_moment(delta, f_x_fl, f_x_fr, f_x_rl, f_x_rr, f_y_fl, f_y_fr, f_y_rl, f_y_rr,
                         l_f, l_r, tw_f, tw_r):
    """Yaw moment about CG of (2.7) = (4.8), positive to the left.

    As printed, the front track term reads (F_x,fr - F_y,fl) cos(delta) and the lever-arm term
    (F_x,fl + F_y,fr) sin(delta); the physically right forms are
    ((F_x,fr - F_x,fl) cos + (F_y,fl - F_y,fr) sin) tw_f/2 and
    ((F_y,fl + F_y,fr) cos + (F_x,fl + F_x,fr) sin) l_f (ERRATA.md).
    """
    c, s = np.cos(delta), np.sin(delta)
    m_rear = (f_x_rr - f_x_rl) * tw_r / 2.0 - (f_y_rl + f_y_rr) * l_r
    m_front_track = ((f_x_fr - f_x_fl) * c + (f_y_fl - f_y_fr) * s) * tw_f / 2.0
    m_front_lever = ((f_y_fl + f_y_fr) * c + (f_x_fl + f_x_fr) * s) * l_f
    return m_rear + m_front_track + m_front_lever


@kernel
def two_track_derivatives(v_x, v_y, yaw_rate, delta, f_x_fl, f_x_fr, f_x_rl, f_x_rr,
                          f_y_fl, f_y_fr, f_y_rl, f_y_rr, mass, yaw_inertia, l_f, l_r, tw_f, tw_r):
    """(v_x', v_y', psi'') of the two-track model (2.5)-(2.7) = (4.6)-(4.8), ERRATA corrections."""
    f_x, f_y = two_track_body_forces(delta, f_x_fl, f_x_fr, f_x_rl, f_x_rr,
                                     f_y_fl, f_y_fr, f_y_rl, f_y_rr)
    m_z = two_track_yaw_moment(delta, f_x_fl, f_x_fr, f_x_rl, f_x_rr, f_y_fl, f_y_fr, f_y_rl,
                               f_y_rr, l_f, l_r, tw_f, tw_r)
    return yaw_rate * v_y + f_x / mass, -yaw_rate * v_x + f_y / mass, m_z / yaw_inertia


# --------------------------------------------------------------------------------------------
# Actuator lags (2.34)-(2.35)
# --------------------------------------------------------------------------------------------

@kernel
def steer_lag_derivative(delta, delta_ref, time_constant):
    """delta' from T_delta delta' + delta = delta_ref (2.34), (5.4)."""
    return (delta_ref - delta) / time_constant


@kernel
def accel_lag_derivative(a_x, a_x_ref, time_constant):
    """a_x' from T_ax a_x' + a_x = a_x,ref (2.35)."""
    return (a_x_ref - a_x) / time_constant


@kernel
def first_order_lag_step(y, y_ref, time_constant, dt):
    """Exact discretisation of a first-order lag over dt with y_ref held: (2.34), (2.35)."""
    return y_ref + (y - y_ref) * np.exp(-dt / time_constant)


# --------------------------------------------------------------------------------------------
# Kinematic helpers
# --------------------------------------------------------------------------------------------

def wheel_positions(l_f: float, l_r: float, tw_f: float, tw_r: float) -> np.ndarray:
    """(4, 2) positions (forward, left) of the wheel centres fl, fr, rl, rr relative to CG."""
    return np.array([[l_f, tw_f / 2.0], [l_f, -tw_f / 2.0], [-l_r, tw_r / 2.0], [-l_r, -tw_r / 2.0]])
