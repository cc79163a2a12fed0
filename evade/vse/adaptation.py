"""Adaptation of theta_Fx, theta_Fy (ch. 4.4.3): the observability gate (4.44)-(4.47), the virtual
measurements that hold a state while it is unobservable (4.27)-(4.28), the measurement rows of
the update and the bounds of the adaptation states."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from evade.jit import kernel
from evade.vse.ekf import discrete_transition
from evade.vse.layout import (NW, NX, NY, NY_NAV, X_THETA_FX, X_THETA_FY, Y_THETA_FX, Y_THETA_FY)
from evade.vse.observability import assess_observability


class AdaptationGate(NamedTuple):
    """Which adaptation states the update may move at this step, and the normalised condition
    numbers behind the decision (4.45): <= 1 means observable."""

    obs_fx: bool
    obs_fy: bool
    cond_fxfy: float
    cond_fx: float
    cond_fy: float


class MeasurementStack(NamedTuple):
    """The rows of (4.23)-(4.28) the update uses at this step: y, h(x), H, R and the columns of S_k."""

    y: np.ndarray        # (m,)
    h: np.ndarray        # (m,)
    h_x: np.ndarray      # (m, NX)
    r: np.ndarray        # (m, m)
    s: np.ndarray        # (NW, m)


@kernel(inline="always")
def adaptation_gate(dfz, dhz, dt_obs, cfg):
    """(4.44)-(4.47) on the model linearised at the prior (df/dz, dh/dz); never observable when the
    estimator is not adaptive (cfg.adaptive false)."""
    f_obs = discrete_transition(dfz[:, 0:NX], dt_obs)
    h_full = dhz[:, 0:NX].copy()
    o_fx, o_fy, n_fxfy, n_fx, n_fy = assess_observability(h_full, f_obs, cfg.cond_threshold_fxfy,
                                                          cfg.cond_threshold_fx, cfg.cond_threshold_fy)
    if not cfg.adaptive:
        o_fx = False
        o_fy = False
    return AdaptationGate(o_fx, o_fy, n_fxfy, n_fx, n_fy)


@kernel(inline="always")
def hold_virtual_measurements(hold, x, gate):
    """(4.27)-(4.28): hold the value a state had when it became unobservable (NaN while observable);
    hold[0] for theta_Fx, hold[1] for theta_Fy, updated in place."""
    if gate.obs_fx:
        hold[0] = np.nan
    elif np.isnan(hold[0]):
        hold[0] = x[X_THETA_FX]
    if gate.obs_fy:
        hold[1] = np.nan
    elif np.isnan(hold[1]):
        hold[1] = x[X_THETA_FY]


@kernel(inline="always")
def measurement_rows(gate):
    """The rows of y used in the update: the nav rows a_x, a_y, psi', v_CG, plus the virtual row of
    each adaptation state judged unobservable."""
    rows = np.empty(NY, dtype=np.int64)
    m = NY_NAV
    for a in range(NY_NAV):
        rows[a] = a
    if not gate.obs_fx:
        rows[m] = Y_THETA_FX
        m += 1
    if not gate.obs_fy:
        rows[m] = Y_THETA_FY
        m += 1
    return rows[:m]


@kernel(inline="always")
def stack_measurements(idx, y_nav, hold, hval, dhz, r_diag, s_c):
    """y, h(x), H = dh/dx, R and S_k restricted to the rows ``idx``; the virtual rows measure
    the held values."""
    m = idx.shape[0]
    y_meas = np.empty(m)
    h_pred = np.empty(m)
    hm = np.empty((m, NX))
    rm = np.zeros((m, m))
    sm = np.empty((NW, m))
    for a in range(m):
        row = idx[a]
        if row < NY_NAV:
            y_meas[a] = y_nav[row]
        else:
            y_meas[a] = hold[row - Y_THETA_FX]
        h_pred[a] = hval[row]
        hm[a, :] = dhz[row, 0:NX]
        rm[a, a] = r_diag[row]
        sm[:, a] = s_c[:, row]
    return MeasurementStack(y_meas, h_pred, hm, rm, sm)


@kernel(inline="always")
def clamp_adaptation_states(x, theta_min, theta_max):
    """theta_Fx, theta_Fy kept within [theta_min, theta_max] after the update (in place)."""
    x[X_THETA_FX] = min(max(x[X_THETA_FX], theta_min), theta_max)
    x[X_THETA_FY] = min(max(x[X_THETA_FY], theta_min), theta_max)
