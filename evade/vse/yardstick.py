"""The navigation filter's lateral velocity at CG as a yardstick for the estimator's v_y
(vse.adaptation = "yardstick", vse.smoother_pseudo_v_y = "nav"; docs/vse.md, "The navigation
filter's v_y as a yardstick").

The navigation filter estimates the velocity in the n-frame and the yaw, independently of any
tyre model. Its velocity at CG (nav columns vel_n_cg, vel_e_cg: v + R_b^n (w x r), (4.4)) turned
into the heading-level frame of the estimator (forward-left-up) gives a lateral velocity whose
error depends on the filter's own velocity and yaw errors only:

    v_y,nav = sin(psi) v_n,CG - cos(psi) v_e,CG                                  (Y1)
    v_x,nav = cos(psi) v_n,CG + sin(psi) v_e,CG
    sigma_y,nav^2 = sin^2(psi) sigma_vn^2 + cos^2(psi) sigma_ve^2
                    + v_x,nav^2 sigma_psi^2                                      (Y2)

((Y2): first order in the errors, treated as independent; nav.parquet carries no cross-
covariance. The lever-arm term's error, gyro noise times |r_IMU,CG|, is left out.)

Two uses, each stated as what it is:

* **A multiple-model selector** (the causal guard): the thesis-adaptive filter and a nominal one
  (theta = 1) run side by side on the same inputs; per step their v_y is compared with (Y1),
  with the yardstick's variance added to each filter's own:

      l_j = (v_y,j - v_y,nav)^2 / S_j + ln S_j,
            S_j = P_vy,j + max(sigma_y,nav^2, sigma_floor^2)                          (Y3)
      D_k = clip(lambda D_k-1 + (l_adaptive - l_nominal + kappa), -D_max, D_max),
            lambda = exp(-T_s / window)                                                (Y4)

  and the output is the adaptive filter's row from the step where D < -margin until D > 0
  (hysteresis, (Y5)); otherwise the nominal filter's. Where the filters re-initialise (the first
  step after a pause of either), D starts at 0 with the nominal filter's rows: the evidence was
  about states the restart has dropped (evade's rule; before it, a D a hair below 0 carried the
  adaptive filter's first row after a pause, 1.4 m/s off, where a hair above gave the nominal
  one's). kappa (vse.yardstick_cost) is the price of adapting per step: nav's error is
  correlated over seconds (not the white noise (Y3) treats it as), so the adaptive filter must
  explain the yardstick better by kappa per step, i.e. the nominal filter must be off it by about
  sqrt(kappa) of its sigma more than the adaptive one.
  sigma_floor (vse.yardstick_sigma_floor_mps) bounds the yardstick's sigma from below: (Y2)
  leaves out the lever arm and the cross-covariances, and in hard braking and lane changes nav's
  v_y is 0.2-0.3 m/s off the truth while (Y2) says 0.03 (docs/vse.md). D_max
  (vse.yardstick_d_max) bounds the evidence either way, as a CUSUM test bounds its sum: without
  it a filter that was far the better one a second ago keeps the output for as long as its lead
  takes to decay, however far off it is now (D reached -10^4 and held a row 1.5 m/s off).
  The estimator's filters stay the thesis'.
* **An offline pseudo-measurement** of v_y (the smoother). The estimator's v_y error is a
  model bias that comes with the tyre load and goes with it (a model error, not noise); nav's
  error is slow (its yaw error times the speed, correlated over seconds). Two Gauss-Markov
  states, b (the estimator's bias) and c (nav's error), separate them by their time scales:

      b_k+1 = a_b b_k + w_b,  a_b = exp(-T_s / tau_b),
              var w_b = sigma_b,k^2 (1 - a_b^2),  sigma_b,k = s_0 + s_1 |a_y,k| / g          (Y6)
      c_k+1 = a_c c_k + w_c,  a_c = exp(-T_s / tau_c),  var w_c = sigma_y,nav,k^2 (1 - a_c^2)  (Y7)
      z_k = v_y,VSE,k - v_y,nav,k = b_k - c_k + e_k,  e_k ~ N(0, sigma_e^2)                (Y8)
      v_y,smoothed = v_y,VSE - b_k|n,  sigma^2 = P_bb,k|n                                  (Y9)

  (Kalman filter forwards, Rauch-Tung-Striebel (R1)-(R3) backwards over each stretch; tau_b,
  s_0, s_1, tau_c, sigma_e are the vse.smoother_* keys.)
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
import pandas as pd

from evade.jit import kernel

NAV_COLUMNS = ("vel_n_cg", "vel_e_cg", "yaw", "sigma_vel_n", "sigma_vel_e", "sigma_yaw")


class NavLateralVelocity(NamedTuple):
    """(Y1), (Y2) per nav row: the lateral velocity at CG [m/s] and its variance [m^2/s^2] (NaN
    where nav lacks a value)."""

    v_y_mps: np.ndarray
    var_mps2: np.ndarray


class SelectorState(NamedTuple):
    """What the selector carries from one piece of a drive to the next (StreamingVSE)."""

    d: float              # (Y4)
    adaptive: bool        # the adaptive filter's rows are the output
    t_last: float         # time of the last step that added to D
    active: bool = False  # both filters ran at the last step (a step after an inactive one restarts)


class Selection(NamedTuple):
    """Per step: the adaptive filter's row is the output; D of (Y4); the selector's end state."""

    adaptive: np.ndarray
    d: np.ndarray
    state: SelectorState


class SelectorSettings(NamedTuple):
    window_s: float
    margin: float
    cost: float = 0.0     # kappa of (Y4)
    d_max: float = math.inf      # D_max of (Y4)
    sigma_floor_mps: float = 0.0  # sigma_floor of (Y3)


class BiasSmoothed(NamedTuple):
    """(Y9): b_k|n and P_bb,k|n per row."""

    bias: np.ndarray
    var: np.ndarray


class FusionState(NamedTuple):
    """What the forward filter of (Y6)-(Y8) carries from one piece of a drive to the next: the
    posterior b, c, p_bb, p_bc, p_cc of the last row and its time."""

    x: tuple
    t_last: float


class BiasFiltered(NamedTuple):
    """b_k|k and P_bb,k|k per row, and the state after the last row."""

    bias: np.ndarray
    var: np.ndarray
    state: FusionState


class BiasModel(NamedTuple):
    """The constants of (Y6)-(Y8) (vse.smoother_* keys)."""

    tau_b_s: float
    sigma_b0_mps: float
    sigma_b_per_g_mps: float
    tau_c_s: float
    sigma_e_mps: float


def nav_lateral_velocity_arrays(vel_n, vel_e, yaw, sigma_vn, sigma_ve, sigma_yaw) -> NavLateralVelocity:
    """(Y1), (Y2) from the n-frame velocity at CG [m/s], the yaw [rad] and their standard deviations."""
    s, c = np.sin(yaw), np.cos(yaw)
    v_y = s * vel_n - c * vel_e                                                          # (Y1)
    v_x = c * vel_n + s * vel_e
    var = s * s * sigma_vn ** 2 + c * c * sigma_ve ** 2 + v_x * v_x * sigma_yaw ** 2     # (Y2)
    return NavLateralVelocity(v_y, var)


def has_nav_columns(nav: pd.DataFrame) -> bool:
    return all(c in nav.columns for c in NAV_COLUMNS)


def nav_lateral_velocity(nav: pd.DataFrame, sigma_unstated_mps: float = math.nan) -> NavLateralVelocity:
    """(Y1), (Y2) of a nav.parquet table; all NaN when it lacks a velocity or yaw column. A table
    with them but without their sigmas (an external INS table, the OxTS) gets the 1 sigma
    ``sigma_unstated_mps`` for (Y1) on every row (the callers pass vse.yardstick_sigma_floor_mps:
    no better than the floor is assumed of a source that states nothing; NaN: no yardstick)."""
    if not has_nav_columns(nav):
        nan = np.full(len(nav), np.nan)
        if not all(c in nav.columns for c in NAV_COLUMNS[:3]) or not math.isfinite(sigma_unstated_mps):
            return NavLateralVelocity(nan, nan.copy())
        zero = np.zeros(len(nav))
        v = nav_lateral_velocity_arrays(*(nav[c].to_numpy(np.float64) for c in NAV_COLUMNS[:3]), zero, zero, zero)
        return NavLateralVelocity(v.v_y_mps, np.where(np.isfinite(v.v_y_mps), sigma_unstated_mps ** 2, np.nan))
    col = {c: nav[c].to_numpy(np.float64) for c in NAV_COLUMNS}
    return nav_lateral_velocity_arrays(col["vel_n_cg"], col["vel_e_cg"], col["yaw"], col["sigma_vel_n"],
                                       col["sigma_vel_e"], col["sigma_yaw"])


def sigma_unstated(vse_section) -> float:
    """The yardstick's 1 sigma for a navigation table that states none: the floor of (Y3), or NaN
    (no yardstick) when the floor is 0."""
    floor = float(vse_section["yardstick_sigma_floor_mps"])
    return floor if floor > 0.0 else math.nan


def yardstick_nll(v_y, var_own, yard: NavLateralVelocity, sigma_floor_mps: float = 0.0) -> np.ndarray:
    """(Y3): -2 log-likelihood (+ const) of a filter's v_y against the yardstick, per step."""
    s = var_own + np.maximum(yard.var_mps2, sigma_floor_mps ** 2)
    return (v_y - yard.v_y_mps) ** 2 / s + np.log(s)


