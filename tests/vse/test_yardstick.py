"""nav's lateral velocity as the estimator's yardstick (evade.vse.yardstick): its variance (Y2)
against Monte Carlo, the selector (Y3)-(Y5) on constructed cases where the adaptation helps and
where it hurts, and the pseudo-measurement smoother (Y6)-(Y8) against the closed-form batch
solution of its linear-Gaussian model."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from evade import vse
from evade.profile import defaults
from evade.runlog import RunLog
from evade.tyre import distorted_profile
from evade.vse import yardstick as yd

from .conftest import truth_to_inputs

SIGMA_V, SIGMA_YAW = 0.02, 0.001     # nav's velocity [m/s] and yaw [rad] standard deviations


def _prof(**vse_keys):
    return defaults().overlay({"vse": {"accel_without_angular_acceleration": False, **vse_keys}}, "test")


def _rmse(a, b, sel):
    return float(np.sqrt(np.mean((np.asarray(a)[sel] - np.asarray(b)[sel]) ** 2)))


def _with_nav_velocity(truth, seed=3):
    """Inputs with sensor-like noise and nav's velocity at CG in the n-frame, heading 30 deg,
    with its errors (velocity SIGMA_V, yaw SIGMA_YAW as a slow random walk) and sigma columns."""
    tables, nav = truth_to_inputs(truth)
    rng = np.random.default_rng(seed)
    n = len(nav)
    nav = nav.copy()
    nav["a_x_cg"] += rng.normal(0, 0.3, n)
    nav["a_y_cg"] += rng.normal(0, 0.3, n)
    nav["yaw_rate_cg"] += rng.normal(0, 0.003, n)
    nav["v_cg"] += rng.normal(0, 0.05, n)
    psi = np.deg2rad(30.0)
    v_x, v_y = truth["v_x"].to_numpy(), truth["v_y"].to_numpy()
    # (Y1) inverted: v_n = cos v_x + sin v_y, v_e = sin v_x - cos v_y (left-positive v_y, NED)
    nav["vel_n_cg"] = np.cos(psi) * v_x + np.sin(psi) * v_y + rng.normal(0, SIGMA_V, n)
    nav["vel_e_cg"] = np.sin(psi) * v_x - np.cos(psi) * v_y + rng.normal(0, SIGMA_V, n)
    yaw_err = np.clip(np.cumsum(rng.normal(0, SIGMA_YAW / 20, n)), -2 * SIGMA_YAW, 2 * SIGMA_YAW)
    nav["yaw"] = psi + yaw_err
    nav["sigma_vel_n"] = SIGMA_V
    nav["sigma_vel_e"] = SIGMA_V
    nav["sigma_yaw"] = SIGMA_YAW
    return tables, nav


# --------------------------------------------------------------------------------- (Y1), (Y2)
def test_lateral_velocity_and_its_variance_against_monte_carlo():
    """(Y2) is the variance of (Y1) under independent errors of v_n, v_e and psi: 200 000 draws
    at three headings and a 25 m/s car with 1 m/s sideslip, within 2 %."""
    rng = np.random.default_rng(11)
    m = 200_000
    for psi in (0.3, 1.9, -2.6):
        v_x, v_y = 25.0, 1.0
        vn = np.cos(psi) * v_x + np.sin(psi) * v_y
        ve = np.sin(psi) * v_x - np.cos(psi) * v_y
        s_n, s_e, s_psi = 0.03, 0.05, 0.002
        got = yd.nav_lateral_velocity_arrays(vn + rng.normal(0, s_n, m), ve + rng.normal(0, s_e, m),
                                             psi + rng.normal(0, s_psi, m), s_n, s_e, s_psi)
        assert abs(np.mean(got.v_y_mps) - v_y) < 1e-3
        predicted = yd.nav_lateral_velocity_arrays(np.array([vn]), np.array([ve]), np.array([psi]),
                                                   s_n, s_e, s_psi).var_mps2[0]
        assert predicted == pytest.approx(np.var(got.v_y_mps), rel=0.02)
        # the yaw term dominates at speed: |v| sigma_psi = 0.05 m/s against 0.03-0.05 of the velocity
        assert predicted > (v_x * s_psi) ** 2


def test_nav_without_velocity_columns_gives_no_yardstick():
    nav = pd.DataFrame({"t": [0.0, 0.01], "vel_n_cg": [1.0, 1.0]})
    got = yd.nav_lateral_velocity(nav)
    assert np.isnan(got.v_y_mps).all() and np.isnan(got.var_mps2).all()


def test_a_navigation_table_without_sigmas_gets_the_stated_floor():
    """An external INS table (velocity at CG and yaw, no sigma columns): (Y1) with the 1 sigma the
    caller states (vse.yardstick_sigma_floor_mps), or no yardstick when it states NaN."""
    psi = np.deg2rad(30.0)
    nav = pd.DataFrame({"t": [0.0, 0.01], "vel_n_cg": [np.cos(psi) * 20 + np.sin(psi) * 0.5] * 2,
                        "vel_e_cg": [np.sin(psi) * 20 - np.cos(psi) * 0.5] * 2, "yaw": [psi, psi]})
    got = yd.nav_lateral_velocity(nav, 0.1)
    np.testing.assert_allclose(got.v_y_mps, [0.5, 0.5], atol=1e-12)
    np.testing.assert_allclose(got.var_mps2, [0.01, 0.01])
    none = yd.nav_lateral_velocity(nav)
    assert np.isnan(none.v_y_mps).all() and np.isnan(none.var_mps2).all()
    assert yd.sigma_unstated({"yardstick_sigma_floor_mps": 0.0}) != yd.sigma_unstated({"yardstick_sigma_floor_mps": 0.0})


# ------------------------------------------------------------------------------ (Y3)-(Y5)
def test_selector_hysteresis():
    """D falls below -margin: adaptive; it must rise above 0 to return; NaN steps hold."""
    st = yd.SelectorSettings(window_s=1.0, margin=5.0)
    t = np.arange(400) * 0.01
    diff = np.r_[np.full(100, -1.0), np.full(100, 0.02), np.full(100, 1.0), np.full(100, np.nan)]
    sel = yd.select_rows(t, diff, np.zeros(400), st, yd.new_selector_state())
    assert not sel.adaptive[:4].any() and sel.adaptive[10]            # -5 after ~6 steps of -1
    assert sel.adaptive[100:200].all()                                 # small positive: D stays < 0
    assert not sel.adaptive[260]
    assert (sel.adaptive[300:] == sel.adaptive[299]).all() and np.isfinite(sel.d[300:]).all()
    # in two pieces the same choice
    a = yd.select_rows(t[:150], diff[:150], np.zeros(150), st, yd.new_selector_state())
    b = yd.select_rows(t[150:], diff[150:], np.zeros(250), st, a.state)
    np.testing.assert_array_equal(np.r_[a.adaptive, b.adaptive], sel.adaptive)


def test_selector_evidence_is_bounded_so_a_lead_cannot_hold_a_filter_gone_wrong():
    """(Y4) with D_max: after 3 s in which the adaptive filter was far the better one (-200 per
    step), the nominal one becomes the better by 20 per step. Unbounded, D has to decay from about
    -3e4 and the output stays on the adaptive filter for over a second; bounded at 30, it returns within
    three steps. D never leaves [-D_max, D_max]."""
    t = np.arange(1000) * 0.01
    diff = np.r_[np.full(300, -200.0), np.full(700, 20.0)]
    free = yd.select_rows(t, diff, np.zeros(1000), yd.SelectorSettings(2.0, 10.0), yd.new_selector_state())
    bound = yd.select_rows(t, diff, np.zeros(1000), yd.SelectorSettings(2.0, 10.0, d_max=30.0),
                           yd.new_selector_state())

    def back(sel):      # steps from the turn until the output is the nominal filter's again
        gone = np.flatnonzero(~sel.adaptive[300:])
        return int(gone[0]) if len(gone) else 700
    assert free.d.min() < -2e4 and back(free) > 100
    assert back(bound) <= 3 and np.abs(bound.d).max() <= 30.0
    assert bound.adaptive[2:300].all()


def test_yardstick_sigma_floor_widens_only_an_overconfident_yardstick():
    """(Y3) with sigma_floor: a yardstick sigma below the floor is raised to it, above it is kept."""
    yard = yd.NavLateralVelocity(np.array([0.0, 0.0]), np.array([0.03 ** 2, 0.2 ** 2]))
    v_y, var_own = np.array([0.3, 0.3]), np.array([0.0, 0.0])
    plain = yd.yardstick_nll(v_y, var_own, yard)
    floored = yd.yardstick_nll(v_y, var_own, yard, sigma_floor_mps=0.1)
    np.testing.assert_allclose(floored, [0.09 / 0.01 + np.log(0.01), 0.09 / 0.04 + np.log(0.04)])
    assert floored[1] == plain[1] and floored[0] < plain[0]


def test_yardstick_selects_the_adaptation_where_it_helps(sine_truth):
    """Distorted tyres in the estimator (mu x2, C x1.5): the thesis adaptation is better than the
    nominal filter, and the selector takes its rows (and is no worse than nominal)."""
    tables, nav = _with_nav_velocity(sine_truth)
    dist = distorted_profile(_prof(), 2.0, 1.5, "test")
    nominal = vse.run_vse(tables, nav, dist.overlay({"vse": {"adaptive": False}}, "t"), RunLog())
    thesis = vse.run_vse(tables, nav, dist.overlay({"vse": {"adaptation": "thesis"}}, "t"), RunLog())
    # at the default price (kappa 6) the selector keeps about 20 % of the thesis rule's gain here:
    default = vse.run_vse(tables, nav, dist.overlay({"vse": {"adaptation": "yardstick"}}, "t"), RunLog())
    # the assertions below are of the selector at kappa 4, which keeps about 40 % (0.31 -> 0.29 / 0.26)
    sel_run = vse.run_vse(tables, nav, dist.overlay({"vse": {"adaptation": "yardstick", "yardstick_cost": 4.0}}, "t"),
                          RunLog())
    act = sel_run["active"].to_numpy() & (sel_run["t"].to_numpy() > 101.0)
    v_true = sine_truth["v_y"].to_numpy()
    e_nom, e_th, e_sel = (_rmse(d["v_y"], v_true, act) for d in (nominal, thesis, sel_run))
    e_default = _rmse(default["v_y"], v_true, act)
    assert e_default < e_nom - 0.1 * (e_nom - e_th)
    assert e_th < e_nom
    assert e_sel <= e_nom
    # the yardstick's sigma floor (0.1 m/s against this yardstick's true 0.02) makes the selector
    # slower to take the adaptive rows: about 40 % of the thesis rule's gain here (0.31 -> 0.29 / 0.26)
    assert e_sel < e_nom - 0.3 * (e_nom - e_th)
    assert sel_run.loc[act, "adaptive_selected"].mean() > 0.1
    assert (sel_run.loc[sel_run["adapt_fy"], "adaptive_selected"]).all()
    rows = sel_run["adaptive_selected"].to_numpy()
    np.testing.assert_array_equal(sel_run["v_y"].to_numpy()[rows], thesis["v_y"].to_numpy()[rows])
    np.testing.assert_array_equal(sel_run["v_y"].to_numpy()[~rows & act], nominal["v_y"].to_numpy()[~rows & act])
    # every column of the filters' own, row by row (the observability test's columns aside: the
    # nominal filter beside the adaptive one runs none)
    for c in nominal.columns:
        if c.startswith(("cond_", "obs_")):
            continue
        got = sel_run[c].to_numpy()
        np.testing.assert_array_equal(got[rows], thesis[c].to_numpy()[rows], err_msg=c)
        np.testing.assert_array_equal(got[~rows], nominal[c].to_numpy()[~rows], err_msg=c)


def test_the_nominal_filter_beside_the_adaptive_one_runs_no_observability_test(sine_truth):
    """The nominal filter of the yardstick never adapts, so its observability test (4.42)-(4.47)
    is skipped (it was half of its step); cond_* of every selected row are the adaptive filter's,
    the test that decides the adaptation. A nominal filter of its own still runs the test."""
    tables, nav = _with_nav_velocity(sine_truth)
    dist = distorted_profile(_prof(), 2.0, 1.5, "test")
    thesis = vse.run_vse(tables, nav, dist.overlay({"vse": {"adaptation": "thesis"}}, "t"), RunLog())
    sel_run = vse.run_vse(tables, nav, dist.overlay({"vse": {"adaptation": "yardstick"}}, "t"), RunLog())
    nominal = vse.run_vse(tables, nav, dist.overlay({"vse": {"adaptive": False}}, "t"), RunLog())
    assert 0.05 < sel_run["adaptive_selected"].mean() < 0.95          # both filters' rows are in it
    for c in ("cond_fx", "cond_fy", "cond_fxy"):
        np.testing.assert_array_equal(sel_run[c].to_numpy(), thesis[c].to_numpy())
        assert np.isfinite(nominal.loc[nominal["active"], c]).all()
    assert not sel_run.loc[~sel_run["adaptive_selected"], "obs_fy"].any()   # the nominal rows never adapt
    with pytest.raises(ValueError, match="observability test"):
        vse.estimator_config(dist, observability_test=False)
    cfg = vse.estimator_config(dist.overlay({"vse": {"adaptive": False}}, "t"), observability_test=False)
    assert not cfg.observability_test


def test_yardstick_falls_back_where_the_adaptation_hurts(sine_truth):
    """A structural mismatch one scalar theta_Fy cannot fix: the estimator's cornering stiffness
    x1.4 on the front axle and x0.7 on the rear (the balance of the car is wrong). The thesis rule
    fits theta_Fy and its v_y is worse than the nominal filter's (0.035 vs 0.023 m/s); the
    selector keeps the nominal rows and is no worse than nominal."""
    tables, nav = _with_nav_velocity(sine_truth)
    axle = _prof().overlay({"tyre": {"cornering_stiffness_front_npr": 70000.0,
                                     "cornering_stiffness_rear_npr": 35000.0}}, "axle-wise mismatch")
    nominal = vse.run_vse(tables, nav, axle.overlay({"vse": {"adaptive": False}}, "t"), RunLog())
    thesis = vse.run_vse(tables, nav, axle.overlay({"vse": {"adaptation": "thesis"}}, "t"), RunLog())
    sel_run = vse.run_vse(tables, nav, axle.overlay({"vse": {"adaptation": "yardstick"}}, "t"), RunLog())
    act = sel_run["active"].to_numpy() & (sel_run["t"].to_numpy() > 101.0)
    v_true = sine_truth["v_y"].to_numpy()
    e_nom, e_th, e_sel = (_rmse(d["v_y"], v_true, act) for d in (nominal, thesis, sel_run))
    assert e_th > 1.2 * e_nom
    assert e_sel <= 1.02 * e_nom
    assert sel_run.loc[act, "adaptive_selected"].mean() < 0.1


def test_yardstick_streaming_equals_the_replay(sine_truth):
    """The selector's sum and choice and the fused filter's state are carried across the pieces:
    StreamingVSE gives run_vse's rows."""
    tables, nav = _with_nav_velocity(sine_truth)
    prof = distorted_profile(_prof(adaptation="yardstick", fused_v_y=True), 2.0, 1.5, "test")
    whole = vse.run_vse(tables, nav, prof, RunLog())
    sv = vse.StreamingVSE(prof)
    parts = []
    veh = tables["vehicle"]
    for lo in range(0, len(nav), 137):
        parts.append(sv.feed(nav.iloc[lo:lo + 137], veh.iloc[lo:lo + 137]))
    parts.append(sv.finish())
    pieces = pd.concat([p for p in parts if len(p)], ignore_index=True)
    for col in ("v_y", "theta_fy", "adaptive_selected", "yardstick_d", "v_y_fused", "sigma_v_y_fused"):
        np.testing.assert_array_equal(pieces[col].to_numpy(), whole[col].to_numpy(), err_msg=col)



