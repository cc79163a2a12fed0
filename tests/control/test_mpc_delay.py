"""The prediction model's input dead time (mpc.combined.brake_dead_time_s): the condensed
prediction of the delay-augmented model equals a step-by-step simulation of the discrete model
in which the brake input acts d steps late."""

from __future__ import annotations

import numpy as np
import pytest

from evade.control.combined import SteeringBrakingController, brake_delay_steps
from evade.control.mpc import delay_augmented, delayed_inputs_state, discretise_affine
from evade.errors import ProfileError
from evade.profile import defaults


def _delayed_simulation(ad, bd, ed, gd, c, pi, x0, u_prev, past, du_plan, kappa, hp, delay):
    """Outputs y_1..y_Hp of x+ = Ad x + Bd[:,0] delta_j + Bd[:,1] b_(j-delay) + Ed kappa_j + Gd."""
    hu = du_plan.shape[0]
    u = [u_prev + du_plan[:min(j + 1, hu)].sum(axis=0) for j in range(hp)]   # u_k+j, held after Hu
    earlier = [u_prev] + list(past)                                          # u_k-1, u_k-2, ...
    x = x0.copy()
    ys = []
    for j in range(hp):
        i = j - delay
        b = u[i][1] if i >= 0 else earlier[min(-i - 1, len(earlier) - 1)][1]
        x = ad @ x + bd[:, 0] * u[j][0] + bd[:, 1] * b + ed * kappa[j] + gd
        ys.append(c @ x + pi)
    return np.array(ys)


