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
from evade.linalg import copy_matrix_into, copy_vector_into, matmul_abt_into, matmul_small_into
from evade.vse.adaptation import (AdaptationGate, GateScratch, MeasurementBuffers, adaptation_gate,
                                  clamp_adaptation_states, hold_virtual_measurements, measurement_rows_into,
                                  new_gate_scratch, new_measurement_buffers, stack_measurements_into)
from evade.vse.ekf import (PredictionScratch, UpdateScratch, cross_covariance_into, discrete_transition_into,
                           kalman_update_cross_into, new_prediction_scratch, new_update_scratch,
                           noise_input_matrix_into)
from evade.vse.guard import (GuardSettings, NavInnovationScratch, accumulate_guard_into, compare_with_nominal,
                             guard_decision, guard_settings, nav_innovation_covariance_into, nav_nll_into,
                             new_guard_sums, new_nav_innovation_scratch)
from evade.vse.layout import (NU, NW, NX, NY, NY_NAV, NZ, X_THETA_FX, X_THETA_FY, X_VX, X_VY, X_YAW_RATE,
                              Y_V_CG, Y_YAW_RATE)
from evade.vse.model import (Rk4Scratch, model_eval, new_rk4_scratch, new_workspace, rk4_step_from_slope_into,
                             rk4_step_into, with_angular_term)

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
    observability_test: bool       # (4.42)-(4.47) run at every step: off only for a nominal filter that
                                   # runs beside an adaptive one, whose test its rows never use


def estimator_config(profile, keep_covariances: bool = True, observability_test: bool = True) -> EstimatorConfig:
    """The [vse] settings of the compiled loop. ``observability_test`` false skips (4.42)-(4.47)
    (cond_* NaN, never observable); only a non-adaptive filter may skip it."""
    c = profile["vse"]
    if not observability_test and c["adaptive"]:
        raise ValueError("an adaptive filter needs the observability test (4.44)-(4.47)")
    p0 = np.array([c["sigma_p0_v_x_mps"], c["sigma_p0_v_y_mps"], c["sigma_p0_yaw_rate_radps"],
                   c["sigma_p0_theta_fx"], c["sigma_p0_theta_fy"]]) ** 2
    return EstimatorConfig(bool(c["adaptive"]), float(c["cond_threshold_fxfy"]), float(c["cond_threshold_fx"]),
                           float(c["cond_threshold_fy"]), float(c["theta_min"]), float(c["theta_max"]),
                           float(c["v_off_mps"]), c["theta_random_walk"] == "per_step", p0,
                           c["adaptation"] == "guarded", guard_settings(c),
                           math.tan(float(c["diverged_sideslip_max_rad"])), bool(c["diverged_theta_reset"]),
                           float(c["step_max_s"]), bool(keep_covariances), bool(observability_test))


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
def _predict(x, p, u_prev, dfz_post, fdot_post, fdot_post_known, dt, par, tp, noise, theta_per_step, rk4, sc,
             g, s_c, f_k):
    """Prediction (4.36)-(4.37), linearised at the previous posterior (dfz_post), in place: x, P,
    and G_k, S_k (D.3)-(D.4), F_k (4.34) with this step's T_s; ``rk4`` from new_rk4_scratch, ``sc``
    from new_prediction_scratch. With ``fdot_post_known``, fdot_post is f at (x, u_prev), the first
    stage of the Runge-Kutta step (the posterior's model evaluation computed it; f does not depend
    on the psi'' x r coefficients that ``par`` may change from one step to the next)."""
    discrete_transition_into(dfz_post[:, 0:NX], dt, sc.ad, f_k)
    noise_input_matrix_into(dfz_post, dt, theta_per_step, g)
    q_k = sc.q_k
    for i in range(NW):
        for j in range(NW):
            q_k[i, j] = noise.q_c[i, j] / dt
    cross_covariance_into(noise.s_unit, dt, s_c)
    if fdot_post_known:
        rk4_step_from_slope_into(x, fdot_post, u_prev, par, tp, dt, rk4, x)
    else:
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
        copy_matrix_into(p, rows.p_post[k])
    rows.adapt[k, 0] = adapt.obs_fx
    rows.adapt[k, 1] = adapt.obs_fy
    copy_vector_into(x, rows.x[k])
    for a in range(NX):
        rows.sigma[k, a] = math.sqrt(p[a, a])
    rows.cond[k, 0] = gate.cond_fx
    rows.cond[k, 1] = gate.cond_fy
    rows.cond[k, 2] = gate.cond_fxfy
    rows.obs[k, 0] = gate.obs_fx
    rows.obs[k, 1] = gate.obs_fy
    copy_vector_into(al, rows.alpha[k])
    copy_vector_into(la, rows.lam[k])
    copy_vector_into(innov[0:NY_NAV], rows.innov[k])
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


