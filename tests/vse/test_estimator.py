"""run_vse on a synthetic truth (the ch. 4 plant integrated finely, see conftest): tracking,
observability flags, freezing, pauses and re-initialisation on bad input, Correvit at CG."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from evade import vse
from evade.profile import defaults
from evade.runlog import RunLog


def _inputs(truth):
    t = truth["t"].to_numpy() + 100.0
    veh = pd.DataFrame({"t": t, "steer_angle": truth["steer_angle"],
                        **{f"wheel_speed_{w}": truth[f"wheel_speed_{w}"] for w in ("fl", "fr", "rl", "rr")}})
    nav = pd.DataFrame({"t": t, "a_x_cg": truth["a_x"], "a_y_cg": truth["a_y"],
                        "yaw_rate_cg": truth["yaw_rate"], "v_cg": np.hypot(truth["v_x"], truth["v_y"]),
                        "vel_n_cg": truth["v_x"], "vel_e_cg": -truth["v_y"], "yaw": 0.0, "mode": "nominal"})
    return {"vehicle": veh}, nav


def _prof(**vse_keys):
    """Defaults for inputs that are the truth at CG (they include the angular-acceleration term),
    with the thesis' adaptation rule (ch. 4.4.3) these tests are about; these nav rows carry no
    sigma columns, so the default selector (vse.adaptation = "yardstick") would stay nominal."""
    keys = {"accel_without_angular_acceleration": False, "adaptation": "thesis", **vse_keys}
    return defaults().overlay({"vse": keys}, "test")


def _rmse(a, b):
    return float(np.sqrt(np.nanmean((np.asarray(a) - np.asarray(b)) ** 2)))


def test_tracks_noise_free_truth(sine_truth):
    tables, nav = _inputs(sine_truth)
    log = RunLog()
    calls = []
    out = vse.run_vse(tables, nav, _prof(), log, progress=lambda i, n, stage: calls.append((i, n, stage)))
    assert calls[0] == (0, len(nav), "vse") and calls[-1] == (len(nav), len(nav), "vse")
    assert out["active"].all() and not log.warnings()
    assert list(out.columns[:6]) == ["t", "v_x", "v_y", "yaw_rate", "theta_fx", "theta_fy"]
    assert sine_truth["a_y"].abs().max() > 7.0                   # the manoeuvre is dynamic
    assert _rmse(out["v_x"], sine_truth["v_x"]) < 0.01
    assert _rmse(out["v_y"], sine_truth["v_y"]) < 0.02
    assert _rmse(out["yaw_rate"], sine_truth["yaw_rate"]) < 1e-3
    assert out["theta_fx"].between(0.98, 1.02).all() and out["theta_fy"].between(0.98, 1.02).all()
    # the innovations of a consistent model stay small
    assert out["innov_a_y"].abs().max() < 0.3


def test_theta_fx_observable_only_with_longitudinal_excitation(sine_truth):
    tables, nav = _inputs(sine_truth)
    out = vse.run_vse(tables, nav, _prof(), RunLog())
    t = out["t"] - 100.0
    slip = (t > 3.1) & (t < 4.4) | (t > 5.1) & (t < 5.9) | (t > 7.1) & (t < 7.9)
    calm = (t > 1.2) & (t < 2.9) | (t > 8.2)
    assert out.loc[slip, "obs_fx"].mean() > 0.9
    assert not out.loc[calm, "obs_fx"].any()
    assert (out.loc[calm, "cond_fx"] > 1.0).all()


def test_non_adaptive_freezes_theta(sine_truth):
    tables, nav = _inputs(sine_truth)
    prof = _prof(adaptive=False)
    out = vse.run_vse(tables, nav, prof, RunLog())
    assert not out["obs_fx"].any() and not out["obs_fy"].any()
    np.testing.assert_allclose(out["theta_fx"], 1.0, atol=1e-6)
    np.testing.assert_allclose(out["theta_fy"], 1.0, atol=1e-6)


def test_bad_input_pauses_and_reinitialises(sine_truth):
    tables, nav = _inputs(sine_truth)
    veh = tables["vehicle"].copy()
    nav = nav.copy()
    t = veh["t"].to_numpy() - 100.0
    veh.loc[(t > 2.0) & (t < 2.5), "wheel_speed_rl"] = np.nan          # dropout (0.5 s gap)
    veh.loc[(t > 4.0) & (t < 4.2), "steer_angle"] = 1.5                # out of range
    nav.loc[(t > 6.0) & (t < 6.5), "v_cg"] = 1.0                       # "standing" (speed gate)
    nav.loc[(t > 8.0) & (t < 8.3), ["vel_n_cg"]] *= -1.0               # reverse driving
    veh.loc[(t > 9.0) & (t < 9.2), "wheel_speed_fr"] = 0.0             # stuck sensor while moving
    log = RunLog()
    out = vse.run_vse({"vehicle": veh}, nav, _prof(), log)
    reasons = out["inactive_reason"]
    assert set(reasons[(t > 2.06) & (t < 2.44)]) == {"wheel speed dropout"}
    assert set(reasons[(t > 4.01) & (t < 4.19)]) == {"steering angle out of range"}
    assert set(reasons[(t > 6.01) & (t < 6.49)]) == {"low speed"}
    assert set(reasons[(t > 8.01) & (t < 8.29)]) == {"reverse driving"}
    assert set(reasons[(t > 9.02) & (t < 9.18)]) == {"wheel speed implausible"}
    inactive = ~out["active"]
    # NaN exactly where inactive, finite where active
    est = out[["v_x", "v_y", "yaw_rate", "theta_fx", "theta_fy"]]
    assert est[inactive].isna().all().all() and est[~inactive].notna().all().all()
    assert (reasons[~inactive] == "").all() and (reasons[inactive] != "").all()
    msgs = [e.message for e in log.events]
    for why in ("wheel speed dropout", "steering angle out of range", "low speed", "reverse driving",
                "wheel speed implausible"):
        assert any(why in m and "re-initialised" in m for m in msgs), why
    # after each pause the estimator restarts and tracks again within a short time
    for t_back in (2.8, 4.5, 6.8, 8.6, 9.4):
        sel = (t > t_back) & (t < t_back + 0.35)
        assert out.loc[sel, "active"].all(), (t_back, set(out.loc[sel, "inactive_reason"]))
        assert _rmse(out.loc[sel, "v_y"], sine_truth.loc[sel, "v_y"]) < 0.1


def test_missing_columns_raise_one_line_errors(sine_truth):
    from evade.errors import DataError
    tables, nav = _inputs(sine_truth)
    with pytest.raises(DataError, match="v_cg"):
        vse.run_vse(tables, nav.drop(columns=["v_cg"]), defaults(), RunLog())
    with pytest.raises(DataError, match="wheel_speed_fl"):
        vse.run_vse({"vehicle": tables["vehicle"].drop(columns=["wheel_speed_fl"])}, nav, defaults(), RunLog())


def test_align_to_never_bridges_gaps():
    t_src = np.array([0.0, 0.01, 0.02, 0.2, 0.21])
    val = np.array([0.0, 1.0, 2.0, 20.0, 21.0])
    out = vse.align_to(np.array([-0.01, 0.005, 0.02, 0.1, 0.205, 0.21, 0.3]), t_src, val, 0.05)
    np.testing.assert_allclose(out, [np.nan, 0.5, 2.0, np.nan, 20.5, 21.0, np.nan])


def test_correvit_at_cg_inverts_the_rigid_body_transfer():
    prof = defaults().overlay({"mounting": {"correvit_yaw_misalignment_rad": 0.02}}, "test")
    t = np.arange(0, 5, 0.01)
    v_x, v_y, r = 20 + np.sin(t), 0.5 * np.sin(2 * t), 0.4 * np.cos(2 * t)
    m = prof["mounting"]
    rb = np.asarray(m["r_imu_correvit_b_m"]) - np.asarray(m["r_imu_cg_b_m"])   # CG -> sensor, FRD
    rx, ry = rb[0], -rb[1]
    v_sx, v_sy = v_x - r * ry, v_y + r * rx                                     # at the sensor
    mis = 0.02                                                                   # sensor axes
    v_long = v_sx * np.cos(mis) + v_sy * np.sin(mis)
    v_lat = -v_sx * np.sin(mis) + v_sy * np.cos(mis)
    # the Correvit samples at its own 250 Hz clock
    tc = np.arange(0, 5, 0.004)
    corr = pd.DataFrame({"t": tc, "v_long": np.interp(tc, t, v_long), "v_lat": np.interp(tc, t, v_lat)})
    nav = pd.DataFrame({"t": t, "yaw_rate_cg": r})
    out = vse.correvit_at_cg(corr, nav, prof)
    np.testing.assert_allclose(out["v_x"][:-1], v_x[:-1], atol=2e-3)
    np.testing.assert_allclose(out["v_y"][:-1], v_y[:-1], atol=2e-3)
    # a rear-mounted sensor sees less lateral velocity than CG when turning left
    assert rx < 0


def test_angular_term_follows_the_nav_column(sine_truth):
    """Accelerations moved to CG by the thesis' (4.1) alone (missing -(psi'' e_z x r)) and flagged
    so in nav's a_cg_angular_acceleration: the model adds the term and tracks as with the truth;
    flagged as complete, the same inputs leave a_y innovations of the size of the missing term."""
    tables, nav = _inputs(sine_truth)
    prof = _prof()
    r_b = np.asarray(prof["mounting"]["r_imu_cg_b_m"], float)
    r_x, r_y = r_b[0], -r_b[1]                                   # FLU lever arm IMU -> CG
    psi_dd = np.gradient(sine_truth["yaw_rate"].to_numpy(), sine_truth["t"].to_numpy())
    # (4.1) alone gives a_CG - w_dot x r, w_dot x r = psi'' (-r_y, r_x) in FLU
    thesis = nav.assign(a_x_cg=nav["a_x_cg"] + psi_dd * r_y, a_y_cg=nav["a_y_cg"] - psi_dd * r_x)
    assert np.abs(thesis["a_y_cg"] - nav["a_y_cg"]).max() > 1.0  # the term matters here
    assert (vse.angular_term_rows(thesis, prof) == 0.0).all()     # no column: the profile key
    good = vse.run_vse(tables, thesis.assign(a_cg_angular_acceleration=False), prof, RunLog())
    wrong = vse.run_vse(tables, thesis.assign(a_cg_angular_acceleration=True), prof, RunLog())
    assert _rmse(good["v_y"], sine_truth["v_y"]) < 0.03
    assert good["innov_a_y"].abs().max() < 0.4
    assert wrong["innov_a_y"].abs().max() > 1.0
    keyed = vse.run_vse(tables, thesis, _prof(accel_without_angular_acceleration=True), RunLog())
    np.testing.assert_allclose(keyed["v_y"], good["v_y"], atol=1e-12)


def test_a_wheel_is_judged_by_its_peers_and_the_four_by_the_navigation_speed():
    """evade.vse.inputs.wheel_speeds_implausible: a wheel spun up to the threshold (1.5 times its
    peers) is flagged on the same rows while the navigation filter's v_CG moves by millimetres per
    second (against v_CG it would flip rows there, as on the reliability drives); all
    four scaled by 2 (a wrong CAN factor) are flagged against v_CG; wheels in a tight turn (3 %
    apart) and a locked wheel's peers are not confused."""
    from evade.vse.inputs import wheel_speeds_implausible

    v = np.full(200, 14.0)
    wheels = np.stack([v * 0.985, v * 1.015, v * 0.99, v * 1.01], axis=1)    # a turn: inner and outer
    spin = wheels.copy()
    spin[:, 1] = 21.0 + np.linspace(-0.02, 0.02, 200)     # spun up to 1.5 times the others, the threshold
    flag = wheel_speeds_implausible(spin, v, 0.5)
    for dv in (-0.005, 0.003):                                   # the navigation speed moves a little
        np.testing.assert_array_equal(wheel_speeds_implausible(spin, v + dv, 0.5), flag)
    assert flag.any() and not flag.all()
    assert not wheel_speeds_implausible(wheels, v, 0.5).any()
    assert wheel_speeds_implausible(2.0 * wheels, v, 0.5).all()
    locked = wheels.copy()
    locked[:, 0] = 0.0
    assert wheel_speeds_implausible(locked, v, 0.5).all()        # one wheel at 0 while the others roll
