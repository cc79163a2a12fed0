"""The compiled loop of the estimator over consecutive steps, and the filter state it carries."""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from evade.vse.ekf import (_mm, cross_covariance, discrete_transition, kalman_update_cross,
                           noise_input_matrix)
from evade.vse.model import NU, NW, NX, NY, NZ, P_TAN_AX, P_TAN_AY, model_eval, new_workspace, rk4_step
from evade.vse.observability import assess_observability

# the filter's state between steps (FilterState.scalars): running, t of the previous row, has one
S_RUNNING, S_T_PREV, S_HAS_PREV = range(3)


class FilterState:
    """Everything the estimator carries from one step to the next, as arrays the compiled loop
    updates in place: the estimate x and P, the adaptation states with their variances (they
    survive a pause), the held values of the virtual measurements (4.27)-(4.28), the linearisation
    at the last posterior and the input of the last step (for the next prediction (4.36)-(4.37)),
    and the scalars running / previous row time / whether there was a previous row."""

    def __init__(self, p0_diag: np.ndarray) -> None:
        self.x = np.zeros(NX)
        self.p = np.zeros((NX, NX))
        self.theta = np.ones(2)
        self.theta_var = np.array([p0_diag[3], p0_diag[4]], dtype=np.float64)
        self.hold = np.full(2, np.nan)
        self.dfz_post = np.zeros((NX, NZ))
        self.u_prev = np.zeros(NU)
        self.scalars = np.zeros(3)

    def arrays(self) -> tuple[np.ndarray, ...]:
        return self.x, self.p, self.theta, self.theta_var, self.hold, self.dfz_post, self.u_prev, self.scalars


