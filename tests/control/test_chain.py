import math

import numpy as np
import pandas as pd
import pytest

from evade.control import controllers, run_open_loop
from evade.control.chain import ControlChain
from evade.control.lateral import lateral_model_from_profile
from evade.profile import defaults
from evade.runlog import RunLog

R_CIRCLE = 150.0


def circle_profile():
    xs = np.linspace(0.0, 140.0, 561)
    ys = R_CIRCLE - np.sqrt(R_CIRCLE ** 2 - xs ** 2)
    return defaults().overlay({"path": {"kind": "table", "table_x_m": xs.tolist(), "table_y_m": ys.tolist(),
                                        "end_x_m": 135.0}}, "test")


def linear_steady_state(profile, v, kappa):
    """Closed-form steady state of the linear single-track model on a circle: delta, v_y, psi_dot."""
    veh, tyre = profile["vehicle"], profile["tyre"]
    m, lf, lr = veh["mass_kg"], veh["l_f_m"], veh["l_r_m"]
    cf, cr = 2 * tyre["cornering_stiffness_front_npr"], 2 * tyre["cornering_stiffness_rear_npr"]
    l = lf + lr
    r = v * kappa
    ay = v * r
    fyf, fyr = m * ay * lr / l, m * ay * lf / l
    alpha_r = fyr / cr
    v_y = -alpha_r * v + lr * r                  # (2.13) linearised
    delta = fyf / cf + (v_y + lf * r) / v        # (2.12) linearised
    return delta, v_y, r


@pytest.mark.parametrize("yaw_bias", [0.0, 0.01])
def test_steady_state_on_constant_curvature(yaw_bias, model_loop):
    """On a circle the loop settles at the closed-form steady state; with a yaw offset of the
    navigation solution the disturbance estimator keeps the true displacement offset-free."""
    prof = circle_profile()
    chain = ControlChain(prof, "lateral")
    v = 12.0
    rows, log = model_loop(prof, chain, v, 10.0, yaw_bias=yaw_bias)
    last = log[-50:]
    delta_ss, vy_ss, r_ss = linear_steady_state(prof, v, 1.0 / R_CIRCLE)
    # ay = 0.96 m/s^2: the magic formula is linear to well below 1 %
    assert np.mean(last[:, 7]) == pytest.approx(delta_ss, rel=0.03)
    assert np.mean(last[:, 6]) == pytest.approx(r_ss, rel=0.01)
    # v_y is a small difference of l_r psi_dot and alpha_r v: the linear form is only good to ~3 mm/s
    assert np.mean(last[:, 5]) == pytest.approx(vy_ss, abs=4e-3)
    # the nonlinear steady state of the model at the final speed: v_y_dot = psi_ddot = 0
    from scipy.optimize import fsolve
    from evade.control.lateral import lateral_rhs
    model = lateral_model_from_profile(prof)
    vx = float(np.mean(last[:, 4]))
    r_nl = math.hypot(vx, float(np.mean(last[:, 5]))) / R_CIRCLE

    def eqs(p):
        f = lateral_rhs(np.array([vx, p[0], r_nl, p[1], 0, 0, 0]), np.array([p[1]]), 0.0, model)[0]
        return [f[1], f[2]]

    vy_nl, delta_nl = fsolve(eqs, [vy_ss, delta_ss], xtol=1e-12)
    assert np.mean(last[:, 5]) == pytest.approx(vy_nl, abs=3e-4)
    assert np.mean(last[:, 7]) == pytest.approx(delta_nl, rel=3e-3)
    true_dev = np.array([math.hypot(r["true_x"], R_CIRCLE - r["true_y"]) - R_CIRCLE for r in rows[-50:]])
    if not yaw_bias:
        assert np.abs(true_dev).max() < 0.03
    else:
        # a 0.01 rad yaw offset would cost 0.12 m/s of lateral velocity: the estimator takes it up
        # (Table E.1 tuning: time constant ~10 s) and the true offset keeps shrinking
        assert 0.25 < rows[-1]["d_dy"] / (-v * math.sin(yaw_bias)) < 1.0
        assert np.abs(true_dev).max() < 0.06 and abs(true_dev[-1]) < abs(true_dev[0])


def test_double_lane_change_on_the_model_plant(model_loop):
    prof = defaults()
    chain = ControlChain(prof, "lateral")
    rows, log = model_loop(prof, chain, 15.5, 8.0)
    dy = np.array([r["dy"] for r in rows])
    assert np.abs(dy).max() < 0.15
    assert all(r["status"] == "solved" and r["solver_status"] == "optimal" for r in rows)
    assert max(abs(r["alpha_front"]) for r in rows) < P_ALPHA
    assert rows[-1]["x_bar"] > 60


P_ALPHA = defaults()["tyre"]["alpha_max_rad"]


def test_open_loop_replay_reproduces_the_recorded_commands(model_loop):
    """Estimates recorded from a closed loop, replayed: the recomputed commands are the recorded ones."""
    prof = defaults()
    chain = ControlChain(prof, "lateral")
    rows, log = model_loop(prof, chain, 15.5, 4.0)
    t = log[:, 0]
    nav = pd.DataFrame({"t": t, "x_m": log[:, 1], "y_m": log[:, 2], "yaw_m": log[:, 3], "a_x_cg": 0.0})
    vse = pd.DataFrame({"t": t, "v_x": log[:, 4], "v_y": log[:, 5], "yaw_rate": log[:, 6], "theta_fy": 1.0})
    vehicle = pd.DataFrame({"t": t, "steer_angle": log[:, 7]})
    cmd_t = np.array([r["t"] for r in rows])
    commands = pd.DataFrame({"t": cmd_t, "steer_angle_ref": [r["steer_angle_ref"] for r in rows],
                             "accel_ref": 0.0, "maneuver_active": True})
    runlog = RunLog()
    out = run_open_loop({"vehicle": vehicle, "commands": commands}, nav, vse, prof, runlog)
    for col in ("t", "dy", "dpsi", "steer_angle_ref", "accel_ref", "v_ref", "v_cg", "slack_front", "slack_rear",
                "alpha_front", "alpha_pred_front", "alpha_min_front", "alpha_max_rear", "status", "iterations",
                "solve_ms", "d_dy", "kappa", "recorded_steer_angle_ref", "active_steer_rate", "slip_violation",
                "a_hor", "step_ms"):
        assert col in out.columns, col
    n = min(len(out), len(rows))
    assert n > 150
    np.testing.assert_allclose(out["steer_angle_ref"].to_numpy()[:n], out["recorded_steer_angle_ref"].to_numpy()[:n],
                               atol=1e-9)


def test_controller_registry_names():
    reg = controllers()
    assert {"lateral", "lateral-adaptive", "combined", "lateral-truth"} <= set(reg)
    assert reg["lateral-distorted-adaptive"].mu_factor == 2.5 and reg["lateral-distorted-adaptive"].adaptive
