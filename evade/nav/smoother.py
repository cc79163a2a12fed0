"""Offline Rauch-Tung-Striebel smoother over the error-state navigation filter.

The filter of ch. 3 is causal: at each IMU sample it publishes what a real-time system could have
known then. evade replays recorded drives, so each sample can also use the measurements after it.
For the closed-loop error-state filter (the estimated error is fed back into the nominal state
after every update, (3.52)-(3.60), so the filtered error estimate relative to the a-posteriori
nominal state is zero) the RTS backward recursion runs on the error state relative to the causal
nominal trajectory:

    C_k     = P_k^+ Phi_(k+1)^T (P_(k+1)^-)^-1
    e_k^s   = C_k (dx_(k+1) + e_(k+1)^s)          (error relative to x_k^+; e_N^s = 0)
    P_k^s   = P_k^+ + C_k (P_(k+1)^s - P_(k+1)^-) C_k^T

where Phi_(k+1) = F_k of (3.38) (F_k = I + F T_s, linearised at x_k^+, as the filter used it),
P_(k+1)^- the predicted covariance, and dx_(k+1) the correction the filter applied at k+1
(x_(k+1)^+ = x_(k+1)^- corrected by dx_(k+1); zero without an update): relative to the predicted
nominal x_(k+1)^- the filtered error estimate is dx_(k+1), the predicted one zero, the smoothed one
dx_(k+1) + e_(k+1)^s. The smoothed state is x_k^+ corrected by e_k^s (:func:`correct_state`).
Error convention as in the filter: estimate = truth + error.
"""

from __future__ import annotations

import math

import numpy as np

from evade.geo import dcm_from_quat, quat_mul, radii_of_curvature
from evade.nav.eskf import (E_ATT, E_BA, E_BW, E_POS, E_VEL, correct_state, decay_biases, discrete_transition,
                            error_state_matrix, gap_noise_psd, propagate_covariance_rot)
from evade.nav.ins import (I_BA, I_BW, I_HEIGHT, I_LAT, I_LON, I_Q, I_SW, I_VEL, U_F, U_W, compensate_imu,
                           mechanise)
from evade.jit import kernel


@kernel
def rts_step(P_plus_k: np.ndarray, P_minus_k1: np.ndarray, Phi_k1: np.ndarray, dx_k1: np.ndarray,
             e_k1: np.ndarray, P_s_k1: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """One RTS backward step k+1 -> k (module docstring): C_k = P_k^+ Phi^T (P_(k+1)^-)^-1,
    e_k = C_k (dx_(k+1) + e_(k+1)), P_k^s = P_k^+ + C_k (P_(k+1)^s - P_(k+1)^-) C_k^T."""
    # P^- symmetric: C = ((P^-)^-1 Phi P^+)^T
    C = np.ascontiguousarray(np.linalg.solve(P_minus_k1, Phi_k1 @ P_plus_k).T)
    e_k = C @ (dx_k1 + e_k1)
    P_s = P_plus_k + C @ (P_s_k1 - P_minus_k1) @ C.T
    return e_k, 0.5 * (P_s + P_s.T)


def rts_backward(P_plus: np.ndarray, P_minus: np.ndarray, Phi: np.ndarray,
                 dx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """RTS backward pass over one filter segment of N steps with all inputs stored.

    P_plus (N, n, n) a-posteriori covariances, P_minus (N, n, n) predicted covariances
    (P_minus[k] predicted from k-1, P_minus[0] unused), Phi (N, n, n) transitions k-1 -> k
    (Phi[0] unused), dx (N, n) filtered error estimate relative to the predicted nominal (the
    correction applied at k, zero without an update). Returns the smoothed error e (N, n)
    relative to the a-posteriori nominal states and the smoothed covariances (N, n, n)."""
    N, n = dx.shape
    e = np.zeros((N, n))
    Ps = np.empty_like(P_plus)
    Ps[N - 1] = P_plus[N - 1]
    for k in range(N - 2, -1, -1):
        e[k], Ps[k] = rts_step(P_plus[k], P_minus[k + 1], Phi[k + 1], dx[k + 1], e[k + 1], Ps[k + 1])
    return e, Ps


@kernel
def transition_interval(x: np.ndarray, P: np.ndarray, u0: np.ndarray, u1: np.ndarray, dt: float,
                        q_psd: np.ndarray, bias_rate_per_s: np.ndarray, dt_nominal: float, gap_var: np.ndarray):
    """What the filter's propagation (eskf.nav_interval_into) does over one IMU interval, with the
    transition it used: (x^-, P^-, Phi), Phi = prod of F_k = I + F h over the sub-steps (3.38)
    (bias rows scaled by phi for Gauss-Markov biases, eskf.discrete_transition)."""
    n_sub = 1
    if dt > 1.5 * dt_nominal:
        n_sub = int(math.ceil(dt / dt_nominal - 1e-9))
    h = dt / n_sub
    q = gap_noise_psd(q_psd, dt, dt_nominal, gap_var)
    ua = u0.copy()
    n_err = P.shape[0]
    Phi = np.eye(n_err)
    for s in range(n_sub):
        ub = u0 + (u1 - u0) * ((s + 1.0) / n_sub)
        fa, wa = ua[U_F:U_F + 3].copy(), ua[U_W:U_W + 3].copy()
        f_s, w_s = compensate_imu(fa, wa, x)
        F = error_state_matrix(x, f_s, w_s)
        r = dcm_from_quat(x[I_Q:I_Q + 4].copy())
        P = propagate_covariance_rot(P, F, r, r, q, bias_rate_per_s, h)
        x = mechanise(x, fa, wa, ub[U_F:U_F + 3].copy(), ub[U_W:U_W + 3].copy(), h)
        decay_biases(x, bias_rate_per_s, h)
        Phi = discrete_transition(F, bias_rate_per_s, h) @ Phi
        ua = ub
    return x, P, Phi


@kernel
def error_between(x_minus: np.ndarray, x_plus: np.ndarray) -> np.ndarray:
    """The error-state correction dx with x_plus = correct_state(x_minus, dx): the inverse of
    (3.52)-(3.60) (height up; attitude q+ = q(-dx_att) o q-)."""
    dx = np.zeros(x_minus.shape[0] - 1)
    lat, height = x_minus[I_LAT], x_minus[I_HEIGHT]
    r_n, r_e = radii_of_curvature(lat)
    dx[E_POS] = (lat - x_plus[I_LAT]) * (r_n + height)                                      # (3.52)
    dx[E_POS + 1] = (x_minus[I_LON] - x_plus[I_LON]) * (r_e + height) * math.cos(lat)       # (3.53)
    dx[E_POS + 2] = x_plus[I_HEIGHT] - height                                               # (3.54)
    dx[E_VEL:E_VEL + 3] = x_minus[I_VEL:I_VEL + 3] - x_plus[I_VEL:I_VEL + 3]               # (3.55)
    qm_conj = x_minus[I_Q:I_Q + 4] * np.array([1.0, -1.0, -1.0, -1.0])
    qc = quat_mul(x_plus[I_Q:I_Q + 4].copy(), qm_conj)                                     # (3.58)
    if qc[0] < 0.0:
        qc = -qc
    v = qc[1:4].copy()
    s = math.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])
    rot = v * (2.0 * math.atan2(s, qc[0]) / s) if s > 1e-15 else 2.0 * v
    dx[E_ATT:E_ATT + 3] = -rot                                                              # (3.56), (3.57)
    dx[E_BA:E_BA + 3] = x_minus[I_BA:I_BA + 3] - x_plus[I_BA:I_BA + 3]                     # (3.59)
    dx[E_BW:E_BW + 3] = x_minus[I_BW:I_BW + 3] - x_plus[I_BW:I_BW + 3]                     # (3.60)
    for i in range(I_SW, x_minus.shape[0]):       # the wheel-speed scale factor, the IMU error states
        dx[i - 1] = x_minus[i] - x_plus[i]
    return dx