def select_rows(t, nll_adaptive, nll_nominal, st: SelectorSettings, state: SelectorState,
                active: np.ndarray | None = None) -> Selection:
    """(Y4), (Y5) over the steps t: where both likelihoods are finite D moves, otherwise it and the
    choice hold. ``active`` (both filters ran at the step; None: every step) marks the restarts:
    at a step after an inactive one, D starts at 0 and the output at the nominal filter's."""
    act = np.ones(len(t), np.bool_) if active is None else np.ascontiguousarray(active, np.bool_)
    restart = act & ~np.r_[state.active, act[:-1]] if len(act) else act
    chosen, d_out, d, ada, t_last = _select_rows(np.ascontiguousarray(t, float), np.ascontiguousarray(nll_adaptive, float),
                                                 np.ascontiguousarray(nll_nominal, float), restart,
                                                 float(st.window_s), float(st.margin), float(st.cost),
                                                 float(st.d_max), float(state.d), bool(state.adaptive),
                                                 float(state.t_last))
    last_active = bool(act[-1]) if len(act) else state.active
    return Selection(chosen, d_out, SelectorState(d, ada, t_last, last_active))


@kernel
def _select_rows(t, nll_adaptive, nll_nominal, restart, window_s, margin, cost, d_max, d, ada, t_last):
    """select_rows' compiled loop: (chosen, D per step, D, adaptive, t_last at the end)."""
    n = t.shape[0]
    chosen = np.zeros(n, dtype=np.bool_)
    d_out = np.full(n, np.nan)
    for k in range(n):
        if restart[k]:                  # the filters re-initialised: no evidence yet, the nominal rows
            d = 0.0
            ada = False
            t_last = math.nan
        diff = nll_adaptive[k] - nll_nominal[k] + cost
        if math.isfinite(diff):
            dt = t[k] - t_last if math.isfinite(t_last) else 0.0
            d = min(max(math.exp(-max(dt, 0.0) / window_s) * d + diff, -d_max), d_max)       # (Y4)
            t_last = t[k]
            if ada and d > 0.0:                                                         # (Y5)
                ada = False
            elif not ada and d < -margin:
                ada = True
        chosen[k] = ada
        d_out[k] = d
    return chosen, d_out, d, ada, t_last


