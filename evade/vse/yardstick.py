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

      l_j = (v_y,j - v_y,nav)^2 / (P_vy,j + sigma_y,nav^2) + ln(P_vy,j + sigma_y,nav^2)   (Y3)
      D_k = lambda D_k-1 + (l_adaptive - l_nominal),  lambda = exp(-T_s / window)       (Y4)

  and the output is the adaptive filter's row from the step where D < -margin until D > 0
  (hysteresis, (Y5)); otherwise the nominal filter's. The estimator's filters stay the thesis'.
* **An offline pseudo-measurement** of v_y (the smoother): the estimator's v_y error is a bias
  that moves with the operating point (a model error, not noise); a random-walk state b with
  rate sigma_b is estimated from the difference to the yardstick by a scalar Kalman filter and
  RTS pass and removed:

      b_k+1 = b_k + w_k,  w_k ~ N(0, sigma_b^2 T_s)                                (Y6)
      z_k = v_y,VSE,k - v_y,nav,k = b_k + e_k,  e_k ~ N(0, sigma_y,nav,k^2)           (Y7)
      v_y,smoothed = v_y,VSE - b_k|n,  sigma^2 = P_b,k|n                            (Y8)
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
import pandas as pd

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


class Selection(NamedTuple):
    """Per step: the adaptive filter's row is the output; D of (Y4); the selector's end state."""

    adaptive: np.ndarray
    d: np.ndarray
    state: SelectorState


class SelectorSettings(NamedTuple):
    window_s: float
    margin: float


class BiasSmoothed(NamedTuple):
    """(Y8): b_k|n and P_b,k|n per row (NaN outside the stretches the filter ran)."""

    bias: np.ndarray
    var: np.ndarray


def nav_lateral_velocity_arrays(vel_n, vel_e, yaw, sigma_vn, sigma_ve, sigma_yaw) -> NavLateralVelocity:
    """(Y1), (Y2) from the n-frame velocity at CG [m/s], the yaw [rad] and their standard deviations."""
    s, c = np.sin(yaw), np.cos(yaw)
    v_y = s * vel_n - c * vel_e                                                          # (Y1)
    v_x = c * vel_n + s * vel_e
    var = s * s * sigma_vn ** 2 + c * c * sigma_ve ** 2 + v_x * v_x * sigma_yaw ** 2     # (Y2)
    return NavLateralVelocity(v_y, var)


def has_nav_columns(nav: pd.DataFrame) -> bool:
    return all(c in nav.columns for c in NAV_COLUMNS)


def nav_lateral_velocity(nav: pd.DataFrame) -> NavLateralVelocity:
    """(Y1), (Y2) of a nav.parquet table; all NaN when it lacks a column (an external table)."""
    if not has_nav_columns(nav):
        nan = np.full(len(nav), np.nan)
        return NavLateralVelocity(nan, nan.copy())
    col = {c: nav[c].to_numpy(np.float64) for c in NAV_COLUMNS}
    return nav_lateral_velocity_arrays(col["vel_n_cg"], col["vel_e_cg"], col["yaw"], col["sigma_vel_n"],
                                       col["sigma_vel_e"], col["sigma_yaw"])


def yardstick_nll(v_y, var_own, yard: NavLateralVelocity) -> np.ndarray:
    """(Y3): -2 log-likelihood (+ const) of a filter's v_y against the yardstick, per step."""
    s = var_own + yard.var_mps2
    return (v_y - yard.v_y_mps) ** 2 / s + np.log(s)


def select_rows(t, nll_adaptive, nll_nominal, st: SelectorSettings, state: SelectorState) -> Selection:
    """(Y4), (Y5) over the steps t: where both likelihoods are finite D moves, otherwise it and the
    choice hold."""
    n = len(t)
    chosen = np.zeros(n, dtype=bool)
    d_out = np.full(n, np.nan)
    d, ada, t_last = state
    for k in range(n):
        diff = nll_adaptive[k] - nll_nominal[k]
        if math.isfinite(diff):
            dt = t[k] - t_last if math.isfinite(t_last) else 0.0
            d = math.exp(-max(dt, 0.0) / st.window_s) * d + diff                        # (Y4)
            t_last = t[k]
            if ada and d > 0.0:                                                         # (Y5)
                ada = False
            elif not ada and d < -st.margin:
                ada = True
        chosen[k] = ada
        d_out[k] = d
    return Selection(chosen, d_out, SelectorState(d, ada, t_last))


def new_selector_state() -> SelectorState:
    return SelectorState(0.0, False, math.nan)


def selector_settings(vse_section) -> SelectorSettings:
    return SelectorSettings(float(vse_section["yardstick_window_s"]), float(vse_section["yardstick_margin"]))


def smooth_bias(t, z, r, stretch_start, rate) -> BiasSmoothed:
    """(Y6)-(Y8): scalar Kalman filter and RTS pass of the bias b over the rows; ``z`` the
    difference v_y,VSE - v_y,nav (NaN: no measurement, the row is only predicted; the VSE's
    v_y NaN ends a stretch), ``r`` its variance, ``stretch_start`` rows where a new stretch
    begins (b unknown there: a diffuse prior), ``rate`` sigma_b [m/s / sqrt(s)]."""
    n = len(t)
    bias = np.full(n, np.nan)
    var = np.full(n, np.nan)
    x_post = np.full(n, np.nan)
    p_post = np.full(n, np.nan)
    x_prior = np.full(n, np.nan)
    p_prior = np.full(n, np.nan)
    running = False
    x = p = 0.0
    for k in range(n):
        if stretch_start[k] or not running:
            x, p = 0.0, 1e6                 # diffuse: the first measurement decides
            running = True
        else:
            p = p + rate * rate * max(t[k] - t[k - 1], 0.0)                            # (Y6)
        x_prior[k], p_prior[k] = x, p
        if math.isfinite(z[k]) and r[k] > 0.0:
            gain = p / (p + r[k])                                                     # (Y7)
            x = x + gain * (z[k] - x)
            p = (1.0 - gain) * p
        x_post[k], p_post[k] = x, p
    for k in range(n - 1, -1, -1):
        if k == n - 1 or stretch_start[k + 1]:
            bias[k], var[k] = x_post[k], p_post[k]
            continue
        c = p_post[k] / p_prior[k + 1]                                                  # (R1), scalar F = 1
        bias[k] = x_post[k] + c * (bias[k + 1] - x_prior[k + 1])                       # (R2)
        var[k] = p_post[k] + c * c * (var[k + 1] - p_prior[k + 1])                      # (R3)
    return BiasSmoothed(bias, var)
