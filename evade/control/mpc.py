"""The LTV-MPC core of ch. 5.2.4 / 5.3.4: linearise, discretise exactly, condense, solve.

At each step k the nonlinear prediction model is linearised at (x_k, u_{k-1}, kappa_k) (5.17,
5.44) into ``x_dot = A x + B u + E z + g`` (g = f0 - A x0 - B u0 - E z0 makes it affine in the
absolute variables). It is discretised exactly with the matrix exponential of the augmented
matrix (zero-order hold on u and z), giving (5.15)/(5.42) ``x+ = Ad x + Bd u + Ed z + Gd``.
With ``MpcSetup.relinearise_stride`` > 0 (evade's addition) the model is linearised again every so
many prediction steps at the state the previous plan reaches there, and the QP is condensed over
these time-varying models (``condense_varying``).

The QP is condensed over the input moves: with ``u_{k+j} = u_{k-1} + sum_{i<=min(j,Hu-1)} du_i``
every output is ``y_j = y_free_j + sum_q S_{j-q} du_q`` where ``S_i = sum_{p<i} C Ad^p Bd`` is the
step response; the free response and S are one recursion over the horizon (numba). Decision
variables ``v = [du_0 .. du_{Hu-1}, eps_f, eps_r]`` (27 for the steering-only problem), named by
DecisionLayout, as are the constraint rows.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from evade.jit import kernel
from evade.control.fallback import Fallback
from evade.control.qp import QP, QPResult
from evade.linalg import matmul_small, matvec_small


@dataclass(frozen=True)
class MpcSetup:
    """Horizons, weights and bounds of one CFTOC (5.18)-(5.19) / (5.46)-(5.47)."""

    n_state: int
    n_input: int
    n_output: int                 # tracked outputs (dy [, v_CG])
    prediction_horizon: int       # H_p
    control_horizon: int          # H_u
    sample_time_s: float          # T_s
    q: tuple[float, ...]          # (5.18a) / (5.48), per output
    q_terminal: tuple[float, ...]  # (5.18b) / (5.49)
    r: tuple[float, ...]          # (5.18c) / (5.50), per input
    rho: tuple[float, float]      # (5.18d) rho_f, rho_r
    slack_quadratic: float        # regularisation of the slack Hessian (not in the thesis)
    u_min: tuple[float, ...]      # (5.19f) / (5.47f)
    u_max: tuple[float, ...]      # (5.19g)
    du_min: tuple[float, ...]     # (5.19d)
    du_max: tuple[float, ...]     # (5.19e)
    # dead time of each input in controller steps (not in the thesis, whose actuator models are
    # first-order lags only, (2.34)-(2.35)); () or 0 = none. See delay_augmented.
    input_delay_steps: tuple[int, ...] = ()
    # one-sided weight per output on the amount it falls below its reference (not in the thesis):
    # the cost gains w sum_j max(0, y_ref_j - y_j)^2 through one slack per step and such output,
    # s_j >= y_ref_j - y_j, s_j >= 0. () or 0 = none. The steering/braking controller weighs v_CG
    # under v_ref this way: the car cannot accelerate back to the reference.
    under_weight: tuple[float, ...] = ()
    # the under slacks sit on every under_stride-th prediction step (j = stride, 2 stride, .., with
    # the weight times stride): fewer QP variables, same total weight over the horizon
    under_stride: int = 1
    # shortfall allowed for free per output: the slack is s_j >= y_ref_j - margin - y_j
    under_margin: tuple[float, ...] = ()
    # re-linearise along the previous plan (not in the thesis, which linearises once at the current
    # operating point, (5.17)/(5.44)): every this-th prediction step the model is linearised again at
    # the state that the previous plan, shifted by one step, reaches there; 0 = the thesis' one model
    relinearise_stride: int = 0


@dataclass(frozen=True)
class DecisionLayout:
    """Where each part of the condensed QP lives: the decision vector
    ``v = [du_0 .. du_{Hu-1} (m each), eps_f, eps_r]`` and the constraint rows
    ``[u limits (Hu m) (5.19f)-(5.19g); alpha <= alpha_max + eps (2 Hp) (5.19i), (5.19k);
    alpha >= alpha_min - eps (2 Hp) (5.19h), (5.19j)]``, per step j the rows (front, rear)."""

    n_input: int                  # m
    control_horizon: int          # H_u
    prediction_horizon: int       # H_p
    n_slack: int = 2              # (5.18d) eps_f, eps_r
    n_under: int = 0              # one-sided output slacks s_j (MpcSetup.under_weight), after eps

    @property
    def n_du(self) -> int:
        return self.control_horizon * self.n_input

    @property
    def n_var(self) -> int:
        return self.n_du + self.n_slack + self.n_under

    @property
    def du(self) -> slice:
        return slice(0, self.n_du)

    @property
    def slack(self) -> slice:
        return slice(self.n_du, self.n_du + self.n_slack)

    @property
    def under(self) -> slice:
        """The one-sided output slacks s_j >= y_ref_j - y_j (empty without MpcSetup.under_weight)."""
        return slice(self.n_du + self.n_slack, self.n_var)

    @property
    def rows_input(self) -> slice:
        return slice(0, self.n_du)

    @property
    def rows_alpha_max(self) -> slice:
        return slice(self.n_du, self.n_du + 2 * self.prediction_horizon)

    @property
    def rows_alpha_min(self) -> slice:
        return slice(self.n_du + 2 * self.prediction_horizon, self.n_du + 4 * self.prediction_horizon)

    @property
    def rows_under(self) -> slice:
        """y_j + s_j >= y_ref_j, one row per under slack (after the slip rows)."""
        return slice(self.n_du + 4 * self.prediction_horizon, self.n_rows)

    @property
    def n_rows(self) -> int:
        return self.n_du + 4 * self.prediction_horizon + self.n_under


@dataclass
class Linearisation:
    """Continuous-time affine model at the operating point plus the slip angle rows."""

    a: np.ndarray        # (n, n)
    b: np.ndarray        # (n, m)
    e: np.ndarray        # (n,)
    g: np.ndarray        # (n,) affine term
    c_out: np.ndarray    # (ny, n) output rows (5.16)/(5.43)
    pi_out: np.ndarray   # (ny,)
    c_alpha: np.ndarray  # (2, n) linearised slip angles alpha ~ c_alpha x + pi_alpha
    pi_alpha: np.ndarray  # (2,)


@dataclass
class MpcSolution:
    u: np.ndarray                  # input to apply u_k
    du_plan: np.ndarray            # (Hu, m)
    slack: np.ndarray              # (2,) eps_f, eps_r
    y_pred: np.ndarray             # (Hp, ny) predicted outputs for the plan
    alpha_pred: np.ndarray         # (Hp, 2) predicted slip angles for the plan
    active: dict[str, bool]        # constraint groups active in the plan
    result: QPResult
    failed: bool                   # solver failed: the shifted previous plan was applied
    timing_ms: dict[str, float] = field(default_factory=dict)


def affine_term(f0: np.ndarray, a: np.ndarray, b: np.ndarray, e: np.ndarray,
                x0: np.ndarray, u0: np.ndarray, z0: float) -> np.ndarray:
    """g of the affine linearisation f ~ A x + B u + E z + g (absolute variables, cf. Gamma in 5.15)."""
    return f0 - a @ x0 - b @ u0 - e * z0


@kernel
def expm_small(a):
    """Matrix exponential by scaling and squaring with a degree-16 Taylor polynomial.

    After scaling ||A||_1 2^-s <= 0.25 the truncation error is below 0.25^17/17! ~ 1e-25 relative,
    i.e. exact to round-off; checked against scipy.linalg.expm in the tests.
    """
    n = a.shape[0]
    norm = 0.0
    for j in range(n):
        c = 0.0
        for i in range(n):
            c += abs(a[i, j])
        norm = max(norm, c)
    s = 0
    while norm > 0.25:
        norm *= 0.5
        s += 1
    scale = 0.5 ** s
    x = a * scale
    # Horner: I + X (I + X/2 (I + X/3 (...)))
    res = np.eye(n)
    for k in range(16, 0, -1):
        res = np.eye(n) + matmul_small(x, res) / k
    for _ in range(s):
        res = matmul_small(res, res)
    return res


@kernel
def discretise_affine(a, b, e, g, ts):
    """Exact ZOH discretisation: expm(T_s [[A, B, E, g], [0, 0, 0, 0]]) -> Ad, Bd, Ed, Gd (5.15)."""
    n, m = b.shape
    aug = np.zeros((n + m + 2, n + m + 2))
    aug[:n, :n] = a
    aug[:n, n:n + m] = b
    aug[:n, n + m] = e
    aug[:n, n + m + 1] = g
    phi = expm_small(aug * ts)
    return phi[:n, :n].copy(), phi[:n, n:n + m].copy(), phi[:n, n + m].copy(), phi[:n, n + m + 1].copy()


def delay_augmented(ad: np.ndarray, bd: np.ndarray, ed: np.ndarray, gd: np.ndarray,
                    delays: tuple[int, ...]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The discrete model with input c acting ``delays[c]`` steps late: the state grows by the
    inputs still on their way, z = [x; w_c,1 .. w_c,d] with w_c,j = u_c,k-j, and
    x_k+1 = Ad x_k + sum_c Bd_c (u_c,k if d_c = 0 else w_c,d_c) + Ed kappa + Gd,
    w_c,1(k+1) = u_c,k, w_c,j(k+1) = w_c,j-1(k). Exact for a dead time of d_c sample times under
    ZOH; the inputs the controller chooses are still u_k (their effect starts d_c steps later)."""
    n, m = bd.shape
    n_aug = n + sum(delays)
    a = np.zeros((n_aug, n_aug))
    b = np.zeros((n_aug, m))
    a[:n, :n] = ad
    row = n
    for c in range(m):
        d = delays[c] if c < len(delays) else 0
        if d == 0:
            b[:n, c] = bd[:, c]
            continue
        a[:n, row + d - 1] = bd[:, c]          # the input sent d steps ago acts now
        b[row, c] = 1.0                        # the input chosen now enters the queue
        for j in range(1, d):
            a[row + j, row + j - 1] = 1.0      # and moves one place per step
        row += d
    e = np.zeros(n_aug)
    e[:n] = ed
    g = np.zeros(n_aug)
    g[:n] = gd
    return a, b, e, g