@njit(cache=True)
def _run_steps(t, u_all, y_all, valid, par, tp, q_c, r_diag, s_unit, p0_diag, cfg, tan_on,
               st_x, st_p, st_theta, st_theta_var, st_hold, st_dfz_post, st_u_prev, st_scalars):
    """The estimator over the steps t (see run_vse for the outputs), continuing from the state
    ``st_*`` (FilterState.arrays(), updated in place): one call over a drive and successive calls
    over its consecutive pieces give the same numbers.

    ``tan_on[k]`` (0/1) scales the psi'' x r term of h_1, h_2 (par[P_TAN_AX], par[P_TAN_AY]) at
    step k: 1 where the navigation outputs lack the angular-acceleration term. ``s_unit``: the
    cross-covariance per 1/sqrt(T_s) (noise_matrices), S_k = s_unit / sqrt(T_s) with the step's
    own T_s like Q_k = Q/T_s (4.37)."""
    n = t.shape[0]
    par = par.copy()
    tan_ax0, tan_ay0 = par[P_TAN_AX], par[P_TAN_AY]
    adaptive = cfg[0] > 0.5
    c_fxfy, c_fx, c_fy = cfg[1], cfg[2], cfg[3]
    th_min, th_max, v_off = cfg[4], cfg[5], cfg[6]
    theta_per_step = cfg[7] > 0.5
    xs = np.full((n, NX), np.nan)
    sig = np.full((n, NX), np.nan)
    conds = np.full((n, 3), np.nan)
    obs = np.zeros((n, 2), dtype=np.bool_)
    alph = np.full((n, 4), np.nan)
    lams = np.full((n, 4), np.nan)
    innov_out = np.full((n, 4), np.nan)
    active = np.zeros(n, dtype=np.bool_)
    diverged = np.zeros(n, dtype=np.bool_)
    x = st_x.copy()
    p = st_p.copy()
    g = np.zeros((NX, NW))
    s_c = np.zeros((NW, NY))
    theta = st_theta.copy()
    hold = st_hold.copy()
    theta_var = st_theta_var.copy()
    running = st_scalars[S_RUNNING] > 0.5
    t_prev = st_scalars[S_T_PREV]
    has_prev = st_scalars[S_HAS_PREV] > 0.5
    u_prev = st_u_prev.copy()
    fdot = np.empty(NX)
    hval = np.empty(NY)
    dfz = np.zeros((NX, NZ))
    dhz = np.zeros((NY, NZ))
    dfz_post = st_dfz_post.copy()     # linearisation at the last posterior, for the next prediction
    dhz_post = np.zeros((NY, NZ))
    fdot_post = np.empty(NX)
    hval_post = np.empty(NY)
    al = np.empty(4)
    la = np.empty(4)
    ws = new_workspace()
    for k in range(n):
        t_last = t_prev
        had_prev = has_prev
        t_prev = t[k]
        has_prev = True
        if not valid[k]:
            running = False
            continue
        u = u_all[k]
        y = y_all[k]
        par[P_TAN_AX] = tan_ax0 * tan_on[k]
        par[P_TAN_AY] = tan_ay0 * tan_on[k]
        if not running:
            # (re-)initialisation: v_x from v_CG, v_y = 0, psi' measured, theta kept
            x[0] = y[3]
            x[1] = 0.0
            x[2] = y[2]
            x[3] = theta[0]
            x[4] = theta[1]
            p[:, :] = 0.0
            for a in range(3):
                p[a, a] = p0_diag[a]
            p[3, 3] = theta_var[0]
            p[4, 4] = theta_var[1]
            g[:, :] = 0.0
            hold[:] = np.nan
            running = True
        else:
            dt = t[k] - t_last
            # prediction (4.36)-(4.37), linearised at the previous posterior (dfz_post)
            f_k = discrete_transition(dfz_post[:, 0:NX], dt)
            g = noise_input_matrix(dfz_post, dt, theta_per_step)
            q_k = q_c / dt
            s_c = cross_covariance(s_unit, dt)                 # (D.3)-(D.4) with this step's T_s
            x = rk4_step(x, u_prev, par, tp, dt, ws)
            p = _mm(_mm(f_k, p), f_k.T.copy()) + _mm(_mm(g, q_k), g.T.copy())   # (4.37)
        u_prev[:] = u
        # linearisation at the prior with the current input
        model_eval(x, u, par, tp, True, fdot, hval, dfz, dhz, al, la, ws)
        dt_obs = t[k] - t_last if had_prev else 0.01
        f_obs = discrete_transition(dfz[:, 0:NX], dt_obs)
        h_full = dhz[:, 0:NX].copy()
        o_fx, o_fy, n_fxfy, n_fx, n_fy = assess_observability(h_full, f_obs, c_fxfy, c_fx, c_fy)
        if not adaptive:
            o_fx = False
            o_fy = False
        # virtual measurements (4.27)-(4.28): hold the value a state had when it became unobservable
        if o_fx:
            hold[0] = np.nan
        elif np.isnan(hold[0]):
            hold[0] = x[3]
        if o_fy:
            hold[1] = np.nan
        elif np.isnan(hold[1]):
            hold[1] = x[4]
        rows = np.empty(NY, dtype=np.int64)
        m = 4
        for a in range(4):
            rows[a] = a
        if not o_fx:
            rows[m] = 4
            m += 1
        if not o_fy:
            rows[m] = 5
            m += 1
        idx = rows[:m]
        y_meas = np.empty(m)
        h_pred = np.empty(m)
        hm = np.empty((m, NX))
        rm = np.zeros((m, m))
        sm = np.empty((NW, m))
        for a in range(m):
            row = idx[a]
            if row < 4:
                y_meas[a] = y[row]
            else:
                y_meas[a] = hold[row - 4]
            h_pred[a] = hval[row]
            hm[a, :] = h_full[row, :]
            rm[a, a] = r_diag[row]
            sm[:, a] = s_c[:, row]
        innov = y_meas - h_pred
        x, p = kalman_update_cross(x, p, innov, hm, rm, g, sm)
        x[3] = min(max(x[3], th_min), th_max)
        x[4] = min(max(x[4], th_min), th_max)
        ok = True
        for a in range(NX):
            if not np.isfinite(x[a]) or not np.isfinite(p[a, a]) or p[a, a] < 0.0:
                ok = False
        if not ok or x[0] < 0.5 * v_off:
            diverged[k] = True
            running = False
            continue
        theta[0] = x[3]
        theta[1] = x[4]
        theta_var[0] = p[3, 3]
        theta_var[1] = p[4, 4]
        # slips for the output and the linearisation for the next prediction, at the posterior
        model_eval(x, u, par, tp, True, fdot_post, hval_post, dfz_post, dhz_post, al, la, ws)
        xs[k] = x
        for a in range(NX):
            sig[k, a] = math.sqrt(p[a, a])
        conds[k, 0] = n_fx
        conds[k, 1] = n_fy
        conds[k, 2] = n_fxfy
        obs[k, 0] = o_fx
        obs[k, 1] = o_fy
        alph[k] = al
        lams[k] = la
        innov_out[k] = innov[0:4]
        active[k] = True
    st_x[:] = x
    st_p[:, :] = p
    st_theta[:] = theta
    st_theta_var[:] = theta_var
    st_hold[:] = hold
    st_dfz_post[:, :] = dfz_post
    st_u_prev[:] = u_prev
    st_scalars[S_RUNNING] = 1.0 if running else 0.0
    st_scalars[S_T_PREV] = t_prev
    st_scalars[S_HAS_PREV] = 1.0 if has_prev else 0.0
    return xs, sig, conds, obs, alph, lams, innov_out, active, diverged
