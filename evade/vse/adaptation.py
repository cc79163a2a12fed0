"""Adaptation of theta_Fx, theta_Fy (ch. 4.4.3): the observability gate (4.44)-(4.47), the virtual
measurements that hold a state while it is unobservable (4.27)-(4.28), the measurement rows of
the update and the bounds of the adaptation states."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from evade.jit import kernel
from evade.linalg import leading_block
from evade.vse.ekf import discrete_transition_into
from evade.vse.layout import (NW, NX, NY, NY_NAV, X_THETA_FX, X_THETA_FY, Y_THETA_FX, Y_THETA_FY)
from evade.vse.observability import ObservabilityScratch, assess_observability_into, new_observability_scratch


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


class GateScratch(NamedTuple):
    """The intermediates of adaptation_gate (new_gate_scratch)."""

    ad: np.ndarray                       # (NX, NX) A T_s of (4.34)
    f_obs: np.ndarray                    # (NX, NX) F of the observability test
    obs: ObservabilityScratch


@kernel
def new_gate_scratch():
    return GateScratch(np.empty((NX, NX)), np.empty((NX, NX)), new_observability_scratch(NY, NX))


@kernel(inline="always")
def adaptation_gate(dfz, dhz, dt_obs, cfg, sc):
    """(4.44)-(4.47) on the model linearised at the prior (df/dz, dh/dz); never observable when the
    estimator is not adaptive (cfg.adaptive false); without cfg.observability_test the condition
    numbers are NaN. ``sc`` from new_gate_scratch."""
    if not cfg.observability_test:
        return AdaptationGate(False, False, np.nan, np.nan, np.nan)
    f_obs = sc.f_obs
    discrete_transition_into(dfz[:, 0:NX], dt_obs, sc.ad, f_obs)
    o_fx, o_fy, n_fxfy, n_fx, n_fy = assess_observability_into(dhz[:, 0:NX], f_obs, cfg.cond_threshold_fxfy,
                                                               cfg.cond_threshold_fx, cfg.cond_threshold_fy,
                                                               sc.obs)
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
def measurement_rows_into(gate, rows):
    """The rows of y used in the update into ``rows`` (NY,): the nav rows a_x, a_y, psi', v_CG,
    plus the virtual row of each adaptation state judged unobservable; returns how many."""
    m = NY_NAV
    for a in range(NY_NAV):
        rows[a] = a
    if not gate.obs_fx:
        rows[m] = Y_THETA_FX
        m += 1
    if not gate.obs_fy:
        rows[m] = Y_THETA_FY
        m += 1
    return m


class MeasurementBuffers(NamedTuple):
    """Room for the largest MeasurementStack (NY rows; new_measurement_buffers); R and S_k of m
    rows are the leading m x m, NW x m of the flat ones (linalg.leading_block)."""

    rows: np.ndarray     # (NY,) int64
    y: np.ndarray        # (NY,)
    h: np.ndarray        # (NY,)
    h_x: np.ndarray      # (NY, NX)
    r: np.ndarray        # (NY NY,)
    s: np.ndarray        # (NW NY,)


@kernel
def new_measurement_buffers():
    return MeasurementBuffers(np.empty(NY, dtype=np.int64), np.empty(NY), np.empty(NY), np.empty((NY, NX)),
                              np.empty(NY * NY), np.empty(NW * NY))


@kernel(inline="always")
def stack_measurements_into(idx, m, y_nav, hold, hval, dhz, r_diag, s_c, buf):
    """y, h(x), H = dh/dx, R and S_k restricted to the rows idx[:m], written into ``buf``
    (MeasurementBuffers) and returned as a MeasurementStack of m rows (views of buf); the virtual
    rows measure the held values."""
    y_meas = buf.y[:m]
    h_pred = buf.h[:m]
    hm = buf.h_x[:m]
    rm = leading_block(buf.r, m, m)
    sm = leading_block(buf.s, NW, m)
    for a in range(m):
        for b in range(m):
            rm[a, b] = 0.0
    for a in range(m):
        row = idx[a]
        if row < NY_NAV:
            y_meas[a] = y_nav[row]
        else:
            y_meas[a] = hold[row - Y_THETA_FX]
        h_pred[a] = hval[row]
        for j in range(NX):
            hm[a, j] = dhz[row, j]
        rm[a, a] = r_diag[row]
        for w in range(NW):
            sm[w, a] = s_c[w, row]
    return MeasurementStack(y_meas, h_pred, hm, rm, sm)


@kernel(inline="always")
def clamp_adaptation_states(x, theta_min, theta_max):
    """theta_Fx, theta_Fy kept within [theta_min, theta_max] after the update (in place)."""
    x[X_THETA_FX] = min(max(x[X_THETA_FX], theta_min), theta_max)
    x[X_THETA_FY] = min(max(x[X_THETA_FY], theta_min), theta_max)