def test_run_vse_over_pieces_carries_the_selector(sine_truth, monkeypatch):
    """run_vse's filters over pieces of 67 steps (vse.run.VSE_PIECE_STEPS): the selector's sum and
    choice, which switch inside this drive, and the fused filter's state are carried across them."""
    from evade.vse import run as vse_run

    tables, nav = _with_nav_velocity(sine_truth)
    prof = distorted_profile(_prof(adaptation="yardstick", yardstick_cost=4.0, fused_v_y=True), 2.0, 1.5, "test")
    monkeypatch.setattr(vse_run, "VSE_PIECE_STEPS", 10**9)
    whole = vse.run_vse(tables, nav, prof, RunLog())
    monkeypatch.setattr(vse_run, "VSE_PIECE_STEPS", 67)
    pieces = vse.run_vse(tables, nav, prof, RunLog())
    chosen = whole["adaptive_selected"].to_numpy()
    assert len(nav) > 10 * 67 and chosen.any() and not chosen.all()
    pd.testing.assert_frame_equal(pieces, whole, check_exact=True)

# ------------------------------------------------------------------------------- (Y6)-(Y8)
def _batch_solution(t, z, var_nav, a_y, m, g=9.80665):
    """The posterior of x_0..x_n-1 = [b, c]_k of (Y6)-(Y8) by one dense information-form solve:
    prior x_0 ~ N(0, diag(sigma_b,0^2, var_nav_0)), transitions, measurements."""
    n = len(t)
    info = np.zeros((2 * n, 2 * n))
    rhs = np.zeros(2 * n)
    sb0 = m.sigma_b0_mps + m.sigma_b_per_g_mps * abs(a_y[0]) / g
    info[0, 0] += 1 / sb0 ** 2
    info[1, 1] += 1 / var_nav[0]
    for k in range(1, n):
        dt = t[k] - t[k - 1]
        a_b, a_c = np.exp(-dt / m.tau_b_s), np.exp(-dt / m.tau_c_s)
        sb = m.sigma_b0_mps + m.sigma_b_per_g_mps * abs(a_y[k]) / g
        for j, (a, q) in enumerate(((a_b, sb ** 2 * (1 - a_b ** 2)), (a_c, var_nav[k] * (1 - a_c ** 2)))):
            i0, i1 = 2 * (k - 1) + j, 2 * k + j          # (x_k - a x_k-1)^2 / q
            info[i1, i1] += 1 / q
            info[i0, i0] += a * a / q
            info[i0, i1] -= a / q
            info[i1, i0] -= a / q
    h = np.array([1.0, -1.0])
    for k in range(n):
        if np.isfinite(z[k]):
            sl = slice(2 * k, 2 * k + 2)
            info[sl, sl] += np.outer(h, h) / m.sigma_e_mps ** 2
            rhs[sl] += h * z[k] / m.sigma_e_mps ** 2
    cov = np.linalg.inv(info)
    return np.linalg.solve(info, rhs)[0::2], np.diag(cov)[0::2]