def new_selector_state() -> SelectorState:
    return SelectorState(0.0, False, math.nan)


def selector_settings(vse_section) -> SelectorSettings:
    return SelectorSettings(float(vse_section["yardstick_window_s"]), float(vse_section["yardstick_margin"]),
                            float(vse_section["yardstick_cost"]), float(vse_section["yardstick_d_max"]),
                            float(vse_section["yardstick_sigma_floor_mps"]))


def bias_model(vse_section) -> BiasModel:
    c = vse_section
    return BiasModel(float(c["fusion_bias_tau_s"]), float(c["fusion_bias_sigma_mps"]),
                     float(c["fusion_bias_sigma_per_g_mps"]), float(c["fusion_nav_tau_s"]),
                     float(c["fusion_sigma_e_mps"]))


def _transition(dt, a_y, var_nav, m: BiasModel, g):
    """(Y6), (Y7): the diagonal transition (a_b, a_c) and process variances (q_b, q_c) of one step."""
    a_b = math.exp(-dt / m.tau_b_s)
    a_c = math.exp(-dt / m.tau_c_s)
    sigma_b = m.sigma_b0_mps + m.sigma_b_per_g_mps * abs(a_y) / g
    return a_b, a_c, sigma_b * sigma_b * (1.0 - a_b * a_b), var_nav * (1.0 - a_c * a_c)


def smooth_bias(t, z, var_nav, a_y, stretch_start, m: BiasModel, g=9.80665) -> BiasSmoothed:
    """(Y6)-(Y9): Kalman filter and RTS pass over x = [b, c]; ``z`` the difference v_y,VSE -
    v_y,nav (NaN: the row is only predicted), ``var_nav`` (Y2), ``a_y`` nav's lateral
    acceleration [m/s^2], ``stretch_start`` rows where a new stretch begins (x from its
    stationary prior)."""
    post, prior, trans, _ = _forward(t, z, var_nav, a_y, stretch_start, m, g, None)
    return _rts_2x2(post, prior, trans, stretch_start)


def filter_bias(t, z, var_nav, a_y, stretch_start, m: BiasModel, g=9.80665,
                state: FusionState | None = None) -> BiasFiltered:
    """The forward (causal) half of smooth_bias: b_k|k and P_bb,k|k; ``state`` continues a
    previous piece (its first row then needs stretch_start false to continue)."""
    post, _, _, end = _forward(t, z, var_nav, a_y, stretch_start, m, g, state)
    return BiasFiltered(post[:, 0].copy(), post[:, 2].copy(), end)


