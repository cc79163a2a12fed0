"""Closed loop with the simulator (evade.sim): the chain drives the plant, figures against truth.

The '-truth' variants feed the chain from the simulated OxTS reference (like the thesis' OxTS runs);
the plain names run the streaming navigation filter and the VSE on the simulated IMU, u-blox
receiver and CAN. The scenarios are the issue's (sample_logs/scenarios), run with their own profile
(the sim-matched [profile.nav] tuning of the simulated sensors).
"""

from pathlib import Path

import numpy as np
import pandas as pd
import pytest

sim = pytest.importorskip("evade.sim")
from evade.closed_loop import closed_loop_metrics, make_controller, run  # noqa: E402
from evade.nav import run_nav, truth_m_frame  # noqa: E402
from evade.profile import defaults  # noqa: E402
from evade.runlog import RunLog  # noqa: E402
from evade.sim.sensors import canonical_tables  # noqa: E402

SCEN = Path(__file__).resolve().parents[2] / "sample_logs" / "scenarios"


def scenario(name, overrides=None):
    return sim.load_scenario((SCEN / name).read_text(), source=name, overrides=overrides)


@pytest.fixture(scope="module")
def dlc():
    return scenario("dlc_auto_15_5.toml")


@pytest.fixture(scope="module")
def dlc_nav_run(dlc):
    """The nav-fed steering-only DLC, seed 0, with the controller object kept for inspection."""
    ctl = make_controller("lateral", dlc, seed=0)
    out, table = run(dlc, ctl, seed=0)
    return ctl, out, table


def test_steering_only_double_lane_change_oxts_chain(dlc):
    prof = dlc.profile
    out, ctl = run(dlc, "lateral-truth", seed=0)
    m = closed_loop_metrics(out, ctl, prof)
    assert m["dy_max_m"] <= 0.22 and m["dy_rmse_m"] <= 0.10
    assert m["alpha_front_max_rad"] < prof["tyre"]["alpha_max_rad"]
    assert m["alpha_rear_max_rad"] < prof["tyre"]["alpha_max_rad"]
    assert m["qp_failures"] == 0
    # the path (6.1, ERRATA) asks v^2 kappa_max = 7.2 m/s^2 at 15.5 m/s: the car follows it
    assert m["a_y_peak_mps2"] > 6.0
    for col in ("t", "dy", "dpsi", "steer_angle_ref", "accel_ref", "v_ref", "v_cg", "slack_front",
                "alpha_max_front", "alpha_pred_front", "status", "iterations", "solve_ms"):
        assert col in ctl


def test_steering_only_double_lane_change_navigation_filter_chain(dlc, dlc_nav_run):
    """The low-cost chain of Fig. 5.2 meets Table 6.3 (max <= 0.33 m, RMSE <= 0.18 m) against truth."""
    ctl, out, table = dlc_nav_run
    m = closed_loop_metrics(out, table, dlc.profile)
    assert m["qp_failures"] == 0
    assert table["vse_used"].mean() > 0.9 and (table["nav_mode"] == "lwm").all()
    assert m["dy_max_m"] <= 0.33 and m["dy_rmse_m"] <= 0.18