@kernel
def smooth_segment(t: np.ndarray, x_plus: np.ndarray, P_plus: np.ndarray, u: np.ndarray,
                   q_psd: np.ndarray, bias_rate_per_s: np.ndarray, dt_nominal: float,
                   gap_var: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """RTS over one initialisation segment of the final (reprocessed) filter history: samples
    t (N,), a-posteriori states x_plus (N, 16), covariances P_plus (N, 15, 15) and IMU inputs
    u (N, 6). Each step's transition, predicted covariance and correction are recomputed in the
    backward pass from the stored states with the filter's own propagation, so nothing but the
    history is held in memory. Returns the smoothed states (N, 16), sigmas (N, 15) and the
    largest relative mismatch between the recomputed P^- and the stored P^+ at samples without
    an update (0 for an exact replay of the filter: a check of the history)."""
    N = len(t)
    xs = np.empty_like(x_plus)
    n_err = P_plus.shape[1]
    sig = np.empty((N, n_err))
    e = np.zeros(n_err)
    P_s = P_plus[N - 1].copy()
    P_plus = np.ascontiguousarray(P_plus)
    xs[N - 1] = x_plus[N - 1]
    sig[N - 1] = np.sqrt(np.maximum(np.diag(P_s), 0.0))
    if N == 1:
        return xs, sig, 0.0
    worst = 0.0
    for k in range(N - 2, -1, -1):
        xm, Pm, Phi = transition_interval(x_plus[k].copy(), P_plus[k].copy(), u[k].copy(), u[k + 1].copy(),
                                          t[k + 1] - t[k], q_psd, bias_rate_per_s, dt_nominal, gap_var)
        dx = error_between(xm, x_plus[k + 1].copy())
        if not np.any(dx != 0.0):        # no update at k+1: the history must be the replay
            worst = max(worst, np.abs(Pm - P_plus[k + 1]).max() / max(np.abs(P_plus[k + 1]).max(), 1e-300))
        e, P_s = rts_step(P_plus[k].copy(), Pm, Phi, dx, e, P_s)
        xs[k] = correct_state(x_plus[k].copy(), e)
        sig[k] = np.sqrt(np.maximum(np.diag(P_s), 0.0))
    return xs, sig, worst


def smooth_history(hist: dict[str, np.ndarray], q_psd: np.ndarray, bias_rate_per_s: np.ndarray,
                   dt_nominal: float, gap_var: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """:func:`smooth_segment` over each initialisation segment of a
    :meth:`NavigationFilter.history_arrays` history -> smoothed x (N, 16), sigmas (N, 15) and the
    worst history mismatch."""
    xs = np.empty_like(hist["x"])
    sig = np.empty((len(hist["t"]), hist["P"].shape[1]))
    worst = 0.0
    seg = hist["seg"]
    cuts = np.flatnonzero(np.diff(seg)) + 1
    for a, b in zip(np.r_[0, cuts], np.r_[cuts, len(seg)]):
        if b <= a:
            continue
        xs[a:b], sig[a:b], w = smooth_segment(hist["t"][a:b], hist["x"][a:b], hist["P"][a:b], hist["u"][a:b],
                                              q_psd, bias_rate_per_s, dt_nominal, gap_var)
        worst = max(worst, w)
    return xs, sig, worst