class StepWorkspace(NamedTuple):
    """What the compiled loop works in (new_step_workspace): the working copies of the filter
    state's arrays, copied back after the loop, and every intermediate of a step, allocated once
    per call so that the loop allocates nothing."""

    filt: FilterArrays     # x, P, theta, ... as the loop updates them
    g: np.ndarray          # (NX, NW) G_k (4.34)
    s_c: np.ndarray        # (NW, NY) S_k (D.3)-(D.4)
    f_k: np.ndarray        # (NX, NX) F_k (4.34)
    fdot: np.ndarray       # (NX,) f, h and their Jacobians at the prior
    hval: np.ndarray       # (NY,)
    dfz: np.ndarray        # (NX, NZ)
    dhz: np.ndarray        # (NY, NZ)
    fdot_post: np.ndarray  # (NX,) the same at the posterior (df/dz in filt.dfz_post)
    hval_post: np.ndarray  # (NY,)
    dhz_post: np.ndarray   # (NY, NZ)
    alpha: np.ndarray      # (4,) slip angles and ratios of the last model evaluation
    lam: np.ndarray        # (4,)
    model: np.ndarray      # model_eval's workspace (new_workspace)
    rk4: Rk4Scratch
    pred: PredictionScratch
    gate: GateScratch
    meas: MeasurementBuffers
    update: UpdateScratch
    nav: NavInnovationScratch
    innov_nav: np.ndarray  # (NY_NAV,) the nav rows' innovation at the prior and its covariance
    s_nav: np.ndarray      # (NY_NAV, NY_NAV)
    innov: np.ndarray      # (NY,) the update's innovation, its first m entries


@kernel
def new_step_workspace(state):
    """StepWorkspace with working copies of ``state`` (FilterArrays)."""
    filt = FilterArrays(state.x.copy(), state.p.copy(), state.theta.copy(), state.theta_var.copy(),
                        state.hold.copy(), state.dfz_post.copy(), state.u_prev.copy(), state.guard.copy())
    model = new_workspace()
    return StepWorkspace(filt, np.zeros((NX, NW)), np.zeros((NW, NY)), np.eye(NX), np.empty(NX), np.empty(NY),
                         np.zeros((NX, NZ)), np.zeros((NY, NZ)), np.empty(NX), np.empty(NY), np.zeros((NY, NZ)),
                         np.empty(4), np.empty(4), model, new_rk4_scratch(model), new_prediction_scratch(),
                         new_gate_scratch(), new_measurement_buffers(), new_update_scratch(NX, NY),
                         new_nav_innovation_scratch(), np.empty(NY_NAV), np.empty((NY_NAV, NY_NAV)), np.empty(NY))


@kernel
def _run_steps(inp, par0, tp, noise, cfg, state, clock, nominal, rows):
    """run_steps' compiled loop, filling ``rows`` (StepRows) in place: (running, t_prev, has_prev)."""
    ws = new_step_workspace(state)
    running, t_prev, has_prev = _steps(inp, par0, tp, noise, cfg, clock, nominal, rows, ws)
    work = ws.filt
    state.x[:] = work.x
    state.p[:, :] = work.p
    state.theta[:] = work.theta
    state.theta_var[:] = work.theta_var
    state.hold[:] = work.hold
    state.dfz_post[:, :] = work.dfz_post
    state.u_prev[:] = work.u_prev
    state.guard[:] = work.guard
    return running, t_prev, has_prev