def delayed_inputs_state(u_prev: np.ndarray, past: list[np.ndarray], delays: tuple[int, ...]) -> np.ndarray:
    """The queue part of the augmented state: [u_c,k-1 .. u_c,k-d_c] per delayed input c, from the
    previous input and the ones before it (most recent first; missing ones repeat the oldest)."""
    hist = [np.asarray(u_prev, float)] + [np.asarray(u, float) for u in past]
    out = []
    for c, d in enumerate(delays):
        for j in range(d):
            out.append(float(hist[min(j, len(hist) - 1)][c]))
    return np.array(out)


@kernel
def _free_and_step_response(ad, bd, ed, gd, x0, u_prev, z, cz, piz):
    """Free response y_free_j (j=1..Hp) and step responses S_i = sum_{p<i} Cz Ad^p Bd (i=0..Hp)."""
    hp = z.shape[0]
    m = bd.shape[1]
    p = cz.shape[0]
    yf = np.empty((hp, p))
    s = np.zeros((hp + 1, p, m))
    x = x0.copy()
    const = matvec_small(bd, u_prev) + gd
    ab = bd.copy()
    for j in range(hp):
        x = matvec_small(ad, x) + const + ed * z[j]
        yf[j] = matvec_small(cz, x) + piz
        s[j + 1] = s[j] + matmul_small(cz, ab)
        ab = matmul_small(ad, ab)
    return yf, s


