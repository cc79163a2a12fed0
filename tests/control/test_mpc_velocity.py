"""The one-sided velocity term of the steering/braking MPC (mpc.combined.q_v_under): v_CG below
v_ref costs q_v + q_v_under per (m/s)^2, above it q_v, through one slack per prediction step."""

from __future__ import annotations

import numpy as np
import pytest

from evade.control.combined import SteeringBrakingController
from evade.control.qp import QP, make_solver
from evade.errors import ProfileError
from evade.profile import defaults, load_profile, named_profile, named_profiles

W_UNDER = 2.0


def problem(q_v_under: float, v_x: float = 17.0, dy: float = 0.3):
    prof = defaults().with_set([f"mpc.combined.q_v_under={q_v_under}", "mpc.combined.brake_dead_time_s=0"])
    ctl = SteeringBrakingController(prof, backend="quadprog")
    x = np.array([v_x, 0.2, 0.15, 0.02, -3.0, 0.02, dy, 0.0])
    u_prev = np.array([0.02, -3.0])
    hp = ctl.prediction_horizon
    kappa = np.linspace(0.01, -0.02, hp)
    v_ref = np.linspace(17.2, 15.0, hp)
    lin, alpha = ctl.linearise(x, u_prev, float(kappa[0]))
    a_min, a_max = ctl.limits(x, alpha)
    y_ref = np.column_stack([np.zeros(hp), v_ref])
    return ctl, lin, x, u_prev, kappa, y_ref, a_min, a_max


def test_layout_with_the_velocity_slacks():
    ctl = problem(W_UNDER)[0]
    lay = ctl.mpc.layout
    hp, hu = ctl.prediction_horizon, ctl.mpc.setup.control_horizon
    assert lay.n_under == hp and lay.n_var == 2 * hu + 2 + hp and lay.n_rows == 2 * hu + 4 * hp + hp
    assert lay.slack.stop == lay.under.start and lay.under.stop == lay.n_var
    assert lay.rows_alpha_min.stop == lay.rows_under.start and lay.rows_under.stop == lay.n_rows
    pat = ctl.mpc.a_pattern
    assert pat[lay.rows_under, lay.under].sum() == hp and not pat[lay.rows_under, lay.slack].any()
    # the thesis' problem is unchanged without the term
    thesis = problem(0.0)[0].mpc.layout
    assert thesis.n_under == 0 and thesis.n_var == 2 * hu + 2 and thesis.n_rows == 2 * hu + 4 * hp


def test_under_slacks_are_the_shortfall_and_the_optimum_is_the_piecewise_weighted_one():
    """At the optimum s_j = max(0, v_ref_j - v_j); and with the set A of steps under the reference
    fixed, the plan is the optimum of the symmetric problem whose velocity weight is q_v + q_v_under
    on A (the KKT point of the one-sided cost), solved here from the thesis' QP."""
    ctl, lin, x, u_prev, kappa, y_ref, a_min, a_max = problem(W_UNDER)
    sol = ctl.mpc.step(lin, x, u_prev, kappa, y_ref, a_min, a_max)
    assert not sol.failed
    qp, _, _ = ctl.mpc.build_qp(lin, x, u_prev, kappa, y_ref, a_min, a_max)
    v = sol.result.x
    lay = ctl.mpc.layout
    shortfall = np.maximum(y_ref[:, 1] - sol.y_pred[:, 1], 0.0)
    np.testing.assert_allclose(v[lay.under], shortfall, atol=1e-7)
    under = shortfall > 1e-6
    assert 0 < under.sum() < under.size            # some steps under, some over the reference
    ref, lin0, *_ = problem(0.0)
    qp0, (y_free, th_y, _, _), _ = ref.mpc.build_qp(lin0, x, u_prev, kappa, y_ref, a_min, a_max)
    th_v = th_y[1::2]
    w = 2.0 * W_UNDER * under
    du = ref.mpc.layout.du
    h = qp0.h.copy()
    f = qp0.f.copy()
    h[du, du] += th_v.T @ (w[:, None] * th_v)
    f[du] += th_v.T @ (w * (y_free[:, 1] - y_ref[:, 1]))
    res = make_solver("quadprog").solve(QP(h, f, qp0.a, qp0.lower, qp0.upper, qp0.lb, qp0.ub))
    np.testing.assert_allclose(sol.du_plan.ravel(), res.x[du], atol=1e-7)
    np.testing.assert_allclose(sol.slack, np.maximum(res.x[ref.mpc.layout.slack], 0.0), atol=1e-7)


