"""The compiled loop of the estimator over consecutive steps, its configuration and the filter
state it carries from one call to the next.

Per step: (re-)initialisation or the prediction (4.36)-(4.37), the linearisation at the prior,
the observability gate of the adaptation states (4.42)-(4.47), the update with the cross-
covariance (4.38)-(4.40) on the rows the gate leaves, the divergence check, and the outputs at
the posterior. Every vector is indexed through evade.vse.layout.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from evade.jit import kernel
from evade.linalg import matmul_abt_into, matmul_small_into
from evade.vse.adaptation import (AdaptationGate, adaptation_gate, clamp_adaptation_states,
                                  hold_virtual_measurements, measurement_rows_into, new_gate_scratch,
                                  new_measurement_buffers, stack_measurements_into)
from evade.vse.ekf import (cross_covariance_into, discrete_transition_into, kalman_update_cross_into,
                           new_prediction_scratch, new_update_scratch, noise_input_matrix_into)
from evade.vse.guard import (GuardSettings, accumulate_guard_into, compare_with_nominal, guard_decision,
                             guard_settings, nav_innovation_covariance_into, nav_nll_into, new_guard_sums,
                             new_nav_innovation_scratch)
from evade.vse.layout import (NU, NW, NX, NY, NY_NAV, NZ, X_THETA_FX, X_THETA_FY, X_VX, X_VY, X_YAW_RATE,
                              Y_V_CG, Y_YAW_RATE)
from evade.vse.model import model_eval, new_rk4_scratch, new_workspace, rk4_step_into, with_angular_term

# the first step after a start or a pause has no previous row: T_s of its observability test
DT_OBS_FIRST_S = 0.01


class EstimatorConfig(NamedTuple):
    """The [vse] settings the compiled loop reads (a namedtuple: numba passes it as a struct)."""

    adaptive: bool                 # adapt theta_Fx, theta_Fy at all (ch. 4.4.3)
    cond_threshold_fxfy: float     # Table D.2, case 1 (4.44)
    cond_threshold_fx: float       # case 2 (4.46)
    cond_threshold_fy: float       # case 3 (4.47)
    theta_min: float               # bounds of the adaptation states
    theta_max: float
    v_off_mps: float               # speed gate (ch. 4.6.1): below half of it the state diverged
    theta_per_step: bool           # vse.theta_random_walk = "per_step" (see noise_input_matrix)
    p0_diag: np.ndarray            # (NX,) initial variances, X_* layout
    guarded: bool                  # vse.adaptation = "guarded": theta moves only where (G4)-(G6) hold
    guard: GuardSettings           # vse.guard_* (evade.vse.guard)
    sideslip_max: float            # tan of vse.diverged_sideslip_max_rad: |v_y| beyond it * v_x diverged
    theta_reset: bool              # vse.diverged_theta_reset: a re-initialisation after a divergence
                                   # starts theta_Fx, theta_Fy from 1 with their initial variances
    step_max_s: float              # vse.step_max_s: a longer interval between two rows re-initialises
    keep_covariances: bool         # StepRows.p_prior, f_k, p_post filled (the smoother, the covariance
                                   # check, a guarded filter's nominal one), else empty: 600 B per step


def estimator_config(profile, keep_covariances: bool = True) -> EstimatorConfig:
    c = profile["vse"]
    p0 = np.array([c["sigma_p0_v_x_mps"], c["sigma_p0_v_y_mps"], c["sigma_p0_yaw_rate_radps"],
                   c["sigma_p0_theta_fx"], c["sigma_p0_theta_fy"]]) ** 2
    return EstimatorConfig(bool(c["adaptive"]), float(c["cond_threshold_fxfy"]), float(c["cond_threshold_fx"]),
                           float(c["cond_threshold_fy"]), float(c["theta_min"]), float(c["theta_max"]),
                           float(c["v_off_mps"]), c["theta_random_walk"] == "per_step", p0,
                           c["adaptation"] == "guarded", guard_settings(c),
                           math.tan(float(c["diverged_sideslip_max_rad"])), bool(c["diverged_theta_reset"]),
                           float(c["step_max_s"]), bool(keep_covariances))


class StepInputs(NamedTuple):
    """The steps to run: time [s], inputs u (U_* layout), nav measurements y (Y_* layout, the
    NY_NAV nav rows), whether the input is good, and the 0/1 scale of the psi'' x r term of
    h_1, h_2 per step (1 where the nav outputs lack the angular-acceleration term)."""

    t: np.ndarray          # (n,)
    u: np.ndarray          # (n, NU)
    y: np.ndarray          # (n, NY_NAV)
    valid: np.ndarray      # (n,) bool
    tan_on: np.ndarray     # (n,) 0.0 / 1.0


class FilterArrays(NamedTuple):
    """The arrays of the filter state the compiled loop updates in place (see FilterState)."""

    x: np.ndarray          # (NX,)
    p: np.ndarray          # (NX, NX)
    theta: np.ndarray      # (2,) theta_Fx, theta_Fy: survive a pause
    theta_var: np.ndarray  # (2,)
    hold: np.ndarray       # (2,) held values of the virtual measurements (4.27)-(4.28)
    dfz_post: np.ndarray   # (NX, NZ) linearisation at the last posterior, for the next prediction
    u_prev: np.ndarray     # (NU,) input of the last step (held over the prediction)
    guard: np.ndarray      # (N_GUARD,) forgetting sums of the guarded adaptation (evade.vse.guard)


class LoopClock(NamedTuple):
    """The scalars of the filter state: running, time of the previous row, whether there was one."""

    running: bool
    t_prev: float
    has_prev: bool


class StepRows(NamedTuple):
    """Per step outputs (NaN / false where the estimator did not run)."""

    x: np.ndarray          # (n, NX)
    sigma: np.ndarray      # (n, NX)
    cond: np.ndarray       # (n, 3) cond_fx, cond_fy, cond_fxy, normalised (4.45)
    obs: np.ndarray        # (n, 2) bool obs_fx, obs_fy
    alpha: np.ndarray      # (n, 4) per wheel
    lam: np.ndarray        # (n, 4)
    innov: np.ndarray      # (n, NY_NAV)
    active: np.ndarray     # (n,) bool
    diverged: np.ndarray   # (n,) bool
    adapt: np.ndarray      # (n, 2) bool: theta_Fx, theta_Fy free to move at this step (not held)
    guard_stat: np.ndarray  # (n, 4) score statistics T_fx, T_fy (G4) and 1/sqrt(I_fx), 1/sqrt(I_fy) (G2)
    # for the offline smoother (evade.vse.smoother): the prior, the transition F_k that led to it
    # from the previous row (4.34), the posterior covariance; predicted false where the row
    # (re-)initialised the filter
    x_prior: np.ndarray    # (n, NX)
    p_prior: np.ndarray    # (n, NX, NX)
    f_k: np.ndarray        # (n, NX, NX)
    p_post: np.ndarray     # (n, NX, NX)
    predicted: np.ndarray  # (n,) bool
    nll: np.ndarray        # (n,) -2 log-likelihood of the four nav rows at the prior (G7)
    fallback: np.ndarray   # (n,) bool: the guarded filter restarted from the nominal one here (G7)


class NominalRows(NamedTuple):
    """What the guarded filter reads of the nominal filter run beside it (G7), per step: its prior
    and -2 log-likelihood and whether it ran; zero rows when the adaptation is not guarded."""

    x_prior: np.ndarray    # (n, NX)
    p_prior: np.ndarray    # (n, NX, NX)
    nll: np.ndarray        # (n,)
    active: np.ndarray     # (n,) bool


def no_nominal_rows() -> NominalRows:
    return NominalRows(np.zeros((0, NX)), np.zeros((0, NX, NX)), np.zeros(0), np.zeros(0, dtype=np.bool_))


class FilterState:
    """Everything the estimator carries from one step to the next: the arrays the compiled loop
    updates in place (FilterArrays: x and P, the adaptation states with their variances, which
    survive a pause, the held values of the virtual measurements (4.27)-(4.28), the linearisation
    at the last posterior and the input of the last step, for the next prediction (4.36)-(4.37)),
    and the clock (running, previous row time, whether there was a previous row)."""

    def __init__(self, p0_diag: np.ndarray) -> None:
        self.arrays = FilterArrays(np.zeros(NX), np.zeros((NX, NX)), np.ones(2),
                                   np.array([p0_diag[X_THETA_FX], p0_diag[X_THETA_FY]], dtype=np.float64),
                                   np.full(2, np.nan), np.zeros((NX, NZ)), np.zeros(NU), new_guard_sums())
        self.clock = LoopClock(False, 0.0, False)


def new_rows(n: int, n_cov: int) -> StepRows:
    """StepRows of n steps; the per-step covariances and transitions for n_cov (n or 0) of them."""
    return StepRows(np.full((n, NX), np.nan), np.full((n, NX), np.nan), np.full((n, 3), np.nan),
                    np.zeros((n, 2), dtype=np.bool_), np.full((n, 4), np.nan), np.full((n, 4), np.nan),
                    np.full((n, NY_NAV), np.nan), np.zeros(n, dtype=np.bool_), np.zeros(n, dtype=np.bool_),
                    np.zeros((n, 2), dtype=np.bool_), np.full((n, 4), np.nan), np.full((n, NX), np.nan),
                    np.full((n_cov, NX, NX), np.nan), np.full((n_cov, NX, NX), np.nan), np.full((n_cov, NX, NX), np.nan),
                    np.zeros(n, dtype=np.bool_), np.full(n, np.nan), np.zeros(n, dtype=np.bool_))


@kernel(inline="always")
def _reinitialise(x, p, y, theta, theta_var, p0_diag, hold):
    """(Re-)initialisation: v_x from v_CG, v_y = 0, psi' measured, theta and its variance kept."""
    x[X_VX] = y[Y_V_CG]
    x[X_VY] = 0.0
    x[X_YAW_RATE] = y[Y_YAW_RATE]
    x[X_THETA_FX] = theta[0]
    x[X_THETA_FY] = theta[1]
    p[:, :] = 0.0
    for a in range(X_THETA_FX):
        p[a, a] = p0_diag[a]
    p[X_THETA_FX, X_THETA_FX] = theta_var[0]
    p[X_THETA_FY, X_THETA_FY] = theta_var[1]
    hold[:] = np.nan