@kernel
def _toeplitz(s, hp, hu):
    """Theta[(j, row), (q, col)] = S_{j+1-q} for j+1 > q, the condensed prediction matrix."""
    p = s.shape[1]
    m = s.shape[2]
    th = np.zeros((hp * p, hu * m))
    for j in range(hp):
        for q in range(hu):
            i = j + 1 - q
            if i >= 1:
                for r in range(p):
                    for c in range(m):
                        th[j * p + r, q * m + c] = s[i, r, c]
    return th


@kernel
def _condense_varying(ads, bds, eds, gds, czs, pizs, seg, x0, u_prev, z, hu):
    """Free outputs y_free_j and Theta of a time-varying model: step j uses model i = seg[j],
    x_j+1 = Ad_i x_j + Bd_i u_j + Ed_i z_j + Gd_i with outputs Cz_i x_j+1 + piz_i. The sensitivities
    X_j = dx_j/d du follow X_j+1 = Ad_i X_j + Bd_i [I for every q <= min(j, Hu-1)], and Theta's rows
    j are Cz_i X_j+1; with one model for every step this is the Toeplitz form of
    _free_and_step_response."""
    hp = z.shape[0]
    n = x0.shape[0]
    m = bds.shape[2]
    p = czs.shape[1]
    yf = np.empty((hp, p))
    th = np.zeros((hp * p, hu * m))
    sens = np.zeros((n, hu * m))
    x = x0.copy()
    for j in range(hp):
        i = seg[j]
        x = matvec_small(ads[i], x) + matvec_small(bds[i], u_prev) + eds[i] * z[j] + gds[i]
        yf[j] = matvec_small(czs[i], x) + pizs[i]
        sens = matmul_small(ads[i], sens)
        for q in range(min(j, hu - 1) + 1):
            for r in range(n):
                for c in range(m):
                    sens[r, q * m + c] += bds[i, r, c]
        th[j * p:(j + 1) * p] = matmul_small(czs[i], sens)
    return yf, th