def _forward(t, z, var_nav, a_y, stretch_start, m: BiasModel, g, state: FusionState | None):
    """The Kalman filter of (Y6)-(Y8) in plain 2 x 2 arithmetic (P = [[p_bb, p_bc], [p_bc, p_cc]]):
    per row the posterior and prior (b, c, p_bb, p_bc, p_cc) and the transition into it, and the
    state after the last row."""
    n = len(t)
    post = np.zeros((n, 5))      # b, c, p_bb, p_bc, p_cc after the update
    prior = np.zeros((n, 5))     # the same before it
    trans = np.ones((n, 2))      # a_b, a_c of the step into row k
    x_b, x_c, p_bb, p_bc, p_cc = state.x if state is not None else (0.0,) * 5
    t_prev = state.t_last if state is not None else math.nan
    for k in range(n):
        vn = var_nav[k] if math.isfinite(var_nav[k]) else 0.0
        ay = a_y[k] if math.isfinite(a_y[k]) else 0.0
        if stretch_start[k] or not math.isfinite(t_prev):
            sigma_b = m.sigma_b0_mps + m.sigma_b_per_g_mps * abs(ay) / g
            x_b, x_c, p_bb, p_bc, p_cc = 0.0, 0.0, sigma_b * sigma_b, 0.0, max(vn, 1e-12)
        else:
            a_b, a_c, q_b, q_c = _transition(max(t[k] - t_prev, 0.0), ay, vn, m, g)
            trans[k] = a_b, a_c
            x_b, x_c = a_b * x_b, a_c * x_c
            p_bb, p_bc, p_cc = a_b * a_b * p_bb + q_b, a_b * a_c * p_bc, a_c * a_c * p_cc + q_c
        prior[k] = x_b, x_c, p_bb, p_bc, p_cc
        if math.isfinite(z[k]):
            # H = [1, -1] (Y8)
            ph_b, ph_c = p_bb - p_bc, p_bc - p_cc          # P H^T
            s = ph_b - ph_c + m.sigma_e_mps ** 2
            k_b, k_c = ph_b / s, ph_c / s
            nu = z[k] - (x_b - x_c)
            x_b, x_c = x_b + k_b * nu, x_c + k_c * nu
            p_bb, p_bc, p_cc = p_bb - k_b * ph_b, p_bc - k_b * ph_c, p_cc - k_c * ph_c
        post[k] = x_b, x_c, p_bb, p_bc, p_cc
        t_prev = t[k]
    return post, prior, trans, FusionState((x_b, x_c, p_bb, p_bc, p_cc), t_prev)


def _rts_2x2(post, prior, trans, stretch_start) -> BiasSmoothed:
    """(R1)-(R3) for the diagonal transition of (Y6)-(Y7), backwards over each stretch."""
    n = post.shape[0]
    xs = post[:, 0:2].copy()
    ps = post[:, 2:5].copy()
    for k in range(n - 2, -1, -1):
        if stretch_start[k + 1]:
            continue
        pb, pc, pbb, pbc, pcc = prior[k + 1]
        det = pbb * pcc - pbc * pbc
        if not det > 0.0:
            continue
        ib, ibc, ic = pcc / det, -pbc / det, pbb / det           # P_k+1|k^-1
        a_b, a_c = trans[k + 1]
        qbb, qbc, qcc = post[k, 2], post[k, 3], post[k, 4]
        # P_k|k F^T
        m11, m12, m21, m22 = qbb * a_b, qbc * a_c, qbc * a_b, qcc * a_c
        c11, c12 = m11 * ib + m12 * ibc, m11 * ibc + m12 * ic                          # (R1)
        c21, c22 = m21 * ib + m22 * ibc, m21 * ibc + m22 * ic
        db, dc = xs[k + 1, 0] - pb, xs[k + 1, 1] - pc
        xs[k, 0] = post[k, 0] + c11 * db + c12 * dc                                     # (R2)
        xs[k, 1] = post[k, 1] + c21 * db + c22 * dc
        dbb, dbc, dcc = ps[k + 1, 0] - pbb, ps[k + 1, 1] - pbc, ps[k + 1, 2] - pcc
        # C dP C^T                                                                       (R3)
        t11, t12 = c11 * dbb + c12 * dbc, c11 * dbc + c12 * dcc
        t21, t22 = c21 * dbb + c22 * dbc, c21 * dbc + c22 * dcc
        ps[k, 0] = qbb + t11 * c11 + t12 * c12
        ps[k, 1] = qbc + t11 * c21 + t12 * c22
        ps[k, 2] = qcc + t21 * c21 + t22 * c22
    return BiasSmoothed(xs[:, 0], ps[:, 0])