def test_closed_loop_navigation_filter_is_run_nav_on_its_own_streams(dlc, dlc_nav_run):
    """The streaming filter inside the loop (profile, m-frame origin and yaw at t0, GNSS ordering,
    LWM switching, lever arms) gives the pose run_nav gives when replayed on the recorded streams,
    and that pose is as good as the open-loop replays (docs/nav.md: ~0.15-0.4 m over a DLC), not
    the ~0.8 m of the thesis' nav defaults on these sensors."""
    ctl, out, table = dlc_nav_run
    prof = dlc.profile
    tabs = canonical_tables(out.streams)
    t0, t1 = float(table["t"].iloc[0]), float(table["t"].iloc[-1])
    tabs["commands"] = pd.DataFrame({"t": [float(tabs["imu"]["t"].iloc[0]), t0, t1 + 0.02],
                                     "maneuver_active": [False, True, False]})
    # the loop's streaming filter is fed the CAN rows as run_nav is (the vehicle-motion aids of
    # issue 16, on by default; tests/control/test_closed_loop_aids.py)
    nav = run_nav(tabs, prof, RunLog(), smoother="none")
    ok = np.isfinite(nav["x_m"].to_numpy(float))
    assert float(nav["t"][ok].iloc[0]) == pytest.approx(t0, abs=1e-9)
    t = table["t"].to_numpy(float)
    for c in ("x_m", "y_m"):
        replay = np.interp(t, nav["t"][ok], nav[c][ok])
        assert np.abs(table[c].to_numpy(float) - replay).max() < 0.01
    tm = truth_m_frame(out.truth, t0, prof)
    okt = np.isfinite(tm["x_m"].to_numpy(float))
    i = int(np.searchsorted(t - t0, 4.0))
    e = np.hypot(table["x_m"].iloc[i] - np.interp(t[i], tm["t"][okt], tm["x_m"][okt]),
                 table["y_m"].iloc[i] - np.interp(t[i], tm["t"][okt], tm["y_m"][okt]))
    assert e < 0.3
    # the CG outputs carry the causal angular-acceleration term (docs/vse.md)
    rows = pd.concat(ctl.nav_cg_rows, ignore_index=True)
    assert rows["a_cg_angular_acceleration"].all()


def test_a_passed_profile_without_the_scenarios_nav_tuning_is_reported(dlc):
    ctl = make_controller("lateral", dlc, profile=defaults())
    assert any(e.key == "profile_nav_differs" for e in ctl.log.warnings())
    assert ctl.nav.cfg["sigma_acc_noise"] == defaults()["nav"]["sigma_acc_noise"]
    own = make_controller("lateral", dlc)
    assert not any(e.key == "profile_nav_differs" for e in own.log.warnings())
    assert own.nav.cfg["sigma_acc_noise"] == dlc.profile["nav"]["sigma_acc_noise"] != defaults()["nav"]["sigma_acc_noise"]


def test_steering_weight_of_table_6_1_per_variant(dlc):
    """R = 100 for the nominal RTK-based (OxTS-fed) steering-only controller, 400 otherwise."""
    r = {name: make_controller(name, dlc).chain.ctrl.setup.r[0]
         for name in ("lateral", "lateral-truth", "lateral-distorted-truth", "lateral-distorted-adaptive-truth")}
    assert r == {"lateral": 400.0, "lateral-truth": 100.0, "lateral-distorted-truth": 400.0,
                 "lateral-distorted-adaptive-truth": 400.0}


def test_adaptive_controller_recovers_a_distorted_tyre_model():
    """ch. 6.2.2: the controller's mu x2.5 and c_alpha x1.5; theta_Fy in the model lowers the errors."""
    scen = scenario("dlc_auto_15_5.toml", {"speed.v_mps": [15.9]})
    prof = scen.profile
    nominal = closed_loop_metrics(*run(scen, "lateral-distorted-truth", seed=0), prof)
    adaptive = closed_loop_metrics(*run(scen, "lateral-distorted-adaptive-truth", seed=0), prof)
    assert adaptive["dy_max_m"] <= 0.83 * nominal["dy_max_m"]
    assert adaptive["dy_rmse_m"] <= 0.83 * nominal["dy_rmse_m"]


@pytest.fixture(scope="module")
def evasion():
    scen = scenario("evasion_brake_20.toml")
    return scen, scen.profile.overlay({"path": {"end_x_m": 150.0}}, "test")