@kernel
def propagate(ad, bd, ed, gd, x, u_plan, z, j0, j1):
    """x_j1 from x_j0 under x_j+1 = Ad x_j + Bd u_j + Ed z_j + Gd (the inputs u_plan[j])."""
    for j in range(j0, j1):
        x = matvec_small(ad, x) + matvec_small(bd, u_plan[j]) + ed * z[j] + gd
    return x


def condense_varying(ads, bds, eds, gds, czs, pizs, seg, x0, u_prev, kappa, hu):
    """(free outputs (Hp, p), Theta (Hp*p, Hu*m)) of the models stacked along the first axis of
    every matrix, model seg[j] at prediction step j."""
    c = np.ascontiguousarray
    return _condense_varying(c(ads), c(bds), c(eds), c(gds), c(czs), c(pizs), c(seg, dtype=np.int64),
                             c(x0, dtype=float), c(u_prev, dtype=float), c(kappa, dtype=float), hu)


def condense(ad, bd, ed, gd, x0, u_prev, kappa, c_z, pi_z, hu):
    """(free outputs (Hp, p), Theta (Hp*p, Hu*m)) for the stacked outputs C_z x + pi_z."""
    c = np.ascontiguousarray
    yf, s = _free_and_step_response(c(ad), c(bd), c(ed), c(gd), c(x0, dtype=float), c(u_prev, dtype=float),
                                    c(kappa, dtype=float), c(c_z), c(pi_z))
    return yf, _toeplitz(s, kappa.shape[0], hu)