@pytest.mark.parametrize("backend", ["daqp", "osqp"])
def test_backends_agree_with_the_velocity_slacks(backend):
    prof = defaults().with_set([f"mpc.combined.q_v_under={W_UNDER}", "mpc.solver.osqp_eps_abs=1e-9",
                                "mpc.solver.osqp_eps_rel=1e-9"])
    exact = problem(W_UNDER)
    ctl = SteeringBrakingController(prof, backend=backend)
    _, lin, x, u_prev, kappa, y_ref, a_min, a_max = exact
    ref = exact[0].mpc.step(lin, x, u_prev, kappa, y_ref, a_min, a_max)
    sol = ctl.mpc.step(lin, x, u_prev, kappa, y_ref, a_min, a_max)
    np.testing.assert_allclose(sol.du_plan, ref.du_plan, atol=1e-5 if backend == "osqp" else 1e-8)


def test_the_term_brakes_less_below_the_reference():
    """v_CG 0.5 m/s under v_ref and 0.3 m off the path: Table 6.2's symmetric weight still brakes
    (slowing down makes the lateral correction cheaper); the one-sided term releases the brake."""
    a = {}
    for w in (0.0, W_UNDER):
        ctl, lin, x, u_prev, kappa, _, a_min, a_max = problem(w, v_x=16.5, dy=0.3)
        hp = ctl.prediction_horizon
        y_ref = np.column_stack([np.zeros(hp), 17.0 - 1.5 * 0.04 * np.arange(1, hp + 1)])
        a[w] = ctl.mpc.step(lin, x, u_prev, kappa, y_ref, a_min, a_max).u[1]
    assert a[W_UNDER] > a[0.0]


def test_the_thesis_named_profile():
    assert "thesis" in named_profiles()
    thesis = named_profile("thesis")
    assert thesis["mpc"]["combined"]["brake_dead_time_s"] == 0.0
    assert thesis["mpc"]["combined"]["q_v_under"] == 0.0
    # (5.20) as printed: the unbraked car coasts without loss
    assert (thesis["mpc"]["combined"]["coast_rolling_resistance"], thesis["mpc"]["combined"]["coast_drag_area_m2"]) == (
        0.0, 0.0)
    # (5.44) as printed: one linearisation at the current operating point; evade's default
    # re-linearises along the previous plan
    assert (thesis["mpc"]["combined"]["relinearise_stride"], defaults()["mpc"]["combined"]["relinearise_stride"]) == (0, 5)
    assert load_profile(["thesis"]).data == thesis.data
    # the state estimator's adaptation by the thesis' rule alone; evade's default is the selector
    assert (thesis["vse"]["adaptation"], defaults()["vse"]["adaptation"]) == ("thesis", "yardstick")
    with pytest.raises(ProfileError, match="named profiles: .*thesis"):
        load_profile(["no_such_profile_file.toml"])
    # Table 6.2 is what the thesis profile gives
    c = thesis["mpc"]["combined"]
    assert (c["q_dy"], c["q_dy_terminal"], c["q_v"], c["q_v_terminal"], c["r_steer"], c["r_accel"]) == (
        1.0, 10.0, 0.15, 1.5, 200.0, 1.0)


def test_strided_velocity_slacks():
    """q_v_under_stride = 5: one slack on every 5th prediction step (weight x 5), each the shortfall
    there; the plan lies between the thesis' and the full one-sided one in its braking."""
    prof = defaults().with_set([f"mpc.combined.q_v_under={W_UNDER}", "mpc.combined.q_v_under_stride=5",
                                "mpc.combined.brake_dead_time_s=0"])
    ctl = SteeringBrakingController(prof, backend="quadprog")
    _, lin, x, u_prev, kappa, y_ref, a_min, a_max = problem(W_UNDER)
    lay = ctl.mpc.layout
    hp = ctl.prediction_horizon
    assert lay.n_under == hp // 5
    np.testing.assert_array_equal(ctl.mpc.under_steps, np.arange(4, hp, 5))
    sol = ctl.mpc.step(lin, x, u_prev, kappa, y_ref, a_min, a_max)
    j = ctl.mpc.under_steps
    np.testing.assert_allclose(sol.result.x[lay.under], np.maximum(y_ref[j, 1] - sol.y_pred[j, 1], 0.0), atol=1e-7)
    assert np.all(ctl.mpc.under_w == 5 * W_UNDER)


def test_the_brake_dead_time_named_profile():
    """--profile brake_dead_time: the pressure-dependent dead time (5 steps, then 3), nothing else."""
    assert "brake_dead_time" in named_profiles()
    prof = named_profile("brake_dead_time")
    ctl = SteeringBrakingController(prof)
    assert (ctl.brake_delay(0.0), ctl.brake_delay(-4.0)) == (5, 3)
    base = defaults()
    changed = {k for k, v in prof["mpc"]["combined"].items() if base["mpc"]["combined"][k] != v}
    assert changed == {"brake_dead_time_s", "brake_dead_time_init_s"}
    assert prof.data["mpc"]["lateral"] == base.data["mpc"]["lateral"]
