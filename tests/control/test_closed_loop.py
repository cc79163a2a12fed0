"""Closed loop with the simulator (evade.sim): the chain drives the plant, figures against truth.

The '-truth' variants feed the chain from the simulated OxTS reference (like the thesis' OxTS runs);
the plain names run the streaming navigation filter on the simulated IMU and u-blox receiver.
"""

from pathlib import Path

import numpy as np
import pytest

from evade.profile import defaults

sim = pytest.importorskip("evade.sim")
from evade.closed_loop import closed_loop_metrics, run  # noqa: E402

SCEN = Path(__file__).parent / "scenarios"


def scenario(name):
    return sim.load_scenario((SCEN / name).read_text(), source=name)


@pytest.fixture(scope="module")
def dlc():
    return scenario("dlc_15p5_mpc.toml")


def test_steering_only_double_lane_change_oxts_chain(dlc):
    prof = defaults()
    out, ctl = run(dlc, "lateral-truth", seed=0, profile=prof)
    m = closed_loop_metrics(out, ctl, prof)
    assert m["dy_max_m"] <= 0.33 and m["dy_rmse_m"] <= 0.18
    assert m["alpha_front_max_rad"] < prof["tyre"]["alpha_max_rad"]
    assert m["alpha_rear_max_rad"] < prof["tyre"]["alpha_max_rad"]
    assert m["qp_failures"] == 0
    # the path (6.1, ERRATA) asks v^2 kappa_max = 7.2 m/s^2 at 15.5 m/s: the car follows it
    assert m["a_y_peak_mps2"] > 6.0
    for col in ("t", "dy", "dpsi", "steer_angle_ref", "accel_ref", "v_ref", "v_cg", "slack_front",
                "alpha_max_front", "alpha_pred_front", "status", "iterations", "solve_ms"):
        assert col in ctl


def test_adaptive_controller_recovers_a_distorted_tyre_model():
    """ch. 6.2.2: the controller's mu x2.5 and c_alpha x1.5; theta_Fy in the model lowers the errors."""
    scen = scenario("dlc_15p9_mpc.toml")
    prof = defaults()
    nominal = closed_loop_metrics(*run(scen, "lateral-distorted-truth", seed=0, profile=prof), prof)
    adaptive = closed_loop_metrics(*run(scen, "lateral-distorted-adaptive-truth", seed=0, profile=prof), prof)
    assert adaptive["dy_max_m"] <= 0.83 * nominal["dy_max_m"]
    assert adaptive["dy_rmse_m"] <= 0.83 * nominal["dy_rmse_m"]


def test_steering_braking_evasion_to_standstill():
    scen = scenario("evasion_20_braking_mpc.toml")
    prof = defaults()
    out, ctl = run(scen, "combined-truth", seed=0, profile=prof)
    m = closed_loop_metrics(out, ctl, prof, speed_reference=True)
    assert m["v_rmse_mps"] <= 1.0
    # Table 6.3 on the deviation the controller works with (the OxTS-derived pose) ...
    est = ctl["dy"].to_numpy()
    assert np.abs(est).max() <= 0.41 and np.sqrt(np.mean(est ** 2)) <= 0.20
    # ... and against truth, which adds the reference's own error: a 0.1 deg (1 sigma) correlated
    # heading error of the simulated RT3003 rotates the m-frame, ~0.2-0.4 m after 80 m
    assert m["dy_max_m"] <= 0.5 and m["dy_rmse_m"] <= 0.30
    assert ctl["accel_ref"].max() <= 0.5           # only decelerations are demanded (+ 5.51 term)
    assert ctl["v_cg"].iloc[-1] < 2.5              # ends by the stop logic (v < 2 m/s)
    assert ctl["stop_logic"].any()


def test_full_chain_on_simulated_sensors_steering_braking():
    """Navigation filter + VSE + planner + disturbance EKF + MPC on the simulated IMU, u-blox and CAN."""
    scen = scenario("evasion_20_braking_mpc.toml")
    prof = defaults()
    out, ctl = run(scen, "combined", seed=0, profile=prof)
    m = closed_loop_metrics(out, ctl, prof, speed_reference=True)
    assert ctl["vse_used"].mean() > 0.9 and (ctl["nav_mode"] == "lwm").all()
    assert m["qp_failures"] == 0
    assert m["dy_max_m"] <= 0.41 and m["dy_rmse_m"] <= 0.20 and m["v_rmse_mps"] <= 1.0