@kernel(refcounted=False)
def _steps(inp, par0, tp, noise, cfg, clock, nominal, rows, ws):
    """The steps of run_steps in the workspace ``ws`` (StepWorkspace), which holds the filter state
    before and after them: (running, t_prev, has_prev). It allocates nothing, so it runs without
    reference counting."""
    t = inp.t
    n = t.shape[0]
    x, p, theta, theta_var, hold, dfz_post, u_prev, guard = ws.filt
    g, s_c, f_k = ws.g, ws.s_c, ws.f_k
    fdot, hval, dfz, dhz = ws.fdot, ws.hval, ws.dfz, ws.dhz
    fdot_post, hval_post, dhz_post = ws.fdot_post, ws.hval_post, ws.dhz_post
    al, la, innov, innov_nav, s_nav = ws.alpha, ws.lam, ws.innov, ws.innov_nav, ws.s_nav
    running, t_prev, has_prev = clock.running, clock.t_prev, clock.has_prev
    fdot_post_known = False        # fdot_post is f at (x, u_prev): the last step ended at the posterior's evaluation
    for k in range(n):
        slope_known = fdot_post_known
        fdot_post_known = False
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
            _predict(x, p, u_prev, dfz_post, fdot_post, slope_known, t[k] - t_last, par, tp, noise,
                     cfg.theta_per_step, ws.rk4, ws.pred, g, s_c, f_k)
            rows.predicted[k] = True
            if cfg.keep_covariances:
                copy_matrix_into(f_k, rows.f_k[k])
        copy_vector_into(x, rows.x_prior[k])
        if cfg.keep_covariances:
            copy_matrix_into(p, rows.p_prior[k])
        copy_vector_into(u, u_prev)
        # linearisation at the prior with the current input, the gate of the adaptation states
        model_eval(x, u, par, tp, True, fdot, hval, dfz, dhz, al, la, ws.model)
        dt_obs = t[k] - t_last if had_prev else DT_OBS_FIRST_S
        gate = adaptation_gate(dfz, dhz, dt_obs, cfg, ws.gate)
        adapt = gate
        if cfg.guarded or not cfg.adaptive:
            # the guarded filter, or a nominal one it may be compared with (G7)
            _nav_innovation(p, y, hval, dhz, g, s_c, noise.r_diag, ws.nav, innov_nav, s_nav)
            e_own = nav_nll_into(innov_nav, s_nav, ws.nav.low, ws.nav.z)
            rows.nll[k] = e_own
        if cfg.guarded and nominal.nll.shape[0] == n and nominal.active[k] and rows.predicted[k]:
            if compare_with_nominal(guard, e_own, nominal.nll[k], dt_obs, cfg.guard):    # (G7)
                copy_vector_into(nominal.x_prior[k], x)
                copy_matrix_into(nominal.p_prior[k], p)
                hold[:] = np.nan
                guard[:] = 0.0
                rows.fallback[k] = True
                copy_vector_into(x, rows.x_prior[k])
                if cfg.keep_covariances:
                    copy_matrix_into(p, rows.p_prior[k])
                model_eval(x, u, par, tp, True, fdot, hval, dfz, dhz, al, la, ws.model)
                gate = adaptation_gate(dfz, dhz, dt_obs, cfg, ws.gate)
                _nav_innovation(p, y, hval, dhz, g, s_c, noise.r_diag, ws.nav, innov_nav, s_nav)
        if cfg.guarded:
            adapt = _guarded_gate(gate, guard, x, innov_nav, s_nav, dhz, dt_obs, cfg.guard, rows.guard_stat[k],
                                  ws.nav)
        hold_virtual_measurements(hold, x, adapt)
        m = measurement_rows_into(adapt, ws.meas.rows)
        meas = stack_measurements_into(ws.meas.rows, m, y, hold, hval, dhz, noise.r_diag, s_c, ws.meas)
        for a in range(m):
            innov[a] = meas.y[a] - meas.h[a]
        kalman_update_cross_into(x, p, innov[:m], meas.h_x, meas.r, g, meas.s, ws.update)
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
        model_eval(x, u, par, tp, True, fdot_post, hval_post, dfz_post, dhz_post, al, la, ws.model)
        fdot_post_known = True
        _store_row(rows, k, x, p, gate, adapt, al, la, innov, cfg.keep_covariances)
    return running, t_prev, has_prev
