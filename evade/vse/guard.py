"""The guarded adaptation (vse.adaptation = "guarded"): theta_Fx, theta_Fy move only where the
innovations say that the model is wrong in the way the scaling can fix (docs/vse.md,
"Adaptation that cannot hurt").

Per step, on the force rows (a_x, a_y) of the prior, with the innovation nu, its covariance S
(the a_x, a_y block of (4.38)'s) and the sensitivity h_i = dh/dtheta_i of the predicted
measurement (the rows the tyre forces enter directly; the yaw rate and v_CG rows see theta only
through the state, and their own misfit, e.g. a v_CG noise beyond sigma_R,v_CG, is not theta's):

    g_i = h_i^T S^-1 nu          (G1) score of theta_i: gradient of the log-likelihood
    I_i = h_i^T S^-1 h_i         (G2) its Fisher information
    e   = nu^T S^-1 nu           (G3) normalised innovation squared (NIS)

summed with exponential forgetting lambda = exp(-T_s / vse.guard_window_s) over the past
(G = lambda G + g, I = lambda I + i, I2 = lambda^2 I2 + i, E = lambda E + e, N = lambda N + 1),
and G_b,i, I_b,i likewise for the alternative "an offset on the row" (h = e_a_x for theta_Fx, e_a_y
for theta_Fy: a bank or grade, a sensor misalignment, a roll the model lacks).
G_i^2 / I_i is the drop of the (forgetting-weighted) NIS E when theta_i takes its best value.
theta_i may move at this step when all of

    T_i = G_i^2 / I2_i  > vse.guard_score_min                      (G4) score test: theta_i = its
                                                                        value is rejected
    theta_i + G_i / I_i in [vse.guard_theta_min, guard_theta_max]  (G5) the Gauss-Newton step stays
                                                                        physical (never the clamp)
    G_i^2 / I_i >= vse.guard_offset_ratio_min G_b,i^2 / I_b,i      (G6) scaling the force fits the
                                                                        innovations better than an
                                                                        offset on its row would: the
                                                                        misfit is of theta's kind
hold, and the observability test (4.44)-(4.47) judges theta_i observable. Otherwise it is held
by its virtual measurement (4.27)-(4.28) as an unobservable one is.

A nominal filter (vse.adaptive = false, the same inputs) runs beside it; with
l = nu^T S^-1 nu + log det S (-2 log-likelihood) of the four nav rows of each filter's prior and
D = lambda D + (l_own - l_nominal),

    D > vse.guard_nll_margin                                       (G7) the adapted filter explains
                                                                        the measurements worse than
                                                                        the nominal one
replaces the adapted filter's prior by the nominal filter's (theta = 1, its covariance) and
clears the sums: the adaptation starts again from the nominal filter, which it must beat.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from evade.jit import kernel
from evade.linalg import matmul_abt_into, matmul_small_into, solve_spd_right_into
from evade.vse.layout import NX, NY_NAV, THX, THY, X_THETA_FX, X_THETA_FY

# layout of the guard sums (FilterArrays.guard): per theta (fx, fy) G, I, I2 and the offset's
# G_b, I_b; then E and N
GUARD_G, GUARD_I, GUARD_I2, GUARD_GB, GUARD_IB = 0, 1, 2, 3, 4
N_PER_THETA = 5
GUARD_E, GUARD_N = 10, 11
GUARD_D = 12        # forgetting sum of the -2 log-likelihood difference to the nominal filter (G7)
N_GUARD = 13
# the rows the test reads: a_x, a_y (Y_AX, Y_AY), the rows the tyre forces enter directly (4.23)-(4.24)
N_FORCE_ROWS = 2


class GuardSettings(NamedTuple):
    """The vse.guard_* keys the compiled loop reads."""

    window_s: float
    score_min: float
    theta_lo: float
    theta_hi: float
    offset_ratio_min: float
    nll_margin: float


class GuardDecision(NamedTuple):
    """Whether theta_Fx, theta_Fy may move at this step, and the score statistics (G4)."""

    free_fx: bool
    free_fy: bool
    score_fx: float
    score_fy: float


class NavInnovationScratch(NamedTuple):
    """The intermediates of the nav rows' innovation covariance, its likelihood and the guard's
    score sums (new_nav_innovation_scratch)."""

    gs: np.ndarray         # (NX, NY_NAV) G S_k of the nav rows
    hgs: np.ndarray        # (NY_NAV, NY_NAV) H G S_k
    hp: np.ndarray         # (NY_NAV, NX) H P
    s: np.ndarray          # (NY_NAV, NY_NAV) S before the symmetrisation
    low: np.ndarray        # (NY_NAV, NY_NAV) Cholesky factor of S (G7)
    z: np.ndarray          # (NY_NAV,)
    b: np.ndarray          # (5, N_FORCE_ROWS) nu, h_Fx, h_Fy and the offsets of (G1)-(G6)
    w: np.ndarray          # (5, N_FORCE_ROWS) the same times S^-1
    low_force: np.ndarray  # (N_FORCE_ROWS, N_FORCE_ROWS) Cholesky factor of the force rows' S
    z_force: np.ndarray    # (N_FORCE_ROWS,)


@kernel
def new_nav_innovation_scratch():
    return NavInnovationScratch(np.empty((NX, NY_NAV)), np.empty((NY_NAV, NY_NAV)), np.empty((NY_NAV, NX)),
                                np.empty((NY_NAV, NY_NAV)), np.empty((NY_NAV, NY_NAV)), np.empty(NY_NAV),
                                np.empty((5, N_FORCE_ROWS)), np.empty((5, N_FORCE_ROWS)),
                                np.empty((N_FORCE_ROWS, N_FORCE_ROWS)), np.empty(N_FORCE_ROWS))


@kernel(inline="always")
def nav_innovation_covariance_into(p, h_nav, r_diag, g, s_c, sc, out):
    """out <- S = H P H^T + R + H G S_k + (H G S_k)^T of the nav rows (the innovation covariance of
    (4.38)), symmetrised as 0.5 (S + S^T); ``sc`` from new_nav_innovation_scratch."""
    gs = sc.gs
    hgs = sc.hgs
    hp = sc.hp
    s = sc.s
    matmul_small_into(g, s_c[:, 0:NY_NAV], gs)
    matmul_small_into(h_nav, gs, hgs)
    matmul_small_into(h_nav, p, hp)
    matmul_abt_into(hp, h_nav, s)
    for i in range(NY_NAV):
        for j in range(NY_NAV):
            s[i, j] = (s[i, j] + hgs[i, j]) + hgs[j, i]
    for a in range(NY_NAV):
        s[a, a] += r_diag[a]
    for i in range(NY_NAV):
        for j in range(NY_NAV):
            out[i, j] = 0.5 * (s[i, j] + s[j, i])


@kernel(inline="always")
def nav_innovation_covariance(p, h_nav, r_diag, g, s_c):
    """S of the nav rows (nav_innovation_covariance_into into a new array)."""
    out = np.empty((NY_NAV, NY_NAV))
    nav_innovation_covariance_into(p, h_nav, r_diag, g, s_c, new_nav_innovation_scratch(), out)
    return out


@kernel(inline="always")
def accumulate_guard_into(guard, innov_nav, s_nav, dhz, dt, window_s, sc):
    """(G1)-(G3) of this step on the force rows a_x, a_y added to the forgetting sums ``guard``
    (in place), the intermediates in ``sc`` (new_nav_innovation_scratch); a step whose S is not
    positive definite adds nothing."""
    lam = math.exp(-dt / window_s)
    b = sc.b
    b[:, :] = 0.0
    for a in range(N_FORCE_ROWS):
        b[0, a] = innov_nav[a]
        b[1, a] = dhz[a, THX]
        b[2, a] = dhz[a, THY]
    b[3, 0] = 1.0                     # an offset on a_x, the alternative to theta_Fx (G6)
    b[4, 1] = 1.0                     # an offset on a_y, the alternative to theta_Fy
    w = sc.w
    solve_spd_right_into(b, s_nav[0:N_FORCE_ROWS, 0:N_FORCE_ROWS], sc.low_force, sc.z_force, w)  # nu^T S^-1, h^T S^-1 ...
    if not np.isfinite(w[0, 0]):
        return
    e = 0.0
    for a in range(N_FORCE_ROWS):
        e += w[0, a] * innov_nav[a]
    for j in range(2):
        g_j = 0.0
        i_j = 0.0
        gb_j = 0.0
        ib_j = 0.0
        for a in range(N_FORCE_ROWS):
            g_j += w[1 + j, a] * innov_nav[a]                                  # (G1)
            i_j += w[1 + j, a] * b[1 + j, a]                                   # (G2)
            gb_j += w[3 + j, a] * innov_nav[a]
            ib_j += w[3 + j, a] * b[3 + j, a]
        base = N_PER_THETA * j
        guard[base + GUARD_G] = lam * guard[base + GUARD_G] + g_j
        guard[base + GUARD_I] = lam * guard[base + GUARD_I] + i_j
        guard[base + GUARD_I2] = lam * lam * guard[base + GUARD_I2] + i_j
        guard[base + GUARD_GB] = lam * guard[base + GUARD_GB] + gb_j
        guard[base + GUARD_IB] = lam * guard[base + GUARD_IB] + ib_j
    guard[GUARD_E] = lam * guard[GUARD_E] + e                                  # (G3)
    guard[GUARD_N] = lam * guard[GUARD_N] + 1.0


@kernel(inline="always")
def accumulate_guard(guard, innov_nav, s_nav, dhz, dt, window_s):
    """(G1)-(G3) added to ``guard`` (accumulate_guard_into with its own scratch)."""
    accumulate_guard_into(guard, innov_nav, s_nav, dhz, dt, window_s, new_nav_innovation_scratch())


@kernel(inline="always")
def nav_nll_into(innov_nav, s_nav, low, z):
    """-2 log p(nu) + const = nu^T S^-1 nu + log det S of the four nav rows (G7), by Cholesky
    with the scratch ``low`` (NY_NAV, NY_NAV) and ``z`` (NY_NAV,); 0 when S is not positive definite."""
    m = NY_NAV
    low[:, :] = 0.0
    log_det = 0.0
    for i in range(m):
        for j in range(i + 1):
            acc = s_nav[i, j]
            for k in range(j):
                acc -= low[i, k] * low[j, k]
            if i == j:
                if acc <= 0.0:
                    return 0.0
                low[i, i] = math.sqrt(acc)
                log_det += 2.0 * math.log(low[i, i])
            else:
                low[i, j] = acc / low[j, j]
    nis = 0.0
    for i in range(m):
        acc = innov_nav[i]
        for k in range(i):
            acc -= low[i, k] * z[k]
        z[i] = acc / low[i, i]
        nis += z[i] * z[i]
    return nis + log_det


@kernel(inline="always")
def nav_nll(innov_nav, s_nav):
    """-2 log p(nu) + const of the four nav rows (G7) (nav_nll_into with its own scratch)."""
    return nav_nll_into(innov_nav, s_nav, np.empty((NY_NAV, NY_NAV)), np.empty(NY_NAV))


@kernel(inline="always")
def compare_with_nominal(guard, nll_own, nll_nom, dt, st):
    """(G7): adds the difference of both filters' -2 log-likelihood to its forgetting sum; True
    when it exceeds the margin (the adaptation made the fit worse than the nominal filter's)."""
    lam = math.exp(-dt / st.window_s)
    guard[GUARD_D] = lam * guard[GUARD_D] + (nll_own - nll_nom)
    return guard[GUARD_D] > st.nll_margin


@kernel(inline="always")
def _theta_free(guard, j, theta, st):
    """(G4)-(G6) for theta j (0: Fx, 1: Fy): (may move, T_j)."""
    base = N_PER_THETA * j
    g_sum, i_sum, i2_sum = guard[base + GUARD_G], guard[base + GUARD_I], guard[base + GUARD_I2]
    gb_sum, ib_sum = guard[base + GUARD_GB], guard[base + GUARD_IB]
    if not (i_sum > 0.0 and i2_sum > 0.0 and ib_sum > 0.0):
        return False, 0.0
    t_score = g_sum * g_sum / i2_sum                                           # (G4)
    theta_step = theta + g_sum / i_sum                                         # (G5)
    fit_theta = g_sum * g_sum / i_sum                                          # (G6)
    fit_offset = gb_sum * gb_sum / ib_sum
    free = (t_score > st.score_min and st.theta_lo <= theta_step <= st.theta_hi
            and fit_theta >= st.offset_ratio_min * fit_offset)
    return free, t_score


@kernel(inline="always")
def guard_decision(guard, x, st):
    """(G4)-(G6) for both adaptation states at the prior x."""
    f_x, t_x = _theta_free(guard, 0, x[X_THETA_FX], st)
    f_y, t_y = _theta_free(guard, 1, x[X_THETA_FY], st)
    return GuardDecision(f_x, f_y, t_x, t_y)


def guard_settings(vse_section) -> GuardSettings:
    c = vse_section
    return GuardSettings(float(c["guard_window_s"]), float(c["guard_score_min"]), float(c["guard_theta_min"]),
                         float(c["guard_theta_max"]), float(c["guard_offset_ratio_min"]), float(c["guard_nll_margin"]))


def new_guard_sums() -> np.ndarray:
    return np.zeros(N_GUARD)