def test_bias_smoother_equals_the_batch_solution():
    """The Kalman filter and RTS pass (Y6)-(Y9) over x = [b, c] with a lateral acceleration that
    changes b's spread, nav variances that vary and rows without a yardstick give the dense
    information-form solve of the whole stretch, mean and variance of b; a second stretch is
    independent of the first."""
    rng = np.random.default_rng(12)
    n = 70
    t = np.cumsum(rng.uniform(0.005, 0.02, n))
    m = yd.BiasModel(tau_b_s=0.3, sigma_b0_mps=0.01, sigma_b_per_g_mps=0.2, tau_c_s=5.0, sigma_e_mps=0.01)
    a_y = 9.0 * np.sin(t * 3.0)
    var_nav = rng.uniform(0.03, 0.07, n) ** 2
    z = rng.normal(0, 0.05, n)
    z[20:25] = np.nan                                  # rows without a yardstick: only predicted
    start = np.zeros(n, bool)
    got = yd.smooth_bias(t, z, var_nav, a_y, start, m)
    mean, var = _batch_solution(t, z, var_nav, a_y, m)
    np.testing.assert_allclose(got.bias, mean, rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(got.var, var, rtol=1e-6)
    start2 = start.copy()
    start2[40] = True
    two = yd.smooth_bias(t, z, var_nav, a_y, start2, m)
    alone = yd.smooth_bias(t[40:], z[40:], var_nav[40:], a_y[40:], start2[40:], m)
    np.testing.assert_allclose(two.bias[40:], alone.bias, rtol=1e-12)


def test_pseudo_measured_smoother_removes_a_model_bias(sine_truth):
    """Distorted tyres, nominal filter (a model bias in v_y): the smoother with nav's v_y as a
    pseudo-measurement is far below the causal estimate and the RTS smoother; the causal columns
    are unchanged."""
    tables, nav = _with_nav_velocity(sine_truth)
    dist = distorted_profile(_prof(adaptive=False), 2.0, 1.5, "test")
    causal = vse.run_vse(tables, nav, dist, RunLog())
    sm = vse.run_vse(tables, nav, dist.overlay({"vse": {"smoother": True, "smoother_pseudo_v_y": "nav"}}, "t"),
                     RunLog())
    np.testing.assert_array_equal(sm["v_y"].to_numpy(), causal["v_y"].to_numpy())
    act = sm["active"].to_numpy() & (sm["t"].to_numpy() > 101.0)
    v_true = sine_truth["v_y"].to_numpy()
    e_c = _rmse(sm["v_y"], v_true, act)
    e_rts = _rmse(sm["v_y_smoothed_rts"], v_true, act)
    e_ps = _rmse(sm["v_y_smoothed"], v_true, act)
    assert e_ps < 0.75 * min(e_c, e_rts), (e_ps, e_c, e_rts)
    assert np.isfinite(sm.loc[act, "sigma_v_y_smoothed"]).all()


def test_fused_v_y_is_causal_and_removes_a_model_bias(sine_truth):
    """vse.fused_v_y: the forward half only, so a row's v_y_fused does not change when the rows
    after it are cut off; below the causal estimate on distorted tyres; v_y itself unchanged."""
    tables, nav = _with_nav_velocity(sine_truth)
    dist = distorted_profile(_prof(adaptive=False), 2.0, 1.5, "test").overlay({"vse": {"fused_v_y": True}}, "t")
    full = vse.run_vse(tables, nav, dist, RunLog())
    cut = 600
    part = vse.run_vse({"vehicle": tables["vehicle"].iloc[:cut]}, nav.iloc[:cut], dist, RunLog())
    np.testing.assert_allclose(part["v_y_fused"].to_numpy()[:cut - 5], full["v_y_fused"].to_numpy()[:cut - 5],
                               rtol=0, atol=1e-12)
    act = full["active"].to_numpy() & (full["t"].to_numpy() > 101.0)
    v_true = sine_truth["v_y"].to_numpy()
    assert _rmse(full["v_y_fused"], v_true, act) < 0.75 * _rmse(full["v_y"], v_true, act)


def test_yardstick_keys_are_checked():
    """The choice and the ranges of the new keys: a negative price or a zero window is an error
    naming the key."""
    from evade.errors import ProfileError
    _prof(adaptation="yardstick", smoother_pseudo_v_y="nav", fused_v_y=True).check()
    for key, value in (("yardstick_cost", -1.0), ("yardstick_window_s", 0.0), ("fusion_nav_tau_s", 0.0),
                       ("smoother_pseudo_v_y", "ins")):
        with pytest.raises(ProfileError, match=key):
            _prof(**{key: value}).check()


def test_a_restart_of_the_filters_starts_the_evidence_anew_with_the_nominal_rows():
    """(Y5) at a re-initialisation: the adaptive filter had earned the output (D near -30) before a
    pause of 20 steps; its first row after the pause is worse by 26.9, which leaves D a hair below
    0 if the old evidence still counted, and the output on it. After the restart the output is the
    nominal filter's and D holds only the new step; in two pieces split at the pause, the same."""
    st = yd.SelectorSettings(window_s=2.0, margin=10.0, d_max=30.0)
    t = np.arange(300) * 0.01
    diff = np.r_[np.full(200, -5.0), np.full(20, np.nan), [26.9], np.full(79, -0.01)]
    active = np.isfinite(diff)
    carried = yd.select_rows(t, diff, np.zeros(300), st, yd.new_selector_state())
    assert carried.adaptive[199] and carried.adaptive[220]        # without the restart: kept
    sel = yd.select_rows(t, diff, np.zeros(300), st, yd.new_selector_state(), active)
    assert sel.adaptive[199] and not sel.adaptive[220:].any() and sel.d[220] == pytest.approx(26.9)
    a = yd.select_rows(t[:210], diff[:210], np.zeros(210), st, yd.new_selector_state(), active[:210])
    b = yd.select_rows(t[210:], diff[210:], np.zeros(90), st, a.state, active[210:])
    np.testing.assert_array_equal(np.r_[a.adaptive, b.adaptive], sel.adaptive)


def test_the_filters_keep_their_step_rows_only_for_the_smoother(sine_truth, monkeypatch):
    """The StepRows of a run (about 85 MB per filter and hour) are kept only where something reads
    them after the run: the smoother (the adaptive filter's rows and the nominal one's, for the
    rows each was chosen on) or a guarded filter's look at its nominal one."""
    import evade.vse.run as run_mod

    made = []

    class Recorded(run_mod._Estimator):
        def __init__(self, *a, **k):
            super().__init__(*a, **k)
            made.append(self)

    monkeypatch.setattr(run_mod, "_Estimator", Recorded)
    tables, nav = _with_nav_velocity(sine_truth)
    dist = distorted_profile(_prof(), 2.0, 1.5, "test")
    for smoother in (False, True):
        made.clear()
        out = vse.run_vse(tables, nav, dist.overlay({"vse": {"adaptation": "yardstick", "smoother": smoother}}, "t"),
                          RunLog())
        assert len(made) == 2                                  # the adaptive filter and its nominal one
        assert all((e.last_rows is not None) == smoother for e in made)
        assert ("v_y_smoothed" in out) == smoother
    made.clear()
    vse.run_vse(tables, nav, dist.overlay({"vse": {"adaptation": "guarded"}}, "t"), RunLog())
    (guarded,) = [e for e in made if e.nominal is not None]
    assert guarded.last_rows is None and guarded.nominal.last_rows is not None
