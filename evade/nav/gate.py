"""Re-admission after a rejected GNSS block (nav.gate_readmit = "inflate"; evade's, not the thesis').

The chi-square gate of :func:`evade.nav.eskf.gnss_update` tests each block (position, velocity,
course) on its full innovation covariance S = H P H^T + R. A valid epoch fails it when P is smaller
than the real error (an IMU the process noise does not describe, the end of an outage): the
filter is then overconfident, and waiting for ``gate_max_consecutive`` rejections keeps it so for
as many epochs. Instead, the second rejection in a row (or the first after an outage; a single
one while tracking is taken for an outlier, evade.nav.filter) scales the position and velocity rows and columns of P by
sqrt(f) (P' = D P D, D = diag(sqrt(f) I_6, I), still positive definite), with the smallest f >= 1
for which the rejected innovation would have had its expected NIS (the block's degrees of
freedom). The epoch itself stays rejected (an outlier does not enter the state), the next one is
tested against the widened P: re-admission within one or two epochs.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from evade.nav.eskf import (B_POS, B_VEL, E_POS, E_VEL, M_LAT, M_VEL, GnssUpdate, position_jacobian,
                            velocity_jacobian)
from evade.nav.ins import U_F, U_W, compensate_imu

INFLATE_MAX = 1.0e6   # the largest variance factor of one re-admission step [-]


def scaled_nav_covariance(P: np.ndarray, f: float) -> np.ndarray:
    """P' = D P D with D = diag(sqrt(f) on the position and velocity errors, 1 elsewhere)."""
    d = np.ones(P.shape[0])
    d[E_POS:E_VEL + 3] = math.sqrt(f)
    return P * np.outer(d, d)


def block_nis(P: np.ndarray, H: np.ndarray, var: np.ndarray, dy: np.ndarray) -> float:
    """dy^T (H P H^T + diag(var))^-1 dy."""
    S = H @ P @ H.T + np.diag(var)
    return float(dy @ np.linalg.solve(S, dy))


def inflation_factor(P: np.ndarray, H: np.ndarray, var: np.ndarray, dy: np.ndarray, target: float) -> float:
    """The smallest variance factor f in [1, INFLATE_MAX] on the position and velocity errors with
    NIS(f) = dy^T (H P'(f) H^T + R)^-1 dy <= target (NIS falls monotonically with f; bisection on
    log f to 1 % of f)."""
    if block_nis(P, H, var, dy) <= target:
        return 1.0
    if block_nis(scaled_nav_covariance(P, INFLATE_MAX), H, var, dy) > target:
        return INFLATE_MAX
    lo, hi = 0.0, math.log(INFLATE_MAX)
    while hi - lo > 0.01:
        mid = 0.5 * (lo + hi)
        if block_nis(scaled_nav_covariance(P, math.exp(mid)), H, var, dy) > target:
            lo = mid
        else:
            hi = mid
    return math.exp(hi)


def block_rows(res: GnssUpdate, block: int, x_v: np.ndarray, u_v: np.ndarray, sig_pos_m: np.ndarray,
               sig_vel_mps: np.ndarray, r_ant_b_m: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(H, diag R, dy) of an epoch's position (B_POS) or velocity (B_VEL) block, as gnss_update
    formed them for state ``x_v`` and IMU sample ``u_v``."""
    if block == B_POS:
        return position_jacobian(x_v, r_ant_b_m), sig_pos_m * sig_pos_m, res.innov[M_LAT:M_LAT + 3]
    _, w_s = compensate_imu(u_v[U_F:U_F + 3].copy(), u_v[U_W:U_W + 3].copy(), x_v)
    return velocity_jacobian(x_v, w_s, r_ant_b_m), sig_vel_mps * sig_vel_mps, res.innov[M_VEL:M_VEL + 3]


def capped_factor(f: float, P: np.ndarray, max_sigma_pos_m: float) -> float:
    """The inflation factor f limited so that the largest position-error 1 sigma of P' = D P D
    stays within ``max_sigma_pos_m`` (nav.readmit_max_sigma_pos_m); never below 1 (an already
    wide P is left as it is)."""
    sigma_max = math.sqrt(float(np.max(np.diag(P)[E_POS:E_POS + 3])))
    if sigma_max <= 0.0:
        return f
    return max(1.0, min(f, (max_sigma_pos_m / sigma_max) ** 2))


def readmit_factor(res: GnssUpdate, x_v: np.ndarray, C: np.ndarray, u_v: np.ndarray, sig_pos_m: np.ndarray,
                   sig_vel_mps: np.ndarray, r_ant_b_m: np.ndarray) -> float:
    """The variance factor on the position and velocity errors after which each rejected position
    or velocity block of an epoch (``res`` of gnss_update with state ``x_v``, IMU sample ``u_v``
    and covariance ``C``) would have had its expected NIS, 3; 1 when none was rejected."""
    f = 1.0
    for j in (B_POS, B_VEL):
        if np.isfinite(res.nis_blocks[j]) and not res.accepted[j]:
            H, var, dy = block_rows(res, j, x_v, u_v, sig_pos_m, sig_vel_mps, r_ant_b_m)
            f = max(f, inflation_factor(C, H, var, dy, 3.0))
    return f


def readmit_due(book: Any, res: GnssUpdate, t_valid: float, mode: str, outage_s: float,
                tracking_epochs: int = 2) -> bool:
    """Widen P after this epoch (nav.gate_readmit = "inflate")? A single rejected position or
    velocity block while tracking is taken for an outlier; the ``tracking_epochs``-th epoch in a
    row with one (nav.readmit_tracking_epochs, 2), or the first after more than ``outage_s``
    without a clean epoch (an outage), for the filter being off. With ``tracking_epochs`` > 2 an
    outage is a gap without any epoch (a stretch of rejected epochs is not one: a receiver that is
    off for a while stays out for that many epochs). Updates ``book`` (the filter's
    GnssBookkeeping: reject_streak, last_clean_t, last_epoch_t)."""
    rejected = any(math.isfinite(res.nis_blocks[j]) and not res.accepted[j] for j in (B_POS, B_VEL))
    since = book.last_clean_t if tracking_epochs <= 2 else book.last_epoch_t
    after_gap = t_valid - since > outage_s
    book.last_epoch_t = t_valid
    book.reject_streak = book.reject_streak + 1 if rejected else 0
    if not rejected:
        book.last_clean_t = t_valid
    return mode == "inflate" and rejected and (book.reject_streak >= tracking_epochs or after_gap)
