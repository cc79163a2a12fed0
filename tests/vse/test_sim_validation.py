"""Validation on the simulator's sinusoidal manoeuvre at about +-1 g (ch. 4.7.2.2, 4.7.3).

The simulator (evade.sim) has its own plant and tyre model; the estimator never imports it. The
estimator's navigation inputs are either the truth at CG with sensor-like noise (what a perfect
navigation filter would deliver, (4.1)-(4.5)) or evade.nav.run_nav on the simulated IMU/GNSS;
wheel speeds and the steering angle come from the simulated CAN sensors. References: the
simulated Correvit, moved to CG by correvit_at_cg.
"""

from __future__ import annotations

import numpy as np
import pytest

from evade import vse
from evade.tyre import distorted_profile
from evade.profile import defaults
from evade.runlog import RunLog

sim = pytest.importorskip("evade.sim")
SCENARIO = "sine_manual_1g"


@pytest.fixture(scope="module")
def drive(repo_root):
    from evade.sim.sensors import SensorSuite
    path = repo_root / "sample_logs" / "scenarios" / f"{SCENARIO}.toml"
    if not path.exists():
        pytest.skip(f"{path} not present")
    scen = sim.load_scenario(path.read_text(), source=path.name)
    out = sim.simulate(scen, seed=6)
    tr = out.truth
    can = SensorSuite(scen.sensors, scen, np.random.default_rng(0)).canonical(out.streams)
    nav = vse.nav_inputs_from_truth(tr, np.random.default_rng(1))
    window = (nav["t"] >= tr["t"][tr["maneuver_active"]].min()) & (nav["t"] <= tr["t"][tr["maneuver_active"]].max())
    corr = vse.correvit_at_cg(can["correvit"], nav, defaults())
    return {"vehicle": can["vehicle"]}, nav, corr, tr, window


def _prof(**vse_keys):
    """Defaults (accel_without_angular_acceleration = false: the truth at CG includes the angular-
    acceleration term, so h_1, h_2 are (4.23)-(4.24) as printed)."""
    return defaults().overlay({"vse": {"accel_without_angular_acceleration": False, **vse_keys}}, "test")


def _distorted(profile):
    return distorted_profile(profile, 2.0, 1.5, "ch. 4.7.3 distortion")


def _rmse(a, b, sel):
    return float(np.sqrt(np.nanmean(((np.asarray(a) - np.asarray(b))[sel]) ** 2)))


def test_manoeuvre_reaches_the_handling_limits(drive):
    """The sine is driven at the plant's limit (about 8.5 m/s^2 steady state on mu = 1): about
    +-9 m/s^2 with the tyres near their peak slip angle, where (4.9) distorted by mu x2, C x1.5
    gives about half the true force (ch. 4.7.3) rather than the 1/1.5 of the linear range."""
    _, nav, corr, tr, window = drive
    assert tr["a_y"].abs().max() > 8.5
    alpha_peak = defaults()["tyre"]["alpha_max_rad"]
    for w in ("fl", "fr", "rl", "rr"):
        assert tr[f"alpha_{w}"].abs().max() > 0.75 * alpha_peak, w
    assert np.degrees(np.arctan2(tr["v_y"], tr["v_x"]).abs()).max() < 6.0     # no spin
    # the Correvit reference at CG agrees with the truth
    v_y_true = np.interp(nav["t"], tr["t"], tr["v_y"])
    assert _rmse(corr["v_y"], v_y_true, window) < 0.05


def test_nominal_tracks_correvit(drive):
    tables, nav, corr, _, window = drive
    out = vse.run_vse(tables, nav, _prof(), RunLog())
    sel = window & out["active"]
    assert sel.sum() > 0.99 * window.sum()
    assert _rmse(out["v_x"], corr["v_x"], sel) <= 0.10
    assert _rmse(out["v_y"], corr["v_y"], sel) <= 0.15
    assert out.loc[sel, "theta_fx"].between(0.9, 1.1).all()
    assert out.loc[sel, "theta_fy"].between(0.9, 1.1).all()