@pytest.mark.parametrize("dead_time_s", [0.0, 0.04, 0.12])
def test_condensed_prediction_with_a_brake_dead_time_equals_the_delayed_simulation(dead_time_s):
    prof = defaults().with_set([f"mpc.combined.brake_dead_time_s={dead_time_s}"])
    ctl = SteeringBrakingController(prof)
    d = brake_delay_steps(dead_time_s, ctl.sample_time_s)
    assert ctl.mpc.delays == (0, d)
    x = np.array([18.0, 0.3, 0.2, 0.02, -4.0, 0.01, 0.2, 0.0])
    u_prev = np.array([0.02, -5.0])
    past = [np.array([0.015, -6.0]), np.array([0.01, -7.0]), np.array([0.0, -8.0])]
    ctl.mpc.past_inputs = past[:max(d, 1)]
    hp, hu = ctl.prediction_horizon, ctl.mpc.setup.control_horizon
    kappa = np.linspace(0.01, -0.02, hp)
    lin, alpha = ctl.linearise(x, u_prev, float(kappa[0]))
    a_min, a_max = ctl.limits(x, alpha)
    y_ref = np.column_stack([np.zeros(hp), np.full(hp, 15.0)])
    _, (y_free, th_y, a_free, th_a), _ = ctl.mpc.build_qp(lin, x, u_prev, kappa, y_ref, a_min, a_max)
    rng = np.random.default_rng(1)
    du = rng.normal(0.0, [0.005, 0.8], (hu, 2))
    y_pred = (y_free.ravel() + th_y @ du.ravel()).reshape(hp, 2)
    alpha_pred = (a_free + th_a @ du.ravel()).reshape(hp, 2)
    ad, bd, ed, gd = discretise_affine(lin.a, lin.b, lin.e, lin.g, ctl.sample_time_s)
    y_sim = _delayed_simulation(ad, bd, ed, gd, lin.c_out, lin.pi_out, x, u_prev, ctl.mpc.past_inputs, du, kappa, hp, d)
    a_sim = _delayed_simulation(ad, bd, ed, gd, lin.c_alpha, lin.pi_alpha, x, u_prev, ctl.mpc.past_inputs, du, kappa, hp, d)
    np.testing.assert_allclose(y_pred, y_sim, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(alpha_pred, a_sim, rtol=1e-9, atol=1e-12)
    if d:
        # the brake moves planned now do not reach v_CG for d steps: its first d predictions are
        # those of the inputs already sent
        du_brake_only = np.zeros_like(du)
        du_brake_only[:, 1] = -2.0
        dv = (th_y @ du_brake_only.ravel()).reshape(hp, 2)[:, 1]
        assert np.all(dv[:d] == 0.0) and dv[d] < 0.0


def test_augmented_model_pieces():
    """delay_augmented: the queue shifts one place per step; delayed_inputs_state: newest first."""
    ad, bd = np.eye(2), np.array([[1.0, 2.0], [0.0, 3.0]])
    a, b, e, g = delay_augmented(ad, bd, np.ones(2), np.zeros(2), (0, 2))
    assert a.shape == (4, 4) and b.shape == (4, 2)
    np.testing.assert_array_equal(b[:2, 0], bd[:, 0]) and np.testing.assert_array_equal(b[:2, 1], 0.0)
    np.testing.assert_array_equal(a[:2, 3], bd[:, 1])         # the input sent 2 steps ago acts
    assert b[2, 1] == 1.0 and a[3, 2] == 1.0                   # enters the queue, then moves on
    w = delayed_inputs_state(np.array([0.0, -1.0]), [np.array([0.0, -2.0])], (0, 3))
    np.testing.assert_array_equal(w, [-1.0, -2.0, -2.0])       # missing history repeats the oldest


def test_negative_dead_time_is_refused():
    with pytest.raises(ProfileError, match="brake_dead_time_s"):
        defaults().with_set(["mpc.combined.brake_dead_time_s=-0.1"])


def test_steering_dead_time_of_the_steering_only_model():
    """mpc.lateral.steer_dead_time_s = 0.02 (one 50 Hz step): the steering moves planned now reach
    the slip angles one step later; 0 keeps the thesis' problem."""
    from evade.control.lateral import SteeringController
    x = np.array([15.5, 0.1, 0.1, 0.01, 0.0, 0.3, 0.0])
    outs = {}
    for dead in (0.0, 0.02):
        ctl = SteeringController(defaults().with_set([f"mpc.lateral.steer_dead_time_s={dead}"]))
        assert ctl.mpc.delays == (int(round(dead / 0.02)),)
        hp = ctl.prediction_horizon
        kappa = np.full(hp, 0.01)
        lin, alpha = ctl.linearise(x, np.array([0.01]), 0.01, 1.0)
        a_min, a_max = ctl.limits(alpha, 1.0)
        _, (y_free, th_y, a_free, th_a), _ = ctl.mpc.build_qp(lin, x, np.array([0.01]), kappa,
                                                             np.zeros((hp, 1)), a_min, a_max)
        outs[dead] = th_a[:, 0].reshape(hp, 2)[:, 0]     # front slip angle per unit of the first move
    assert outs[0.0][0] != 0.0 and outs[0.02][0] == 0.0
    np.testing.assert_allclose(outs[0.02][1:3], outs[0.0][0:2], rtol=0.05)


def test_brake_dead_time_is_longer_until_the_pressure_is_built():
    """mpc.combined.brake_dead_time_init_s = 0.2 s (5 steps) while |a_x,br| < brake_built_mps2, then
    brake_dead_time_s = 0.12 s (3 steps); the prediction follows the delay of the moment."""
    prof = defaults().with_set(["mpc.combined.brake_dead_time_s=0.12", "mpc.combined.brake_dead_time_init_s=0.2"])
    ctl = SteeringBrakingController(prof)
    assert (ctl.brake_delay(0.0), ctl.brake_delay(-0.29), ctl.brake_delay(-0.31), ctl.brake_delay(-6.0)) == (5, 5, 3, 3)
    hp = ctl.prediction_horizon
    kappa = np.zeros(hp)
    v_ref = np.full(hp, 15.0)
    for a_x_br, d in ((0.0, 5), (-4.0, 3)):
        x = np.array([18.0, 0.0, 0.0, 0.0, a_x_br, 0.0, 0.0, 0.0])
        ctl.step(x, np.array([0.0, a_x_br]), kappa, v_ref)
        assert ctl.mpc.delays == (0, d)
    thesis = SteeringBrakingController(defaults())
    assert thesis.brake_delay(0.0) == thesis.brake_delay(-6.0) == 0


@pytest.mark.parametrize("a_x_br, delay", [(0.0, 5), (-4.0, 3)])
def test_brake_step_response_is_delayed_by_the_dead_time_of_the_moment(a_x_br, delay):
    """Pressure-dependent dead time (0.2 s until built, then 0.12 s; 0.04-s steps): the v_CG step
    response to a brake move planned now is exactly zero for the first 5 (unbuilt) or 3 (built)
    predictions and then follows the lag-only model's response shifted by that many steps."""
    sets = ["mpc.combined.brake_dead_time_s=0.12", "mpc.combined.brake_dead_time_init_s=0.2"]
    ctl = SteeringBrakingController(defaults().with_set(sets))
    lag_only = SteeringBrakingController(defaults())
    hp = ctl.prediction_horizon
    kappa = np.zeros(hp)
    v_ref = np.full(hp, 15.0)
    x = np.array([18.0, 0.0, 0.0, 0.0, a_x_br, 0.0, 0.0, 0.0])
    u_prev = np.array([0.0, a_x_br])
    responses = []
    for c in (ctl, lag_only):
        c.step(x, u_prev, kappa, v_ref)
        lin, alpha = c.linearise(x, u_prev, 0.0)
        a_min, a_max = c.limits(x, alpha)
        _, (_, th_y, _, _), _ = c.mpc.build_qp(lin, x, u_prev, kappa, np.column_stack([np.zeros(hp), v_ref]),
                                               a_min, a_max)
        responses.append(th_y[1::2, 1])        # d v_CG(k+j) / d (first brake move)
    delayed, lag = responses
    assert ctl.mpc.delays == (0, delay)
    np.testing.assert_array_equal(delayed[:delay], 0.0)
    assert lag[0] > 0.0 and delayed[delay] > 0.0        # less braking: faster
    np.testing.assert_allclose(delayed[delay:], lag[:hp - delay], rtol=1e-9, atol=1e-12)