@kernel(inline="always")
def _predict(x, p, u_prev, dfz_post, dt, par, tp, noise, theta_per_step, rk4, sc, g, s_c, f_k):
    """Prediction (4.36)-(4.37), linearised at the previous posterior (dfz_post), in place: x, P,
    and G_k, S_k (D.3)-(D.4), F_k (4.34) with this step's T_s; ``rk4`` from new_rk4_scratch, ``sc``
    from new_prediction_scratch."""
    discrete_transition_into(dfz_post[:, 0:NX], dt, sc.ad, f_k)
    noise_input_matrix_into(dfz_post, dt, theta_per_step, g)
    q_k = sc.q_k
    for i in range(NW):
        for j in range(NW):
            q_k[i, j] = noise.q_c[i, j] / dt
    cross_covariance_into(noise.s_unit, dt, s_c)
    rk4_step_into(x, u_prev, par, tp, dt, rk4, x)
    matmul_small_into(f_k, p, sc.fp)                                    # (4.37) F P F^T + G Q_k G^T
    matmul_abt_into(sc.fp, f_k, p)
    matmul_small_into(g, q_k, sc.gq)
    gqg = sc.gqg
    matmul_abt_into(sc.gq, g, gqg)
    for i in range(NX):
        for j in range(NX):
            p[i, j] += gqg[i, j]