class LtvMpc:
    """One condensed CFTOC, re-linearised every step; the solver is any backend of evade.control.qp."""

    def __init__(self, setup: MpcSetup, solver) -> None:
        self.setup = setup
        self.solver = solver
        hp, hu, m, ny = setup.prediction_horizon, setup.control_horizon, setup.n_input, setup.n_output
        under = tuple(float(w) for w in setup.under_weight) + (0.0,) * (ny - len(setup.under_weight))
        self.under_outputs = tuple(c for c in range(ny) if under[c] > 0.0)   # outputs with an under slack
        stride = max(int(setup.under_stride), 1)
        self.under_steps = np.arange(stride - 1, hp, stride)   # prediction steps j - 1 with a slack
        nj = self.under_steps.size
        lay = self.layout = DecisionLayout(m, hu, hp, n_under=nj * len(self.under_outputs))
        # s stacked per output, then per step
        self.under_w = np.repeat([stride * under[c] for c in self.under_outputs], nj)
        margin = tuple(float(v) for v in setup.under_margin) + (0.0,) * (ny - len(setup.under_margin))
        self.under_margin = np.array([margin[c] for c in self.under_outputs])
        self.n_du = lay.n_du
        self.n_var = lay.n_var
        # weights stacked over the horizon: Q for j=1..Hp-1, Q_Hp at j=Hp
        qbar = np.tile(np.asarray(setup.q, float), hp)
        qbar[-ny:] = setup.q_terminal
        self.qbar = qbar
        self.rbar = np.tile(np.asarray(setup.r, float), hu)
        # u_{k+j} - u_{k-1} = L du (block lower triangular of identities)
        self.l_sum = np.kron(np.tril(np.ones((hu, hu))), np.eye(m))
        # constraint matrix: [L 0; Theta_a -S; Theta_a +S] with S selecting the axle's slack
        sel = np.tile(np.eye(2), (hp, 1))
        self.sel = sel
        pattern = np.zeros((lay.n_rows, lay.n_var), dtype=bool)
        pattern[lay.rows_input, lay.du] = self.l_sum != 0
        tri = np.zeros((hp * 2, lay.n_du), dtype=bool)
        for j in range(hp):
            tri[2 * j:2 * j + 2, :min(j + 1, hu) * m] = True
        pattern[lay.rows_alpha_max, lay.du] = tri
        pattern[lay.rows_alpha_min, lay.du] = tri
        pattern[lay.rows_alpha_max, lay.slack] = sel != 0
        pattern[lay.rows_alpha_min, lay.slack] = sel != 0
        for i, _ in enumerate(self.under_outputs):
            rows = slice(lay.rows_under.start + i * nj, lay.rows_under.start + (i + 1) * nj)
            pattern[rows, lay.du] = tri[::2][self.under_steps]
            pattern[rows, lay.under.start + i * nj:lay.under.start + (i + 1) * nj] = np.eye(nj, dtype=bool)
        self.a_pattern = pattern
        self.du_plan = np.zeros((hu, m))
        self.n_failures = 0
        self.fallback = Fallback(hold_after=hu)
        self.delays = tuple(int(d) for d in setup.input_delay_steps) + (0,) * (m - len(setup.input_delay_steps))
        self.past_inputs: list[np.ndarray] = []    # u_k-2, u_k-3, ... (inputs before u_prev) for the delays

    def linear_cost(self, theta_y, y_free, y_ref):
        """H and f of (5.18)/(5.46) in 1/2 v'Hv + f'v form."""
        s = self.setup
        lay = self.layout
        h = np.zeros((lay.n_var, lay.n_var))
        wt = theta_y.T * self.qbar
        h[lay.du, lay.du] = 2.0 * (wt @ theta_y + np.diag(self.rbar))
        h[lay.slack, lay.slack] = 2.0 * s.slack_quadratic * np.eye(lay.n_slack)
        f = np.zeros(lay.n_var)
        f[lay.du] = 2.0 * wt @ (y_free.ravel() - y_ref.ravel())
        f[lay.slack] = s.rho
        # one-sided output term w s_j^2 (MpcSetup.under_weight)
        h[lay.under, lay.under] = 2.0 * np.diag(self.under_w)
        return h, f

    def under_rows(self, theta_y, y_free, y_ref):
        """(A rows on [du; s], lower bounds) of y_j + s_j >= y_ref_j - margin for the outputs with an
        under weight: Theta_c du + s_j >= y_ref_j - margin - y_free_j."""
        ny = self.setup.n_output
        lay = self.layout
        j = self.under_steps
        nj = j.size
        a = np.zeros((lay.n_under, lay.n_var))
        lower = np.zeros(lay.n_under)
        for i, c in enumerate(self.under_outputs):
            rows = slice(i * nj, (i + 1) * nj)
            a[rows, lay.du] = theta_y[c::ny][j]
            a[rows, lay.under.start + i * nj:lay.under.start + (i + 1) * nj] = np.eye(nj)
            lower[rows] = y_ref[j, c] - self.under_margin[i] - y_free[j, c]
        return a, lower

    def discrete_model(self, lin: Linearisation):
        """(Ad, Bd, Ed, Gd, C_z, pi_z) of one linearisation, with the input delays' queue states
        appended (delay_augmented); C_z stacks the tracked outputs and the slip angle rows."""
        ad, bd, ed, gd = discretise_affine(lin.a, lin.b, lin.e, lin.g, self.setup.sample_time_s)
        c_z = np.vstack([lin.c_out, lin.c_alpha])
        pi_z = np.concatenate([lin.pi_out, lin.pi_alpha])
        if any(self.delays):
            ad, bd, ed, gd = delay_augmented(ad, bd, ed, gd, self.delays)
            c_z = np.hstack([c_z, np.zeros((c_z.shape[0], ad.shape[0] - c_z.shape[1]))])
        return ad, bd, ed, gd, c_z, pi_z

    def planned_inputs(self, u_prev) -> np.ndarray:
        """u_k+j, j = 0 .. Hp-1, of the previous plan shifted by one step (warm_guess), held after
        H_u and clipped to the input limits (5.19f)-(5.19g)."""
        s = self.setup
        u = np.asarray(u_prev, float) + np.cumsum(self.shifted_moves(), axis=0)
        u = np.vstack([u, np.repeat(u[-1:], max(s.prediction_horizon - s.control_horizon, 0), axis=0)])
        return np.clip(u[:s.prediction_horizon], s.u_min, s.u_max)

    def models_along_plan(self, lin: Linearisation, relinearise, x0_aug, kappa, u_prev):
        """The discrete models along the horizon and the model of each prediction step: ``lin``
        for the first relinearise_stride steps, then the linearisation ``relinearise(x, kappa_j)``
        at the state x that the shifted previous plan reaches at step j (propagated with each
        segment's own discrete model, which is exact for the affine model and a
        local-linearisation step of the nonlinear one). ``relinearise`` returns None where the model
        cannot be linearised; the one before is kept there."""
        s = self.setup
        hp, stride = s.prediction_horizon, max(int(s.relinearise_stride), 1)
        n = lin.a.shape[0]
        u_plan = self.planned_inputs(u_prev)
        kappa = np.asarray(kappa, float)
        models = [self.discrete_model(lin)]
        seg = np.zeros(hp, dtype=np.int64)
        x = np.asarray(x0_aug, float)
        for j0 in range(stride, hp, stride):
            x = propagate(*models[-1][:4], x, u_plan, kappa, j0 - stride, j0)
            nxt = relinearise(x[:n].copy(), float(kappa[j0]))
            if nxt is not None:
                models.append(self.discrete_model(nxt))
            seg[j0:] = len(models) - 1
        return tuple(np.array(v) for v in zip(*models)), seg

    def build_qp(self, lin: Linearisation, x0, u_prev, kappa, y_ref, alpha_min, alpha_max, relinearise=None):
        """Discretise, condense and assemble the QP; returns (qp, y_free, theta, timing).
        ``relinearise(x, kappa_j) -> Linearisation`` is used with ``setup.relinearise_stride``."""
        s = self.setup
        hp, hu, ny = s.prediction_horizon, s.control_horizon, s.n_output
        t0 = time.perf_counter()
        x0 = np.asarray(x0, float)
        if any(self.delays):
            x0 = np.concatenate([x0, delayed_inputs_state(u_prev, self.past_inputs, self.delays)])
        if relinearise is not None and 0 < s.relinearise_stride < hp:
            models, seg = self.models_along_plan(lin, relinearise, x0, kappa, u_prev)
            t1 = time.perf_counter()
            yf, theta = condense_varying(*models, seg, x0, u_prev, kappa, hu)
        else:
            ad, bd, ed, gd, c_z, pi_z = self.discrete_model(lin)
            t1 = time.perf_counter()
            yf, theta = condense(ad, bd, ed, gd, x0, u_prev, kappa, c_z, pi_z, hu)
        p = ny + 2
        rows = np.arange(hp * p).reshape(hp, p)
        th_y = theta[rows[:, :ny].ravel()]
        th_a = theta[rows[:, ny:].ravel()]
        y_free = yf[:, :ny]
        a_free = yf[:, ny:].ravel()
        h, f = self.linear_cost(th_y, y_free, y_ref)
        lay = self.layout
        a = np.zeros((lay.n_rows, lay.n_var))
        a[lay.rows_input, lay.du] = self.l_sum
        a[lay.rows_alpha_max, lay.du] = th_a
        a[lay.rows_alpha_max, lay.slack] = -self.sel
        a[lay.rows_alpha_min, lay.du] = th_a
        a[lay.rows_alpha_min, lay.slack] = self.sel
        a_under, lower_under = self.under_rows(th_y, y_free, y_ref)
        a[lay.rows_under] = a_under
        amax = np.tile(alpha_max, hp)
        amin = np.tile(alpha_min, hp)
        u_prev = np.asarray(u_prev, float)
        lower = np.concatenate([np.tile(np.asarray(s.u_min) - u_prev, hu),   # (5.19f)
                                np.full(2 * hp, -np.inf),
                                amin - a_free,                                   # (5.19h), (5.19j)
                                lower_under])
        upper = np.concatenate([np.tile(np.asarray(s.u_max) - u_prev, hu),   # (5.19g)
                                amax - a_free,                                   # (5.19i), (5.19k)
                                np.full(2 * hp + lay.n_under, np.inf)])
        lb = np.concatenate([np.tile(s.du_min, hu), np.zeros(lay.n_slack + lay.n_under)])   # (5.19d), (5.19l)
        ub = np.concatenate([np.tile(s.du_max, hu), np.full(lay.n_slack + lay.n_under, np.inf)])  # (5.19e)
        qp = QP(h, f, a, lower, upper, lb, ub, self.a_pattern)
        t2 = time.perf_counter()
        timing = {"discretise_ms": (t1 - t0) * 1e3, "condense_ms": (t2 - t1) * 1e3}
        return qp, (y_free, th_y, a_free, th_a), timing

    def shifted_moves(self) -> np.ndarray:
        """The previous plan's moves shifted by one step, the last one zero: (H_u, m)."""
        return np.vstack([self.du_plan[1:], np.zeros((1, self.setup.n_input))])

    def warm_guess(self) -> np.ndarray:
        """The previous plan shifted by one step (shifted_moves), slacks zero."""
        return np.concatenate([self.shifted_moves().ravel(), np.zeros(self.layout.n_slack + self.layout.n_under)])

    def step(self, lin: Linearisation, x0, u_prev, kappa, y_ref, alpha_min, alpha_max,
             relinearise=None) -> MpcSolution:
        s = self.setup
        hp, hu, m, ny = s.prediction_horizon, s.control_horizon, s.n_input, s.n_output
        qp, (y_free, th_y, a_free, th_a), timing = self.build_qp(lin, x0, u_prev, kappa, y_ref,
                                                                  alpha_min, alpha_max, relinearise)
        guess = self.warm_guess()
        # failure: the previous plan shifted, then a hold (evade/control/fallback.py; counted by the caller)
        res, v, failed = (fb := self.fallback.solve(self.solver, qp, guess)).result, fb.v, fb.failed
        timing["solve_ms"] = res.solve_ms
        self.n_failures += failed
        du = v[self.layout.du]
        # box the moves exactly (active-set solvers satisfy them to round-off, OSQP to eps)
        du = np.clip(du, np.tile(s.du_min, hu), np.tile(s.du_max, hu))
        self.du_plan = du.reshape(hu, m)
        slack = np.maximum(v[self.layout.slack], 0.0)
        u = np.asarray(u_prev, float) + self.du_plan[0]
        u = np.clip(u, s.u_min, s.u_max)
        if any(self.delays):
            self.past_inputs = ([np.asarray(u_prev, float).copy()] + self.past_inputs)[:max(self.delays)]
        y_pred = (y_free.ravel() + th_y @ du).reshape(hp, ny)
        alpha_pred = (a_free + th_a @ du).reshape(hp, 2)
        active = self._active(qp, v, alpha_pred, alpha_min, alpha_max, slack)
        return MpcSolution(u, self.du_plan.copy(), slack, y_pred, alpha_pred, active, res, failed, timing)

    def _active(self, qp: QP, v, alpha_pred, alpha_min, alpha_max, slack) -> dict[str, bool]:
        s = self.setup
        hu, m = s.control_horizon, s.n_input
        tol_u = 1e-7
        lay = self.layout
        du = v[lay.du].reshape(hu, m)
        rows = qp.a[lay.rows_input] @ v
        u_act = ((np.abs(rows - qp.lower[lay.rows_input]) < tol_u)
                 | (np.abs(rows - qp.upper[lay.rows_input]) < tol_u))
        tol_a = 1e-6
        out = {}
        for c in range(m):
            out[f"rate_{c}"] = bool(np.any((np.abs(du[:, c] - s.du_min[c]) < tol_u)
                                           | (np.abs(du[:, c] - s.du_max[c]) < tol_u)))
            out[f"limit_{c}"] = bool(np.any(u_act.reshape(hu, m)[:, c]))
        for i, axle in enumerate(("front", "rear")):
            out[f"alpha_{axle}"] = bool(slack[i] > 1e-9 or np.any(alpha_pred[:, i] >= alpha_max[i] - tol_a)
                                        or np.any(alpha_pred[:, i] <= alpha_min[i] + tol_a))
        return out