def test_steering_braking_evasion_to_standstill(evasion):
    scen, prof = evasion
    out, ctl = run(scen, "combined-truth", seed=0, profile=prof)
    m = closed_loop_metrics(out, ctl, prof, speed_reference=True)
    assert m["v_rmse_mps"] <= 1.0
    # Table 6.3 on the deviation the controller works with (the OxTS-derived pose) ...
    est = ctl["dy"].to_numpy()
    assert np.abs(est).max() <= 0.41 and np.sqrt(np.mean(est ** 2)) <= 0.20
    # ... and against truth, which adds the reference's own error (a 0.1 deg (1 sigma) correlated
    # heading error of the simulated RT3003 rotates the m-frame, ~0.2-0.4 m after 80 m): within
    # Table 6.3 since the prediction is re-linearised along the plan (0.27 / 0.11 m here; 0.50 /
    # 0.30 m was the bound with the thesis' one linearisation)
    assert m["dy_max_m"] <= 0.41 and m["dy_rmse_m"] <= 0.20
    # (5.45) takes a_x at CG: the RT3003's specific force moved from its mount to CG, level frame
    # (the raw f_x at the mount is 0.24 m/s^2 RMS off here, a_y 1.1 m/s^2)
    t = ctl["t"].to_numpy(float)
    for c, tol in (("a_x", 0.1), ("a_y", 0.4)):
        err = ctl[c].to_numpy(float) - np.interp(t, out.truth["t"], out.truth[c])
        assert np.sqrt(np.mean(err ** 2)) <= tol, c
    assert ctl["accel_ref"].max() <= 0.5           # only decelerations are demanded (+ 5.51 term)
    assert ctl["v_cg"].iloc[-1] < 2.5              # ends by the stop logic (v < 2 m/s)
    assert ctl["stop_logic"].any()


def test_steering_braking_within_table_6_3_on_the_seed_the_thesis_model_missed(evasion):
    """OxTS-fed seed 9: 0.465 / 0.238 m against truth with the thesis' one linearisation (5.44),
    the prediction re-linearised along the plan keeps it within Table 6.3 (0.31 / 0.15 m)."""
    scen, prof = evasion
    out, ctl = run(scen, "combined-truth", seed=9, profile=prof)
    m = closed_loop_metrics(out, ctl, prof, speed_reference=True)
    assert m["qp_failures"] == 0
    assert m["dy_max_m"] <= 0.41 and m["dy_rmse_m"] <= 0.20 and m["v_rmse_mps"] <= 1.0
    # the controller-seen deviation (its fed pose) the benchmark's gain line also reports
    assert 0.0 < m["dy_est_rmse_m"] <= m["dy_est_max_m"]
    assert m["dy_est_rmse_m"] == pytest.approx(float(np.sqrt(np.mean(ctl["dy"].to_numpy(float) ** 2))), rel=1e-12)


@pytest.fixture(scope="module")
def evasion_nav_run(evasion):
    scen, prof = evasion
    out, ctl = run(scen, "combined", seed=0, profile=prof)
    return out, ctl, closed_loop_metrics(out, ctl, prof, speed_reference=True)


def test_full_chain_on_simulated_sensors_steering_braking(evasion_nav_run):
    """Navigation filter + VSE + planner + disturbance EKF + MPC on the simulated IMU, u-blox and CAN:
    Table 6.3's path-following bounds (max <= 0.41 m, RMSE <= 0.20 m) against truth."""
    out, ctl, m = evasion_nav_run
    assert ctl["vse_used"].mean() > 0.9 and (ctl["nav_mode"] == "lwm").all()
    assert m["qp_failures"] == 0
    assert m["dy_max_m"] <= 0.41 and m["dy_rmse_m"] <= 0.20
    assert ctl["v_cg"].iloc[-1] < 2.5 and ctl["stop_logic"].any()


def test_full_chain_steering_braking_velocity_tracking(evasion_nav_run):
    """Table 6.3: v_CG - v_ref RMSE <= 1.0 m/s. Met on this seed since the loop's navigation filter
    uses the wheel speeds and the NHC (issue 16): 0.64 m/s, 1.85 m/s with the GNSS/INS filter alone
    (issue #6: the MPC braked on at -5.4 m/s^2 with v_CG already under v_ref and could not accelerate
    back). Which seed tips over moves with small input changes (docs/control.md), so this is one
    seed's figure, not a proof that the aids fix the velocity tracking."""
    _, _, m = evasion_nav_run
    assert m["v_rmse_mps"] <= 1.0