def test_adaptation_compensates_distorted_tyres(drive):
    """mu x2, cornering stiffness x1.5 (ch. 4.7.3): the adaptive filter's v_y error is at least
    halved against the non-adaptive one and theta_Fy settles at 0.45-0.6 (thesis: "between 0.45
    and 0.6"), between 1/2 near the friction peak and 1/1.5 in the linear range."""
    tables, nav, corr, _, window = drive
    dist = _distorted(_prof())
    fixed = vse.run_vse(tables, nav, dist.overlay({"vse": {"adaptive": False}}, "t"), RunLog())
    adapt = vse.run_vse(tables, nav, dist.overlay({"vse": {"adaptation": "thesis"}}, "the thesis' rule"), RunLog())
    _assert_adaptation(adapt, fixed, corr, window)


def test_guarded_adaptation_and_smoother(drive):
    """vse.adaptation = "guarded" (evade.vse.guard) on the simulator's plant: with mu x2, C x1.5
    in the estimator its v_y error is at most half the fixed filter's and theta_Fy moves only
    where observable and never beyond 0.4-2; with the right tyres it is no worse than the nominal
    filter. The RTS smoother (vse.smoother) is no worse than the causal filter (the fixed filter's
    error here is the other plant's model error, which no smoother removes: docs/vse.md)."""
    tables, nav, corr, _, window = drive
    dist = _distorted(_prof(adaptation="guarded"))
    fixed = vse.run_vse(tables, nav, dist.overlay({"vse": {"adaptive": False}}, "t"), RunLog())
    guarded = vse.run_vse(tables, nav, dist, RunLog())
    sel = window & guarded["active"].to_numpy() & fixed["active"].to_numpy()
    assert _rmse(guarded["v_y"], corr["v_y"], sel) <= 0.5 * _rmse(fixed["v_y"], corr["v_y"], sel)
    assert guarded.loc[guarded["adapt_fy"], "obs_fy"].all()
    assert 0.0 < guarded.loc[sel, "adapt_fy"].mean() < 0.6
    assert guarded.loc[sel, "theta_fy"].between(0.4, 2.0).all()
    nominal = vse.run_vse(tables, nav, _prof(adaptive=False, smoother=True), RunLog())
    g_nom = vse.run_vse(tables, nav, _prof(adaptation="guarded"), RunLog())
    sel = window & nominal["active"].to_numpy()
    e_nom = _rmse(nominal["v_y"], corr["v_y"], sel)
    assert _rmse(g_nom["v_y"], corr["v_y"], sel) <= e_nom * 1.01
    assert _rmse(nominal["v_y_smoothed"], corr["v_y"], sel) <= e_nom * 1.01


def _assert_adaptation(adapt, fixed, corr, window):
    sel = window & adapt["active"].to_numpy() & fixed["active"].to_numpy()
    e_fixed = _rmse(fixed["v_y"], corr["v_y"], sel)
    e_adapt = _rmse(adapt["v_y"], corr["v_y"], sel)
    assert e_fixed > 0.2                       # the distortion matters
    assert e_adapt <= 0.5 * e_fixed
    t = adapt["t"][sel]
    late = sel & (adapt["t"] > t.min() + 0.5 * (t.max() - t.min()))
    # theta_Fy follows the force ratio true/model at the current slip: about 0.5 in the half waves
    # at the limit, towards 1/1.5 at the zero crossings of a_y (docs/vse.md)
    assert adapt.loc[late, "theta_fy"].between(0.45, 0.65).all()
    assert 0.45 <= adapt.loc[sel, "theta_fy"].iloc[-1] <= 0.6                  # where it settles
    assert adapt.loc[sel, "theta_fx"].between(0.95, 1.05).all()   # longitudinal tyre data undistorted


