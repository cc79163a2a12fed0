"""Shared noise processes of the sensor models: first- and second-order Gauss-Markov processes
sampled exactly at a fixed step, driven by N(0, 1) draws the caller makes (one per sample)."""

from __future__ import annotations

import math

import numpy as np
from scipy.signal import lfilter

def gauss_markov(white: np.ndarray, x0: np.ndarray, dt: float, tau: float, sigma) -> np.ndarray:
    """First-order Gauss-Markov process sampled at ``dt``: x_k = phi x_(k-1) + sigma sqrt(1-phi^2) w_k,
    phi = exp(-dt/tau), stationary standard deviation ``sigma`` (scalar or one per column).
    ``white`` (N, m) are N(0,1) draws, ``x0`` (m,) the state before the first sample. Returns (N, m)."""
    phi = math.exp(-dt / tau)
    q = np.asarray(sigma, dtype=np.float64) * math.sqrt(1.0 - phi * phi)
    if white.shape[0] == 0:
        return np.zeros((0,) + white.shape[1:])
    y, _ = lfilter([1.0], [1.0, -phi], white * q, axis=0,
                   zi=(phi * np.asarray(x0, dtype=np.float64))[None, :])
    return y


def second_order_gauss_markov_transition(dt: float, omega: np.ndarray) -> np.ndarray:
    """Transition (m, 2, 2) over ``dt`` of the critically damped second-order Gauss-Markov process
    p'' = -omega^2 p - 2 omega p' + w, state (p, p'): expm(A dt) = e^(-omega dt) [[1 + omega dt, dt],
    [-omega^2 dt, 1 - omega dt]] (A = [[0, 1], [-omega^2, -2 omega]], double eigenvalue -omega)."""
    om = np.asarray(omega, dtype=np.float64)
    e = np.exp(-om * dt)
    return np.stack([np.stack([e * (1.0 + om * dt), e * dt], -1),
                     np.stack([-e * om * om * dt, e * (1.0 - om * dt)], -1)], -2)


def second_order_gauss_markov(white: np.ndarray, x0: np.ndarray, dt: float, sigma_p, sigma_v) -> np.ndarray:
    """Position error and its rate as one critically damped second-order Gauss-Markov process per
    column, sampled exactly at ``dt``: x_k = Phi x_(k-1) + L w_k, x = (p, v), v = dp/dt.

    Its stationary covariance is diag(sigma_p^2, sigma_v^2) with sigma_v = omega sigma_p, so the two
    1-sigma values fix omega = sigma_v / sigma_p; Q_d = P_inf - Phi P_inf Phi^T (exact), L its
    Cholesky factor. ``white`` (N, m, 2) are N(0,1) draws, ``x0`` (m, 2) the state before the
    first sample. Returns (N, m, 2). Columns with sigma_p = sigma_v = 0 stay zero."""
    sp = np.broadcast_to(np.asarray(sigma_p, dtype=np.float64), white.shape[1:2])
    sv = np.broadcast_to(np.asarray(sigma_v, dtype=np.float64), white.shape[1:2])
    n, m = white.shape[0], white.shape[1]
    out = np.zeros((n, m, 2))
    if n == 0:
        return out
    live = (sp > 0.0) & (sv > 0.0)
    for j in np.flatnonzero(live):
        om = sv[j] / sp[j]
        phi = second_order_gauss_markov_transition(dt, om)
        p_inf = np.diag([sp[j] ** 2, sv[j] ** 2])
        q_d = p_inf - phi @ p_inf @ phi.T
        u = white[:, j, :] @ np.linalg.cholesky(0.5 * (q_d + q_d.T)).T
        # zero-state response: (I - Phi z^-1)^-1 u, denominator det = (1 - e z^-1)^2
        e = math.exp(-om * dt)
        den = [1.0, -2.0 * e, e * e]
        p = lfilter([1.0, -phi[1, 1]], den, u[:, 0]) + lfilter([0.0, phi[0, 1]], den, u[:, 1])
        v = lfilter([0.0, phi[1, 0]], den, u[:, 0]) + lfilter([1.0, -phi[0, 0]], den, u[:, 1])
        # free response Phi^(k+1) x0 = expm(A (k+1) dt) x0
        k = np.arange(1, n + 1)
        ek = np.exp(-om * k * dt)
        tk = k * dt
        x0j = np.asarray(x0, dtype=np.float64)[j]
        out[:, j, 0] = p + ek * ((1.0 + om * tk) * x0j[0] + tk * x0j[1])
        out[:, j, 1] = v + ek * (-om * om * tk * x0j[0] + (1.0 - om * tk) * x0j[1])
    return out