@kernel(inline="always")
def _nav_innovation(p, y, hval, dhz, g, s_c, r_diag, sc, innov_nav, s_nav):
    """The innovation of the four nav rows at the prior and its covariance, into innov_nav, s_nav;
    ``sc`` from new_nav_innovation_scratch."""
    for a in range(NY_NAV):
        innov_nav[a] = y[a] - hval[a]
    nav_innovation_covariance_into(p, dhz[0:NY_NAV, 0:NX], r_diag, g, s_c, sc, s_nav)


@kernel(inline="always")
def _guarded_gate(gate, guard, x, innov_nav, s_nav, dhz, dt, st, stat, sc):
    """The observability gate restricted by (G4)-(G6) of evade.vse.guard on the innovation of the
    prior; ``stat`` (4,) receives T_fx, T_fy and the data's 1/sqrt(I_fx), 1/sqrt(I_fy)."""
    accumulate_guard_into(guard, innov_nav, s_nav, dhz, dt, st.window_s, sc)
    dec = guard_decision(guard, x, st)
    stat[0] = dec.score_fx
    stat[1] = dec.score_fy
    stat[2] = 1.0 / math.sqrt(guard[1]) if guard[1] > 0.0 else np.inf
    stat[3] = 1.0 / math.sqrt(guard[4]) if guard[4] > 0.0 else np.inf
    return AdaptationGate(gate.obs_fx and dec.free_fx, gate.obs_fy and dec.free_fy, gate.cond_fxfy,
                          gate.cond_fx, gate.cond_fy)