@pytest.fixture(scope="module")
def nav_drive(repo_root):
    """evade.nav.run_nav on the simulated IMU/GNSS with the default profile: CG outputs (4.1)-(4.5)
    with the angular-acceleration term (zero-phase gyro derivative) and without gravity."""
    nav_mod = pytest.importorskip("evade.nav")
    from evade.sim.sensors import SensorSuite
    path = repo_root / "sample_logs" / "scenarios" / f"{SCENARIO}.toml"
    scen = sim.load_scenario(path.read_text(), source=path.name)
    out = sim.simulate(scen, seed=6)
    can = SensorSuite(scen.sensors, scen, np.random.default_rng(0)).canonical(out.streams)
    prof = scen.profile        # the sample vehicle's own profile (sim-matched nav), as evade replay uses
    nav = nav_mod.run_nav(can, prof, RunLog())
    tr = out.truth
    window = ((nav["t"] >= tr["t"][tr["maneuver_active"]].min())
              & (nav["t"] <= tr["t"][tr["maneuver_active"]].max())).to_numpy()
    corr = vse.correvit_at_cg(can["correvit"], nav, prof)
    return can, nav, corr, tr, window, prof


def test_navigation_cg_outputs_match_the_truth(nav_drive):
    """With w_dot x r and the roll/pitch projection, nav's a_y_cg is within a few cm/s^2 of the
    truth at CG; the thesis' (4.1) alone is ~1 m/s^2 RMS off on this drive (1.44 m lever arm)."""
    _, nav, _, tr, window, _ = nav_drive
    assert nav.loc[window, "a_cg_angular_acceleration"].all()
    for col, ref, tol in (("a_x_cg", "a_x", 0.05), ("a_y_cg", "a_y", 0.08), ("yaw_rate_cg", "yaw_rate", 0.005)):
        assert _rmse(nav[col], np.interp(nav["t"], tr["t"], tr[ref]), window) < tol, col


def test_adaptation_with_the_navigation_filter(nav_drive):
    """ch. 4.7.3 through the full chain with the default estimator profile (c_Fy,thld = 300), the
    thesis rule; the default yardstick selector on the same drive keeps most of the gain (v_y RMSE
    0.36 of the nominal filter's)."""
    can, nav, corr, _, window, prof = nav_drive
    dist = _distorted(prof)
    fixed = vse.run_vse({"vehicle": can["vehicle"]}, nav, dist.overlay({"vse": {"adaptive": False}}, "t"), RunLog())
    adapt = vse.run_vse({"vehicle": can["vehicle"]}, nav, dist.overlay({"vse": {"adaptation": "thesis"}}, "t"), RunLog())
    _assert_adaptation(adapt, fixed, corr, window)
    yard = vse.run_vse({"vehicle": can["vehicle"]}, nav, dist, RunLog())
    sel = window & yard["active"].to_numpy() & fixed["active"].to_numpy()
    assert _rmse(yard["v_y"], corr["v_y"], sel) <= 0.5 * _rmse(fixed["v_y"], corr["v_y"], sel)   # 0.36 measured


def test_nominal_with_the_navigation_filter(nav_drive):
    """The full chain: evade.nav.run_nav's CG outputs into the estimator, nominal tyres."""
    can, nav, corr, _, window, prof = nav_drive
    log = RunLog()
    est = vse.run_vse({"vehicle": can["vehicle"]}, nav, prof, log)
    sel = window & est["active"].to_numpy()
    assert sel.sum() > 0.99 * window.sum()
    assert _rmse(est["v_x"], corr["v_x"], sel) <= 0.10
    assert _rmse(est["v_y"], corr["v_y"], sel) <= 0.15
    assert est.loc[sel, "theta_fx"].between(0.9, 1.1).all()
    # theta_Fy stays near 1; with the navigation filter's inputs it passes 1.1 briefly at the fast
    # unloading after a half wave at the limit (1.11 at seed 6: 0.7-1.2 % of the steps depending on
    # the navigation filter's initialisation (nav.init_window_s 1-3 s); ideal inputs stay within
    # 0.90-1.03), so: within 0.9-1.1 in 98.5 % of the window, never beyond 0.85-1.15
    theta_fy = est.loc[sel, "theta_fy"]
    assert theta_fy.between(0.9, 1.1).mean() >= 0.985
    assert theta_fy.between(0.85, 1.15).all()
    assert 0.9 <= theta_fy.iloc[-1] <= 1.1
    # while the navigation filter initialises, the estimator waits and says so
    if (nav["mode"] == "init").any():
        assert (est.loc[nav["mode"] == "init", "inactive_reason"] == "navigation filter initialising").all()
