"""The prediction re-linearised along the previous plan (mpc.combined.relinearise_stride): the
time-varying condensed prediction equals a step-by-step simulation of the models it stacks, is the
Toeplitz form when every step has the same model, and follows the nonlinear model (5.37) closer
than the thesis' one linearisation at the current operating point."""

from __future__ import annotations

import numpy as np
import pytest

from evade.control.combined import SteeringBrakingController, combined_outputs, combined_rhs, combined_slip_angles
from evade.control.mpc import condense, condense_varying
from evade.errors import ProfileError
from evade.profile import defaults, load_profile


def _random_models(rng, count, n, m, p):
    def one():
        return (np.eye(n) + 0.05 * rng.standard_normal((n, n)), rng.standard_normal((n, m)),
                rng.standard_normal(n), rng.standard_normal(n), rng.standard_normal((p, n)), rng.standard_normal(p))
    return tuple(np.array(v) for v in zip(*[one() for _ in range(count)]))


def test_varying_condense_with_one_model_is_the_toeplitz_form():
    rng = np.random.default_rng(1)
    hp, hu, n, m, p = 25, 15, 10, 2, 4
    models = _random_models(rng, 1, n, m, p)
    x0, u_prev, kappa = rng.standard_normal(n), rng.standard_normal(m), rng.standard_normal(hp)
    yf, th = condense(*(v[0] for v in models[:4]), x0, u_prev, kappa, models[4][0], models[5][0], hu)
    yf_v, th_v = condense_varying(*models, np.zeros(hp, dtype=int), x0, u_prev, kappa, hu)
    np.testing.assert_allclose(yf_v, yf, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(th_v, th, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("hu", [1, 7, 12])
def test_varying_condense_equals_the_step_by_step_simulation(hu):
    rng = np.random.default_rng(2)
    hp, n, m, p = 12, 6, 2, 3
    models = _random_models(rng, 4, n, m, p)
    seg = np.array([0, 0, 0, 1, 1, 1, 2, 2, 2, 2, 3, 3])       # model seg[j] at step j
    ads, bds, eds, gds, czs, pizs = (v[seg] for v in models)
    x0, u_prev, kappa = rng.standard_normal(n), rng.standard_normal(m), rng.standard_normal(hp)
    du = rng.standard_normal((hu, m))
    yf, th = condense_varying(*models, seg, x0, u_prev, kappa, hu)
    x = x0.copy()
    y_sim = []
    for j in range(hp):
        u = u_prev + du[:min(j + 1, hu)].sum(axis=0)      # u_k+j, held after H_u
        x = ads[j] @ x + bds[j] @ u + eds[j] * kappa[j] + gds[j]
        y_sim.append(czs[j] @ x + pizs[j])
    np.testing.assert_allclose((yf.ravel() + th @ du.ravel()).reshape(hp, p), np.array(y_sim), rtol=1e-10, atol=1e-10)


def _nonlinear_prediction(x0, u_plan, kappa, model, ts, substeps=20):
    """Outputs (5.38) and slip angles of (5.37) integrated with RK4 under the inputs held per step."""
    x = np.asarray(x0, float).copy()
    h = ts / substeps
    ys, alphas = [], []
    for j in range(len(u_plan)):
        def f(s):
            return combined_rhs(s, u_plan[j], float(kappa[j]), model)[0]
        for _ in range(substeps):
            k1 = f(x)
            k2 = f(x + 0.5 * h * k1)
            k3 = f(x + 0.5 * h * k2)
            k4 = f(x + h * k3)
            x = x + h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
        ys.append(combined_outputs(x)[0])
        alphas.append(combined_slip_angles(x, model)[0])
    return np.array(ys), np.array(alphas)


def _plan_prediction(stride):
    """The controller's prediction of its own shifted plan in a braking turn that goes into the
    tyres' nonlinear region, and the nonlinear model's prediction of the same inputs."""
    prof = defaults().with_set([f"mpc.combined.relinearise_stride={stride}"])
    ctl = SteeringBrakingController(prof)
    hp, hu = ctl.prediction_horizon, ctl.mpc.setup.control_horizon
    x = np.array([19.0, 0.2, 0.25, 0.03, -3.0, 0.02, 0.3, 0.0])
    u_prev = np.array([0.035, -4.0])
    # the previous plan: steer further in, then back, brake harder
    plan = np.zeros((hu, 2))
    plan[:, 0] = np.concatenate([np.full(8, 0.012), np.full(hu - 8, -0.01)])
    plan[:4, 1] = -1.0
    ctl.mpc.du_plan = plan
    kappa = np.linspace(0.02, -0.01, hp)
    lin, alpha = ctl.linearise(x, u_prev, float(kappa[0]))
    a_min, a_max = ctl.limits(x, alpha)
    y_ref = np.column_stack([np.zeros(hp), np.full(hp, 18.0)])
    _, (y_free, th_y, a_free, th_a), _ = ctl.mpc.build_qp(
        lin, x, u_prev, kappa, y_ref, a_min, a_max,
        relinearise=lambda x_j, kappa_j: ctl.linearise(x_j, u_prev, kappa_j)[0])
    du = ctl.mpc.warm_guess()[ctl.mpc.layout.du]
    y_pred = (y_free.ravel() + th_y @ du).reshape(hp, 2)
    alpha_pred = (a_free + th_a @ du).reshape(hp, 2)
    y_nl, alpha_nl = _nonlinear_prediction(x, ctl.mpc.planned_inputs(u_prev), kappa, ctl.model, ctl.sample_time_s)
    return y_pred, alpha_pred, y_nl, alpha_nl


def test_the_prediction_along_the_plan_follows_the_nonlinear_model_closer():
    errors = {}
    for stride in (0, 5, 1):
        y_pred, alpha_pred, y_nl, alpha_nl = _plan_prediction(stride)
        errors[stride] = (np.abs(y_pred[:, 0] - y_nl[:, 0]).max(), np.abs(alpha_pred - alpha_nl).max())
    dy0, a0 = errors[0]
    # the one linearisation is off (0.72 m in dy over the 1-s horizon, 4 mrad of slip angle): the
    # test can see a difference
    assert dy0 > 0.3 and a0 > 0.002
    dy5, a5 = errors[5]
    dy1, a1 = errors[1]
    assert dy5 < 0.2 * dy0 and a5 < a0
    # re-linearised at every step, the prediction is a local-linearisation integration of (5.37)
    assert dy1 < 0.01 * dy0 and a1 < 0.1 * a0


def test_stride_zero_is_the_thesis_one_linearisation():
    prof = load_profile(["thesis"])
    assert prof["mpc"]["combined"]["relinearise_stride"] == 0
    ctl = SteeringBrakingController(prof)
    hp = ctl.prediction_horizon
    x = np.array([19.0, 0.2, 0.25, 0.03, -3.0, 0.02, 0.3, 0.0])
    u_prev = np.array([0.035, -4.0])
    ctl.mpc.du_plan = np.full((ctl.mpc.setup.control_horizon, 2), 0.01)
    kappa = np.zeros(hp)
    lin, alpha = ctl.linearise(x, u_prev, 0.0)
    a_min, a_max = ctl.limits(x, alpha)
    y_ref = np.column_stack([np.zeros(hp), np.full(hp, 18.0)])
    calls = []
    qp_a, *_ = ctl.mpc.build_qp(lin, x, u_prev, kappa, y_ref, a_min, a_max,
                                relinearise=lambda *a: calls.append(a) or lin)
    qp_b, *_ = ctl.mpc.build_qp(lin, x, u_prev, kappa, y_ref, a_min, a_max)
    assert not calls
    np.testing.assert_array_equal(qp_a.h, qp_b.h)
    np.testing.assert_array_equal(qp_a.a, qp_b.a)


def test_a_negative_stride_names_the_key():
    with pytest.raises(ProfileError, match="mpc.combined.relinearise_stride"):
        defaults().with_set(["mpc.combined.relinearise_stride=-1"])