@kernel(inline="always")
def _diverged(x, p, v_off, sideslip_max):
    """A state or variance not finite, a negative variance, v_x below half the off speed, or a
    sideslip |v_y| / v_x beyond ``sideslip_max`` (tan of vse.diverged_sideslip_max_rad): v_CG (4.26)
    measures sqrt(v_x^2 + v_y^2) only, and an estimator whose tyre model is off (a held theta far
    from the road's) can turn the speed sideways; a car does not drive at such a sideslip."""
    for a in range(NX):
        if not np.isfinite(x[a]) or not np.isfinite(p[a, a]) or p[a, a] < 0.0:
            return True
    return x[X_VX] < 0.5 * v_off or abs(x[X_VY]) > sideslip_max * x[X_VX]


@kernel(inline="always")
def _reset_theta(theta, theta_var, p0_diag):
    """After a divergence: the adaptation states back to the nominal tyre (1) and their initial
    variances; the values that led into the divergence are not trusted."""
    theta[0] = 1.0
    theta[1] = 1.0
    theta_var[0] = p0_diag[X_THETA_FX]
    theta_var[1] = p0_diag[X_THETA_FY]


@kernel(inline="always")
def _store_row(rows, k, x, p, gate, adapt, al, la, innov, keep_cov):
    if keep_cov:
        rows.p_post[k] = p
    rows.adapt[k, 0] = adapt.obs_fx
    rows.adapt[k, 1] = adapt.obs_fy
    rows.x[k] = x
    for a in range(NX):
        rows.sigma[k, a] = math.sqrt(p[a, a])
    rows.cond[k, 0] = gate.cond_fx
    rows.cond[k, 1] = gate.cond_fy
    rows.cond[k, 2] = gate.cond_fxfy
    rows.obs[k, 0] = gate.obs_fx
    rows.obs[k, 1] = gate.obs_fy
    rows.alpha[k] = al
    rows.lam[k] = la
    rows.innov[k] = innov[0:NY_NAV]
    rows.active[k] = True


def run_steps(inp, par0, tp, noise, cfg, state, clock, nominal):
    """The estimator over the steps ``inp`` (StepInputs), continuing from ``state`` (FilterArrays,
    updated in place) and ``clock``: returns (StepRows, the LoopClock after the last step). One
    call over a drive and successive calls over its consecutive pieces give the same numbers.

    ``par0``: ModelParams with the psi'' x r coefficients, scaled per step by inp.tan_on;
    ``nominal``: NominalRows of the nominal filter on the same steps (guarded adaptation, (G7)),
    else no_nominal_rows();
    ``noise``: NoiseMatrices, S_k = s_unit / sqrt(T_s) with the step's own T_s like Q_k = Q/T_s.

    The rows are allocated here and filled by the compiled loop, which returns the clock as a plain
    tuple: numba boxes a returned NamedTuple by unpickling its class in Python, where a Ctrl-C
    ends in a segmentation fault (evade.nav.aid.vehicle_update)."""
    n = inp.t.shape[0]
    rows = new_rows(n, n if cfg.keep_covariances else 0)
    running, t_prev, has_prev = _run_steps(inp, par0, tp, noise, cfg, state, clock, nominal, rows)
    return rows, LoopClock(running, t_prev, has_prev)


