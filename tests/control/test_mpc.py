import numpy as np
import pytest
from scipy.integrate import solve_ivp

from evade.control.lateral import SteeringController
from evade.control.combined import SteeringBrakingController
from evade.control.mpc import discretise_affine
from evade.profile import defaults

P = defaults()


def lateral_problem(backend="daqp", dy=0.5, dpsi=0.0, kappa=0.01, profile=P):
    ctl = SteeringController(profile, backend=backend)
    x = np.array([15.5, 0.1, 0.1, 0.01, dpsi, dy, 0.0])
    kap = np.full(ctl.prediction_horizon, kappa)
    return ctl, x, kap


def test_exact_discretisation_matches_integration():
    ctl, x, kap = lateral_problem()
    lin, _ = ctl.linearise(x, np.array([0.02]), 0.01, 1.0)
    ts = 0.02
    ad, bd, ed, gd = discretise_affine(lin.a, lin.b, lin.e, lin.g, ts)
    u, z = np.array([0.03]), 0.012
    sol = solve_ivp(lambda t, xx: lin.a @ xx + lin.b @ u + lin.e * z + lin.g, (0, ts), x, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(ad @ x + bd @ u + ed * z + gd, sol.y[:, -1], rtol=1e-9, atol=1e-11)


def sparse_solution(ctl, x, u_prev, kappa, y_ref, a_min, a_max):
    """The same CFTOC with the states as variables and the model as equality constraints."""
    import quadprog
    s = ctl.setup
    lin, _ = ctl.linearise(x, np.array([u_prev]), float(kappa[0]), 1.0)
    ad, bd, ed, gd = discretise_affine(lin.a, lin.b, lin.e, lin.g, s.sample_time_s)
    n, hp, hu = s.n_state, s.prediction_horizon, s.control_horizon
    # variables: X (hp*n), DU (hu), eps (2)
    nx, nv = hp * n, hp * n + hu + 2
    ix = lambda j: slice(j * n, (j + 1) * n)   # x_{k+j+1}
    idu = nx
    ieps = nx + hu
    h = np.zeros((nv, nv))
    f = np.zeros(nv)
    for j in range(hp):
        w = s.q_terminal[0] if j == hp - 1 else s.q[0]
        c = lin.c_out[0]
        h[ix(j), ix(j)] += 2 * w * np.outer(c, c)
        f[ix(j)] += 2 * w * c * (lin.pi_out[0] - y_ref[j, 0])
    h[idu:idu + hu, idu:idu + hu] += 2 * s.r[0] * np.eye(hu)
    h[ieps:, ieps:] += 2 * s.slack_quadratic * np.eye(2)
    f[ieps:] = s.rho
    eq_a, eq_b = [], []
    for j in range(hp):   # x_{j+1} - Ad x_j - Bd sum(du) = Bd u_prev + Ed z_j + Gd
        row = np.zeros((n, nv))
        row[:, ix(j)] = np.eye(n)
        rhs = bd[:, 0] * u_prev + ed * kappa[j] + gd
        if j == 0:
            rhs = rhs + ad @ x
        else:
            row[:, ix(j - 1)] = -ad
        for q in range(min(j + 1, hu)):
            row[:, idu + q] -= bd[:, 0]
        eq_a.append(row)
        eq_b.append(rhs)
    ineq_a, ineq_b = [], []
    for q in range(hu):
        e = np.zeros(nv); e[idu + q] = 1
        ineq_a += [e, -e]; ineq_b += [s.du_min[0], -s.du_max[0]]
        cum = np.zeros(nv); cum[idu:idu + q + 1] = 1
        ineq_a += [cum, -cum]; ineq_b += [s.u_min[0] - u_prev, -(s.u_max[0] - u_prev)]
    for j in range(hp):
        for i in range(2):
            row = np.zeros(nv); row[ix(j)] = lin.c_alpha[i]
            up = row.copy(); up[ieps + i] = -1     # alpha - eps <= max
            lo = row.copy(); lo[ieps + i] = 1      # alpha + eps >= min
            ineq_a += [-up, lo]; ineq_b += [-(a_max[i] - lin.pi_alpha[i]), a_min[i] - lin.pi_alpha[i]]
    for i in range(2):
        e = np.zeros(nv); e[ieps + i] = 1
        ineq_a.append(e); ineq_b.append(0.0)
    c_all = np.vstack(eq_a + [np.array(ineq_a)]).T
    b_all = np.concatenate(eq_b + [np.array(ineq_b)])
    v = quadprog.solve_qp(h + 1e-12 * np.eye(nv), -f, c_all, b_all, hp * n)[0]
    return v[idu:idu + hu], v[ieps:]


@pytest.mark.parametrize("dy,kappa", [(0.5, 0.01), (-1.5, -0.03), (0.0, 0.06)])
def test_condensed_qp_equals_sparse_formulation(dy, kappa):
    ctl, x, kap = lateral_problem(dy=dy, kappa=kappa)
    kap = kap * np.linspace(1.0, 0.3, kap.size)        # a time-varying curvature
    lin, alpha = ctl.linearise(x, np.array([0.01]), float(kap[0]), 1.0)
    a_min, a_max = ctl.limits(alpha, 1.0)
    y_ref = np.zeros((ctl.prediction_horizon, 1))
    sol = ctl.mpc.step(lin, x, np.array([0.01]), kap, y_ref, a_min, a_max)
    du_sparse, eps_sparse = sparse_solution(ctl, x, 0.01, kap, y_ref, a_min, a_max)
    np.testing.assert_allclose(sol.du_plan[:, 0], du_sparse, atol=1e-8)
    np.testing.assert_allclose(sol.slack, np.maximum(eps_sparse, 0), atol=1e-8)


def test_steering_rate_limit_binds_for_a_large_offset():
    ctl, x, kap = lateral_problem(dy=2.0, kappa=0.0)
    cs = ctl.step(x, 0.0, kap)
    dmax = P["mpc"]["lateral"]["steer_step_max_rad"]
    # 2 m to the left of the path: steer right as fast as allowed
    assert cs.solution.du_plan[0, 0] == pytest.approx(-dmax, abs=1e-9)
    assert cs.solution.active["rate_0"]
    assert cs.u[0] == pytest.approx(-dmax, abs=1e-9)
    # the QP has 27 variables and 25 + 4*50 general rows plus 27 bounds (~250 rows)
    assert ctl.mpc.n_var == 27


def test_decision_layout_partitions_the_qp():
    """DecisionLayout's slices cover v = [du (Hu m), eps_f, eps_r] and the constraint rows exactly
    once, and the rows of the slip constraints are the ones that carry the slacks (-S, +S)."""
    ctl = lateral_problem()[0]
    lay = ctl.mpc.layout
    assert (lay.n_du, lay.n_var, lay.n_rows) == (25, 27, 25 + 4 * 50)
    assert lay.du.stop == lay.slack.start and lay.slack.stop == lay.n_var
    assert lay.rows_input.stop == lay.rows_alpha_max.start and lay.rows_alpha_max.stop == lay.rows_alpha_min.start
    assert lay.rows_alpha_min.stop == lay.n_rows
    pattern = ctl.mpc.a_pattern
    assert pattern.shape == (lay.n_rows, lay.n_var)
    assert not pattern[lay.rows_input, lay.slack].any()
    assert pattern[lay.rows_alpha_max, lay.slack].sum() == 2 * 50
    assert pattern[lay.rows_alpha_min, lay.slack].sum() == 2 * 50


def test_slip_constraint_binds_or_is_softened():
    prof = defaults().overlay({"mpc": {"lateral": {"xi_alpha": 0.2, "steer_step_max_rad": 0.05}}}, "test")
    ctl, x, kap = lateral_problem(dy=3.0, kappa=0.0, profile=prof)
    x[1:4] = 0.0
    cs = ctl.step(x, 0.0, kap)
    sol = cs.solution
    # the limit (0.2 alpha_peak) is far below what the 3 m correction wants: it binds
    assert sol.active["alpha_front"]
    assert np.all(sol.alpha_pred[:, 0] >= cs.alpha_min[0] - sol.slack[0] - 1e-7)
    assert np.all(sol.alpha_pred[:, 0] <= cs.alpha_max[0] + sol.slack[0] + 1e-7)
    unconstrained = defaults().overlay({"mpc": {"lateral": {"xi_alpha": 0.999, "rho_front": 0.0,
                                                            "steer_step_max_rad": 0.05}}}, "test")
    ctl2, _, _ = lateral_problem(dy=3.0, kappa=0.0, profile=unconstrained)
    cs2 = ctl2.step(x, 0.0, kap)
    assert np.min(cs2.solution.alpha_pred[:, 0]) < np.min(sol.alpha_pred[:, 0]) - 1e-3


@pytest.mark.parametrize("dy,kappa", [(0.5, 0.01), (-2.0, -0.03), (0.1, 0.05)])
def test_osqp_daqp_quadprog_agree_at_tight_tolerances(dy, kappa):
    prof = defaults().overlay({"mpc": {"solver": {"osqp_eps_abs": 1e-9, "osqp_eps_rel": 1e-9,
                                                  "max_iter": 200000}}}, "test")
    plans = {}
    for backend in ("daqp", "quadprog", "osqp"):
        ctl, x, kap = lateral_problem(backend=backend, dy=dy, kappa=kappa, profile=prof)
        cs = ctl.step(x, 0.005, kap)
        assert not cs.solution.failed, backend
        plans[backend] = cs.solution.du_plan[:, 0]
    np.testing.assert_allclose(plans["quadprog"], plans["daqp"], atol=1e-9)
    np.testing.assert_allclose(plans["osqp"], plans["daqp"], atol=1e-6)


def test_combined_backends_agree_and_brake_for_a_lower_reference():
    prof = defaults().overlay({"mpc": {"solver": {"osqp_eps_abs": 1e-9, "osqp_eps_rel": 1e-9,
                                                  "max_iter": 200000}}}, "test")
    x = np.array([20.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.3, 0.0])
    out = {}
    for backend in ("daqp", "quadprog", "osqp"):
        ctl = SteeringBrakingController(prof, backend=backend)
        hp = ctl.prediction_horizon
        cs = ctl.step(x, np.zeros(2), np.zeros(hp), np.linspace(19.8, 15.0, hp))
        out[backend] = cs.solution.du_plan
    np.testing.assert_allclose(out["quadprog"], out["daqp"], atol=1e-8)
    np.testing.assert_allclose(out["osqp"], out["daqp"], atol=1e-5)
    assert out["daqp"][0, 1] < -1.0          # brakes
    assert out["daqp"][0, 0] < 0.0           # 0.3 m left of the path: steers right
    # accel input never positive (Table 6.2: max 0 g)
    assert np.all(np.cumsum(out["daqp"][:, 1]) <= 1e-9)


def test_failure_applies_shifted_previous_plan():
    ctl, x, kap = lateral_problem()
    first = ctl.step(x, 0.0, kap).solution

    class Failing:
        name = "failing"

        def solve(self, qp, warm=None):
            from evade.control.qp import QPResult
            return QPResult(None, False, "iter_limit", 7, 0.1)

    ctl.mpc.solver = Failing()
    sol = ctl.step(x, float(first.u[0]), kap).solution
    assert sol.failed and ctl.mpc.n_failures == 1
    np.testing.assert_allclose(sol.du_plan[:-1, 0], first.du_plan[1:, 0])
    assert sol.u[0] == pytest.approx(first.u[0] + first.du_plan[1, 0])


def test_numba_expm_matches_scipy():
    from scipy.linalg import expm
    from evade.control.mpc import expm_small
    rng = np.random.default_rng(3)
    for scale in (0.01, 1.0, 30.0):
        a = rng.normal(size=(10, 10)) * scale
        np.testing.assert_allclose(expm_small(a), expm(a), rtol=1e-11, atol=1e-12 * np.abs(expm(a)).max())