@kernel
def _run_steps(inp, par0, tp, noise, cfg, state, clock, nominal, rows):
    """run_steps' compiled loop, filling ``rows`` (StepRows) in place: (running, t_prev, has_prev)."""
    t = inp.t
    n = t.shape[0]
    x = state.x.copy()
    p = state.p.copy()
    g = np.zeros((NX, NW))
    s_c = np.zeros((NW, NY))
    theta = state.theta.copy()
    hold = state.hold.copy()
    theta_var = state.theta_var.copy()
    running, t_prev, has_prev = clock.running, clock.t_prev, clock.has_prev
    u_prev = state.u_prev.copy()
    fdot = np.empty(NX)
    hval = np.empty(NY)
    dfz = np.zeros((NX, NZ))
    dhz = np.zeros((NY, NZ))
    dfz_post = state.dfz_post.copy()
    dhz_post = np.zeros((NY, NZ))
    fdot_post = np.empty(NX)
    hval_post = np.empty(NY)
    al = np.empty(4)
    la = np.empty(4)
    ws = new_workspace()
    guard = state.guard.copy()
    f_k = np.eye(NX)
    # the intermediates of every step, allocated once
    rk4 = new_rk4_scratch(ws)
    pred = new_prediction_scratch()
    gate_ws = new_gate_scratch()
    meas_buf = new_measurement_buffers()
    update_ws = new_update_scratch(NX, NY)
    nav_ws = new_nav_innovation_scratch()
    innov_nav = np.empty(NY_NAV)
    s_nav = np.empty((NY_NAV, NY_NAV))
    innov = np.empty(NY)
    for k in range(n):
        t_last = t_prev
        had_prev = has_prev
        t_prev = t[k]
        has_prev = True
        if not inp.valid[k]:
            running = False
            continue
        u = inp.u[k]
        y = inp.y[k]
        par = with_angular_term(par0, inp.tan_on[k])
        if running and t[k] - t_last > cfg.step_max_s:
            running = False          # one prediction (4.36) cannot bridge it: an IMU gap nav bridged
        if not running:
            _reinitialise(x, p, y, theta, theta_var, cfg.p0_diag, hold)
            g[:, :] = 0.0
            running = True
        else:
            _predict(x, p, u_prev, dfz_post, t[k] - t_last, par, tp, noise, cfg.theta_per_step, rk4, pred,
                     g, s_c, f_k)
            rows.predicted[k] = True
            if cfg.keep_covariances:
                rows.f_k[k] = f_k
        rows.x_prior[k] = x
        if cfg.keep_covariances:
            rows.p_prior[k] = p
        u_prev[:] = u
        # linearisation at the prior with the current input, the gate of the adaptation states
        model_eval(x, u, par, tp, True, fdot, hval, dfz, dhz, al, la, ws)
        dt_obs = t[k] - t_last if had_prev else DT_OBS_FIRST_S
        gate = adaptation_gate(dfz, dhz, dt_obs, cfg, gate_ws)
        adapt = gate
        if cfg.guarded or not cfg.adaptive:
            # the guarded filter, or a nominal one it may be compared with (G7)
            _nav_innovation(p, y, hval, dhz, g, s_c, noise.r_diag, nav_ws, innov_nav, s_nav)
            e_own = nav_nll_into(innov_nav, s_nav, nav_ws.low, nav_ws.z)
            rows.nll[k] = e_own
        if cfg.guarded and nominal.nll.shape[0] == n and nominal.active[k] and rows.predicted[k]:
            if compare_with_nominal(guard, e_own, nominal.nll[k], dt_obs, cfg.guard):    # (G7)
                x[:] = nominal.x_prior[k]
                p[:, :] = nominal.p_prior[k]
                hold[:] = np.nan
                guard[:] = 0.0
                rows.fallback[k] = True
                rows.x_prior[k] = x
                if cfg.keep_covariances:
                    rows.p_prior[k] = p
                model_eval(x, u, par, tp, True, fdot, hval, dfz, dhz, al, la, ws)
                gate = adaptation_gate(dfz, dhz, dt_obs, cfg, gate_ws)
                _nav_innovation(p, y, hval, dhz, g, s_c, noise.r_diag, nav_ws, innov_nav, s_nav)
        if cfg.guarded:
            adapt = _guarded_gate(gate, guard, x, innov_nav, s_nav, dhz, dt_obs, cfg.guard, rows.guard_stat[k],
                                  nav_ws)
        hold_virtual_measurements(hold, x, adapt)
        m = measurement_rows_into(adapt, meas_buf.rows)
        meas = stack_measurements_into(meas_buf.rows, m, y, hold, hval, dhz, noise.r_diag, s_c, meas_buf)
        for a in range(m):
            innov[a] = meas.y[a] - meas.h[a]
        kalman_update_cross_into(x, p, innov[:m], meas.h_x, meas.r, g, meas.s, update_ws)
        clamp_adaptation_states(x, cfg.theta_min, cfg.theta_max)
        if _diverged(x, p, cfg.v_off_mps, cfg.sideslip_max):
            rows.diverged[k] = True
            running = False
            if cfg.theta_reset:
                _reset_theta(theta, theta_var, cfg.p0_diag)
            continue
        theta[0] = x[X_THETA_FX]
        theta[1] = x[X_THETA_FY]
        theta_var[0] = p[X_THETA_FX, X_THETA_FX]
        theta_var[1] = p[X_THETA_FY, X_THETA_FY]
        # slips for the output and the linearisation for the next prediction, at the posterior
        model_eval(x, u, par, tp, True, fdot_post, hval_post, dfz_post, dhz_post, al, la, ws)
        _store_row(rows, k, x, p, gate, adapt, al, la, innov, cfg.keep_covariances)
    state.x[:] = x
    state.p[:, :] = p
    state.theta[:] = theta
    state.theta_var[:] = theta_var
    state.hold[:] = hold
    state.dfz_post[:, :] = dfz_post
    state.u_prev[:] = u_prev
    state.guard[:] = guard
    return running, t_prev, has_prev
